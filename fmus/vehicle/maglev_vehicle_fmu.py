"""FMI 2.0 co-simulation wrapper of the 10-DOF EMS maglev vehicle (built with pythonfmu).

A thin shell over ``maglev_vehicle_model``: every equation lives there; this file only
maps FMI variables onto the model's arrays (names are 1-based, ``force[1]`` is magnet 1,
the rearmost) and keeps the state between communication points. The variables, units and
signs are documented in ``docs/interface.md``.

Inside the FMU this script sits in ``resources/`` next to a copy of the model module; in
the repository it sits next to the model module itself. Either way the model is imported
from this file's own folder, under a module name that no other maglev FMU uses (two FMUs
whose modules share a name cannot be loaded in one process: pythonfmu issue 228). The
shared wrapper machinery (``support.MaglevSlave``) is ``fmus/maglev_fmu_support.py``, shipped
by fmus/build.py as ``maglev_vehicle_fmu_support`` (the import below is rewritten in the
staged copy).
"""

from __future__ import annotations

import dataclasses
import math
import sys
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
from pythonfmu import String

sys.path.insert(0, str(Path(__file__).resolve().parent))
import fmus.maglev_fmu_support as support  # noqa: E402 - in the FMU: maglev_vehicle_fmu_support (fmus/build.py)

support.handle_rerun(globals(), locals())  # pythonfmu runs this file again at every instantiation

# the model module: inside an FMU imported from a stable copy, where numba finds the compiled
# kernels again wherever the FMU was unpacked (support.import_model)
model = support.import_model("maglev_vehicle_model", Path(__file__).resolve().parent)

N_MAG = model.N_MAGNETS
N_CIR = model.N_CIRCUITS
N_BOG = model.N_BOGIES
DEFAULT_SPEED_M_S = 300.0 / 3.6
# Car centre at t = start time: the default scenario's front magnet 3 m before the first span.
DEFAULT_X_CAR0_M = -3.0 - 3.75 - 0.9375

# FMI parameter name -> (VehicleParams field, unit, description). Scalars only; the
# geometry tuples are exposed element-wise below.
SCALAR_PARAMS: dict[str, tuple[str, str, str]] = {
    "car_mass": ("car_mass_kg", "kg", "car body mass m_c"),
    "car_pitch_inertia": ("car_pitch_inertia_kgm2", "kg.m2", "car body pitch inertia I_c"),
    "bogie_mass": ("bogie_mass_kg", "kg", "mass of one bogie m_b"),
    "bogie_pitch_inertia": ("bogie_pitch_inertia_kgm2", "kg.m2", "pitch inertia of one bogie I_b"),
    "spring_stiffness": ("spring_stiffness_n_m", "N/m", "stiffness k_s of one air spring (8 in all)"),
    "spring_damping": ("spring_damping_ns_m", "N.s/m", "damping c_s of one air spring"),
    "coil_turns": ("coil_turns", "", "turns N of one magnet coil"),
    "pole_area": ("pole_area_m2", "m2", "pole face area A of one magnet"),
    "i0": ("nominal_current_a", "A", "nominal coil current at equilibrium"),
    "z0": ("nominal_gap_m", "m", "nominal air gap at equilibrium (> 0)"),
    "R": ("resistance_ohm", "Ohm", "resistance of one magnet circuit"),
}
GEOMETRY_PARAMS: dict[str, tuple[str, str]] = {
    "bogie_offset": ("bogie_offsets_m", "bogie centre ahead of the car centre, a_j"),
    "spring_offset": ("spring_offsets_m", "air spring ahead of its bogie centre, b_i"),
    "magnet_offset": ("magnet_offsets_m", "magnet ahead of its bogie centre, e_k"),
    "sensor_offset": ("sensor_offsets_m", "gap/acceleration sensor ahead of its bogie centre, s_s"),
}

INPUT_ARRAYS = ("voltage", "voltage_rate", "w_magnet", "wdot_magnet", "w_sensor", "wdot_sensor")
PREVIEW_INPUTS = ("wdot_magnet_step2", "wdot_sensor_step2")  # the surface's rates over the step after the next
CORE_INPUTS = frozenset(("w_magnet", "w_sensor"))  # inputs of vehicle_core
RATE_OUTPUTS = ("gap_rate", "force_rate", "acc_rate")  # secants of the lookahead or derivatives (_rates)
# the RATE_OUTPUTS in the flat output vector until a read needs them
ZERO_RATES = {"gap_rate": np.zeros(N_CIR), "force_rate": np.zeros(N_MAG), "acc_rate": np.zeros(N_CIR)}


