"""A classic EMS levitation controller: feedback on gap, gap rate, acceleration and the gap's integral.

Single source of truth for the PID controller FMU (``maglev_pid_controller.fmu``), an
alternative to UTM-01 with the same interface. One channel per magnet circuit (8 in all):

    dv = kp * g + kd * gdot_f + ka * a + ki * integral(g) dt

with ``g`` the sensor gap deviation [m, + = larger gap], ``a`` the absolute sensor
acceleration [m/s^2, down +] and ``gdot_f`` the gap rate from a first-order filtered
differentiator ``gdot_f = (g - x_f) / Tf``, ``x_f' = (g - x_f) / Tf``. All terms push the
same way: a gap that opens, grows or a magnet that falls away asks for more voltage, hence
more current and more pull. As a linear state-space system per channel, y = (a, g):

    x = (x_f, x_i),  x' = A x + B y,  dv = C x + D y,
    D = [ka, kp + kd / Tf]  (direct feedthrough of acceleration and gap).

Self-contained (numpy, scipy): it ships inside the FMU and shares no module with the other
FMUs (pythonfmu issue 228).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import NamedTuple

import numpy as np

N_CHANNELS = 8
N_STATES = 2  # filtered gap x_f [m], gap integral x_i [m.s]


@dataclass(frozen=True)
class PidParams:
    """Gains of one channel (SI: volts per unit of the signal) and the filter time constant.

    Defaults place every eigenvalue of the linearised vehicle + controller on a rigid
    guideway (z0 = 8 mm) in the left half plane (docs/own_controller.md).
    """

    kp: float = 20000.0  # V/m on the gap deviation
    kd: float = 1000.0  # V.s/m on the filtered gap rate
    ka: float = 10.0  # V.s2/m on the sensor acceleration
    ki: float = 100000.0  # V/(m.s) on the gap's integral
    Tf: float = 0.002  # s, time constant of the differentiator's filter

    def __post_init__(self) -> None:
        problems = check_params(self)
        if problems:
            raise ValueError("; ".join(problems))


UNITS = {"kp": "V/m", "kd": "V.s/m", "ka": "V.s2/m", "ki": "V/(m.s)", "Tf": "s"}


def check_params(p: PidParams) -> list[str]:
    """A readable message for every impossible value (empty when all are fine)."""
    problems = []
    for name, value in asdict(p).items():
        if not np.isfinite(value):
            problems.append(f"{name} = {value!r} must be finite")
        elif name == "Tf" and value <= 0:
            problems.append(f"Tf = {value!r} is a time constant and must be > 0 s")
        elif name != "Tf" and value < 0:
            problems.append(f"{name} = {value!r} must be >= 0 (every term must push towards the nominal gap)")
    return problems


class StateSpace(NamedTuple):
    """One channel: x' = A x + B y, dv = C x + D y, y = (a, g)."""

    A: np.ndarray  # (2, 2)
    B: np.ndarray  # (2, 2)
    C: np.ndarray  # (2,)
    D: np.ndarray  # (2,)


def pid_matrices(p: PidParams) -> StateSpace:
    """The channel's matrices for gains ``p``."""
    A = np.array([[-1.0 / p.Tf, 0.0], [0.0, 0.0]])
    B = np.array([[0.0, 1.0 / p.Tf], [0.0, 1.0]])
    C = np.array([-p.kd / p.Tf, p.ki])
    D = np.array([p.ka, p.kp + p.kd / p.Tf])
    return StateSpace(A, B, C, D)


def measurements(acc: np.ndarray, gap: np.ndarray) -> np.ndarray:
    """Stack the measured (acceleration, gap) of the channels into y of shape (n, 2)."""
    return np.stack((acc, gap), axis=-1)


def voltage(x: np.ndarray, y: np.ndarray, ss: StateSpace) -> np.ndarray:
    """Voltage deviation of each channel [V]; ``x`` (n, 2), ``y`` (n, 2)."""
    return x @ ss.C + y @ ss.D


def derivatives(x: np.ndarray, y: np.ndarray, ss: StateSpace) -> np.ndarray:
    """State rates (n, 2) for states ``x`` (n, 2) and measurements ``y`` (n, 2)."""
    return x @ ss.A.T + y @ ss.B.T


class Discretised(NamedTuple):
    """x(h) = Phi x(0) + Gamma0 y(0) + Gamma1 ydot, exact for y(t) = y(0) + ydot t."""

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
    return Discretised(e[:n, :n], e[:n, n : n + m], e[:n, n + m :])


def advance(x: np.ndarray, y: np.ndarray, ydot: np.ndarray, disc: Discretised) -> np.ndarray:
    """New states (n, 2) after one step of ``disc`` with measurements ``y + ydot * tau``."""
    return x @ disc.Phi.T + y @ disc.Gamma0.T + ydot @ disc.Gamma1.T
