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

The channel algebra shared with UTM-01 (``StateSpace``, ``measurements``, ``voltage``,
``derivatives``, the exact ``discretise`` / ``advance``) and the parameter check live in
``fmus/maglev_fmu_channels.py``; it ships inside the FMU with this module,
under names no other FMU uses (pythonfmu issue 228; fmus/build.py renames the import).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

# The channel algebra is shared with UTM-01 (the FMU steps with channels.discretise / advance).
from fmus.maglev_fmu_channels import StateSpace, channel_parameter_problems, derivatives, measurements, voltage  # noqa: F401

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
    return channel_parameter_problems(asdict(p), ("Tf",), "every term must push towards the nominal gap")


def pid_matrices(p: PidParams) -> StateSpace:
    """The channel's matrices for gains ``p``."""
    A = np.array([[-1.0 / p.Tf, 0.0], [0.0, 0.0]])
    B = np.array([[0.0, 1.0 / p.Tf], [0.0, 1.0]])
    C = np.array([-p.kd / p.Tf, p.ki])
    D = np.array([p.ka, p.kp + p.kd / p.Tf])
    return StateSpace(A, B, C, D)
