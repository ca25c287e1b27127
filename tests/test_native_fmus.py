"""The native FMUs (compiled C, no Python inside): the same interface and the same physics as the
Python FMUs, and self-contained where users run them.

- Interface: every variable (name, value reference, type, causality, variability, start value,
  unit, description) and the ModelStructure of the Python FMU; needsExecutionTool="false";
  fmpy validate passes; linux64 and win64 binaries that need nothing but libc and libm.
- One physics, two forms: each native unit and its Python FMU get the very calls our master made
  in a co-simulation (recorded: tests/native_replay.py), every output compared after every call
  to 1e-9 of its peak; whole co-simulations native vs Python to 1e-8 of peak.
- Where users run them: a C master with an empty environment (and under valgrind, and built with
  AddressSanitizer/UBSan), its win64 build under wine, 10,000 instantiate/free cycles.
"""

from __future__ import annotations

import json
import os
import shlex
import shutil
import subprocess
import sys
import time
import zipfile
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any
from xml.etree import ElementTree as ET

import numpy as np
import pytest

import maglev
from fmus import build as python_build
from fmus.native import build as native_build
from orchestrator.compare import largest_differences
from orchestrator.foreign import RECORD, as_run_result, missed_targets, read_archive
from orchestrator.master import run_cosim
from orchestrator.scenario import SCENARIOS_DIR
from orchestrator.system import system_for_scenario
from tests.native_replay import Twin, recording, replay

ROOT = Path(__file__).resolve().parents[1]
FIG7 = SCENARIOS_DIR / "fig7_kimm02_300kmh.toml"
KEYS = list(native_build.SPECS)
PROFILE_CSV = Path(__file__).resolve().parent / "data" / "wavy_profile.csv"  # x_m, z_r_mm: two wavelengths, 0..200 m

pytestmark = pytest.mark.skipif(native_build.compiler(native_build.PLATFORMS[0]) is None, reason="no C compiler")


@pytest.fixture(scope="module")
def python_fmus() -> dict[str, Path]:
    return python_build.ensure_fmus(keys=KEYS)


@pytest.fixture(scope="module")
def native_fmus(python_fmus: dict[str, Path]) -> dict[str, Path]:
    return native_build.ensure_fmus(keys=KEYS)


def _md(path: Path) -> ET.Element:
    with zipfile.ZipFile(path) as z:
        return ET.fromstring(z.read("modelDescription.xml"))


# --- the interface ----------------------------------------------------------------------------
@pytest.mark.parametrize("key", KEYS)
def test_native_interface_is_the_python_interface(python_fmus: dict[str, Path], native_fmus: dict[str, Path], key: str) -> None:
    py, nat = _md(python_fmus[key]), _md(native_fmus[key])

    def variables(root: ET.Element) -> list[tuple]:
        rows = []
        for sv in root.find("ModelVariables"):
            (typ,) = list(sv)
            rows.append((sv.get("name"), sv.get("valueReference"), sv.get("causality"), sv.get("variability"),
                         sv.get("description"), typ.tag, typ.get("start"), typ.get("unit")))  # fmt: skip
        return rows

    assert variables(nat) == variables(py)
    assert ET.tostring(nat.find("ModelStructure")) == ET.tostring(py.find("ModelStructure"))
    assert ET.tostring(nat.find("DefaultExperiment")) == ET.tostring(py.find("DefaultExperiment"))
    cs_py, cs = py.find("CoSimulation"), nat.find("CoSimulation")
    assert cs.get("needsExecutionTool") == "false" and cs_py.get("needsExecutionTool") == "true"
    for flag in ("canGetAndSetFMUstate", "canSerializeFMUstate", "canHandleVariableCommunicationStepSize"):
        assert cs.get(flag) == "true", flag
    assert cs.get("modelIdentifier") == cs_py.get("modelIdentifier") and nat.get("guid") != py.get("guid")


@pytest.mark.parametrize("key", KEYS)
def test_native_fmu_is_valid_and_self_contained(native_fmus: dict[str, Path], key: str) -> None:
    from fmpy.validation import validate_fmu

    assert validate_fmu(str(native_fmus[key])) == []
    ident = _md(native_fmus[key]).find("CoSimulation").get("modelIdentifier")
    with zipfile.ZipFile(native_fmus[key]) as z:
        names = set(z.namelist())
        assert f"binaries/linux64/{ident}.so" in names
        assert not any(n.endswith(".py") for n in names), "no Python inside"
        if "win64" not in native_build.missing_platforms():
            assert f"binaries/win64/{ident}.dll" in names
        with z.open(f"binaries/linux64/{ident}.so") as f, (Path("/tmp") / f"{ident}_{key}.so").open("wb") as out:
            shutil.copyfileobj(f, out)
    needed = subprocess.run(["objdump", "-p", f"/tmp/{ident}_{key}.so"], capture_output=True, text=True).stdout
    libraries = {line.split()[-1] for line in needed.splitlines() if "NEEDED" in line}
    assert libraries <= {"libc.so.6", "libm.so.6"}, libraries


