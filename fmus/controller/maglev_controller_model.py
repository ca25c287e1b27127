"""The UTM-01 levitation controller: 8 independent channels, one per circuit.

Single source of truth for the controller, used by its FMU and the monolithic reference.
Each channel is the linear state-space system (docs/equations.md, Table 1 of the paper)

    x' = As x + Ls y,     dv = Cs x + Ds y,     y = (a, g)

with ``a`` the absolute sensor acceleration [m/s^2, down +], ``g`` the sensor gap deviation
[m] and ``dv`` the voltage deviation [V]. The matrices are built in one function,
:func:`utm01_matrices`, so that they can be replaced (the paper's As is scrambled in the
source; docs/equations.md gives the reconstruction used here and why) or a whole other controller used.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import NamedTuple

import numpy as np

# Channel algebra shared with the PID controller (re-exported; fmus/build.py renames the module).
from fmus.maglev_fmu_channels import (  # noqa: F401
    Discretised,
    StateSpace,
    advance,
    channel_parameter_problems,
    derivatives,
    discretise,
    measurements,
    voltage,
)
from fmus.maglev_fmu_support import jit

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
    """A readable message for every impossible value: all finite, the time constants T > 0."""
    values = asdict(p)
    return channel_parameter_problems(values, tuple(name for name in values if name.startswith("T")))


def utm01_matrices(p: ControllerParams) -> StateSpace:
    """As, Ls and the voltage law of Eq. 26, with the reconstruction of Eq. 22a in docs/equations.md."""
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


class Fused(NamedTuple):
    """:func:`derivatives` and :func:`voltage` as one product: ``[x' | dv] = x @ XC + y @ YD``."""

    XC: np.ndarray  # (5, 6) = [A^T | C]
    YD: np.ndarray  # (2, 6) = [B^T | D]


def fuse(ss: StateSpace) -> Fused:
    return Fused(
        np.ascontiguousarray(np.hstack((ss.A.T, ss.C[:, None]))), np.ascontiguousarray(np.hstack((ss.B.T, ss.D[:, None])))
    )


@jit
def rates_and_voltage(x: np.ndarray, acc: np.ndarray, gap: np.ndarray, fused: tuple) -> np.ndarray:
    """``(8, 6)``: estimator rates in columns 0-4 (:func:`derivatives`), voltage in column 5
    (:func:`voltage`), for states ``x`` (8, 5) and measured ``acc``, ``gap`` (8,);
    ``fused``: ``tuple(`` :class:`Fused` ``)`` (compiled code takes plain tuples fastest)."""
    XC, YD = fused
    return x @ XC + (acc[:, None] * YD[0] + gap[:, None] * YD[1])
