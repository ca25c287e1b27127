"""The three FMUs: validity, agreement with their model modules, state rollback, bad
parameters, and loading together in one process (fmpy FMU2Slave, pythonfmu binaries)."""

from __future__ import annotations

import ast
import ctypes
import os
import re
import subprocess
import sys
import textwrap
import time
import venv
from pathlib import Path
from xml.etree import ElementTree as ET
from zipfile import ZipFile

import numpy as np
import pytest
from fmpy import read_model_description
from fmpy.fmi1 import FMICallException
from fmpy.fmi2 import (
    FMU2Slave,
    fmi2CallbackAllocateMemoryTYPE,
    fmi2CallbackFreeMemoryTYPE,
    fmi2CallbackFunctions,
    fmi2CallbackLoggerTYPE,
)
from fmpy.validation import validate_fmu

from fmus import build
from fmus.controller import maglev_controller_model as ctl
from fmus.guideway import maglev_guideway_model as gw
from fmus.vehicle import maglev_vehicle_model as veh
from orchestrator.fmu_unit import unpack_fmu

ROOT = Path(__file__).resolve().parents[1]
DT = 1e-3
N_STEPS = 50
LOG: list[tuple[str, int, str, str]] = []  # (instance, status, category, message)


def _logger(env, instance, status, category, message) -> None:  # noqa: ANN001 - ctypes callback
    decode = lambda b: b.decode("utf-8", "replace") if b else ""  # noqa: E731
    LOG.append((decode(instance), status, decode(category), decode(message)))


def _callbacks() -> fmi2CallbackFunctions:
    """fmpy callbacks that capture log messages (the proxy expands printf arguments)."""
    from fmpy.logging import addLoggerProxy

    libc = ctypes.CDLL(None)
    libc.calloc.restype = ctypes.c_void_p
    cb = fmi2CallbackFunctions()
    cb.logger = fmi2CallbackLoggerTYPE(_logger)
    cb.allocateMemory = fmi2CallbackAllocateMemoryTYPE(libc.calloc)
    cb.freeMemory = fmi2CallbackFreeMemoryTYPE(libc.free)
    addLoggerProxy(ctypes.byref(cb))
    return cb


CALLBACKS = _callbacks()


class Fmu:
    """A started FMU instance addressed by variable names."""

    def __init__(self, path: Path, unzipdir: str, name: str, params: dict | None = None, start: float = 0.0) -> None:
        md = read_model_description(str(path))
        self.variables = {v.name: v for v in md.modelVariables}
        self.slave = FMU2Slave(
            guid=md.guid, unzipDirectory=unzipdir, modelIdentifier=md.coSimulation.modelIdentifier, instanceName=name
        )
        self.slave.instantiate(callbacks=CALLBACKS, loggingOn=True)
        self.slave.setupExperiment(startTime=start)
        self.slave.enterInitializationMode()
        self.set(params or {})
        self.slave.exitInitializationMode()
        self.t = start

    def set(self, values: dict) -> None:
        for name, value in values.items():
            v = self.variables[name]
            if v.type == "Real":
                self.slave.setReal([v.valueReference], [float(value)])
            elif v.type == "Integer":
                self.slave.setInteger([v.valueReference], [int(value)])
            elif v.type == "Boolean":
                self.slave.setBoolean([v.valueReference], [bool(value)])
            else:
                self.slave.setString([v.valueReference], [str(value)])

    def set_array(self, name: str, values: np.ndarray) -> None:
        vrs = [self.variables[f"{name}[{i + 1}]"].valueReference for i in range(len(values))]
        self.slave.setReal(vrs, [float(x) for x in values])

    def get(self, name: str, n: int | None = None) -> np.ndarray | float:
        if n is None:
            return self.slave.getReal([self.variables[name].valueReference])[0]
        return np.array(self.slave.getReal([self.variables[f"{name}[{i + 1}]"].valueReference for i in range(n)]))

    def step(self, dt: float = DT) -> None:
        self.slave.doStep(self.t, dt)
        self.t += dt

    def free(self) -> None:
        self.slave.terminate()
        self.slave.freeInstance()


