"""What the maglev FMU wrappers share: a pythonfmu ``Fmi2Slave`` base class and pure helpers.

One source, one module name per FMU (pythonfmu issue 228): ``fmus/build.py`` ships this file
inside every FMU as ``resources/<fmu>_fmu_support.py`` (``maglev_vehicle_fmu_support.py``,
``maglev_guideway_fmu_support.py``, ...) and, in the staged copies of the wrapper script and
the model module, rewrites the import lines

    import fmus.maglev_fmu_support as support
    from fmus.maglev_fmu_support import ...

to that FMU's own name. Inside an FMU the support module therefore always comes from that
FMU's ``resources/``, and two maglev FMUs built from different versions of this file never
find each other's copy in ``sys.modules``. In the source tree the same lines import this
file as the package module ``fmus.maglev_fmu_support``.

Only the standard library, numpy and pythonfmu at import time; nothing from the rest of the
project.

- :class:`MaglevSlave`: variable registration (units recorded for fmus/build.py), batched
  ``getReal``/``setReal`` fast paths, parameter checks with one log line per problem in
  ``exitInitializationMode``, and FMU state snapshots serialised with JSON.
  Inputs with rates are signals in time (:class:`InputSignal`).
- Pure helpers: :func:`substeps` and the plans of the batched calls.
- :func:`jit`: compiles the model modules' kernels with numba where numba is installed, and
  :func:`import_model`: a model module imported from a stable copy, so numba's cache of its
  kernels is found wherever the FMU is unpacked.

The controller FMUs' channels (their algebra and the ``ChannelController`` base class) are in
``fmus/maglev_fmu_channels.py``, shipped the same way as ``resources/<fmu>_fmu_channels.py``.
"""

from __future__ import annotations

import ctypes
import functools
import gc
import hashlib
import importlib
import importlib.util
import json
import math
import os
import re
import shutil
import sys
import tempfile
import time
import weakref
from collections.abc import Callable
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np
from pythonfmu import Fmi2Causality, Fmi2Slave, Fmi2Variability, Real, String
from pythonfmu.enums import Fmi2Status

# --- optional compilation of the model kernels ---------------------------------------------------
# The hot functions of the model modules (the kernels: right-hand sides and RK4 loops on small
# arrays) are written so that they are valid numpy *and* valid numba: with numba installed they
# are compiled (a small-array numpy call costs ~1 us of overhead, the compiled kernel a fraction
# of it); without it, or with MAGLEV_JIT=0, the very same function runs as plain numpy. So an
# FMU still runs where only numpy and scipy are installed, and there is one source either way.
#
# Where the compiled code is cached (all under cache_root(), ~/.cache/maglev-numba/):
# - kernels of the source tree: <digest of the sources>/ (numba checks only the calling
#   function's own file for changes, and kernels call kernels: one folder per version of all);
# - kernels of an FMU: numba keys its cache on the source file's path, and every host unpacks
#   an FMU somewhere else (often a new temporary folder per run). So inside an FMU the model
#   module is imported from a copy at a stable place, fmu-<module>-<digest>/ (import_model),
#   and its kernels are cached in that folder: compiled once per FMU version and machine,
#   wherever the FMU is unpacked.
# Each kind keeps its CACHE_VERSIONS_KEPT most recently used versions (prune_cache).
NUMBA_MIN = (0, 59)  # as pyproject.toml asks (tested with 0.68); an older numba means plain numpy
CACHE_VERSIONS_KEPT = 4  # per kind: the source tree's kernels, and each FMU model module
CACHE_GRACE_S = 3600.0  # a version used within this time is never pruned (a process may compile into it)
STABLE_PREFIX = "fmu-"  # cache_root()/fmu-<model module>-<digest>/: an FMU's model module and its kernels
_DIGEST = re.compile(r"[0-9a-f]{16}")


def _jit_wanted() -> bool:
    if os.environ.get("MAGLEV_JIT", "1").strip().lower() in ("0", "false", "no", "off"):
        return False
    try:  # an FMU may run in someone else's Python: any numba that will not do means plain numpy
        import numba

        version = tuple(int(part) for part in numba.__version__.split(".")[:2])
        # numba compiles (and loads from its cache) matrix products against scipy's BLAS: in a
        # Python with numba but no scipy every kernel with a product would fail at its first call
        import scipy.linalg.cython_blas  # noqa: F401
    except Exception:  # noqa: BLE001 - missing, broken (e.g. built for another numpy) or odd version
        return False
    return version >= NUMBA_MIN


JIT_ENABLED = _jit_wanted()


def cache_root() -> Path:
    """``$XDG_CACHE_HOME/maglev-numba`` (default ``~/.cache/maglev-numba``): every cached kernel."""
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "maglev-numba"


def _source_digest(folder: Path) -> str:
    """Digest of every Python file under ``folder``: the kernels of one module call those of
    others, and numba checks only the calling function's own file for changes, so compiled
    code is cached per version of all of them."""
    h = hashlib.sha256()
    for f in sorted(folder.rglob("*.py")):
        h.update(f.name.encode())
        h.update(f.read_bytes())
    return h.hexdigest()[:16]


