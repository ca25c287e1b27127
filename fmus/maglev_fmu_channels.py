"""The controller FMUs' eight linear channels: their algebra and the ``ChannelController`` base.

Each channel is ``x' = A x + B y``, ``dv = C x + D y`` with ``y = (acc, gap)`` (a
:class:`StateSpace`); the UTM-01 and PID model modules build their matrices and import the
algebra from here, and their FMU wrappers subclass :class:`ChannelController`, which differ
only in their parameters and matrices. Shipped in each controller FMU as
``resources/<fmu>_fmu_channels.py`` (fmus/build.py rewrites the ``fmus.maglev_fmu_channels``
and ``fmus.maglev_fmu_support`` import lines, as for the support module).

Only the standard library, numpy and pythonfmu at import time (``discretise`` imports scipy
when called).
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import asdict
from typing import Any, NamedTuple

import numpy as np

import fmus.maglev_fmu_support as support


# --- linear controller channels (used by both controller model modules) ------------------------
class StateSpace(NamedTuple):
    """One controller channel: x' = A x + B y, dv = C x + D y, y = (a, g)."""

    A: np.ndarray  # (n, n)
    B: np.ndarray  # (n, 2)
    C: np.ndarray  # (n,)
    D: np.ndarray  # (2,)


def channel_parameter_problems(values: dict[str, float], time_constants: tuple[str, ...], gains_reason: str = "") -> list[str]:
    """A readable message for every impossible controller parameter (empty when all are fine).

    Every value must be finite, the ``time_constants`` > 0 s, and, if ``gains_reason`` is
    given, every other value >= 0 (the message gives that reason).
    """
    problems = []
    for name, value in values.items():
        if not np.isfinite(value):
            problems.append(f"{name} = {value!r} must be finite")
        elif name in time_constants:
            if value <= 0:
                problems.append(f"{name} = {value!r} is a time constant and must be > 0 s")
        elif gains_reason and value < 0:
            problems.append(f"{name} = {value!r} must be >= 0 ({gains_reason})")
    return problems


def measurements(acc: np.ndarray, gap: np.ndarray) -> np.ndarray:
    """Stack the measured (acceleration, gap) of the channels into y of shape (channels, 2)."""
    y = np.empty((*np.shape(acc), 2))  # = np.stack((acc, gap), axis=-1), with less call overhead
    y[..., 0] = acc
    y[..., 1] = gap
    return y


def voltage(x: np.ndarray, y: np.ndarray, ss: StateSpace) -> np.ndarray:
    """Voltage deviation of each channel [V]; ``x`` (channels, n), ``y`` (channels, 2)."""
    return x @ ss.C + y @ ss.D


def derivatives(x: np.ndarray, y: np.ndarray, ss: StateSpace) -> np.ndarray:
    """State rates (channels, n) for states ``x`` (channels, n) and measurements ``y`` (channels, 2)."""
    return x @ ss.A.T + y @ ss.B.T