class MaglevVehicle(support.MaglevSlave):
    """EMS maglev vehicle: 16 magnet forces out, guideway surface and voltages in."""

    description = "10-DOF EMS maglev vehicle with 16 electromagnets in 8 circuits (docs/equations.md)"
    # the surface's rates (support.MaglevSlave.check_wiring): without them the vehicle is lost (docs/interface.md)
    RATE_REQUIRED = {"w_magnet": ("w_magnet", "wdot_magnet"), "w_sensor": ("w_sensor", "wdot_sensor")}

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        defaults = model.VehicleParams()
        self._par: dict[str, Any] = {name: getattr(defaults, field) for name, (field, _, _) in SCALAR_PARAMS.items()}
        self._par["em_model"] = defaults.em_model
        for name, (field, _) in GEOMETRY_PARAMS.items():
            for i, value in enumerate(getattr(defaults, field)):
                self._par[f"{name}[{i + 1}]"] = value
        self._par.update(speed=DEFAULT_SPEED_M_S, x_car0=DEFAULT_X_CAR0_M, max_substep=1e-3)
        self._params: model.VehicleParams | None = None
        self._core: dict[str, Any] | None = None  # outputs that depend on the state and w only (cached)
        self._ahead: Lookahead | None = None  # the next step, integrated ahead (cached; for the rates)
        self._u_now: model.VehicleInputs | None = None  # the inputs at the current time (cached)
        self._flat: np.ndarray | None = None  # flat outputs of the batched getReal: the core ...
        self._flat_rates = False  # ... and whether the RATE_OUTPUTS are written into it
        self._u = model.VehicleInputs()
        self._preview = {key: np.zeros(N_MAG if "magnet" in key else N_CIR) for key in PREVIEW_INPUTS}
        self._y = np.zeros(model.STATE_SIZE)
        self._register_parameters()
        self._register_inputs()
        self._register_outputs()
        self.load_start_values()

    # --- variable registration and the hooks of support.MaglevSlave ---------------------------
    def parameters_changed(self) -> None:
        self._params = None  # derived matrices must be rebuilt
        self._drop_outputs()

    def inputs_changed(self, keys: set[str] | None = None) -> None:
        # docs/interface.md: w_magnet, w_sensor reach nearly every output (the cached core);
        # every input reaches the RATE_OUTPUTS (through the lookahead).
        self._u_now = None
        if keys is None or not keys.isdisjoint(CORE_INPUTS):
            self._drop_outputs()
        else:
            self._out = self._ahead = None
            self._flat_rates = False

    def _drop_outputs(self) -> None:
        """Forget every cached output (new state, new w inputs, new parameters)."""
        self._core = self._out = self._flat = self._ahead = self._u_now = None
        self._flat_rates = False

    def exit_initialization_mode(self) -> None:
        super().exit_initialization_mode()
        self._drop_outputs()

    def _input_array(self, key: str) -> np.ndarray:
        return self._preview[key] if key in self._preview else getattr(self._u, key)

    def _register_parameters(self) -> None:
        for name, (_, unit, text) in SCALAR_PARAMS.items():
            self.add_parameter(name, unit, text)
        self.add_parameter("em_model", "", "magnet law: 'nonlinear' (Eq. 10, 11) or 'linear' (Eq. 2, 8)", String)
        for name, (field, text) in GEOMETRY_PARAMS.items():
            for i in range(len(getattr(model.VehicleParams(), field))):
                self.add_parameter(f"{name}[{i + 1}]", "m", f"{text}, number {i + 1} from the rear")
        self.add_parameter("speed", "m/s", "constant forward speed V (used for x_magnet, x_sensor)")
        self.add_parameter("x_car0", "m", "track position of the car centre at the start time")
        self.add_parameter("max_substep", "s", "longest RK4 sub-step inside one doStep")
        self.add_rate_outputs_parameter()

    def _register_inputs(self) -> None:
        # each value input with a rate follows value + rate*(t - t_set) until it is set again
        self.add_input_array("voltage", N_CIR, "V", "voltage deviation applied to circuit")
        self.add_input_array("voltage_rate", N_CIR, "V/s", "rate of voltage, 0 = held", rate_of="voltage")
        for point, n in (("magnet", N_MAG), ("sensor", N_CIR)):
            w = f"w_{point}"
            self.add_input_array(w, n, "m", f"guideway surface displacement under {point}, down +")
            text = f"rate of {w} over the next step, seen by the moving {point}"
            self.add_input_array(f"wdot_{point}", n, "m/s", text, rate_of=w)
            text = f"rate of {w} over the step after the next (a preview for masters that set inputs after reading outputs)"
            self.add_input_array(f"wdot_{point}_step2", n, "m/s", text, rate2_of=w)

    def _register_outputs(self) -> None:
        arrays = [
            ("force", N_MAG, "N", "total magnet force incl. F_m0, acting down on the rail (up on the bogie)"),
            ("force_rate", N_MAG, "N/s", "time rate of force"),
            ("x_magnet", N_MAG, "m", "track position of the magnet"),
            ("airgap", N_MAG, "m", "air gap deviation at the magnet (total gap = z0 + airgap)"),
            ("x_sensor", N_CIR, "m", "track position of the sensor"),
            ("gap", N_CIR, "m", "air gap deviation measured by the sensor"),
            ("gap_rate", N_CIR, "m/s", "time rate of gap"),
            ("acc", N_CIR, "m/s2", "absolute vertical acceleration of the sensor, down +"),
            ("acc_rate", N_CIR, "m/s3", "time rate of acc (jerk of the sensor)"),
            ("current", N_CIR, "A", "current deviation of the circuit"),
            ("bogie_acc", N_BOG, "m/s2", "heave acceleration of the bogie, down +"),
        ]
        for key, n, unit, text in arrays:
            self.add_output_array(key, n, unit, text)
        self.add_output("carbody_acc", "carbody_acc", None, "m/s2", "car body heave acceleration, down +")
        self.add_output("carbody_pitch_acc", "carbody_pitch_acc", None, "rad/s2", "car body pitch acceleration")
        # Real, not Integer: a master that handles only Real variables reads it too
        text = "0, or the number of the first magnet whose total gap z0 + airgap <= 0 (it hit the rail)"
        self.add_output("contact_magnet", "contact_magnet", None, "", text)

    # --- model evaluation ---------------------------------------------------------------
    def params(self) -> model.VehicleParams:
        """The model parameters from the FMU parameters (raises ValueError if impossible)."""
        if self._params is None:
            self._params = build_params(self._par)
        return self._params

    def _outputs(self) -> dict[str, np.ndarray]:
        """All outputs at the current time from the state and the current inputs (cached in
        two levels: the core, which only a new state or new ``w`` inputs invalidate, and the
        rates on top of it, which any other new input invalidates)."""
        if self._out is None:
            core = self._core_outputs()
            self._out = {**core, **self._rates(core)}
        return self._out

    def _rates(self, core: dict[str, Any]) -> dict[str, np.ndarray]:
        """The RATE_OUTPUTS: secants of the lookahead, or derivatives (parameter rate_outputs)."""
        if self.secant_rates():
            return secant_rates(core, self._lookahead())
        return derivative_rates(core, self._y, self._inputs_now(), self.params())

    def _lookahead(self) -> Lookahead:
        """The next step (of the size of the last one) integrated ahead with the inputs as they
        stand, for the rate outputs; a doStep of that size with unchanged inputs takes it."""
        if self._ahead is None:
            h = self._step_hint
            self._ahead = look_ahead(self._y, self._inputs_now(), self._car_position(self._t + h), h, self._par, self.params())
        return self._ahead

    def _core_outputs(self) -> dict[str, Any]:
        if self._core is None:
            t, signals = self._t, self._signals  # the core depends on the w signals only
            current = signals["w_magnet"].time == t and signals["w_sensor"].time == t
            u = self._u if current else self._inputs_now()
            self._core = vehicle_core(self._y, u, self._car_position(t), self.params())
        return self._core

    def _inputs_now(self) -> model.VehicleInputs:
        """The inputs as they stand at the current time (support.MaglevSlave.effective_input):
        after a doStep and before new inputs are set, the values extrapolated with their rates
        (cached until an input or the time changes)."""
        if self._u_now is None:
            self._u_now = self._u if self.inputs_are_current() else self._extrapolated_inputs()
        return self._u_now

    def _extrapolated_inputs(self) -> model.VehicleInputs:
        """``self._u`` with the values (and slopes) of the signals set before now as they stand now."""
        now = {}
        for value, rate in (("voltage", ""), ("w_magnet", "wdot_magnet"), ("w_sensor", "wdot_sensor")):
            if self._signals[value].time != self._t:
                now[value] = self.effective_input(value)
                if rate:
                    now[rate] = self.effective_rate(value)
        return dataclasses.replace(self._u, **now)

    def _flat_outputs(self, plan: np.ndarray | None = None) -> np.ndarray:
        """The flat output vector, valid at least at the positions ``plan`` (None: all):
        the core's part is concatenated once per core, the RATE_OUTPUTS (which need the
        lookahead, the dearest part) are written into it only when the plan reads one."""
        core = self._core_outputs()
        if self._flat is None:
            self._flat = self._concatenate_outputs({**core, **ZERO_RATES})
        if not self._flat_rates and (plan is None or self._reads_outputs(plan, RATE_OUTPUTS)):
            for key, values in self._rates(core).items():
                start = self._flat_offsets[key]
                self._flat[start : start + self._flat_sizes[key]] = values
            self._flat_rates = True
        return self._flat

    def _car_position(self, t: float) -> float:
        return self._par["x_car0"] + self._par["speed"] * (t - self._t0)

    def _parameter_problems(self) -> list[str]:
        return parameter_problems(self._par)

    # --- FMI functions ----------------------------------------------------------------------
    def do_step(self, current_time: float, step_size: float) -> bool:
        self.check_wiring(current_time, step_size)
        p = self.params()
        ahead = self._ahead
        u = self._inputs_now()  # the inputs of this step, at its start
        if ahead is not None and ahead.step_s == step_size and current_time == self._t:
            y = ahead.y  # the lookahead of the rate outputs was this very step
        else:
            y = model.advance(self._y, u, step_size, p, support.substeps(step_size, self._par["max_substep"]))
        self._step_hint = step_size
        if not np.all(np.isfinite(y)):
            self.log_error(f"t = {current_time + step_size:.6f} s: vehicle state became non-finite; step rejected")
            return False
        self._y, self._t = y, current_time + step_size
        self._drop_outputs()
        # only the magnet gaps are needed here (the inputs usually change before any read),
        # on the surface as it stood at the end of the step (the line the step followed)
        hit = first_contact(p.fast.magnet_gap(y, u.w_magnet + u.wdot_magnet * step_size), p)
        if hit:
            j = (hit - 1) // 4 + 1
            self.log_error(
                f"t = {self._t:.6f} s: magnet {hit} (bogie {j}) touched the rail at x = "
                f"{self._outputs()['x_magnet'][hit - 1]:.3f} m (total gap <= 0)"
            )
            return False
        return True

    # --- FMU state (rollback and serialisation: support.MaglevSlave) ----------------------------
    def _state_arrays(self) -> dict[str, np.ndarray]:
        return {"y": self._y, **{k: getattr(self._u, k) for k in INPUT_ARRAYS}, **self._preview}

    def _restore_arrays(self, arrays: dict[str, np.ndarray]) -> None:
        self._y = arrays.pop("y")
        self._preview = {key: arrays.pop(key) for key in PREVIEW_INPUTS}
        self._u = model.VehicleInputs(**arrays)
        self._drop_outputs()

    # --- interface metadata used by fmus/build.py -------------------------------------------
    def output_dependencies(self) -> dict[str, list[str]]:
        """Inputs each output depends on directly (feedthrough), for ModelStructure."""
        return vehicle_dependencies(model.VehicleParams())


