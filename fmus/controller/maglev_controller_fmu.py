"""FMI 2.0 co-simulation wrapper of the UTM-01 levitation controller, 8 channels (pythonfmu).

A thin shell over ``maglev_controller_model``: the state-space matrices live there, and
everything the two controller FMUs share (8 channels stepped exactly for measurements linear
in time, ``acc + acc_rate*tau``, ``gap + gap_rate*tau``, with the step matrices cached per
step size) in ``channels.ChannelController`` (``fmus/maglev_fmu_channels.py``). The voltage has direct feedthrough from the
acceleration only (D = [k1, 0]). Variables: docs/interface.md.

The model module is imported from this file's own folder (``resources/`` inside the FMU),
under a module name that no other maglev FMU uses (pythonfmu issue 228); so are the support
and channels modules, which fmus/build.py ships as ``maglev_controller_fmu_support`` and
``maglev_controller_fmu_channels`` (the imports below are rewritten in the staged copy).
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import fmus.maglev_fmu_channels as channels  # noqa: E402 - in the FMU: maglev_controller_fmu_channels (fmus/build.py)
import fmus.maglev_fmu_support as support  # noqa: E402 - in the FMU: maglev_controller_fmu_support (fmus/build.py)

support.handle_rerun(globals(), locals())  # pythonfmu runs this file again at every instantiation

# the model module: inside an FMU imported from a stable copy, where numba finds the compiled
# kernels again wherever the FMU was unpacked (support.import_model)
model = support.import_model("maglev_controller_model", Path(__file__).resolve().parent)

PARAM_TEXT = {
    "k": ("", "gain of Eq. 26 (Table 1)"),
    "T": ("s", "estimator time constant (Table 1)"),
    "V": ("", "estimator coefficient (Table 1)"),
}


class MaglevController(channels.ChannelController):
    """Eight UTM-01 channels: measured (acc, gap) of each circuit in, voltage deviation out."""

    description = "UTM-01 levitation controller, one channel per magnet circuit (Table 1 of Min, Lee and Kim; docs/equations.md)"
    PARAMS = model.ControllerParams
    N_STATES = model.N_ESTIMATOR
    FEEDTHROUGH = ("acc",)  # D = [k1, 0]

    def matrices(self, p: model.ControllerParams) -> model.StateSpace:
        return model.utm01_matrices(p)

    def parameter_text(self, name: str) -> tuple[str, str]:
        unit, text = PARAM_TEXT[name[0]]
        return unit, f"{name}: {text}"