# --- one physics, two forms: the recorded calls of a co-simulation ------------------------------
REPLAY_CASES = {
    # name: (scenario values, run length [m], scheme, iterations)
    "fig7-nonlinear-gauss-seidel": ({}, 150.0, "gauss-seidel", 0),
    "fig7-linear-gauss-seidel": ({"run": {"em_model": "linear"}}, 150.0, "gauss-seidel", 0),
    "fig7-jacobi-plain": ({}, 150.0, "jacobi-plain", 0),
    "fig7-corrector-pass": ({}, 60.0, "gauss-seidel", 1),
    "pid-rigid-kimm03": (
        {"cosim": {"controller_fmu": "pid"}, "guideway": {"rigid": True}, "irregularity": {"profile": "KIMM03"}},
        60.0,
        "jacobi",
        0,
    ),  # fmt: skip
    "contact": ({"irregularity": {"scale": 4.0, "fade_in_m": 0.0}, "run": {"speed_kmh": 500.0}}, 150.0, "gauss-seidel", 0),
    # a user's profile file, another girder (Table 4 ratio 2000, 3 modes), 200 km/h: the guideway's other parameters
    "user-profile": (
        {
            "irregularity": {"file": str(PROFILE_CSV), "profile": None, "fade_in_m": 4.0},
            "guideway": {"deflection_ratio": 2000, "n_modes": 3},
            "run": {"speed_kmh": 200.0, "run_length_m": 60.0},
        },
        60.0,
        "gauss-seidel",
        0,
    ),  # fmt: skip
}


def _scenario(values: dict, length_m: float, scheme: str, iterations: int) -> maglev.Scenario:
    scenario = maglev.load(FIG7).with_values(**values)
    return scenario.with_values(
        run={"run_length_m": length_m}, cosim={"scheme": scheme, "iterations": iterations, "fmus": "python"}
    )


# The vehicle replayed open loop (the recorded voltages of a closed loop) is unstable: a
# difference of one rounding grows tenfold every ~80 ms and reaches 1e-9 of peak after ~0.6 s.
# Its C sums the matrix products as this machine's OpenBLAS does and gives the Python FMU's
# numbers bit for bit here; where another BLAS kernel rounds otherwise, the Python FMU's own
# numbers move by roundings. So the vehicle is compared over its first 0.45 s (every magnet
# crosses the supports at 0 and 25 m in it); the closed loop is compared over whole runs below.
VEHICLE_REPLAY_STEPS = 450


@pytest.mark.parametrize("case", list(REPLAY_CASES))
def test_native_units_match_python_units_call_for_call(
    python_fmus: dict[str, Path], native_fmus: dict[str, Path], case: str
) -> None:
    scenario = _scenario(*REPLAY_CASES[case])
    system = system_for_scenario(scenario)
    with recording() as records:
        result = run_cosim(scenario, progress=False, system=system)
    if case == "contact":  # the master stops at the sample with a gap <= 0: the FMUs go on until one refuses a step
        assert result.divergence is not None and result.divergence.reason == "contact", result.divergence
    controller = "pid_controller" if scenario.values["cosim"]["controller_fmu"] == "pid" else "controller"
    keys = {"vehicle": "vehicle", "guideway": "guideway", "controller": controller}
    for unit, key in keys.items():
        window = VEHICLE_REPLAY_STEPS if unit == "vehicle" else None
        steps_on = 50 if case == "contact" and unit == "vehicle" else 0
        out = replay(records[unit], python_fmus[key], native_fmus[key], unit, max_steps=window, steps_on=steps_on)
        name, worst = out.worst()
        print(f"{case} {unit}: {out.steps} steps, worst output {name} {worst:.2e} of peak, reads {out.read_differences:.2e}")
        assert out.steps >= (10 if case == "contact" else 400)
        assert worst <= 1e-9, (unit, name, worst)
        assert out.read_differences <= 1e-9, unit
        assert out.failed_steps[0] == out.failed_steps[1], unit
        errors = [[m for m in messages if "touched the rail" in m or "non-finite" in m] for messages in out.messages]
        assert errors[0] == errors[1], errors
        if case == "contact" and unit == "vehicle":
            assert out.failed_steps[1] and errors[1], "the contact is detected by both"


# --- parameters and states -------------------------------------------------------------------------
BAD_PARAMETERS = [
    ("vehicle", {"z0": -0.001}),
    ("vehicle", {"em_model": "quadratic", "car_mass": float("nan")}),
    ("vehicle", {"rate_outputs": " Smooth "}),
    ("guideway", {"profile": "KIMM09"}),
    ("guideway", {"n_spans": 3, "monitor_span": 4}),
    ("guideway", {"deflection_ratio": 1234, "profile_scale": -1.0}),
    ("guideway", {"profile": str(Path(__file__).resolve().parent / "data" / "no_such_profile.csv")}),
    ("controller", {"T4": 0.0, "k1": float("inf")}),
    ("pid_controller", {"kd": -5.0}),
]


@pytest.mark.parametrize(("key", "parameters"), BAD_PARAMETERS)
def test_native_fmu_refuses_bad_parameters_with_the_python_messages(
    python_fmus: dict[str, Path], native_fmus: dict[str, Path], key: str, parameters: dict
) -> None:
    from fmpy.fmi1 import FMICallException

    logged = {}
    for kind, fmus in (("python", python_fmus), ("native", native_fmus)):
        messages: list[str] = []
        with pytest.raises(FMICallException, match="fmi2ExitInitializationMode"):
            Twin(fmus[key], parameters, key, messages)
        logged[kind] = [m for m in messages if "bad parameter" in m]
    print(logged["native"])
    assert logged["native"] and logged["native"] == logged["python"]


