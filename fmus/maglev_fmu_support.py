"""What the four maglev FMU wrappers share: a pythonfmu ``Fmi2Slave`` base class and pure helpers.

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

Only the standard library, numpy and pythonfmu at import time (``discretise`` imports scipy
when called); nothing from the rest of the project.

- :class:`MaglevSlave`: variable registration (units recorded for fmus/build.py), batched
  ``getReal``/``setReal`` fast paths, parameter checks with one log line per problem in
  ``exitInitializationMode``, and FMU state snapshots serialised with JSON.
- :class:`ChannelController`: eight linear controller channels on that base (the UTM-01 and
  PID controller FMUs differ only in their parameters and matrices).
- Pure helpers: :func:`substeps`, the plans of the batched calls, and the linear channel
  algebra (:class:`StateSpace`, :func:`discretise`, :func:`advance`, ...) that the
  controller model modules import.
- :func:`jit`: compiles the model modules' kernels with numba where numba is installed.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
from pythonfmu import Fmi2Causality, Fmi2Slave, Fmi2Variability, Real
from pythonfmu.enums import Fmi2Status

# --- optional compilation of the model kernels ---------------------------------------------------
# The hot functions of the model modules (the kernels: right-hand sides and RK4 loops on small
# arrays) are written so that they are valid numpy *and* valid numba: with numba installed they
# are compiled (a small-array numpy call costs ~1 us of overhead, the compiled kernel a fraction
# of it); without it, or with MAGLEV_JIT=0, the very same function runs as plain numpy. So an
# FMU still runs where only numpy and scipy are installed, and there is one source either way.
NUMBA_MIN = (0, 59)  # as pyproject.toml asks (tested with 0.68); an older numba means plain numpy


def _jit_wanted() -> bool:
    if os.environ.get("MAGLEV_JIT", "1").strip().lower() in ("0", "false", "no", "off"):
        return False
    try:  # an FMU may run in someone else's Python: any numba that will not do means plain numpy
        import numba

        version = tuple(int(part) for part in numba.__version__.split(".")[:2])
    except Exception:  # noqa: BLE001 - missing, broken (e.g. built for another numpy) or odd version
        return False
    return version >= NUMBA_MIN


JIT_ENABLED = _jit_wanted()


def _source_digest(folder: Path) -> str:
    """Digest of every Python file under ``folder``: the kernels of one module call those of
    others, and numba checks only the calling function's own file for changes, so compiled
    code is cached per version of all of them."""
    h = hashlib.sha256()
    for f in sorted(folder.rglob("*.py")):
        h.update(f.name.encode())
        h.update(f.read_bytes())
    return h.hexdigest()[:16]


def _configure_cache() -> Path | None:
    """Point numba's cache at ``<user cache>/maglev-numba/<digest of the kernels' sources>``
    unless NUMBA_CACHE_DIR is set; the cache folder, or None if no writable place is found
    (then nothing is cached)."""
    import numba

    if os.environ.get("NUMBA_CACHE_DIR"):
        return Path(os.environ["NUMBA_CACHE_DIR"])
    base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "maglev-numba"
    try:
        folder = base / _source_digest(Path(__file__).resolve().parent)
        folder.mkdir(parents=True, exist_ok=True)
    except OSError:
        return None
    numba.config.CACHE_DIR = str(folder)
    return folder


_CACHE_FOLDER = _configure_cache() if JIT_ENABLED else None
_CACHE = _CACHE_FOLDER is not None


def jit_cache_is_cold() -> bool:
    """True when the kernels will be compiled in this process: numba is used and nothing of
    this version of their sources is cached yet (the first run after an install or change)."""
    if not JIT_ENABLED:
        return False
    return _CACHE_FOLDER is None or not any(_CACHE_FOLDER.rglob("*.nbi"))


def jit(fn: Callable) -> Callable:
    """``numba.njit(cache=True)`` when :data:`JIT_ENABLED`, else ``fn`` itself (plain numpy)."""
    if not JIT_ENABLED:
        return fn
    import numba

    return numba.njit(cache=_CACHE, error_model="numpy")(fn)


# --- pure helpers ------------------------------------------------------------------------------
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


# --- linear controller channels (used by both controller model modules) ------------------------
class StateSpace(NamedTuple):
    """One controller channel: x' = A x + B y, dv = C x + D y, y = (a, g)."""

    A: np.ndarray  # (n, n)
    B: np.ndarray  # (n, 2)
    C: np.ndarray  # (n,)
    D: np.ndarray  # (2,)


