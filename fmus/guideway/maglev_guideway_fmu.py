"""FMI 2.0 co-simulation wrapper of the guideway girders (built with pythonfmu).

A thin shell over ``maglev_guideway_model``: the modal equations, the surface and the
irregularity all live there. The guideway knows where the 16 loads and 8 sensors are from
its parameters (constant speed ``speed``, car-centre start ``x_car0`` and the offsets of
the points from the car centre), so none of its outputs depends directly on an input:
a master can exchange all values at once. Variables are documented in docs/interface.md.

The model module is imported from this file's own folder (``resources/`` inside the FMU),
under a module name that no other maglev FMU uses (pythonfmu issue 228); so is the support
module ``fmus/maglev_fmu_support.py`` (``support.MaglevSlave``), which fmus/build.py ships as
``maglev_guideway_fmu_support`` (the import below is rewritten in the staged copy).
"""

from __future__ import annotations

import math
import sys
from pathlib import Path
from typing import Any

import numpy as np
from pythonfmu import Boolean, Fmi2Causality, Integer, String

sys.path.insert(0, str(Path(__file__).resolve().parent))
import fmus.maglev_fmu_support as support  # noqa: E402 - in the FMU: maglev_guideway_fmu_support (fmus/build.py)

support.handle_rerun(globals(), locals())  # pythonfmu runs this file again at every instantiation

# the model module: inside an FMU imported from a stable copy, where numba finds the compiled
# kernels again wherever the FMU was unpacked (support.import_model)
model = support.import_model("maglev_guideway_model", Path(__file__).resolve().parent, data=("profiles",))

N_LOADS = 16  # magnets of the vehicle
# Without any parameter set the FMU is the paper's Fig. 7 guideway (with the model's other
# defaults: ratio 3000, 5 modes, KIMM02, 300 km/h), so a host that drops the parameters of an
# SSP still runs the paper's case: 30 spans of 25 m, the middle one monitored.
FIG7_N_SPANS = 30
FIG7_MONITOR_SPAN = 15
N_POINTS = 8  # gap sensors of the vehicle
DEFAULT_SPEED_M_S = 300.0 / 3.6
# Default geometry of the vehicle (docs/equations.md): bogie centres a_j plus magnet offsets e_k and
# sensor offsets s_s. The master sets these from the vehicle it couples; tests check that
# the defaults agree with maglev_vehicle_model.
_BOGIES = (-3.75, -1.25, 1.25, 3.75)
DEFAULT_MAGNET_REL_M = tuple(a + e for a in _BOGIES for e in (-0.9375, -0.3125, 0.3125, 0.9375))
DEFAULT_SENSOR_REL_M = tuple(a + s for a in _BOGIES for s in (-0.625, 0.625))
DEFAULT_X_CAR0_M = -3.0 - max(DEFAULT_MAGNET_REL_M)  # front magnet 3 m before the first span
NAMED_PROFILES = {**model.ROUGHNESS_SCALES, "NONE": 0.0}