# --- warnings of a wrong wiring -------------------------------------------------------------------
# (unit, the input that moves, its rate input, the other required rates: set, so only one is missing)
WIRING_CASES = [
    ("vehicle", "w_magnet", "wdot_magnet", ("wdot_sensor",)),
    ("vehicle", "w_sensor", "wdot_sensor", ("wdot_magnet",)),
    ("guideway", "force", "force_rate", ()),
]
FMI_WARNING = 1


class LoggingTwin(Twin):
    """A Twin that keeps what the FMU logged with its status: (status, message)."""

    def __init__(self, path: Path, parameters: dict, name: str) -> None:
        self.logged: list[tuple[int, str]] = []
        super().__init__(path, parameters, name)

    def _callbacks(self) -> Any:
        from fmpy.fmi2 import fmi2CallbackFunctions, fmi2CallbackLoggerTYPE

        callbacks = fmi2CallbackFunctions()
        self._logger = fmi2CallbackLoggerTYPE(lambda env, name, status, cat, msg: self.logged.append((status, msg.decode())))
        callbacks.logger = self._logger
        return callbacks

    def warnings(self) -> list[str]:
        return [text for status, text in self.logged if status == FMI_WARNING]


def _wrong_wiring_warnings(fmu: Path, unit: str, value: str, rate: str, others: tuple[str, ...], connect_rate: bool) -> list[str]:
    """What ``unit`` warns of: 20 steps of 1 ms with ``value[1]`` moving (its rate set along,
    or left at 0), the ``others`` rates connected, then 3 steps of 10 ms."""
    twin = LoggingTwin(fmu, {"x_car0": 5.0} if unit == "guideway" else {}, unit)
    refs = {v.name: v.valueReference for v in twin.md.modelVariables}
    speed = 1e-4 if unit == "vehicle" else 100.0  # m/s, N/s: a slow move (the vehicle stays clear of the rail)
    try:
        t = 0.0
        for h in [1e-3] * 20 + [1e-2] * 3:
            twin.slave.setReal([refs[f"{value}[1]"]], [speed * t])
            twin.slave.setReal([refs[f"{other}[1]"] for other in others], [1e-9] * len(others))
            twin.slave.setReal([refs[f"{rate}[1]"]], [speed if connect_rate else 0.0])
            twin.do(("step", t, h))
            t += h
        return twin.warnings()
    finally:
        twin.free()


@pytest.mark.parametrize(("unit", "value", "rate", "others"), WIRING_CASES)
def test_wrong_wiring_is_warned_of_once_by_both_forms(
    python_fmus: dict[str, Path], native_fmus: dict[str, Path], unit: str, value: str, rate: str, others: tuple[str, ...]
) -> None:
    warned = {
        kind: _wrong_wiring_warnings(fmus[unit], unit, value, rate, others, False)
        for kind, fmus in (("python", python_fmus), ("native", native_fmus))
    }
    print(warned["native"])
    assert warned["native"] == warned["python"]
    rate_warnings = [w for w in warned["native"] if f"the input {value} moves while its rate {rate} stays 0" in w]
    step_warnings = [w for w in warned["native"] if "communication step 10 ms" in w and "stable only up to 1 ms" in w]
    assert len(rate_warnings) == 1 and rate_warnings[0].startswith("t = 0.001000 s:"), warned
    assert len(step_warnings) == 1 and len(warned["native"]) == 2, warned
    for kind, fmus in (("python", python_fmus), ("native", native_fmus)):  # the rate connected: only the step
        assert _wrong_wiring_warnings(fmus[unit], unit, value, rate, others, True) == step_warnings, kind


@pytest.mark.parametrize("kind", ["python", "native"])
def test_our_master_wires_without_warnings(native_fmus: dict[str, Path], kind: str, monkeypatch: pytest.MonkeyPatch) -> None:
    from orchestrator.fmu_unit import FmuUnit

    logged: list[tuple[int, str]] = []
    log = FmuUnit._log

    def keep(self: FmuUnit, env: Any, instance: Any, status: int, category: Any, message: bytes | None) -> None:
        logged.append((status, (message or b"").decode()))
        log(self, env, instance, status, category, message)

    monkeypatch.setattr(FmuUnit, "_log", keep)
    result = maglev.run(SCENARIOS_DIR / "quick_100m.toml", fmus=kind, progress=False)
    assert result.summary["fmus"] == kind and result.divergence is None
    assert not [text for status, text in logged if status == FMI_WARNING], logged
    with_step = maglev.run(SCENARIOS_DIR / "quick_100m.toml", fmus=kind, macro_step_s=2e-3, progress=False)
    assert with_step.divergence is None  # the warning changes nothing, but it is given (the check can fail)
    assert any("communication step 2 ms" in text for status, text in logged if status == FMI_WARNING), logged


