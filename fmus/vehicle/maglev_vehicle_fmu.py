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

import math
import sys
from pathlib import Path
from typing import Any

import numpy as np
from pythonfmu import Fmi2Causality, Fmi2Variability, Integer, String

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
CORE_INPUTS = frozenset(("w_magnet", "w_sensor"))  # inputs of vehicle_core
RATE_INPUTS = frozenset(("voltage", "wdot_magnet", "wdot_sensor"))  # further inputs of vehicle_rates
RATE_OUTPUTS = ("gap_rate", "force_rate")  # the outputs vehicle_rates adds to the core


class MaglevVehicle(support.MaglevSlave):
    """EMS maglev vehicle: 16 magnet forces out, guideway surface and voltages in."""

    description = "10-DOF EMS maglev vehicle with 16 electromagnets in 8 circuits (MODEL.md)"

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
        self._flat: np.ndarray | None = None  # flat outputs of the batched getReal: the core ...
        self._flat_rates: set[str] = set()  # ... and those of RATE_OUTPUTS written into it
        self._needs_force_rate: dict[int, bool] = {}  # getReal plan (id) -> does it read force_rate
        self._u = model.VehicleInputs()
        self._y = np.zeros(model.STATE_SIZE)
        self._register_parameters()
        self._register_inputs()
        self._register_outputs()

    # --- variable registration and the hooks of support.MaglevSlave ---------------------------
    def parameters_changed(self) -> None:
        self._params = None  # derived matrices must be rebuilt
        self._drop_outputs()

    def inputs_changed(self, keys: set[str] | None = None) -> None:
        # docs/interface.md: w_magnet, w_sensor reach nearly every output (the cached core);
        # wdot_* and voltage only gap_rate and force_rate; voltage_rate no output.
        if keys is None or not keys.isdisjoint(CORE_INPUTS):
            self._drop_outputs()
        elif not keys.isdisjoint(RATE_INPUTS):
            self._out = None
            if "wdot_sensor" in keys:
                self._flat_rates.clear()  # gap_rate, and force_rate through the current rate
            else:
                self._flat_rates.discard("force_rate")

    def _drop_outputs(self) -> None:
        """Forget every cached output (new state, new w inputs, new parameters)."""
        self._core = self._out = self._flat = None
        self._flat_rates.clear()

    def exit_initialization_mode(self) -> None:
        super().exit_initialization_mode()
        self._drop_outputs()

    def _input_array(self, key: str) -> np.ndarray:
        return getattr(self._u, key)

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

    def _register_inputs(self) -> None:
        self.add_input_array("voltage", N_CIR, "V", "voltage deviation applied to circuit")
        self.add_input_array("voltage_rate", N_CIR, "V/s", "rate of voltage through the step, 0 = hold")
        self.add_input_array("w_magnet", N_MAG, "m", "guideway surface displacement under magnet, down +")
        self.add_input_array("wdot_magnet", N_MAG, "m/s", "rate of w_magnet seen by the moving magnet")
        self.add_input_array("w_sensor", N_CIR, "m", "guideway surface displacement under sensor, down +")
        self.add_input_array("wdot_sensor", N_CIR, "m/s", "rate of w_sensor seen by the moving sensor")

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
            ("current", N_CIR, "A", "current deviation of the circuit"),
            ("bogie_acc", N_BOG, "m/s2", "heave acceleration of the bogie, down +"),
        ]
        for key, n, unit, text in arrays:
            self.add_output_array(key, n, unit, text)
        self.add_output("carbody_acc", "carbody_acc", None, "m/s2", "car body heave acceleration, down +")
        self.add_output("carbody_pitch_acc", "carbody_pitch_acc", None, "rad/s2", "car body pitch acceleration")
        contact = Integer(
            "contact_magnet",
            causality=Fmi2Causality.output,
            variability=Fmi2Variability.discrete,
            description="0, or the number of the first magnet whose total gap z0 + airgap <= 0 (it hit the rail)",
            getter=lambda: first_contact(self._core_outputs()["airgap"], self.params()),  # only when read
        )
        self.add_variable(contact, "")

    # --- model evaluation ---------------------------------------------------------------
    def params(self) -> model.VehicleParams:
        """The model parameters from the FMU parameters (raises ValueError if impossible)."""
        if self._params is None:
            self._params = build_params(self._par)
        return self._params

    def _outputs(self) -> dict[str, np.ndarray]:
        """All outputs at the current time from the state and the current inputs (cached in
        two levels: the core, which only a new state or new ``w`` inputs invalidate, and the
        rates on top of it, which a new ``wdot`` or voltage invalidates)."""
        if self._out is None:
            self._out = vehicle_rates(self._core_outputs(), self._y, self._u, self.params())
        return self._out

    def _core_outputs(self) -> dict[str, Any]:
        if self._core is None:
            self._core = vehicle_core(self._y, self._u, self._car_position(self._t), self.params())
        return self._core

    def _flat_outputs(self, plan: np.ndarray | None = None) -> np.ndarray:
        """The flat output vector, valid at least at the positions ``plan`` (None: all):
        the core's part is concatenated once per core, ``gap_rate`` is written into it when
        missing, ``force_rate`` (the dearest rate) only when the plan reads it."""
        core = self._core_outputs()
        if self._flat is None:
            zeros = {k: np.zeros(self._flat_sizes[k]) for k in RATE_OUTPUTS}
            self._flat = self._concatenate_outputs({**core, **zeros})
        flat, done = self._flat, self._flat_rates
        if len(done) < len(RATE_OUTPUTS):
            p = self.params()
            gap_rate = vehicle_gap_rate(core, self._u)
            if "gap_rate" not in done:
                self._write_flat("gap_rate", gap_rate)
            if "force_rate" not in done and (plan is None or self._reads_force_rate(plan)):
                self._write_flat("force_rate", vehicle_force_rate(core, gap_rate, self._y, self._u, p))
        return flat

    def _write_flat(self, key: str, values: np.ndarray) -> None:
        start = self._flat_offsets[key]
        self._flat[start : start + self._flat_sizes[key]] = values
        self._flat_rates.add(key)

    def _reads_force_rate(self, plan: np.ndarray) -> bool:
        hit = self._needs_force_rate.get(id(plan))
        if hit is None:
            start = self._flat_offsets["force_rate"]
            hit = self._needs_force_rate[id(plan)] = bool(np.any((plan >= start) & (plan < start + N_MAG)))
        return hit

    def _car_position(self, t: float) -> float:
        return self._par["x_car0"] + self._par["speed"] * (t - self._t0)

    def _parameter_problems(self) -> list[str]:
        return parameter_problems(self._par)

    # --- FMI functions ----------------------------------------------------------------------
    def do_step(self, current_time: float, step_size: float) -> bool:
        p = self.params()
        n = support.substeps(step_size, self._par["max_substep"])
        y = model.advance(self._y, self._u, step_size, p, n)
        if not np.all(np.isfinite(y)):
            self.log_error(f"t = {current_time + step_size:.6f} s: vehicle state became non-finite; step rejected")
            return False
        self._y, self._t = y, current_time + step_size
        self._drop_outputs()
        # only the magnet gaps are needed here (the inputs usually change before any read)
        hit = first_contact(p.fast.magnet_gap(y, self._u.w_magnet), p)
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
        return {"y": self._y, **{k: getattr(self._u, k) for k in INPUT_ARRAYS}}

    def _restore_arrays(self, arrays: dict[str, np.ndarray]) -> None:
        self._y = arrays.pop("y")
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
    """Every FMU output from state ``y``, inputs ``u`` and car-centre position [m]."""
    return vehicle_rates(vehicle_core(y, u, x_car_m, p), y, u, p)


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
    }


