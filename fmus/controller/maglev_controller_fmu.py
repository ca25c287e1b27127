"""FMI 2.0 co-simulation wrapper of the UTM-01 levitation controller, 8 channels (pythonfmu).

A thin shell over ``maglev_controller_model``: the state-space matrices and the exact
discretisation live there. Each doStep advances the 8 estimators exactly for measurements
linear in time (``acc + acc_rate*tau``, ``gap + gap_rate*tau``; rates default to 0, i.e.
held inputs), with the step matrices cached per step size. The voltage has direct
feedthrough from the acceleration only (D = [k1, 0]). Variables: docs/interface.md.

The model module is imported from this file's own folder (``resources/`` inside the FMU),
under a module name that no other maglev FMU uses (pythonfmu issue 228).
"""

from __future__ import annotations

import json
import sys
from collections import OrderedDict
from dataclasses import asdict, fields
from pathlib import Path
from typing import Any

import numpy as np
from pythonfmu import Fmi2Causality, Fmi2Slave, Fmi2Variability, Real
from pythonfmu.enums import Fmi2Status

sys.path.insert(0, str(Path(__file__).resolve().parent))
import maglev_controller_model as model  # noqa: E402 - must follow the sys.path entry above

N_CH = model.N_CHANNELS
CACHE_SIZE = 8  # step sizes whose exact step matrices are kept (a master rarely uses more)
PARAM_TEXT = {
    "k": ("", "gain of Eq. 26 (Table 1)"),
    "T": ("s", "estimator time constant (Table 1)"),
    "V": ("", "estimator coefficient (Table 1)"),
}
INPUTS = (
    ("acc", "m/s2", "absolute sensor acceleration, down +"),
    ("gap", "m", "sensor air gap deviation"),
    ("acc_rate", "m/s3", "time rate of acc, for a first-order hold inside the step (0: hold acc)"),
    ("gap_rate", "m/s", "time rate of gap, for a first-order hold inside the step (0: hold gap)"),
)


