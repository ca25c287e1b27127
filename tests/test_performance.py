"""The optimised paths (issue 7) give the same numbers as the straightforward ones.

Each fast function in the model modules is checked against the readable reference it
replaces in the engines and FMUs; the monolithic engine on the active spans is checked
against the engine that integrates every span.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from fmus.controller import maglev_controller_model as ctl
from fmus.guideway import maglev_guideway_model as gw
from fmus.vehicle import maglev_vehicle_model as veh
from orchestrator.coupled import CoupledSystem
from orchestrator.monolithic import run_monolithic
from orchestrator.scenario import Scenario, load_scenario

RNG = np.random.default_rng(7)


def rel(a: np.ndarray, b: np.ndarray) -> float:
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    scale = np.abs(b).max()
    return float(np.abs(a - b).max() / scale) if scale else float(np.abs(a).max())


def test_irregularity_direct_evaluation_is_bit_identical_to_scipy() -> None:
    x, z, _ = gw.standard_profile("KIMM02")
    irr = gw.Irregularity(x, z, scale=1.3, fade_in_m=10.0)
    for lo, hi in ((15.0, 990.0), (-5.0, 30.0), (995.0, 1010.0)):
        xs = RNG.uniform(lo, hi, size=(200, 24))
        fast, ref = irr(xs), irr.reference(xs)
        assert np.array_equal(fast[0], ref[0]) and np.array_equal(fast[1], ref[1])
    knots = np.r_[irr._breaks[20:40], irr._breaks[-1]]  # points exactly on breakpoints
    assert all(np.array_equal(a, b) for a, b in zip(irr(knots), irr.reference(knots)))


@pytest.mark.parametrize("em_model", ["nonlinear", "linear"])
def test_fast_vehicle_matches_respond_and_current_rate(em_model: str) -> None:
    p = veh.VehicleParams(em_model=em_model)
    for _ in range(20):
        y = RNG.normal(size=veh.STATE_SIZE) * np.r_[np.full(20, 1e-3), np.full(8, 0.5)]
        w_m, w_s, wd_s, dv = RNG.normal(size=16) * 1e-3, RNG.normal(size=8) * 1e-3, RNG.normal(size=8) * 1e-2, RNG.normal(size=8)
        ref = veh.respond(y, w_m, w_s, wd_s, p)
        fast = p.fast.respond(y, w_m, w_s, wd_s)
        for a, b in zip(fast, ref):
            assert rel(a, b) < 1e-13
        out = np.empty(veh.STATE_SIZE)
        p.fast.derivatives(y, ref, dv, out)
        assert rel(out, veh.derivatives(y, ref, dv, p)) < 1e-15
        di, didt, dzdot = y[20:], RNG.normal(size=8) * 100.0, RNG.normal(size=16) * 1e-2
        rate = veh.force_rate_kernel(di, didt, ref.magnet_gap, dzdot, p.fast.kernel)
        assert rel(rate, veh.magnet_force_rate(di, didt, ref.magnet_gap, dzdot, p)) < 1e-15


def test_fused_controller_matches_derivatives_and_voltage() -> None:
    ss = ctl.utm01_matrices(ctl.ControllerParams())
    fused = ctl.fuse(ss)
    x, acc, gap = RNG.normal(size=(8, 5)), RNG.normal(size=8), RNG.normal(size=8) * 1e-3
    both = ctl.rates_and_voltage(x, acc, gap, fused)
    y = ctl.measurements(acc, gap)
    assert rel(both[:, :5], ctl.derivatives(x, y, ss)) < 1e-14
    assert rel(both[:, 5], ctl.voltage(x, y, ss)) < 1e-14


def test_active_shapes_match_modal_points() -> None:
    p = gw.GuidewayParams(n_spans=6, monitor_span=4)
    width = gw.window_width(9.375, p)
    for x_rear in (-20.0, -3.0, 0.0, 24.9, 40.0, 141.0, 160.0):
        x = x_rear + np.sort(RNG.uniform(0, 9.375, 24))
        lo = gw.window_start(float(x.min()), width, p)
        spans = gw.active_spans(lo, width, p)
        shapes = gw.active_shapes(x, lo, len(spans), width, p)
        pts = gw.modal_points(x, p)
        q, qd = RNG.normal(size=p.state_shape), RNG.normal(size=p.state_shape)
        qa, qda = q[spans].ravel(), qd[spans].ravel()
        assert rel(shapes.phi @ qa, gw.girder_deflection(pts, q)) < 1e-14
        assert rel(shapes.phi @ qda + 80.0 * (shapes.dphi @ qa), gw.girder_rate(pts, q, qd, 80.0)) < 1e-14
        force = RNG.uniform(1e4, 2e4, 24)
        assert rel(gw.active_modal_force(shapes.phi, force), gw.modal_force(pts, force, p)[spans].ravel()) < 1e-14


def test_free_vibration_is_the_exact_modal_solution() -> None:
    p = gw.GuidewayParams(n_spans=1)
    q0, qd0 = RNG.normal(size=p.n_modes) * 1e-3, RNG.normal(size=p.n_modes) * 1e-2
    q, qd = gw.free_vibration(q0, qd0, 0.05, p)
    zero = np.zeros(16)
    qr, qdr = gw.advance(q0[None], qd0[None], np.full(16, -100.0), 0.0, zero, zero, 0.05, p, n_substeps=8000)
    assert rel(q, qr[0]) < 1e-8 and rel(qd, qdr[0]) < 1e-8  # the RK4 error at 6 us


def test_fast_evaluate_matches_reference_on_the_active_spans() -> None:
    sc = Scenario.from_dict({"guideway": {"n_spans": 8, "monitor_span": 3}, "run": {"run_length_m": 150.0}})
    s = CoupledSystem(sc)
    L = s.layout
    g0, n_g = L.girder_q.start, L.girder_qd.start - L.girder_q.start
    for t in (-0.1, 0.0, 0.05, 0.3, 0.61, 1.0, 1.7, 2.4):
        y = RNG.normal(size=L.size) * 1e-4
        fast, ref = s.evaluate(t, y), s.evaluate_reference(t, y)
        index = s.geometry(t)[0]
        sel = np.r_[np.arange(g0), g0 + index, g0 + n_g + index]
        assert rel(fast[0][sel], ref[0][sel]) < 1e-13
        for a, b in zip(fast[1], ref[1]):
            assert rel(a, b) < 1e-13
        assert rel(fast[2], ref[2]) < 1e-13
        # every girder rate left out belongs to a span no point is on: ahead of the vehicle
        # (at rest: zero rate) or behind it (held: its free vibration is not an output)
        x = s.car_position(t) + s._offsets
        loaded = set(np.floor(x[(x >= 0) & (x < sc.guideway_params().length_m)] / 25.0).astype(int))
        active = set(index[:: s.guideway.n_modes] // s.guideway.n_modes)
        assert loaded <= active and sc.guideway_params().monitor_span in active


@pytest.mark.parametrize("em_model", ["nonlinear", "linear"])
def test_monolithic_on_active_spans_matches_integrating_every_span(monkeypatch, em_model: str) -> None:
    """The vehicle crosses four spans and leaves the monitored one: same time series."""
    sc = Scenario.from_dict({"run": {"run_length_m": 75.0, "em_model": em_model}, "guideway": {"n_spans": 5, "monitor_span": 2}})
    fast = run_monolithic(sc, progress=False)
    monkeypatch.setattr(CoupledSystem, "rates", CoupledSystem.rates_reference)
    monkeypatch.setattr(CoupledSystem, "rk4_stages", CoupledSystem.rk4_stages_reference)
    monkeypatch.setattr(CoupledSystem, "support_crossings", _reference_crossings)
    ref = run_monolithic(sc, progress=False)
    assert fast.status == ref.status == "ok"
    for key, data in ref.channels.items():
        assert rel(fast.channels[key], data) < 1e-12, key


def _reference_crossings(self: CoupledSystem, t0: float, t1: float) -> np.ndarray:
    """CoupledSystem.support_crossings the exhaustive way: every support, every point."""
    if not self.guideway.modes_active:
        return np.empty(0)
    L, v = self.guideway.span_length_m, self.speed_m_s
    x0 = self.car_position(t0) + self._offsets
    supports = np.arange(self.guideway.n_spans + 1)[:, None] * L
    t = t0 + (supports - x0) / v
    return np.unique(t[(t > t0) & (t < t1)])


def test_vehicle_advance_matches_reference() -> None:
    p = veh.VehicleParams()
    u = veh.VehicleInputs(
        *(RNG.normal(size=n) * s for n, s in ((8, 1.0), (8, 100.0), (16, 1e-3), (16, 1e-2), (8, 1e-3), (8, 1e-2)))
    )
    y = RNG.normal(size=veh.STATE_SIZE) * 1e-4
    assert rel(veh.advance(y, u, 1e-3, p, 2), veh.advance_reference(y, u, 1e-3, p, 2)) < 1e-13


@pytest.mark.parametrize("x_rear", [-8.0, -0.05, 20.0, 45.0, 70.0, 98.0, 130.0])
def test_guideway_advance_on_active_spans_matches_every_span(x_rear: float) -> None:
    """Loaded and monitored spans agree with integrating all spans; the others are held."""
    p = gw.GuidewayParams(n_spans=5, monitor_span=1)
    x0 = x_rear + np.linspace(0.0, 9.375, 16)
    q, qd = RNG.normal(size=p.state_shape) * 1e-4, RNG.normal(size=p.state_shape) * 1e-3
    f, fr = RNG.uniform(1.2e4, 1.4e4, 16), RNG.normal(size=16) * 1e4
    fast = gw.advance(q, qd, x0, 83.3, f, fr, 2e-3, p, 2)
    ref = gw.advance_reference(q, qd, x0, 83.3, f, fr, 2e-3, p, 2)
    xs = np.concatenate((x0, x0 + 83.3 * 2e-3))
    loaded = {int(s) for s in np.floor(xs[(xs >= 0) & (xs < p.length_m)] / p.span_length_m)} | {p.monitor_span}
    for s in range(p.n_spans):
        if s in loaded:
            assert rel(fast[0][s], ref[0][s]) < 1e-13 and rel(fast[1][s], ref[1][s]) < 1e-13
        else:
            assert np.array_equal(fast[0][s], q[s]) or np.allclose(fast[0][s], ref[0][s], rtol=1e-13, atol=0)


@pytest.fixture
def fmu_scripts_in_process(monkeypatch):
    """Import the FMU scripts here, and forget them (and the model modules they import by
    their bare names) afterwards, so that FMUs loaded later import their own copies."""
    import sys

    monkeypatch.setattr(sys, "path", list(sys.path))
    before = set(sys.modules)
    yield
    for name in set(sys.modules) - before:
        if name.startswith(
            ("maglev_", "fmus.vehicle.maglev_vehicle_fmu", "fmus.guideway.maglev_guideway_fmu")
        ) or name.startswith("fmus.controller.maglev_controller_fmu"):
            del sys.modules[name]


def test_fmu_batched_get_and_set_match_the_per_variable_calls(fmu_scripts_in_process) -> None:
    """The FMUs' batched getReal/setReal serve the same floats as pythonfmu's per-variable
    getters and setters; the guideway's outputs on the active spans match model.surface."""
    from pythonfmu import Fmi2Slave

    from fmus.controller.maglev_controller_fmu import MaglevController
    from fmus.guideway import maglev_guideway_fmu as gfmu
    from fmus.vehicle.maglev_vehicle_fmu import MaglevVehicle

    for cls in (MaglevVehicle, gfmu.MaglevGuideway, MaglevController):
        a, b = cls(instance_name="a"), cls(instance_name="b")
        for unit in (a, b):
            unit.setup_experiment(0.0)
            unit.exit_initialization_mode()
        inputs = [v.value_reference for v in a.vars.values() if v.causality.name == "input"]
        outputs = [v.value_reference for v in a.vars.values() if v.causality.name == "output" and type(v).__name__ == "Real"]
        values = (RNG.normal(size=len(inputs)) * 1e-3).tolist()
        a.set_real(inputs, values)
        Fmi2Slave.set_real(b, inputs, values)
        assert Fmi2Slave.get_real(a, inputs) == Fmi2Slave.get_real(b, inputs)
        for unit in (a, b):
            unit.do_step(0.0, 1e-3)
        assert a.get_real(outputs) == Fmi2Slave.get_real(a, outputs) == Fmi2Slave.get_real(b, outputs)
        assert a.get_real(outputs[::-3]) == Fmi2Slave.get_real(b, outputs[::-3])
    setup = gfmu.build_setup({**gfmu.MaglevGuideway(instance_name="c")._par, "n_spans": 4, "monitor_span": 2}, gw.PROFILE_DIR)
    q, qd = RNG.normal(size=(4, 5)) * 1e-3, RNG.normal(size=(4, 5)) * 1e-2
    for x_car in (-10.0, 5.0, 30.0, 97.0, 120.0):
        out = gfmu.guideway_outputs(q, qd, x_car, setup)
        x = x_car + np.concatenate((setup.magnet_rel_m, setup.sensor_rel_m))
        ref = gw.surface(gw.modal_points(x, setup.params), x, q, qd, setup.speed_m_s, setup.irregularity)
        assert rel(np.r_[out["w_magnet"], out["w_sensor"]], ref.w) < 1e-13
        assert rel(np.r_[out["wdot_magnet"], out["wdot_sensor"]], ref.wdot) < 1e-13


