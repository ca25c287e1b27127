"""The native layer of our FMUs (docs/python_fmus_in_hosts.md, docs/pythonfmu_defects.md; issues 11 and 13).

- A C host with an empty environment loads each FMU, runs it, and exits 0; it computes what a
  Python host computes, bit for bit.
- Without a C compiler the build keeps pythonfmu's binary and prints the environment a host needs.
- Process exit: every pythonfmu library releases its interpreter helper before its static
  destructor runs (the heap corruption at exit), in Python hosts and C hosts alike (gdb).
- Failures keep their reason: errors reach the FMI logger whatever loggingOn says, our master
  puts what a unit logged into its error message, a failing fmi2Instantiate is a CosimError
  (exit 2), not a crash, and a failed instance is never called again.
- FMU states are freed; memory stays flat over 200 runs in one process, rollback on and off.
- numba's cache of an FMU's kernels is at a stable place, found again from any unpack folder,
  and bounded.
"""

from __future__ import annotations

import ctypes
import json
import os
import re
import shutil
import subprocess
import sys
import textwrap
import time
import zipfile
from pathlib import Path

import numpy as np
import pytest
import pythonfmu
from fmpy import read_model_description

from fmus import build
from fmus import maglev_fmu_support as support
from orchestrator.fmu_unit import FmuFailure, FmuUnit
from orchestrator.results import EXIT_BAD_INPUT
from orchestrator.scenario import Scenario
from orchestrator.system import UnitSpec

ROOT = Path(__file__).resolve().parents[1]
HOST_SOURCE = ROOT / "tests" / "data" / "fmi2_c_host.c"
FAULTY = ROOT / "tests" / "data" / "maglev_faulty_controller.py"
SHORT = {"run": {"run_length_m": 30.0}, "guideway": {"n_spans": 2, "monitor_span": 1}}
STEPS = 300
# pythonfmu's own linux64 binary (imported before any FMU ran here: not an FMU's resources copy)
PYTHONFMU_BINARY = Path(pythonfmu.__file__).parent / "resources" / "binaries" / "linux64" / "libpythonfmu-export.so"


@pytest.fixture(scope="module")
def fmus() -> dict[str, Path]:
    return build.ensure_fmus(keys=build.CORE_FMUS)


@pytest.fixture(scope="module")
def loader() -> None:
    """Our FMUs carry the loader (it is built where there is a C compiler and a shared libpython)."""
    binary, reason = build.compile_loader()
    if binary is None:
        pytest.skip(f"the FMUs have no loader here: {reason}")


@pytest.fixture(scope="module")
def c_host(tmp_path_factory: pytest.TempPathFactory) -> Path:
    cc = build.c_compiler()
    if cc is None:
        pytest.skip("no C compiler")
    out = tmp_path_factory.mktemp("host") / "fmi2_c_host"
    subprocess.run([*cc, "-O1", "-o", str(out), str(HOST_SOURCE), f"-I{build.LOADER_HEADERS}", "-ldl"], check=True)
    return out


