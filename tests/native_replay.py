"""Record what a co-simulation sends each FMU, and replay it to two FMUs of one unit side by side.

One physics, two forms: the native FMUs (C) and the Python FMUs must give the same outputs for
the same inputs. :func:`record` runs a scenario with our master and keeps, per unit, every FMI
call it made after initialisation (setReal with its values, getReal, doStep, FMU state get and
set) and the parameters it set; :func:`replay` makes the same calls, in the same order, to a
Python FMU and a native FMU of that unit and reads every output of both after each call that
can change them, so that each output is compared at every communication point, not only the
ones the master read.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from orchestrator.fmu_unit import FmuUnit, unpack_fmu


@dataclass
class UnitRecord:
    """What the master did to one unit: its parameters and its calls, in order."""

    parameters: dict[str, Any]
    calls: list[tuple] = field(
        default_factory=list
    )  # ("set", refs, values) | ("get", refs) | ("step", t, h) | ("state", "get"/"set")


@contextlib.contextmanager
def recording() -> Iterator[dict[str, UnitRecord]]:
    """While active, every FmuUnit started records its calls into the dict (unit name -> record)."""
    records: dict[str, UnitRecord] = {}
    start, get_state, set_state = FmuUnit.start, FmuUnit.get_state, FmuUnit.set_state

    def recording_start(self: FmuUnit, t0: float) -> None:
        start(self, t0)
        rec = records[self.name] = UnitRecord(dict(self.parameters))
        get_real, set_real, step = self._get_real, self._set_real, self._step

        def rec_get(c: Any, vr: Any, n: int, values: Any) -> int:
            rec.calls.append(("get", list(vr[:n])))
            return get_real(c, vr, n, values)

        def rec_set(c: Any, vr: Any, n: int, values: Any) -> int:
            rec.calls.append(("set", list(vr[:n]), list(values[:n])))
            return set_real(c, vr, n, values)

        def rec_step(c: Any, t: float, h: float, flag: int) -> int:
            rec.calls.append(("step", t, h))
            return step(c, t, h, flag)

        self._get_real, self._set_real, self._step = rec_get, rec_set, rec_step

    def recording_get_state(self: FmuUnit) -> Any:
        records[self.name].calls.append(("state", "get"))
        return get_state(self)

    def recording_set_state(self: FmuUnit, state: Any) -> None:
        records[self.name].calls.append(("state", "set"))
        set_state(self, state)

    FmuUnit.start, FmuUnit.get_state, FmuUnit.set_state = recording_start, recording_get_state, recording_set_state
    try:
        yield records
    finally:
        FmuUnit.start, FmuUnit.get_state, FmuUnit.set_state = start, get_state, set_state


class Twin:
    """One FMU instance driven by raw fmpy calls (no caching master in between)."""

    def __init__(self, path: Path, parameters: dict[str, Any], name: str, messages: list[str] | None = None) -> None:
        from fmpy import read_model_description
        from fmpy.fmi2 import FMU2Slave

        self.md = read_model_description(str(path))
        self.variables = {v.name: v for v in self.md.modelVariables}
        self.messages: list[str] = (
            [] if messages is None else messages
        )  # what the FMU logged (a list given: also if __init__ fails)
        self.slave = FMU2Slave(
            guid=self.md.guid,
            unzipDirectory=unpack_fmu(path),
            modelIdentifier=self.md.coSimulation.modelIdentifier,
            instanceName=name,
        )
        self.slave.instantiate(loggingOn=False, callbacks=self._callbacks())
        self.slave.setupExperiment(startTime=0.0)
        self.slave.enterInitializationMode()
        for key, value in parameters.items():
            v = self.variables[key]
            setter = {"Real": "setReal", "Integer": "setInteger", "Boolean": "setBoolean", "String": "setString"}[v.type]
            self.slave.__getattribute__(setter)([v.valueReference], [value])
        self.slave.exitInitializationMode()
        self.outputs = [v for v in self.md.modelVariables if v.causality == "output"]
        self.output_refs = [v.valueReference for v in self.outputs]
        self.state: Any = None

    def _callbacks(self) -> Any:
        from fmpy.fmi2 import fmi2CallbackFunctions, fmi2CallbackLoggerTYPE

        callbacks = fmi2CallbackFunctions()
        self._logger = fmi2CallbackLoggerTYPE(lambda env, name, status, cat, msg: self.messages.append(msg.decode()))
        callbacks.logger = self._logger
        return callbacks

    def all_outputs(self) -> np.ndarray:
        return np.array(self.slave.getReal(self.output_refs))

    def do(self, call: tuple) -> Any:
        """Make one recorded call; returns what it returns (values read, step status)."""
        kind = call[0]
        if kind == "set":
            self.slave.setReal(call[1], call[2])
        elif kind == "get":
            return np.array(self.slave.getReal(call[1]))
        elif kind == "step":  # the library's own function: fmpy's wrapper raises on a discarded step
            return self.slave.dll.fmi2DoStep(self.slave.component, call[1], call[2], 1)
        elif call[1] == "get":
            if self.state is not None:
                self.slave.freeFMUstate(self.state)
            self.state = self.slave.getFMUstate()
        else:
            self.slave.setFMUstate(self.state)
        return None

    def free(self) -> None:
        if self.state is not None:
            self.slave.freeFMUstate(self.state)
        self.slave.terminate()
        self.slave.freeInstance()


@dataclass
class ReplayResult:
    names: list[str]  # the outputs compared
    python: np.ndarray  # (points, outputs): every output of the Python FMU after each call that changed them
    native: np.ndarray
    read_differences: float  # the largest difference of a value the master read, relative to that output's peak
    steps: int
    failed_steps: tuple[list[int], list[int]]  # the steps whose doStep failed (python, native)
    messages: tuple[list[str], list[str]]

    def worst(self) -> tuple[str, float]:
        """The output that differs most, relative to its peak over the replay, and by how much."""
        peak = np.max(np.abs(self.python), axis=0)
        rel = np.max(np.abs(self.native - self.python), axis=0) / np.where(peak > 0, peak, 1.0)
        k = int(np.argmax(rel))
        return self.names[k], float(rel[k])


def replay(
    record: UnitRecord, python_fmu: Path, native_fmu: Path, name: str, max_steps: int | None = None, steps_on: int = 0
) -> ReplayResult:
    """Make the recorded calls to both FMUs (up to ``max_steps`` doSteps); compare every value
    read and every output. ``steps_on``: then up to that many more steps with the inputs left
    as they are, until one fails (how a run that the master stopped would have gone on)."""
    a, b = Twin(python_fmu, record.parameters, name), Twin(native_fmu, record.parameters, name)
    try:
        names = [v.name for v in a.outputs]
        rows_a, rows_b, reads = [a.all_outputs()], [b.all_outputs()], []
        failed: tuple[list[int], list[int]] = ([], [])
        steps = 0
        for call in record.calls:
            if call[0] == "step" and steps == max_steps:
                break
            ra, rb = a.do(call), b.do(call)
            if call[0] == "get":
                reads.append((call[1], ra, rb))
            elif call[0] == "step":
                if ra != 0:
                    failed[0].append(steps)
                if rb != 0:
                    failed[1].append(steps)
                steps += 1
            if call[0] in ("set", "step") or call == ("state", "set"):
                rows_a.append(a.all_outputs())
                rows_b.append(b.all_outputs())
        last = [c for c in record.calls if c[0] == "step"][-1]
        for k in range(steps_on if steps != max_steps else 0):
            call = ("step", last[1] + (k + 1) * last[2], last[2])
            ra, rb = a.do(call), b.do(call)
            if ra != 0:
                failed[0].append(steps)
            if rb != 0:
                failed[1].append(steps)
            steps += 1
            if ra != 0 or rb != 0:
                break
            rows_a.append(a.all_outputs())
            rows_b.append(b.all_outputs())
        python, native = np.array(rows_a), np.array(rows_b)
        peak = dict(zip(a.output_refs, np.max(np.abs(python), axis=0)))
        worst_read = 0.0
        for refs, ra, rb in reads:
            scale = np.array([peak.get(r, max(abs(x), 1.0)) or 1.0 for r, x in zip(refs, ra)])
            worst_read = max(worst_read, float(np.max(np.abs(ra - rb) / scale)))
        return ReplayResult(names, python, native, worst_read, steps, failed, (a.messages, b.messages))
    finally:
        a.free()
        b.free()
