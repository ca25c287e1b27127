"""Equations of the 10-DOF EMS maglev vehicle: 16 magnets, 8 circuits.

This module is the single source of truth for the vehicle. The vehicle FMU and the
monolithic reference both call it; nothing here knows about FMI or about the guideway.
It only needs numpy, so it can be shipped inside the FMU's resources.

Conventions (docs/equations.md): SI units, vertical displacements positive **downward**,
deviation coordinates about static equilibrium, pitch such that a body point at offset
``d`` ahead of the body centre moves by ``z - d*theta``.

Generalised coordinates ``q`` (10): ``[z_c, theta_c, z_b1..z_b4, theta_b1..theta_b4]``.
Vehicle state vector (28): ``[q (10), qdot (10), di (8)]``.
Bogie 1 is the rearmost (``a_1 = -3.75 m``); magnets and sensors are numbered from the
rear too, so magnet 16 and sensor 8 are at the front. Circuit ``c = 2*j + s`` (0-based)
drives magnets ``4*j + 2*s`` and ``4*j + 2*s + 1`` and is measured by sensor ``c``.

With the constant-coefficient matrices ``S`` (spring deflections), ``G`` (magnet gaps) and
``H`` (sensor gaps) the equations of motion are, by virtual work,
``M qdd = -S^T (k_s S q + c_s S qd) - G^T (F - F_m0)``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from functools import cached_property
from typing import NamedTuple

import numpy as np

from fmus.maglev_fmu_support import jit

GRAVITY = 9.81  # m/s^2
MU0 = 4e-7 * np.pi  # H/m

N_BOGIES = 4
N_MAGNETS = 16
N_CIRCUITS = 8
N_DOF = 10
STATE_SIZE = 2 * N_DOF + N_CIRCUITS  # 28

EM_MODELS = ("linear", "nonlinear")


@dataclass(frozen=True)
class VehicleParams:
    """Vehicle parameters (Table 3 of the paper, geometry of docs/equations.md). SI units."""

    car_mass_kg: float = 19000.0
    car_pitch_inertia_kgm2: float = 1_419_000.0
    bogie_mass_kg: float = 1015.0
    bogie_pitch_inertia_kgm2: float = 557.8
    spring_stiffness_n_m: float = 8e4  # per air spring
    spring_damping_ns_m: float = 5.2e4  # per air spring
    coil_turns: float = 400.0
    pole_area_m2: float = 0.036
    nominal_current_a: float = 15.56  # i0
    nominal_gap_m: float = 0.008  # z0
    resistance_ohm: float = 0.6
    bogie_offsets_m: tuple[float, ...] = (-3.75, -1.25, 1.25, 3.75)  # a_j
    spring_offsets_m: tuple[float, ...] = (-0.625, 0.625)  # b_i
    magnet_offsets_m: tuple[float, ...] = (-0.9375, -0.3125, 0.3125, 0.9375)  # e_k
    sensor_offsets_m: tuple[float, ...] = (-0.625, 0.625)  # s_s
    em_model: str = "nonlinear"

    def __post_init__(self) -> None:
        problems = check_params(self)
        if problems:
            raise ValueError("; ".join(problems))

    # --- derived electromagnetic constants (docs/equations.md) ------------------------
    @property
    def static_magnet_force_n(self) -> float:
        """F_m0 = (m_c + 4 m_b) g / 16: each magnet carries 1/16 of the weight [N]."""
        return (self.car_mass_kg + N_BOGIES * self.bogie_mass_kg) * GRAVITY / N_MAGNETS

    @property
    def current_stiffness_n_a(self) -> float:
        """k_i = 2 F_m0 / i0 [N/A]."""
        return 2.0 * self.static_magnet_force_n / self.nominal_current_a

    @property
    def gap_stiffness_n_m(self) -> float:
        """k_z = 2 F_m0 / z0 [N/m]."""
        return 2.0 * self.static_magnet_force_n / self.nominal_gap_m

    @property
    def inductance_h(self) -> float:
        """L0 = mu0 N^2 A / (2 z0) [H] (Eq. 7)."""
        return MU0 * self.coil_turns**2 * self.pole_area_m2 / (2.0 * self.nominal_gap_m)

    @property
    def nonlinear(self) -> bool:
        return self.em_model == "nonlinear"

    @cached_property
    def matrices(self) -> VehicleMatrices:
        return build_matrices(self)

    @cached_property
    def fast(self) -> FastVehicle:
        """Precomputed form of :func:`respond` and :func:`current_rate` (same equations)."""
        return FastVehicle(self)


def check_params(p: VehicleParams) -> list[str]:
    """Return a readable message for every impossible parameter (empty when all fine)."""
    problems = []
    positive = (
        "car_mass_kg car_pitch_inertia_kgm2 bogie_mass_kg bogie_pitch_inertia_kgm2 "
        "coil_turns pole_area_m2 nominal_current_a nominal_gap_m resistance_ohm"
    ).split()
    for name in positive:
        value = getattr(p, name)
        if not (np.isfinite(value) and value > 0):
            problems.append(f"{name} = {value!r} must be a finite number > 0")
    for name in ("spring_stiffness_n_m", "spring_damping_ns_m"):
        value = getattr(p, name)
        if not (np.isfinite(value) and value >= 0):
            problems.append(f"{name} = {value!r} must be a finite number >= 0")
    if p.em_model not in EM_MODELS:
        problems.append(f"em_model = {p.em_model!r} must be one of {EM_MODELS}")
    lengths = {
        "bogie_offsets_m": N_BOGIES,
        "spring_offsets_m": 2,
        "magnet_offsets_m": 4,
        "sensor_offsets_m": 2,
    }
    for name, n in lengths.items():
        if len(getattr(p, name)) != n:
            problems.append(f"{name} must have {n} entries, got {len(getattr(p, name))}")
    return problems


class VehicleMatrices(NamedTuple):
    """Constant matrices of the vehicle (all built once from the geometry)."""

    mass: np.ndarray  # (10,) diagonal of M [kg, kg m^2]
    spring: np.ndarray  # S (8, 10): spring deflections z_cb = S q
    magnet: np.ndarray  # G (16, 10): magnet gap deviations dz = G q - w
    sensor: np.ndarray  # H (8, 10): sensor gaps g = H q - w, sensor accelerations a = H qdd
    magnet_x_m: np.ndarray  # (16,) magnet positions ahead of the car centre [m]
    sensor_x_m: np.ndarray  # (8,) sensor positions ahead of the car centre [m]
    magnet_circuit: np.ndarray  # (16,) index of the circuit that feeds each magnet
    stiffness: np.ndarray  # (10, 10) S^T k_s S
    damping: np.ndarray  # (10, 10) S^T c_s S


def build_matrices(p: VehicleParams) -> VehicleMatrices:
    a = np.asarray(p.bogie_offsets_m)
    b = np.asarray(p.spring_offsets_m)
    e = np.asarray(p.magnet_offsets_m)
    s = np.asarray(p.sensor_offsets_m)

    mass = np.array(
        [p.car_mass_kg, p.car_pitch_inertia_kgm2] + [p.bogie_mass_kg] * N_BOGIES + [p.bogie_pitch_inertia_kgm2] * N_BOGIES
    )

    # z_cbji = z_c - (a_j + b_i) theta_c - z_bj + b_i theta_bj   (Eq. 14)
    spring = np.zeros((2 * N_BOGIES, N_DOF))
    for j in range(N_BOGIES):
        for i in range(2):
            row = 2 * j + i
            spring[row, 0] = 1.0
            spring[row, 1] = -(a[j] + b[i])
            spring[row, 2 + j] = -1.0
            spring[row, 6 + j] = b[i]

    def bogie_points(offsets: np.ndarray) -> np.ndarray:
        rows = np.zeros((N_BOGIES * len(offsets), N_DOF))
        for j in range(N_BOGIES):
            for k, d in enumerate(offsets):
                rows[len(offsets) * j + k, 2 + j] = 1.0
                rows[len(offsets) * j + k, 6 + j] = -d
        return rows

    magnet = bogie_points(e)
    sensor = bogie_points(s)
    magnet_x = (a[:, None] + e[None, :]).ravel()
    sensor_x = (a[:, None] + s[None, :]).ravel()
    magnet_circuit = np.repeat(np.arange(N_CIRCUITS), 2)
    return VehicleMatrices(
        mass=mass,
        spring=spring,
        magnet=magnet,
        sensor=sensor,
        magnet_x_m=magnet_x,
        sensor_x_m=sensor_x,
        magnet_circuit=magnet_circuit,
        stiffness=p.spring_stiffness_n_m * spring.T @ spring,
        damping=p.spring_damping_ns_m * spring.T @ spring,
    )


# --- electromagnet ----------------------------------------------------------------------
def magnet_force(di_circuit: np.ndarray, dz_magnet: np.ndarray, p: VehicleParams) -> np.ndarray:
    """Attractive force of each of the 16 magnets [N] (total, including F_m0).

    ``di_circuit``: current deviation of the 8 circuits [A]; ``dz_magnet``: gap deviation
    of each magnet [m]. Nonlinear: ``F_m0 (1+a)^2/(1+b)^2`` with ``a = di/i0``,
    ``b = dz/z0``; linear: ``F_m0 + k_i di - k_z dz`` (Eq. 2).
    """
    di = di_circuit[p.matrices.magnet_circuit]
    f0 = p.static_magnet_force_n
    if p.nonlinear:
        ratio = (1.0 + di / p.nominal_current_a) / (1.0 + dz_magnet / p.nominal_gap_m)
        return f0 * ratio * ratio
    return f0 + p.current_stiffness_n_a * di - p.gap_stiffness_n_m * dz_magnet


def magnet_force_rate(
    di_circuit: np.ndarray, didt_circuit: np.ndarray, dz_magnet: np.ndarray, dzdot_magnet: np.ndarray, p: VehicleParams
) -> np.ndarray:
    """Time rate of each of the 16 magnet forces [N/s]: the chain rule of :func:`magnet_force`.

    ``didt_circuit``: rate of the 8 circuit currents [A/s]; ``dzdot_magnet``: total rate of
    each magnet's gap deviation [m/s]. Nonlinear: ``2 F (a'/(1+a) - b'/(1+b))``; linear:
    ``k_i di' - k_z dz'``. A co-simulation master uses it to extrapolate the forces.
    """
    di = di_circuit[p.matrices.magnet_circuit]
    didt = didt_circuit[p.matrices.magnet_circuit]
    if p.nonlinear:
        one_a = 1.0 + di / p.nominal_current_a
        one_b = 1.0 + dz_magnet / p.nominal_gap_m
        force = magnet_force(di_circuit, dz_magnet, p)
        return 2.0 * force * (didt / (p.nominal_current_a * one_a) - dzdot_magnet / (p.nominal_gap_m * one_b))
    return p.current_stiffness_n_a * didt - p.gap_stiffness_n_m * dzdot_magnet


def current_rate(di: np.ndarray, gap: np.ndarray, gap_rate: np.ndarray, dv: np.ndarray, p: VehicleParams) -> np.ndarray:
    """Time derivative of the 8 circuit current deviations [A/s] (Eq. 6 / 8, 11).

    ``gap`` and ``gap_rate`` are the sensor gap deviation of each circuit [m, m/s]
    (total time rate, including the guideway surface rate); ``dv`` the voltage
    deviation [V].
    """
    i0, z0, L0 = p.nominal_current_a, p.nominal_gap_m, p.inductance_h
    if p.nonlinear:
        one_b = 1.0 + gap / z0
        return (i0 / z0) * (1.0 + di / i0) / one_b * gap_rate + one_b * (dv - p.resistance_ohm * di) / L0
    return (i0 / z0) * gap_rate + (dv - p.resistance_ohm * di) / L0


# --- mechanics --------------------------------------------------------------------------
class VehicleResponse(NamedTuple):
    """Everything the vehicle computes from its state and the guideway surface."""

    qdd: np.ndarray  # (10,) accelerations of the generalised coordinates
    force: np.ndarray  # (16,) magnet forces [N], total (act up on bogie, down on rail)
    magnet_gap: np.ndarray  # (16,) gap deviation dz at each magnet [m]
    sensor_gap: np.ndarray  # (8,) gap deviation g at each sensor [m]
    sensor_gap_rate: np.ndarray  # (8,) its time rate [m/s]
    sensor_acc: np.ndarray  # (8,) absolute sensor acceleration, down positive [m/s^2]


def split_state(y: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Views ``(q, qdot, di)`` into a vehicle state vector of size 28."""
    return y[:N_DOF], y[N_DOF : 2 * N_DOF], y[2 * N_DOF :]