@pytest.fixture(scope="session")
def fmus(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """Build the three FMUs once (in a subprocess, via ensure_fmus)."""
    return build.ensure_fmus(tmp_path_factory.mktemp("fmus"))


@pytest.fixture(scope="session")
def unzipped(fmus: dict[str, Path]) -> dict[str, str]:
    return {key: unpack_fmu(path) for key, path in fmus.items()}


def make(fmus: dict[str, Path], unzipped: dict[str, str], key: str, params: dict | None = None, name: str = "") -> Fmu:
    return Fmu(fmus[key], unzipped[key], name or key, params)


def close(actual: np.ndarray, expected: np.ndarray, rel: float = 1e-9) -> bool:
    scale = max(float(np.max(np.abs(expected))), 1e-30)
    return bool(np.max(np.abs(np.asarray(actual) - expected)) <= rel * scale)


# --- validity and structure -------------------------------------------------------------
@pytest.mark.parametrize("key", ["vehicle", "guideway", "controller"])
def test_fmpy_validate_passes(fmus: dict[str, Path], key: str) -> None:
    assert validate_fmu(str(fmus[key])) == []


def _structure(path: Path) -> tuple[dict[str, list[str]], dict[str, list[str]], dict[str, str]]:
    """(Outputs deps, InitialUnknowns deps, units) by variable name, read from the XML."""
    root = ET.fromstring(ZipFile(path).read("modelDescription.xml"))
    svs = list(root.find("ModelVariables"))
    names = [sv.get("name") for sv in svs]
    units = {sv.get("name"): sv[0].get("unit", "") for sv in svs}

    def deps(tag: str) -> dict[str, list[str]]:
        out = {}
        for u in root.find("ModelStructure").find(tag):
            out[names[int(u.get("index")) - 1]] = [names[int(i) - 1] for i in u.get("dependencies", "").split()]
        return out

    return deps("Outputs"), deps("InitialUnknowns"), units


def test_model_structure_declares_true_feedthrough(fmus: dict[str, Path]) -> None:
    out, init, units = _structure(fmus["controller"])
    assert out["voltage[3]"] == ["acc[3]"] and units["voltage[3]"] == "V"
    assert "acc[3]" in init["voltage[3]"] and "k1" in init["voltage[3]"]
    out, _, units = _structure(fmus["guideway"])
    assert out and all(d == [] for d in out.values())
    assert units["w_magnet[1]"] == "m" and units["moment_mid"] == "N.m"
    out, _, units = _structure(fmus["vehicle"])
    assert out["force[5]"] == out["airgap[5]"] == ["w_magnet[5]"]
    assert out["gap[2]"] == ["w_sensor[2]"]
    assert out["acc[1]"] == out["bogie_acc[1]"] == [f"w_magnet[{k}]" for k in range(1, 5)]
    assert out["carbody_acc"] == [] and out["current[1]"] == [] and out["x_magnet[16]"] == []
    inputs = {d for deps in out.values() for d in deps}
    assert len(inputs) == 88  # 64 inputs with their rates, and the 24 previews of the surface
    # the rate outputs are secants of a lookahead that integrates the whole vehicle: every input
    assert set(out["force_rate[3]"]) == set(out["acc_rate[8]"]) == set(out["gap_rate[1]"]) == inputs
    assert units["force[1]"] == "N" and units["acc[1]"] == "m/s2" and units["acc_rate[1]"] == "m/s3"
    out, _, _ = _structure(fmus["controller"])
    assert out["voltage_rate[3]"] == ["acc[3]", "gap[3]", "acc_rate[3]", "gap_rate[3]"]


def test_vehicle_dependencies_match_numerical_feedthrough(fmus: dict[str, Path], unzipped: dict[str, str]) -> None:
    """Perturb each input and see which outputs move at once: exactly the declared ones."""
    declared, _, _ = _structure(fmus["vehicle"])
    f = make(fmus, unzipped, "vehicle")
    try:
        f.set_array("w_magnet", 1e-4 * np.arange(1, 17))  # off equilibrium so no derivative vanishes
        f.set_array("voltage", np.linspace(-5, 5, 8))
        f.step()
        outputs = [n for n, v in f.variables.items() if v.causality == "output" and v.type == "Real"]
        inputs = [n for n, v in f.variables.items() if v.causality == "input"]
        vrs = [f.variables[n].valueReference for n in outputs]
        base = np.array(f.slave.getReal(vrs))
        observed: dict[str, set[str]] = {n: set() for n in outputs}
        for name in inputs:
            old = f.get(name)
            f.set({name: old + 1e-4})
            moved = np.abs(np.array(f.slave.getReal(vrs)) - base) > 1e-12 * (1 + np.abs(base))
            f.set({name: old})
            for o in np.flatnonzero(moved):
                observed[outputs[o]].add(name)
        rates = ("gap_rate", "force_rate", "acc_rate")
        for name in outputs:
            if name.startswith(rates):  # secants of the lookahead: declared on every input
                assert observed[name] and observed[name] <= set(declared[name]), name
            elif name == "contact_magnet":  # a magnet's number: it changes only when a gap closes
                assert not observed[name], name
            else:
                assert observed[name] == set(declared[name]), name
        # the lookahead reaches the voltage and the surface of the magnet's own circuit
        assert {"voltage[2]", "w_magnet[3]", "wdot_magnet[3]", "w_sensor[2]", "wdot_sensor[2]"} <= observed["force_rate[3]"]
    finally:
        f.free()


def test_guideway_default_geometry_is_the_vehicle_geometry(fmus: dict[str, Path], unzipped: dict[str, str]) -> None:
    v = make(fmus, unzipped, "vehicle")
    g = make(fmus, unzipped, "guideway")
    try:
        assert np.array_equal(v.get("x_magnet", 16), g.get("x_magnet", 16))
        assert np.array_equal(v.get("x_sensor", 8), g.get("x_sensor", 8))
        m = veh.VehicleParams().matrices
        assert np.allclose(g.get("x_magnet", 16) - g.get("x_magnet", 16).mean(), m.magnet_x_m, atol=1e-12)
    finally:
        v.free()
        g.free()


# --- each FMU against its model module ----------------------------------------------------
def _vehicle_inputs(n: int) -> veh.VehicleInputs:
    t = n * DT
    k = np.arange(16)
    c = np.arange(8)
    return veh.VehicleInputs(
        voltage=5.0 * np.sin(40 * t + c),  # open loop: small enough to stay clear of the rail
        w_magnet=2e-4 * np.sin(30 * t + 0.3 * k),
        wdot_magnet=6e-3 * np.cos(30 * t + 0.3 * k),
        w_sensor=2e-4 * np.sin(30 * t + 0.5 * c),
        wdot_sensor=6e-3 * np.cos(30 * t + 0.5 * c),
    )


@pytest.mark.parametrize("em", ["nonlinear", "linear"])
@pytest.mark.parametrize("rates", ["secant", "derivative"])
def test_vehicle_fmu_matches_model(fmus: dict[str, Path], unzipped: dict[str, str], em: str, rates: str) -> None:
    """Every output against the model module; the rate outputs as the secants over the step
    ahead (the model integrated a step on with the inputs as lines) or as the derivatives."""
    p = veh.VehicleParams(em_model=em)
    f = make(fmus, unzipped, "vehicle", {"em_model": em, "x_car0": 12.5, "speed": 50.0, "rate_outputs": rates})
    y = np.zeros(veh.STATE_SIZE)
    try:
        for n in range(N_STEPS):
            u = _vehicle_inputs(n)
            for name in ("voltage", "voltage_rate", "w_magnet", "wdot_magnet", "w_sensor", "wdot_sensor"):
                f.set_array(name, getattr(u, name))
            r = veh.respond(y, u.w_magnet, u.w_sensor, u.wdot_sensor, p)
            _, qd, di = veh.split_state(y)
            if rates == "derivative":
                didt = veh.current_rate(di, r.sensor_gap, r.sensor_gap_rate, u.voltage, p)
                force_rate = veh.magnet_force_rate(di, didt, r.magnet_gap, p.matrices.magnet @ qd - u.wdot_magnet, p)
                gap_rate = r.sensor_gap_rate
                acc_rate = p.matrices.sensor @ veh.acceleration_rate(y, r.qdd, force_rate, p)
            else:
                end = veh.VehicleInputs(
                    voltage=u.voltage + u.voltage_rate * DT,
                    w_magnet=u.w_magnet + u.wdot_magnet * DT,
                    wdot_magnet=u.wdot_magnet,
                    w_sensor=u.w_sensor + u.wdot_sensor * DT,
                    wdot_sensor=u.wdot_sensor,
                )
                r1 = veh.respond(veh.advance(y, u, DT, p), end.w_magnet, end.w_sensor, end.wdot_sensor, p)
                force_rate = (r1.force - r.force) / DT
                gap_rate = (r1.sensor_gap - r.sensor_gap) / DT
                acc_rate = (r1.sensor_acc - r.sensor_acc) / DT
            assert close(f.get("force", 16), r.force)
            assert close(f.get("force_rate", 16), force_rate, 1e-7)
            assert close(f.get("airgap", 16), r.magnet_gap)
            assert close(f.get("gap", 8), r.sensor_gap)
            assert close(f.get("gap_rate", 8), gap_rate, 1e-7)
            assert close(f.get("acc", 8), r.sensor_acc)
            assert close(f.get("acc_rate", 8), acc_rate, 1e-7)
            assert close(f.get("bogie_acc", 4), r.qdd[2:6])
            assert close(f.get("carbody_acc"), r.qdd[0]) and close(f.get("carbody_pitch_acc"), r.qdd[1])
            assert close(f.get("current", 8), di)
            assert close(f.get("x_magnet", 16), 12.5 + 50.0 * n * DT + p.matrices.magnet_x_m)
            f.step()
            y = veh.advance(y, u, DT, p)
        assert np.max(np.abs(y[veh.N_DOF : 2 * veh.N_DOF])) > 1e-4  # the inputs did move the vehicle
    finally:
        f.free()


def test_vehicle_acceleration_rate_is_the_derivative_of_the_accelerations() -> None:
    """The jerk of ``acceleration_rate`` against central differences of ``respond`` along
    the vehicle's own path (voltages and surface held), linear and nonlinear."""
    for em in ("nonlinear", "linear"):
        p = veh.VehicleParams(em_model=em)
        u = _vehicle_inputs(7)
        u = veh.VehicleInputs(voltage=u.voltage, w_magnet=u.w_magnet, w_sensor=u.w_sensor)  # held: no surface rate
        y = veh.advance(np.zeros(veh.STATE_SIZE), u, 0.02, p, 20)  # a state off equilibrium
        r = veh.respond(y, u.w_magnet, u.w_sensor, u.wdot_sensor, p)
        _, qd, di = veh.split_state(y)
        didt = veh.current_rate(di, r.sensor_gap, r.sensor_gap_rate, u.voltage, p)
        force_rate = veh.magnet_force_rate(di, didt, r.magnet_gap, p.matrices.magnet @ qd, p)
        jerk = veh.acceleration_rate(y, r.qdd, force_rate, p)
        h = 1e-6
        ahead, behind = (veh.respond(veh.advance(y, u, d, p), u.w_magnet, u.w_sensor, u.wdot_sensor, p) for d in (h, -h))
        assert close(jerk, (ahead.qdd - behind.qdd) / (2 * h), 1e-6), em
        assert np.abs(jerk).max() > 1.0  # not trivially zero


def test_guideway_fmu_matches_model(fmus: dict[str, Path], unzipped: dict[str, str]) -> None:
    p = gw.GuidewayParams(n_spans=2, monitor_span=1, n_modes=4)
    x, z, scale = gw.standard_profile("KIMM03")
    irr = gw.Irregularity(x, z, scale=scale * 0.7, fade_in_m=5.0)
    speed, x_car0 = 80.0, 27.0  # loads on both spans, mostly on span 2
    rel = veh.VehicleParams().matrices
    f = make(
        fmus,
        unzipped,
        "guideway",
        {"n_spans": 2, "monitor_span": 2, "n_modes": 4, "profile": "KIMM03", "profile_scale": 0.7, "fade_in_length": 5.0}
        | {"speed": speed, "x_car0": x_car0},
    )
    q = np.zeros(p.state_shape)
    qd = np.zeros(p.state_shape)
    f0 = veh.VehicleParams().static_magnet_force_n
    last_force = last_rate = np.zeros(16)  # the load line of the last step
    try:
        for n in range(N_STEPS):
            t = n * DT
            force = f0 * (1 + 0.2 * np.sin(50 * t + np.arange(16)))
            force_rate = f0 * 0.2 * 50 * np.cos(50 * t + np.arange(16))
            f.set_array("force", force)
            f.set_array("force_rate", force_rate)
            xc = x_car0 + speed * t
            points = np.concatenate((rel.magnet_x_m, rel.sensor_x_m))
            s = gw.surface(gw.modal_points(xc + points, p), xc + points, q, qd, speed, irr)
            assert close(f.get("w_magnet", 16), s.w[:16]) and close(f.get("w_sensor", 8), s.w[16:])
            if n:
                # the surface over the next two steps, the girders loaded as in the last step
                w, qq, qqd = s.w, q, qd
                for k, suffix in ((0, ""), (1, "_step2")):
                    load = last_force + last_rate * ((k + 1) * DT)
                    qq, qqd = gw.advance(qq, qqd, xc + k * speed * DT + rel.magnet_x_m, speed, load, last_rate, DT, p)
                    x_end = xc + (k + 1) * speed * DT + points
                    w_end = gw.surface(gw.modal_points(x_end, p), x_end, qq, qqd, speed, irr).w
                    rate = (w_end - w) / DT
                    assert close(f.get(f"wdot_magnet{suffix}", 16), rate[:16], 1e-7), suffix
                    assert close(f.get(f"wdot_sensor{suffix}", 8), rate[16:], 1e-7), suffix
                    w = w_end
                assert close(f.get("deflection_mid"), gw.midspan_deflection(q, p))
                assert close(f.get("moment_mid"), gw.midspan_moment(q, p))
            f.step()
            q, qd = gw.advance(q, qd, xc + rel.magnet_x_m, speed, force, force_rate, DT, p)
            last_force, last_rate = force, force_rate
        assert gw.midspan_deflection(q, p) > 1e-4  # the loads did bend span 2 (0-based 1)
    finally:
        f.free()


@pytest.mark.parametrize("rates", ["secant", "derivative"])
def test_controller_fmu_matches_model_for_any_step(fmus: dict[str, Path], unzipped: dict[str, str], rates: str) -> None:
    """Voltage and voltage_rate against the model for steps of varying size: the rate as the
    secant over the next step (of the size of the last one) or as ``C (A x + B y) + D ydot``."""
    ss = ctl.utm01_matrices(ctl.ControllerParams(k2=400.0))
    f = make(fmus, unzipped, "controller", {"k2": 400.0, "rate_outputs": rates})
    x = np.zeros((8, 5))
    steps = [DT, DT / 2, 2 * DT] * (N_STEPS // 3)
    try:
        t, last = 0.0, DT  # the step the FMU expects before its first: the DefaultExperiment's
        for h in steps:
            c = np.arange(8)
            acc, gap = 2.0 * np.sin(20 * t + c), 1e-3 * np.cos(15 * t + c)
            acc_rate, gap_rate = 40.0 * np.cos(20 * t + c), -15e-3 * np.sin(15 * t + c)
            for name, value in (("acc", acc), ("gap", gap), ("acc_rate", acc_rate), ("gap_rate", gap_rate)):
                f.set_array(name, value)
            y, ydot = ctl.measurements(acc, gap), ctl.measurements(acc_rate, gap_rate)
            v = ctl.voltage(x, y, ss)
            assert close(f.get("voltage", 8), v)
            if rates == "secant":
                ahead = ctl.voltage(ctl.advance(x, y, ydot, ctl.discretise(ss, last)), y + ydot * last, ss)
                assert close(f.get("voltage_rate", 8), (ahead - v) / last, 1e-7)
            else:
                assert close(f.get("voltage_rate", 8), ctl.voltage(ctl.derivatives(x, y, ss), ydot, ss))
            f.step(h)
            x = ctl.advance(x, y, ydot, ctl.discretise(ss, h))
            t, last = t + h, h
        assert np.max(np.abs(x)) > 1e-3
    finally:
        f.free()


# --- state rollback -----------------------------------------------------------------------------
def _run(f: Fmu, key: str, n: int, outputs: list[tuple[str, int | None]]) -> np.ndarray:
    """Set deterministic inputs, step n times and return the outputs after each step."""
    rows = []
    for i in range(n):
        k = np.arange(16)
        if key == "vehicle":
            u = _vehicle_inputs(i)
            for name in ("voltage", "w_magnet", "wdot_magnet", "w_sensor", "wdot_sensor"):
                f.set_array(name, getattr(u, name))
        elif key == "guideway":
            f.set_array("force", 14e3 * (1 + 0.1 * np.sin(k + i)))
        else:
            f.set_array("acc", np.sin(np.arange(8) + i))
            f.set_array("gap", 1e-3 * np.cos(np.arange(8) + i))
        f.step()
        rows.append(np.concatenate([np.atleast_1d(f.get(name, size)) for name, size in outputs]))
    return np.array(rows)


OUTPUTS = {
    "vehicle": [("force", 16), ("acc", 8), ("current", 8), ("carbody_acc", None)],
    "guideway": [("w_magnet", 16), ("wdot_sensor", 8), ("moment_mid", None)],
    "controller": [("voltage", 8)],
}
START = {"vehicle": {}, "guideway": {"x_car0": 5.0}, "controller": {}}


@pytest.mark.parametrize("key", ["vehicle", "guideway", "controller"])
def test_state_get_set_and_serialise_round_trip(fmus: dict[str, Path], unzipped: dict[str, str], key: str) -> None:
    f = make(fmus, unzipped, key, START[key])
    try:
        _run(f, key, 5, OUTPUTS[key])
        t_saved = f.t
        state = f.slave.getFMUstate()
        first = _run(f, key, 10, OUTPUTS[key])
        f.slave.setFMUstate(state)
        f.t = t_saved
        again = _run(f, key, 10, OUTPUTS[key])
        assert np.array_equal(first, again)
        blob = f.slave.serializeFMUstate(state)
        f.slave.freeFMUstate(state)
        _run(f, key, 3, OUTPUTS[key])  # move on, then come back from the bytes
        restored = f.slave.deSerializeFMUstate(blob)
        f.slave.setFMUstate(restored)
        f.t = t_saved
        assert np.array_equal(first, _run(f, key, 10, OUTPUTS[key]))
        assert not np.array_equal(first[0], first[-1])  # the outputs did change over the steps
    finally:
        f.free()


# --- bad parameters ------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("key", "params", "expect"),
    [
        ("vehicle", {"z0": -0.001}, "nominal_gap_m"),
        ("vehicle", {"em_model": "quadratic"}, "em_model"),
        ("guideway", {"profile": "KIMM09"}, "KIMM09"),
        ("guideway", {"n_spans": 3, "monitor_span": 4}, "monitor_span"),
        ("vehicle", {"rate_outputs": "smooth"}, "rate_outputs"),
        ("controller", {"T4": 0.0}, "T4"),
    ],
)
def test_bad_parameter_is_rejected_with_a_log_line(
    fmus: dict[str, Path], unzipped: dict[str, str], key: str, params: dict, expect: str
) -> None:
    LOG.clear()
    name = f"bad_{key}"
    t0 = time.perf_counter()
    with pytest.raises(FMICallException) as err:
        make(fmus, unzipped, key, params, name=name)
    assert time.perf_counter() - t0 < 10.0
    assert "fmi2ExitInitializationMode" in str(err.value) and ("error" in str(err.value) or "fatal" in str(err.value))
    lines = [msg for inst, status, _, msg in LOG if inst == name and status >= 3]
    assert any("bad parameter" in m and expect in m for m in lines), LOG
    # the process and the other FMUs are still fine
    good = make(fmus, unzipped, key)
    good.step()
    good.free()


def test_contact_with_the_rail_stops_the_step(fmus: dict[str, Path], unzipped: dict[str, str]) -> None:
    f = make(fmus, unzipped, "vehicle", name="contact")
    LOG.clear()
    try:
        f.set_array("w_magnet", np.r_[np.zeros(5), 0.009, np.zeros(10)])  # rail 9 mm down at magnet 6
        with pytest.raises(FMICallException):
            f.step()
        assert f.slave.getReal([f.variables["contact_magnet"].valueReference]) == [6.0]
        assert any("magnet 6 (bogie 2) touched the rail" in m for *_, m in LOG), LOG
    finally:
        f.free()


# --- all three together --------------------------------------------------------------------
def test_three_fmus_in_one_process_coupled(fmus: dict[str, Path], unzipped: dict[str, str]) -> None:
    """Closed loop at rest on the rigid approach: everything stays in equilibrium, and each
    FMU imported its support module from an FMU's resources folder of its own kind and its
    model module from that file's stable copy (pythonfmu imports a module name once per
    process: another test may have loaded the same FMU from another folder first), never
    from the source tree."""
    v = make(fmus, unzipped, "vehicle", name="v")
    g = make(fmus, unzipped, "guideway", {"profile": "none"}, name="g")
    c = make(fmus, unzipped, "controller", name="c")
    try:
        for key in ("vehicle", "guideway", "controller"):
            support_file = Path(sys.modules[f"maglev_{key}_fmu_support"].__file__).resolve()
            resources = support_file.parent
            assert resources.name == "resources" and not support_file.is_relative_to(ROOT / "fmus")
            md = read_model_description(str(resources.parent / "modelDescription.xml"))
            assert md.coSimulation.modelIdentifier == read_model_description(str(fmus[key])).coSimulation.modelIdentifier
            # the model module: with numba, from its stable copy in the kernel cache
            # (support.import_model), else from resources; either way the file of an FMU of its kind
            model_file = Path(sys.modules[f"maglev_{key}_model"].__file__).resolve()
            if sys.modules[f"maglev_{key}_fmu_support"].JIT_ENABLED:
                assert model_file.parent.name.startswith(f"fmu-maglev_{key}_model-")
            else:
                assert model_file.parent.name == "resources"
            assert model_file.read_bytes() == (resources / model_file.name).read_bytes()
        f0 = veh.VehicleParams().static_magnet_force_n
        for _ in range(20):
            for name in ("w_magnet", "wdot_magnet"):
                v.set_array(name, g.get(name, 16))
            for name in ("w_sensor", "wdot_sensor"):
                v.set_array(name, g.get(name, 8))
            c.set_array("acc", v.get("acc", 8))
            c.set_array("gap", v.get("gap", 8))
            v.set_array("voltage", c.get("voltage", 8))
            g.set_array("force", v.get("force", 16))
            for f in (v, g, c):
                f.step()
        assert np.allclose(v.get("force", 16), f0, rtol=1e-12)
        assert np.allclose(c.get("voltage", 8), 0.0, atol=1e-12)
    finally:
        for f in (v, g, c):
            f.free()


# --- building -----------------------------------------------------------------------------------
def test_ensure_fmus_builds_only_when_stale(tmp_path: Path) -> None:
    paths = build.ensure_fmus(tmp_path)
    assert sorted(paths) == ["controller", "guideway", "vehicle"]
    assert [p.name for p in paths.values()] == ["maglev_vehicle.fmu", "maglev_guideway.fmu", "maglev_controller.fmu"]
    stamps = {k: p.stat().st_mtime_ns for k, p in paths.items()}
    assert {k: p.stat().st_mtime_ns for k, p in build.ensure_fmus(tmp_path).items()} == stamps
    os.utime(paths["controller"], (0, 0))  # older than its sources
    again = build.ensure_fmus(tmp_path)
    assert again["controller"].stat().st_mtime_ns > 0 and again["vehicle"].stat().st_mtime_ns == stamps["vehicle"]


def test_interface_doc_names_every_variable(fmus: dict[str, Path]) -> None:
    doc = (ROOT / "docs" / "interface.md").read_text()
    for path in fmus.values():
        for v in read_model_description(str(path)).modelVariables:
            base = re.sub(r"\[\d+\]$", "", v.name)
            assert f"`{base}" in doc, f"{path.name}: {v.name} is not documented in docs/interface.md"


# runs each FMU given on the command line for 10 steps; prints "N FMUs ran"
RUN_FMUS_SCRIPT = textwrap.dedent(
    """
    import sys
    import numpy as np
    from fmpy import extract, read_model_description
    from fmpy.fmi2 import FMU2Slave
    out = {}
    for path in sys.argv[1:]:
        md = read_model_description(path)
        s = FMU2Slave(guid=md.guid, unzipDirectory=extract(path),
                      modelIdentifier=md.coSimulation.modelIdentifier, instanceName=md.modelName)
        s.instantiate()
        s.setupExperiment(startTime=0.0)
        s.enterInitializationMode()
        s.exitInitializationMode()
        names = {v.name: v.valueReference for v in md.modelVariables}
        if md.modelName == "MaglevController":  # a gap error, so that something happens
            s.setReal([names["gap[%d]" % k] for k in range(1, 9)], [1e-3] * 8)
        for n in range(10):
            s.doStep(n * 1e-3, 1e-3)
        real_outputs = [v.valueReference for v in md.modelVariables if v.causality == "output" and v.type == "Real"]
        out[md.modelName] = s.getReal(real_outputs)
    assert all(np.all(np.isfinite(v)) for v in out.values())
    print(len(out), "FMUs ran")
    """
)
BARE_SCRIPT = (
    textwrap.dedent(
        """
        import sys
        try:
            import fmus  # noqa: F401
            sys.exit("the project is importable: not a bare environment")
        except ImportError:
            pass
        """
    )
    + RUN_FMUS_SCRIPT
)


@pytest.mark.slow
def test_fmus_run_without_the_project_installed(fmus: dict[str, Path], tmp_path: Path) -> None:
    """A fresh venv with only numpy, scipy, fmpy and pythonfmu (pip may use its cache).

    Set MAGLEV_BARE_PYTHON to the interpreter of such a venv to skip creating one."""
    python = os.environ.get("MAGLEV_BARE_PYTHON")
    if not python:
        env_dir = tmp_path / "bare"
        python = str(env_dir / "bin" / "python")
        try:
            venv.create(env_dir, with_pip=True)
            pip = [python, "-m", "pip", "install", "-q", "numpy", "scipy", "fmpy", "pythonfmu"]
            subprocess.run(pip, check=True, capture_output=True, timeout=300)
        except (subprocess.SubprocessError, OSError) as exc:
            pytest.skip(f"cannot create a bare venv here: {exc}")
    script = tmp_path / "run_bare.py"
    script.write_text(BARE_SCRIPT)
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    proc = subprocess.run(
        [python, str(script), *map(str, fmus.values())],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, f"exit {proc.returncode}\nstdout: {proc.stdout[-2000:]}\nstderr: {proc.stderr[-3000:]}"
    assert "3 FMUs ran" in proc.stdout


def test_maglev_build_command_builds_valid_fmus(tmp_path: Path) -> None:
    # a subprocess, so that this process's sys.modules stay clean of the build's imports
    cmd = [sys.executable, "-m", "orchestrator.cli", "build", "--out", str(tmp_path), "--only", "controller"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr
    assert "valid" in proc.stdout and (tmp_path / "maglev_controller.fmu").is_file()
    assert not (tmp_path / "maglev_vehicle.fmu").exists()


def test_build_in_process_leaves_no_modules_behind(tmp_path: Path) -> None:
    before = set(sys.modules)
    path = build.build_fmu("controller", tmp_path)
    assert validate_fmu(str(path)) == []
    assert not {"maglev_controller_fmu", "maglev_controller_model", "maglev_controller_fmu_support"} & (set(sys.modules) - before)


def test_staging_renames_the_support_import_and_rejects_other_project_imports() -> None:
    text = "import fmus.maglev_fmu_support as support\n    from fmus.maglev_fmu_support import voltage\n"
    staged = build.stage_source(text, "maglev_x_fmu_support")
    assert staged == "import maglev_x_fmu_support as support\n    from maglev_x_fmu_support import voltage\n"
    for bad in ("import fmus.maglev_fmu_support\n", "from fmus import maglev_fmu_support\n", "import fmus.build as b\n"):
        with pytest.raises(ValueError, match="cannot import the project"):
            build.stage_source(bad, "maglev_x_fmu_support")


def test_each_fmu_ships_the_support_module_under_its_own_name(fmus: dict[str, Path]) -> None:
    support = (ROOT / "fmus" / "maglev_fmu_support.py").read_bytes()
    for key, path in fmus.items():
        name = build.SPECS[key].support_module
        with ZipFile(path) as z:
            assert z.read(f"resources/{name}.py") == support
            ours = [n for n in z.namelist() if n.startswith("resources/") and n.endswith(".py") and "/pythonfmu/" not in n]
            assert len(ours) == 3, ours  # wrapper, model, support
            for item in ours:  # none imports the project (an FMU must run without it)
                tree = ast.parse(z.read(item))
                imported = [a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names]
                imported += [n.module or "" for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)]
                assert not [m for m in imported if m.split(".")[0] == "fmus"], item
            assert f"import {name} as support" in z.read(f"resources/{build.SPECS[key].script.name}").decode()
    assert len({build.SPECS[key].support_module for key in build.SPECS}) == len(build.SPECS)


TWO_VERSIONS_SCRIPT = RUN_FMUS_SCRIPT + textwrap.dedent(
    """
    for key in ("vehicle", "controller"):
        print(key, getattr(sys.modules["maglev_%s_fmu_support" % key], "VERSION_MARK", "repo"))
    """
)


def test_fmus_built_from_different_support_versions_load_in_one_process(fmus: dict[str, Path], tmp_path: Path) -> None:
    """A controller FMU built from a changed support module runs next to the vehicle FMU,
    and each imports its own copy (the point of the per-FMU names, pythonfmu issue 228)."""
    patched = tmp_path / "maglev_fmu_support.py"
    patched.write_text((ROOT / "fmus" / "maglev_fmu_support.py").read_text() + '\nVERSION_MARK = "patched"\n')
    code = "import pathlib, sys; from fmus import build; build.SUPPORT = pathlib.Path(sys.argv[1]); "
    code += "build.build_fmu('controller', pathlib.Path(sys.argv[2]))"
    subprocess.run([sys.executable, "-c", code, str(patched), str(tmp_path)], check=True, cwd=ROOT, timeout=300)
    script = tmp_path / "two_versions.py"
    script.write_text(TWO_VERSIONS_SCRIPT)
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    cmd = [sys.executable, str(script), str(fmus["vehicle"]), str(tmp_path / "maglev_controller.fmu")]
    proc = subprocess.run(cmd, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.split() == ["2", "FMUs", "ran", "vehicle", "repo", "controller", "patched"]


@pytest.mark.parametrize("em", ["linear", "nonlinear"])
def test_magnet_force_rate_is_the_time_derivative_of_the_force(em: str) -> None:
    p = veh.VehicleParams(em_model=em)
    rng = np.random.default_rng(7)
    di, didt = rng.normal(size=8), 10 * rng.normal(size=8)
    dz, dzdot = 1e-3 * rng.normal(size=16), 1e-2 * rng.normal(size=16)
    h = 1e-6
    numeric = (veh.magnet_force(di + h * didt, dz + h * dzdot, p) - veh.magnet_force(di - h * didt, dz - h * dzdot, p)) / (2 * h)
    assert close(veh.magnet_force_rate(di, didt, dz, dzdot, p), numeric, rel=1e-8)
