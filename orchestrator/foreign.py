"""Runs of an exported SSP archive (``maglev export-ssp``) in other tools' co-simulation masters.

Each run records the six responses compared with the monolithic engine (air gaps, car body
and bogie accelerations, midspan deflection, currents, voltages) after every macro step and
returns ``{"time": t, "unit.var": values}`` for ``t = h .. n h``. The masters (:data:`MASTERS`):

- ``libcosim``: the OSP engine (libcosimpy), its own SSP loader (``from_ssp_file``);
- ``libcosim-api``: the same engine with the system built through its API: our FMUs as
  built (their defaults are the Fig. 7 case), the archive's parameter values set with
  libcosim's initial-value calls, the same connections (``orchestrator.ssp.links``);
- ``fmpy``: fmpy's SSP master, ``simulate_ssp(archive, stop_time=..., step_size=...)``, nothing else;
- ``ecos``: ecospy's SSP loader (``EcosSimulation(ssp_path=..., step_size=...)``),
  ``init(parameter_set="scenario")`` (ecos applies no binding unless a set is named: :func:`run_ecos`);
- ``ecos-cli``: the ecos command-line tool that ecospy ships (a C++ host with no Python inside:
  our FMUs' loader starts the Python they were built for), run with an environment that
  names no Python (:func:`run_ecos_cli`);
- ``cofmupy``: cofmupy's Coordinator, Jacobi (its default), on the archive's FMUs and
  connections with no initialization values (it sets and reads Real variables only);
- ``cofmupy-gauss-seidel``: the same in Gauss-Seidel, the units stepped guideway, vehicle,
  controller (``cofmupy-gauss-seidel:vehicle,guideway,controller`` for another order);
- ``fmu-container`` / ``fmu-container-sequential``: the fmu-manipulation-toolbox's FMU
  container (``fmucontainer``) of the three FMUs with the archive's links, in its default
  (parallel: all step, then all exchange) or sequential mode, run by fmpy's FMU2Slave.

Every master here frees the FMUs and unloads their libraries at the end, which pythonfmu
FMUs may not survive in a process that goes on: :func:`run_in_subprocess` runs each in a
process of its own. cofmupy pins fmpy 0.3.20 and pythonfmu 0.6.3, so it cannot share the
project's environment: it runs in a virtual environment of its own (:func:`cofmupy_python`).

This module is also the script the subprocess runs (``python foreign.py MASTER ...``); its
top level imports only the standard library and numpy, so it runs in cofmupy's environment,
where this project is not installed.
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import time
import zipfile
from pathlib import Path
from typing import Any
from xml.etree import ElementTree as ET

import numpy as np

MASTERS = (
    "libcosim",
    "libcosim-api",
    "fmpy",
    "ecos",
    "ecos-cli",
    "cofmupy",
    "cofmupy-gauss-seidel",
    "fmu-container",
    "fmu-container-sequential",
)
STEP_ORDER = ("guideway", "vehicle", "controller")
COFMUPY_REQUIREMENT = "cofmupy==1.0.0"  # it pins fmpy==0.3.20 and pythonfmu==0.6.3


def _n(name: str, n: int) -> list[str]:
    return [f"{name}[{i + 1}]" for i in range(n)]


# unit -> outputs recorded after each step
RECORD: dict[str, list[str]] = {
    "vehicle": [*_n("airgap", 16), "carbody_acc", *_n("bogie_acc", 4), *_n("current", 8)],
    "guideway": ["deflection_mid"],
    "controller": _n("voltage", 8),
}
# record key -> ecos's name of the variable ("unit::var")
ECOS_RECORD = [(f"{u}.{v}", f"{u}::{v}") for u, names in RECORD.items() for v in names]
# RunResult channel -> (unit, outputs), as orchestrator.compare.largest_differences compares them
CHANNELS: dict[str, tuple[str, list[str]]] = {
    "airgap": ("vehicle", _n("airgap", 16)),
    "carbody_acc": ("vehicle", ["carbody_acc"]),
    "bogie_acc": ("vehicle", _n("bogie_acc", 4)),
    "deflection_mid": ("guideway", ["deflection_mid"]),
    "current": ("vehicle", _n("current", 8)),
    "voltage": ("controller", _n("voltage", 8)),
}
# issue 11's targets for a generic master at 1 ms: largest difference from the monolithic
# engine relative to its peak
TARGETS = {"airgap": 0.02, "carbody_acc": 0.02, "bogie_acc": 0.05, "deflection_mid": 0.02, "current": 0.02, "voltage": 0.25}
SSP_NS = {
    "ssd": "http://ssp-standard.org/SSP1/SystemStructureDescription",
    "ssv": "http://ssp-standard.org/SSP1/SystemStructureParameterValues",
}


def n_steps(stop_time_s: float, step_s: float) -> int:
    return max(1, int(round(stop_time_s / step_s)))


def _record_arrays(n: int) -> dict[str, np.ndarray]:
    return {f"{u}.{v}": np.empty(n) for u, names in RECORD.items() for v in names}


def as_run_result(data: dict[str, np.ndarray], scenario: Any, engine: str) -> Any:
    """A record as a :class:`orchestrator.results.RunResult` of ``scenario`` (the channels
    of :data:`CHANNELS`), to compare with :func:`orchestrator.compare.largest_differences`."""
    from orchestrator.results import RunResult

    channels = {}
    for key, (unit, names) in CHANNELS.items():
        values = np.stack([data[f"{unit}.{name}"] for name in names], axis=-1)
        channels[key] = values[:, 0] if len(names) == 1 else values
    return RunResult(scenario=scenario, engine=engine, time=np.asarray(data["time"]), channels=channels)


def missed_targets(differences: dict[str, float | None]) -> dict[str, float | None]:
    """The responses whose difference is not within :data:`TARGETS` (none: all met)."""
    return {k: v for k, v in differences.items() if not (v is not None and v <= TARGETS[k])}


def available(master: str) -> str | None:
    """Why ``master`` cannot run here (None: it can). cofmupy counts as available: its
    environment is made on first use (:func:`cofmupy_python`)."""
    import importlib.util

    kind = master.partition(":")[0]
    modules = {"libcosim": "libcosimpy", "libcosim-api": "libcosimpy", "fmpy": "fmpy", "ecos": "ecospy", "ecos-cli": "ecospy"}
    module = modules.get(kind)
    if module and importlib.util.find_spec(module) is None:
        return f"{module} is not installed"
    if kind.startswith("fmu-container") and not Path(sys.executable).with_name("fmucontainer").is_file():
        return "fmu-manipulation-toolbox (fmucontainer) is not installed"
    return None


# --- the archive, read with the standard library ---------------------------------------------------
def read_archive(ssp: Path | str, into: Path | str | None = None) -> dict[str, Any]:
    """What a tool without an SSP reader takes from the archive: ``fmus`` (unit -> path of
    the FMU extracted into ``into``; none extracted without it), ``links``
    ``[(src unit, src var, dst unit, dst var)]`` and ``parameters`` (unit -> {name: typed value})."""
    with zipfile.ZipFile(ssp) as zf:
        root = ET.fromstring(zf.read("SystemStructure.ssd"))
        fmus: dict[str, Path] = {}
        parameters: dict[str, dict[str, Any]] = {}
        for comp in root.iterfind(".//ssd:Component", SSP_NS):
            unit, source = comp.get("name"), comp.get("source")
            if into is not None:
                fmus[unit] = Path(into) / Path(source).name
                fmus[unit].write_bytes(zf.read(source))
            values = parameters.setdefault(unit, {})
            for p in comp.iterfind(".//ssv:Parameter", SSP_NS):
                kind = p[0]
                tag, text = kind.tag.split("}")[1], kind.get("value")
                values[p.get("name")] = {
                    "Real": float,
                    "Integer": int,
                    "Boolean": lambda s: s == "true",
                }.get(tag, str)(text)
    links = [
        (c.get("startElement"), c.get("startConnector"), c.get("endElement"), c.get("endConnector"))
        for c in root.iterfind(".//ssd:Connection", SSP_NS)
    ]
    return {"fmus": fmus, "links": links, "parameters": parameters}


# --- the masters ------------------------------------------------------------------------------------
def run_ecos(ssp: Path | str, stop_time_s: float, step_s: float) -> dict[str, np.ndarray]:
    """ecospy (the ecos engine): its SSP loader, ``init(parameter_set="scenario")``, ``step()``.

    ecos gathers the ``ssv:ParameterSet`` s of all components by their ``name`` and applies
    none unless ``init`` names one, and then only the sets of that name: the archive names
    every component's set ``scenario`` (``orchestrator.ssp.PARAMETER_SET``). Without it the
    run takes the FMUs' start values, which the archive sets to the same values. Its fixed-step algorithm
    steps every FMU (inputs set, ``doStep``, outputs read), transfers the connections, then
    sets the inputs and reads the outputs once more: the recorded values are read after the
    new inputs are set. ecos's library needs ``libtbb.so.12``: :func:`load_tbb`.
    """
    load_tbb()
    from ecospy import EcosLib, EcosSimulation

    from orchestrator.ssp import PARAMETER_SET

    EcosLib.set_log_level("warn")
    n = n_steps(stop_time_s, step_s)
    out = _record_arrays(n)
    sim = EcosSimulation(ssp_path=str(ssp), step_size=step_s)
    try:
        if not sim.init(parameter_set=PARAMETER_SET):
            raise RuntimeError(f"ecos: init failed: {EcosLib.get_last_error()}")
        for k in range(n):
            sim.step(1)
            for key, ident in ECOS_RECORD:
                out[key][k] = sim.get_real(ident)
        sim.terminate()
    finally:
        sim.free()
    out["time"] = step_s * np.arange(1, n + 1)
    return out


def ecos_tool() -> tuple[Path, Path | None]:
    """The ecos command-line tool that ecospy ships, and :func:`tbb_folder`. Raises
    ImportError when either is missing."""
    import importlib.util

    spec = importlib.util.find_spec("ecospy")
    if spec is None or not spec.submodule_search_locations:
        raise ImportError("ecospy is not installed")
    tool = Path(next(iter(spec.submodule_search_locations))) / "binaries" / "ecos"
    if not tool.is_file():
        raise ImportError(f"ecospy has no command-line tool at {tool}")
    return tool, tbb_folder()


def run_ecos_cli(ssp: Path | str, stop_time_s: float, step_s: float) -> dict[str, np.ndarray]:
    """``ecos simulate --path ARCHIVE --stopTime T --stepSize H --parameterSet scenario``, the
    ecos command-line tool, and its CSV record (all variables after each step, written with
    6 decimals: 1 um of air gap, far below the targets).

    The tool is a C++ host without Python: it is run with an environment that holds only
    ``PATH``, the folder of ecos's own ``libtbb.so.12`` (``LD_LIBRARY_PATH``) and where the
    user's caches are (``HOME``, ``XDG_CACHE_HOME``), nothing of Python; the FMUs' loader
    finds the interpreter they were built for. A run that fails, or an exit status other
    than 0 (e.g. an abort at exit), raises RuntimeError with the tool's output. The wheel
    may drop the tool's execute bit, so a copy is run."""
    import shutil

    from orchestrator.ssp import PARAMETER_SET

    tool, tbb = ecos_tool()
    n = n_steps(stop_time_s, step_s)
    with tempfile.TemporaryDirectory(prefix="maglev-ecos-cli-") as tmp:
        exe, archive = Path(tmp) / "ecos", Path(tmp) / "system.ssp"
        shutil.copy(tool, exe)
        exe.chmod(0o755)
        shutil.copy(ssp, archive)
        env = {"PATH": "/usr/bin:/bin"}
        env.update({k: os.environ[k] for k in ("HOME", "XDG_CACHE_HOME") if k in os.environ})
        if tbb is not None:
            env["LD_LIBRARY_PATH"] = str(tbb)
        # half a step beyond the last: ecos adds up t += h, and 9000 steps of 1 ms end a rounding
        # short of 9.0 s, so a stop time of exactly n h records n - 1 steps
        stop = repr((n + 0.5) * step_s)
        cmd = [str(exe), "simulate", "--path", archive.name, "--stopTime", stop, "--stepSize", repr(step_s)]
        cmd += ["--parameterSet", PARAMETER_SET, "--noParallel", "--logLevel", "warn"]
        proc = subprocess.run(cmd, cwd=tmp, env=env, capture_output=True, text=True, timeout=1800, stdin=subprocess.DEVNULL)
        record = Path(tmp) / "system.csv"
        if proc.returncode != 0 or not record.is_file():
            raise RuntimeError(f"ecos simulate failed (exit {proc.returncode}):\n{proc.stdout[-2000:]}\n{proc.stderr[-4000:]}")
        with record.open() as f:
            header = [name.strip() for name in f.readline().split(",")]
        column = {name.partition("[REAL]")[0]: i for i, name in enumerate(header) if name.endswith("[REAL]")}
        used = [column[ident] for _key, ident in ECOS_RECORD]  # Real columns only (String parameters are logged too)
        rows = np.loadtxt(record, delimiter=",", skiprows=2, usecols=used, ndmin=2)  # row 0: the initial point
    if rows.shape[0] < n:
        raise RuntimeError(f"ecos simulate recorded {rows.shape[0]} steps, expected {n}")
    rows = rows[:n]
    out = {key: rows[:, i].copy() for i, (key, _ident) in enumerate(ECOS_RECORD)}
    out["time"] = step_s * np.arange(1, n + 1)
    return out