def build_params(par: dict[str, Any]) -> model.VehicleParams:
    """VehicleParams from FMI parameter values (raises ValueError with every problem)."""
    kwargs: dict[str, Any] = {field: float(par[name]) for name, (field, _, _) in SCALAR_PARAMS.items()}
    for name, (field, _) in GEOMETRY_PARAMS.items():
        n = len(getattr(model.VehicleParams(), field))
        kwargs[field] = tuple(float(par[f"{name}[{i + 1}]"]) for i in range(n))
    kwargs["em_model"] = str(par["em_model"]).strip().lower()
    return model.VehicleParams(**kwargs)


def parameter_problems(par: dict[str, Any]) -> list[str]:
    """Readable messages for every impossible parameter (empty if all are fine)."""
    problems = []
    try:
        build_params(par)
    except ValueError as exc:
        problems.append(str(exc))
    if not (math.isfinite(par["speed"]) and par["speed"] >= 0):
        problems.append(f"speed = {par['speed']!r} must be a finite number >= 0 m/s")
    if not math.isfinite(par["x_car0"]):
        problems.append(f"x_car0 = {par['x_car0']!r} must be finite")
    if not (math.isfinite(par["max_substep"]) and par["max_substep"] > 0):
        problems.append(f"max_substep = {par['max_substep']!r} must be a finite number > 0 s")
    return problems


