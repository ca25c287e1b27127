"""Build the vehicle, guideway and controller FMUs (FMI 2.0 co-simulation, pythonfmu).

Each FMU ships its wrapper script, its model module, the shared support module (and, for
the guideway, the profile CSV) in ``resources/``, so it runs on any machine with Python,
numpy and scipy, without this project installed. After pythonfmu has written the FMU,
:func:`finish_model_description` adds what pythonfmu leaves out: units, a default
experiment, and the true ModelStructure (output dependencies and InitialUnknowns), so that
a master knows which outputs have direct feedthrough.

One support module, one name per FMU (pythonfmu issue 228: two FMUs whose modules share a
name cannot be loaded in one process). What the four wrappers share lives once, in
``fmus/maglev_fmu_support.py``, which the wrappers (and the controller model modules) import
as ``import fmus.maglev_fmu_support as support`` or ``from fmus.maglev_fmu_support import ...``.
The build ships it as ``resources/<fmu>_fmu_support.py`` (:attr:`FmuSpec.support_module`,
e.g. ``maglev_vehicle_fmu_support``) and rewrites exactly those import lines in the staged
copies of the script and the model (:func:`stage_source`); any other import of ``fmus`` in
them is an error. Inside an FMU the support module therefore always comes from that FMU's
own ``resources/`` under a name no other FMU uses, so FMUs built from different versions
of it never share a module; in the source tree the same lines import the package module.

The linux64 binary of each FMU is our loader (``fmus/loader/maglev_fmu_loader.c``, compiled
here with the system C compiler) in front of pythonfmu's binary, which it ships beside it as
``<modelIdentifier>.pythonfmu.so``; ``resources/maglev_python.txt`` records the Python the FMU
was built with (:func:`python_record`), which the loader starts in a host that has no Python
of its own (docs/python_fmus_in_hosts.md). Without a C compiler the binary stays pythonfmu's, and
``maglev build`` prints the environment such a host needs (:func:`host_environment`).

Use ``maglev build [--out DIR]`` or ``python -m fmus.build [--out DIR]``, or from Python
:func:`ensure_fmus`, which builds (in a subprocess) only when an FMU is missing or older
than its sources.
"""

from __future__ import annotations

import argparse
import functools
import importlib
import json
import os
import re
import shlex
import shutil
import subprocess
import sys
import sysconfig
import tempfile
import threading
import zipfile
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from xml.etree import ElementTree as ET

HERE = Path(__file__).resolve().parent
PROJECT_ROOT = HERE.parent
BUILD_TIMEOUT_S = 600.0
SUPPORT = HERE / "maglev_fmu_support.py"  # shipped in every FMU as FmuSpec.support_module
CHANNELS = HERE / "maglev_fmu_channels.py"  # shipped in the controller FMUs as <fmu>_fmu_channels
# the project modules an FMU ships under names of its own: module -> suffix of the FMU's name
SHARED_SUFFIX = {"maglev_fmu_support": "_fmu_support", "maglev_fmu_channels": "_fmu_channels"}
LOADER = HERE / "loader" / "maglev_fmu_loader.c"  # the linux64 binary of every FMU (docs/python_fmus_in_hosts.md)
LOADER_HEADERS = HERE / "native" / "fmi2"  # the FMI 2.0 headers, shared with the native FMUs
PYTHON_RECORD = "maglev_python.txt"  # in resources/: the Python the FMU was built with, read by the loader
# the import lines of the shared modules that stage_source rewrites (indented ones too)
_SUPPORT_IMPORT = re.compile(r"^(\s*import |\s*from )fmus\.(maglev_fmu_support|maglev_fmu_channels)(?= as | import )", re.M)
_FMUS_IMPORT = re.compile(r"^\s*(?:import|from)\s+fmus\b.*$", re.M)