def tbb_folder() -> Path | None:
    """The folder of ecos's threading library ``libtbb.so.12`` when it is PyPI's ``tbb``
    wheel's copy in the environment's ``lib/``, which no library search path names; None
    when a system copy (Debian's ``libtbb12``) is found as usual. ImportError: neither."""
    import ctypes.util

    for folder in (Path(sys.prefix) / "lib", Path(sys.base_prefix) / "lib"):
        if (folder / "libtbb.so.12").is_file():
            return folder
    if ctypes.util.find_library("tbb") is None:
        raise ImportError("ecos needs libtbb.so.12: pip install tbb (or apt-get install libtbb12)")
    return None


def load_tbb() -> None:
    """Make ``libtbb.so.12`` loadable for ecos's library (:func:`tbb_folder`): PyPI's copy,
    loaded first by its full path, is found by the library; a system copy needs nothing."""
    import ctypes

    folder = tbb_folder()
    if folder is not None:
        ctypes.CDLL(str(folder / "libtbb.so.12"), mode=ctypes.RTLD_GLOBAL)


def run_cofmupy(
    ssp: Path | str, stop_time_s: float, step_s: float, method: str = "jacobi", order: tuple[str, ...] | None = None
) -> dict[str, np.ndarray]:
    """cofmupy's Coordinator on the archive's FMUs and connections (as a config dict: cofmupy
    reads no SSP), with no ``initialization`` values.

    cofmupy handles Real variables only: it sets every input before each ``doStep`` and reads
    every output after it, all with ``setReal``/``getReal``. Every other ``get*``/``set*``
    call on the FMUs is counted (``non_real_calls``, with their names in ``non_real_names``):
    there must be none. ``method``: ``jacobi`` or ``gauss_seidel``; ``order``: the order in
    which Gauss-Seidel steps the three units (cofmupy's own order is that of a Python set,
    which changes from process to process with string hash randomisation).
    """
    from cofmupy import Coordinator
    from fmpy.fmi2 import FMU2Slave

    non_real: list[str] = []
    for name in ("getInteger", "getBoolean", "getString", "setInteger", "setBoolean", "setString"):
        original = getattr(FMU2Slave, name)

        def counted(self, vr, *args, _name=name, _original=original):
            non_real.append(f"{_name}{list(vr)}")
            return _original(self, vr, *args)

        setattr(FMU2Slave, name, counted)
    n = n_steps(stop_time_s, step_s)
    with tempfile.TemporaryDirectory(prefix="maglev-cofmupy-") as tmp:
        archive = read_archive(ssp, tmp)
        targets: dict[tuple[str, str], list[dict[str, str]]] = {}
        for su, sv, du, dv in archive["links"]:
            targets.setdefault((su, sv), []).append({"id": du, "variable": dv})
        config = {
            "fmus": [{"id": unit, "path": str(path)} for unit, path in archive["fmus"].items()],
            "connections": [{"source": {"id": su, "variable": sv}, "target": t} for (su, sv), t in targets.items()],
            "cosim_method": method,
        }
        coordinator = Coordinator()
        coordinator.start(config)
        natural = [list(group) for group in coordinator.master.sequence_order]
        if order is not None:  # the three units form one loop: one group, stepped in this order
            coordinator.master.sequence_order = [list(order)]
        for _ in range(n):
            coordinator.do_step(step_s)
        results = coordinator.get_results()
    out = {f"{u}.{v}": np.asarray(results[(u, v)], dtype=float)[:n] for u, names in RECORD.items() for v in names}
    out["time"] = step_s * np.arange(1, n + 1)
    out["non_real_calls"] = np.array(len(non_real))
    out["non_real_names"] = np.array(sorted(set(non_real))[:20], dtype=str)
    out["cofmupy_order"] = np.array(",".join(",".join(g) for g in natural))
    return out