@pytest.mark.parametrize("key", KEYS)
def test_native_fmu_state_rollback_and_serialisation(native_fmus: dict[str, Path], key: str) -> None:
    twin = Twin(native_fmus[key], {"x_car0": 5.0} if key == "guideway" else {}, key)
    inputs = [v.valueReference for v in twin.md.modelVariables if v.causality == "input"]
    rng = np.random.default_rng(1)

    def run(k0: int, n: int) -> np.ndarray:
        rows = []
        for k in range(k0, k0 + n):
            twin.slave.setReal(inputs, list(1e-3 * rng.standard_normal(len(inputs)) if k % 3 else np.zeros(len(inputs))))
            twin.do(("step", k * 1e-3, 1e-3))
            rows.append(twin.all_outputs())
        return np.array(rows)

    try:
        run(0, 5)
        state = twin.slave.getFMUstate()
        rng_state = rng.bit_generator.state
        first = run(5, 10)
        twin.slave.setFMUstate(state)
        rng.bit_generator.state = rng_state
        assert np.array_equal(first, run(5, 10))
        blob = twin.slave.serializeFMUstate(state)
        twin.slave.freeFMUstate(state)
        run(15, 3)
        restored = twin.slave.deSerializeFMUstate(bytes(blob))
        twin.slave.setFMUstate(restored)
        twin.slave.freeFMUstate(restored)
        rng.bit_generator.state = rng_state
        assert np.array_equal(first, run(5, 10))
        assert not np.array_equal(first[0], first[-1])
    finally:
        twin.free()


# --- whole co-simulations -----------------------------------------------------------------------
@pytest.mark.parametrize("scheme", ["gauss-seidel", "jacobi-plain"])
def test_fig7_cosimulation_native_equals_python(native_fmus: dict[str, Path], scheme: str) -> None:
    runs = {kind: maglev.run(FIG7, scheme=scheme, fmus=kind, progress=False) for kind in ("python", "native")}
    assert runs["native"].summary["fmus"] == "native" and runs["python"].summary["fmus"] == "python"
    worst = 0.0
    for name, py in runs["python"].channels.items():
        nat = runs["native"].channels[name]
        peak = np.max(np.abs(py))
        if peak > 0:
            worst = max(worst, float(np.max(np.abs(nat - py)) / peak))
    print(f"Fig. 7 {scheme}: native vs Python {worst:.2e} of peak")
    assert worst <= 1e-8


# --- where users run them -----------------------------------------------------------------------
# tests/data/fmi2_c_master.c, a generic FMI 2.0 master in plain C (generic Jacobi: step all, record,
# exchange), on the three native FMUs of the `maglev export-ssp` archive of the Fig. 7 case. They
# carry the scenario's values as their start values (resources/start_values.json), so the master
# only connects and steps: no `real` line in its CONFIG. Needed here (Debian): gcc (cc, libasan,
# libubsan), valgrind, mingw-w64 and wine64; each test says what it misses and skips.
C_MASTER = ROOT / "tests" / "data" / "fmi2_c_master.c"
FMI2_HEADERS = ROOT / "fmus" / "native" / "fmi2"
HOST_UNITS = ("guideway", "vehicle", "controller")  # FMU index in the CONFIG
HOST_STEP_S = 1e-3
WINE64 = Path("/usr/lib/wine/wine64")  # Debian's package wine64
MINGW = "x86_64-w64-mingw32-gcc"  # Debian's package mingw-w64
SANITIZE = ("-fsanitize=address,undefined", "-fno-omit-frame-pointer", "-fno-sanitize-recover=undefined")
SANITIZER_REPORTS = ("AddressSanitizer", "LeakSanitizer", "runtime error:", "UndefinedBehaviorSanitizer")


@dataclass
class HostFmu:
    """One native FMU of the archive, unpacked: what a C host needs to load and connect it."""

    unit: str
    dir: Path
    ident: str
    guid: str
    reals: dict[str, int]  # Real variable -> value reference
    outputs: list[str]  # its Real outputs, in value-reference order


@dataclass
class HostSystem:
    scenario: maglev.Scenario
    archive: Path
    fmus: list[HostFmu]  # in HOST_UNITS order
    links: list[tuple[str, str, str, str]]  # the archive's connections: (src unit, var, dst unit, var)

    def fmu(self, unit: str) -> HostFmu:
        return self.fmus[HOST_UNITS.index(unit)]

    def moved_to(self, dirs: dict[str, Path]) -> HostSystem:
        """The same system with FMUs unpacked elsewhere (copies with other binaries)."""
        return replace(self, fmus=[replace(f, dir=dirs.get(f.unit, f.dir)) for f in self.fmus])


def _unpack_host_fmu(unit: str, fmu: Path, into: Path) -> HostFmu:
    with zipfile.ZipFile(fmu) as z:
        z.extractall(into)
    root = ET.parse(into / "modelDescription.xml").getroot()
    reals, outputs = {}, []
    for sv in root.find("ModelVariables"):
        if sv.find("Real") is not None:
            reals[sv.get("name")] = int(sv.get("valueReference"))
            if sv.get("causality") == "output":
                outputs.append(sv.get("name"))
    outputs.sort(key=reals.__getitem__)
    return HostFmu(unit, into, root.find("CoSimulation").get("modelIdentifier"), root.get("guid"), reals, outputs)


def _host_config(
    system: HostSystem,
    records: dict[str, list[str]],
    steps: int = 0,
    cycles: int = 0,
    states: int = 0,
    path: Callable[[Path], str] = str,
) -> str:
    """The CONFIG of fmi2_c_master.c: the FMUs, every connection of the archive (values, rates and
    previews, as its SSD lists them), the records (labels "unit.var") and the run. ``path``: how
    the master names a folder (wine: Z:/...)."""
    index = {unit: i for i, unit in enumerate(HOST_UNITS)}
    lines = [f"fmu {path(f.dir)} {f.ident} {f.guid}" for f in system.fmus]
    for src, src_var, dst, dst_var in system.links:
        lines.append(f"connect {index[src]} {system.fmu(src).reals[src_var]} {index[dst]} {system.fmu(dst).reals[dst_var]}")
    for unit, names in records.items():
        lines += [f"record {index[unit]} {system.fmu(unit).reals[name]} {unit}.{name}" for name in names]
    lines += [f"step {HOST_STEP_S!r}", f"steps {steps}"]
    lines += [f"states {states}"] if states else []
    lines += [f"cycles {cycles}"] if cycles else []
    return "\n".join(lines) + "\n"


