"""One FMU instance addressed by variable names: a thin layer over fmpy's ``FMU2Slave``.

:func:`unpack_fmu` unpacks an FMU once per content beside it; :class:`FmuUnit` loads it,
checks its variables, sets parameters, and makes the per-step calls (``getReal``,
``setReal``, ``doStep``) straight to the library's typed functions. :class:`CosimError`
(a configuration problem: exit 2) and :class:`FmuFailure` (an FMU that failed during the
run) are the errors of the co-simulation layer; both end with what the FMU logged last.

pythonfmu's binaries have defects that a host must work around (docs/pythonfmu_defects.md);
our own FMUs carry a loader that does it for any host (docs/python_fmus_in_hosts.md), and for other
pythonfmu FMUs :class:`FmuUnit` does it here: it asks them for every log message (pythonfmu
drops even the text of an exception otherwise), gives back the reference their instantiation
drops, frees the FMU states it takes, and calls each library's ``finalizePythonInterpreter``
at exit (:func:`_finalize_pythonfmu_libraries`).
"""

from __future__ import annotations

import atexit
import ctypes
import hashlib
import os
import re
import shutil
import sys
import tempfile
from collections import deque
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from orchestrator.scenario import ScenarioError

if TYPE_CHECKING:
    from orchestrator.system import UnitSpec


class CosimError(ScenarioError):
    """A missing or incompatible FMU or connection; the message names the FMU and the variable."""


class FmuFailure(RuntimeError):
    """An FMU that reported an error or fatal status during the run; the message names it."""


_FMI_WARNING, _FMI_DISCARD = 1, 2  # fmi2Status: OK, warning, discard, error, fatal, pending
_STATUS = ("ok", "warning", "discard", "error", "fatal", "pending")
LOG_KEPT = 20  # the last messages (warning and worse) each unit keeps for its error messages
UNPACKED_DIR = ".unpacked"  # beside the FMUs: one folder per FMU file content

# Plain pythonfmu binaries loaded in this process (handle -> our own ctypes handle on it).
_PYTHONFMU_LIBRARIES: dict[int, ctypes.CDLL] = {}


def _finalize_pythonfmu_libraries() -> None:
    """At exit (atexit, so before the C++ static destructors): call ``finalizePythonInterpreter()``
    of every plain pythonfmu library loaded. pythonfmu releases its interpreter helper in a
    static destructor and then again from its ELF destructor, writing into freed heap at every
    process exit that did not dlclose the library (docs/pythonfmu_defects.md); we keep the
    libraries loaded (see :meth:`FmuUnit.free`). Released here first, both find nothing to do.
    In a Python host it only joins a thread that has long ended: no FMU code runs."""
    for dll in _PYTHONFMU_LIBRARIES.values():
        try:
            dll.finalizePythonInterpreter()
        except Exception:  # noqa: BLE001 - best effort at exit
            pass


def _adopt_if_plain_pythonfmu(dll: ctypes.CDLL) -> bool:
    """True if ``dll`` is pythonfmu's binary itself (it exports ``finalizePythonInterpreter``;
    our loader does not, and does this work itself). Such a library is kept loaded with a
    handle of our own and finalised at exit."""
    try:
        dll.finalizePythonInterpreter  # noqa: B018 - the lookup is the test
    except AttributeError:
        return False
    if dll._handle not in _PYTHONFMU_LIBRARIES:
        if not _PYTHONFMU_LIBRARIES:
            atexit.register(_finalize_pythonfmu_libraries)
        _PYTHONFMU_LIBRARIES[dll._handle] = ctypes.CDLL(dll._name)
    return True