def prune_cache(root: Path, kind: re.Pattern[str], keep: int = CACHE_VERSIONS_KEPT, grace_s: float = CACHE_GRACE_S) -> list[Path]:
    """Remove the folders of ``root`` whose names match ``kind`` except the ``keep`` most recently
    used ones (by modification time, which each use renews) and any used within ``grace_s``.
    Safe with concurrent processes: a folder is renamed away before it is deleted, and any
    failure leaves it in place. Returns the folders removed."""
    try:
        versions = [(p.stat().st_mtime, p) for p in root.iterdir() if p.is_dir() and kind.fullmatch(p.name)]
    except OSError:
        return []
    now, removed = time.time(), []
    for mtime, folder in sorted(versions, reverse=True)[keep:]:
        if now - mtime < grace_s:
            continue
        trash = root / f".trash-{folder.name}-{os.getpid()}"
        try:
            os.rename(folder, trash)
        except OSError:  # gone already, or another process is at it
            continue
        shutil.rmtree(trash, ignore_errors=True)
        removed.append(folder)
    return removed


def _touch(folder: Path) -> None:
    """Mark ``folder`` as just used (prune_cache keeps the most recently used versions)."""
    try:
        os.utime(folder)
    except OSError:
        pass


def stable_copy(source: Path, data: tuple[str, ...] = ()) -> Path | None:
    """The copy of the module ``source`` at its stable place, ``cache_root()/fmu-<stem>-<digest>/``,
    with the folders ``data`` beside it that it reads (e.g. ``profiles``), made if missing
    (atomically: written to a temporary folder, then renamed; the first of concurrent
    processes wins, the others use its copy). The digest covers those files and this support
    module, whose ``jit`` compiles the kernels. None if the cache cannot be written."""
    root = cache_root()
    try:
        files = {source.name: source.read_bytes()}
        for folder in data:
            for path in sorted((source.parent / folder).rglob("*")):
                if path.is_file():
                    files[path.relative_to(source.parent).as_posix()] = path.read_bytes()
        h = hashlib.sha256(Path(__file__).read_bytes())
        for name, content in files.items():
            h.update(b"\0" + name.encode() + b"\0" + content)
        target = root / f"{STABLE_PREFIX}{source.stem}-{h.hexdigest()[:16]}"
        copy = target / source.name
        if copy.is_file():
            _touch(target)
            return copy
        root.mkdir(parents=True, exist_ok=True)
        staging = Path(tempfile.mkdtemp(dir=root, prefix=f".{target.name}-"))
        for name, content in files.items():
            (staging / name).parent.mkdir(parents=True, exist_ok=True)
            (staging / name).write_bytes(content)
        try:
            os.rename(staging, target)
        except OSError:  # another process was first
            shutil.rmtree(staging, ignore_errors=True)
        prune_cache(root, re.compile(re.escape(f"{STABLE_PREFIX}{source.stem}-") + _DIGEST.pattern))
    except OSError:
        return None
    return copy if copy.is_file() else None


def import_model(name: str, folder: Path, data: tuple[str, ...] = ()) -> ModuleType:
    """Import the model module ``name`` that lies in ``folder`` (on ``sys.path``).

    Inside an FMU (``folder`` is its ``resources/``, which holds pythonfmu's ``slavemodule.txt``)
    and with numba in use, the module is imported from its :func:`stable_copy` (with the data
    folders ``data`` it reads beside it), so that its compiled kernels are found again
    whichever folder the FMU was unpacked to. Elsewhere, or if no copy can be made, the module
    in ``folder`` is imported. A module of that name already imported (by an earlier instance)
    is returned as it is (pythonfmu issue 228)."""
    if name in sys.modules:
        return sys.modules[name]
    source = folder / f"{name}.py"
    copy = stable_copy(source, data) if JIT_ENABLED and (folder / "slavemodule.txt").is_file() else None
    if copy is None:
        return importlib.import_module(name)
    spec = importlib.util.spec_from_file_location(name, copy)
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    try:
        spec.loader.exec_module(module)
    except BaseException:
        del sys.modules[name]
        raise
    return module


def _cache_folder(py_file: Path) -> Path | None:
    """Where numba caches the kernels defined in ``py_file`` (None: nowhere writable)."""
    if os.environ.get("NUMBA_CACHE_DIR"):
        return Path(os.environ["NUMBA_CACHE_DIR"])
    if py_file.parent.parent == cache_root().resolve() and py_file.parent.name.startswith(STABLE_PREFIX):
        return py_file.parent  # an FMU's model module at its stable place: its kernels beside it
    return _source_tree_cache()


@functools.cache
def _source_tree_cache() -> Path | None:
    """``cache_root()/<digest of this folder's sources>``, made (and old versions pruned) once."""
    root = cache_root()
    try:
        folder = root / _source_digest(Path(__file__).resolve().parent)
        if not folder.is_dir():
            folder.mkdir(parents=True, exist_ok=True)
            prune_cache(root, _DIGEST)
        _touch(folder)
    except OSError:
        return None
    return folder