def _all_outputs(system: HostSystem) -> dict[str, list[str]]:
    return {f.unit: f.outputs for f in system.fmus}


def _compile_master(cc: list[str], out: Path, flags: tuple[str, ...] = ()) -> Path:
    libs = [] if Path(cc[0]).name == MINGW else ["-ldl"]
    cmd = [*cc, "-std=c99", "-O2", "-g", "-Wall", "-Wextra", *flags, f"-I{FMI2_HEADERS}", "-o", str(out), str(C_MASTER), *libs]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, f"{shlex.join(cmd)}\n{proc.stderr}"
    return out


def _run_master(
    cmd: list[str],
    config: str,
    folder: Path,
    env: dict[str, str] | None = None,
    path: Callable[[Path], str] = str,
    timeout_s: float = 300.0,
) -> subprocess.CompletedProcess:
    """``env -i [env] cmd CONFIG OUT_CSV`` (nothing in the environment but ``env``), with CONFIG and
    OUT_CSV in ``folder`` (named for the master by ``path``); it must exit 0. The result has
    ``wall_time_s``."""
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "config.txt").write_text(config)
    full = ["env", "-i", *(f"{k}={v}" for k, v in (env or {}).items()), *cmd]
    full += [path(folder / "config.txt"), path(folder / "out.csv")]
    t0 = time.perf_counter()
    proc = subprocess.run(full, capture_output=True, text=True, timeout=timeout_s, env={}, stdin=subprocess.DEVNULL)
    proc.wall_time_s = time.perf_counter() - t0  # type: ignore[attr-defined]
    assert proc.returncode == 0, f"{shlex.join(full)}: exit {proc.returncode}\n{proc.stdout[-3000:]}\n{proc.stderr[-8000:]}"
    return proc


def _read_record(csv: Path) -> dict[str, np.ndarray]:
    with csv.open() as f:
        header = f.readline().strip().split(",")
    rows = np.loadtxt(csv, delimiter=",", skiprows=1, ndmin=2)
    return {name: rows[:, i] for i, name in enumerate(header)}


def _worst_column(data: dict[str, np.ndarray], reference: dict[str, np.ndarray]) -> tuple[str, float]:
    """The column of ``data`` farthest from ``reference``'s, relative to the reference's peak
    (a column that is 0 throughout in the reference must be 0 in ``data``: inf otherwise)."""
    assert data.keys() == reference.keys()
    worst = ("", -1.0)
    for name, ref in reference.items():
        assert data[name].shape == ref.shape, name
        diff, peak = float(np.max(np.abs(data[name] - ref))), float(np.max(np.abs(ref)))
        rel = diff / peak if peak > 0 else (0.0 if diff == 0 else float("inf"))
        worst = max(worst, (name, rel), key=lambda item: item[1])
    return worst


@pytest.fixture(scope="module")
def fig7_host(native_fmus: dict[str, Path], tmp_path_factory: pytest.TempPathFactory) -> HostSystem:
    """The Fig. 7 case's archive (native FMUs, step 1 ms) and its three FMUs unpacked."""
    folder = tmp_path_factory.mktemp("fig7_host")
    scenario = maglev.load(FIG7)
    archive = maglev.export_ssp(scenario, folder / "fig7.ssp", step_s=HOST_STEP_S)
    content = read_archive(archive, into=folder)
    fmus = [_unpack_host_fmu(unit, content["fmus"][unit], folder / unit) for unit in HOST_UNITS]
    assert all(f.guid == _md(content["fmus"][f.unit]).get("guid") for f in fmus)
    return HostSystem(scenario, archive, fmus, content["links"])


@pytest.fixture(scope="module")
def c_master(tmp_path_factory: pytest.TempPathFactory) -> Path:
    if shutil.which("cc") is None:
        pytest.skip("no cc to build tests/data/fmi2_c_master.c")
    return _compile_master(["cc"], tmp_path_factory.mktemp("c_master") / "fmi2_c_master")