def unpack_fmu(path: Path) -> str:
    """The folder with the unpacked files of the FMU at ``path``.

    Unpacked once per FMU content into ``<folder of the FMU>/.unpacked/<stem>-<digest>/`` and
    kept: runs do not leave a temporary folder each, and the numba cache of our FMUs'
    compiled kernels (keyed by the path and time stamp of their source) is found again by
    the next process. Where that folder cannot be written, a temporary one (fmpy's default).
    """
    from fmpy import extract

    path = path.resolve()  # fmpy turns the folder into a file URI, which must be absolute
    digest = hashlib.sha256(path.read_bytes()).hexdigest()[:16]
    target = path.parent / UNPACKED_DIR / f"{path.stem}-{digest}"
    if target.is_dir():
        return str(target)
    try:
        target.parent.mkdir(exist_ok=True)
        staging = tempfile.mkdtemp(dir=target.parent, prefix=f".{path.stem}-")
        extract(str(path), unzipdir=staging)
        try:
            os.rename(staging, target)  # atomic: a concurrent process sees all files or none
        except OSError:  # another process was first
            shutil.rmtree(staging, ignore_errors=True)
        for old in target.parent.iterdir():  # earlier builds of this FMU: <stem>-<16 hex digits>
            name = old.name
            if old != target and name[:-17] == path.stem and re.fullmatch(r"-[0-9a-f]{16}", name[-17:]):
                shutil.rmtree(old, ignore_errors=True)
    except OSError:
        pass
    return str(target) if target.is_dir() else extract(str(path))