class MaglevGuideway(support.MaglevSlave):
    """Line of simply supported girders with surface irregularity, loaded by 16 moving magnets."""

    description = "Simply supported guideway spans (modal superposition) with surface irregularity (docs/equations.md)"
    REQUIRED_MODULES = ("scipy.interpolate",)  # the irregularity's spline (model.Irregularity), made at initialisation
    RATE_REQUIRED = {"_force": ("force", "force_rate")}  # support.MaglevSlave.check_wiring

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        d = model.GuidewayParams()
        self._par: dict[str, Any] = {
            "span_length": d.span_length_m,
            "n_spans": FIG7_N_SPANS,
            "n_modes": d.n_modes,
            "mass_per_length": d.mass_per_length_kg_m,
            "first_frequency": d.first_frequency_hz,
            "deflection_ratio": 0,
            "damping_ratio": d.damping_ratio,
            "rigid": d.rigid,
            "monitor_span": FIG7_MONITOR_SPAN,
            "profile": "KIMM02",
            "profile_scale": 1.0,
            "fade_in_length": 10.0,
            "speed": DEFAULT_SPEED_M_S,
            "x_car0": DEFAULT_X_CAR0_M,
            "max_substep": 1e-3,
        }
        self._par.update({f"x_magnet_rel[{i + 1}]": x for i, x in enumerate(DEFAULT_MAGNET_REL_M)})
        self._par.update({f"x_sensor_rel[{i + 1}]": x for i, x in enumerate(DEFAULT_SENSOR_REL_M)})
        self._setup: GuidewaySetup | None = None
        self._force = np.zeros(N_LOADS)
        self._force_rate = np.zeros(N_LOADS)
        # the load signal of the last step (force at its start, rate): the lookahead continues it
        self._last_load: tuple[np.ndarray, np.ndarray] = (np.zeros(N_LOADS), np.zeros(N_LOADS))
        self._load_time = 0.0  # the start of the last step
        self._q = np.zeros((0, 0))
        self._qd = np.zeros((0, 0))
        self._register()
        self.load_start_values()

    # --- variable registration and the hooks of support.MaglevSlave ---------------------------
    def parameters_changed(self) -> None:
        self._setup, self._out = None, None  # derived data must be rebuilt

    def _input_array(self, key: str) -> np.ndarray:
        return getattr(self, key)

    def _register(self) -> None:
        P = self.add_parameter
        P("span_length", "m", "length L of one simply supported span")
        P("n_spans", "", "number of spans; span 1 starts at x = 0", Integer)
        P("n_modes", "", "number of bending modes per span", Integer)
        P("mass_per_length", "kg/m", "girder mass per length m (used when deflection_ratio = 0)")
        P("first_frequency", "Hz", "first bending frequency f1 (used when deflection_ratio = 0); EI = m (2 f1 L^2/pi)^2")
        P("deflection_ratio", "", "0, or a span/deflection ratio of Table 4 (500..4000) that sets m and f1", Integer)
        P("damping_ratio", "", "modal damping ratio xi of every mode")
        P("rigid", "", "true: no girder dynamics, the surface is the irregularity alone", Boolean)
        P("monitor_span", "", "span (1..n_spans) whose midspan deflection and moment are output", Integer)
        P("profile", "", "irregularity: KIMM01, KIMM02, KIMM03, none, or a CSV file (x_m, z_r_mm)", String)
        P("profile_scale", "", "amplitude factor on the irregularity (times the KIMM factor)")
        P("fade_in_length", "m", "half-cosine fade-in of the irregularity after x = 0")
        P("speed", "m/s", "constant vehicle speed V")
        P("x_car0", "m", "track position of the car centre at the start time")
        for i in range(N_LOADS):
            P(f"x_magnet_rel[{i + 1}]", "m", f"position of magnet {i + 1} ahead of the car centre")
        for i in range(N_POINTS):
            P(f"x_sensor_rel[{i + 1}]", "m", f"position of sensor {i + 1} ahead of the car centre")
        P("max_substep", "s", "longest RK4 sub-step inside one doStep")
        self.add_rate_outputs_parameter()

        self.add_input_array("force", N_LOADS, "N", "magnet force on the rail, down +, total incl. F_m0", key="_force")
        text = "time rate of force: force follows force + force_rate*(t - t_set) until set again (0: held)"
        self.add_input_array("force_rate", N_LOADS, "N/s", text, key="_force_rate", rate_of="_force")

        outputs = [
            ("w_magnet", N_LOADS, "m", "surface displacement (girder deflection + irregularity) under the magnet, down +"),
            ("wdot_magnet", N_LOADS, "m/s", "rate of w_magnet over the next step, seen by the moving magnet"),
            ("wdot_magnet_step2", N_LOADS, "m/s", "rate of w_magnet over the step after the next"),
            ("w_sensor", N_POINTS, "m", "surface displacement under the sensor, down +"),
            ("wdot_sensor", N_POINTS, "m/s", "rate of w_sensor over the next step, seen by the moving sensor"),
            ("wdot_sensor_step2", N_POINTS, "m/s", "rate of w_sensor over the step after the next"),
            ("x_magnet", N_LOADS, "m", "track position where the guideway applies magnet load"),
            ("x_sensor", N_POINTS, "m", "track position where the guideway reports the sensor surface"),
        ]
        for key, n, unit, text in outputs:
            self.add_output_array(key, n, unit, text)
        self.add_output("deflection_mid", "deflection_mid", None, "m", "girder deflection at midspan of monitor_span, down +")
        self.add_output("moment_mid", "moment_mid", None, "N.m", "bending moment at midspan of monitor_span (sagging +)")

    # --- model evaluation ---------------------------------------------------------------
    def setup(self) -> GuidewaySetup:
        """Parameters, irregularity and geometry (raises ValueError if impossible)."""
        if self._setup is None:
            self._setup = build_setup(self._par, self._profile_dir())
            if self._q.shape != self._setup.params.state_shape:
                self._q = np.zeros(self._setup.params.state_shape)
                self._qd = np.zeros(self._setup.params.state_shape)
        return self._setup

    def _profile_dir(self) -> Path:
        # Read the shipped profile from this instance's resources: a module imported by an
        # earlier instance may point at an extraction folder that no longer exists.
        if self.resources and (Path(self.resources) / "profiles" / model.KIMM02_FILE).is_file():
            return Path(self.resources) / "profiles"
        return model.PROFILE_DIR

    def _outputs(self) -> dict[str, np.ndarray]:
        if self._out is None:
            s, t, h = self.setup(), self._t, self._step_hint
            out = guideway_outputs(self._q, self._qd, s.car_position(t - self._t0), s, s.cache.output(t, self._t0))
            # wdot_*, wdot_*_step2: the secants of the surface over the next two steps, the
            # girders integrated on with the load path of the last step (so they depend on no
            # input): a point that crosses a support within a step sees the slope change there
            force, rate = self._last_load
            q, qd, w = self._q, self._qd, {key: out[f"w_{key}"] for key in ("magnet", "sensor")}
            for key in w:  # rate_outputs = "derivative": the rate now, also as the preview
                out[f"wdot_{key}_step2"] = out[f"wdot_{key}"]
            for k, suffix in ((0, ""), (1, "_step2")) if self.secant_rates() else ():
                start = t + k * h
                q, qd = self._advance(q, qd, start, h, force + rate * (start - self._load_time), rate)
                ahead = guideway_outputs(q, qd, s.car_position(start + h - self._t0), s, s.cache.output(start + h, self._t0))
                for key in w:
                    out[f"wdot_{key}{suffix}"] = (ahead[f"w_{key}"] - w[key]) / h
                    w[key] = ahead[f"w_{key}"]
            self._out = out
        return self._out

    def _advance(
        self, q: np.ndarray, qd: np.ndarray, t: float, h: float, force: np.ndarray, force_rate: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """The modal state ``(q, qd)`` after a step of ``h`` [s] from ``t`` with loads ``force + force_rate * tau``."""
        s = self.setup()
        n = support.substeps(h, s.max_substep_s)
        x0 = s.car_position(t - self._t0) + s.magnet_rel_m
        geometry = s.cache.step(t, h, n, self._t0)
        return model.advance(q, qd, x0, s.speed_m_s, force, force_rate, h, s.params, n, geometry)

    def _parameter_problems(self) -> list[str]:
        try:
            self.setup()
        except (ValueError, OSError) as exc:
            return str(exc).split("; ")
        return []

    # --- FMI functions ----------------------------------------------------------------------
    def do_step(self, current_time: float, step_size: float) -> bool:
        self.check_wiring(current_time, step_size)
        force = self.effective_input("_force")
        q, qd = self._advance(self._q, self._qd, current_time, step_size, force, self._force_rate)
        if not (np.all(np.isfinite(q)) and np.all(np.isfinite(qd))):
            self.log_error(f"t = {current_time + step_size:.6f} s: girder state became non-finite; step rejected")
            return False
        self._q, self._qd, self._t, self._out = q, qd, current_time + step_size, None
        # copies: the input arrays are set in place, and the lookahead must not see new inputs
        self._last_load, self._load_time, self._step_hint = (force.copy(), self._force_rate.copy()), current_time, step_size
        return True

    # --- FMU state (rollback and serialisation: support.MaglevSlave) ----------------------------
    def _state_arrays(self) -> dict[str, np.ndarray]:
        last_force, last_rate = self._last_load
        return {
            "q": self._q,
            "qd": self._qd,
            "force": self._force,
            "force_rate": self._force_rate,
            "last_force": last_force,
            "last_force_rate": last_rate,
            "load_time": np.array([self._load_time]),
        }

    def _restore_arrays(self, arrays: dict[str, np.ndarray]) -> None:
        # The setup (and its geometry cache, which is keyed by time and start time, so it stays
        # valid) is kept unless the snapshot brought other parameters (parameters_changed
        # dropped it then) or another state shape (rebuilt, and the shape checked, on first use).
        self._out = None
        if self._setup is not None and np.shape(arrays["q"]) != self._setup.params.state_shape:
            self._setup = None
        self._q, self._qd = arrays["q"], arrays["qd"]
        self._force, self._force_rate = arrays["force"], arrays["force_rate"]
        self._last_load, self._load_time = (arrays["last_force"], arrays["last_force_rate"]), float(arrays["load_time"][0])

    # --- interface metadata used by fmus/build.py -------------------------------------------
    def output_dependencies(self) -> dict[str, list[str]]:
        """No output depends directly on an input: the surface is a function of the girder
        state (its rate needs qd, not qdd), and the load positions are parameters."""
        return {v.name: [] for v in self.vars.values() if v.causality == Fmi2Causality.output}


class GuidewaySetup:
    """Everything derived from the parameters once per initialisation."""

    def __init__(self, par: dict[str, Any], params: model.GuidewayParams, irregularity: model.Irregularity) -> None:
        self.params = params
        self.irregularity = irregularity
        self.speed_m_s = float(par["speed"])
        self.x_car0_m = float(par["x_car0"])
        self.max_substep_s = float(par["max_substep"])
        self.magnet_rel_m = np.array([par[f"x_magnet_rel[{i + 1}]"] for i in range(N_LOADS)], dtype=float)
        self.sensor_rel_m = np.array([par[f"x_sensor_rel[{i + 1}]"] for i in range(N_POINTS)], dtype=float)
        self.ahead_m = self.speed_m_s * model.SUPPORT_AHEAD_S  # output points this close before a support are beyond it
        self.cache = GeometryCache(self)

    def car_position(self, elapsed_s: float) -> float:
        """Car-centre track position [m] after ``elapsed_s`` from the start time."""
        return self.x_car0_m + self.speed_m_s * elapsed_s


GEOMETRY_BLOCK = 500  # steps whose time-only geometry the FMU computes at once
TIME_TOL_S = 1e-12  # a time this close to a block time is that time (they differ in rounding only)


class GeometryCache:
    """The time-only geometry of upcoming steps and outputs, computed for a block at once.

    The points move at constant speed, so from a ``doStep(t, h)`` that is not in the block
    the cache predicts the next ``GEOMETRY_BLOCK`` steps (the master's times ``k h`` when ``t``
    is such a multiple, else the running sum ``t + h + h ...``) and computes, vectorised, the
    :class:`model.StepGeometryBlock` of those steps and the :func:`model.point_geometry` of
    the 24 points at their end times (where the outputs are read). Entries are looked up by
    step size, sub-step count, start time and time, the time exact or within TIME_TOL of a
    block time (``t + h`` and ``(k + 1) h`` differ in the last bit, and the lookahead of the
    rate outputs steps on from the FMU's own time), and are the numbers the uncached path
    computes for that time (to rounding: tests compare both), so a miss only costs time:
    the step is computed by itself. Derived data, not state: it is not part of an FMU state, and
    what it holds does not depend on which steps ran before. A block whose prediction failed
    (another step size, a restart elsewhere) makes the next one smaller (down to one step);
    one that was used to its end makes the next one larger again.
    """

    def __init__(self, setup: GuidewaySetup) -> None:
        self.setup = setup
        self.enabled = True
        self.size = GEOMETRY_BLOCK
        self._key: tuple[float, int, float] | None = None  # (step size, sub-steps, start time)
        self._steps: dict[float, int] = {}
        self._outputs: dict[float, int] = {}
        self._times = self._ends = np.zeros(0)  # the block's step times and output (end) times
        self._next: float | None = None  # the time right after the block
        self._step_block: model.StepGeometryBlock | None = None
        self._out_block: model.PointGeometry | None = None

    def clear(self) -> None:
        self._key, self._steps, self._outputs, self._next = None, {}, {}, None
        self._times = self._ends = np.zeros(0)

    def step(self, t: float, h: float, n: int, t0: float) -> model.StepGeometry | None:
        """The geometry of ``advance`` for the step from ``t`` (None: compute it directly)."""
        s = self.setup
        if not (self.enabled and s.params.modes_active):
            return None
        k = self._find(self._steps, t, self._times) if self._key == (h, n, t0) else None
        if k is None:
            if self._key is not None:  # the first block is a full one
                continued = self._key == (h, n, t0) and self._next is not None and abs(t - self._next) <= TIME_TOL_S
                self.size = min(GEOMETRY_BLOCK, 2 * self.size) if continued else 1
            self._build(t, h, n, t0)
            k = 0
        return self._step_block[k]  # type: ignore[index]

    def output(self, t: float, t0: float) -> model.PointGeometry | None:
        """The geometry of the outputs at time ``t`` (None: compute it directly)."""
        k = self._find(self._outputs, t, self._ends) if self._key is not None and self._key[2] == t0 else None
        if k is None or self._out_block is None:
            return None
        g = self._out_block
        return model.PointGeometry(int(g.lo[k]), g.phi[k], g.dphi[k], g.zr[k], g.dzr[k])  # type: ignore[index]

    def _find(self, table: dict[float, int], t: float, times: np.ndarray) -> int | None:
        """The block index of time ``t`` in ``table``: exact, or the block time within TIME_TOL."""
        k = table.get(t)
        if k is None and len(times) and self._key is not None:
            i = round((t - float(times[0])) / self._key[0])
            if 0 <= i < len(times) and abs(float(times[i]) - t) <= TIME_TOL_S:
                k = table.get(float(times[i]))
        return k

    def _build(self, t: float, h: float, n: int, t0: float) -> None:
        s, p = self.setup, self.setup.params
        k0 = round(t / h)
        if k0 * h == t:  # the master's times are multiples of the step (the usual case)
            times = np.arange(k0, k0 + self.size + 1) * h
        else:
            times = np.cumsum(np.r_[t, np.full(self.size, h)])
        self._next, times = float(times[-1]), times[:-1]  # the step after the block, if it continues
        ends = times + h  # where the FMU's outputs are read after each step
        x_car = s.x_car0_m + s.speed_m_s * (times - t0)  # car_position, vectorised
        self._step_block = model.StepGeometryBlock(x_car[:, None] + s.magnet_rel_m, s.speed_m_s, h, p, n)
        x = (s.x_car0_m + s.speed_m_s * (ends - t0))[:, None] + np.concatenate((s.magnet_rel_m, s.sensor_rel_m))
        ext = x.max(axis=-1) - x.min(axis=-1)
        width = model.window_width(float(ext[0]), p)
        widths = np.minimum(p.n_spans, np.floor(ext / p.span_length_m) + 2)
        self._out_block = model.point_geometry(x, width, width, p, s.irregularity, ahead_m=s.ahead_m)
        self._key = (h, n, t0)
        self._steps = {float(v): k for k, v in enumerate(times)}
        self._outputs = {float(v): k for k, v in enumerate(ends) if widths[k] == width}
        self._times, self._ends = times, ends


def build_params(par: dict[str, Any]) -> model.GuidewayParams:
    """GuidewayParams from the FMI parameters (raises ValueError naming the problem)."""
    common = dict(
        span_length_m=float(par["span_length"]),
        n_spans=int(par["n_spans"]),
        n_modes=int(par["n_modes"]),
        damping_ratio=float(par["damping_ratio"]),
        rigid=bool(par["rigid"]),
        monitor_span=int(par["monitor_span"]) - 1,  # FMI numbering is 1-based
    )
    ratio = int(par["deflection_ratio"])
    if ratio:
        return model.GuidewayParams.from_deflection_ratio(ratio, **common)
    return model.GuidewayParams(
        mass_per_length_kg_m=float(par["mass_per_length"]), first_frequency_hz=float(par["first_frequency"]), **common
    )


def build_irregularity(par: dict[str, Any], profile_dir: Path) -> model.Irregularity:
    """The irregularity named by ``profile`` (KIMM01/02/03/none) or read from a CSV file."""
    name = str(par["profile"]).strip()
    scale = float(par["profile_scale"])
    fade = float(par["fade_in_length"])
    if not (math.isfinite(scale) and scale >= 0):
        raise ValueError(f"profile_scale = {scale!r} must be a finite number >= 0")
    if not (math.isfinite(fade) and fade >= 0):
        raise ValueError(f"fade_in_length = {fade!r} must be a finite number >= 0 m")
    if name.upper() == "NONE":
        return model.Irregularity.none()
    if name.upper() in NAMED_PROFILES:
        x, z = model.read_profile_csv(profile_dir / model.KIMM02_FILE)
        return model.Irregularity(x, z, scale=NAMED_PROFILES[name.upper()] * scale, fade_in_m=fade)
    if not name.lower().endswith(".csv"):
        raise ValueError(f"profile = {name!r} must be one of {sorted(NAMED_PROFILES)} or a .csv file")
    x, z = model.read_profile_csv(name)
    return model.Irregularity(x, z, scale=scale, fade_in_m=fade)


def build_setup(par: dict[str, Any], profile_dir: Path) -> GuidewaySetup:
    """Check every parameter and derive the setup (raises ValueError listing all problems)."""
    problems = []
    params = irregularity = None
    try:
        params = build_params(par)
    except ValueError as exc:
        problems.append(str(exc))
    try:
        irregularity = build_irregularity(par, profile_dir)
    except ValueError as exc:
        problems.append(str(exc))
    for key, lower in (("speed", 0.0), ("max_substep", None)):
        value = float(par[key])
        if not (math.isfinite(value) and (value > 0 if lower is None else value >= lower)):
            problems.append(f"{key} = {value!r} must be a finite number {'> 0' if lower is None else '>= 0'}")
    rel = [float(par[k]) for k in par if k.startswith(("x_magnet_rel", "x_sensor_rel"))] + [float(par["x_car0"])]
    if not all(math.isfinite(v) for v in rel):
        problems.append("x_car0, x_magnet_rel and x_sensor_rel must be finite")
    if problems:
        raise ValueError("; ".join(problems))
    return GuidewaySetup(par, params, irregularity)  # type: ignore[arg-type]


def guideway_outputs(
    q: np.ndarray, qd: np.ndarray, x_car_m: float, s: GuidewaySetup, geometry: model.PointGeometry | None = None
) -> dict[str, np.ndarray]:
    """Every FMU output from the modal state at car-centre position ``x_car_m`` [m].

    ``geometry``: the points' :func:`model.point_geometry` there, if it was computed
    beforehand (``GeometryCache``)."""
    x = x_car_m + np.concatenate((s.magnet_rel_m, s.sensor_rel_m))
    p = s.params
    if p.modes_active:  # model.surface on the spans under the points (the same numbers: tests)
        if geometry is None:
            width = model.window_width(float(x.max()) - float(x.min()), p)
            geometry = model.point_geometry(x, width, width, p, s.irregularity, ahead_m=s.ahead_m)
        lo, phi, dphi, zr, dzr = geometry
        width = phi.shape[-1] // p.modes_active
        shapes = model.ActiveShapes(phi, dphi)
        surf = model.active_surface(shapes, q[lo : lo + width].ravel(), qd[lo : lo + width].ravel(), s.speed_m_s, zr, dzr)
    else:
        surf = model.surface(model.modal_points(x, p), x, q, qd, s.speed_m_s, s.irregularity)
    deflection, moment = model.midspan_values(q[p.monitor_span], p)  # = midspan_deflection, midspan_moment
    return {
        "w_magnet": surf.w[:N_LOADS],
        "wdot_magnet": surf.wdot[:N_LOADS],
        "w_sensor": surf.w[N_LOADS:],
        "wdot_sensor": surf.wdot[N_LOADS:],
        "x_magnet": x[:N_LOADS],
        "x_sensor": x[N_LOADS:],
        "deflection_mid": np.float64(deflection),
        "moment_mid": np.float64(moment),
    }
