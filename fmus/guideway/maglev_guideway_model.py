"""Equations of the guideway: a line of simply supported spans and its surface irregularity.

Single source of truth for the guideway, used by its FMU and the monolithic reference.
Needs numpy and scipy only, so it can be shipped inside the FMU's resources.

Conventions (docs/equations.md): track coordinate ``x`` [m], first span starts at ``x = 0``,
rigid approach before it and rigid ground after the last span; deflections positive
**downward**. Each span has ``n_modes`` mass-normalised modes
``phi_n(x) = sqrt(2/(m L)) sin(n pi x_local / L)`` and modal equations
``qdd + 2 xi omega qd + omega^2 q = sum_k phi_n(x_k) F_k`` (F_k downward on the rail).
Modal coordinates are kept as arrays of shape ``(n_spans, n_modes)``.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Callable
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import NamedTuple

import numpy as np

from fmus.maglev_fmu_support import jit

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

    @cached_property
    def modal_damping(self) -> np.ndarray:
        """2 xi omega_n [1/s] of the modal equations."""
        return 2.0 * self.damping_ratio * self.omega

    @cached_property
    def modal_stiffness(self) -> np.ndarray:
        """omega_n^2 [1/s^2] of the modal equations."""
        return self.omega * self.omega

    def active_constants(self, n_spans: int) -> tuple[np.ndarray, np.ndarray]:
        """:attr:`modal_damping` and :attr:`modal_stiffness` repeated for ``n_spans`` spans
        (the active modes of :func:`advance_kernel` and the monolithic kernel), made once."""
        cache = self.__dict__.setdefault("_active_constants", {})  # frozen: no attribute to set
        if n_spans not in cache:
            cache[n_spans] = (np.tile(self.modal_damping, n_spans), np.tile(self.modal_stiffness, n_spans))
        return cache[n_spans]

    @cached_property
    def midspan_sine(self) -> np.ndarray:
        """sin(n pi / 2) of the modes: phi_n(L/2) / sqrt(2/(m L))."""
        return np.sin(self.wavenumbers * self.span_length_m / 2)

    @cached_property
    def midspan_curvature_shape(self) -> np.ndarray:
        """(n pi/L)^2 phi_n(L/2): the moment at midspan is EI times its product with q."""
        return self.wavenumbers**2 * (self.shape_amplitude * self.midspan_sine)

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
SUPPORT_AHEAD_S = 2e-9  # [s] at a communication point, a point this close before a support is beyond it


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
    return modal_rates(q, qd, modal_load, p.modal_damping, p.modal_stiffness)


@jit
def modal_rates(q: np.ndarray, qd: np.ndarray, modal_load: np.ndarray, damping: np.ndarray, stiffness: np.ndarray) -> np.ndarray:
    """:func:`modal_acceleration` with ``2 xi omega`` and ``omega^2`` per mode [1/s, 1/s^2] given."""
    return modal_load - damping * qd - stiffness * q


# --- fast path: only the spans under the vehicle ------------------------------------------
# The vehicle covers ~10 m, so at most a few spans carry load at any time. Spans ahead of it
# are at rest (exactly zero) until it reaches them, and a span it has left is a free damped
# oscillator that never acts on the vehicle again. The functions below therefore work on an
# "active" set of spans: a window of consecutive spans that covers every point during a step,
# plus the monitored span (its free vibration after the vehicle has left is an output).
# Every other span is left as it is (ahead: zero, which is exact; behind: held; use
# free_vibration() for its exact state if it is ever needed). The mode shapes of the points
# are packed into dense matrices over the active modes, so that deflections, rates and modal
# loads are single matrix products (same sums as modal_points/girder_*/modal_force, in another
# order: tests check them against those to ~1e-15).
def window_width(extent_m: float, p: GuidewayParams) -> int:
    """Spans a window needs to cover points spread over ``extent_m`` [m] (clipped to n_spans)."""
    return int(min(p.n_spans, np.floor(extent_m / p.span_length_m) + 2))


def window_start(x_min: float | np.ndarray, width: int, p: GuidewayParams) -> int | np.ndarray:
    """First span of the window of ``width`` spans that contains every point in
    ``[x_min, x_min + extent]`` (``width`` from :func:`window_width` for that extent)."""
    if np.ndim(x_min) == 0:
        return int(min(max(math.floor(x_min / p.span_length_m), 0), p.n_spans - width))
    first = np.floor(np.asarray(x_min) / p.span_length_m)
    return np.clip(first, 0, p.n_spans - width).astype(int)


def active_spans(lo: int, width: int, p: GuidewayParams) -> np.ndarray:
    """The window ``lo .. lo+width-1`` and, after it if it is not inside, the monitored span."""
    spans = list(range(lo, lo + width))
    if p.modes_active and p.monitor_span not in spans:
        spans.append(p.monitor_span)
    return np.array(spans, dtype=int)


class ActiveShapes(NamedTuple):
    """Mode shapes of points over the active modes of a window (zero off the window)."""

    phi: np.ndarray  # (..., P, A*N) phi_n(x_p) in the column of mode n of the point's span
    dphi: np.ndarray  # (..., P, A*N) slopes d phi_n / dx


def active_shapes(
    x: np.ndarray, lo: int | np.ndarray, n_active: int, width: int, p: GuidewayParams, ahead_m: float = 0.0
) -> ActiveShapes:
    """Dense mode-shape matrices of points ``x`` (..., P) over ``n_active`` spans whose first
    ``width`` are the window starting at ``lo`` (scalar, or one per leading index of x).

    Same values as :func:`modal_points` (a point's shapes sit in the columns of its span's
    modes, zeros elsewhere), so ``phi @ q_active`` is :func:`girder_deflection`. A point less
    than ``ahead_m`` [m] before a support counts as on the span beyond it (the shapes are zero
    there either way; their slopes, the girder's slope at the support, are those of the span
    the point moves into: see :func:`point_geometry`).
    """
    x = np.asarray(x, dtype=float)
    N = p.modes_active
    span_f = np.floor((x + ahead_m) / p.span_length_m)
    on = (span_f >= 0) & (span_f < p.n_spans)
    local = x - span_f * p.span_length_m
    arg = local[..., None] * p.wavenumbers
    amp = p.shape_amplitude * on[..., None]
    phi = amp * np.sin(arg)
    dphi = amp * p.wavenumbers * np.cos(arg)
    # window column of each point's span; a point off the girders has zero shapes, so any
    # column in the window will do for it
    col = (span_f - np.asarray(lo)[..., None]).astype(np.intp)
    np.maximum(col, 0, out=col)
    np.minimum(col, width - 1, out=col)
    rows, col = np.arange(col.size), col.ravel()
    out = []
    for values in (phi, dphi):
        dense = np.zeros((col.size, n_active, N))
        dense[rows, col] = values.reshape(-1, N)
        out.append(dense.reshape(*x.shape, n_active * N))
    return ActiveShapes(*out)


class PointGeometry(NamedTuple):
    """Time-only geometry of moving points (:func:`point_geometry`); the shapes are None on a
    rigid guideway, the irregularity None when it was not asked for."""

    lo: np.ndarray | int | None  # (...,) first span of the window of each time
    phi: np.ndarray | None  # (..., P, n_active*N) active mode shapes
    dphi: np.ndarray | None  # (..., P, n_active*N) their slopes
    zr: np.ndarray | None  # (..., P) irregularity [m]
    dzr: np.ndarray | None  # (..., P) its slope [-]


def point_geometry(
    x: np.ndarray,
    width: int,
    n_active: int,
    p: GuidewayParams,
    irregularity: Irregularity | None = None,
    lo: int | np.ndarray | None = None,
    ahead_m: float = 0.0,
) -> PointGeometry:
    """Everything about points at positions ``x`` (..., P) [m] that depends on where they are
    alone: the window of ``width`` spans (first span ``lo``; by default the window that holds
    the points, ``window_start`` of their rearmost position along the last axis), their
    :func:`active_shapes` over ``n_active`` spans and the irregularity ``(z_r, dz_r/dx)``.

    Vectorised over the leading axes of ``x``: the monolithic engine
    (``CoupledSystem.geometry``) and the guideway FMU (its ``GeometryCache``) compute it for a
    block of upcoming times at once, since the points move at constant speed.

    ``ahead_m``: a point this close before a support takes the slopes of the span beyond it.
    The guideway FMU's outputs at a communication point use ``speed * SUPPORT_AHEAD_S``: a
    point on a support at that instant moves onto the next span, and whether the master's
    time arithmetic (``k h``, ``t += h``, integer nanoseconds) puts it a rounding error before
    or after the support must not matter (the rate of the surface there jumps).
    """
    x = np.asarray(x, dtype=float)
    zr = dzr = None
    if irregularity is not None:
        zr, dzr = irregularity(x)
    if not p.modes_active:
        return PointGeometry(None, None, None, zr, dzr)
    if lo is None:
        lo = window_start(float(x.min()) if x.ndim == 1 else x.min(axis=-1), width, p)
    shapes = active_shapes(x, lo, n_active, width, p, ahead_m)
    return PointGeometry(lo, shapes.phi, shapes.dphi, zr, dzr)


def active_surface(
    shapes: ActiveShapes, q: np.ndarray, qd: np.ndarray, speed_m_s: float, zr: np.ndarray, dzr: np.ndarray
) -> Surface:
    """:func:`surface` from the active modal coordinates ``q``, ``qd`` (A*N,) and the
    irregularity ``(zr, dzr)`` at the points."""
    w, wdot, vg = surface_kernel(shapes.phi, shapes.dphi, q, qd, speed_m_s, zr, dzr)
    return Surface(w, wdot, vg)


@jit
def surface_kernel(
    phi: np.ndarray, dphi: np.ndarray, q: np.ndarray, qd: np.ndarray, speed_m_s: float, zr: np.ndarray, dzr: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`active_surface` as ``(w, wdot, girder deflection)`` at the points [m, m/s, m]."""
    vg = phi @ q
    vgd = phi @ qd + speed_m_s * (dphi @ q)
    return vg + zr, vgd + speed_m_s * dzr, vg


