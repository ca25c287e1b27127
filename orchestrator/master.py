"""The co-simulation master: the three FMUs run together with fmpy at fixed macro steps.

A :class:`SystemDescription` says which FMU plays which part, with which parameters, and
how outputs connect to inputs by variable name. The master

1. loads every FMU with fmpy's ``FMU2Slave`` and checks every connection against the
   model descriptions (name, type, causality) before anything runs;
2. orders the exchange at a communication point from the FMUs' declared output
   dependencies (``ModelStructure``), so that every output is read only after the inputs
   it depends on directly have been set (this system has no algebraic loop; a loop is
   reported as an error);
3. steps all units with one of two schemes:

   * ``jacobi``: every unit steps from the same consistent point, with the inputs it got
     there (and the rates exchanged with them: the vehicle extrapolates the surface with
     ``wdot``, the guideway the force with ``force_rate``);
   * ``gauss-seidel``: the units step one after the other (guideway, vehicle, controller);
     a unit that steps after its source receives, for every input that has a rate input,
     the secant rate ``(u(t+h) - u(t)) / h`` of its source's new output, so it follows the
     source's actual path through the step instead of an extrapolation.

   * ``jacobi-plain``: Jacobi as generic fixed-step masters do it (fmpy's SSP simulator,
     libcosim): after the step every output is read at once and only then written to the
     inputs, so outputs with direct feedthrough (the vehicle's ``acc``, ``gap`` and forces
     depend on the surface) are passed on as computed from the *previous* inputs. Kept to
     compare with those tools; it is far less accurate here (docs/own_controller.md).

   Optionally ``iterations`` corrector passes roll every unit back to ``t`` (FMU state
   get/set) and repeat the step with the secant rates of *all* coupling signals from the
   previous pass (a fixed-point iteration on the coupling).

Divergence (a unit that discards a step, a magnet on the rail, a non-finite value) stops
the run with status "diverged"; the data up to that point is kept.
"""

from __future__ import annotations

import hashlib
import os
import re
import shutil
import tempfile
import time as _time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from orchestrator.coupled import Sample
from orchestrator.results import Divergence, Recorder, RunResult, find_divergence
from orchestrator.scenario import COSIM_SCHEMES, Scenario, ScenarioError

SCHEMES = COSIM_SCHEMES
N_MAGNETS, N_CIRCUITS, N_BOGIES = 16, 8, 4


class CosimError(ScenarioError):
    """A missing or incompatible FMU or connection; the message names the FMU and the variable."""


class FmuFailure(RuntimeError):
    """An FMU that reported an error or fatal status during the run; the message names it."""


# --- the system description -------------------------------------------------------------
@dataclass(frozen=True)
class Connection:
    """``src_unit.src_var`` (an output) feeds ``dst_unit.dst_var`` (an input).

    ``rate``, if given, names the input of ``dst_unit`` that takes the time rate of this
    signal (e.g. ``wdot_magnet[3]`` for ``w_magnet[3]``); the Gauss-Seidel scheme and the
    corrector passes set it to the secant rate of the source over the step.
    ``rate_src`` names the source's own output for that rate, exchanged at communication
    points (``None``: the rate input is left at 0 by Jacobi, i.e. the signal is held).
    """

    src_unit: str
    src_var: str
    dst_unit: str
    dst_var: str
    rate: str | None = None
    rate_src: str | None = None


@dataclass
class UnitSpec:
    path: Path
    parameters: dict[str, Any] = field(default_factory=dict)


@dataclass
class SystemDescription:
    """Which FMU is which unit, their parameters and the connections between them."""

    units: dict[str, UnitSpec]
    connections: list[Connection]
    step_order: list[str]  # order in which Gauss-Seidel steps the units


def _array(name: str, n: int) -> list[str]:
    return [f"{name}[{i + 1}]" for i in range(n)]