class FmuUnit:
    """An FMU instance addressed by variable names (a thin layer over fmpy's FMU2Slave)."""

    def __init__(self, name: str, spec: UnitSpec) -> None:
        from fmpy import read_model_description

        self.name = name
        self.path = Path(spec.path)
        if not self.path.is_file():
            raise CosimError(f"{name}: FMU file {str(self.path)!r} does not exist")
        try:
            self.md = read_model_description(str(self.path))
        except Exception as exc:  # noqa: BLE001 - any unreadable FMU is a user error here
            raise CosimError(f"{name}: {self.path.name} is not a readable FMU: {exc}") from None
        if self.md.fmiVersion != "2.0" or self.md.coSimulation is None:
            raise CosimError(f"{name}: {self.path.name} must be an FMI 2.0 co-simulation FMU (got FMI {self.md.fmiVersion})")
        self.variables = {v.name: v for v in self.md.modelVariables}
        self.unzipdir = unpack_fmu(self.path)
        self.slave = None
        self.running = False  # set once initialisation is over
        self.failed = False  # an FMI call returned error or fatal
        self.rolls_back = False  # the master may set an earlier FMU state (corrector passes)
        self.parameters = spec.parameters
        self._refs_cache: dict[tuple[int, ...], tuple[Any, Any, np.ndarray]] = {}
        # the getReals since the last call that can change an output (setReal, doStep, state
        # set or any other FMI call): references -> values
        self._read: dict[tuple[int, ...], np.ndarray] = {}
        # a setReal held back by set(defer=True): sent before the next call, dropped if the next
        # call is a setReal of (at least) the same references, which would overwrite it anyway
        self._pending: tuple[list[int], np.ndarray] | None = None
        self._covers: dict[tuple[tuple[int, ...], tuple[int, ...]], bool] = {}
        # reference lists whose buffer (_buffers) holds the values the FMU's inputs have now:
        # a setReal of the same list with the same values (bit for bit) is then skipped
        self._sent: set[tuple[int, ...]] = set()
        self._overlaps: dict[tuple[tuple[int, ...], tuple[int, ...]], bool] = {}
        self.messages: deque[str] = deque(maxlen=LOG_KEPT)  # what the FMU logged last (warning and worse)
        self._state: Any = None  # the rollback state taken last (get_state), freed when replaced
        self._callbacks: Any = None  # the FMI callbacks (kept alive as long as the instance)

    # interface checks ------------------------------------------------------------------
    def require(self, var: str, causality: str, what: str) -> Any:
        v = self.variables.get(var)
        if v is None:
            raise CosimError(f"{self.name} ({self.path.name}): has no variable {var!r}, needed as {causality} for {what}")
        if v.causality != causality:
            raise CosimError(
                f"{self.name} ({self.path.name}): variable {var!r} has causality {v.causality!r}, needed {causality!r} for {what}"
            )
        if v.type != "Real":
            raise CosimError(f"{self.name} ({self.path.name}): variable {var!r} is {v.type}, needed Real for {what}")
        return v

    def has(self, var: str, causality: str) -> bool:
        v = self.variables.get(var)
        return v is not None and v.causality == causality and v.type == "Real"

    def direct_dependencies(self) -> dict[str, set[str] | None]:
        """Output name -> names of inputs it depends on directly (None = all inputs)."""
        deps: dict[str, set[str] | None] = {}
        for unknown in self.md.outputs:
            d = unknown.dependencies
            deps[unknown.variable.name] = None if d is None else {v.name for v in d if v.causality == "input"}
        return deps

    # life cycle --------------------------------------------------------------------------
    def start(self, t0: float) -> None:
        from fmpy.fmi1 import FMICallException
        from fmpy.fmi2 import FMU2Slave

        self._fmi_error = FMICallException
        cs = self.md.coSimulation
        self.slave = FMU2Slave(
            guid=self.md.guid, unzipDirectory=self.unzipdir, modelIdentifier=cs.modelIdentifier, instanceName=self.name
        )
        plain_pythonfmu = _adopt_if_plain_pythonfmu(self.slave.dll)
        try:
            # pythonfmu's binary passes on no message, not even an exception's text, unless
            # asked for debug logging; our loader and other FMUs log errors without it
            self.slave.instantiate(visible=False, callbacks=self._make_callbacks(), loggingOn=plain_pythonfmu)
        except Exception:  # noqa: BLE001 - fmpy raises a bare Exception when fmi2Instantiate returns NULL
            self.failed = True
            raise CosimError(self._with_log(f"{self.name} ({self.path.name}): fmi2Instantiate failed")) from None
        finally:
            if plain_pythonfmu:
                self._restore_module_dict_reference()
        self.call("setupExperiment", startTime=t0)
        self.call("enterInitializationMode")
        for key, value in self.parameters.items():
            if key not in self.variables:
                raise CosimError(f"{self.name} ({self.path.name}): has no parameter {key!r} (value {value!r})")
            self.set_value(key, value)
        self.call("exitInitializationMode")
        self.can_roll_back = bool(cs.canGetAndSetFMUstate)
        # the calls of every macro step go to the library's functions directly (the ctypes
        # functions fmpy has typed), without fmpy's Python wrapper: ~4 us less per call
        dll = self.slave.dll
        self._get_real, self._set_real, self._step = dll.fmi2GetReal, dll.fmi2SetReal, dll.fmi2DoStep
        self.running = True

    # logging ---------------------------------------------------------------------------------
    def _make_callbacks(self) -> Any:
        """FMI callbacks whose logger keeps the unit's messages of status warning and worse."""
        from fmpy import calloc, free
        from fmpy.fmi2 import (
            fmi2CallbackAllocateMemoryTYPE,
            fmi2CallbackFreeMemoryTYPE,
            fmi2CallbackFunctions,
            fmi2CallbackLoggerTYPE,
        )

        callbacks = fmi2CallbackFunctions()
        # no fmpy.logging.addLoggerProxy: it keeps one logger for the whole process, so the
        # messages of every unit (and of fmpy's default callbacks) would reach the last one
        callbacks.logger = fmi2CallbackLoggerTYPE(self._log)
        callbacks.allocateMemory = fmi2CallbackAllocateMemoryTYPE(calloc)
        callbacks.freeMemory = fmi2CallbackFreeMemoryTYPE(free)
        self._callbacks = callbacks
        return callbacks

    def _log(self, env: Any, instance: bytes | None, status: int, category: bytes | None, message: bytes | None) -> None:
        if status < _FMI_WARNING or status > len(_STATUS) - 1:
            return
        # the message is a printf format; printf arguments cannot reach Python (ours pass none
        # and double their '%')
        text = (message or b"").decode("utf-8", "replace").strip().replace("%%", "%")
        self.messages.append(f"[{_STATUS[status]}] {text}")

    def _with_log(self, message: str) -> str:
        """``message`` and, indented below it, what the FMU logged last (with the unit's name)."""
        if not self.messages:
            return message
        lines = [message, f"  {self.name} logged:"]
        for entry in self.messages:
            lines += ["    " + line for line in entry.splitlines()]
        return "\n".join(lines)

    def _restore_module_dict_reference(self) -> None:
        """pythonfmu's ``findClass`` releases the borrowed ``__dict__`` of the FMU's module once
        per instantiation that imported it (docs/pythonfmu_defects.md): give it back, so that
        the count never reaches zero while the module lives."""
        try:
            name = (Path(self.unzipdir) / "resources" / "slavemodule.txt").read_text().strip()
        except OSError:
            return
        module = sys.modules.get(name)
        if module is not None:
            ctypes.pythonapi.Py_IncRef(ctypes.py_object(module.__dict__))

    def call(self, method: str, *args: Any, **kwargs: Any) -> Any:
        """Call an FMI function; a failure during set-up is a configuration error, later a
        run-time failure of the FMU."""
        if self._pending is not None:
            self._flush()
        if method != "fmi2GetReal":
            self._read.clear()
            self._sent.clear()  # e.g. a state set back brings other inputs
        try:
            return getattr(self.slave, method)(*args, **kwargs)
        except self._fmi_error as exc:
            self.failed = True
            message = self._with_log(f"{self.name} ({self.path.name}): {method} failed: {exc}")
            raise (FmuFailure(message) if self.running else CosimError(message)) from None

    def set_value(self, name: str, value: Any) -> None:
        v = self.variables[name]
        vr = [v.valueReference]
        if v.type == "Real":
            self.call("setReal", vr, [float(value)])
        elif v.type in ("Integer", "Enumeration"):
            self.call("setInteger", vr, [int(value)])
        elif v.type == "Boolean":
            self.call("setBoolean", vr, [bool(value)])
        else:
            self.call("setString", vr, [str(value)])

    def refs(self, names: list[str]) -> list[int]:
        return [self.variables[n].valueReference for n in names]

    def _buffers(self, refs: list[int], key: tuple[int, ...] | None = None) -> tuple[Any, Any, np.ndarray]:
        """ctypes value-reference and value arrays for a list of references, made once."""
        key = tuple(refs) if key is None else key
        buf = self._refs_cache.get(key)
        if buf is None:
            from fmpy.fmi2 import fmi2Real, fmi2ValueReference

            vr = (fmi2ValueReference * len(refs))(*refs)
            values = (fmi2Real * len(refs))()
            buf = self._refs_cache[key] = (vr, values, np.frombuffer(values, dtype=float))
        return buf

    def get(self, refs: list[int]) -> np.ndarray:
        """Values of the real variables ``refs``. Reading the same list again with no call in
        between that can change an output returns the values read (outputs are functions of
        the state and the inputs), without a call."""
        if not refs:
            return np.zeros(0)
        key = refs if refs.__class__ is tuple else tuple(refs)  # the master passes tuples
        if self._pending is None and key in self._read:
            return self._read[key].copy()
        if self._pending is not None:
            self._flush()
        vr, values, view = self._buffers(refs, key)
        status = self._get_real(self.slave.component, vr, len(refs), values)
        if status > _FMI_WARNING:
            self._fail("fmi2GetReal", status)
        self._read[key] = view.copy()
        return view.copy()

    def set(self, refs: list[int], values: np.ndarray, defer: bool = False) -> None:
        """Set the real inputs ``refs``; ``defer``: hold the call back until the next call to
        this unit (and drop it if that call sets the same inputs again)."""
        if not refs:
            return
        if self._pending is not None:
            if self._covered(self._pending[0], refs):
                self._pending = None
            else:
                self._flush()
        if defer:
            self._pending = (refs, np.array(values, dtype=float))
            return
        key = refs if refs.__class__ is tuple else tuple(refs)  # the master passes tuples
        vr, buf, view = self._buffers(refs, key)
        if key in self._sent:
            new = np.asarray(values, dtype=float)
            if view.tobytes() == new.tobytes():  # the FMU has these inputs already
                return
            view[:] = new
        else:
            view[:] = values
        self._read.clear()
        status = self._set_real(self.slave.component, vr, len(refs), buf)
        if status > _FMI_WARNING:
            self._fail("fmi2SetReal", status)
        for other in [k for k in self._sent if k != key and self._overlap(k, key)]:
            self._sent.discard(other)  # those inputs changed under that list's buffer
        self._sent.add(key)

    def _overlap(self, a: tuple[int, ...], b: tuple[int, ...]) -> bool:
        hit = self._overlaps.get((a, b))
        if hit is None:
            hit = self._overlaps[(a, b)] = not set(a).isdisjoint(b)
        return hit

    def _fail(self, method: str, status: int) -> None:
        """Raise the FmuFailure of an FMI call that returned ``status`` (> warning)."""
        self.failed = True
        raise FmuFailure(self._with_log(f"{self.name} ({self.path.name}): {method} failed: {self._fmi_error(method, status)}"))

    def _covered(self, pending: list[int], refs: list[int]) -> bool:
        key = (tuple(pending), tuple(refs))
        hit = self._covers.get(key)
        if hit is None:
            hit = self._covers[key] = set(pending) <= set(refs)
        return hit

    def _flush(self) -> None:
        refs, values = self._pending
        self._pending = None
        self.set(refs, values)

    def do_step(self, t: float, h: float) -> bool:
        """True if the step was taken; False if the FMU discarded it (e.g. contact)."""
        if self._pending is not None:
            self._flush()
        self._read.clear()
        # an input with a rate is a signal in time (fmus/maglev_fmu_support.py): after the step
        # the same value means another signal, so the next setReal must not be skipped
        self._sent.clear()
        status = self._step(self.slave.component, t, h, 0 if self.rolls_back else 1)  # 0: state may be set back
        if status == _FMI_DISCARD:
            return False
        if status > _FMI_WARNING:
            self.failed = True
            error = self._fmi_error("fmi2DoStep", status)
            raise FmuFailure(self._with_log(f"{self.name} ({self.path.name}): doStep at t = {t:.6f} s failed: {error}"))
        return True

    def get_state(self) -> Any:
        """The FMU state now, for a rollback. A unit holds one such state: taking a new one
        frees the one before (``fmi2FreeFMUstate``), as FMI's ``fmi2GetFMUstate`` overwrites
        the state passed in (which pythonfmu does not: without this every state leaked)."""
        state = self.call("getFMUstate")
        self._free_state()
        self._state = state
        return state

    def set_state(self, state: Any) -> None:
        self.call("setFMUstate", state)

    def _free_state(self) -> None:
        state, self._state = self._state, None
        if state is not None and not self.failed:
            try:
                self.slave.fmi2FreeFMUstate(self.slave.component, ctypes.byref(state))
            except self._fmi_error:
                pass  # a state the FMU cannot free is left to it

    def free(self) -> None:
        """Terminate and free the instance, but keep its shared library loaded.

        pythonfmu binaries run Python code inside this interpreter; unloading the library
        (fmpy's freeInstance does) while Python objects it created are still alive, e.g. the
        traceback of an FMU that failed, crashes the process at the next garbage collection.
        """
        self._pending = None
        self._read.clear()
        if self.slave is None:
            return
        # FMI 2.0: after an error or fatal status no further call is allowed; pythonfmu's
        # freeInstance on such an instance releases its Python objects a second time. And an
        # instantiation that failed left no instance: pythonfmu's calls on NULL crash. Leave both.
        if not self.failed and getattr(self.slave, "component", None):
            self._free_state()
            for call in (self.slave.terminate, lambda: self.slave.fmi2FreeInstance(self.slave.component)):
                try:
                    call()
                except Exception:  # noqa: BLE001 - best effort while shutting down
                    pass
        self.slave = None