def test_cosim_sample_reuses_exchanged_values_exactly(monkeypatch) -> None:
    """sample() after an exchange takes what the exchange read: same floats as reading all."""
    from orchestrator import master

    sc = Scenario.from_dict({"run": {"run_length_m": 6.0}})
    fast = master.run_cosim(sc, progress=False)
    original = master.CoSimulation.sample

    def read_everything(self: master.CoSimulation) -> object:
        self._fresh = False
        return original(self)

    monkeypatch.setattr(master.CoSimulation, "sample", read_everything)
    ref = master.run_cosim(sc, progress=False)
    for key, data in ref.channels.items():
        assert np.array_equal(fast.channels[key], data), key


def test_fast_magnet_gap_is_the_one_of_respond() -> None:
    p = veh.VehicleParams()
    for _ in range(20):
        y, w = RNG.normal(size=veh.STATE_SIZE) * 1e-3, RNG.normal(size=16) * 1e-3
        assert np.array_equal(p.fast.magnet_gap(y, w), p.fast.respond(y, w, np.zeros(8), np.zeros(8)).magnet_gap)


@pytest.mark.parametrize("rates", ["secant", "derivative"])
def test_vehicle_fmu_partial_output_updates_match_a_full_evaluation(rates: str) -> None:
    """The vehicle FMU recomputes after a setReal only what the changed inputs reach (and
    the rate outputs only when they are read); every read must equal a fresh evaluation,
    also after a step, before new inputs (the inputs then stand extrapolated)."""
    from fmus.vehicle.maglev_vehicle_fmu import MaglevVehicle, look_ahead, secant_rates, vehicle_core, vehicle_outputs

    v = MaglevVehicle(instance_name="v")
    v._par["rate_outputs"] = rates
    v.setup_experiment(0.0)
    v.exit_initialization_mode()

    def fresh_outputs() -> dict:
        u, x = v._extrapolated_inputs(), v._car_position(v._t)
        if rates == "derivative":
            return vehicle_outputs(v._y, u, x, v.params())
        core = vehicle_core(v._y, u, x, v.params())
        ahead = look_ahead(v._y, u, v._car_position(v._t + v._step_hint), v._step_hint, v._par, v.params())
        return {**core, **secant_rates(core, ahead)}

    inputs = ("voltage", "w_magnet", "wdot_magnet", "w_sensor", "wdot_sensor", "voltage_rate")
    refs = {k: [vr for vr, (key, _i) in v._in_slot.items() if key == k] for k in inputs}
    outputs = list(v._out_slot)
    some = [vr for vr, (key, _i) in v._out_slot.items() if key in ("acc", "gap", "gap_rate")]
    for n in range(40):
        groups = RNG.choice(list(refs), size=RNG.integers(1, 4), replace=False)
        vrs = [vr for g in groups for vr in refs[g]]
        values = RNG.normal(size=len(vrs)) * 1e-3
        if n % 5 == 0:  # the values already set: nothing to recompute
            values = [float(getattr(v._u, v._in_slot[vr][0])[v._in_slot[vr][1]]) for vr in vrs]
        v.set_real(vrs, list(values))
        got = v.get_real(some if n % 3 == 0 else outputs)
        flat = v._concatenate_outputs(fresh_outputs())
        expected = flat.take(v._get_plans[tuple(some if n % 3 == 0 else outputs)]).tolist()
        assert got == expected
        if n % 7 == 6:
            v.do_step(v._t, 1e-3)