@pytest.fixture(scope="module")
def faulty_controller(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A plain pythonfmu FMU (no loader of ours) that fails in doStep from t = 0.01 s."""
    out = tmp_path_factory.mktemp("faulty")
    cmd = [sys.executable, "-m", "pythonfmu", "build", "-f", str(FAULTY), "-d", str(out)]
    subprocess.run(cmd, check=True, capture_output=True, cwd=out)
    return out / "MaglevFaultyController.fmu"


def unpack(fmu: Path, folder: Path) -> Path:
    """Unpack as a foreign tool would: to a folder of its own, binaries executable."""
    with zipfile.ZipFile(fmu) as z:
        z.extractall(folder)
    for lib in (folder / "binaries" / "linux64").iterdir():
        lib.chmod(0o755)
    return folder


def patched(fmu: Path, out: Path, file: str, edit) -> Path:
    """A copy of ``fmu`` whose ``file`` is ``edit(text)``."""
    with zipfile.ZipFile(fmu) as src, zipfile.ZipFile(out, "w", zipfile.ZIP_DEFLATED) as dst:
        for item in src.infolist():
            data = src.read(item.filename)
            if item.filename == file:
                data = edit(data.decode()).encode()
            dst.writestr(item, data)
    return out


def host_arguments(fmus: dict[str, Path], keys: tuple[str, ...], tmp: Path) -> tuple[list[str], dict[str, list[int]]]:
    """Arguments of the C host for ``keys``, each unpacked to a fresh folder, and the value
    references it reads: the first four real outputs of each."""
    args, refs = [], {}
    for key in keys:
        md = read_model_description(str(fmus[key]))
        folder = unpack(fmus[key], tmp / f"{key}-{time.monotonic_ns()}")
        refs[key] = [v.valueReference for v in md.modelVariables if v.causality == "output" and v.type == "Real"][:4]
        args += [str(folder), md.coSimulation.modelIdentifier, md.guid, ",".join(map(str, refs[key]))]
    return args, refs


PYTHON_HOST = textwrap.dedent(
    """
    import json, sys
    from fmpy import extract, read_model_description
    from fmpy.fmi2 import FMU2Slave
    steps, h, out = int(sys.argv[1]), float(sys.argv[2]), {}
    for fmu, refs in json.loads(sys.argv[3]):
        md = read_model_description(fmu)
        s = FMU2Slave(guid=md.guid, unzipDirectory=extract(fmu), modelIdentifier=md.coSimulation.modelIdentifier,
                      instanceName=md.coSimulation.modelIdentifier)
        s.instantiate()
        s.setupExperiment(startTime=0.0)
        s.enterInitializationMode()
        s.exitInitializationMode()
        for k in range(steps):
            s.doStep(k * h, h)
        out[md.coSimulation.modelIdentifier] = [repr(x) for x in s.getReal(refs)]
        s.terminate()
        s.fmi2FreeInstance(s.component)
    print(json.dumps(out))
    """
)


# --- a C host -----------------------------------------------------------------------------------
@pytest.mark.parametrize("keys", [("vehicle",), ("guideway",), ("controller",), build.CORE_FMUS])
def test_c_host_with_an_empty_environment_runs_our_fmus_and_exits_cleanly(
    keys: tuple[str, ...], fmus: dict[str, Path], c_host: Path, loader: None, tmp_path: Path
) -> None:
    """Before the loader: ``undefined symbol: _Py_NoneStruct``; with libpython preloaded by
    hand, ``free(): corrupted unsorted chunks`` at exit (and a segfault in Py_Finalize once the
    guideway had imported scipy). The values are those of a Python host (fmpy), bit for bit."""
    args, refs = host_arguments(fmus, keys, tmp_path)
    proc = subprocess.run([str(c_host), str(STEPS), "0.001", *args], env={}, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, f"exit {proc.returncode}\n{proc.stderr[-3000:]}"
    assert not re.search(r"corrupted|free\(\)|double free", proc.stderr)
    got: dict[str, list[str]] = {}
    for line in proc.stdout.splitlines():
        ident, _, value = line.split()
        got.setdefault(ident, []).append(repr(float(value)))
    jobs = [(str(fmus[key]), refs[key]) for key in keys]
    ref = subprocess.run(
        [sys.executable, "-c", PYTHON_HOST, str(STEPS), "0.001", json.dumps(jobs)],
        capture_output=True,
        text=True,
        timeout=600,
        cwd=tmp_path,
    )
    assert ref.returncode == 0, ref.stderr[-3000:]
    assert got == json.loads(ref.stdout.splitlines()[-1])
    if keys != ("controller",):  # (the controller alone sees zero inputs: zero voltages)
        assert any(float(v) != 0.0 for values in got.values() for v in values)


def test_c_host_learns_which_module_is_missing(fmus: dict[str, Path], c_host: Path, loader: None, tmp_path: Path) -> None:
    """A missing module in the FMU's Python: pythonfmu returns NULL and logs nothing unless
    debug logging is on; the loader passes the exception on (naming the module) and says
    which Python it ran in."""
    broken = patched(
        fmus["controller"],
        tmp_path / "maglev_controller.fmu",
        "resources/maglev_controller_fmu.py",
        lambda text: text.replace("import sys\n", "import sys\nimport maglev_missing_module  # noqa\n", 1),
    )
    args, _ = host_arguments({"controller": broken}, ("controller",), tmp_path)
    proc = subprocess.run([str(c_host), "3", "0.001", *args], env={}, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 1 and "fmi2Instantiate of MaglevController returned NULL" in proc.stderr
    assert "No module named 'maglev_missing_module'" in proc.stderr
    assert re.search(r"maglev-loader: the FMU's Python code failed in Python 3\.\d+\.\d+ \(.*libpython", proc.stderr)


def record_edit(line_edits: dict[str, object]):
    """An edit of resources/maglev_python.txt: ``{key: function of the old value}``."""

    def edit(text: str) -> str:
        lines = []
        for line in text.splitlines():
            key, sep, value = line.partition("=")
            lines.append(f"{key}={line_edits[key](value)}" if sep and key in line_edits else line)
        return "\n".join(lines) + "\n"

    return edit


def test_c_host_is_told_when_the_recorded_python_is_gone(
    fmus: dict[str, Path], c_host: Path, loader: None, tmp_path: Path
) -> None:
    """The venv the FMU was built with deleted (its executable and site-packages gone): the loader
    still starts the recorded libpython, which then takes its modules from whatever it finds, and
    says so once, as a warning naming what is missing and what it runs with. A PYTHONHOME that is
    gone is a clean error (Python itself would abort the host process)."""
    record = "resources/" + build.PYTHON_RECORD
    venv_gone = patched(
        fmus["vehicle"],
        tmp_path / "maglev_vehicle.fmu",
        record,
        record_edit({"executable": lambda v: "/maglev-gone/bin/python", "path": lambda v: f"/maglev-gone/site-packages:{v}"}),
    )
    args, _ = host_arguments({"vehicle": venv_gone}, ("vehicle",), tmp_path)
    proc = subprocess.run([str(c_host), "3", "0.001", *args], env={}, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    warnings = [line for line in proc.stderr.splitlines() if "built with is gone in part" in line]
    assert len(warnings) == 1, proc.stderr[-3000:]
    assert "status 1 maglev-loader" in warnings[0]  # fmi2Warning
    assert "(missing: /maglev-gone/bin/python, /maglev-gone/site-packages); it runs in Python 3." in warnings[0]
    assert re.search(r"with what is left of its module path \(/[^)]*\) and that Python's own site-packages", warnings[0])

    home_gone = patched(fmus["vehicle"], tmp_path / "home_gone.fmu", record, record_edit({"home": lambda v: "/maglev-gone"}))
    args, _ = host_arguments({"vehicle": home_gone}, ("vehicle",), tmp_path)
    proc = subprocess.run([str(c_host), "3", "0.001", *args], env={}, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 1 and "fmi2Instantiate of MaglevVehicle returned NULL" in proc.stderr, proc.stderr[-3000:]
    assert "the Python this FMU was built with is gone: its PYTHONHOME /maglev-gone does not exist" in proc.stderr


def test_without_a_c_compiler_the_build_keeps_pythonfmu_binary_and_prints_the_environment(c_host: Path, tmp_path: Path) -> None:
    env = dict(os.environ, CC=str(tmp_path / "no-such-cc"))
    cmd = [sys.executable, "-m", "orchestrator.cli", "build", "--out", str(tmp_path), "--only", "controller"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=ROOT, env=env)
    assert proc.returncode == 0, proc.stderr
    assert "no C compiler found" in proc.stderr
    line = next(s for s in proc.stderr.splitlines() if "PYTHONHOME=" in s)
    host_env = dict(item.split("=", 1) for item in line.split())
    assert set(host_env) == {"LD_PRELOAD", "PYTHONHOME", "PYTHONPATH"}
    assert Path(host_env["LD_PRELOAD"]).is_file() and "libpython" in host_env["LD_PRELOAD"]
    fmu = tmp_path / "maglev_controller.fmu"
    with zipfile.ZipFile(fmu) as z:
        names = z.namelist()
        assert z.read("binaries/linux64/MaglevController.so") == PYTHONFMU_BINARY.read_bytes()
    assert not [n for n in names if n.endswith(".pythonfmu.so")]
    # with exactly that environment a C host loads and runs pythonfmu's binary (its exit is
    # still pythonfmu's, docs/python_fmus_in_hosts.md)
    args, _ = host_arguments({"controller": fmu}, ("controller",), tmp_path)
    proc = subprocess.run([str(c_host), "20", "0.001", *args], env=host_env, capture_output=True, text=True, timeout=300)
    assert proc.stdout.count("MaglevController") == 4, proc.stderr[-2000:]


# --- process exit -------------------------------------------------------------------------------
EXIT_ORDER_GDB = """
set pagination off
set breakpoint pending on
set confirm off
break finalizePythonInterpreter
commands
silent
info symbol $pc
continue
end
break _ZNSt10shared_ptrIN9pythonfmu7PyStateEED1Ev
commands
silent
info symbol $pc
continue
end
run
quit
"""

RUN_UNITS = textwrap.dedent(
    """
    import sys
    from pathlib import Path
    from orchestrator.fmu_unit import FmuUnit
    from orchestrator.system import UnitSpec
    for fmu in sys.argv[1:]:
        unit = FmuUnit("c", UnitSpec(Path(fmu), {}))
        unit.start(0.0)
        unit.do_step(0.0, 0.001)
        unit.free()
    print("units ran")
    """
)


def exit_events(cmd: list[str], env: dict[str, str] | None, cwd: Path) -> list[tuple[str, str]]:
    """(event, library) at each call of pythonfmu's finalizePythonInterpreter ("finalize") and of
    the static destructor of its interpreter helper ("destructor"), in order, from gdb."""
    gdb = shutil.which("gdb")
    if gdb is None:
        pytest.skip("no gdb")
    script = cwd / "exit_order.gdb"
    script.write_text(EXIT_ORDER_GDB)
    proc = subprocess.run(
        [gdb, "-batch", "-x", str(script), "--args", *cmd], env=env, capture_output=True, text=True, timeout=600, cwd=cwd
    )
    events = []
    for line in proc.stdout.splitlines():
        m = re.match(
            r"(finalizePythonInterpreter|std::shared_ptr<pythonfmu::PyState>::~shared_ptr\(\)) in section \S+ of (.*)", line
        )
        if m:
            events.append(("finalize" if m.group(1).startswith("finalize") else "destructor", m.group(2)))
    return events


def assert_released_before_destructor(events: list[tuple[str, str]], libraries: int) -> None:
    """pythonfmu's defect: the static destructor frees the helper, then finalizePythonInterpreter
    (from the library's ELF destructor) releases the freed block again. Released first, the
    destructor finds an empty pointer."""
    seen = {lib for _, lib in events}
    assert len(seen) == libraries, events
    for lib in seen:
        mine = [event for event, other in events if other == lib]
        assert "destructor" in mine and mine.index("finalize") < mine.index("destructor"), (lib, mine)


def test_python_host_releases_every_pythonfmu_helper_before_its_static_destructor(
    fmus: dict[str, Path], faulty_controller: Path, tmp_path: Path
) -> None:
    """Our master with a plain pythonfmu FMU (its atexit handler) and with ours (the loader)."""
    cmd = [sys.executable, "-c", RUN_UNITS, str(faulty_controller), str(fmus["controller"])]
    env = dict(os.environ, PYTHONPATH=str(ROOT), MAGLEV_JIT="0")
    assert_released_before_destructor(exit_events(cmd, env, tmp_path), libraries=2)


def test_c_host_releases_the_pythonfmu_helper_before_its_static_destructor(
    fmus: dict[str, Path], c_host: Path, loader: None, tmp_path: Path
) -> None:
    args, _ = host_arguments(fmus, build.CORE_FMUS, tmp_path)
    events = exit_events([str(c_host), "2", "0.001", *args], {}, tmp_path)
    assert_released_before_destructor(events, libraries=3)


# --- failures keep their reason -----------------------------------------------------------------
def test_an_fmu_exception_reaches_the_error_message_with_the_unit_name(faulty_controller: Path) -> None:
    from orchestrator.master import run_cosim

    sc = Scenario.from_dict({**SHORT, "cosim": {"controller_fmu": str(faulty_controller)}})
    with pytest.raises(FmuFailure) as err:
        run_cosim(sc, progress=False)
    text = str(err.value)
    assert text.startswith("controller (MaglevFaultyController.fmu): doStep at t = 0.010000 s failed")
    assert "controller logged:" in text
    assert "RuntimeError('faulty controller: simulated failure at t = 0.01')" in text


def test_a_failing_instantiation_is_a_clear_error_with_exit_2(faulty_controller: Path, tmp_path: Path) -> None:
    """pythonfmu returns NULL; fmpy raises a bare Exception, and freeing the unit then called
    fmi2Terminate on NULL: SIGSEGV (exit 139). Now a CosimError with the FMU's own words."""
    broken = patched(
        faulty_controller,
        tmp_path / "broken.fmu",
        "resources/maglev_faulty_controller.py",
        lambda text: text.replace(
            "super().__init__(**kwargs)", "super().__init__(**kwargs)\n        raise ValueError('broken on purpose')"
        ),
    )
    scenario = tmp_path / "broken.toml"
    scenario.write_text(
        f"[run]\nrun_length_m = 20.0\n[guideway]\nn_spans = 2\nmonitor_span = 1\n[cosim]\ncontroller_fmu = '{broken}'\n"
    )
    cmd = [
        sys.executable,
        "-m",
        "orchestrator.cli",
        "run",
        str(scenario),
        "--engine",
        "cosim",
        "--out",
        str(tmp_path / "o"),
        "--quiet",
    ]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert proc.returncode == EXIT_BAD_INPUT, f"exit {proc.returncode}\n{proc.stderr[-2000:]}"
    assert "controller (broken.fmu): fmi2Instantiate failed" in proc.stderr
    assert "ValueError('broken on purpose')" in proc.stderr


def test_a_missing_module_in_our_fmu_is_named_through_the_loader(fmus: dict[str, Path], loader: None, tmp_path: Path) -> None:
    """Our FMU, loggingOn false: the loader still passes pythonfmu's message on (a subprocess:
    the module names of our FMUs are taken in this one)."""
    broken = patched(
        fmus["controller"],
        tmp_path / "maglev_controller.fmu",
        "resources/maglev_controller_fmu.py",
        lambda text: text.replace("import sys\n", "import sys\nimport maglev_missing_module  # noqa\n", 1),
    )
    code = "import sys; from pathlib import Path; from orchestrator.fmu_unit import FmuUnit\n"
    code += "from orchestrator.system import UnitSpec\n"
    code += "FmuUnit('controller', UnitSpec(Path(sys.argv[1]), {})).start(0.0)"
    proc = subprocess.run([sys.executable, "-c", code, str(broken)], capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert "CosimError: controller (maglev_controller.fmu): fmi2Instantiate failed" in proc.stderr, proc.stderr[-2000:]
    assert "No module named 'maglev_missing_module'" in proc.stderr
    assert "the FMU's Python code failed in the Python interpreter of the host process" in proc.stderr


INSTANTIATE_EACH = textwrap.dedent(
    """
    import json, sys
    from fmpy import extract, read_model_description
    from fmpy.fmi2 import FMU2Slave, fmi2CallbackFunctions, fmi2CallbackLoggerTYPE
    out = {}
    for fmu in sys.argv[1:]:
        log = []
        cb = fmi2CallbackFunctions()
        cb.logger = fmi2CallbackLoggerTYPE(lambda env, name, status, cat, msg: log.append(msg.decode()))
        md = read_model_description(fmu)
        s = FMU2Slave(guid=md.guid, unzipDirectory=extract(fmu), modelIdentifier=md.coSimulation.modelIdentifier,
                      instanceName="u")
        try:
            s.instantiate(callbacks=cb, loggingOn=False)
        except Exception as exc:
            out[md.coSimulation.modelIdentifier] = {"instantiated": False, "log": log, "error": str(exc)}
            continue
        s.setupExperiment(startTime=0.0)
        s.enterInitializationMode()
        s.exitInitializationMode()
        s.doStep(0.0, 0.001)
        s.terminate()
        s.freeInstance()
        out[md.coSimulation.modelIdentifier] = {"instantiated": True, "log": log}
    print(json.dumps(out))
    """
)


def test_a_python_without_scipy_is_named_when_the_fmu_is_instantiated(fmus: dict[str, Path], tmp_path: Path) -> None:
    """A host Python that lacks scipy (here a package ``scipy`` on PYTHONPATH that cannot be
    imported): the guideway (its spline) and the controller (its matrix exponential) fail at
    fmi2Instantiate, naming the module and the Python, through the FMI logger; before, they
    failed only at fmi2ExitInitializationMode or the first doStep. The vehicle needs numpy only
    and runs."""
    stub = tmp_path / "stub" / "scipy"
    stub.mkdir(parents=True)
    (stub / "__init__.py").write_text("raise ImportError('scipy is not installed here (a test stub)')\n")
    env = {**os.environ, "PYTHONPATH": str(tmp_path / "stub")}
    keys = ("vehicle", "guideway", "controller")
    proc = subprocess.run(
        [sys.executable, "-c", INSTANTIATE_EACH, *(str(fmus[k]) for k in keys)],
        capture_output=True, text=True, timeout=300, cwd=tmp_path, env=env,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    got = json.loads(proc.stdout.splitlines()[-1])
    assert got["MaglevVehicle"]["instantiated"], got["MaglevVehicle"]
    for ident, module in (("MaglevGuideway", "scipy.interpolate"), ("MaglevController", "scipy.linalg")):
        assert not got[ident]["instantiated"], f"{ident} instantiated in a Python without scipy"
        log = "\n".join(got[ident]["log"])
        assert f"{module} (scipy is not installed here (a test stub))" in log, log
        assert re.search(r"u: the Python that runs this FMU \(Python 3\.\d+\.\d+ at ", log), log


def test_loader_logs_errors_with_logging_off_and_frees_a_failed_instance_safely(
    fmus: dict[str, Path], loader: None, tmp_path: Path
) -> None:
    """A bad parameter: pythonfmu's fatal status, with the reasons logged through the logger
    although loggingOn is false; freeing that instance afterwards is safe (pythonfmu would
    release its Python objects a second time), and every other call is refused."""
    code = textwrap.dedent(
        """
        import sys
        from fmpy import extract, read_model_description
        from fmpy.fmi1 import FMICallException
        from fmpy.fmi2 import FMU2Slave, fmi2CallbackFunctions, fmi2CallbackLoggerTYPE
        log = []
        cb = fmi2CallbackFunctions()
        cb.logger = fmi2CallbackLoggerTYPE(lambda env, name, status, cat, msg: log.append((status, msg.decode())))
        md = read_model_description(sys.argv[1])
        s = FMU2Slave(guid=md.guid, unzipDirectory=extract(sys.argv[1]), modelIdentifier=md.coSimulation.modelIdentifier,
                      instanceName="c")
        s.instantiate(callbacks=cb, loggingOn=False)
        s.setupExperiment(startTime=0.0)
        s.enterInitializationMode()
        s.setReal([next(v.valueReference for v in md.modelVariables if v.name == "T1")], [-1.0])
        try:
            s.exitInitializationMode()
        except FMICallException as exc:
            print("failed:", exc)
        print("doStep after it:", s.dll.fmi2DoStep(s.component, 0.0, 0.001, 1))
        s.fmi2FreeInstance(s.component)
        for status, msg in log:
            print(status, msg)
        print("freed")
        """
    )
    proc = subprocess.run(
        [sys.executable, "-c", code, str(fmus["controller"])], capture_output=True, text=True, timeout=300, cwd=tmp_path
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "status 4 (fatal)" in proc.stdout
    assert re.search(r"^3 c: bad parameter: T1 = -1.0", proc.stdout, re.M), proc.stdout
    assert "doStep after it: 4" in proc.stdout
    assert "4 the instance failed before (fmi2Fatal): only fmi2FreeInstance is allowed" in proc.stdout
    assert proc.stdout.rstrip().endswith("freed")


# --- FMU states, memory -------------------------------------------------------------------------
def test_fmu_states_taken_for_rollback_are_freed(fmus: dict[str, Path]) -> None:
    unit = FmuUnit("controller", UnitSpec(fmus["controller"], {}))
    unit.start(0.0)
    freed = []
    real_free = unit.slave.fmi2FreeFMUstate

    def counting_free(component, state):
        freed.append(ctypes.cast(state, ctypes.POINTER(ctypes.c_void_p)).contents.value)
        return real_free(component, state)

    unit.slave.fmi2FreeFMUstate = counting_free
    states = []
    for k in range(5):
        states.append(unit.get_state().value)
        unit.do_step(k * 0.001, 0.001)
        unit.set_state(unit._state)
    assert freed == states[:4]  # each new state frees the one before
    unit.free()
    assert freed == states  # and freeing the unit frees the last


MEMORY_RUNS = textwrap.dedent(
    """
    import ctypes, gc, json, sys
    from orchestrator.master import run_cosim
    from orchestrator.scenario import load_scenario
    from orchestrator.system import system_for_scenario
    libc = ctypes.CDLL(None)
    def rss_mib():
        gc.collect()
        libc.malloc_trim(0)  # freed heap back to the system: RSS is then what is still in use
        with open("/proc/self/status") as f:
            return next(int(line.split()[1]) for line in f if line.startswith("VmRSS")) / 1024
    scenario = load_scenario(sys.argv[1]).with_values(run={"run_length_m": 1.0})
    system = system_for_scenario(scenario)
    rss = []
    for k in range(200):
        run_cosim(scenario, progress=False, system=system, iterations=k % 2)  # rollback off and on
        if k % 10 == 9 and k >= 49:
            rss.append((k + 1, rss_mib()))
    print(json.dumps(rss))
    """
)


@pytest.mark.slow
def test_memory_stays_flat_over_200_runs_in_one_process_rollback_on_and_off(fmus: dict[str, Path]) -> None:
    """Before: every FMU state taken for rollback leaked, and every instantiation leaked the
    classes of the FMU script that pythonfmu runs again: ~280 KiB per run of 1 m (half of
    them with rollback), 41 MiB over these 200 runs. The resident memory is sampled every 10
    runs after the first 50 (caches warm); its trend must be flat."""
    proc = subprocess.run(
        [sys.executable, "-c", MEMORY_RUNS, str(ROOT / "scenarios" / "quick_100m.toml")],
        capture_output=True,
        text=True,
        timeout=900,
        cwd=ROOT,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    runs, rss = np.array(json.loads(proc.stdout.splitlines()[-1])).T
    growth_kib_per_run = np.polyfit(runs, rss, 1)[0] * 1024
    assert growth_kib_per_run < 30.0, list(zip(runs, rss))


# --- numba's cache of the FMUs' kernels ---------------------------------------------------------
FOREIGN_RUN = textwrap.dedent(
    """
    import sys
    from fmpy import read_model_description
    from fmpy.fmi2 import FMU2Slave
    folder, fmu = sys.argv[1], sys.argv[2]
    md = read_model_description(fmu)
    s = FMU2Slave(guid=md.guid, unzipDirectory=folder, modelIdentifier=md.coSimulation.modelIdentifier, instanceName="c")
    s.instantiate()
    s.setupExperiment(startTime=0.0)
    s.enterInitializationMode()
    s.exitInitializationMode()
    for k in range(3):
        s.doStep(k * 0.001, 0.001)
    print(sys.modules["maglev_guideway_model"].__file__)
    """
)


def cache_files(root: Path) -> dict[str, float]:
    return {str(p.relative_to(root)): p.stat().st_mtime for p in root.rglob("*") if p.suffix in (".nbi", ".nbc")}


def test_fmu_kernels_compile_once_wherever_the_fmu_is_unpacked(fmus: dict[str, Path], tmp_path: Path) -> None:
    """Two foreign runs in fresh processes from two fresh unpack folders: the model module
    comes from one stable copy, and the second run finds every kernel compiled (before:
    numba's index is keyed on the source path, so each unpack folder compiled again)."""
    env = dict(os.environ, XDG_CACHE_HOME=str(tmp_path / "cache"))
    env.pop("NUMBA_CACHE_DIR", None)
    env.pop("MAGLEV_JIT", None)
    root = tmp_path / "cache" / "maglev-numba"
    files, used = [], []
    for run in ("a", "b"):
        folder = unpack(fmus["guideway"], tmp_path / run)
        cmd = [sys.executable, "-c", FOREIGN_RUN, str(folder), str(fmus["guideway"])]
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600, env=env, cwd=tmp_path)
        assert proc.returncode == 0, proc.stderr[-2000:]
        used.append(proc.stdout.split()[-1])
        files.append(cache_files(root))
    assert used[0] == used[1] and Path(used[0]).parent.parent == root
    assert Path(used[0]).parent.name.startswith("fmu-maglev_guideway_model-")
    assert files[0] and files[1] == files[0]  # nothing compiled (or written) again


def test_stable_copy_is_made_once_and_atomically_by_concurrent_processes(tmp_path: Path) -> None:
    module = tmp_path / "src" / "maglev_demo_model.py"
    module.parent.mkdir()
    module.write_text("X = 1\n")
    code = (
        "import sys; from pathlib import Path; from fmus import maglev_fmu_support as s; print(s.stable_copy(Path(sys.argv[1])))"
    )
    env = dict(os.environ, XDG_CACHE_HOME=str(tmp_path / "cache"), PYTHONPATH=str(ROOT))
    procs = [
        subprocess.Popen([sys.executable, "-c", code, str(module)], stdout=subprocess.PIPE, text=True, env=env) for _ in range(4)
    ]
    paths = {p.communicate(timeout=120)[0].strip() for p in procs}
    assert len(paths) == 1
    copy = Path(paths.pop())
    assert copy.read_text() == "X = 1\n" and copy.parent.parent == tmp_path / "cache" / "maglev-numba"
    assert [p.name for p in copy.parent.parent.iterdir()] == [copy.parent.name]  # no staging folder left


def test_the_cache_keeps_the_most_recently_used_versions(tmp_path: Path) -> None:
    root = tmp_path / "maglev-numba"
    now = time.time()
    ages_h = [50, 40, 30, 20, 10, 0.1]  # hours since the last use of versions 0..5 (5: a few minutes)
    for i, age in enumerate(ages_h):
        folder = root / f"fmu-maglev_x_model-{i:016x}"
        (folder / "numba").mkdir(parents=True)
        os.utime(folder, (now - age * 3600, now - age * 3600))
    (root / "fmu-maglev_other_model-0000000000000000").mkdir()  # another FMU: its own versions
    kind = re.compile(r"fmu-maglev_x_model-[0-9a-f]{16}")
    removed = support.prune_cache(root, kind, keep=2, grace_s=3600)
    assert sorted(p.name[-1] for p in removed) == ["0", "1", "2", "3"]
    assert sorted(p.name for p in root.iterdir()) == [
        "fmu-maglev_other_model-0000000000000000",
        "fmu-maglev_x_model-0000000000000004",
        "fmu-maglev_x_model-0000000000000005",
    ]
    # a version used within the grace period is never removed, even beyond the bound
    os.utime(root / "fmu-maglev_x_model-0000000000000004", (now - 60, now - 60))
    assert support.prune_cache(root, kind, keep=0, grace_s=3600) == []


def test_a_new_version_prunes_the_old_ones(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    module = tmp_path / "src" / "maglev_demo_model.py"
    module.parent.mkdir()
    old = time.time() - 10 * support.CACHE_GRACE_S
    for version in range(support.CACHE_VERSIONS_KEPT + 3):
        module.write_text(f"VERSION = {version}\n")
        os.utime(support.stable_copy(module).parent, (old + version, old + version))
    versions = [p for p in support.cache_root().iterdir() if p.name.startswith("fmu-maglev_demo_model-")]
    assert len(versions) == support.CACHE_VERSIONS_KEPT
    newest = {(p / "maglev_demo_model.py").read_text() for p in versions}
    assert newest == {f"VERSION = {v}\n" for v in range(3, support.CACHE_VERSIONS_KEPT + 3)}


def test_each_unit_keeps_its_own_messages(fmus: dict[str, Path], faulty_controller: Path) -> None:
    """The faulty controller started first, another unit after it: the failure's text is in the
    faulty unit's error and nowhere else (fmpy's logger proxy would have sent every unit's
    messages to the unit started last)."""
    faulty = FmuUnit("faulty", UnitSpec(faulty_controller, {}))
    other = FmuUnit("other", UnitSpec(fmus["controller"], {}))
    try:
        faulty.start(0.0)
        other.start(0.0)
        with pytest.raises(FmuFailure, match=r"(?s)faulty \(MaglevFaultyController.fmu\).*faulty logged:.*simulated failure"):
            faulty.do_step(0.02, 0.001)
        assert not other.messages
    finally:
        faulty.free()
        other.free()