def build_container(ssp: Path | str, folder: Path | str, sequential: bool) -> Path:
    """The fmu-manipulation-toolbox container FMU of the archive (``fmucontainer``): its three
    FMUs in the order guideway, vehicle, controller, the archive's links and the recorded
    responses as outputs, its internal step the archive's step.

    ``-no-auto-link`` matters: by default the toolbox also links every output to an input
    of the same name, which adds the controller's ``voltage_rate`` -> vehicle links the
    archive leaves out, and with them a generic master's loop is unstable (contact at
    0.29 s on quick_100m). The toolbox's SSP import exposes no unconnected output, so the
    container is described by its CSV format instead."""
    folder = Path(folder)
    archive = read_archive(ssp, folder)
    names = {unit: path.name for unit, path in archive["fmus"].items()}
    rows = ["rule;from_fmu;from_port;to_fmu;to_port"]
    rows += [f"FMU;{names[u]};;;" for u in STEP_ORDER]
    rows += [f"LINK;{names[su]};{sv};{names[du]};{dv}" for su, sv, du, dv in archive["links"]]
    rows += [f"OUTPUT;{names[u]};{v};;{u}.{v}" for u, vs in RECORD.items() for v in vs]
    (folder / "maglev_container.csv").write_text("\n".join(rows) + "\n")
    with zipfile.ZipFile(ssp) as zf:
        root = ET.fromstring(zf.read("SystemStructure.ssd"))
    algorithm = root.find(".//{http://opensimulationplatform.com/SSP/OSPAnnotations}FixedStepAlgorithm")
    step = float(algorithm.get("baseStepSize")) if algorithm is not None else 1e-3
    tool = Path(sys.executable).with_name("fmucontainer")
    cmd = [str(tool), "-container", f"maglev_container.csv:{step!r}", "-fmu-directory", str(folder)]
    cmd += ["-no-auto-input", "-no-auto-output", "-no-auto-link"] + (["-sequential"] if sequential else [])
    proc = subprocess.run(cmd, cwd=folder, capture_output=True, text=True, timeout=300, stdin=subprocess.DEVNULL)
    fmu = folder / "maglev_container.fmu"
    if proc.returncode != 0 or not fmu.is_file():
        raise RuntimeError(f"fmucontainer failed (exit {proc.returncode}):\n{proc.stdout[-2000:]}\n{proc.stderr[-3000:]}")
    return fmu


