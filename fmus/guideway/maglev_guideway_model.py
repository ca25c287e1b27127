"""Equations of the guideway: a line of simply supported spans and its surface irregularity.

Single source of truth for the guideway, used by its FMU and the monolithic reference.
Needs numpy and scipy only, so it can be shipped inside the FMU's resources.

Conventions (``MODEL.md``): track coordinate ``x`` [m], first span starts at ``x = 0``,
rigid approach before it and rigid ground after the last span; deflections positive
**downward**. Each span has ``n_modes`` mass-normalised modes
``phi_n(x) = sqrt(2/(m L)) sin(n pi x_local / L)`` and modal equations
``qdd + 2 xi omega qd + omega^2 q = sum_k phi_n(x_k) F_k`` (F_k downward on the rail).
Modal coordinates are kept as arrays of shape ``(n_spans, n_modes)``.
"""

from __future__ import annotations

import csv
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import NamedTuple

import numpy as np

# Table 4 of the paper: deflection ratio -> (mass per length [t/m], first frequency [Hz]).
DEFLECTION_RATIO_TABLE: dict[int, tuple[float, float]] = {
    500: (2.25, 2.56),
    1000: (2.59, 3.38),
    1500: (2.84, 3.95),
    2000: (3.04, 4.41),
    2500: (3.21, 4.80),
    3000: (3.36, 5.13),
    3500: (3.50, 5.61),
    4000: (3.62, 5.90),
}

# The shipped synthetic stand-in for the KIMM profile (KIMM02 = scale 1, "normal").
PROFILE_DIR = Path(__file__).resolve().parent / "profiles"
KIMM02_FILE = "kimm02_synthetic.csv"
ROUGHNESS_SCALES = {"KIMM01": 0.5, "KIMM02": 1.0, "KIMM03": 1.5}


@dataclass(frozen=True)
class GuidewayParams:
    """Girder line parameters. SI units."""

    span_length_m: float = 25.0
    n_spans: int = 1
    n_modes: int = 5
    mass_per_length_kg_m: float = 3360.0
    first_frequency_hz: float = 5.13
    damping_ratio: float = 0.02
    rigid: bool = False  # a rigid guideway has no modes: the surface is the irregularity
    monitor_span: int = 0  # 0-based index of the span whose midspan is monitored

    def __post_init__(self) -> None:
        problems = check_params(self)
        if problems:
            raise ValueError("; ".join(problems))

    @classmethod
    def from_deflection_ratio(cls, ratio: int, **kwargs: object) -> GuidewayParams:
        """Girder of Table 4 for a span/deflection ratio in 500..4000 (steps of 500)."""
        if ratio not in DEFLECTION_RATIO_TABLE:
            raise ValueError(f"deflection ratio {ratio!r} is not in Table 4: use one of {sorted(DEFLECTION_RATIO_TABLE)}")
        m_t, f1 = DEFLECTION_RATIO_TABLE[ratio]
        return cls(mass_per_length_kg_m=m_t * 1000.0, first_frequency_hz=f1, **kwargs)  # type: ignore[arg-type]

    @property
    def bending_stiffness_nm2(self) -> float:
        """EI = m (2 f1 L^2 / pi)^2, which reproduces f1 exactly [N m^2]."""
        return self.mass_per_length_kg_m * (2.0 * self.first_frequency_hz * self.span_length_m**2 / np.pi) ** 2

    @property
    def length_m(self) -> float:
        return self.span_length_m * self.n_spans

    @property
    def modes_active(self) -> int:
        return 0 if self.rigid else self.n_modes

    @cached_property
    def wavenumbers(self) -> np.ndarray:
        """n pi / L for n = 1..n_modes [1/m]."""
        return np.arange(1, self.modes_active + 1) * np.pi / self.span_length_m

    @cached_property
    def omega(self) -> np.ndarray:
        """Natural circular frequencies omega_n = (n pi/L)^2 sqrt(EI/m) [rad/s]."""
        return self.wavenumbers**2 * np.sqrt(self.bending_stiffness_nm2 / self.mass_per_length_kg_m)

    @property
    def shape_amplitude(self) -> float:
        """sqrt(2/(m L)) of the mass-normalised modes [1/sqrt(kg)]."""
        return float(np.sqrt(2.0 / (self.mass_per_length_kg_m * self.span_length_m)))

    @property
    def state_shape(self) -> tuple[int, int]:
        return (self.n_spans, self.modes_active)