def default_connections(controller_rates: bool = True) -> list[Connection]:
    """The wiring of docs/interface.md: surface -> vehicle -> controller -> vehicle -> guideway."""
    conns: list[Connection] = []
    for name, rate, n in (("w_magnet", "wdot_magnet", N_MAGNETS), ("w_sensor", "wdot_sensor", N_CIRCUITS)):
        for v, r in zip(_array(name, n), _array(rate, n)):
            conns.append(Connection("guideway", v, "vehicle", v, rate=r, rate_src=r))
    for v, r in zip(_array("force", N_MAGNETS), _array("force_rate", N_MAGNETS)):
        conns.append(Connection("vehicle", v, "guideway", v, rate=r, rate_src=r))
    for i in range(N_CIRCUITS):
        acc, gap = f"acc[{i + 1}]", f"gap[{i + 1}]"
        if controller_rates:
            conns.append(Connection("vehicle", acc, "controller", acc, rate=f"acc_rate[{i + 1}]"))
            conns.append(Connection("vehicle", gap, "controller", gap, rate=f"gap_rate[{i + 1}]", rate_src=f"gap_rate[{i + 1}]"))
        else:
            conns.append(Connection("vehicle", acc, "controller", acc))
            conns.append(Connection("vehicle", gap, "controller", gap))
        conns.append(Connection("controller", f"voltage[{i + 1}]", "vehicle", f"voltage[{i + 1}]", rate=f"voltage_rate[{i + 1}]"))
    return conns


def scenario_parameters(scenario: Scenario) -> dict[str, dict[str, Any]]:
    """FMU parameter values of each unit for a scenario (names of docs/interface.md)."""
    vp, gp, cp = scenario.vehicle_params(), scenario.guideway_params(), scenario.controller_params()
    irr = scenario.values["irregularity"]
    m = vp.matrices
    # the vehicle integrates with sub-steps no longer than the scenario's time step
    max_substep = scenario.time_step_s
    vehicle = {
        "car_mass": vp.car_mass_kg,
        "car_pitch_inertia": vp.car_pitch_inertia_kgm2,
        "bogie_mass": vp.bogie_mass_kg,
        "bogie_pitch_inertia": vp.bogie_pitch_inertia_kgm2,
        "spring_stiffness": vp.spring_stiffness_n_m,
        "spring_damping": vp.spring_damping_ns_m,
        "coil_turns": vp.coil_turns,
        "pole_area": vp.pole_area_m2,
        "i0": vp.nominal_current_a,
        "z0": vp.nominal_gap_m,
        "R": vp.resistance_ohm,
        "em_model": vp.em_model,
        "speed": scenario.speed_m_s,
        "x_car0": scenario.start_x_m,
        "max_substep": max_substep,
    }
    if irr["file"] is not None:
        profile, scale = str(scenario.resolve(irr["file"]).resolve()), irr["scale"]
    else:
        profile, scale = irr["profile"].upper() if irr["profile"].lower() != "none" else "none", irr["scale"]
    guideway = {
        "span_length": gp.span_length_m,
        "n_spans": gp.n_spans,
        "n_modes": gp.n_modes,
        "mass_per_length": gp.mass_per_length_kg_m,
        "first_frequency": gp.first_frequency_hz,
        "deflection_ratio": 0,
        "damping_ratio": gp.damping_ratio,
        "rigid": gp.rigid,
        "monitor_span": gp.monitor_span + 1,
        "profile": profile,
        "profile_scale": scale,
        "fade_in_length": irr["fade_in_m"],
        "speed": scenario.speed_m_s,
        "x_car0": scenario.start_x_m,
        "max_substep": max_substep,
    }
    guideway.update({f"x_magnet_rel[{k + 1}]": float(x) for k, x in enumerate(m.magnet_x_m)})
    guideway.update({f"x_sensor_rel[{c + 1}]": float(x) for c, x in enumerate(m.sensor_x_m)})
    controller = dict(cp.__dict__)
    return {"vehicle": vehicle, "guideway": guideway, "controller": controller}


BUILT_CONTROLLERS = {"pid": "pid_controller"}  # [cosim] controller_fmu names of our own FMUs (fmus/build.py SPECS)