def respond(
    y: np.ndarray,
    w_magnet: np.ndarray,
    w_sensor: np.ndarray,
    wdot_sensor: np.ndarray,
    p: VehicleParams,
) -> VehicleResponse:
    """Forces, gaps and accelerations for vehicle state ``y`` on surface ``w`` (down +).

    ``w_magnet`` (16,) and ``w_sensor`` (8,) are the guideway surface displacements
    (girder deflection + irregularity) under each magnet and sensor [m];
    ``wdot_sensor`` the surface rate seen by each moving sensor [m/s].
    """
    m = p.matrices
    q, qd, di = split_state(y)
    dz = m.magnet @ q - w_magnet
    force = magnet_force(di, dz, p)
    generalised = -(m.stiffness @ q) - (m.damping @ qd) - m.magnet.T @ (force - p.static_magnet_force_n)
    qdd = generalised / m.mass
    return VehicleResponse(
        qdd=qdd,
        force=force,
        magnet_gap=dz,
        sensor_gap=m.sensor @ q - w_sensor,
        sensor_gap_rate=m.sensor @ qd - wdot_sensor,
        sensor_acc=m.sensor @ qdd,
    )


def derivatives(y: np.ndarray, response: VehicleResponse, dv: np.ndarray, p: VehicleParams) -> np.ndarray:
    """dy/dt of the vehicle state, given its response and the 8 circuit voltages [V]."""
    q, qd, di = split_state(y)
    didt = current_rate(di, response.sensor_gap, response.sensor_gap_rate, dv, p)
    return np.concatenate((qd, response.qdd, didt))