def test_c_master_runs_the_fig7_archive_with_an_empty_environment(fig7_host: HostSystem, c_master: Path, tmp_path: Path) -> None:
    """The generic C master, started with ``env -i``, runs the archive's three native FMUs through
    the whole Fig. 7 case (9000 steps of 1 ms) with the archive's connections (values, rates,
    previews) and nothing else: it meets issue 11's targets against the monolithic engine, and it
    is our master's ``jacobi-plain`` run of the native FMUs to 1e-9 of peak, the same calls in
    another host (step all; record the outputs right after the step; read every connected output,
    then set every input). The initialisation differs in form (the C master exchanges once in
    initialisation mode and once after it, ours once after it in dependency order) but not in
    values: everything starts at equilibrium."""
    sc = fig7_host.scenario
    steps = sc.steps_of(HOST_STEP_S)
    assert steps == 9000 and len(fig7_host.links) > 100
    proc = _run_master([str(c_master)], _host_config(fig7_host, RECORD, steps=steps), tmp_path)
    data = _read_record(tmp_path / "out.csv")
    assert data["time"].shape == (steps + 1,) and data["time"][-1] == pytest.approx(9.0)
    result = as_run_result(data, sc, "fmi2_c_master")
    monolithic = maglev.run(sc, engine="monolithic", progress=False)
    diff = largest_differences(result, monolithic)
    ours = maglev.run(sc, scheme="jacobi-plain", fmus="native", progress=False)
    same = largest_differences(result, ours)
    print(f"C master, Fig. 7, {steps} steps in {proc.wall_time_s:.2f} s: vs monolithic {json.dumps(diff)}")
    print(f"C master vs our master's jacobi-plain with the native FMUs ({ours.wall_time_s:.2f} s): {json.dumps(same)}")
    assert ours.summary["fmus"] == "native" and np.array_equal(np.round(ours.time, 9), np.round(result.time, 9))
    assert not missed_targets(diff), diff
    assert max(same.values()) <= 1e-9, same
    assert "status 3" not in proc.stderr and "status 4" not in proc.stderr, proc.stderr[-3000:]


def test_c_master_steps_taken_back_change_nothing(fig7_host: HostSystem, c_master: Path, tmp_path: Path) -> None:
    """Every tenth step taken back first (each FMU's state got, serialised, deserialised; all
    step; each set back to its deserialised state) changes nothing: 1000 steps, every Real output
    of the three FMUs bit for bit."""
    records = _all_outputs(fig7_host)
    _run_master([str(c_master)], _host_config(fig7_host, records, steps=1000), tmp_path / "plain")
    _run_master([str(c_master)], _host_config(fig7_host, records, steps=1000, states=10), tmp_path / "states")
    plain, rolled = _read_record(tmp_path / "plain" / "out.csv"), _read_record(tmp_path / "states" / "out.csv")
    assert len(plain) == 1 + sum(map(len, records.values())) and len(plain["time"]) == 1001
    name, worst = _worst_column(rolled, plain)
    assert worst == 0.0, (name, worst)


@pytest.fixture(scope="session")
def wine_env() -> dict[str, str]:
    """The environment of wine64 with a prefix of its own: ``$MAGLEV_WINEPREFIX``, else
    ``~/.cache/maglev-cosim/wine64-prefix``, made on first use (``wineboot --init``: 10-20 s,
    ~700 MB, as wine 8 copies its DLLs into the prefix; once per machine, not per session)."""
    if not WINE64.is_file():
        pytest.skip(f"no {WINE64} (Debian: apt-get install wine64)")
    prefix = Path(os.environ.get("MAGLEV_WINEPREFIX") or Path.home() / ".cache" / "maglev-cosim" / "wine64-prefix")
    env = {"WINEPREFIX": str(prefix), "WINEDEBUG": "-all", "WINEDLLOVERRIDES": "mscoree,mshtml=", "HOME": str(prefix.parent)}
    env["PATH"] = "/usr/bin:/bin"  # wine64 starts wineserver from its own folder or PATH
    ready = prefix / ".maglev-ready"
    if not ready.is_file():
        shutil.rmtree(prefix, ignore_errors=True)
        prefix.mkdir(parents=True)
        cmd = ["env", "-i", *(f"{k}={v}" for k, v in env.items()), str(WINE64), "wineboot", "--init"]
        try:
            proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600, env={}, stdin=subprocess.DEVNULL)
        except subprocess.TimeoutExpired:
            pytest.skip("wine64 wineboot --init did not finish in 10 min")
        if proc.returncode != 0:
            pytest.skip(f"wine64 wineboot --init failed (exit {proc.returncode}): {proc.stderr[-2000:]}")
        ready.write_text("made by tests/test_native_fmus.py\n")
    return env


def test_win64_master_under_wine_runs_the_win64_binaries_as_linux64_runs(
    fig7_host: HostSystem, c_master: Path, wine_env: dict[str, str], tmp_path: Path
) -> None:
    """The C master built with mingw-w64 runs the archive's win64 DLLs under wine64 (1000 steps,
    paths as Z:/...): every Real output of the three FMUs is the linux64 run's to 1e-12 of its peak."""
    if shutil.which(MINGW) is None:
        pytest.skip(f"no {MINGW} (Debian: apt-get install mingw-w64)")
    for f in fig7_host.fmus:
        assert (f.dir / "binaries" / "win64" / f"{f.ident}.dll").is_file(), f"{f.unit}: the archive's FMU has no win64 binary"
    exe = _compile_master([MINGW], tmp_path / "fmi2_c_master.exe")
    records = _all_outputs(fig7_host)
    linux = _run_master([str(c_master)], _host_config(fig7_host, records, steps=1000), tmp_path / "linux64")

    def z(path: Path) -> str:
        return "Z:" + path.resolve().as_posix()

    config = _host_config(fig7_host, records, steps=1000, path=z)
    win = _run_master([str(WINE64), str(exe)], config, tmp_path / "win64", env=wine_env, path=z)
    data, reference = _read_record(tmp_path / "win64" / "out.csv"), _read_record(tmp_path / "linux64" / "out.csv")
    name, worst = _worst_column(data, reference)
    n = sum(map(len, records.values()))
    print(f"win64 under wine vs linux64, {n} outputs x 1001 points: worst {name} {worst:.2e} of peak "
          f"({win.wall_time_s:.2f} s under wine, {linux.wall_time_s:.2f} s native)")  # fmt: skip
    assert worst <= 1e-12, (name, worst)