@jit
def active_modal_force(phi: np.ndarray, force: np.ndarray) -> np.ndarray:
    """:func:`modal_force` on the active modes (A*N,) of point loads with shapes ``phi`` (P, A*N)."""
    return force @ phi


def free_vibration(q: np.ndarray, qd: np.ndarray, dt: float, p: GuidewayParams) -> tuple[np.ndarray, np.ndarray]:
    """Exact state of unloaded spans after ``dt`` [s]: each mode is a free damped oscillator
    (underdamped, xi < 1). ``q``, ``qd`` of shape (..., n_modes)."""
    w = p.omega
    xi = p.damping_ratio
    wd = w * np.sqrt(1.0 - xi * xi)
    e = np.exp(-xi * w * dt)
    c, s = np.cos(wd * dt), np.sin(wd * dt)
    q1 = e * (q * (c + xi * w / wd * s) + qd * s / wd)
    qd1 = e * (qd * (c - xi * w / wd * s) - q * w * w / wd * s)
    return q1, qd1


def midspan_deflection(q: np.ndarray, p: GuidewayParams, span: int | None = None) -> float:
    """Deflection at the centre of a span [m, down +] (default: the monitored span)."""
    s = p.monitor_span if span is None else span
    return float(midspan_values(q[s], p)[0])  # 0 without modes