class VehicleKernel(NamedTuple):
    """The constants of :class:`FastVehicle` as plain arrays and numbers, in the order the
    compiled kernels unpack them (they get ``tuple(VehicleKernel(...))``: numba looks up a
    plain tuple's type in C, a named tuple's in Python, ~50x slower per call).
    ``[G q; H q; H qdot] = gap_map @ [q, qdot]`` and
    ``[qdd; H qdd] = acc_state @ [q, qdot] - acc_force @ (F - F_m0)``."""

    gap_map: np.ndarray  # (32, 20)
    acc_state: np.ndarray  # (18, 20)
    acc_force: np.ndarray  # (18, 16)
    circuit: np.ndarray  # (16,) circuit of each magnet
    f0: float  # F_m0 [N]
    i0: float  # [A]
    z0: float  # [m]
    L0: float  # [H]
    R: float  # [Ohm]
    ki: float  # [N/A]
    kz: float  # [N/m]
    nonlinear: bool


@jit
def response_kernel(
    y: np.ndarray, w_magnet: np.ndarray, w_sensor: np.ndarray, wdot_sensor: np.ndarray, k: tuple
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """:func:`respond` as ``(acc (18,) = [qdd, H qdd], force, magnet gap, sensor gap, sensor gap rate)``;
    ``k``: the :class:`VehicleKernel` constants (a plain tuple)."""
    gap_map, acc_state, acc_force, circuit, f0, i0, z0, _L0, _R, ki, kz, nonlinear = k
    q20 = y[: 2 * N_DOF]
    di = y[2 * N_DOF :]
    gaps = gap_map @ q20
    dz = gaps[:N_MAGNETS] - w_magnet
    if nonlinear:
        one_a = 1.0 + di / i0
        ratio = one_a[circuit] / (1.0 + dz / z0)
        force = f0 * ratio * ratio
    else:
        force = f0 + ki * di[circuit] - kz * dz
    acc = acc_state @ q20 - acc_force @ (force - f0)
    return (
        acc,
        force,
        dz,
        gaps[N_MAGNETS : N_MAGNETS + N_CIRCUITS] - w_sensor,
        gaps[N_MAGNETS + N_CIRCUITS :] - wdot_sensor,
    )


@jit
def current_rate_kernel(di: np.ndarray, gap: np.ndarray, gap_rate: np.ndarray, dv: np.ndarray, k: tuple) -> np.ndarray:
    """:func:`current_rate`; ``k``: the :class:`VehicleKernel` constants (a plain tuple)."""
    _gap_map, _acc_state, _acc_force, _circuit, _f0, i0, z0, L0, R, _ki, _kz, nonlinear = k
    if nonlinear:
        one_b = 1.0 + gap / z0
        return (i0 / z0) * (1.0 + di / i0) / one_b * gap_rate + one_b * (dv - R * di) / L0
    return (i0 / z0) * gap_rate + (dv - R * di) / L0


@jit
def force_rate_kernel(di: np.ndarray, didt: np.ndarray, dz: np.ndarray, dzdot: np.ndarray, k: tuple) -> np.ndarray:
    """:func:`magnet_force_rate` (the same operations); ``k``: the :class:`VehicleKernel` constants."""
    _gap_map, _acc_state, _acc_force, circuit, f0, i0, z0, _L0, _R, ki, kz, nonlinear = k
    di_m, didt_m = di[circuit], didt[circuit]
    if nonlinear:
        one_a = 1.0 + di_m / i0
        one_b = 1.0 + dz / z0
        ratio = one_a / one_b
        force = f0 * ratio * ratio
        return 2.0 * force * (didt_m / (i0 * one_a) - dzdot / (z0 * one_b))
    return ki * didt_m - kz * dzdot


@jit
def rates_kernel(
    y: np.ndarray,
    w_magnet: np.ndarray,
    w_sensor: np.ndarray,
    wdot_sensor: np.ndarray,
    dv: np.ndarray,
    k: tuple,
    out: np.ndarray,
) -> None:
    """:func:`derivatives` of :func:`respond` written into ``out`` (28,), voltages ``dv`` given."""
    acc, _force, _dz, gap, gap_rate = response_kernel(y, w_magnet, w_sensor, wdot_sensor, k)
    derivatives_kernel(y, acc, gap, gap_rate, dv, k, out)


@jit
def derivatives_kernel(
    y: np.ndarray, acc: np.ndarray, gap: np.ndarray, gap_rate: np.ndarray, dv: np.ndarray, k: tuple, out: np.ndarray
) -> None:
    """:func:`derivatives` written into ``out`` (28,), from the ``acc`` (qdd first), sensor
    ``gap`` and ``gap_rate`` of :func:`response_kernel` and the voltages ``dv``."""
    out[:N_DOF] = y[N_DOF : 2 * N_DOF]
    out[N_DOF : 2 * N_DOF] = acc[:N_DOF]
    out[2 * N_DOF :] = current_rate_kernel(y[2 * N_DOF :], gap, gap_rate, dv, k)


@jit
def advance_kernel(
    y: np.ndarray,
    voltage: np.ndarray,
    voltage_rate: np.ndarray,
    w_magnet: np.ndarray,
    wdot_magnet: np.ndarray,
    w_sensor: np.ndarray,
    wdot_sensor: np.ndarray,
    h: float,
    n_substeps: int,
    k: tuple,
) -> np.ndarray:
    """:func:`advance`: ``n_substeps`` RK4 steps of ``h`` [s] (the loop of :func:`rk4_substeps`)."""
    y = y.copy()
    k1, k2, k3, k4 = np.empty(STATE_SIZE), np.empty(STATE_SIZE), np.empty(STATE_SIZE), np.empty(STATE_SIZE)
    for n in range(n_substeps):
        tau = n * h
        mid, end = tau + 0.5 * h, tau + h
        rates_kernel(
            y, w_magnet + wdot_magnet * tau, w_sensor + wdot_sensor * tau, wdot_sensor, voltage + voltage_rate * tau, k, k1
        )
        y2 = y + 0.5 * h * k1
        rates_kernel(
            y2, w_magnet + wdot_magnet * mid, w_sensor + wdot_sensor * mid, wdot_sensor, voltage + voltage_rate * mid, k, k2
        )
        y3 = y + 0.5 * h * k2
        rates_kernel(
            y3, w_magnet + wdot_magnet * mid, w_sensor + wdot_sensor * mid, wdot_sensor, voltage + voltage_rate * mid, k, k3
        )
        y4 = y + h * k3
        rates_kernel(
            y4, w_magnet + wdot_magnet * end, w_sensor + wdot_sensor * end, wdot_sensor, voltage + voltage_rate * end, k, k4
        )
        y = y + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    return y


def acceleration_rate(y: np.ndarray, qdd: np.ndarray, force_rate: np.ndarray, p: VehicleParams) -> np.ndarray:
    """Time rate of the generalised accelerations ``qddd`` (10,), from the state, ``qdd`` of
    :func:`respond` and the magnet force rates [N/s] (:func:`magnet_force_rate`): the time
    derivative of ``M qdd = -S^T (k_s S q + c_s S qd) - G^T (F - F_m0)``. The sensors'
    acceleration rate (jerk) is ``H qddd``."""
    m = p.matrices
    qd = split_state(y)[1]
    return (-(m.stiffness @ qd) - (m.damping @ qdd) - m.magnet.T @ force_rate) / m.mass


@jit
def acceleration_rate_kernel(y: np.ndarray, qdd: np.ndarray, force_rate: np.ndarray, k: tuple) -> np.ndarray:
    """:func:`acceleration_rate` as ``(18,) = [qddd, H qddd]``, from ``qdd`` (10,): the same
    affine map as the accelerations of :func:`response_kernel`, applied to ``[qdot, qdd]``
    and the force rates. ``k``: the :class:`VehicleKernel` constants."""
    _gap_map, acc_state, acc_force, _circuit, _f0, _i0, _z0, _L0, _R, _ki, _kz, _nonlinear = k
    rates = np.empty(2 * N_DOF)
    rates[:N_DOF] = y[N_DOF : 2 * N_DOF]
    rates[N_DOF:] = qdd
    return acc_state @ rates - acc_force @ force_rate


@jit
def rates_now_kernel(
    y: np.ndarray,
    qdd: np.ndarray,
    magnet_gap: np.ndarray,
    sensor_gap: np.ndarray,
    sensor_gap_rate_state: np.ndarray,
    magnet_gap_rate_state: np.ndarray,
    wdot_magnet: np.ndarray,
    wdot_sensor: np.ndarray,
    dv: np.ndarray,
    k: tuple,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(sensor gap rate, magnet force rate, sensor jerk)`` now, in one compiled call: the
    gap rates ``H qdot - wdot_sensor`` and ``G qdot - wdot_magnet`` (the ``*_state`` arguments
    are ``H qdot`` and ``G qdot``), :func:`current_rate_kernel` at the voltages ``dv``,
    :func:`force_rate_kernel` and :func:`acceleration_rate_kernel`."""
    di = y[2 * N_DOF :]
    gap_rate = sensor_gap_rate_state - wdot_sensor
    didt = current_rate_kernel(di, sensor_gap, gap_rate, dv, k)
    force_rate = force_rate_kernel(di, didt, magnet_gap, magnet_gap_rate_state - wdot_magnet, k)
    return gap_rate, force_rate, acceleration_rate_kernel(y, qdd, force_rate, k)[N_DOF:]


class FastVehicle:
    """:func:`respond`, :func:`current_rate` and :func:`derivatives` with the constant
    matrices combined once (:class:`VehicleKernel`, kept as the plain tuple ``kernel``), for the engines' inner loops.

    The same equations as the functions above (tests compare them to ~1e-15): the gaps at
    magnets and sensors and the sensor gap rate are one product with ``[q, qdot]``; the
    accelerations ``qdd`` and the sensor accelerations ``H qdd`` are one affine map of
    ``[q, qdot]`` and the magnet forces (``M^-1`` folded in). Only the summation order of
    the matrix products differs; the magnet force and the current rate are the same
    operations as :func:`magnet_force` and :func:`current_rate`. The work is done by the
    kernels (``response_kernel``, ...), compiled where numba is installed.
    """

    def __init__(self, p: VehicleParams) -> None:
        m = p.matrices
        self.p = p
        zero = np.zeros_like(m.sensor)
        top = np.hstack((m.magnet, np.zeros_like(m.magnet)))
        gap_map = np.vstack((top, np.hstack((m.sensor, zero)), np.hstack((zero, m.sensor))))
        inv_m = 1.0 / m.mass
        state = -np.hstack((m.stiffness, m.damping)) * inv_m[:, None]
        force = m.magnet.T * inv_m[:, None]
        self.kernel = tuple(VehicleKernel(
            gap_map=np.ascontiguousarray(gap_map),
            acc_state=np.ascontiguousarray(np.vstack((state, m.sensor @ state))),
            acc_force=np.ascontiguousarray(np.vstack((force, m.sensor @ force))),
            circuit=m.magnet_circuit.astype(np.int64),
            f0=float(p.static_magnet_force_n),
            i0=float(p.nominal_current_a),
            z0=float(p.nominal_gap_m),
            L0=float(p.inductance_h),
            R=float(p.resistance_ohm),
            ki=float(p.current_stiffness_n_a),
            kz=float(p.gap_stiffness_n_m),
            nonlinear=bool(p.nonlinear),
        ))  # fmt: skip

    def respond(self, y: np.ndarray, w_magnet: np.ndarray, w_sensor: np.ndarray, wdot_sensor: np.ndarray) -> VehicleResponse:
        """:func:`respond`."""
        acc, force, dz, gap, gap_rate = response_kernel(y, w_magnet, w_sensor, wdot_sensor, self.kernel)
        return VehicleResponse(
            qdd=acc[:N_DOF], force=force, magnet_gap=dz, sensor_gap=gap, sensor_gap_rate=gap_rate, sensor_acc=acc[N_DOF:]
        )

    def magnet_gap(self, y: np.ndarray, w_magnet: np.ndarray) -> np.ndarray:
        """The ``magnet_gap`` of :meth:`respond` (the same kernel, so bit for bit)."""
        return response_kernel(y, w_magnet, w_magnet[:N_CIRCUITS], w_magnet[:N_CIRCUITS], self.kernel)[2]

    def current_rate(self, di: np.ndarray, gap: np.ndarray, gap_rate: np.ndarray, dv: np.ndarray) -> np.ndarray:
        """:func:`current_rate`."""
        return current_rate_kernel(di, gap, gap_rate, dv, self.kernel)

    def derivatives(self, y: np.ndarray, response: VehicleResponse, dv: np.ndarray, out: np.ndarray) -> None:
        """:func:`derivatives` written into ``out`` (28,) (:func:`derivatives_kernel`)."""
        derivatives_kernel(y, response.qdd, response.sensor_gap, response.sensor_gap_rate, dv, self.kernel, out)


def contact_magnets(magnet_gap: np.ndarray, p: VehicleParams) -> np.ndarray:
    """Indices of magnets whose total gap ``z0 + dz`` is <= 0 (they touch the rail)."""
    return np.flatnonzero(~(p.nominal_gap_m + magnet_gap > 0.0))


# --- the vehicle as a self-contained unit (used by its FMU) -----------------------------
@dataclass
class VehicleInputs:
    """Inputs held over one communication step, with rates to extrapolate the surface.

    docs/equations.md: a magnet travels ~8 cm per 1 ms step at 300 km/h, so the surface it sees
    must be advanced inside a step with its exchanged rate (``w + wdot*tau``).
    """

    voltage: np.ndarray = field(default_factory=lambda: np.zeros(N_CIRCUITS))
    voltage_rate: np.ndarray = field(default_factory=lambda: np.zeros(N_CIRCUITS))  # V/s, 0 = hold
    w_magnet: np.ndarray = field(default_factory=lambda: np.zeros(N_MAGNETS))
    wdot_magnet: np.ndarray = field(default_factory=lambda: np.zeros(N_MAGNETS))
    w_sensor: np.ndarray = field(default_factory=lambda: np.zeros(N_CIRCUITS))
    wdot_sensor: np.ndarray = field(default_factory=lambda: np.zeros(N_CIRCUITS))


def rk4_substeps(rhs: Callable[[np.ndarray, float], np.ndarray], y: np.ndarray, h: float, n_substeps: int) -> np.ndarray:
    """``n_substeps`` classical RK4 steps of ``h`` [s] for ``y' = rhs(y, tau)``, tau from 0."""
    for n in range(n_substeps):
        tau = n * h
        k1 = rhs(y, tau)
        k2 = rhs(y + 0.5 * h * k1, tau + 0.5 * h)
        k3 = rhs(y + 0.5 * h * k2, tau + 0.5 * h)
        k4 = rhs(y + h * k3, tau + h)
        y = y + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    return y


def advance(y: np.ndarray, u: VehicleInputs, dt: float, p: VehicleParams, n_substeps: int = 1) -> np.ndarray:
    """Integrate the vehicle alone over ``dt`` [s] with RK4 sub-steps.

    Voltages and the surface follow straight lines through the step: ``voltage +
    voltage_rate*tau`` and ``w + wdot*tau`` (rates 0 hold the value). Returns the new
    state (a new array). Runs :func:`advance_kernel` (the :class:`FastVehicle` equations);
    :func:`advance_reference` is the same with :func:`respond` and :func:`derivatives`.
    """
    f = np.ascontiguousarray
    return advance_kernel(
        np.array(y, dtype=float),
        f(u.voltage, dtype=float),
        f(u.voltage_rate, dtype=float),
        f(u.w_magnet, dtype=float),
        f(u.wdot_magnet, dtype=float),
        f(u.w_sensor, dtype=float),
        f(u.wdot_sensor, dtype=float),
        dt / n_substeps,
        int(n_substeps),
        p.fast.kernel,
    )


def advance_reference(y: np.ndarray, u: VehicleInputs, dt: float, p: VehicleParams, n_substeps: int = 1) -> np.ndarray:
    """:func:`advance` with the straightforward :func:`respond` and :func:`derivatives`."""
    h = dt / n_substeps

    def rhs(yy: np.ndarray, tau: float) -> np.ndarray:
        r = respond(yy, u.w_magnet + u.wdot_magnet * tau, u.w_sensor + u.wdot_sensor * tau, u.wdot_sensor, p)
        return derivatives(yy, r, u.voltage + u.voltage_rate * tau, p)

    return rk4_substeps(rhs, np.array(y, dtype=float), h, n_substeps)
