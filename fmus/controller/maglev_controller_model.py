"""The UTM-01 levitation controller: 8 independent channels, one per circuit.

Single source of truth for the controller, used by its FMU and the monolithic reference.
Each channel is the linear state-space system (MODEL.md, Table 1 of the paper)

    x' = As x + Ls y,     dv = Cs x + Ds y,     y = (a, g)

with ``a`` the absolute sensor acceleration [m/s^2, down +], ``g`` the sensor gap deviation
[m] and ``dv`` the voltage deviation [V]. The matrices are built in one function,
:func:`utm01_matrices`, so that they can be replaced (the paper's As is scrambled in the
source; MODEL.md gives the reconstruction used here) or a whole other controller used.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import NamedTuple

import numpy as np

N_CHANNELS = 8
N_ESTIMATOR = 5
STATE_SIZE = N_CHANNELS * N_ESTIMATOR  # 40


@dataclass(frozen=True)
class ControllerParams:
    """UTM-01 gains and time constants (Table 1 of the paper)."""

    k1: float = 33.0
    k2: float = 495.0
    k3: float = 0.0
    k4: float = 26400.0
    k5: float = 49500.0
    T1: float = 0.22
    T2: float = 0.011
    T3: float = 0.3439
    T4: float = 0.000242
    T5: float = 0.022
    V1: float = 1.43
    V2: float = 1.1
    V3: float = 0.22

    def __post_init__(self) -> None:
        problems = check_params(self)
        if problems:
            raise ValueError("; ".join(problems))


def check_params(p: ControllerParams) -> list[str]:
    problems = []
    for name, value in asdict(p).items():
        if not np.isfinite(value):
            problems.append(f"{name} = {value!r} must be finite")
        elif name.startswith("T") and value <= 0:
            problems.append(f"{name} = {value!r} is a time constant and must be > 0 s")
    return problems


class StateSpace(NamedTuple):
    """One controller channel: x' = A x + B y, dv = C x + D y, y = (a, g)."""

    A: np.ndarray  # (5, 5)
    B: np.ndarray  # (5, 2)
    C: np.ndarray  # (5,)
    D: np.ndarray  # (2,)


def utm01_matrices(p: ControllerParams) -> StateSpace:
    """As, Ls and the voltage law of Eq. 26, with MODEL.md's reconstruction of Eq. 22a."""
    A = np.zeros((5, 5))
    B = np.zeros((5, 2))
    # x1' = (V2 (x2 - x1) + x3) / T2
    A[0, 0], A[0, 1], A[0, 2] = -p.V2 / p.T2, p.V2 / p.T2, 1.0 / p.T2
    # x2' = (a - x1 + V1 x4) / T1
    A[1, 0], A[1, 3], B[1, 0] = -1.0 / p.T1, p.V1 / p.T1, 1.0 / p.T1
    # x3' = (x2 - x1 - V1 x3) / T3
    A[2, 0], A[2, 1], A[2, 2] = -1.0 / p.T3, 1.0 / p.T3, -p.V1 / p.T3
    # x4' = (g - x5 - V3 x4) / T4
    A[3, 3], A[3, 4], B[3, 1] = -p.V3 / p.T4, -1.0 / p.T4, 1.0 / p.T4
    # x5' = x4 / T5
    A[4, 3] = 1.0 / p.T5
    # dv = k1 a - k1 x1 + (k2 - k1 V1) x2 + k3 x3 + (k1 V1 + k4) x4 + k5 x5
    C = np.array([-p.k1, p.k2 - p.k1 * p.V1, p.k3, p.k1 * p.V1 + p.k4, p.k5])
    D = np.array([p.k1, 0.0])
    return StateSpace(A, B, C, D)


def measurements(acc: np.ndarray, gap: np.ndarray) -> np.ndarray:
    """Stack the measured (acceleration, gap) of the 8 channels into y of shape (8, 2)."""
    return np.stack((acc, gap), axis=-1)


def voltage(x: np.ndarray, y: np.ndarray, ss: StateSpace) -> np.ndarray:
    """Voltage deviation of each channel [V]; ``x`` (8, 5), ``y`` (8, 2)."""
    return x @ ss.C + y @ ss.D


def derivatives(x: np.ndarray, y: np.ndarray, ss: StateSpace) -> np.ndarray:
    """Estimator state rates (8, 5) for states ``x`` (8, 5) and measurements ``y`` (8, 2)."""
    return x @ ss.A.T + y @ ss.B.T


class Fused(NamedTuple):
    """:func:`derivatives` and :func:`voltage` as one product: ``[x' | dv] = x @ XC + y @ YD``."""

    XC: np.ndarray  # (5, 6) = [A^T | C]
    YD: np.ndarray  # (2, 6) = [B^T | D]


def fuse(ss: StateSpace) -> Fused:
    return Fused(np.hstack((ss.A.T, ss.C[:, None])), np.hstack((ss.B.T, ss.D[:, None])))


def rates_and_voltage(x: np.ndarray, acc: np.ndarray, gap: np.ndarray, fused: Fused) -> np.ndarray:
    """``(8, 6)``: estimator rates in columns 0-4 (:func:`derivatives`), voltage in column 5
    (:func:`voltage`), for states ``x`` (8, 5) and measured ``acc``, ``gap`` (8,)."""
    return x @ fused.XC + (acc[:, None] * fused.YD[0] + gap[:, None] * fused.YD[1])


class Discretised(NamedTuple):
    """Exact discretisation over a step h with inputs linear in time (first-order hold).

    x(h) = Phi x(0) + Gamma0 y(0) + Gamma1 ydot, exact for y(t) = y(0) + ydot t.
    """

    Phi: np.ndarray
    Gamma0: np.ndarray
    Gamma1: np.ndarray


def discretise(ss: StateSpace, h: float) -> Discretised:
    """Exact step matrices from one matrix exponential of the augmented system."""
    from scipy.linalg import expm

    n, m = ss.B.shape
    big = np.zeros((n + 2 * m, n + 2 * m))
    big[:n, :n] = ss.A * h
    big[:n, n : n + m] = ss.B * h
    big[n : n + m, n + m :] = np.eye(m) * h
    e = expm(big)
    # Augmented state (x, y, ydot) with y' = ydot, ydot' = 0: exp(M h) maps it over h.
    Phi = e[:n, :n]
    Gamma0 = e[:n, n : n + m]
    Gamma1 = e[:n, n + m :]
    return Discretised(Phi, Gamma0, Gamma1)


def advance(x: np.ndarray, y: np.ndarray, ydot: np.ndarray, disc: Discretised) -> np.ndarray:
    """New estimator states (8, 5) after one step of the discretisation ``disc``."""
    return x @ disc.Phi.T + y @ disc.Gamma0.T + ydot @ disc.Gamma1.T
