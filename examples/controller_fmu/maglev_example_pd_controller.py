"""A levitation controller FMU written with pythonfmu: the worked example of docs/own_controller.md.

Eight channels, one per magnet circuit (numbered from the rear). Channel c measures the
absolute acceleration ``acc[c]`` [m/s2, down +] and the air-gap deviation ``gap[c]`` [m,
+ = larger gap] of its sensor and commands the voltage deviation ``voltage[c]`` [V]:

    v = kp g + kd gdot_f + ka a,      gdot_f = (g - x_f) / Tf,      x_f' = (g - x_f) / Tf

a PD law on the gap with a first-order filtered differentiator, plus acceleration feedback
(damping the magnet's unstable gap stiffness needs the gap rate; the acceleration makes it
act early). Every term pushes the same way: a gap that opens, grows or a magnet that falls
away asks for more voltage. At rest (all inputs 0, x_f = 0) the voltage is 0.

It has only the required interface (``acc``, ``gap`` in, ``voltage`` out), plain Python, and
nothing from the maglev project, so the FMU runs wherever pythonfmu FMUs run. Two things
``maglev controller build`` reads from the class: ``units`` (of its own parameters; the
contract's variables get theirs by name) and ``output_dependencies()`` (``voltage[c]``
depends directly on ``acc[c]`` and ``gap[c]``: the voltage getter uses the inputs as they
stand, so the master sets them before it reads the voltage).

    maglev controller build examples/controller_fmu/maglev_example_pd_controller.py --out build/mine
    maglev controller check build/mine/MaglevExamplePdController.fmu
    maglev scorecard build/mine/MaglevExamplePdController.fmu --out results/scorecard

(``examples/own_controller.py`` does all of it from Python.) The module's name is unique
among the FMUs a process loads (pythonfmu loads two FMUs whose modules share a name only once).
"""

from __future__ import annotations

import math

from pythonfmu import Fmi2Causality, Fmi2Slave, Fmi2Variability, Real

N_CHANNELS = 8


class MaglevExamplePdController(Fmi2Slave):
    """Eight PD + acceleration channels: (acc, gap) of each circuit in, voltage deviation out."""

    author = "maglev-cosim example"
    description = "PD + acceleration levitation controller, 8 channels (maglev-cosim worked example)"
    # units of the parameters, declared by `maglev controller build` (names of fmus/build.py UNITS)
    units = {"kp": "V/m", "kd": "V.s/m", "ka": "V.s2/m", "Tf": "s"}

    def __init__(self, **kwargs) -> None:
        super().__init__(**kwargs)
        self.kp = 20000.0  # V/m on the gap deviation
        self.kd = 1000.0  # V.s/m on the filtered gap rate
        self.ka = 10.0  # V.s2/m on the acceleration
        self.Tf = 0.002  # s, time constant of the differentiator's filter
        texts = {
            "kp": "gain on the gap deviation",
            "kd": "gain on the filtered gap rate",
            "ka": "gain on the sensor acceleration",
            "Tf": "time constant of the gap differentiator's filter (> 0)",
        }
        for name, text in texts.items():
            parameter = Real(name, causality=Fmi2Causality.parameter, variability=Fmi2Variability.fixed, description=text)
            self.register_variable(parameter)
        self.acc = [0.0] * N_CHANNELS  # the inputs as last set
        self.gap = [0.0] * N_CHANNELS
        self.x_f = [0.0] * N_CHANNELS  # the filtered gap of each channel [m] (the state)
        for c in range(N_CHANNELS):
            self.register_variable(
                Real(
                    f"acc[{c + 1}]",
                    causality=Fmi2Causality.input,
                    description=f"absolute acceleration of sensor {c + 1}, down +",
                    getter=lambda c=c: self.acc[c],
                    setter=lambda value, c=c: self.acc.__setitem__(c, value),
                )
            )
            self.register_variable(
                Real(
                    f"gap[{c + 1}]",
                    causality=Fmi2Causality.input,
                    description=f"air-gap deviation at sensor {c + 1}",
                    getter=lambda c=c: self.gap[c],
                    setter=lambda value, c=c: self.gap.__setitem__(c, value),
                )
            )
            self.register_variable(
                Real(
                    f"voltage[{c + 1}]",
                    causality=Fmi2Causality.output,
                    description=f"voltage deviation commanded to circuit {c + 1}",
                    getter=lambda c=c: self.voltage(c),
                )
            )

    def voltage(self, c: int) -> float:
        """The voltage deviation of channel ``c`` (0-based) with the inputs as they stand."""
        g = self.gap[c]
        return self.kp * g + self.kd * (g - self.x_f[c]) / self.Tf + self.ka * self.acc[c]

    def output_dependencies(self) -> dict[str, list[str]]:
        """voltage[c] depends directly on acc[c] and gap[c] (read by `maglev controller build`)."""
        return {f"voltage[{c}]": [f"acc[{c}]", f"gap[{c}]"] for c in range(1, N_CHANNELS + 1)}

    def exit_initialization_mode(self) -> None:
        if not (self.Tf > 0 and all(math.isfinite(v) for v in (self.kp, self.kd, self.ka, self.Tf))):
            raise ValueError(f"bad parameters: kp = {self.kp}, kd = {self.kd}, ka = {self.ka}, Tf = {self.Tf} (Tf > 0)")

    def do_step(self, current_time: float, step_size: float) -> bool:
        # the filter, advanced exactly for the gap held at its value over the step
        decay = math.exp(-step_size / self.Tf)
        for c in range(N_CHANNELS):
            self.x_f[c] = self.gap[c] + (self.x_f[c] - self.gap[c]) * decay
        return True