@dataclass(frozen=True)
class FmuSpec:
    """One FMU: its name, wrapper script, model module and data folders (``resources/``)."""

    name: str  # FMU file stem, e.g. "maglev_vehicle"
    script: Path
    model: Path
    data: tuple[tuple[Path, str], ...] = ()  # (file, folder inside resources)
    shared: tuple[Path, ...] = (SUPPORT,)  # the project modules it ships (SHARED_SUFFIX)

    @property
    def support_module(self) -> str:
        """The name of the support module inside this FMU, e.g. ``maglev_vehicle_fmu_support``."""
        return self.shared_name(SUPPORT)

    def shared_name(self, module: Path) -> str:
        """The name of a shared module inside this FMU, e.g. ``maglev_controller_fmu_channels``."""
        return self.name + SHARED_SUFFIX[module.stem]

    @property
    def module_names(self) -> set[str]:
        """The top-level modules pythonfmu imports from this FMU: its script, its model and the
        shared modules under their names in this FMU (no other FMU may use them, pythonfmu
        issue 228)."""
        return {self.script.stem, self.model.stem, *map(self.shared_name, self.shared)}

    @property
    def sources(self) -> list[Path]:
        return [self.script, self.model, *self.shared, Path(__file__).resolve(), LOADER, *(f for f, _ in self.data)]


SPECS: dict[str, FmuSpec] = {
    "vehicle": FmuSpec("maglev_vehicle", HERE / "vehicle/maglev_vehicle_fmu.py", HERE / "vehicle/maglev_vehicle_model.py"),
    "guideway": FmuSpec(
        "maglev_guideway",
        HERE / "guideway/maglev_guideway_fmu.py",
        HERE / "guideway/maglev_guideway_model.py",
        ((HERE / "guideway/profiles/kimm02_synthetic.csv", "profiles"),),
    ),
    "controller": FmuSpec(
        "maglev_controller",
        HERE / "controller/maglev_controller_fmu.py",
        HERE / "controller/maglev_controller_model.py",
        shared=(SUPPORT, CHANNELS),
    ),
    # an alternative controller with the same interface (issue 6): [cosim] controller_fmu = "pid"
    "pid_controller": FmuSpec(
        "maglev_pid_controller",
        HERE / "controller_pid/maglev_pid_controller_fmu.py",
        HERE / "controller_pid/maglev_pid_controller_model.py",
        shared=(SUPPORT, CHANNELS),
    ),
}

# FMI 2.0 unit definitions: name -> exponents of the SI base units.
UNITS: dict[str, dict[str, int]] = {
    "m": {"m": 1},
    "m/s": {"m": 1, "s": -1},
    "m/s2": {"m": 1, "s": -2},
    "m/s3": {"m": 1, "s": -3},
    "m2": {"m": 2},
    "rad/s2": {"rad": 1, "s": -2},
    "s": {"s": 1},
    "Hz": {"s": -1},
    "kg": {"kg": 1},
    "kg/m": {"kg": 1, "m": -1},
    "kg.m2": {"kg": 1, "m": 2},
    "N": {"kg": 1, "m": 1, "s": -2},
    "N/s": {"kg": 1, "m": 1, "s": -3},
    "N/m": {"kg": 1, "s": -2},
    "N.s/m": {"kg": 1, "s": -1},
    "N.m": {"kg": 1, "m": 2, "s": -2},
    "A": {"A": 1},
    "V": {"kg": 1, "m": 2, "s": -3, "A": -1},
    "V/s": {"kg": 1, "m": 2, "s": -4, "A": -1},
    "Ohm": {"kg": 1, "m": 2, "s": -3, "A": -2},
    # controller gains: volts per unit of the measured signal
    "V/m": {"kg": 1, "m": 1, "s": -3, "A": -1},
    "V.s/m": {"kg": 1, "m": 1, "s": -2, "A": -1},
    "V.s2/m": {"kg": 1, "m": 1, "s": -1, "A": -1},
    "V/(m.s)": {"kg": 1, "m": 1, "s": -4, "A": -1},
}


def default_out_dir() -> Path:
    """Where FMUs go by default: ``$MAGLEV_FMU_DIR``, else ``build/fmus`` of a source checkout,
    else a per-user cache (an installed package must not write into site-packages)."""
    if os.environ.get("MAGLEV_FMU_DIR"):
        return Path(os.environ["MAGLEV_FMU_DIR"])
    if (PROJECT_ROOT / "pyproject.toml").is_file():
        return PROJECT_ROOT / "build" / "fmus"
    return Path.home() / ".cache" / "maglev-cosim" / "fmus"


CORE_FMUS = ("vehicle", "guideway", "controller")  # the coupled system; ensure_fmus() default