def vehicle_rates(core: dict[str, Any], y: np.ndarray, u: model.VehicleInputs, p: model.VehicleParams) -> dict[str, Any]:
    """Every output: the core plus ``gap_rate`` and ``force_rate``, which also depend on
    ``wdot_magnet``, ``wdot_sensor`` and ``voltage``."""
    gap_rate = vehicle_gap_rate(core, u)
    out = dict(core)
    out.update(gap_rate=gap_rate, force_rate=vehicle_force_rate(core, gap_rate, y, u, p))
    return out


def vehicle_gap_rate(core: dict[str, Any], u: model.VehicleInputs) -> np.ndarray:
    """``gap_rate``: the ``sensor_gap_rate`` of ``model.respond``, bit for bit."""
    return core["_sensor_rate"] - u.wdot_sensor


def vehicle_force_rate(
    core: dict[str, Any], gap_rate: np.ndarray, y: np.ndarray, u: model.VehicleInputs, p: model.VehicleParams
) -> np.ndarray:
    """``force_rate`` (the chain rule of the magnet force, with the current rate)."""
    di = model.split_state(y)[2]
    didt = p.fast.current_rate(di, core["gap"], gap_rate, u.voltage)
    airgap_rate = core["_magnet_rate"] - u.wdot_magnet
    return model.force_rate_kernel(di, didt, core["airgap"], airgap_rate, p.fast.kernel)  # = model.magnet_force_rate


def vehicle_dependencies(p: model.VehicleParams) -> dict[str, list[str]]:
    """Direct input dependencies of every output, read off the model's matrices.

    Accelerations depend on the magnet forces through ``M^-1 G^T``: a sensor or bogie
    feels only the magnets of its own bogie, the car body none (it hangs on springs).
    """
    m = p.matrices
    magnet_dofs = m.magnet != 0  # (16, 10)
    acc_magnets = (np.abs(m.sensor) @ magnet_dofs.T) != 0  # (8, 16)
    deps: dict[str, list[str]] = {}
    for k in range(N_MAG):
        c = int(m.magnet_circuit[k])
        own = [f"w_magnet[{k + 1}]"]
        deps[f"force[{k + 1}]"] = own
        deps[f"airgap[{k + 1}]"] = own
        deps[f"x_magnet[{k + 1}]"] = []
        deps[f"force_rate[{k + 1}]"] = own + [
            f"wdot_magnet[{k + 1}]",
            f"voltage[{c + 1}]",
            f"w_sensor[{c + 1}]",
            f"wdot_sensor[{c + 1}]",
        ]
    for c in range(N_CIR):
        deps[f"x_sensor[{c + 1}]"] = []
        deps[f"gap[{c + 1}]"] = [f"w_sensor[{c + 1}]"]
        deps[f"gap_rate[{c + 1}]"] = [f"wdot_sensor[{c + 1}]"]
        deps[f"acc[{c + 1}]"] = [f"w_magnet[{k + 1}]" for k in np.flatnonzero(acc_magnets[c])]
        deps[f"current[{c + 1}]"] = []
    for j in range(N_BOG):
        deps[f"bogie_acc[{j + 1}]"] = [f"w_magnet[{k + 1}]" for k in np.flatnonzero(magnet_dofs[:, 2 + j])]
    deps["carbody_acc"] = [f"w_magnet[{k + 1}]" for k in np.flatnonzero(magnet_dofs[:, 0])]
    deps["carbody_pitch_acc"] = [f"w_magnet[{k + 1}]" for k in np.flatnonzero(magnet_dofs[:, 1])]
    deps["contact_magnet"] = [f"w_magnet[{k + 1}]" for k in range(N_MAG)]
    return deps
