"""FMI 2.0 co-simulation wrapper of the PID (gap, gap rate, acceleration) controller, 8 channels.

A thin pythonfmu shell over ``maglev_pid_controller_model``: gains and matrices live there,
the stepping (exact for measurements linear in time, step matrices cached per step size)
in ``support.ChannelController``, shared with the UTM-01 FMU. Same interface as the UTM-01
FMU (docs/interface.md): inputs ``acc[1..8]``, ``gap[1..8]`` and the optional first-order-hold
rates ``acc_rate``, ``gap_rate``; outputs ``voltage[1..8]``, which depend directly on
``acc[c]`` and ``gap[c]`` (D = [ka, kp + kd/Tf]).

The model module is imported from this file's own folder (``resources/`` inside the FMU),
under a module name that no other maglev FMU uses (pythonfmu issue 228); so is the support
module, which fmus/build.py ships as ``maglev_pid_controller_fmu_support`` (the import below
is rewritten in the staged copy).
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import fmus.maglev_fmu_support as support  # noqa: E402 - in the FMU: maglev_pid_controller_fmu_support (fmus/build.py)

support.handle_rerun(globals(), locals())  # pythonfmu runs this file again at every instantiation

# the model module: inside an FMU imported from a stable copy, where numba finds the compiled
# kernels again wherever the FMU was unpacked (support.import_model)
model = support.import_model("maglev_pid_controller_model", Path(__file__).resolve().parent)

PARAM_TEXT = {
    "kp": "gain on the gap deviation",
    "kd": "gain on the filtered gap rate",
    "ka": "gain on the sensor acceleration",
    "ki": "gain on the integral of the gap deviation",
    "Tf": "time constant of the gap differentiator's first-order filter",
}


class MaglevPidController(support.ChannelController):
    """Eight PID channels: measured (acc, gap) of each circuit in, voltage deviation out."""

    description = "PID levitation controller (gap, gap rate, acceleration, gap integral), one channel per circuit"
    PARAMS = model.PidParams
    N_STATES = model.N_STATES
    FEEDTHROUGH = ("acc", "gap")  # D = [ka, kp + kd/Tf]

    def matrices(self, p: model.PidParams) -> model.StateSpace:
        return model.pid_matrices(p)

    def parameter_text(self, name: str) -> tuple[str, str]:
        return model.UNITS[name], PARAM_TEXT[name]