def fmu_paths(out_dir: Path | None = None, keys: tuple[str, ...] | list[str] | None = None) -> dict[str, Path]:
    """``{"vehicle": .../maglev_vehicle.fmu, ...}`` for ``keys`` (default: all SPECS; the files need not exist)."""
    out = Path(out_dir) if out_dir is not None else default_out_dir()
    return {key: out / f"{SPECS[key].name}.fmu" for key in (keys or list(SPECS))}


def is_stale(fmu: Path, spec: FmuSpec) -> bool:
    """True if the FMU is missing or older than any of its sources."""
    if not fmu.is_file():
        return True
    built = fmu.stat().st_mtime
    return any(src.stat().st_mtime > built for src in spec.sources)


# --- model description post-processing ----------------------------------------------------
def _indices(root: ET.Element) -> dict[str, int]:
    """Variable name -> 1-based index in ModelVariables (what ModelStructure refers to)."""
    return {sv.get("name"): i + 1 for i, sv in enumerate(root.find("ModelVariables"))}


def _insert_after(root: ET.Element, new: ET.Element, after: tuple[str, ...]) -> None:
    """Insert ``new`` after the last child whose tag is in ``after`` (FMI 2.0 element order)."""
    children = list(root)
    pos = max((i + 1 for i, c in enumerate(children) if c.tag in after), default=0)
    root.insert(pos, new)


def _unit_definitions(units: set[str]) -> ET.Element:
    node = ET.Element("UnitDefinitions")
    for name in sorted(units):
        unit = ET.SubElement(node, "Unit", name=name)
        ET.SubElement(unit, "BaseUnit", {k: str(v) for k, v in UNITS[name].items()})
    return node


def finish_model_description(xml: bytes, units: dict[str, str], dependencies: dict[str, list[str]]) -> bytes:
    """Add units, a default experiment and the true ModelStructure to pythonfmu's XML.

    ``dependencies`` maps every output to the inputs it depends on directly. In
    initialisation mode an output may also depend on every parameter (initial="exact"),
    so InitialUnknowns list those too.
    """
    root = ET.fromstring(xml)
    index = _indices(root)
    missing = set(units.values()) - set(UNITS)
    if missing:
        raise ValueError(f"units {sorted(missing)} have no definition in fmus/build.py UNITS")
    for sv in root.find("ModelVariables"):
        unit = units.get(sv.get("name"))
        if unit:
            sv[0].set("unit", unit)
    _insert_after(root, _unit_definitions(set(units.values())), ("CoSimulation", "ModelExchange"))
    if root.find("DefaultExperiment") is None:
        # the paper's Fig. 7 run (what the FMUs' parameter defaults are): 750 m at 300 km/h
        experiment = ET.Element("DefaultExperiment", startTime="0", stopTime="9.0", stepSize="0.001")
        _insert_after(root, experiment, ("CoSimulation", "UnitDefinitions", "TypeDefinitions", "LogCategories"))

    variables = list(root.find("ModelVariables"))
    outputs = [sv.get("name") for sv in variables if sv.get("causality") == "output"]
    if set(outputs) != set(dependencies):
        raise ValueError(f"dependencies do not match the outputs: {sorted(set(outputs) ^ set(dependencies))}")
    inputs = {sv.get("name") for sv in variables if sv.get("causality") == "input"}
    parameters = [index[sv.get("name")] for sv in variables if sv.get("causality") == "parameter"]

    structure = root.find("ModelStructure")
    structure.clear()
    out_node = ET.SubElement(structure, "Outputs")
    init_node = ET.SubElement(structure, "InitialUnknowns")
    for name in outputs:  # already in index order
        deps = sorted(index[d] for d in dependencies[name])
        if not set(dependencies[name]) <= inputs:
            raise ValueError(f"output {name} depends on non-inputs {set(dependencies[name]) - inputs}")
        ET.SubElement(out_node, "Unknown", index=str(index[name]), dependencies=" ".join(map(str, deps)))
        init_deps = sorted(set(deps) | set(parameters))
        ET.SubElement(init_node, "Unknown", index=str(index[name]), dependencies=" ".join(map(str, init_deps)))
    ET.indent(root, space="  ")
    return ET.tostring(root, encoding="UTF-8", xml_declaration=True)