def test_cosim_batched_exchange_matches_the_straightforward_one(monkeypatch: pytest.MonkeyPatch) -> None:
    """The master's batched exchange (one getReal/setReal per transfer, sampled outputs read
    with it, outputs reused and sets deferred in the Gauss-Seidel pass) against the
    straightforward one: every connection group moved on its own, every output re-read."""
    from orchestrator import fmu_unit, master

    class Plain(master.CoSimulation):
        def exchange(self) -> dict[int, np.ndarray]:
            moved = {}
            for n, tr in enumerate(self.plan):
                src, dst = self.units[tr.src], self.units[tr.dst]
                values = src.get(tr.src_refs)
                dst.set(tr.dst_refs, values)
                dst.set(tr.rate_dst_refs, src.get(tr.rate_src_refs))
                dst.set(tr.zero_refs, np.zeros(len(tr.zero_refs)))
                moved[n] = values
            self._last_exchange = moved
            self._fresh = False  # sample() reads every channel
            return moved

        def _pass(self, t: float, h: float, start_values: dict, first: bool) -> str | None:
            if self.scheme != "gauss-seidel" or not first:
                return super()._pass(t, h, start_values, first)
            stepped: list[str] = []
            for name in self.system.step_order:
                if not self.units[name].do_step(t, h):
                    return name
                stepped.append(name)
                end = {}
                for tr in self.plan:
                    if tr.dst == name and tr.src in stepped[:-1]:
                        self.units[name].set(tr.dst_refs, self.units[tr.src].get(tr.src_refs))
                for n, tr in enumerate(self.plan):
                    if tr.src == name and tr.dst not in stepped:
                        end[n] = self.units[name].get(tr.src_refs)
                self._set_secant_rates(start_values, end, h)
            return None

    fast_get = fmu_unit.FmuUnit.get

    def uncached_get(self: fmu_unit.FmuUnit, refs: list[int]) -> np.ndarray:
        self._read.clear()  # every read goes to the FMU
        return fast_get(self, refs)

    sc = load_scenario(Path(__file__).resolve().parents[1] / "scenarios" / "quick_100m.toml")
    sc = sc.with_values(run={"run_length_m": 15.0})
    for kwargs in ({}, {"iterations": 1}, {"scheme": "jacobi"}):
        fast = master.run_cosim(sc, progress=False, **kwargs)
        with monkeypatch.context() as m:
            m.setattr(master, "CoSimulation", Plain)
            m.setattr(fmu_unit.FmuUnit, "get", uncached_get)
            plain = master.run_cosim(sc, progress=False, **kwargs)
        assert np.array_equal(fast.time, plain.time)
        for key, values in plain.channels.items():
            assert rel(fast.channels[key], values) <= 1e-12, (kwargs, key)


