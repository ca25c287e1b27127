"""The co-simulation master: the three FMUs run together with fmpy at fixed macro steps.

A :class:`SystemDescription` says which FMU plays which part, with which parameters, and
how outputs connect to inputs by variable name. The master

1. loads every FMU with fmpy's ``FMU2Slave`` and checks every connection against the
   model descriptions (name, type, causality) before anything runs;
2. orders the exchange at a communication point from the FMUs' declared output
   dependencies (``ModelStructure``), so that every output is read only after the inputs
   it depends on directly have been set (this system has no algebraic loop; a loop is
   reported as an error);
3. steps all units with one of three schemes:

   * ``jacobi``: every unit steps from the same consistent point, with the inputs it got
     there and the rates exchanged with them (the FMUs' rate outputs, secants of their
     lookahead over the step: the vehicle follows the surface's, the guideway the force's,
     the controller the measurements'); the voltage is held;
   * ``gauss-seidel``: the units step one after the other (guideway, vehicle, controller);
     a unit that steps after its source receives, for every input that has a rate input,
     the secant rate ``(u(t+h) - u(t)) / h`` of its source's new output, so it follows the
     source's actual path through the step instead of an extrapolation;
   * ``jacobi-plain``: Jacobi as generic fixed-step masters do it (fmpy's SSP simulator,
     libcosim): after the step every output is read at once and only then written to the
     inputs, so outputs with direct feedthrough (the vehicle's ``acc``, ``gap`` and forces
     depend on the surface) come from inputs set before the step; our FMUs evaluate them with
     those inputs extrapolated to the end of the step, and the guideway's previews carry the
     surface a step further (docs/interface.md). Kept to check the other tools against.

   Optionally ``iterations`` corrector passes roll every unit back to ``t`` (FMU state
   get/set) and repeat the step with the secant rates of *all* coupling signals from the
   previous pass (a fixed-point iteration on the coupling).

Divergence (a unit that discards a step, a magnet on the rail, a non-finite value) stops
the run with status "diverged"; the data up to that point is kept.
"""

from __future__ import annotations

import time as _time

import numpy as np

from orchestrator.coupled import Sample
from orchestrator.exchange import Transfer, check_connections, exchange_plan, transfer_values
from orchestrator.fmu_unit import CosimError, FmuUnit
from orchestrator.interrupt import stop_requests
from orchestrator.results import Divergence, Recorder, RunResult, find_divergence
from orchestrator.scenario import COSIM_SCHEMES, Scenario
from orchestrator.system import N_BOGIES, N_CIRCUITS, N_MAGNETS, SystemDescription, array_names, system_for_scenario

SCHEMES = COSIM_SCHEMES


# --- the master -----------------------------------------------------------------------------
VEHICLE_CHANNELS = {
    "airgap": array_names("airgap", N_MAGNETS),
    "force": array_names("force", N_MAGNETS),
    "sensor_gap": array_names("gap", N_CIRCUITS),
    "sensor_acc": array_names("acc", N_CIRCUITS),
    "carbody_acc": ["carbody_acc"],
    "carbody_pitch_acc": ["carbody_pitch_acc"],
    "bogie_acc": array_names("bogie_acc", N_BOGIES),
    "current": array_names("current", N_CIRCUITS),
}