def _rewrite_fmu(fmu: Path, transform: Any, files: dict[str, bytes] | None = None) -> None:
    """Replace modelDescription.xml inside ``fmu`` by ``transform(old_xml)``, and write ``files``
    (archive name -> content: replaced where present, added where not)."""
    files = dict(files or {})
    tmp = fmu.with_suffix(".tmp")
    with zipfile.ZipFile(fmu) as src, zipfile.ZipFile(tmp, "w", zipfile.ZIP_DEFLATED) as dst:
        for item in src.infolist():
            data = files.pop(item.filename, None)
            if data is None:
                data = src.read(item.filename)
                if item.filename == "modelDescription.xml":
                    data = transform(data)
            dst.writestr(item, data)
        for name, data in files.items():
            info = zipfile.ZipInfo(name, date_time=src.infolist()[0].date_time)
            info.external_attr = 0o755 << 16 if name.endswith(".so") else 0o644 << 16
            dst.writestr(info, data, zipfile.ZIP_DEFLATED)
    os.replace(tmp, fmu)


# --- the native layer: our loader in front of pythonfmu's linux64 binary ----------------------
def c_compiler() -> list[str] | None:
    """The system C compiler: ``$CC`` if set (None if that is not found), else cc, gcc or clang."""
    if os.environ.get("CC"):
        cmd = shlex.split(os.environ["CC"])
        return cmd if cmd and shutil.which(cmd[0]) else None
    found = next((shutil.which(c) for c in ("cc", "gcc", "clang") if shutil.which(c)), None)
    return [found] if found else None


def _libpython() -> str | None:
    """The shared libpython of this interpreter, or None (a Python linked statically without one)."""
    names = [sysconfig.get_config_var(k) for k in ("INSTSONAME", "LDLIBRARY")]
    folders = [sysconfig.get_config_var(k) for k in ("LIBDIR", "LIBPL")] + [os.path.join(sys.base_prefix, "lib")]
    multiarch = sysconfig.get_config_var("MULTIARCH")
    if multiarch and sysconfig.get_config_var("LIBDIR"):
        folders.append(os.path.join(sysconfig.get_config_var("LIBDIR"), multiarch))
    for name in filter(None, names):
        if ".so" not in name:
            continue
        for folder in filter(None, folders):
            path = Path(folder) / name
            if path.is_file():
                return str(path.resolve())
    return None


@functools.cache
def _module_search_path() -> list[str]:
    """The module search path this interpreter sets up by itself (the stdlib, the venv's or the
    system's site-packages and what their .pth files add, the user site), without the current
    folder, PYTHONPATH or a folder this project is imported from: where the FMUs find numpy,
    scipy and numba."""
    code = "import json, sys; print(json.dumps(sys.path[1:]))"
    out = subprocess.run([sys.executable, "-E", "-c", code], capture_output=True, text=True, timeout=60, cwd="/")
    entries = json.loads(out.stdout) if out.returncode == 0 else [p for p in sys.path if p]
    keep = []
    for entry in entries:
        path = Path(entry)
        if not path.exists() or (path / "fmus" / "build.py").is_file():  # missing, or this project (an FMU runs without it)
            continue
        if entry not in keep:
            keep.append(entry)
    return keep


def python_record() -> dict[str, str]:
    """What ``resources/maglev_python.txt`` records of the Python that builds the FMUs: the
    version, its shared libpython, PYTHONHOME and the module search path."""
    home = sys.base_prefix if sys.base_prefix == sys.base_exec_prefix else f"{sys.base_prefix}:{sys.base_exec_prefix}"
    return {
        "version": ".".join(map(str, sys.version_info[:3])),
        "executable": sys.executable,
        "libpython": _libpython() or "",
        "home": home,
        "path": os.pathsep.join(_module_search_path()),
    }


def _record_text(record: dict[str, str]) -> bytes:
    lines = [
        "# The Python this FMU was built with (fmus/build.py). The linux64 binary (fmus/loader)",
        "# loads this libpython, with this PYTHONHOME and PYTHONPATH, in a host with no Python of its own.",
    ]
    lines += [f"{key}={value}" for key, value in record.items()]
    return ("\n".join(lines) + "\n").encode()


def host_environment() -> dict[str, str]:
    """The environment a host with no Python inside needs to run pythonfmu's binary alone
    (the FMUs' binaries when no C compiler was found at build time)."""
    record = python_record()
    env = {"PYTHONHOME": record["home"], "PYTHONPATH": record["path"]}
    if record["libpython"]:
        env = {"LD_PRELOAD": record["libpython"], **env}
    return env