def vehicle_outputs(y: np.ndarray, u: model.VehicleInputs, x_car_m: float, p: model.VehicleParams) -> dict[str, np.ndarray]:
    """Every FMU output from state ``y``, inputs ``u`` and car-centre position [m], with
    ``rate_outputs = "derivative"``."""
    core = vehicle_core(y, u, x_car_m, p)
    return {**core, **derivative_rates(core, y, u, p)}


NO_SURFACE_RATE = np.zeros(N_CIR)


def first_contact(magnet_gap: np.ndarray, p: model.VehicleParams) -> int:
    """0, or the number of the first magnet on the rail (total gap <= 0)."""
    contact = model.contact_magnets(magnet_gap, p)
    return int(contact[0] + 1) if contact.size else 0


def vehicle_core(y: np.ndarray, u: model.VehicleInputs, x_car_m: float, p: model.VehicleParams) -> dict[str, Any]:
    """The outputs that depend on the state and ``w_magnet``, ``w_sensor`` only, and the
    state parts of the rates (``_sensor_rate`` = H qdot, ``_magnet_rate`` = G qdot)."""
    m = p.matrices
    # = model.respond (tests); with wdot_sensor = 0 its sensor_gap_rate is H qdot exactly
    r = p.fast.respond(y, u.w_magnet, u.w_sensor, NO_SURFACE_RATE)
    q, qd, di = model.split_state(y)
    return {
        "force": r.force,
        "x_magnet": x_car_m + m.magnet_x_m,
        "airgap": r.magnet_gap,
        "x_sensor": x_car_m + m.sensor_x_m,
        "gap": r.sensor_gap,
        "acc": r.sensor_acc,
        "current": di.copy(),
        "bogie_acc": r.qdd[2 : 2 + N_BOG],
        "carbody_acc": np.float64(r.qdd[0]),
        "carbody_pitch_acc": np.float64(r.qdd[1]),
        "_sensor_rate": r.sensor_gap_rate,
        "_magnet_rate": m.magnet @ qd,
        "_qdd": r.qdd,
        # almost always 0: the full search only when some gap is near the rail
        "contact_magnet": np.float64(0.0 if r.magnet_gap.min() > -0.5 * p.nominal_gap_m else first_contact(r.magnet_gap, p)),
    }