class MaglevController(Fmi2Slave):
    """Eight UTM-01 channels: measured (acc, gap) of each circuit in, voltage deviation out."""

    author = "maglev-cosim"
    description = "UTM-01 levitation controller, one channel per magnet circuit (MODEL.md, Table 1)"

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self.units: dict[str, str] = {}  # variable name -> unit, added to the XML by fmus/build.py
        self._par: dict[str, float] = asdict(model.ControllerParams())
        self._ss: model.StateSpace | None = None
        self._steps: OrderedDict[float, model.Discretised] = OrderedDict()
        self._u = {name: np.zeros(N_CH) for name, _, _ in INPUTS}
        self._x = np.zeros((N_CH, model.N_ESTIMATOR))
        self._t = 0.0
        # batched getReal/setReal (see get_real): value reference -> channel of an input / the voltage
        self._in_slot: dict[int, tuple[str, int]] = {}
        self._voltage_slot: dict[int, int] = {}
        self._get_plans: dict[tuple[int, ...], np.ndarray | None] = {}
        self._set_plans: dict[tuple[int, ...], list | None] = {}
        self._register()

    # --- variable registration --------------------------------------------------------
    def _add(self, var: Real, unit: str) -> None:
        self.register_variable(var, nested=False)
        if unit:
            self.units[var.name] = unit

    def _register(self) -> None:
        for f in fields(model.ControllerParams):
            unit, text = PARAM_TEXT[f.name[0]]

            def set_par(value: float, key: str = f.name) -> None:
                self._par[key] = value
                self._ss = None
                self._steps.clear()  # step matrices depend on the parameters

            var = Real(
                f.name,
                causality=Fmi2Causality.parameter,
                variability=Fmi2Variability.fixed,
                description=f"{f.name}: {text}",
                getter=lambda key=f.name: self._par[key],
                setter=set_par,
            )
            self._add(var, unit)
        for name, unit, text in INPUTS:
            for i in range(N_CH):

                def set_in(value: float, name: str = name, i: int = i) -> None:
                    self._u[name][i] = value

                var = Real(
                    f"{name}[{i + 1}]",
                    causality=Fmi2Causality.input,
                    description=f"{text}, channel {i + 1}",
                    getter=lambda name=name, i=i: float(self._u[name][i]),
                    setter=set_in,
                )
                self._add(var, unit)
                self._in_slot[var.value_reference] = (name, i)
        for i in range(N_CH):
            var = Real(
                f"voltage[{i + 1}]",
                causality=Fmi2Causality.output,
                description=f"voltage deviation commanded to circuit {i + 1}",
                getter=lambda i=i: float(self._voltage()[i]),
            )
            self._add(var, "V")
            self._voltage_slot[var.value_reference] = i

    # --- batched getReal / setReal ------------------------------------------------------
    # pythonfmu calls one Python getter (setter) per variable; these serve a list of voltages
    # (inputs) with one array operation, same floats. Any other list goes the per-variable way.
    def get_real(self, vrs: list[int]) -> list[float]:
        key = tuple(vrs)
        plan = self._get_plans.get(key, False)
        if plan is False:
            ok = all(vr in self._voltage_slot for vr in vrs)
            plan = self._get_plans[key] = np.array([self._voltage_slot[vr] for vr in vrs], dtype=np.intp) if ok else None
        if plan is None:
            return super().get_real(vrs)
        return self._voltage().take(plan).tolist()

    def set_real(self, vrs: list[int], values: list[float]) -> None:
        key = tuple(vrs)
        plan = self._set_plans.get(key, False)
        if plan is False:
            plan = self._set_plans[key] = _group_plan(vrs, self._in_slot)
        if plan is None:
            return super().set_real(vrs, values)
        vals = np.asarray(values, dtype=float)
        for name, idx, pos in plan:
            self._u[name][idx] = vals[pos]

    # --- model evaluation ---------------------------------------------------------------
    def state_space(self) -> model.StateSpace:
        """The channel's matrices from the FMU parameters (raises ValueError if impossible)."""
        if self._ss is None:
            self._ss = model.utm01_matrices(model.ControllerParams(**{k: float(v) for k, v in self._par.items()}))
        return self._ss

    def _step_matrices(self, h: float) -> model.Discretised:
        """Exact step matrices for step ``h`` [s], computed once per step size."""
        if h in self._steps:
            self._steps.move_to_end(h)
        else:
            self._steps[h] = model.discretise(self.state_space(), h)
            if len(self._steps) > CACHE_SIZE:
                self._steps.popitem(last=False)
        return self._steps[h]

    def _voltage(self) -> np.ndarray:
        # Cheap (8 x 5): recomputed on every read, so it always reflects the current inputs.
        return model.voltage(self._x, model.measurements(self._u["acc"], self._u["gap"]), self.state_space())

    # --- FMI functions ----------------------------------------------------------------------
    def setup_experiment(self, start_time: float, stop_time: float | None = None, tolerance: float | None = None) -> None:
        self._t = float(start_time)

    def exit_initialization_mode(self) -> None:
        problems = parameter_problems(self._par)
        if problems:
            for text in problems:
                self.log(f"{self.instance_name}: bad parameter: {text}", Fmi2Status.error)
            # pythonfmu turns any exception into fmi2Fatal; the log lines above say why.
            raise ValueError("; ".join(problems))

    def do_step(self, current_time: float, step_size: float) -> bool:
        y = model.measurements(self._u["acc"], self._u["gap"])
        ydot = model.measurements(self._u["acc_rate"], self._u["gap_rate"])
        x = model.advance(self._x, y, ydot, self._step_matrices(step_size))
        if not np.all(np.isfinite(x)):
            self.log(f"t = {current_time + step_size:.6f} s: controller state became non-finite", Fmi2Status.error)
            return False
        self._x, self._t = x, current_time + step_size
        return True

    # --- FMU state (rollback and serialisation) ---------------------------------------------
    def _get_fmu_state(self) -> dict[str, Any]:
        """A JSON-ready snapshot: floats survive json exactly (repr round-trips)."""
        return {
            "x": self._x.tolist(),
            "t": self._t,
            "par": dict(self._par),
            "u": {k: v.tolist() for k, v in self._u.items()},
        }

    def _set_fmu_state(self, state: dict[str, Any]) -> None:
        if state["par"] != self._par:
            self._ss = None
            self._steps.clear()
        self._par = dict(state["par"])
        self._x = np.array(state["x"], dtype=float).reshape(N_CH, model.N_ESTIMATOR)
        self._t = float(state["t"])
        self._u = {k: np.array(v, dtype=float) for k, v in state["u"].items()}

    @staticmethod
    def _fmu_state_to_bytes(state: dict[str, Any]) -> bytes:
        return json.dumps(state).encode("utf-8")

    @staticmethod
    def _fmu_state_from_bytes(data: bytes) -> dict[str, Any]:
        return json.loads(data.decode("utf-8"))

    # --- interface metadata used by fmus/build.py -------------------------------------------
    def output_dependencies(self) -> dict[str, list[str]]:
        """voltage[s] = C x + D y with D = [k1, 0]: it depends directly on acc[s] only."""
        return {f"voltage[{i + 1}]": [f"acc[{i + 1}]"] for i in range(N_CH)}


def parameter_problems(par: dict[str, float]) -> list[str]:
    """Readable messages for every impossible parameter (empty if all are fine)."""
    try:
        model.ControllerParams(**{k: float(v) for k, v in par.items()})
    except ValueError as exc:
        return str(exc).split("; ")
    return []


def _group_plan(vrs: list[int], slots: dict[int, tuple[str, int]]) -> list | None:
    """``[(array, indices, positions in vrs)]`` of the inputs ``vrs`` (None: not all are inputs)."""
    if not all(vr in slots for vr in vrs):
        return None
    groups: dict[str, tuple[list[int], list[int]]] = {}
    for pos, vr in enumerate(vrs):
        array, i = slots[vr]
        idx, where = groups.setdefault(array, ([], []))
        idx.append(i)
        where.append(pos)
    return [(a, np.array(i, dtype=np.intp), np.array(w, dtype=np.intp)) for a, (i, w) in groups.items()]