def system_for_scenario(scenario: Scenario, fmu_dir: Path | None = None) -> SystemDescription:
    """The standard system: our three FMUs (built on first use), or a user's controller
    FMU named in ``[cosim] controller_fmu`` (its parameters are left at their defaults);
    ``controller_fmu = "pid"`` names our built PID controller FMU."""
    from fmus.build import CORE_FMUS, ensure_fmus

    user_controller = scenario.values["cosim"]["controller_fmu"]
    built = (*CORE_FMUS, BUILT_CONTROLLERS[user_controller]) if user_controller in BUILT_CONTROLLERS else CORE_FMUS
    paths = ensure_fmus(fmu_dir, built)
    params = scenario_parameters(scenario)
    controller_path = paths["controller"]
    if user_controller in BUILT_CONTROLLERS:
        controller_path = paths[BUILT_CONTROLLERS[user_controller]]
        params["controller"] = {}
    elif user_controller is not None:
        controller_path = scenario.resolve(user_controller)
        if not controller_path.is_file():
            raise CosimError(f"[cosim] controller_fmu = {user_controller!r}: no such FMU file ({controller_path})")
        params["controller"] = {}
    units = {
        "guideway": UnitSpec(paths["guideway"], params["guideway"]),
        "vehicle": UnitSpec(paths["vehicle"], params["vehicle"]),
        "controller": UnitSpec(controller_path, params["controller"]),
    }
    return SystemDescription(units=units, connections=default_connections(), step_order=["guideway", "vehicle", "controller"])


# --- one FMU instance -------------------------------------------------------------------
def _transfer_values(got: np.ndarray, n_moved: int, n_set: int) -> np.ndarray:
    """What a transfer sets from what it read (values, rates, extras): the first ``n_moved``
    values, then zeros up to ``n_set`` (rate inputs of held signals)."""
    if n_set > n_moved:
        values = np.zeros(n_set)
        values[:n_moved] = got[:n_moved]
        return values
    return got[:n_set]


_FMI_WARNING, _FMI_DISCARD = 1, 2  # fmi2Status: OK, warning, discard, error, fatal, pending
UNPACKED_DIR = ".unpacked"  # beside the FMUs: one folder per FMU file content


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
        # the last getReal's references and values, valid until the next call that can change
        # an output (setReal, doStep, state set or any other FMI call)
        self._read: tuple[tuple[int, ...], np.ndarray] | None = None
        # a setReal held back by set(defer=True): sent before the next call, dropped if the next
        # call is a setReal of (at least) the same references, which would overwrite it anyway
        self._pending: tuple[list[int], np.ndarray] | None = None
        self._covers: dict[tuple[tuple[int, ...], tuple[int, ...]], bool] = {}
        # reference lists whose buffer (_buffers) holds the values the FMU's inputs have now:
        # a setReal of the same list with the same values (bit for bit) is then skipped
        self._sent: set[tuple[int, ...]] = set()
        self._overlaps: dict[tuple[tuple[int, ...], tuple[int, ...]], bool] = {}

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
        self.call("instantiate", loggingOn=False, callbacks=None)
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

    def call(self, method: str, *args: Any, **kwargs: Any) -> Any:
        """Call an FMI function; a failure during set-up is a configuration error, later a
        run-time failure of the FMU."""
        if self._pending is not None:
            self._flush()
        if method != "fmi2GetReal":
            self._read = None
            self._sent.clear()  # e.g. a state set back brings other inputs
        try:
            return getattr(self.slave, method)(*args, **kwargs)
        except self._fmi_error as exc:
            self.failed = True
            message = f"{self.name} ({self.path.name}): {method} failed: {exc}"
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
        key = tuple(refs)
        if self._read is not None and self._read[0] == key and self._pending is None:
            return self._read[1].copy()
        if self._pending is not None:
            self._flush()
        vr, values, view = self._buffers(refs, key)
        status = self._get_real(self.slave.component, vr, len(refs), values)
        if status > _FMI_WARNING:
            self._fail("fmi2GetReal", status)
        self._read = (key, view.copy())
        return view.copy()

    def set(self, refs: list[int], values: np.ndarray, defer: bool = False) -> None:
        """Set the real inputs ``refs``; ``defer``: hold the call back until the next call to
        this unit (and drop it if that call sets the same inputs again)."""
        if self._pending is not None:
            if self._covered(self._pending[0], refs):
                self._pending = None
            else:
                self._flush()
        if defer:
            self._pending = (refs, np.array(values, dtype=float))
            return
        key = tuple(refs)
        vr, buf, view = self._buffers(refs, key)
        if key in self._sent:
            new = np.asarray(values, dtype=float)
            if view.tobytes() == new.tobytes():  # the FMU has these inputs already
                return
            view[:] = new
        else:
            view[:] = values
        self._read = None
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
        raise FmuFailure(f"{self.name} ({self.path.name}): {method} failed: {self._fmi_error(method, status)}")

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
        self._read = None
        status = self._step(self.slave.component, t, h, 0 if self.rolls_back else 1)  # 0: state may be set back
        if status == _FMI_DISCARD:
            return False
        if status > _FMI_WARNING:
            self.failed = True
            error = self._fmi_error("fmi2DoStep", status)
            raise FmuFailure(f"{self.name} ({self.path.name}): doStep at t = {t:.6f} s failed: {error}")
        return True

    def get_state(self) -> Any:
        return self.call("getFMUstate")

    def set_state(self, state: Any) -> None:
        self.call("setFMUstate", state)

    def free(self) -> None:
        """Terminate and free the instance, but keep its shared library loaded.

        pythonfmu binaries run Python code inside this interpreter; unloading the library
        (fmpy's freeInstance does) while Python objects it created are still alive, e.g. the
        traceback of an FMU that failed, crashes the process at the next garbage collection.
        """
        self._pending = self._read = None
        if self.slave is None:
            return
        # FMI 2.0: after an error or fatal status no further call is allowed; pythonfmu's
        # freeInstance on such an instance corrupts the interpreter's heap. Leak it instead.
        if not self.failed:
            for call in (self.slave.terminate, lambda: self.slave.fmi2FreeInstance(self.slave.component)):
                try:
                    call()
                except Exception:  # noqa: BLE001 - best effort while shutting down
                    pass
        self.slave = None