class Lookahead(NamedTuple):
    """The vehicle's next step integrated ahead (see :func:`look_ahead`)."""

    step_s: float
    y: np.ndarray  # the state at its end
    core: dict[str, Any]  # the core outputs there


def look_ahead(
    y: np.ndarray, u: model.VehicleInputs, x_car_end_m: float, step_s: float, par: dict[str, Any], p: model.VehicleParams
) -> Lookahead:
    """The step of ``step_s`` [s] ahead with the inputs ``u`` as signals (value + rate * tau), as
    ``doStep`` will take it if nothing changes: the state at its end and the core outputs
    there, on the inputs as they will stand (``x_car_end_m``: the car centre then)."""
    y1 = model.advance(y, u, step_s, p, support.substeps(step_s, par["max_substep"]))
    u1 = model.VehicleInputs(
        voltage=u.voltage + u.voltage_rate * step_s,
        voltage_rate=u.voltage_rate,
        w_magnet=u.w_magnet + u.wdot_magnet * step_s,
        wdot_magnet=u.wdot_magnet,
        w_sensor=u.w_sensor + u.wdot_sensor * step_s,
        wdot_sensor=u.wdot_sensor,
    )
    return Lookahead(step_s, y1, vehicle_core(y1, u1, x_car_end_m, p))