def jit_cache_is_cold() -> bool:
    """True when the source tree's kernels will be compiled in this process: numba is used and
    nothing of this version of their sources is cached yet (the first run after an install or change)."""
    if not JIT_ENABLED:
        return False
    folder = _source_tree_cache()
    return folder is None or not any(folder.rglob("*.nbi"))


def jit(fn: Callable) -> Callable:
    """``numba.njit(cache=True)`` when :data:`JIT_ENABLED`, else ``fn`` itself (plain numpy).

    The cache folder (:func:`_cache_folder`) is given to numba only while it sets the function
    up (numba picks its cache location then): numba's process-wide setting, which the host
    process may use for its own code, is left as it was."""
    if not JIT_ENABLED:
        return fn
    import numba

    folder = _cache_folder(Path(fn.__code__.co_filename).resolve())
    if folder is None:
        return numba.njit(cache=False, error_model="numpy")(fn)
    saved = numba.config.CACHE_DIR
    numba.config.CACHE_DIR = str(folder)
    try:
        return numba.njit(cache=True, error_model="numpy")(fn)
    finally:
        numba.config.CACHE_DIR = saved


# --- pythonfmu runs the FMU script again at every instantiation --------------------------------
def handle_rerun(module_globals: dict[str, Any], module_locals: dict[str, Any]) -> bool:
    """Called at the top of each FMU script: undo what pythonfmu's re-run of the script does.

    At every ``fmi2Instantiate`` pythonfmu's ``findClass`` runs the whole script again, into
    the module's globals with fresh locals, then releases the module's ``__dict__``, a
    reference it never owned, and leaks the classes the run defined (docs/pythonfmu_defects.md,
    item 6). In such a run (``module_locals`` is not ``module_globals``) this gives the
    ``__dict__`` the reference that will be taken from it (so its count never reaches zero
    while the module lives) and lets the classes of earlier runs go
    (:func:`release_stale_classes`). Returns True in such a run, False in an import."""
    if module_locals is module_globals:
        return False
    ctypes.pythonapi.Py_IncRef(ctypes.py_object(module_globals))
    release_stale_classes(module_globals["__name__"])
    return True


STALE_RUNS_KEPT = 8  # earlier runs of an FMU script whose classes may wait to be released
_RELEASED: weakref.WeakSet[type] = weakref.WeakSet()  # released, waiting for the garbage collector


def release_stale_classes(module_name: str, keep: int = STALE_RUNS_KEPT) -> int:
    """Let the classes of earlier runs of the FMU script ``module_name`` be garbage-collected.

    pythonfmu's ``findClass`` executes the whole script again at every ``fmi2Instantiate`` and
    leaks a list of the MRO of every class the script defines (docs/pythonfmu_defects.md),
    which keeps those classes, their functions and their code alive: ~25-70 KiB per
    instantiation, for ever. Such a list holds exactly ``cls.__mro__`` of a class of that
    module that is not the module's own class of that name; this empties those lists, once
    more than ``keep`` earlier runs have left classes (finding the lists scans every object:
    ~25 ms in our master, so it is done once per ``keep`` instantiations). Called by
    :func:`handle_rerun`. Returns the number of lists emptied."""
    module = sys.modules.get(module_name)
    if module is None:
        return 0
    own = {name: obj for name, obj in vars(module).items() if isinstance(obj, type) and obj.__module__ == module_name}
    bases = {base for cls in own.values() for base in cls.__bases__}
    stale = [
        cls
        for base in bases
        for cls in type.__subclasses__(base)
        if cls.__module__ == module_name and own.get(cls.__name__) is not cls and cls not in _RELEASED
    ]
    runs = max((sum(c.__name__ == name for c in stale) for name in own), default=0)
    if runs <= keep:
        return 0
    ids = {id(c) for c in stale}
    emptied = 0
    for ref in gc.get_referrers(*stale):
        if type(ref) is list and ref and id(ref[0]) in ids and len(ref) == len(ref[0].__mro__):
            if all(a is b for a, b in zip(ref, ref[0].__mro__)):
                ref.clear()
                emptied += 1
    _RELEASED.update(stale)
    return emptied


# --- pure helpers ------------------------------------------------------------------------------
DEFAULT_STEP_S = 1e-3  # the DefaultExperiment's step: the step an FMU expects before its first doStep
# The largest communication step at which the coupled system is measured stable in a generic
# (Jacobi) master (docs/interface.md, "Measured": stable at 1 ms, the vehicle lost at 2 ms; our
# Gauss-Seidel still runs at 2 ms). A longer step is warned of once (check_wiring).
STABLE_STEP_S = 1e-3


def step_warning_text(instance: str, step_s: float) -> str:
    """The warning for a communication step ``step_s`` [s] beyond :data:`STABLE_STEP_S`."""
    return (
        f"{instance}: communication step {step_s * 1e3:g} ms: the coupled system is measured stable only up to "
        "1 ms in a generic (Jacobi) master, which loses the vehicle at 2 ms, and up to 2 ms in maglev's own "
        "Gauss-Seidel master (docs/interface.md, Measured)"
    )