class CoSimulation:
    """Runs a :class:`SystemDescription` with fixed macro steps."""

    def __init__(self, system: SystemDescription, scheme: str = "gauss-seidel", iterations: int = 0) -> None:
        if scheme not in SCHEMES:
            raise CosimError(f"[cosim] scheme = {scheme!r}: allowed: {list(SCHEMES)}")
        self.system = system
        self.scheme = scheme
        self.iterations = iterations
        self.units: dict[str, FmuUnit] = {}
        try:
            for name, spec in system.units.items():
                self.units[name] = FmuUnit(name, spec)
            self.connections = check_connections(self.units, [c.for_scheme(scheme) for c in system.connections])
            self.plan = exchange_plan(self.units, self.connections)
        except Exception:
            self.free()
            raise
        if scheme == "gauss-seidel":
            # The pass replaces every rate but the first unit's inputs (force_rate) by secants of
            # the sources' new outputs: the derivatives now serve as well as the secants of a
            # lookahead, at a fraction of the cost.
            for unit in self.units.values():
                v = unit.variables.get("rate_outputs")
                if v is not None and v.causality == "parameter" and "rate_outputs" not in unit.parameters:
                    unit.parameters = {**unit.parameters, "rate_outputs": "derivative"}
        v, g = self.units["vehicle"], self.units["guideway"]
        self._vehicle_refs = {k: v.refs(names) for k, names in VEHICLE_CHANNELS.items()}
        self._voltage_refs = self.units["controller"].refs(array_names("voltage", N_CIRCUITS))
        self._girder_refs = g.refs(["deflection_mid", "moment_mid"])
        self._sample_plan = self._plan_sample()  # adds extra_refs to the plan
        self._batches = self._make_batches()
        self._gs_schedule = self._make_gs_schedule()
        self._fresh = False  # True right after exchange(): its values are the current outputs
        self.t = 0.0

    def start(self, t0: float = 0.0) -> None:
        for unit in self.units.values():
            unit.start(t0)
        if self.iterations and self.scheme == "jacobi-plain":
            raise CosimError("[cosim] iterations need a consistent-point scheme, not 'jacobi-plain'")
        if self.iterations and not all(u.can_roll_back for u in self.units.values()):
            names = [n for n, u in self.units.items() if not u.can_roll_back]
            raise CosimError(f"[cosim] iterations need FMU state get/set, which {names} do not support")
        for unit in self.units.values():
            unit.rolls_back = bool(self.iterations)
        self.t = t0

    def free(self) -> None:
        for unit in self.units.values():
            unit.free()

    # exchange ------------------------------------------------------------------------------
    def exchange(self) -> dict[int, np.ndarray]:
        """Move values along the plan at the current time (the consistent point); returns
        what each transfer moved."""
        moved, read = {}, {}
        units = self.units
        for n, (tr, get_refs, set_refs, n_moved, n_set) in enumerate(self._batches):
            got = read[n] = units[tr.src].get(get_refs)  # values, rates, extras
            units[tr.dst].set(set_refs, transfer_values(got, n_moved, n_set))
            moved[n] = got[: len(tr.src_refs)]
        self._last_exchange, self._last_read = moved, read
        self._fresh = True
        return moved

    def _make_batches(self) -> list[tuple[Transfer, list[int], list[int], int, int]]:
        """Per transfer: the references of its one getReal and one setReal, how many of the
        values read are set (values and rates) and how many inputs are set."""
        return [
            (tr, tuple(tr.get_refs), tuple(tr.set_refs), len(tr.src_refs) + len(tr.rate_src_refs), len(tr.set_refs))
            for tr in self.plan
        ]

    def _set_secant_rates(self, start_values: dict[int, np.ndarray], end_values: dict[int, np.ndarray], h: float) -> None:
        """For every transfer in ``end_values``: the secant rates over the step of the inputs
        that have a rate input, the mean over the step of those that have none."""
        for n, end in end_values.items():
            tr = self.plan[n]
            if tr.secant_dst_refs:
                self.units[tr.dst].set(tr.secant_dst_refs, (end - start_values[n])[tr.rate_index] / h)
            if tr.held_dst_refs:
                self.units[tr.dst].set(tr.held_dst_refs, 0.5 * (end + start_values[n])[tr.held_index])

    def exchange_after_step(self) -> None:
        """The ``jacobi-plain`` exchange: read every connected output first, then set the
        inputs (no output is re-read after its own inputs change); the same getReal and setReal
        per transfer as :meth:`exchange`."""
        units = self.units
        read = [units[tr.src].get(get_refs) for tr, get_refs, _set_refs, _n_moved, _n_set in self._batches]
        for (tr, _get_refs, set_refs, n_moved, n_set), got in zip(self._batches, read):
            units[tr.dst].set(set_refs, transfer_values(got, n_moved, n_set))
        self._last_exchange = {n: got[: len(b[0].src_refs)] for n, (b, got) in enumerate(zip(self._batches, read))}
        self._fresh = False  # the sample plan assumes a consistent-point exchange

    def communication_point(self, first: bool) -> Sample:
        """Exchange at the current communication point and return the sample there.

        Consistent-point schemes exchange first (outputs then match states and inputs);
        ``jacobi-plain`` records what the units output right after their step, as the
        generic masters do, then exchanges.
        """
        if self.scheme == "jacobi-plain" and not first:
            sample = self.sample()
            self.exchange_after_step()
            return sample
        self.exchange()
        return self.sample()

    # stepping --------------------------------------------------------------------------------
    def macro_step(self, h: float, t: float | None = None) -> str | None:
        """Advance every unit from t to t + h, starting from the communication point that the
        last exchange made. Returns the name of a unit that discarded the step (divergence),
        or None. ``t`` (default: the end of the previous step) lets a caller use exact
        communication times ``k h`` instead of a running sum."""
        t = self.t if t is None else t
        start_values = self._last_exchange
        self._fresh = False
        states = {n: u.get_state() for n, u in self.units.items()} if self.iterations else {}
        failed = self._pass(t, h, start_values, first=True)
        for _ in range(self.iterations):
            if failed:
                break
            end_values = self.exchange()  # consistent point at t + h of this pass
            for name, unit in self.units.items():
                unit.set_state(states[name])
            self.exchange()  # back at t: the same values as start_values
            self._set_secant_rates(start_values, end_values, h)
            failed = self._pass(t, h, start_values, first=False)
        self.t = t + h
        return failed

    def _pass(self, t: float, h: float, start_values: dict[int, np.ndarray], first: bool) -> str | None:
        if self.scheme != "gauss-seidel" or not first:
            for name in self.system.step_order:
                if not self.units[name].do_step(t, h):
                    return name
            return None
        # Gauss-Seidel: after a unit has stepped, its outputs at t + h are made consistent
        # with what the units stepped before it now output (its direct feedthrough), and the
        # units still to step get the secant rates of those outputs over the step.
        # The outputs read after a unit's step are kept: its inputs do not change again in
        # this pass, so they are what it still outputs when a later unit takes them. The
        # last unit's inputs are set with defer=True: the exchange that follows sets them again.
        # A unit takes the whole transfer the exchange will set (values and rates), so that the
        # exchange finds it set already and its outputs read (no call for either).
        got: dict[int, np.ndarray] = {}
        for name, unit, takes, reads, defer, means in self._gs_schedule:
            for n, refs, index in means:  # inputs without a rate input: the mean of the source's path
                unit.set(refs, 0.5 * (start_values[n][index] + got[n][index]))
            if not unit.do_step(t, h):
                return name
            for n, set_refs, n_moved, n_set in takes:
                unit.set(set_refs, transfer_values(got[n], n_moved, n_set), defer=defer)
            for n, get_refs, n_src, secant in reads:
                # read what the next exchange reads (the unit may answer it without a call)
                got[n] = unit.get(get_refs)
                end = got[n][:n_src]
                if secant is not None:  # as _set_secant_rates
                    dst, refs, rate_index = secant
                    dst.set(refs, (end - start_values[n])[rate_index] / h)
        return None

    def _make_gs_schedule(self) -> list[tuple[str, FmuUnit, list, list, bool, list]]:
        """Per unit in step order, what the Gauss-Seidel pass does after its step: the inputs
        it takes from units stepped before it (transfer, references), the outputs read for
        the units still to step (transfer, references of the exchange's getReal, how many
        are the transfer's values, and the secant-rate inputs they feed), whether the
        inputs may be deferred (the last unit: the exchange that follows sets them again), and
        the inputs without a rate input that it takes from units stepped before it (transfer,
        references, index into the values): it steps with the mean of their path over the step,
        a second-order hold for an FMU that holds its inputs (a user's controller without
        ``acc_rate``/``gap_rate``; docs/own_controller.md)."""
        order = self.system.step_order
        schedule = []
        for i, name in enumerate(order):
            before = set(order[:i])
            takes, means, reads = [], [], []
            for n, (tr, _get_refs, set_refs, n_moved, n_set) in enumerate(self._batches):
                if tr.dst == name and tr.src in before:
                    takes.append((n, set_refs, n_moved, n_set))
                    if tr.held_dst_refs:
                        means.append((n, tuple(tr.held_dst_refs), np.array(tr.held_index, dtype=np.intp)))
            for n, (tr, get_refs, _set_refs, _n_moved, _n_set) in enumerate(self._batches):
                if tr.src == name and tr.dst != name and tr.dst not in before:
                    secant = None
                    if tr.secant_dst_refs:
                        secant = (self.units[tr.dst], tuple(tr.secant_dst_refs), np.array(tr.rate_index, dtype=np.intp))
                    reads.append((n, get_refs, len(tr.src_refs), secant))
            schedule.append((name, self.units[name], takes, reads, i == len(order) - 1, means))
        return schedule

    # sampling --------------------------------------------------------------------------------
    def _sample_channels(self) -> dict[str, tuple[str, list[int]]]:
        channels = {k: ("vehicle", refs) for k, refs in self._vehicle_refs.items()}
        channels["voltage"] = ("controller", self._voltage_refs)
        channels["girder"] = ("guideway", self._girder_refs)
        return channels

    def _plan_sample(self) -> tuple[dict[str, list[int]], dict[str, np.ndarray]]:
        """Which sampled outputs the exchange reads anyway (and no later input of the same
        exchange can change, by the declared dependencies), which it can read along with a
        transfer's getReal (``extra_refs``, added to the plan here), and which to read.

        Returns the references to read per unit and, per channel, the positions of its
        values in ``[what the getReal of transfer 0, 1, ... read, then the direct reads]``.
        """
        deps = {name: u.direct_dependencies() for name, u in self.units.items()}
        inputs = {
            name: {v.valueReference for v in u.variables.values() if v.causality == "input"} for name, u in self.units.items()
        }
        names = {name: {v.valueReference: v.name for v in u.variables.values()} for name, u in self.units.items()}
        changed_after = []  # per transfer: inputs of its source that the rest of the exchange sets
        for n, tr in enumerate(self.plan):
            changed: set[int] = set()
            for later in self.plan[n + 1 :]:
                if later.dst == tr.src:
                    changed |= set(later.set_refs) | set(later.secant_dst_refs)
            changed_after.append(changed)

        def readable(n: int, ref: int) -> bool:
            unit = self.units[self.plan[n].src]
            d = deps[self.plan[n].src].get(names[self.plan[n].src][ref])
            d_refs = inputs[self.plan[n].src] if d is None else {unit.variables[name].valueReference for name in d}
            return not (d_refs & changed_after[n])

        available: dict[tuple[str, int], tuple[int | str, int]] = {}
        for n, tr in enumerate(self.plan):
            for k, ref in enumerate(tr.src_refs + tr.rate_src_refs):
                if readable(n, ref):
                    available.setdefault((tr.src, ref), (n, k))
        direct: dict[str, list[int]] = {}
        for unit, refs in self._sample_channels().values():
            for ref in refs:
                if (unit, ref) in available:
                    continue
                for n in reversed(range(len(self.plan))):
                    tr = self.plan[n]
                    if tr.src == unit and readable(n, ref):
                        available[(unit, ref)] = (n, len(tr.get_refs))
                        tr.extra_refs.append(ref)
                        break
                else:
                    available[(unit, ref)] = (unit, len(direct.setdefault(unit, [])))
                    direct[unit].append(ref)
        offsets: dict[int | str, int] = {}
        offset = 0
        for n, tr in enumerate(self.plan):
            offsets[n], offset = offset, offset + len(tr.get_refs)
        for unit, refs in direct.items():
            offsets[unit], offset = offset, offset + len(refs)
        where = {
            key: np.array([offsets[available[(unit, r)][0]] + available[(unit, r)][1] for r in refs], dtype=np.intp)
            for key, (unit, refs) in self._sample_channels().items()
        }
        return direct, where

    def sample(self) -> Sample:
        if self._fresh:  # right after an exchange: take what it read, read only the rest
            direct, where = self._sample_plan
            pool = np.concatenate(
                [self._last_read[n] for n in range(len(self.plan))]
                + [self.units[unit].get(refs) for unit, refs in direct.items() if refs]
            )
            values = {key: pool.take(idx) for key, idx in where.items()}
        else:
            values = {key: self.units[unit].get(refs) for key, (unit, refs) in self._sample_channels().items()}
        girder = values["girder"]
        return Sample(
            airgap=values["airgap"],
            force=values["force"],
            sensor_gap=values["sensor_gap"],
            sensor_acc=values["sensor_acc"],
            carbody_acc=float(values["carbody_acc"][0]),
            carbody_pitch_acc=float(values["carbody_pitch_acc"][0]),
            bogie_acc=values["bogie_acc"],
            current=values["current"],
            voltage=values["voltage"],
            deflection_mid=float(girder[0]),
            moment_mid=float(girder[1]),
        )