def test_c_master_under_valgrind_has_no_invalid_access_and_no_leak(fig7_host: HostSystem, c_master: Path, tmp_path: Path) -> None:
    """valgrind memcheck on the C master: 200 steps of the three FMUs (every 50th taken back
    first through their serialised states), then terminate, free, unload: no invalid read or
    write, no use of an uninitialised value, nothing definitely or indirectly lost."""
    valgrind = shutil.which("valgrind")
    if valgrind is None:
        pytest.skip("no valgrind (Debian: apt-get install valgrind)")
    cmd = [valgrind, "--error-exitcode=1", "--leak-check=full", "--errors-for-leak-kinds=definite,indirect", str(c_master)]
    proc = _run_master(cmd, _host_config(fig7_host, RECORD, steps=200, states=50), tmp_path)
    keys = ("ERROR SUMMARY", "in use at exit", "total heap usage", "lost:", "no leaks are possible")
    summary = [line.partition(" ")[2].strip() for line in proc.stderr.splitlines() if any(k in line for k in keys)]
    print(f"valgrind ({proc.wall_time_s:.1f} s):", "; ".join(summary))
    assert "ERROR SUMMARY: 0 errors" in proc.stderr, proc.stderr[-8000:]
    assert len(_read_record(tmp_path / "out.csv")["time"]) == 201


# A preloaded library that counts the calls of libm's sin, cos and sincos (two for sincos) made
# through the dynamic linker, and prints the count when the process ends.
TRIG_COUNTER_C = r"""
#define _GNU_SOURCE
#include <dlfcn.h>
#include <stdio.h>
static unsigned long calls;
static void *libm(const char *name) { /* the FMUs' libm is not in the global scope (RTLD_LOCAL) */
    static void *handle;
    if (!handle) handle = dlopen("libm.so.6", RTLD_NOW | RTLD_LOCAL);
    return handle ? dlsym(handle, name) : NULL;
}
double sin(double x) {
    static double (*f)(double);
    if (!f) f = (double (*)(double))libm("sin");
    calls++;
    return f(x);
}
double cos(double x) {
    static double (*f)(double);
    if (!f) f = (double (*)(double))libm("cos");
    calls++;
    return f(x);
}
void sincos(double x, double *s, double *c) {
    static void (*f)(double, double *, double *);
    if (!f) f = (void (*)(double, double *, double *))libm("sincos");
    calls += 2;
    f(x, s, c);
}
__attribute__((destructor)) static void report(void) { fprintf(stderr, "sines and cosines: %lu\n", calls); }
"""


def test_guideway_takes_one_sine_and_cosine_per_point_and_geometry_under_a_generic_master(
    fig7_host: HostSystem, c_master: Path, tmp_path: Path
) -> None:
    """The guideway's cost per macro step of a generic Jacobi master (the C master: times k h,
    secant rate outputs): the sines and cosines of the mode shapes, its hot spot. Per macro step
    the guideway needs one new step geometry (the doStep's was the last lookahead's first step)
    and one new output geometry; each takes one sine and cosine per point (the higher modes by
    angle addition; the loads' stage times by angle addition from the step's start, plus one per
    stage time): 2 (16 + 2 + 24) = 84. A little more for points past a support within a step and
    in the fade-in of the irregularity. A cache that missed the master's k h (the FMU's t + h
    differs in the last bit) or a sine per mode and stage gives ~780."""
    if sys.platform != "linux" or shutil.which("cc") is None:
        pytest.skip("needs cc and the GNU dynamic linker (LD_PRELOAD)")
    counter = tmp_path / "count_trig.so"
    (tmp_path / "count_trig.c").write_text(TRIG_COUNTER_C)
    subprocess.run(["cc", "-O2", "-shared", "-fPIC", str(tmp_path / "count_trig.c"), "-o", str(counter), "-ldl"], check=True)
    steps = 3000  # 250 m: ten spans crossed, the fade-in passed
    proc = _run_master([str(c_master)], _host_config(fig7_host, RECORD, steps=steps), tmp_path, env={"LD_PRELOAD": str(counter)})
    counts = [int(line.rsplit(" ", 1)[1]) for line in proc.stderr.splitlines() if line.startswith("sines and cosines: ")]
    assert len(counts) == 1, proc.stderr[-3000:]
    per_step = counts[0] / steps
    print(f"sines and cosines per macro step: {per_step:.1f}")
    assert 2 * 16 <= per_step <= 1.1 * 2 * (16 + 2 + 24), per_step


SANITIZER_ENV = {
    "ASAN_OPTIONS": "detect_leaks=1:halt_on_error=1:detect_stack_use_after_return=1:strict_string_checks=1",
    "UBSAN_OPTIONS": "print_stacktrace=1:halt_on_error=1",
}