@functools.cache
def compile_loader() -> tuple[bytes | None, str]:
    """The loader compiled for linux64 with the system C compiler: ``(binary, "")``, or
    ``(None, reason)`` when it cannot be built here (no compiler, no shared libpython, not
    Linux); the FMUs then keep pythonfmu's binary."""
    if not sys.platform.startswith("linux"):
        return None, f"the loader is built on Linux only (this is {sys.platform})"
    if not _libpython():
        return None, "this Python has no shared libpython for the loader to load"
    cc = c_compiler()
    if cc is None:
        return None, "no C compiler found (set CC, or install cc/gcc/clang)"
    with tempfile.TemporaryDirectory(prefix="maglev-loader-") as tmp:
        out = Path(tmp) / "loader.so"
        cmd = [*cc, "-shared", "-fPIC", "-O2", "-fvisibility=hidden", f"-I{LOADER_HEADERS}", "-o", str(out), str(LOADER)]
        cmd += ["-ldl", "-lpthread", "-Wl,-z,nodelete"]
        try:
            proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
        except (OSError, subprocess.TimeoutExpired) as exc:
            return None, f"compiling the loader failed: {exc}"
        if proc.returncode != 0:
            return None, f"compiling the loader failed ({shlex.join(cmd)}):\n{proc.stderr.strip()}"
        return out.read_bytes(), ""


def native_files(fmu: Path) -> dict[str, bytes]:
    """The files that put our loader in front of pythonfmu's linux64 binary in ``fmu`` (empty
    when the loader cannot be built here), and the record of the build Python."""
    files = {f"resources/{PYTHON_RECORD}": _record_text(python_record())}
    loader, _ = compile_loader()
    if loader is None:
        return files
    with zipfile.ZipFile(fmu) as z:
        ident = ET.fromstring(z.read("modelDescription.xml")).find("CoSimulation").get("modelIdentifier")
        real = z.read(f"binaries/linux64/{ident}.so")
    files[f"binaries/linux64/{ident}.so"] = loader
    files[f"binaries/linux64/{ident}.pythonfmu.so"] = real
    return files


def every_input(xml: bytes) -> dict[str, list[str]]:
    """Output name -> every input name of a model description (what an output without declared
    dependencies means in FMI 2.0, written out)."""
    variables = list(ET.fromstring(xml).find("ModelVariables"))
    inputs = [sv.get("name") for sv in variables if sv.get("causality") == "input"]
    return {sv.get("name"): list(inputs) for sv in variables if sv.get("causality") == "output"}


def finish_fmu(fmu: Path, units: dict[str, str] | None = None, dependencies: dict[str, list[str]] | None = None) -> None:
    """Make an FMU that pythonfmu built pass ``fmpy validate``: add what pythonfmu leaves out of
    its modelDescription.xml (the ``units`` of variables, by name, with their definitions; a
    default experiment; the ModelStructure with the output ``dependencies`` and the
    InitialUnknowns). ``dependencies``: output name -> the inputs it depends on directly, for
    every output; None: every output on every input (the conservative declaration). The
    public form of what :func:`build_fmu` does to our FMUs, for a user's pythonfmu class
    (``maglev controller build``, orchestrator/controllers/build.py); like ours, the FMU gets
    our loader in front of pythonfmu's linux64 binary where it can be built (:func:`native_files`)."""

    def finish(xml: bytes) -> bytes:
        return finish_model_description(xml, units or {}, every_input(xml) if dependencies is None else dependencies)

    _rewrite_fmu(Path(fmu), finish, native_files(Path(fmu)))


# --- building ---------------------------------------------------------------------------------
def stage_source(text: str, fmu_name: str) -> str:
    """The staged copy of a wrapper script, model or shared module of the FMU ``fmu_name``:
    its ``import fmus.maglev_fmu_support as NAME`` / ``from fmus.maglev_fmu_support import
    ...`` lines (and those of ``fmus.maglev_fmu_channels``) import the FMU's own copy instead
    (``<fmu_name>_fmu_support``, SHARED_SUFFIX). Raises ValueError if another import of the
    ``fmus`` package is left, since an FMU cannot import the project."""
    staged = _SUPPORT_IMPORT.sub(lambda m: m.group(1) + fmu_name + SHARED_SUFFIX[m.group(2)], text)
    left = [line.strip() for line in _FMUS_IMPORT.findall(staged)]
    if left:
        raise ValueError(f"a staged FMU module cannot import the project: {left}")
    return staged