def run_container(ssp: Path | str, stop_time_s: float, step_s: float, sequential: bool) -> dict[str, np.ndarray]:
    """The container FMU (:func:`build_container`) stepped by fmpy at ``step_s``, its outputs
    read after each step."""
    from fmpy import extract, read_model_description
    from fmpy.fmi2 import FMU2Slave

    n = n_steps(stop_time_s, step_s)
    with tempfile.TemporaryDirectory(prefix="maglev-container-") as tmp:
        fmu = build_container(ssp, tmp, sequential)
        md = read_model_description(str(fmu))
        refs = {v.name: v.valueReference for v in md.modelVariables if v.causality == "output"}
        keys = [f"{u}.{v}" for u, names in RECORD.items() for v in names]
        slave = FMU2Slave(
            guid=md.guid,
            unzipDirectory=extract(str(fmu), unzipdir=str(Path(tmp) / "unpacked")),
            modelIdentifier=md.coSimulation.modelIdentifier,
            instanceName="maglev",
        )
        slave.instantiate()
        slave.setupExperiment(startTime=0.0)
        slave.enterInitializationMode()
        slave.exitInitializationMode()
        out = _record_arrays(n)
        vrs = [refs[k] for k in keys]
        for k in range(n):
            slave.doStep(currentCommunicationPoint=k * step_s, communicationStepSize=step_s)
            for key, value in zip(keys, slave.getReal(vrs)):
                out[key][k] = value
        slave.terminate()
        slave.freeInstance()
    out["time"] = step_s * np.arange(1, n + 1)
    return out