def check_params(p: GuidewayParams) -> list[str]:
    problems = []
    for name in ("span_length_m", "mass_per_length_kg_m", "first_frequency_hz"):
        value = getattr(p, name)
        if not (np.isfinite(value) and value > 0):
            problems.append(f"{name} = {value!r} must be a finite number > 0")
    if not (np.isfinite(p.damping_ratio) and 0 <= p.damping_ratio < 1):
        problems.append(f"damping_ratio = {p.damping_ratio!r} must be in [0, 1)")
    if int(p.n_spans) != p.n_spans or p.n_spans < 1:
        problems.append(f"n_spans = {p.n_spans!r} must be a whole number >= 1")
    if int(p.n_modes) != p.n_modes or p.n_modes < 1:
        problems.append(f"n_modes = {p.n_modes!r} must be a whole number >= 1")
    if not (0 <= p.monitor_span < max(p.n_spans, 1)):
        problems.append(f"monitor_span = {p.monitor_span!r} must be a span index in [0, {p.n_spans - 1}]")
    return problems


# --- modal kinematics ---------------------------------------------------------------------
class ModalPoints(NamedTuple):
    """Where a set of points are on the girder line, and the mode shapes there."""

    span: np.ndarray  # (P,) span index of each point; points off the girders get 0 ...
    on_girder: np.ndarray  # (P,) ... and False here, with zero shapes
    phi: np.ndarray  # (P, N) mode shape values [1/sqrt(kg)]
    dphi: np.ndarray  # (P, N) their slopes d phi / dx [1/(m sqrt(kg))]


def modal_points(x: np.ndarray, p: GuidewayParams) -> ModalPoints:
    """Span index and mode shapes (with slopes) at track positions ``x`` [m]."""
    x = np.asarray(x, dtype=float)
    span_f = np.floor(x / p.span_length_m)
    on = (span_f >= 0) & (span_f < p.n_spans)
    span = np.where(on, span_f, 0).astype(int)
    local = x - span_f * p.span_length_m
    arg = local[:, None] * p.wavenumbers[None, :]
    amp = p.shape_amplitude * on[:, None]
    phi = amp * np.sin(arg)
    dphi = amp * p.wavenumbers[None, :] * np.cos(arg)
    return ModalPoints(span, on, phi, dphi)


def modal_force(points: ModalPoints, force: np.ndarray, p: GuidewayParams) -> np.ndarray:
    """Generalised modal forces (n_spans, n_modes) of point loads ``force`` [N, down +]."""
    out = np.zeros(p.state_shape)
    np.add.at(out, points.span, points.phi * force[:, None])
    return out


def girder_deflection(points: ModalPoints, q: np.ndarray) -> np.ndarray:
    """Girder deflection at the points [m, down +] from modal coordinates q (n_spans, N)."""
    return np.einsum("pn,pn->p", points.phi, q[points.span])


def girder_rate(points: ModalPoints, q: np.ndarray, qd: np.ndarray, speed_m_s: float) -> np.ndarray:
    """Rate of girder deflection seen by points moving at ``speed_m_s`` [m/s].

    d/dt v_g(x(t), t) = sum phi_n qd_n + V sum phi_n' q_n.
    """
    qs, qds = q[points.span], qd[points.span]
    return np.einsum("pn,pn->p", points.phi, qds) + speed_m_s * np.einsum("pn,pn->p", points.dphi, qs)


def modal_acceleration(q: np.ndarray, qd: np.ndarray, modal_load: np.ndarray, p: GuidewayParams) -> np.ndarray:
    """qdd = Q - 2 xi omega qd - omega^2 q for every span and mode."""
    w = p.omega
    return modal_load - 2.0 * p.damping_ratio * w * qd - w * w * q


def midspan_deflection(q: np.ndarray, p: GuidewayParams, span: int | None = None) -> float:
    """Deflection at the centre of a span [m, down +] (default: the monitored span)."""
    s = p.monitor_span if span is None else span
    return float(np.sin(p.wavenumbers * p.span_length_m / 2) @ q[s] * p.shape_amplitude) if p.modes_active else 0.0


def midspan_moment(q: np.ndarray, p: GuidewayParams, span: int | None = None) -> float:
    """Bending moment at the centre of a span, M = EI sum (n pi/L)^2 phi_n q_n [N m]."""
    s = p.monitor_span if span is None else span
    if not p.modes_active:
        return 0.0
    phi_mid = p.shape_amplitude * np.sin(p.wavenumbers * p.span_length_m / 2)
    return float(p.bending_stiffness_nm2 * (p.wavenumbers**2 * phi_mid) @ q[s])