def _sanitizers_work(cc: list[str], folder: Path) -> str:
    """Why ``cc`` cannot build and run a program with SANITIZE here, or LeakSanitizer misses a
    leak ("": all works)."""
    probe = folder / "probe.c"
    main = "int main(int argc, char **argv) { (void)argv; kept = malloc(8); if (argc > 1) kept = 0; return 0; }"
    probe.write_text(f"#include <stdlib.h>\nvoid *volatile kept;\n{main}\n")
    build = subprocess.run([*cc, *SANITIZE, "-o", str(folder / "probe"), str(probe)], capture_output=True, text=True)
    if build.returncode != 0:
        return f"{cc[0]} cannot build with {' '.join(SANITIZE)} (Debian: libasan8, libubsan1): {build.stderr[-500:]}"
    env = [f"{k}={v}" for k, v in SANITIZER_ENV.items()]
    clean = subprocess.run(["env", "-i", *env, str(folder / "probe")], capture_output=True, text=True, env={})
    if clean.returncode != 0:
        return f"a sanitized program does not run here: {clean.stderr[-500:]}"
    leak = subprocess.run(["env", "-i", *env, str(folder / "probe"), "leak"], capture_output=True, text=True, env={})
    if leak.returncode == 0 or "LeakSanitizer" not in leak.stderr:
        return f"LeakSanitizer does not work here (e.g. no ptrace): {leak.stderr[-500:]}"
    return ""


def test_fmus_built_with_address_and_undefined_sanitizers_run_clean(fig7_host: HostSystem, tmp_path: Path) -> None:
    """Each FMU's sources/ (as the .fmu carries them) built with AddressSanitizer and UBSan into
    binaries/linux64/<id>.so of a copy of the unpacked FMU, the C master built with the same
    flags: 300 steps (every 10th taken back first through the FMUs' serialised states), then
    terminate, free, unload; and 100 instantiate/initialise/step/free cycles. Both exit 0 with no
    sanitizer report (leaks included: LeakSanitizer at exit, checked to catch a leak here), and
    the run's record is the plain build's to 1e-12 of peak."""
    cc = native_build.compiler(native_build.PLATFORMS[0])
    why = _sanitizers_work(cc, tmp_path)
    if why:
        pytest.skip(why)
    dirs, builds = {}, []
    for f in fig7_host.fmus:
        dirs[f.unit] = copy = tmp_path / "fmus" / f.unit
        shutil.copytree(f.dir, copy)
        so = copy / "binaries" / "linux64" / f"{f.ident}.so"
        so.unlink()
        sources = sorted((copy / "sources").glob("*.c"))
        assert sources and (copy / "sources" / "maglev_fmu_variables.h").is_file(), f.unit
        flags = [*native_build.C_FLAGS, "-O1", "-g", *native_build.PLATFORMS[0].flags, *SANITIZE]  # -O1: ASan's advice
        cmd = [*cc, *flags, f"-I{copy / 'sources'}", "-o", str(so), *map(str, sources), "-lm"]
        builds.append((cmd, subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)))
    t0 = time.perf_counter()
    master = _compile_master(cc, tmp_path / "fmi2_c_master_asan", SANITIZE)
    for cmd, build in builds:
        out, _ = build.communicate(timeout=600)
        assert build.returncode == 0, f"{shlex.join(cmd)}\n{out}"
    built_s = time.perf_counter() - t0
    records = _all_outputs(fig7_host)
    sanitized = fig7_host.moved_to(dirs)
    configs = {"run": _host_config(sanitized, records, steps=300, states=10)}
    configs["cycles"] = _host_config(sanitized, {}, cycles=100)
    runs = {what: _run_master([str(master)], cfg, tmp_path / f"asan_{what}", SANITIZER_ENV) for what, cfg in configs.items()}
    for what, proc in runs.items():
        reports = [line for line in proc.stderr.splitlines() if any(marker in line for marker in SANITIZER_REPORTS)]
        assert not reports, (what, proc.stderr[-8000:])
    plain_master = _compile_master(cc, tmp_path / "fmi2_c_master")
    plain = _run_master([str(plain_master)], _host_config(fig7_host, records, steps=300), tmp_path / "plain")
    name, worst = _worst_column(_read_record(tmp_path / "asan_run" / "out.csv"), _read_record(tmp_path / "plain" / "out.csv"))
    print(f"ASan + UBSan (built in {built_s:.1f} s): 300 steps in {runs['run'].wall_time_s:.2f} s ({plain.wall_time_s:.2f} s "
          f"plain), 100 cycles in {runs['cycles'].wall_time_s:.2f} s, no report; vs the plain build: worst {name} {worst:.1e} "
          "of peak")  # fmt: skip
    assert worst <= 1e-12, (name, worst)


def test_ten_thousand_instantiate_free_cycles_keep_memory_flat(fig7_host: HostSystem, c_master: Path, tmp_path: Path) -> None:
    """10,000 times in one process, each FMU: instantiate (start values from its resources),
    initialise, one step, terminate, free. The resident memory at the end is that at 10 % of the
    cycles to within 2 MiB."""
    proc = _run_master([str(c_master)], _host_config(fig7_host, {}, cycles=10_000), tmp_path)
    (line,) = [line for line in proc.stdout.splitlines() if line.startswith("resident_kib")]
    at_10_percent, at_end = map(int, line.split()[1:])
    print(f"10,000 cycles of 3 FMUs in {proc.wall_time_s:.1f} s: resident {at_10_percent} KiB at 10 %, {at_end} KiB at the end "
          f"(+{at_end - at_10_percent} KiB)")  # fmt: skip
    assert at_10_percent > 0 and at_end - at_10_percent < 2048