def run_here(master: str, ssp: Path | str, stop_time_s: float, step_s: float) -> dict[str, np.ndarray]:
    """Run ``master`` on the archive in this process (which may not survive the library
    unloading at the end of the run: use :func:`run_in_subprocess`)."""
    kind, _, option = master.partition(":")
    if kind == "ecos":
        return run_ecos(ssp, stop_time_s, step_s)
    if kind == "ecos-cli":
        return run_ecos_cli(ssp, stop_time_s, step_s)
    if kind == "cofmupy":
        return run_cofmupy(ssp, stop_time_s, step_s)
    if kind == "cofmupy-gauss-seidel":
        return run_cofmupy(ssp, stop_time_s, step_s, "gauss_seidel", tuple(option.split(",")) if option else STEP_ORDER)
    if kind in ("fmu-container", "fmu-container-sequential"):
        return run_container(ssp, stop_time_s, step_s, sequential=kind.endswith("sequential"))
    from orchestrator.ssp import simulate_with_fmpy, simulate_with_libcosim

    if kind == "fmpy":
        return simulate_with_fmpy(ssp, stop_time_s, step_s)
    if kind == "libcosim":
        return simulate_with_libcosim(n_steps(stop_time_s, step_s), step_s, RECORD, ssp=ssp)
    if kind == "libcosim-api":
        return simulate_with_libcosim(n_steps(stop_time_s, step_s), step_s, RECORD, system=_built_system(ssp))
    raise ValueError(f"unknown master {master!r}: one of {list(MASTERS)}")