# --- exchange plan ----------------------------------------------------------------------
@dataclass
class Transfer:
    """A batch of connections from one unit to another, moved with one get and one set."""

    src: str
    dst: str
    src_refs: list[int]
    dst_refs: list[int]
    rate_src_refs: list[int]  # source rate outputs (for connections that have one)
    rate_dst_refs: list[int]  # matching destination rate inputs
    rate_index: list[int]  # index into src_refs of the connections with a rate input
    secant_dst_refs: list[int]  # rate inputs of every connection that has one
    # further outputs of the source read with the same getReal at a communication point
    # (what the sample needs; set by CoSimulation)
    extra_refs: list[int] = field(default_factory=list)

    @property
    def get_refs(self) -> list[int]:
        """What the exchange reads from the source in one getReal: values, rates, extras."""
        return self.src_refs + self.rate_src_refs + self.extra_refs

    @property
    def zero_refs(self) -> list[int]:
        """Rate inputs the exchange sets to 0 (the signal is held): only when the source
        offers none of the rates."""
        return [] if self.rate_src_refs else self.secant_dst_refs

    @property
    def set_refs(self) -> list[int]:
        """What the exchange sets on the destination in one setReal: values, rates, zeros."""
        return self.dst_refs + self.rate_dst_refs + self.zero_refs