def midspan_moment(q: np.ndarray, p: GuidewayParams, span: int | None = None) -> float:
    """Bending moment at the centre of a span, M = EI sum (n pi/L)^2 phi_n q_n [N m]."""
    s = p.monitor_span if span is None else span
    return float(midspan_values(q[s], p)[1])  # 0 without modes


def midspan_values(q_span: np.ndarray, p: GuidewayParams) -> tuple[np.ndarray, np.ndarray]:
    """``(deflection [m, down +], bending moment [N m])`` at the centre of a span with modal
    coordinates ``q_span`` (..., n_modes): ``sum phi_n(L/2) q_n`` and ``EI sum (n pi/L)^2 phi_n(L/2) q_n``."""
    q_span = np.asarray(q_span, dtype=float)
    if not p.modes_active:
        zero = np.zeros(q_span.shape[:-1])
        return zero, zero
    return q_span @ p.midspan_sine * p.shape_amplitude, p.bending_stiffness_nm2 * (q_span @ p.midspan_curvature_shape)


def static_midspan_response(
    load_offsets_m: np.ndarray, load_n: float, p: GuidewayParams, n_positions: int = 2001
) -> tuple[float, float]:
    """Largest quasi-static midspan deflection [m] and moment [N m] of a span crossed by
    equal loads ``load_n`` at ``load_offsets_m`` from a moving reference point.

    Same modal truncation as the dynamic model: q_n = sum_k phi_n(x_k) F / omega_n^2.
    This is the static reference of the DAF (docs/equations.md).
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
    ``fade_in_m`` so the vehicle does not start with a gap error it never had (docs/equations.md).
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
        # pieces of both splines for the direct evaluation in __call__ (same breakpoints)
        self._breaks = np.ascontiguousarray(self._spline.x)
        self._n_pieces = len(self._breaks) - 1
        self._coef = np.ascontiguousarray(self._spline.c)  # (4, pieces), highest power first
        self._dcoef = np.ascontiguousarray(self._slope.c)  # (3, pieces)

    @classmethod
    def none(cls) -> Irregularity:
        return cls(np.array([0.0, 1.0, 2.0, 3.0]), np.zeros(4), scale=0.0)

    @property
    def end_m(self) -> float:
        return float(self.x_m[-1])

    def __call__(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(z_r [m], dz_r/dx [-])`` at positions ``x`` [m].

        Evaluates the spline pieces directly with the same operations as scipy's PPoly
        (``c3 + c2 s + c1 s^2 + c0 s^3``), bit for bit, at a fraction of its call cost;
        the fade-in and the range mask are skipped where they change nothing.
        :meth:`reference` is the straightforward evaluation (tests compare both).
        """
        x = np.asarray(x, dtype=float)
        lo, hi = self.x_m[0], self.x_m[-1]
        x_min, x_max = x.min(initial=np.inf), x.max(initial=-np.inf)
        if not (x_min >= max(self.start_m, lo) and x_max <= hi):
            return self.reference(x)  # some points outside the profile: the general path
        if self.fade_in_m > 0 and not (x_min - self.start_m >= self.fade_in_m * (1.0 + 1e-12)):
            return self.reference(x)  # inside the fade-in
        k = np.searchsorted(self._breaks, x, side="right")
        k -= 1  # piece k holds breaks[k] <= x < breaks[k+1]; x >= lo, so k >= 0 ...
        np.minimum(k, self._n_pieces - 1, out=k)  # ... and x = hi belongs to the last piece
        s = x - self._breaks.take(k)
        s2 = s * s
        c, d = self._coef.take(k, axis=1), self._dcoef.take(k, axis=1)
        z = c[3] + c[2] * s + c[1] * s2 + c[0] * (s2 * s)
        dz = d[2] + d[1] * s + d[0] * s2
        return z, dz

    def reference(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(z_r, dz_r/dx)`` the straightforward way (scipy spline, fade, range mask)."""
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


class StepGeometry(NamedTuple):
    """Time-only geometry of one :func:`advance` step: the spans it integrates, the stage
    times of its sub-steps and the loads' active shapes there."""

    spans: np.ndarray  # (A,) active spans: the window that holds the points, then the monitored one
    tau: np.ndarray  # (n, 3) stage times 0, h/2, h of every sub-step, from the step's start [s]
    phi: np.ndarray  # (n, 3, P, A*N)


class StepGeometryBlock:
    """:class:`StepGeometry` of ``K`` steps of the same size at once (vectorised).

    ``x0`` (K, P): the points at the start of each step [m]. ``block[k]`` is the geometry of
    step ``k``, the same numbers as :func:`step_geometry` of that step (its shapes are
    computed over one span more, which only adds zero columns, dropped here).
    """

    def __init__(self, x0: np.ndarray, speed_m_s: float, dt: float, p: GuidewayParams, n_substeps: int = 1) -> None:
        x0 = np.asarray(x0, dtype=float)
        self.params = p
        h = dt / n_substeps
        x_min, x_max = x0.min(axis=-1), x0.max(axis=-1)
        # window_width and window_start of every step, as advance computes them one at a time
        ext = x_max - x_min + abs(speed_m_s) * dt
        widths = np.minimum(p.n_spans, np.floor(ext / p.span_length_m) + 2).astype(int)
        self.width = width = int(widths[0])
        self.same_width = widths == width  # False: that step's window is computed by itself
        self.lo = window_start(np.minimum(x_min, x_min + speed_m_s * dt), width, p)
        self.tau = np.arange(n_substeps)[:, None] * h + np.array([0.0, 0.5 * h, h])
        x = x0[:, None, None, :] + speed_m_s * self.tau[..., None]  # (K, n, 3, P)
        self._x0, self._speed, self._dt, self._n = x0, speed_m_s, dt, n_substeps
        n_active = min(width + 1, p.n_spans)
        self.phi = point_geometry(x, width, n_active, p, lo=self.lo[:, None, None]).phi
        self._spans: dict[int, np.ndarray] = {}

    def __len__(self) -> int:
        return len(self.lo)

    def __getitem__(self, k: int) -> StepGeometry:
        if not self.same_width[k]:
            return StepGeometryBlock(self._x0[k : k + 1], self._speed, self._dt, self.params, self._n)[0]
        lo = int(self.lo[k])
        spans = self._spans.get(lo)
        if spans is None:
            spans = self._spans[lo] = active_spans(lo, self.width, self.params)
        phi = self.phi[k]
        m = len(spans) * self.params.modes_active
        if phi.shape[-1] != m:
            phi = np.ascontiguousarray(phi[..., :m])
        return StepGeometry(spans, self.tau, phi)


def step_geometry(x0: np.ndarray, speed_m_s: float, dt: float, p: GuidewayParams, n_substeps: int = 1) -> StepGeometry:
    """:class:`StepGeometry` of one :func:`advance` step from points at ``x0`` (P,) [m]."""
    return StepGeometryBlock(np.asarray(x0, dtype=float)[None], speed_m_s, dt, p, n_substeps)[0]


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
    geometry: StepGeometry | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Integrate the modal equations over ``dt`` [s] with RK4 sub-steps.

    Loads ``force + force_rate*tau`` [N] move with the points, which start at ``x0`` [m]
    and travel at ``speed_m_s``. Returns new ``(q, qd)``. ``geometry``: the step's
    :func:`step_geometry` if it was computed beforehand (the guideway FMU computes it for a
    block of steps, :class:`StepGeometryBlock`).

    Only the active spans are integrated (the window that holds the points during the step,
    and the monitored span): the others are returned unchanged, which is exact for spans
    ahead of the points (at rest) and holds the free vibration of spans the points have
    left (it never loads them again; :func:`free_vibration` gives its exact state).
    :func:`advance_reference` integrates every span.
    """
    if not p.modes_active:
        return q.copy(), qd.copy()
    h = dt / n_substeps
    if geometry is None:
        geometry = step_geometry(x0, speed_m_s, dt, p, n_substeps)
    spans, tau, phi = geometry
    n_active = len(spans)
    qa, qda = advance_kernel(
        q[spans].ravel(),
        qd[spans].ravel(),
        phi,
        tau,
        np.ascontiguousarray(force, dtype=float),
        np.ascontiguousarray(force_rate, dtype=float),
        h,
        *p.active_constants(n_active),
    )
    q, qd = q.copy(), qd.copy()
    q[spans], qd[spans] = qa.reshape(n_active, -1), qda.reshape(n_active, -1)
    return q, qd


@jit
def advance_kernel(
    q: np.ndarray,
    qd: np.ndarray,
    phi: np.ndarray,
    tau: np.ndarray,
    force: np.ndarray,
    force_rate: np.ndarray,
    h: float,
    damping: np.ndarray,
    stiffness: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """The RK4 sub-steps of :func:`advance` on the active modes ``q``, ``qd`` (A*N,): the loop
    of :func:`rk4_pair_substeps` with loads ``force + force_rate*tau`` at the stage times
    ``tau`` (n, 3) on the shapes ``phi`` (n, 3, P, A*N), and ``damping``, ``stiffness`` the
    :func:`modal_rates` constants of those modes."""
    for n in range(tau.shape[0]):
        load = active_modal_force(phi[n, 0], force + force_rate * tau[n, 0])
        a1, b1 = qd, modal_rates(q, qd, load, damping, stiffness)
        q2, qd2 = q + 0.5 * h * a1, qd + 0.5 * h * b1
        load = active_modal_force(phi[n, 1], force + force_rate * tau[n, 1])
        a2, b2 = qd2, modal_rates(q2, qd2, load, damping, stiffness)
        q3, qd3 = q + 0.5 * h * a2, qd + 0.5 * h * b2
        a3, b3 = qd3, modal_rates(q3, qd3, load, damping, stiffness)
        q4, qd4 = q + h * a3, qd + h * b3
        load = active_modal_force(phi[n, 2], force + force_rate * tau[n, 2])
        a4, b4 = qd4, modal_rates(q4, qd4, load, damping, stiffness)
        q = q + (h / 6.0) * (a1 + 2 * a2 + 2 * a3 + a4)
        qd = qd + (h / 6.0) * (b1 + 2 * b2 + 2 * b3 + b4)
    return q, qd


def advance_reference(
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
    """:func:`advance` the straightforward way: every span integrated."""
    if not p.modes_active:
        return q.copy(), qd.copy()
    h = dt / n_substeps

    def rhs(qq: np.ndarray, vv: np.ndarray, n: int, stage: int) -> tuple[np.ndarray, np.ndarray]:
        tau = n * h + (0.0, 0.5 * h, h)[stage]
        pts = modal_points(x0 + speed_m_s * tau, p)
        load = modal_force(pts, force + force_rate * tau, p)
        return vv, modal_acceleration(qq, vv, load, p)

    return rk4_pair_substeps(rhs, q.copy(), qd.copy(), h, n_substeps)


def rk4_pair_substeps(
    rhs: Callable[[np.ndarray, np.ndarray, int, int], tuple[np.ndarray, np.ndarray]],
    q: np.ndarray,
    qd: np.ndarray,
    h: float,
    n_substeps: int,
) -> tuple[np.ndarray, np.ndarray]:
    """``n_substeps`` classical RK4 steps of ``h`` [s] for the modal pair ``(q, qd)``.

    ``rhs(q, qd, n, stage)`` returns ``(q', qd')`` in sub-step ``n`` at its start
    (stage 0), middle (1) or end (2), so a caller can look up precomputed geometry.
    """
    for n in range(n_substeps):
        a1, b1 = rhs(q, qd, n, 0)
        a2, b2 = rhs(q + 0.5 * h * a1, qd + 0.5 * h * b1, n, 1)
        a3, b3 = rhs(q + 0.5 * h * a2, qd + 0.5 * h * b2, n, 1)
        a4, b4 = rhs(q + h * a3, qd + h * b3, n, 2)
        q = q + (h / 6.0) * (a1 + 2 * a2 + 2 * a3 + a4)
        qd = qd + (h / 6.0) * (b1 + 2 * b2 + 2 * b3 + b4)
    return q, qd