def secant_rates(core: dict[str, Any], ahead: Lookahead) -> dict[str, np.ndarray]:
    """The RATE_OUTPUTS: the secants of ``gap``, ``force`` and ``acc`` over the step ahead.

    What a receiver needs to extrapolate a signal over the next communication step is its
    path through that step, not its slope now: a magnet crossing a support within the step
    changes the surface slope there, and a generic master reads these outputs before any new
    input arrives. The secant of the vehicle's own lookahead carries both."""
    h = ahead.step_s
    pairs = (("gap_rate", "gap"), ("force_rate", "force"), ("acc_rate", "acc"))
    return {key: (ahead.core[name] - core[name]) / h for key, name in pairs}


def derivative_rates(
    core: dict[str, Any], y: np.ndarray, u: model.VehicleInputs, p: model.VehicleParams
) -> dict[str, np.ndarray]:
    """The RATE_OUTPUTS as time derivatives now (``model.rates_now_kernel``): the gap rate, the
    chain rule of the magnet force with the current rate at the present voltage, and the
    sensors' jerk."""
    gap_rate, force_rate, acc_rate = model.rates_now_kernel(
        y,
        core["_qdd"],
        core["airgap"],
        core["gap"],
        core["_sensor_rate"],
        core["_magnet_rate"],
        u.wdot_magnet,
        u.wdot_sensor,
        u.voltage,
        p.fast.kernel,
    )
    return {"gap_rate": gap_rate, "force_rate": force_rate, "acc_rate": acc_rate}


def vehicle_dependencies(p: model.VehicleParams) -> dict[str, list[str]]:
    """Direct input dependencies of every output, read off the model's matrices.

    Accelerations depend on the magnet forces through ``M^-1 G^T``: a sensor or bogie
    feels only the magnets of its own bogie, the car body none (it hangs on springs). The
    RATE_OUTPUTS are secants of the lookahead, which integrates the whole vehicle with
    every input signal: they depend on every input.
    """
    m = p.matrices
    magnet_dofs = m.magnet != 0  # (16, 10)
    acc_magnets = (np.abs(m.sensor) @ magnet_dofs.T) != 0  # (8, 16)
    sizes = {name: N_MAG if "magnet" in name else N_CIR for name in INPUT_ARRAYS + PREVIEW_INPUTS}
    every_input = [f"{name}[{i + 1}]" for name, n in sizes.items() for i in range(n)]
    deps: dict[str, list[str]] = {}
    for k in range(N_MAG):
        own = [f"w_magnet[{k + 1}]"]
        deps[f"force[{k + 1}]"] = own
        deps[f"airgap[{k + 1}]"] = own
        deps[f"x_magnet[{k + 1}]"] = []
        deps[f"force_rate[{k + 1}]"] = every_input
    for c in range(N_CIR):
        deps[f"acc_rate[{c + 1}]"] = every_input
        deps[f"gap_rate[{c + 1}]"] = every_input
        deps[f"x_sensor[{c + 1}]"] = []
        deps[f"gap[{c + 1}]"] = [f"w_sensor[{c + 1}]"]
        deps[f"acc[{c + 1}]"] = [f"w_magnet[{k + 1}]" for k in np.flatnonzero(acc_magnets[c])]
        deps[f"current[{c + 1}]"] = []
    for j in range(N_BOG):
        deps[f"bogie_acc[{j + 1}]"] = [f"w_magnet[{k + 1}]" for k in np.flatnonzero(magnet_dofs[:, 2 + j])]
    deps["carbody_acc"] = [f"w_magnet[{k + 1}]" for k in np.flatnonzero(magnet_dofs[:, 0])]
    deps["carbody_pitch_acc"] = [f"w_magnet[{k + 1}]" for k in np.flatnonzero(magnet_dofs[:, 1])]
    deps["contact_magnet"] = [f"w_magnet[{k + 1}]" for k in range(N_MAG)]
    return deps