def test_guideway_fmu_geometry_cache_matches_the_direct_evaluation(fmu_scripts_in_process) -> None:
    """The guideway FMU's block cache of the time-only geometry (steps and outputs computed
    for many upcoming times at once) gives the numbers of the direct evaluation, for steps
    at multiples of h, running sums, another step size, sub-steps and a state rollback."""
    from fmus.guideway import maglev_guideway_fmu as gfmu

    par = {"n_spans": 4, "monitor_span": 3, "x_car0": -8.0, "speed": 90.0}
    units = []
    for name in ("cached", "direct"):
        unit = gfmu.MaglevGuideway(instance_name=name)
        unit._par.update(par)
        unit.setup_experiment(0.0)
        unit.exit_initialization_mode()
        units.append(unit)
    cached, direct = units
    direct.setup().cache.enabled = False
    force_refs = [v.value_reference for v in cached.vars.values() if v.causality.name == "input"]
    outputs = [v.value_reference for v in cached.vars.values() if v.causality.name == "output" and type(v).__name__ == "Real"]
    rng = np.random.default_rng(7)

    def run(times: list[float], h: float, snapshot_at: int | None = None) -> None:
        for i, t in enumerate(times):
            values = (1e5 + rng.normal(size=len(force_refs)) * 1e3).tolist()
            for unit in units:
                unit.set_real(force_refs, values)
            got = [np.array(u.get_real(outputs)) for u in units]
            assert rel(got[0], got[1]) < 1e-12
            if i == snapshot_at:
                states = [u._get_fmu_state() for u in units]
            for unit in units:
                assert unit.do_step(t, h)
            assert rel(cached._q, direct._q) < 1e-12 and rel(cached._qd, direct._qd) < 1e-12
        if snapshot_at is not None:  # roll back and step again: the cache still serves the same numbers
            for unit, state in zip(units, states):
                unit._set_fmu_state(unit._fmu_state_from_bytes(unit._fmu_state_to_bytes(state)))
            run(times[snapshot_at:], h)

    h = 1e-3
    run([k * h for k in range(600)], h, snapshot_at=550)  # crosses supports; a block, then a rollback
    assert len(cached.setup().cache._steps) > 1  # the cache was used
    t = 0.6
    sums = []
    for _ in range(40):
        sums.append(t)
        t += 2.5e-3
    run(sums, 2.5e-3)  # running sums of another step size (3 sub-steps of max_substep)
    run([t + k * 7e-4 for k in range(5)], 7e-4)
    assert rel(cached._q, direct._q) < 1e-12 and np.any(cached._q[2] != 0)