def rate_warning_text(instance: str, t: float, value: str, rate: str) -> str:
    """The warning for the input ``value`` that moved at time ``t`` [s] while its rate ``rate`` stayed 0."""
    return (
        f"t = {t:.6f} s: {instance}: the input {value} moves while its rate {rate} stays 0: "
        f"connect {rate} (docs/interface.md, Which connections are required)"
    )


# What a rate output (``*_rate``, ``wdot_*``) is: "secant": the secant over the next step of
# the FMU's own lookahead (right in any master, a generic one included); "derivative": the
# time derivative now (cheaper; enough for a master that exchanges at the consistent point
# and replaces rates by secants, as our Gauss-Seidel does). docs/interface.md.
RATE_OUTPUT_KINDS = ("secant", "derivative")


def missing_modules(names: tuple[str, ...]) -> list[str]:
    """The modules of ``names`` that this Python cannot import, each with the reason
    (``"scipy.linalg (No module named 'scipy')"``); empty when all import."""
    missing = []
    for name in names:
        try:
            importlib.import_module(name)
        except Exception as exc:  # noqa: BLE001 - missing, or broken (e.g. built for another numpy)
            missing.append(f"{name} ({exc})")
    return missing


def missing_modules_text(instance: str, missing: list[str]) -> str:
    """What an FMU says when the Python that runs it lacks modules it needs."""
    python = f"Python {sys.version.split()[0]} at {sys.prefix}"
    return (
        f"{instance}: the Python that runs this FMU ({python}) cannot import what the FMU needs: "
        f"{'; '.join(missing)}. Install them into that Python (e.g. pip install numpy scipy), or use the "
        "native FMU, which needs no Python"
    )


def substeps(step_s: float, max_substep_s: float) -> int:
    """Number of equal RK4 sub-steps so that none is longer than ``max_substep_s``."""
    return max(1, math.ceil(step_s / max_substep_s - 1e-9))


def flat_plan(vrs: list[int], slots: dict[int, tuple[str, int | None]], offsets: dict[str, int]) -> np.ndarray | None:
    """Positions in the flat output vector of the outputs ``vrs`` (None: not all are outputs)."""
    if not all(vr in slots for vr in vrs):
        return None
    return np.array([offsets[k] + (i or 0) for k, i in (slots[vr] for vr in vrs)], dtype=np.intp)


def group_plan(vrs: list[int], slots: dict[int, tuple[str, int]]) -> list | None:
    """``[(array, indices, positions in vrs)]`` of the inputs ``vrs`` (None: not all are inputs);
    indices and positions are slices where they are consecutive."""
    if not all(vr in slots for vr in vrs):
        return None
    groups: dict[str, tuple[list[int], list[int]]] = {}
    for pos, vr in enumerate(vrs):
        array, i = slots[vr]
        idx, where = groups.setdefault(array, ([], []))
        idx.append(i)
        where.append(pos)
    return [(a, _as_index(i), _as_index(w)) for a, (i, w) in groups.items()]


def _as_index(positions: list[int]) -> slice | np.ndarray:
    """A slice where the positions are consecutive (a view, cheaper than fancy indexing)."""
    if positions == list(range(positions[0], positions[0] + len(positions))):
        return slice(positions[0], positions[0] + len(positions))
    return np.array(positions, dtype=np.intp)


# --- the Fmi2Slave base class ------------------------------------------------------------------
class InputSignal:
    """An input array with a rate (and maybe a second rate): a line in time from when each
    element was set (:class:`MaglevSlave`). ``time``: the set time of every element, where
    they share one (a master sets whole arrays), else None and ``times`` holds them."""

    __slots__ = ("value", "rate", "rate2", "time", "times")

    def __init__(self, value: str, rate: str, n: int, t: float) -> None:
        self.value, self.rate = value, rate
        self.rate2: str | None = None
        self.time: float | None = t
        self.times = np.full(n, t)

    def set_at(self, t: float, idx: slice | np.ndarray, whole: bool) -> None:
        """Elements ``idx`` (``whole``: all) were set at time ``t``."""
        if whole:
            self.time = t
            return
        if self.time is not None:
            self.times[:] = self.time
        self.times[idx] = t
        self.time = t if np.all(self.times == t) else None

    def elapsed(self, t: float) -> float | np.ndarray:
        """Time since each element was set, at time ``t``."""
        return t - (self.times if self.time is None else self.time)

    def set_times(self) -> np.ndarray:
        """The set time of each element."""
        return self.times.copy() if self.time is None else np.full(len(self.times), self.time)

    def restore(self, times: np.ndarray) -> None:
        self.times = times
        self.time = float(times[0]) if np.all(times == times[0]) else None