def static_midspan_response(
    load_offsets_m: np.ndarray, load_n: float, p: GuidewayParams, n_positions: int = 2001
) -> tuple[float, float]:
    """Largest quasi-static midspan deflection [m] and moment [N m] of a span crossed by
    equal loads ``load_n`` at ``load_offsets_m`` from a moving reference point.

    Same modal truncation as the dynamic model: q_n = sum_k phi_n(x_k) F / omega_n^2.
    This is the static reference of the DAF (MODEL.md).
    """
    single = GuidewayParams(
        span_length_m=p.span_length_m,
        n_spans=1,
        n_modes=p.n_modes,
        mass_per_length_kg_m=p.mass_per_length_kg_m,
        first_frequency_hz=p.first_frequency_hz,
        damping_ratio=p.damping_ratio,
    )
    offsets = np.asarray(load_offsets_m)
    ref = np.linspace(-offsets.max(), single.span_length_m - offsets.min(), n_positions)
    x = (ref[:, None] + offsets[None, :]).ravel()
    pts = modal_points(x, single)
    phi = (pts.phi * load_n).reshape(n_positions, len(offsets), -1).sum(axis=1)  # (positions, N)
    q = phi / single.omega**2
    phi_mid = single.shape_amplitude * np.sin(single.wavenumbers * single.span_length_m / 2)
    deflection = q @ phi_mid
    moment = single.bending_stiffness_nm2 * q @ (single.wavenumbers**2 * phi_mid)
    return float(deflection.max()), float(moment.max())