def voltage_and_derivative(
    x: np.ndarray, acc: np.ndarray, gap: np.ndarray, acc_rate: np.ndarray, gap_rate: np.ndarray, fused: tuple
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`voltage` and its time derivative ``C (A x + B y) + D ydot`` of every channel;
    ``fused = (M, D, CB)`` with ``M = [C, A^T C]`` (n, 2) and ``CB = B^T C`` (2,), so that both
    take one matrix product. Plain numpy: a kernel here would be compiled again in every
    folder an FMU is unpacked to (only the model modules get a stable copy)."""
    M, D, CB = fused
    xv = x @ M
    v = xv[:, 0] + acc * D[0] + gap * D[1]
    return v, xv[:, 1] + acc * CB[0] + gap * CB[1] + acc_rate * D[0] + gap_rate * D[1]


class Discretised(NamedTuple):
    """Exact discretisation over a step h with inputs linear in time (first-order hold).

    x(h) = Phi x(0) + Gamma0 y(0) + Gamma1 ydot, exact for y(t) = y(0) + ydot t.
    """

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
    # Augmented state (x, y, ydot) with y' = ydot, ydot' = 0: exp(M h) maps it over h.
    return Discretised(e[:n, :n], e[:n, n : n + m], e[:n, n + m :])


def advance(x: np.ndarray, y: np.ndarray, ydot: np.ndarray, disc: Discretised) -> np.ndarray:
    """New states (channels, n) after one step of ``disc`` with measurements ``y + ydot * tau``."""
    return x @ disc.Phi.T + y @ disc.Gamma0.T + ydot @ disc.Gamma1.T


# --- eight linear controller channels ------------------------------------------------------------
CONTROLLER_INPUTS = (  # (name, unit, description, the input it is the rate of)
    ("acc", "m/s2", "absolute sensor acceleration, down +", ""),
    ("gap", "m", "sensor air gap deviation", ""),
    ("acc_rate", "m/s3", "time rate of acc: acc follows acc + acc_rate*(t - t_set) until set again (0: held)", "acc"),
    ("gap_rate", "m/s", "time rate of gap: gap follows gap + gap_rate*(t - t_set) until set again (0: held)", "gap"),
)


class ChannelController(support.MaglevSlave):
    """Eight linear channels: measured (acc, gap) of each circuit in, voltage deviation out.

    Each doStep advances the channels exactly for measurements linear in time
    (``acc + acc_rate*tau``, ``gap + gap_rate*tau``; rates default to 0, i.e. held inputs),
    with the step matrices cached per step size. Outputs: ``voltage = C x + D y`` and its
    rate ``voltage_rate = C (A x + B y) + D ydot``, with the measurements as they stand at
    the current time (extrapolated with their rates since they were set). A subclass sets ``PARAMS`` (the model's
    parameter dataclass, which raises ValueError listing every impossible value),
    ``N_STATES`` (states per channel) and ``FEEDTHROUGH`` (the inputs with a nonzero column
    of D), and defines :meth:`matrices` and :meth:`parameter_text`.
    """

    N_CHANNELS = 8
    CACHE_SIZE = 8  # step sizes whose exact step matrices are kept (a master rarely uses more)
    REQUIRED_MODULES = ("scipy.linalg",)  # discretise's matrix exponential, at the first step or voltage_rate
    PARAMS: type
    N_STATES: int
    FEEDTHROUGH: tuple[str, ...]

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        n = self.N_CHANNELS
        self._par = asdict(self.PARAMS())
        self._ss: StateSpace | None = None
        self._fused_matrices: tuple | None = None
        self._acc_gap: tuple[np.ndarray, np.ndarray] | None = None  # the measurements now (cached)
        self._steps: OrderedDict[float, Discretised] = OrderedDict()
        self._u = {name: np.zeros(n) for name, _, _, _ in CONTROLLER_INPUTS}
        self._x = np.zeros((n, self.N_STATES))
        for name in list(self._par):
            self.add_parameter(name, *self.parameter_text(name))
        self.add_rate_outputs_parameter()
        for name, unit, text, rate_of in CONTROLLER_INPUTS:
            self.add_input_array(name, n, unit, text, item=", channel {}", rate_of=rate_of)
        self.add_output_array("voltage", n, "V", "voltage deviation commanded to circuit", item=" {}")
        self.add_output_array("voltage_rate", n, "V/s", "time rate of voltage, circuit", item=" {}")
        self.load_start_values()

    def matrices(self, p: Any) -> StateSpace:
        """The channel's matrices for parameters ``p`` (an instance of ``PARAMS``)."""
        raise NotImplementedError

    def parameter_text(self, name: str) -> tuple[str, str]:
        """(unit, description) of parameter ``name``."""
        raise NotImplementedError

    def parameters_changed(self) -> None:
        self._ss = self._out = self._fused_matrices = self._acc_gap = None
        self._steps.clear()  # step matrices depend on the parameters

    def inputs_changed(self, keys: set[str] | None = None) -> None:
        self._out = self._acc_gap = None

    def _input_array(self, key: str) -> np.ndarray:
        return self._u[key]

    def _params(self) -> Any:
        return self.PARAMS(**{k: float(v) for k, v in self._par.items() if k != "rate_outputs"})

    def _parameter_problems(self) -> list[str]:
        try:
            self._params()
        except ValueError as exc:
            return str(exc).split("; ")
        return []

    def state_space(self) -> StateSpace:
        """The channel's matrices from the FMU parameters (raises ValueError if impossible)."""
        if self._ss is None:
            self._ss = self.matrices(self._params())
        return self._ss

    def _step_matrices(self, h: float) -> Discretised:
        """Exact step matrices for step ``h`` [s], computed once per step size."""
        if h in self._steps:
            self._steps.move_to_end(h)
        else:
            self._steps[h] = discretise(self.state_space(), h)
            if len(self._steps) > self.CACHE_SIZE:
                self._steps.popitem(last=False)
        return self._steps[h]

    def _measured(self) -> tuple[np.ndarray, np.ndarray]:
        """``(y, ydot)`` (channels, 2): the measurements at the current time and their rates."""
        return measurements(*self._measured_now()), measurements(self._u["acc_rate"], self._u["gap_rate"])

    def _measured_now(self) -> tuple[np.ndarray, np.ndarray]:
        """``(acc, gap)`` (channels,) at the current time (cached with the outputs)."""
        if self._acc_gap is None:
            self._acc_gap = (self.effective_input("acc"), self.effective_input("gap"))
        return self._acc_gap

    def _outputs(self) -> dict[str, np.ndarray]:
        """Both outputs (cached until the next input, step, state or parameter change)."""
        if self._out is None:
            self._out = {"voltage": self._voltage_now()}
        if "voltage_rate" not in self._out:
            self._out["voltage_rate"] = self._voltage_rate(self._out["voltage"])
        return self._out

    def _flat_outputs(self, plan: np.ndarray | None = None) -> np.ndarray:
        """The batched getReal's vector: ``voltage_rate`` (a lookahead or a derivative) is
        computed only when ``plan`` reads it; our master's schemes read only the voltage."""
        if plan is not None and not self._reads_outputs(plan, ("voltage_rate",)):
            if self._out is None:
                self._out = {"voltage": self._voltage_now()}
            return self._out["voltage"]
        return super()._flat_outputs(plan)

    def _voltage_now(self) -> np.ndarray:
        return voltage(self._x, measurements(*self._measured_now()), self.state_space())

    def _voltage_rate(self, v: np.ndarray) -> np.ndarray:
        """``voltage_rate`` of the voltage ``v`` now: the secant over the step ahead (as doStep
        will take it if nothing changes), or the derivative ``C (A x + B y) + D ydot``
        (parameter rate_outputs)."""
        if self.secant_rates():
            ss, h = self.state_space(), self._step_hint
            y, ydot = self._measured()
            return (voltage(advance(self._x, y, ydot, self._step_matrices(h)), y + ydot * h, ss) - v) / h
        return voltage_and_derivative(self._x, *self._measured_now(), self._u["acc_rate"], self._u["gap_rate"], self._fused())[1]

    def _fused(self) -> tuple:
        """``(M, D, CB)`` of :func:`voltage_and_derivative` (cached with the state space)."""
        if self._fused_matrices is None:
            ss = self.state_space()
            C = np.asarray(ss.C, dtype=float)
            M = np.ascontiguousarray(np.column_stack((C, ss.A.T @ C)))
            self._fused_matrices = (M, np.asarray(ss.D, dtype=float), ss.B.T @ C)
        return self._fused_matrices

    def do_step(self, current_time: float, step_size: float) -> bool:
        y, ydot = self._measured()
        x = advance(self._x, y, ydot, self._step_matrices(step_size))
        if not np.all(np.isfinite(x)):
            self.log_error(f"t = {current_time + step_size:.6f} s: controller state became non-finite")
            return False
        self._x, self._t, self._out, self._acc_gap = x, current_time + step_size, None, None
        self._step_hint = step_size
        return True

    def _state_arrays(self) -> dict[str, np.ndarray]:
        return {"x": self._x, **self._u}

    def _restore_arrays(self, arrays: dict[str, np.ndarray]) -> None:
        self._x = arrays.pop("x")
        self._u = arrays
        self._out = self._acc_gap = None

    def output_dependencies(self) -> dict[str, list[str]]:
        """voltage[c] = C x + D y: it depends directly on the ``FEEDTHROUGH`` inputs of channel c;
        voltage_rate[c], the secant of the channel's lookahead, on all four inputs of channel c."""
        deps = {}
        for i in range(self.N_CHANNELS):
            c = i + 1
            deps[f"voltage[{c}]"] = [f"{name}[{c}]" for name in self.FEEDTHROUGH]
            deps[f"voltage_rate[{c}]"] = [f"{name}[{c}]" for name, _, _, _ in CONTROLLER_INPUTS]
        return deps