def exchange_plan(units: dict[str, FmuUnit], connections: list[Connection]) -> list[Transfer]:
    """Order the connections so that each output is read after the inputs it depends on
    directly have been set, then batch consecutive ones between the same two units."""
    deps = {name: u.direct_dependencies() for name, u in units.items()}
    feeding: dict[tuple[str, str], int] = {(c.dst_unit, c.dst_var): i for i, c in enumerate(connections)}
    level: dict[int, int] = {}

    def level_of(i: int, path: tuple[int, ...] = ()) -> int:
        if i in level:
            return level[i]
        if i in path:
            loop = " -> ".join(f"{connections[j].src_unit}.{connections[j].src_var}" for j in (*path, i))
            raise CosimError(f"algebraic loop between FMUs: {loop}")
        c = connections[i]
        inputs: set[str] = set()
        for out in (c.src_var, c.rate_src):  # the transfer moves the rate output too
            if out is None:
                continue
            d = deps[c.src_unit].get(out)
            if d is None:  # undeclared: depends on every input of the source
                d = {n for n, v in units[c.src_unit].variables.items() if v.causality == "input"}
            inputs |= d
        before = [feeding[(c.src_unit, n)] for n in inputs if (c.src_unit, n) in feeding]
        level[i] = 1 + max((level_of(j, (*path, i)) for j in before), default=-1)
        return level[i]

    groups: dict[tuple[int, str, str], list[Connection]] = {}
    for i, c in enumerate(connections):
        groups.setdefault((level_of(i), c.src_unit, c.dst_unit), []).append(c)
    plan = []
    for (_lvl, src, dst), conns in sorted(groups.items(), key=lambda kv: kv[0][0]):
        s, d = units[src], units[dst]
        with_rate = [(k, c) for k, c in enumerate(conns) if c.rate is not None]
        with_rate_src = [(k, c) for k, c in with_rate if c.rate_src is not None]
        plan.append(
            Transfer(
                src=src,
                dst=dst,
                src_refs=s.refs([c.src_var for c in conns]),
                dst_refs=d.refs([c.dst_var for c in conns]),
                rate_src_refs=s.refs([c.rate_src for _, c in with_rate_src]),
                rate_dst_refs=d.refs([c.rate for _, c in with_rate_src]),
                rate_index=[k for k, _ in with_rate],
                secant_dst_refs=d.refs([c.rate for _, c in with_rate]),
            )
        )
    return plan


def check_connections(units: dict[str, FmuUnit], connections: list[Connection]) -> list[Connection]:
    """Check every connection against the model descriptions; drop optional rate links
    the destination does not offer (a user's controller need not take rates)."""
    checked = []
    for c in connections:
        for unit in (c.src_unit, c.dst_unit):
            if unit not in units:
                raise CosimError(f"connection {c.src_unit}.{c.src_var} -> {c.dst_unit}.{c.dst_var}: no unit named {unit!r}")
        what = f"connection {c.src_unit}.{c.src_var} -> {c.dst_unit}.{c.dst_var}"
        units[c.src_unit].require(c.src_var, "output", what)
        units[c.dst_unit].require(c.dst_var, "input", what)
        rate = c.rate if c.rate and units[c.dst_unit].has(c.rate, "input") else None
        rate_src = c.rate_src if rate and c.rate_src and units[c.src_unit].has(c.rate_src, "output") else None
        checked.append(Connection(c.src_unit, c.src_var, c.dst_unit, c.dst_var, rate, rate_src))
    return checked