def _stage(spec: FmuSpec, staging: Path) -> None:
    """Write the script, the model and the shared modules (under the FMU's own names) into
    ``staging``: through :func:`stage_source`, but for the support module, which imports
    nothing of the project and is shipped as it is (its docstring shows the import lines)."""
    targets = [(spec.script, spec.script.name), (spec.model, spec.model.name)]
    targets += [(module, f"{spec.shared_name(module)}.py") for module in spec.shared]
    for src, name in targets:
        dst = staging / name
        if src.stem == SUPPORT.stem:
            shutil.copy2(src, dst)
            continue
        dst.write_text(stage_source(src.read_text(encoding="utf-8"), spec.name), encoding="utf-8")
        shutil.copystat(src, dst)


def _interface_of(spec: FmuSpec, staging: Path) -> tuple[dict[str, str], dict[str, list[str]]]:
    """Units and output dependencies declared by the wrapper class (imported from staging)."""
    module = importlib.import_module(spec.script.stem)
    from pythonfmu import Fmi2Slave

    cls = next(
        obj
        for obj in vars(module).values()
        if isinstance(obj, type) and issubclass(obj, Fmi2Slave) and obj.__module__ == module.__name__
    )
    instance = cls(instance_name="build", resources=str(staging))
    return instance.units, instance.output_dependencies()


def build_fmu(key: str, out_dir: Path) -> Path:
    """Build one FMU (``key`` in SPECS) into ``out_dir``; returns its path.

    Written to a temporary name and renamed, so a concurrent reader never sees half a file.
    """
    spec = SPECS[key]
    out_dir.mkdir(parents=True, exist_ok=True)
    target = out_dir / f"{spec.name}.fmu"
    saved_path, loaded = list(sys.path), set(sys.modules)
    saved_jit = os.environ.get("MAGLEV_JIT")
    # the build imports the staged modules (to read the interface): no kernels compiled into
    # numba's cache from a temporary staging folder
    os.environ["MAGLEV_JIT"] = "0"
    try:
        _build_into(spec, target)
    finally:
        if saved_jit is None:
            os.environ.pop("MAGLEV_JIT", None)
        else:
            os.environ["MAGLEV_JIT"] = saved_jit
        # pythonfmu imports the script (and so the model and the support module) as top-level
        # modules from the staging folder: forget them, so that FMUs loaded later in this
        # process import their own copies from their resources (pythonfmu issue 228).
        sys.path[:] = saved_path
        for name in spec.module_names - loaded:
            sys.modules.pop(name, None)
    return target


def _build_into(spec: FmuSpec, target: Path) -> None:
    from pythonfmu.builder import FmuBuilder

    with tempfile.TemporaryDirectory(prefix=f"{spec.name}_") as tmp:
        staging = Path(tmp) / "src"
        staging.mkdir()
        _stage(spec, staging)
        project_files = [staging / spec.model.name, *(staging / f"{spec.shared_name(m)}.py" for m in spec.shared)]
        for file, folder in spec.data:
            (staging / folder).mkdir(exist_ok=True)
            shutil.copy2(file, staging / folder)
            if staging / folder not in project_files:
                project_files.append(staging / folder)
        built = Path(tmp) / f"{spec.name}.fmu"
        FmuBuilder.build_FMU(
            staging / spec.script.name,
            dest=built,
            project_files=project_files,
            canGetAndSetFMUstate=True,
            canSerializeFMUstate=True,
        )
        units, deps = _interface_of(spec, staging)
        _rewrite_fmu(built, lambda xml: finish_model_description(xml, units, deps), native_files(built))
        partial = target.with_name(f".{target.name}.{os.getpid()}.part")
        shutil.copy2(built, partial)
        os.replace(partial, target)


def build_all(out_dir: Path | None = None, keys: list[str] | None = None) -> dict[str, Path]:
    """Build the FMUs (all by default) in this process; returns ``{key: path}``."""
    out = Path(out_dir) if out_dir is not None else default_out_dir()
    return {key: build_fmu(key, out) for key in (keys or list(SPECS))}