def _built_system(ssp: Path | str):
    """The archive's FMUs (extracted next to the run: a process of its own, :func:`run_in_subprocess`)
    with its parameter values, wired as a generic master wires them (the archive's links)."""
    from orchestrator.system import SystemDescription, UnitSpec, default_connections

    archive = read_archive(ssp, tempfile.mkdtemp(prefix="maglev-archive-"))
    units = {unit: UnitSpec(archive["fmus"][unit], archive["parameters"][unit]) for unit in STEP_ORDER}
    return SystemDescription(units=units, connections=default_connections(), step_order=list(STEP_ORDER))


# --- in a process of its own ------------------------------------------------------------------------
def run_in_subprocess(
    master: str, ssp: Path | str, stop_time_s: float, step_s: float, python: str | None = None, timeout_s: float = 1800
) -> dict[str, np.ndarray]:
    """:func:`run_here` in a fresh process (``python``: its interpreter; default this one, or
    cofmupy's from :func:`cofmupy_python` for the cofmupy masters). The record has
    ``wall_time_s`` too."""
    if master.partition(":")[0] not in MASTERS:
        raise ValueError(f"unknown master {master!r}: one of {list(MASTERS)}")
    if python is None and master.startswith("cofmupy"):
        python = str(cofmupy_python())
    with tempfile.TemporaryDirectory(prefix="maglev-foreign-") as tmp:
        out = Path(tmp) / "record.npz"
        # -P: not this folder first on sys.path (its module names would shadow others')
        cmd = [python or sys.executable, "-P", str(Path(__file__).resolve()), master, str(Path(ssp).resolve()), str(out)]
        cmd += [repr(float(stop_time_s)), repr(float(step_s))]
        t0 = time.perf_counter()
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s, stdin=subprocess.DEVNULL, cwd=tmp)
        wall = time.perf_counter() - t0
        if proc.returncode != 0 or not out.is_file():
            raise RuntimeError(f"{master} run failed (exit {proc.returncode}):\n{proc.stdout[-2000:]}\n{proc.stderr[-4000:]}")
        data = dict(np.load(out))
    data["wall_time_s"] = np.array(wall)
    return data


def cofmupy_python(folder: Path | str | None = None) -> Path:
    """The interpreter of a virtual environment with cofmupy, made on first use.

    ``$MAGLEV_COFMUPY_PYTHON`` names one to use instead. Otherwise the environment is
    ``folder`` (default ``~/.cache/maglev-cosim/cofmupy-1.0.0``), made there once: about
    50 s (measured; pip's download is ~40 s of it with or without its cache), ~1 GB on disk. It has no numba: the FMUs
    run their kernels as plain numpy there (docs/interface.md), which also checks that path.
    """
    if os.environ.get("MAGLEV_COFMUPY_PYTHON"):
        return Path(os.environ["MAGLEV_COFMUPY_PYTHON"])
    folder = Path(folder) if folder else Path.home() / ".cache" / "maglev-cosim" / COFMUPY_REQUIREMENT.replace("==", "-")
    python = folder / "bin" / "python"
    ready = folder / ".ready"
    if ready.is_file() and python.is_file():
        return python
    import shutil
    import venv

    shutil.rmtree(folder, ignore_errors=True)
    venv.create(folder, with_pip=True)
    pip = [str(python), "-m", "pip", "install", "--quiet", "--disable-pip-version-check", COFMUPY_REQUIREMENT]
    proc = subprocess.run(pip, capture_output=True, text=True, timeout=1200, stdin=subprocess.DEVNULL)
    if proc.returncode != 0:
        raise RuntimeError(f"could not install {COFMUPY_REQUIREMENT} into {folder}:\n{proc.stderr[-3000:]}")
    ready.write_text(COFMUPY_REQUIREMENT + "\n")
    return python


def main(argv: list[str]) -> int:
    master, ssp, out, stop, step = argv
    data = run_here(master, ssp, float(stop), float(step))
    np.savez(out, **data)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