def run_cosim(
    scenario: Scenario,
    progress: bool | None = None,
    scheme: str | None = None,
    macro_step_s: float | None = None,
    iterations: int | None = None,
    system: SystemDescription | None = None,
) -> RunResult:
    """Co-simulate ``scenario`` with the three FMUs; same outputs as the monolithic engine."""
    from tqdm import tqdm

    cfg = scenario.values["cosim"]
    scheme = scheme or cfg["scheme"]
    h = macro_step_s or cfg["macro_step_s"]
    iterations = cfg["iterations"] if iterations is None else iterations
    system = system or system_for_scenario(scenario)
    n = scenario.steps_of(h)
    t_wall = _time.perf_counter()
    x_start, speed = scenario.start_x_m, scenario.speed_m_s  # derived once, not per step
    z0 = scenario.vehicle_params().nominal_gap_m
    cosim = CoSimulation(system, scheme=scheme, iterations=iterations)
    recorder = Recorder(n + 1)
    divergence: Divergence | None = None
    interrupted = False
    try:
        with (
            stop_requests() as stop_requested,
            tqdm(
                total=n,
                desc=f"cosim {scenario.name}",
                unit="step",
                disable=(None if progress is None else not progress),
                mininterval=0.5,
                leave=False,
            ) as bar,
        ):
            cosim.start(0.0)  # a Ctrl-C from here on stops between macro steps (orchestrator.interrupt)
            for step in range(n + 1):
                t = step * h
                sample = cosim.communication_point(first=step == 0)
                recorder.add(t, sample)
                divergence = find_divergence(t, sample, np.zeros(1), scenario, x_start + speed * t, z0)
                if divergence is not None or step == n:
                    break
                if stop_requested():
                    interrupted = True
                    break
                failed = cosim.macro_step(h, t)
                if failed:  # record the state the failing step left, then stop
                    t1 = t + h
                    last = cosim.communication_point(first=False)
                    recorder.add(t1, last)
                    x_car = x_start + speed * t1
                    divergence = find_divergence(t1, last, np.zeros(1), scenario, x_car, z0) or Divergence(
                        t1, x_car, t1 * speed, f"{failed} discarded the step"
                    )
                    break
                if step % 100 == 99:
                    bar.update(100)
    finally:
        cosim.free()
    return RunResult(
        scenario=scenario,
        engine=f"cosim-{scheme}" + (f"-it{iterations}" if iterations else ""),
        time=recorder.time[: recorder.n].copy(),
        channels=recorder.channels(),
        wall_time_s=_time.perf_counter() - t_wall,
        divergence=divergence,
        extra={
            "macro_step_s": h,
            "scheme": scheme,
            "iterations": iterations,
            "fmus": system.fmus,
            "fmu_guids": {name: unit.md.guid for name, unit in cosim.units.items()},
        },
        interrupted=interrupted,
    )
