"""A controller FMU for tests: zero voltage, and an exception in doStep from t >= fail_at.

It has the controller interface of docs/interface.md (acc[1..8], gap[1..8] in,
voltage[1..8] out) so the master accepts it, and then fails mid-run.
"""

from pythonfmu import Fmi2Causality, Fmi2Slave, Real


class MaglevFaultyController(Fmi2Slave):
    description = "test controller that fails mid-run"

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.fail_at = 0.01
        self.register_variable(Real("fail_at", causality=Fmi2Causality.parameter, variability="fixed"))
        for i in range(1, 9):
            setattr(self, f"acc_{i}", 0.0)
            setattr(self, f"gap_{i}", 0.0)
            setattr(self, f"voltage_{i}", 0.0)
            self.register_variable(
                Real(
                    f"acc[{i}]",
                    causality=Fmi2Causality.input,
                    getter=lambda i=i: getattr(self, f"acc_{i}"),
                    setter=lambda v, i=i: setattr(self, f"acc_{i}", v),
                )
            )
            self.register_variable(
                Real(
                    f"gap[{i}]",
                    causality=Fmi2Causality.input,
                    getter=lambda i=i: getattr(self, f"gap_{i}"),
                    setter=lambda v, i=i: setattr(self, f"gap_{i}", v),
                )
            )
            self.register_variable(
                Real(f"voltage[{i}]", causality=Fmi2Causality.output, getter=lambda i=i: getattr(self, f"voltage_{i}"))
            )

    def do_step(self, current_time, step_size):
        if current_time >= self.fail_at:
            raise RuntimeError(f"faulty controller: simulated failure at t = {current_time}")
        return True