# --- surface irregularity -------------------------------------------------------------------
def read_profile_csv(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Read a profile CSV with a header ``x_m`` and ``z_r_mm`` (or ``z_r_m``).

    Returns ``(x [m], z_r [m])``. ``z_r`` is positive where the rail's underside
    protrudes down towards the magnet. Raises ValueError with the file and the problem.
    """
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"profile file {str(path)!r} does not exist")
    with path.open(newline="") as fh:
        rows = [r for r in csv.reader(fh) if r and not r[0].lstrip().startswith("#")]
    if not rows:
        raise ValueError(f"profile file {str(path)!r} is empty")
    header = [h.strip() for h in rows[0]]
    if "x_m" not in header or not ({"z_r_mm", "z_r_m"} & set(header)):
        raise ValueError(f"profile file {str(path)!r}: header {header} must have columns 'x_m' and 'z_r_mm' (or 'z_r_m')")
    ix = header.index("x_m")
    iz, scale = (header.index("z_r_mm"), 1e-3) if "z_r_mm" in header else (header.index("z_r_m"), 1.0)
    try:
        data = np.array([[float(r[ix]), float(r[iz])] for r in rows[1:]])
    except (ValueError, IndexError) as exc:
        raise ValueError(f"profile file {str(path)!r}: not a number table ({exc})") from None
    if len(data) < 4:
        raise ValueError(f"profile file {str(path)!r} needs at least 4 samples, has {len(data)}")
    x, z = data[:, 0], data[:, 1] * scale
    if not (np.all(np.isfinite(x)) and np.all(np.isfinite(z))):
        raise ValueError(f"profile file {str(path)!r} has non-finite values")
    if np.any(np.diff(x) <= 0):
        raise ValueError(f"profile file {str(path)!r}: x_m must increase strictly")
    return x, z


class Irregularity:
    """Surface irregularity z_r(x) [m] and its slope, smooth (C2 cubic spline).

    Zero before ``start_m`` (the rigid approach) and faded in with a half-cosine over
    ``fade_in_m`` so the vehicle does not start with a gap error it never had (MODEL.md).
    Beyond the last sample it is zero, but the scenario refuses runs that go there.
    """

    def __init__(
        self, x_m: np.ndarray, z_m: np.ndarray, scale: float = 1.0, fade_in_m: float = 10.0, start_m: float = 0.0
    ) -> None:
        from scipy.interpolate import CubicSpline

        self.x_m = np.asarray(x_m, dtype=float)
        self.z_m = np.asarray(z_m, dtype=float) * scale
        self.scale = scale
        self.fade_in_m = fade_in_m
        self.start_m = start_m
        self._spline = CubicSpline(self.x_m, self.z_m, bc_type="natural")
        self._slope = self._spline.derivative()

    @classmethod
    def none(cls) -> Irregularity:
        return cls(np.array([0.0, 1.0, 2.0, 3.0]), np.zeros(4), scale=0.0)

    @property
    def end_m(self) -> float:
        return float(self.x_m[-1])

    def __call__(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(z_r [m], dz_r/dx [-])`` at positions ``x`` [m]."""
        x = np.asarray(x, dtype=float)
        inside = (x >= max(self.start_m, self.x_m[0])) & (x <= self.x_m[-1])
        xc = np.clip(x, self.x_m[0], self.x_m[-1])
        z, dz = self._spline(xc), self._slope(xc)
        if self.fade_in_m > 0:
            s = np.clip((x - self.start_m) / self.fade_in_m, 0.0, 1.0)
            fade = 0.5 * (1.0 - np.cos(np.pi * s))
            dfade = np.where((s > 0) & (s < 1), 0.5 * np.pi / self.fade_in_m * np.sin(np.pi * s), 0.0)
            z, dz = z * fade, dz * fade + z * dfade
        return np.where(inside, z, 0.0), np.where(inside, dz, 0.0)


def standard_profile(name: str) -> tuple[np.ndarray, np.ndarray, float]:
    """``(x [m], z_r [m], scale)`` of a named profile KIMM01/02/03 (synthetic stand-in)."""
    key = name.upper()
    if key not in ROUGHNESS_SCALES:
        raise ValueError(f"profile {name!r} is not one of {sorted(ROUGHNESS_SCALES)}")
    x, z = read_profile_csv(PROFILE_DIR / KIMM02_FILE)
    return x, z, ROUGHNESS_SCALES[key]


# --- the guideway as a self-contained unit (used by its FMU and the monolithic engine) -----
class Surface(NamedTuple):
    """Guideway surface seen by a set of moving points."""

    w: np.ndarray  # girder deflection + irregularity [m, down +]
    wdot: np.ndarray  # its total time rate for points moving at V [m/s]
    deflection: np.ndarray  # girder deflection alone [m]


def surface(
    points: ModalPoints, x: np.ndarray, q: np.ndarray, qd: np.ndarray, speed_m_s: float, irregularity: Irregularity
) -> Surface:
    """Surface displacement and rate at moving points ``x`` [m] (``points`` = modal_points(x))."""
    zr, dzr = irregularity(x)
    if q.shape[1] == 0:
        zero = np.zeros_like(zr)
        return Surface(zr, speed_m_s * dzr, zero)
    vg = girder_deflection(points, q)
    vgd = girder_rate(points, q, qd, speed_m_s)
    return Surface(vg + zr, vgd + speed_m_s * dzr, vg)


def advance(
    q: np.ndarray,
    qd: np.ndarray,
    x0: np.ndarray,
    speed_m_s: float,
    force: np.ndarray,
    force_rate: np.ndarray,
    dt: float,
    p: GuidewayParams,
    n_substeps: int = 1,
) -> tuple[np.ndarray, np.ndarray]:
    """Integrate the modal equations over ``dt`` [s] with RK4 sub-steps.

    Loads ``force + force_rate*tau`` [N] move with the points, which start at ``x0`` [m]
    and travel at ``speed_m_s``. Returns new ``(q, qd)``.
    """
    if not p.modes_active:
        return q.copy(), qd.copy()
    h = dt / n_substeps

    def rhs(qq: np.ndarray, vv: np.ndarray, tau: float) -> tuple[np.ndarray, np.ndarray]:
        pts = modal_points(x0 + speed_m_s * tau, p)
        load = modal_force(pts, force + force_rate * tau, p)
        return vv, modal_acceleration(qq, vv, load, p)

    q, qd = q.copy(), qd.copy()
    for n in range(n_substeps):
        tau = n * h
        a1, b1 = rhs(q, qd, tau)
        a2, b2 = rhs(q + 0.5 * h * a1, qd + 0.5 * h * b1, tau + 0.5 * h)
        a3, b3 = rhs(q + 0.5 * h * a2, qd + 0.5 * h * b2, tau + 0.5 * h)
        a4, b4 = rhs(q + h * a3, qd + h * b3, tau + h)
        q = q + (h / 6.0) * (a1 + 2 * a2 + 2 * a3 + a4)
        qd = qd + (h / 6.0) * (b1 + 2 * b2 + 2 * b3 + b4)
    return q, qd