# --- the master -----------------------------------------------------------------------------
VEHICLE_CHANNELS = {
    "airgap": _array("airgap", N_MAGNETS),
    "force": _array("force", N_MAGNETS),
    "sensor_gap": _array("gap", N_CIRCUITS),
    "sensor_acc": _array("acc", N_CIRCUITS),
    "carbody_acc": ["carbody_acc"],
    "carbody_pitch_acc": ["carbody_pitch_acc"],
    "bogie_acc": _array("bogie_acc", N_BOGIES),
    "current": _array("current", N_CIRCUITS),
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
            self.connections = check_connections(self.units, system.connections)
            self.plan = exchange_plan(self.units, self.connections)
        except Exception:
            self.free()
            raise
        v, g = self.units["vehicle"], self.units["guideway"]
        self._vehicle_refs = {k: v.refs(names) for k, names in VEHICLE_CHANNELS.items()}
        self._voltage_refs = self.units["controller"].refs(_array("voltage", N_CIRCUITS))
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
            units[tr.dst].set(set_refs, _transfer_values(got, n_moved, n_set))
            moved[n] = got[: len(tr.src_refs)]
        self._last_exchange, self._last_read = moved, read
        self._fresh = True
        return moved

    def _make_batches(self) -> list[tuple[Transfer, list[int], list[int], int, int]]:
        """Per transfer: the references of its one getReal and one setReal, how many of the
        values read are set (values and rates) and how many inputs are set."""
        return [(tr, tr.get_refs, tr.set_refs, len(tr.src_refs) + len(tr.rate_src_refs), len(tr.set_refs)) for tr in self.plan]

    def _set_secant_rates(
        self, start_values: dict[int, np.ndarray], end_values: dict[int, np.ndarray], h: float, dst: str | None
    ) -> None:
        for n, tr in enumerate(self.plan):
            if (dst is not None and tr.dst != dst) or not tr.secant_dst_refs or n not in end_values:
                continue
            rate = (end_values[n] - start_values[n])[tr.rate_index] / h
            self.units[tr.dst].set(tr.secant_dst_refs, rate)

    def exchange_after_step(self) -> None:
        """The ``jacobi-plain`` exchange: read every connected output first, then set the
        inputs (no output is re-read after its own inputs change)."""
        snapshot = []
        for tr in self.plan:
            src = self.units[tr.src]
            snapshot.append((tr, src.get(tr.src_refs), src.get(tr.rate_src_refs) if tr.rate_src_refs else None))
        for tr, values, rates in snapshot:
            dst = self.units[tr.dst]
            dst.set(tr.dst_refs, values)
            if rates is not None:
                dst.set(tr.rate_dst_refs, rates)
            elif tr.secant_dst_refs:
                dst.set(tr.secant_dst_refs, np.zeros(len(tr.secant_dst_refs)))
        self._last_exchange = {n: values for n, (_tr, values, _r) in enumerate(snapshot)}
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
            self._set_secant_rates(start_values, end_values, h, None)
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
        for name, unit, takes, reads, defer in self._gs_schedule:
            if not unit.do_step(t, h):
                return name
            for n, set_refs, n_moved, n_set in takes:
                unit.set(set_refs, _transfer_values(got[n], n_moved, n_set), defer=defer)
            for n, get_refs, n_src, secant in reads:
                # read what the next exchange reads (the unit may answer it without a call)
                got[n] = unit.get(get_refs)
                end = got[n][:n_src]
                if secant is not None:  # as _set_secant_rates
                    dst, refs, rate_index = secant
                    dst.set(refs, (end - start_values[n])[rate_index] / h)
        return None

    def _make_gs_schedule(self) -> list[tuple[str, FmuUnit, list, list, bool]]:
        """Per unit in step order, what the Gauss-Seidel pass does after its step: the inputs
        it takes from units stepped before it (transfer, references), the outputs read for
        the units still to step (transfer, references of the exchange's getReal, how many
        are the transfer's values, and the secant-rate inputs they feed), and whether the
        inputs may be deferred (the last unit: the exchange that follows sets them again)."""
        order = self.system.step_order
        schedule = []
        for i, name in enumerate(order):
            before = set(order[:i])
            takes = [(n, b[2], b[3], b[4]) for n, b in enumerate(self._batches) if b[0].dst == name and b[0].src in before]
            reads = []
            for n, (tr, get_refs, _set_refs, _n_moved, _n_set) in enumerate(self._batches):
                if tr.src == name and tr.dst != name and tr.dst not in before:
                    secant = None
                    if tr.secant_dst_refs:
                        secant = (self.units[tr.dst], tr.secant_dst_refs, np.array(tr.rate_index, dtype=np.intp))
                    reads.append((n, get_refs, len(tr.src_refs), secant))
            schedule.append((name, self.units[name], takes, reads, i == len(order) - 1))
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
    n = max(1, int(round(scenario.duration_s / h)))
    t_wall = _time.perf_counter()
    x_start, speed = scenario.start_x_m, scenario.speed_m_s  # derived once, not per step
    z0 = scenario.vehicle_params().nominal_gap_m
    cosim = CoSimulation(system, scheme=scheme, iterations=iterations)
    recorder = Recorder(n + 1)
    divergence: Divergence | None = None
    try:
        cosim.start(0.0)
        with tqdm(
            total=n,
            desc=f"cosim {scenario.name}",
            unit="step",
            disable=(None if progress is None else not progress),
            mininterval=0.5,
            leave=False,
        ) as bar:
            for step in range(n + 1):
                t = step * h
                sample = cosim.communication_point(first=step == 0)
                recorder.add(t, sample)
                divergence = find_divergence(t, sample, np.zeros(1), scenario, x_start + speed * t, z0)
                if divergence is not None or step == n:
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
        extra={"macro_step_s": h, "scheme": scheme, "iterations": iterations},
    )