_THREAD_LOCKS: dict[str, threading.Lock] = {}
_THREAD_LOCKS_GUARD = threading.Lock()
BUILD_LOCK_FILE = ".build.lock"  # in the FMUs' folder: one build at a time on a machine


@contextmanager
def machine_lock(path: Path) -> Iterator[None]:
    """Hold the lock file ``path`` within the block, waiting for it: one thread of one process
    of this machine at a time (several sweep workers that start together build the FMUs and
    compile the kernels once, the others wait and use them). The lock is the operating
    system's (``flock``), released when its process ends, however that ends; where there is
    none (Windows) or the file cannot be made, only the threads of this process wait."""
    with _THREAD_LOCKS_GUARD:
        in_process = _THREAD_LOCKS.setdefault(str(path), threading.Lock())
    with in_process:
        try:
            import fcntl

            path.parent.mkdir(parents=True, exist_ok=True)
            fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o666)
        except (ImportError, OSError):
            yield
            return
        try:
            fcntl.flock(fd, fcntl.LOCK_EX)
            yield
        finally:
            os.close(fd)  # releases the lock


def ensure_fmus(out_dir: Path | str | None = None, keys: tuple[str, ...] | list[str] = CORE_FMUS) -> dict[str, Path]:
    """Paths of the FMUs ``keys`` (default the three of the coupled system; add
    ``"pid_controller"`` for the PID controller FMU), building those that are missing or
    older than their sources; once on a machine, however many processes ask at once
    (:func:`machine_lock`).

    The build runs in a subprocess: building imports the wrapper scripts, and a process
    that later loads the FMUs must import them from the FMUs' own resources, not find
    the repository copies already in ``sys.modules``. Returns
    ``{"vehicle": Path, "guideway": Path, "controller": Path}``.
    """
    paths = fmu_paths(Path(out_dir) if out_dir is not None else None, keys)
    if not any(is_stale(path, SPECS[key]) for key, path in paths.items()):
        return paths
    with machine_lock(next(iter(paths.values())).parent / BUILD_LOCK_FILE):
        _build_stale(paths)
    return paths


def _build_stale(paths: dict[str, Path]) -> None:
    """Build those of ``paths`` ({key: FMU file}) that are missing or stale (in a subprocess)."""
    stale = [key for key, path in paths.items() if is_stale(path, SPECS[key])]
    if stale:
        out = paths[stale[0]].parent
        # say so: the first run on a fresh checkout pauses here for a few seconds
        print(f"maglev: building FMUs {', '.join(stale)} into {out} ...", file=sys.stderr, flush=True)
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(PROJECT_ROOT), env.get("PYTHONPATH")]))
        cmd = [sys.executable, "-m", "fmus.build", "--out", str(out), "--only", *stale]
        proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=BUILD_TIMEOUT_S)
        if proc.returncode != 0:
            raise RuntimeError(f"building FMUs {stale} failed (exit {proc.returncode}):\n{proc.stderr.strip()}")


def validate(paths: dict[str, Path]) -> dict[str, list[str]]:
    """fmpy's validation problems of each FMU (empty lists when all pass)."""
    from fmpy.validation import validate_fmu

    return {key: validate_fmu(str(path)) for key, path in paths.items()}


def _add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", help=f"output folder (default {default_out_dir()})")
    parser.add_argument("--only", nargs="+", choices=list(SPECS), help="build only these FMUs")


def native_note() -> str | None:
    """What to tell the user when the FMUs' linux64 binaries could not get our loader: why,
    and the exact environment a host without Python then needs. None when they have it."""
    loader, reason = compile_loader()
    if loader is not None:
        return None
    env = " ".join(f"{k}={shlex.quote(v)}" for k, v in host_environment().items())
    return (
        f"note: the FMUs' linux64 binaries are pythonfmu's alone: {reason}.\n"
        "  Python hosts (fmpy, libcosimpy, maglev) run them as they are; a host with no Python inside\n"
        f"  (a C or C++ tool) must be started with:\n  {env}\n"
        "  (docs/python_fmus_in_hosts.md)"
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m fmus.build", description=__doc__.splitlines()[0])
    _add_arguments(parser)
    args = parser.parse_args(argv)
    for key, path in build_all(Path(args.out) if args.out else None, args.only).items():
        print(f"{key}: {path}")
    note = native_note()
    if note:
        print(note, file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