def channel_parameter_problems(values: dict[str, float], time_constants: tuple[str, ...], gains_reason: str = "") -> list[str]:
    """A readable message for every impossible controller parameter (empty when all are fine).

    Every value must be finite, the ``time_constants`` > 0 s, and, if ``gains_reason`` is
    given, every other value >= 0 (the message gives that reason).
    """
    problems = []
    for name, value in values.items():
        if not np.isfinite(value):
            problems.append(f"{name} = {value!r} must be finite")
        elif name in time_constants:
            if value <= 0:
                problems.append(f"{name} = {value!r} is a time constant and must be > 0 s")
        elif gains_reason and value < 0:
            problems.append(f"{name} = {value!r} must be >= 0 ({gains_reason})")
    return problems


def measurements(acc: np.ndarray, gap: np.ndarray) -> np.ndarray:
    """Stack the measured (acceleration, gap) of the channels into y of shape (channels, 2)."""
    y = np.empty((*np.shape(acc), 2))  # = np.stack((acc, gap), axis=-1), with less call overhead
    y[..., 0] = acc
    y[..., 1] = gap
    return y


def voltage(x: np.ndarray, y: np.ndarray, ss: StateSpace) -> np.ndarray:
    """Voltage deviation of each channel [V]; ``x`` (channels, n), ``y`` (channels, 2)."""
    return x @ ss.C + y @ ss.D


def derivatives(x: np.ndarray, y: np.ndarray, ss: StateSpace) -> np.ndarray:
    """State rates (channels, n) for states ``x`` (channels, n) and measurements ``y`` (channels, 2)."""
    return x @ ss.A.T + y @ ss.B.T


class Discretised(NamedTuple):
    """Exact discretisation over a step h with inputs linear in time (first-order hold).

    x(h) = Phi x(0) + Gamma0 y(0) + Gamma1 ydot, exact for y(t) = y(0) + ydot t.
    """

    Phi: np.ndarray
    Gamma0: np.ndarray
    Gamma1: np.ndarray


def discretise(ss: StateSpace, h: float) -> Discretised:
    """Exact step matrices over ``h`` [s] from one matrix exponential of the augmented system."""
    from scipy.linalg import expm

    n, m = ss.B.shape
    big = np.zeros((n + 2 * m, n + 2 * m))
    big[:n, :n] = ss.A * h
    big[:n, n : n + m] = ss.B * h
    big[n : n + m, n + m :] = np.eye(m) * h
    e = expm(big)
    # Augmented state (x, y, ydot) with y' = ydot, ydot' = 0: exp(M h) maps it over h.
    return Discretised(e[:n, :n], e[:n, n : n + m], e[:n, n + m :])


def advance(x: np.ndarray, y: np.ndarray, ydot: np.ndarray, disc: Discretised) -> np.ndarray:
    """New states (channels, n) after one step of ``disc`` with measurements ``y + ydot * tau``."""
    return x @ disc.Phi.T + y @ disc.Gamma0.T + ydot @ disc.Gamma1.T