class MaglevSlave(Fmi2Slave):
    """Base of the maglev FMUs: parameters in ``self._par``, time ``self._t`` (start ``self._t0``).

    A subclass registers its variables with :meth:`add_parameter`, :meth:`add_input_array`
    and :meth:`add_output` / :meth:`add_output_array` (value references follow the order of
    the calls), and provides

    - ``_input_array(key)``: the numpy array that holds the inputs registered under ``key``;
    - ``_outputs()``: every output at the current time, ``{key: array or scalar}``;
    - ``_parameter_problems()``: a readable message for every impossible parameter;
    - ``_state_arrays()`` / ``_restore_arrays(arrays)``: the numpy state of a snapshot;
    - ``do_step`` and ``output_dependencies`` (for fmus/build.py);

    and may override the hooks :meth:`parameters_changed` and :meth:`inputs_changed`.
    The batched ``getReal`` serves lists of real outputs from one flat vector: the arrays
    ``_outputs()[key]`` of the registered outputs, in the order of registration.

    **Inputs with a rate are signals in time.** An input array registered with ``rate_of``
    is the time rate of another one (``wdot_magnet`` of ``w_magnet``): the pair is a straight
    line from the time the value was set, ``u + udot (t - t_set)``, and every output and
    step uses :meth:`effective_input` at the FMU's current time. A second rate (``rate2_of``,
    e.g. ``wdot_magnet_step2``) continues the line with another slope after one step (the
    FMU's :attr:`_step_hint`): a source that previews two steps gives a receiver the path
    through the step after the next too. So after ``doStep`` the outputs are evaluated as
    the inputs will stand at the end of the step: a generic master that reads outputs right
    after the step, before it sets new inputs, gets outputs consistent with what the sources
    predicted instead of one step stale. A master that sets the inputs at the communication
    point first (ours) gets them as set. Setting a rate folds the elapsed part of the line
    into the value first, so the signal stays continuous.

    ``_step_hint``: the step size the FMU expects next, its last one (``DEFAULT_STEP_S``
    before the first): the horizon of previews and of the rate outputs that are secants
    over the step ahead. A subclass sets it in ``do_step``.
    """

    author = "maglev-cosim"
    # Modules the FMU imports only later (in exitInitializationMode, doStep or getReal), beyond
    # numpy and pythonfmu (imported with this module): checked at instantiation, so that a host
    # Python without them fails at once, naming them, not at the first step. A subclass adds its own.
    REQUIRED_MODULES: tuple[str, ...] = ()
    # Input signals whose rate a wiring must connect (check_wiring): signal key -> (input, rate input).
    RATE_REQUIRED: dict[str, tuple[str, str]] = {}

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        missing = missing_modules(self.REQUIRED_MODULES)
        if missing:  # pythonfmu logs the exception's text through the FMI logger, then fmi2Instantiate returns NULL
            raise ImportError(missing_modules_text(self.instance_name, missing))
        self.units: dict[str, str] = {}  # variable name -> unit, added to the XML by fmus/build.py
        self._par: dict[str, Any] = {}
        self._t0 = 0.0
        self._t = 0.0
        self._out: dict[str, Any] | None = None  # cached outputs, where a subclass caches them
        # batched getReal/setReal (see get_real): value reference -> place in the outputs / inputs
        self._out_slot: dict[int, tuple[str, int | None]] = {}
        self._in_slot: dict[int, tuple[str, int]] = {}
        self._get_plans: dict[tuple[int, ...], np.ndarray | None] = {}
        self._plan_reads: dict[tuple[int, tuple[str, ...]], bool] = {}  # (id of a plan, output keys) -> reads one
        self._set_plans: dict[tuple[int, ...], list | None] = {}
        self._flat_sizes: dict[str, int] = {}  # output key -> size, in the order of registration
        self._step_hint = DEFAULT_STEP_S  # the step the FMU expects next (class docstring)
        self._secant: bool | None = None  # secant_rates(), cached until a parameter changes
        # input signals (class docstring): value key -> its InputSignal; every key of a
        # signal (value, rate, second rate) -> that signal
        self._signals: dict[str, InputSignal] = {}
        self._signal_of: dict[str, InputSignal] = {}
        # check_wiring: the signals done with (rate seen or warned of), their first values, the step warned of
        self._rate_checked: set[str] = set()
        self._wiring_start: dict[str, np.ndarray] = {}
        self._step_warned = False

    # --- start values shipped in the FMU --------------------------------------------------------
    START_VALUES_FILE = "start_values.json"

    def load_start_values(self) -> None:
        """Take the parameter values in ``resources/start_values.json`` (``{name: value}``), if
        the FMU carries one, as this instance's defaults. ``maglev export-ssp`` writes the
        scenario's values there (and as the start values of modelDescription.xml), so that a
        host that applies no parameter binding of the SSP still runs the scenario. Called at
        the end of a subclass's ``__init__``; a master may still set any of them."""
        if not self.resources:
            return
        path = Path(self.resources) / self.START_VALUES_FILE
        if not path.is_file():
            return
        values = json.loads(path.read_text(encoding="utf-8"))
        unknown = sorted(set(values) - set(self._par))
        if unknown:
            raise ValueError(f"{path.name}: no such parameters {unknown}")
        self._par.update(values)
        self._parameters_set()

    # --- rate outputs ----------------------------------------------------------------------------
    def add_rate_outputs_parameter(self) -> None:
        """The String parameter ``rate_outputs`` (RATE_OUTPUT_KINDS; default "secant")."""
        self._par["rate_outputs"] = RATE_OUTPUT_KINDS[0]
        text = "rate outputs: 'secant' over the next step of a lookahead (any master) or the 'derivative' now"
        self.add_parameter("rate_outputs", "", text, String)

    def secant_rates(self) -> bool:
        """True when the rate outputs are secants of the lookahead (``rate_outputs = "secant"``)."""
        if self._secant is None:
            self._secant = self._rate_outputs_kind() == "secant"
        return self._secant

    def _rate_outputs_kind(self) -> str:
        return str(self._par.get("rate_outputs", RATE_OUTPUT_KINDS[0])).strip().lower()

    def rate_outputs_problems(self) -> list[str]:
        """The problem with ``rate_outputs`` (none for an FMU without that parameter)."""
        value = self._rate_outputs_kind()
        return [] if value in RATE_OUTPUT_KINDS else [f"rate_outputs = {value!r} must be one of {list(RATE_OUTPUT_KINDS)}"]

    def _parameters_set(self) -> None:
        """Parameters changed: drop what is derived from them (here and in the subclass)."""
        self._secant = None
        self.parameters_changed()

    # --- hooks ---------------------------------------------------------------------------------
    def parameters_changed(self) -> None:
        """Called when a parameter is set or a snapshot brings other parameters: drop derived data."""

    def inputs_changed(self, keys: set[str] | None = None) -> None:
        """Called after inputs are set (outputs with direct feedthrough must be recomputed).

        ``keys``: the input arrays (``_input_array`` keys) whose values changed; None: any.
        The batched ``setReal`` calls it only when some value changed (bit for bit)."""

    # --- variable registration -----------------------------------------------------------------
    def add_variable(self, var: Any, unit: str) -> None:
        """Register ``var`` (flat name) and remember its unit for the model description."""
        self.register_variable(var, nested=False)
        if unit:
            self.units[var.name] = unit

    def add_parameter(self, name: str, unit: str, description: str, kind: type = Real) -> None:
        """A fixed parameter stored in ``self._par[name]`` (Real, Integer, Boolean or String)."""

        def set_par(value: Any, key: str = name) -> None:
            self._par[key] = value
            self._parameters_set()

        var = kind(
            name,
            causality=Fmi2Causality.parameter,
            variability=Fmi2Variability.fixed,
            description=description,
            getter=lambda key=name: self._par[key],
            setter=set_par,
        )
        self.add_variable(var, unit)

    def add_input_array(
        self,
        name: str,
        n: int,
        unit: str,
        text: str,
        key: str = "",
        item: str = " ({})",
        rate_of: str = "",
        rate2_of: str = "",
    ) -> None:
        """Real inputs ``name[1..n]``, elements of ``self._input_array(key or name)``; descriptions
        ``text + item.format(i)``. ``rate_of``: the key of the (already registered) input array
        whose time rate these are (the pair is then a signal in time, class docstring);
        ``rate2_of``: the same for its rate over the second step."""
        key = key or name
        if rate_of:
            signal = self._signals[rate_of] = self._signal_of[rate_of] = InputSignal(rate_of, key, n, self._t)
            self._signal_of[key] = signal
        if rate2_of:
            self._signals[rate2_of].rate2 = key
            self._signal_of[key] = self._signals[rate2_of]
        for i in range(n):

            def set_in(value: float, i: int = i) -> None:
                if self._store_inputs(key, slice(i, i + 1), np.array([float(value)]), n == 1):
                    self.inputs_changed({key})

            var = Real(
                f"{name}[{i + 1}]",
                causality=Fmi2Causality.input,
                description=text + item.format(i + 1),
                getter=lambda i=i: float(self._input_array(key)[i]),
                setter=set_in,
            )
            self.add_variable(var, unit)
            self._in_slot[var.value_reference] = (key, i)

    def add_output(self, name: str, key: str, index: int | None, unit: str, text: str) -> None:
        """A real output: ``self._outputs()[key]``, element ``index`` (None: a scalar)."""

        def get() -> float:
            value = self._outputs()[key]
            return float(value if index is None else value[index])

        var = Real(name, causality=Fmi2Causality.output, description=text, getter=get)
        self.add_variable(var, unit)
        self._out_slot[var.value_reference] = (key, index)
        self._flat_sizes[key] = max(self._flat_sizes.get(key, 0), 1 if index is None else index + 1)

    def add_output_array(self, key: str, n: int, unit: str, text: str, item: str = " ({})") -> None:
        """Real outputs ``key[1..n]``, elements of ``self._outputs()[key]``."""
        for i in range(n):
            self.add_output(f"{key}[{i + 1}]", key, i, unit, text + item.format(i + 1))

    # --- batched getReal / setReal -------------------------------------------------------------
    # pythonfmu calls one Python getter (setter) per variable; a master moves dozens of values
    # per step. These serve a list of outputs (inputs) with one array operation; the values
    # are the same floats the getters return. Any other list goes the per-variable way.
    @property
    def _flat_offsets(self) -> dict[str, int]:
        """Output key -> start of its values in the flat output vector."""
        offsets = self.__dict__.get("_flat_offsets_cache")
        if offsets is None:
            sizes = self._flat_sizes
            offsets = self.__dict__["_flat_offsets_cache"] = dict(zip(sizes, np.cumsum([0, *sizes.values()]).tolist()))
        return offsets

    @property
    def _flat_total(self) -> int:
        """Length of the flat output vector."""
        total = self.__dict__.get("_flat_total_cache")
        if total is None:
            total = self.__dict__["_flat_total_cache"] = sum(self._flat_sizes.values())
        return total

    def _concatenate_outputs(self, out: dict[str, Any]) -> np.ndarray:
        """The registered outputs of ``out`` as one flat float vector, in registration order."""
        slots = self.__dict__.get("_flat_slots_cache")
        if slots is None:  # checked once: the outputs keep their sizes
            sizes, offsets = self._flat_sizes, self._flat_offsets
            for key, n in sizes.items():
                if np.size(out[key]) != n:  # every element of an output array must be registered
                    raise ValueError(f"outputs {dict(sizes)} do not match the arrays of _outputs() ({key}: {np.size(out[key])})")
            slots = [(key, slice(offsets[key], offsets[key] + n)) for key, n in sizes.items()]
            self.__dict__["_flat_slots_cache"] = slots
        flat = np.empty(self._flat_total)
        for key, where in slots:
            flat[where] = out[key]
        return flat

    def _reads_outputs(self, plan: np.ndarray, keys: tuple[str, ...]) -> bool:
        """Whether the getReal ``plan`` (positions in the flat output vector; plans are kept in
        ``_get_plans``, so their ids are stable) reads an element of the outputs ``keys``."""
        hit = self._plan_reads.get((id(plan), keys))
        if hit is None:
            offsets, sizes = self._flat_offsets, self._flat_sizes
            hit = any(bool(np.any((plan >= offsets[k]) & (plan < offsets[k] + sizes[k]))) for k in keys)
            self._plan_reads[(id(plan), keys)] = hit
        return hit

    def _flat_outputs(self, plan: np.ndarray | None = None) -> np.ndarray:
        """Every registered real output at the current time as one vector (cached with
        ``_outputs()``). ``plan``: the positions the caller reads (a subclass may compute
        only those; here all are)."""
        out = self._outputs()
        flat = out.get("_flat")
        if flat is None:
            flat = out["_flat"] = self._concatenate_outputs(out)
        return flat

    def get_real(self, vrs: list[int]) -> list[float]:
        key = tuple(vrs)
        plan = self._get_plans.get(key, False)
        if plan is False:
            plan = self._get_plans[key] = flat_plan(vrs, self._out_slot, self._flat_offsets)
        if plan is None:
            return super().get_real(vrs)
        return self._flat_outputs(plan).take(plan).tolist()

    def set_real(self, vrs: list[int], values: list[float]) -> None:
        key = tuple(vrs)
        plan = self._set_plans.get(key, False)
        if plan is False:
            groups = group_plan(vrs, self._in_slot)
            if groups is not None:  # with whether each group is its whole input array
                n = {a: len(self._input_array(a)) for a, _, _ in groups}
                groups = [(a, i, w, isinstance(i, slice) and (i.start, i.stop) == (0, n[a])) for a, i, w in groups]
            plan = self._set_plans[key] = groups
        if plan is None:
            return super().set_real(vrs, values)
        vals = np.asarray(values, dtype=float)
        changed = {array for array, idx, pos, whole in plan if self._store_inputs(array, idx, vals[pos], whole)}
        if changed:
            self.inputs_changed(changed)

    # --- input signals ---------------------------------------------------------------------
    def _store_inputs(self, array: str, idx: slice | np.ndarray, new: np.ndarray, whole: bool) -> bool:
        """Set elements ``idx`` of the input array ``array`` (``whole``: all of it) at the current
        time; True if that changed the signal (bit for bit: the same value set at the same time
        changes nothing)."""
        target = self._input_array(array)
        signal = self._signal_of.get(array)
        t = self._t
        if signal is not None and array != signal.value:  # a rate: keep the line so far, then the new slope
            if signal.time != t:
                self._rebase(signal)
            signal = None
        if signal is None or signal.time == t:  # a value set again at the same time: maybe no change
            if target[idx].tobytes() == new.tobytes():
                return False
            target[idx] = new
            return True
        target[idx] = new
        signal.set_at(t, idx, whole)
        return True

    def _rebase(self, signal: InputSignal) -> None:
        """Fold the extrapolation since the value was set into the value (the same signal)."""
        self._input_array(signal.value)[:] = self.effective_input(signal.value)
        signal.time = self._t

    def effective_input(self, key: str) -> np.ndarray:
        """The input array ``key`` as it stands at the FMU's current time: ``u + udot e`` with
        ``e = t - t_set`` for a value with a rate (with a second rate: ``u + udot min(e, H) +
        udot2 max(e - H, 0)``, ``H`` the step hint), else as set. The stored array itself (no
        copy) when nothing has elapsed since it was set, as in a master that sets inputs at
        every communication point before reading outputs."""
        signal = self._signals.get(key)
        if signal is None or signal.time == self._t:
            return self._input_array(key)
        u, rate = self._input_array(key), self._input_array(signal.rate)
        elapsed = signal.elapsed(self._t)
        if signal.rate2 is None:
            return u + rate * elapsed
        h = self._step_hint
        rate2 = self._input_array(signal.rate2)
        return u + rate * np.minimum(elapsed, h) + rate2 * np.maximum(elapsed - h, 0.0)

    def effective_rate(self, key: str) -> np.ndarray:
        """The slope of the input signal ``key`` from now on: its rate, or, where it has a second
        rate and more than half a step (the step hint) has elapsed since it was set, that one."""
        signal = self._signals[key]
        rate = self._input_array(signal.rate)
        if signal.rate2 is None or signal.time == self._t:
            return rate
        return np.where(signal.elapsed(self._t) > 0.5 * self._step_hint, self._input_array(signal.rate2), rate)

    def inputs_are_current(self) -> bool:
        """True when every input signal was set at the current time (effective = as set)."""
        t = self._t
        return all(signal.time == t for signal in self._signals.values())

    # --- FMI functions -------------------------------------------------------------------------
    def setup_experiment(self, start_time: float, stop_time: float | None = None, tolerance: float | None = None) -> None:
        self._t0 = self._t = float(start_time)
        for signal in self._signals.values():  # inputs set before now count as set at the start
            signal.time = self._t

    def exit_initialization_mode(self) -> None:
        problems = self._parameter_problems() + self.rate_outputs_problems()
        if problems:
            for text in problems:
                self.log_error(f"{self.instance_name}: bad parameter: {text}")
            # pythonfmu turns any exception into fmi2Fatal; the log lines above say why.
            raise ValueError("; ".join(problems))
        self._out = None

    def check_wiring(self, current_time: float, step_s: float) -> None:
        """Warn, once per instance each, of a wiring that runs but loses the vehicle or accuracy:
        a communication step beyond :data:`STABLE_STEP_S`, and an input of :attr:`RATE_REQUIRED`
        that has moved from its first value while its rates were never anything but 0 (the rate
        is not connected). Called at the start of ``doStep``; changes nothing else."""
        if step_s > STABLE_STEP_S * (1 + 1e-9) and not self._step_warned:
            self._step_warned = True
            self.log(step_warning_text(self.instance_name, step_s), Fmi2Status.warning)
        for key, (value, rate) in self.RATE_REQUIRED.items():
            if key in self._rate_checked:
                continue
            signal = self._signals[key]
            u = self.effective_input(key)
            start = self._wiring_start.setdefault(key, np.array(u, dtype=float))
            rates = [self._input_array(signal.rate)] + ([self._input_array(signal.rate2)] if signal.rate2 else [])
            if any(np.any(r != 0.0) for r in rates):
                self._rate_checked.add(key)  # connected
            elif np.any(u != start):
                self._rate_checked.add(key)
                self.log(rate_warning_text(self.instance_name, current_time, value, rate), Fmi2Status.warning)

    def log_error(self, text: str) -> None:
        """Log ``text`` with status fmi2Error (the only way to say why a call fails)."""
        self.log(text, Fmi2Status.error)

    # --- FMU state (rollback and serialisation) --------------------------------------------------
    def _get_fmu_state(self) -> dict[str, Any]:
        """A JSON-ready snapshot: floats survive json exactly (repr round-trips)."""
        arrays = self._state_arrays()
        return {
            "t": self._t,
            "t0": self._t0,
            "par": dict(self._par),
            "arrays": {k: v.tolist() for k, v in arrays.items()},
            "shapes": {k: list(v.shape) for k, v in arrays.items()},
            "set_time": {k: signal.set_times().tolist() for k, signal in self._signals.items()},
            "step_hint": self._step_hint,
        }

    def _set_fmu_state(self, state: dict[str, Any]) -> None:
        if state["par"] != self._par:
            self._par = dict(state["par"])
            self._parameters_set()
        self._t, self._t0 = float(state["t"]), float(state["t0"])
        self._step_hint = float(state["step_hint"])
        for key, times in state["set_time"].items():
            self._signals[key].restore(np.array(times, dtype=float))
        shapes = state["shapes"]
        self._restore_arrays({k: np.array(v, dtype=float).reshape(shapes[k]) for k, v in state["arrays"].items()})

    @staticmethod
    def _fmu_state_to_bytes(state: dict[str, Any]) -> bytes:
        return json.dumps(state).encode("utf-8")

    @staticmethod
    def _fmu_state_from_bytes(data: bytes) -> dict[str, Any]:
        return json.loads(data.decode("utf-8"))