# --- the Fmi2Slave base class ------------------------------------------------------------------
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
    """

    author = "maglev-cosim"

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self.units: dict[str, str] = {}  # variable name -> unit, added to the XML by fmus/build.py
        self._par: dict[str, Any] = {}
        self._t0 = 0.0
        self._t = 0.0
        self._out: dict[str, Any] | None = None  # cached outputs, where a subclass caches them
        # batched getReal/setReal (see get_real): value reference -> place in the outputs / inputs
        self._out_slot: dict[int, tuple[str, int | None]] = {}
        self._in_slot: dict[int, tuple[str, int]] = {}
        self._get_plans: dict[tuple[int, ...], np.ndarray | None] = {}
        self._set_plans: dict[tuple[int, ...], list | None] = {}
        self._flat_sizes: dict[str, int] = {}  # output key -> size, in the order of registration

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
            self.parameters_changed()

        var = kind(
            name,
            causality=Fmi2Causality.parameter,
            variability=Fmi2Variability.fixed,
            description=description,
            getter=lambda key=name: self._par[key],
            setter=set_par,
        )
        self.add_variable(var, unit)

    def add_input_array(self, name: str, n: int, unit: str, text: str, key: str = "", item: str = " ({})") -> None:
        """Real inputs ``name[1..n]``, elements of ``self._input_array(key or name)``; descriptions
        ``text + item.format(i)``."""
        key = key or name
        for i in range(n):

            def set_in(value: float, i: int = i) -> None:
                self._input_array(key)[i] = value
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
        offsets = self._flat_offsets
        sizes = self._flat_sizes
        flat = np.empty(self._flat_total)
        for key, n in sizes.items():
            value = out[key]
            if np.size(value) != n:  # every element of an output array must be registered
                raise ValueError(f"outputs {dict(sizes)} do not match the arrays of _outputs() ({key}: {np.size(value)})")
            start = offsets[key]
            flat[start : start + n] = value
        return flat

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
            plan = self._set_plans[key] = group_plan(vrs, self._in_slot)
        if plan is None:
            return super().set_real(vrs, values)
        vals = np.asarray(values, dtype=float)
        changed = set()
        for array, idx, pos in plan:
            target, new = self._input_array(array), vals[pos]
            if target[idx].tobytes() != new.tobytes():  # bit for bit: an equal value changes nothing
                target[idx] = new
                changed.add(array)
        if changed:
            self.inputs_changed(changed)

    # --- FMI functions -------------------------------------------------------------------------
    def setup_experiment(self, start_time: float, stop_time: float | None = None, tolerance: float | None = None) -> None:
        self._t0 = self._t = float(start_time)

    def exit_initialization_mode(self) -> None:
        problems = self._parameter_problems()
        if problems:
            for text in problems:
                self.log_error(f"{self.instance_name}: bad parameter: {text}")
            # pythonfmu turns any exception into fmi2Fatal; the log lines above say why.
            raise ValueError("; ".join(problems))
        self._out = None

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
        }

    def _set_fmu_state(self, state: dict[str, Any]) -> None:
        if state["par"] != self._par:
            self._par = dict(state["par"])
            self.parameters_changed()
        self._t, self._t0 = float(state["t"]), float(state["t0"])
        shapes = state["shapes"]
        self._restore_arrays({k: np.array(v, dtype=float).reshape(shapes[k]) for k, v in state["arrays"].items()})

    @staticmethod
    def _fmu_state_to_bytes(state: dict[str, Any]) -> bytes:
        return json.dumps(state).encode("utf-8")

    @staticmethod
    def _fmu_state_from_bytes(data: bytes) -> dict[str, Any]:
        return json.loads(data.decode("utf-8"))


# --- eight linear controller channels ------------------------------------------------------------
CONTROLLER_INPUTS = (
    ("acc", "m/s2", "absolute sensor acceleration, down +"),
    ("gap", "m", "sensor air gap deviation"),
    ("acc_rate", "m/s3", "time rate of acc, for a first-order hold inside the step (0: hold acc)"),
    ("gap_rate", "m/s", "time rate of gap, for a first-order hold inside the step (0: hold gap)"),
)


class ChannelController(MaglevSlave):
    """Eight linear channels: measured (acc, gap) of each circuit in, voltage deviation out.

    Each doStep advances the channels exactly for measurements linear in time
    (``acc + acc_rate*tau``, ``gap + gap_rate*tau``; rates default to 0, i.e. held inputs),
    with the step matrices cached per step size. A subclass sets ``PARAMS`` (the model's
    parameter dataclass, which raises ValueError listing every impossible value),
    ``N_STATES`` (states per channel) and ``FEEDTHROUGH`` (the inputs with a nonzero column
    of D), and defines :meth:`matrices` and :meth:`parameter_text`.
    """

    N_CHANNELS = 8
    CACHE_SIZE = 8  # step sizes whose exact step matrices are kept (a master rarely uses more)
    PARAMS: type
    N_STATES: int
    FEEDTHROUGH: tuple[str, ...]

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        n = self.N_CHANNELS
        self._par = asdict(self.PARAMS())
        self._ss: StateSpace | None = None
        self._steps: OrderedDict[float, Discretised] = OrderedDict()
        self._u = {name: np.zeros(n) for name, _, _ in CONTROLLER_INPUTS}
        self._x = np.zeros((n, self.N_STATES))
        for name in list(self._par):
            self.add_parameter(name, *self.parameter_text(name))
        for name, unit, text in CONTROLLER_INPUTS:
            self.add_input_array(name, n, unit, text, item=", channel {}")
        self.add_output_array("voltage", n, "V", "voltage deviation commanded to circuit", item=" {}")

    def matrices(self, p: Any) -> StateSpace:
        """The channel's matrices for parameters ``p`` (an instance of ``PARAMS``)."""
        raise NotImplementedError

    def parameter_text(self, name: str) -> tuple[str, str]:
        """(unit, description) of parameter ``name``."""
        raise NotImplementedError

    def parameters_changed(self) -> None:
        self._ss = None
        self._steps.clear()  # step matrices depend on the parameters

    def _input_array(self, key: str) -> np.ndarray:
        return self._u[key]

    def _params(self) -> Any:
        return self.PARAMS(**{k: float(v) for k, v in self._par.items()})

    def _parameter_problems(self) -> list[str]:
        try:
            self._params()
        except ValueError as exc:
            return str(exc).split("; ")
        return []

    def state_space(self) -> StateSpace:
        """The channel's matrices from the FMU parameters (raises ValueError if impossible)."""
        if self._ss is None:
            self._ss = self.matrices(self._params())
        return self._ss

    def _step_matrices(self, h: float) -> Discretised:
        """Exact step matrices for step ``h`` [s], computed once per step size."""
        if h in self._steps:
            self._steps.move_to_end(h)
        else:
            self._steps[h] = discretise(self.state_space(), h)
            if len(self._steps) > self.CACHE_SIZE:
                self._steps.popitem(last=False)
        return self._steps[h]

    def _outputs(self) -> dict[str, np.ndarray]:
        # Cheap (8 x n): recomputed on every read, so it always reflects the current inputs.
        return {"voltage": voltage(self._x, measurements(self._u["acc"], self._u["gap"]), self.state_space())}

    def do_step(self, current_time: float, step_size: float) -> bool:
        y = measurements(self._u["acc"], self._u["gap"])
        ydot = measurements(self._u["acc_rate"], self._u["gap_rate"])
        x = advance(self._x, y, ydot, self._step_matrices(step_size))
        if not np.all(np.isfinite(x)):
            self.log_error(f"t = {current_time + step_size:.6f} s: controller state became non-finite")
            return False
        self._x, self._t = x, current_time + step_size
        return True

    def _state_arrays(self) -> dict[str, np.ndarray]:
        return {"x": self._x, **self._u}

    def _restore_arrays(self, arrays: dict[str, np.ndarray]) -> None:
        self._x = arrays.pop("x")
        self._u = arrays

    def output_dependencies(self) -> dict[str, list[str]]:
        """voltage[c] = C x + D y: it depends directly on the ``FEEDTHROUGH`` inputs of channel c."""
        return {f"voltage[{i + 1}]": [f"{name}[{i + 1}]" for name in self.FEEDTHROUGH] for i in range(self.N_CHANNELS)}
