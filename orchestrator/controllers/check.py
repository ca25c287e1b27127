"""``maglev controller check FMU``: is a controller FMU, made by any tool, fit to levitate our vehicle?

The checks, in order (each a line of the verdict: pass, warn or fail):

1. **FMU**: a readable FMI 2.0 co-simulation FMU with a binary this machine loads
   (``binaries/<platform>/<modelIdentifier>.so``); whether it can get and set its state.
2. **interface**: names, causality and types of the contract
   (:mod:`~orchestrator.controllers.contract`): ``acc[1..8]``, ``gap[1..8]`` inputs,
   ``voltage[1..8]`` outputs, Real; which optional rate ports it has.
3. **units**: the declared units are the contract's SI units (mm, km/h, ... fail; none: warn).
4. **dependencies**: the outputs' declared direct dependencies (``ModelStructure``) against
   the measured ones: each input is perturbed at one point and the outputs that move within
   the communication point are feedthroughs. A measured one that is not declared fails (the
   master orders the exchange by the declaration and would read a stale voltage); declaring
   more, or nothing (= every input), is conservative: a warning when nothing is declared.
5. **equilibrium**: the FMU with our vehicle on a rigid, smooth rail (its surface held at 0)
   for :data:`SMOKE_DURATION_S`: every gap stays within :data:`REST_TOLERANCE_M`.
6. **1 mm gap step**: the rail under every magnet and sensor moved up 1 mm at t = 0 (every
   gap opens by 1 mm): no magnet touches the rail and every gap settles within
   :data:`SETTLE_BAND` of the step and stays there; the settling time, overshoot and peak
   voltage are reported.

With parameters to set (``--parameter``), their names and types are checked after 3, and
the FMU must initialise with them. Problems up to 4 are the ones the master refuses or runs
wrongly (exit 2); a failed closed-loop test is a controller that does not levitate the
vehicle (exit 3). Every other command that runs a controller FMU (run, compare, sweep,
stability, scorecard, export-ssp) refuses it for the problems up to 4 with the same words
(:func:`usable_problems`, exit 2).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from orchestrator.controllers.contract import N_CHANNELS, PORTS, binary_problem, interface_problems, state_problem
from orchestrator.scenario import Scenario

PASS, WARN, FAIL = "pass", "warn", "fail"
SMOKE_DURATION_S = 1.5  # simulated time of each closed-loop test
STEP_M = 1e-3  # the gap step
REST_TOLERANCE_M = 1e-6  # equilibrium: every |gap deviation| below this (0.1 % of the step)
SETTLE_BAND = 0.1  # settled: every |gap deviation| within 10 % of the step ...
SETTLE_BY_S = 1.0  # ... from this time on at the latest
# the perturbations of the dependency probe (SI), per input port; the probe point is small and nonzero
PROBE_POINT = {"acc": 0.05, "gap": 1e-4, "acc_rate": 0.5, "gap_rate": 1e-3}
PROBE_STEP = {"acc": 0.5, "gap": 5e-4, "acc_rate": 5.0, "gap_rate": 1e-2}


@dataclass
class CheckItem:
    """One line of the verdict."""

    name: str
    verdict: str  # PASS, WARN or FAIL
    text: str
    details: list[str] = field(default_factory=list)


@dataclass
class CheckReport:
    """The checks of one controller FMU, and what they found."""

    fmu: Path
    items: list[CheckItem] = field(default_factory=list)
    measured: dict[str, Any] = field(default_factory=dict)  # numbers of the closed-loop tests

    def add(self, name: str, verdict: str, text: str, details: list[str] | None = None) -> CheckItem:
        item = CheckItem(name, verdict, text, list(details or []))
        self.items.append(item)
        return item

    @property
    def verdict(self) -> str:
        """``fail`` if any check failed, else ``warn`` if any warned, else ``pass``."""
        verdicts = {item.verdict for item in self.items}
        return FAIL if FAIL in verdicts else WARN if WARN in verdicts else PASS

    @property
    def exit_code(self) -> int:
        """0 usable (warnings allowed), 2 the interface is wrong, 3 it does not levitate the vehicle."""
        failed = {item.name for item in self.items if item.verdict == FAIL}
        if failed & {"FMU", "interface", "units", "parameters", "initialisation", "dependencies"}:
            return 2
        return 3 if failed else 0

    def text(self) -> str:
        """The readable verdict, one line per check (details indented below it)."""
        lines = [f"{self.fmu.name}:"]
        for item in self.items:
            lines.append(f"  {item.verdict.upper():4s}  {item.name:14s} {item.text}")
            lines += [f"{'':22s}{d}" for d in item.details]
        warnings = sum(item.verdict == WARN for item in self.items)
        if self.verdict == FAIL:
            summary = "NOT USABLE: " + ", ".join(item.name for item in self.items if item.verdict == FAIL) + " failed"
        else:
            summary = "usable as the levitation controller" + (f" ({warnings} warning{'s' * (warnings > 1)})" if warnings else "")
        lines.append(f"verdict: {summary}")
        return "\n".join(lines)

    def to_dict(self) -> dict[str, Any]:
        return {
            "fmu": str(self.fmu),
            "verdict": self.verdict,
            "checks": [item.__dict__ for item in self.items],
            "measured": self.measured,
        }


def check_controller(fmu: str | os.PathLike, parameters: dict[str, Any] | None = None) -> CheckReport:
    """Run every check on the controller FMU at ``fmu`` (with ``parameters`` set on it, as
    ``[cosim.controller_parameters]`` would) and return the report. Stops after the first
    check that makes the later ones meaningless (an unreadable FMU, a wrong interface)."""
    path = Path(fmu)
    report = CheckReport(path)
    md, problems = file_problems(path)
    if problems:
        report.add("FMU", FAIL, problems[0], problems[1:])
        return report
    from orchestrator.controllers.choice import fmu_sha256

    rollback = "can" if md.coSimulation.canGetAndSetFMUstate else "cannot"
    report.add(
        "FMU",
        PASS,
        f"FMI 2.0 co-simulation, {md.modelName}, GUID {md.guid}, sha256 {fmu_sha256(path)[:16]}",
        [f"{rollback} get and set its state (corrector passes, [cosim] iterations)"],
    )
    interface = interface_problems(md)
    names = [p for p in interface.problems if "unit" not in p]
    units = [p for p in interface.problems if "unit" in p]
    present = [name for name, has in interface.optional.items() if has]
    absent = [name for name, has in interface.optional.items() if not has]
    optional = f"optional: {', '.join(present) or 'none'} present" + (f", {', '.join(absent)} absent" if absent else "")
    required = "acc[1..8], gap[1..8] inputs, voltage[1..8] outputs, Real"
    report.add("interface", FAIL if names else PASS, required if not names else "not the contract", names or [optional])
    unit_warnings = [w for w in interface.warnings if "unit" in w]
    other_warnings = [w for w in interface.warnings if "unit" not in w]
    if units:
        report.add("units", FAIL, "not the contract's SI units", units)
    else:
        report.add("units", WARN if unit_warnings else PASS, "SI, as the contract" if not unit_warnings else "", unit_warnings)
    if other_warnings:
        report.add("ports", WARN, "", other_warnings)
    if report.verdict == FAIL:
        return report
    if parameters:
        from orchestrator.controllers.choice import describe, fmu_parameters

        wrong = parameter_problems(path, parameters)
        if wrong:
            report.add("parameters", FAIL, f"its parameters: {describe(fmu_parameters(path))}", wrong)
            return report
        report.add("parameters", PASS, ", ".join(f"{k} = {v!r}" for k, v in parameters.items()))
    report.items.append(dependency_check(path, md, interface.optional, parameters or {}))
    if report.exit_code == 2:
        return report
    _check_closed_loop(report, path, parameters or {})
    return report


# --- the contract: what every command checks before it runs an FMU --------------------------------
def file_problems(path: Path) -> tuple[Any, list[str]]:
    """``(model description, problems)`` of the FMU file: readable, FMI 2.0 co-simulation, with a
    binary this machine loads (:func:`~orchestrator.controllers.contract.binary_problem`)."""
    from orchestrator.controllers.choice import fmu_description
    from orchestrator.scenario import ScenarioError

    if not path.is_file():
        return None, [f"no such FMU file ({path})"]
    try:
        md = fmu_description(path)
    except ScenarioError as exc:
        return None, [str(exc).split(": ", 1)[1]]  # without the key: "<name> is not a readable FMU: ..."
    if md.fmiVersion != "2.0" or md.coSimulation is None:
        kind = "co-simulation" if md.coSimulation else "model exchange only"
        return md, [f"an FMI 2.0 co-simulation FMU is needed (got FMI {md.fmiVersion}, {kind})"]
    problem = binary_problem(path, md)
    return md, [problem] if problem else []


def parameter_problems(path: Path, parameters: dict[str, Any]) -> list[str]:
    """The parameters to set that the FMU does not have, or not of that type, in the words of a
    scenario's ``[cosim.controller_parameters]`` check."""
    from orchestrator.controllers.choice import fmu_parameters, parameter_problem

    known = fmu_parameters(path)
    whose = f"the controller FMU {path.name}"
    return [p for name, value in parameters.items() if (p := parameter_problem(name, value, known, whose))]


_USABLE: dict[tuple[str, str, int], list[str]] = {}  # (sha256, parameters, iterations) -> problems


def usable_problems(path: Path, parameters: dict[str, Any] | None = None, iterations: int = 0) -> list[str]:
    """What makes the FMU at ``path`` unusable as the levitation controller of a co-simulation
    with ``parameters`` and ``iterations`` corrector passes: the checks of
    :func:`check_controller` up to the dependencies (the file, its binary, the interface and
    units, the parameters, state rollback, an undeclared feedthrough), in its words; empty if
    none. Checked once per FMU content, parameters and iterations."""
    import json

    from orchestrator.controllers.choice import fmu_sha256

    md, problems = file_problems(path)
    if problems:
        return problems
    parameters = dict(parameters or {})
    key = (fmu_sha256(path), json.dumps(parameters, sort_keys=True, default=str), iterations)
    if key not in _USABLE:
        interface = interface_problems(md)
        problems = interface.problems or parameter_problems(path, parameters)
        if not problems and (state := state_problem(md, iterations)):
            problems = [state]
        if not problems:
            item = dependency_check(path, md, interface.optional, parameters)
            problems = [f"{item.text}: {'; '.join(item.details)}" if item.details else item.text] if item.verdict == FAIL else []
        _USABLE[key] = problems
    return list(_USABLE[key])


# --- dependencies -------------------------------------------------------------------------------
def _declared(md: Any) -> dict[str, set[str] | None]:
    """Output name -> its declared direct dependencies among the inputs (None: not declared)."""
    out: dict[str, set[str] | None] = {}
    for unknown in md.outputs:
        deps = unknown.dependencies
        out[unknown.variable.name] = None if deps is None else {v.name for v in deps if v.causality == "input"}
    return out


def measure_dependencies(
    path: Path, inputs: list[str], outputs: list[str], parameters: dict[str, Any]
) -> dict[str, set[str]] | str:
    """Output name -> the inputs that move it within a communication point (at t = 0, after
    initialisation), by perturbing each input in turn; or the text of the error the FMU gave."""
    from orchestrator.fmu_unit import FmuUnit
    from orchestrator.system import UnitSpec

    unit = FmuUnit("controller", UnitSpec(path, dict(parameters)))
    try:
        try:
            unit.start(0.0)
        except Exception as exc:  # noqa: BLE001 - said as the initialisation's failure
            return f"initialisation failed: {type(exc).__name__}: {exc}"
        in_refs, out_refs = unit.refs(inputs), unit.refs(outputs)
        port = [name.split("[")[0] for name in inputs]
        base = np.array([PROBE_POINT.get(p, 0.0) for p in port])
        unit.set(in_refs, base)
        v0 = unit.get(out_refs)
        moved: dict[str, set[str]] = {name: set() for name in outputs}
        for i, name in enumerate(inputs):
            probe = base.copy()
            probe[i] += PROBE_STEP.get(port[i], 1.0)
            unit.set(in_refs, probe)
            v1 = unit.get(out_refs)
            for k in np.flatnonzero(np.abs(v1 - v0) > 1e-9 * (1.0 + np.abs(v0))):
                moved[outputs[k]].add(name)
        return moved
    except Exception as exc:  # noqa: BLE001 - an FMU that fails here fails the check, with its message
        return f"{type(exc).__name__}: {exc}"
    finally:
        unit.free()


def dependency_check(path: Path, md: Any, optional: dict[str, bool], parameters: dict) -> CheckItem:
    """The ``dependencies`` line of the verdict (or ``initialisation``, if the FMU does not
    initialise with ``parameters``): the declared direct dependencies against the measured ones."""
    ports = [p for p in PORTS if p.required or optional.get(p.name)]
    inputs = [n for p in ports if p.causality == "input" for n in p.names()]
    outputs = [n for p in ports if p.causality == "output" for n in p.names()]
    declared = _declared(md)
    measured = measure_dependencies(path, inputs, outputs, parameters)
    if isinstance(measured, str):
        if measured.startswith("initialisation"):
            given = ", ".join(f"{k} = {v!r}" for k, v in parameters.items())
            return CheckItem(
                "initialisation", FAIL, measured.split(": ", 1)[1] + (f" (parameters set: {given})" if given else "")
            )
        return CheckItem("dependencies", FAIL, f"the FMU failed when probed at t = 0: {measured}")
    missing, extra, undeclared = [], [], []
    for name in outputs:
        found = measured[name]
        d = declared.get(name)
        if d is None:
            undeclared.append(name)
            continue
        if found - d:
            missing.append(f"{name} moves with {', '.join(sorted(found - d))} but declares {', '.join(sorted(d)) or 'nothing'}")
        if d - found:
            extra.append(name)
    summary = f"measured: voltage[1] depends directly on {', '.join(sorted(measured['voltage[1]'])) or 'no input'}"
    if missing:
        return CheckItem(
            "dependencies",
            FAIL,
            "an undeclared feedthrough: the master orders the exchange by the declaration and would read a stale voltage",
            missing,
        )
    if undeclared:
        return CheckItem(
            "dependencies", WARN, f"{len(undeclared)} outputs declare no dependencies (= every input; conservative); {summary}"
        )
    note = f"; {len(extra)} declare more than measured (conservative)" if extra else ""
    return CheckItem("dependencies", PASS, f"declared and {summary}{note}")


# --- the closed-loop tests ----------------------------------------------------------------------
def smoke_scenario(controller_fmu: Path, parameters: dict[str, Any], duration_s: float = SMOKE_DURATION_S) -> Scenario:
    """Our vehicle with the controller FMU on a rigid, smooth track for ``duration_s`` (the
    guideway's surface is not connected in :func:`smoke_system`)."""
    speed_kmh = 100.0
    return Scenario(
        "controller_check",
        run={"speed_kmh": speed_kmh, "run_length_m": speed_kmh / 3.6 * duration_s, "allow_beyond_guideway": True},
        guideway={"rigid": True, "n_spans": 1},
        irregularity={"profile": "none"},
        cosim={"controller_fmu": str(Path(controller_fmu).resolve()), "controller_parameters": parameters or None},
    )


def smoke_system(scenario: Scenario, rail_offset_m: float):
    """The system of ``scenario`` with the vehicle's surface inputs held at ``-rail_offset_m``
    (the rail moved up: every gap opens by ``rail_offset_m`` at t = 0) instead of connected to
    the guideway."""
    from dataclasses import replace

    from orchestrator.system import N_CIRCUITS, N_MAGNETS, system_for_scenario

    system = system_for_scenario(scenario)
    vehicle = system.units["vehicle"]
    surface = {f"w_magnet[{k}]": -rail_offset_m for k in range(1, N_MAGNETS + 1)}
    surface.update({f"w_sensor[{c}]": -rail_offset_m for c in range(1, N_CIRCUITS + 1)})
    units = {**system.units, "vehicle": replace(vehicle, parameters={**vehicle.parameters, **surface})}
    connections = [c for c in system.connections if c.src_unit != "guideway"]
    return replace(system, units=units, connections=connections)


def _closed_loop(path: Path, parameters: dict, rail_offset_m: float):
    from orchestrator.master import run_cosim

    scenario = smoke_scenario(path, parameters)
    return run_cosim(scenario, progress=False, system=smoke_system(scenario, rail_offset_m))


def _stopped(result) -> str:
    d = result.divergence
    where = f", magnet {d.magnet}" if d.magnet else ""
    return f"diverged at t = {d.time_s:.3f} s ({d.reason}{where})"


def _check_closed_loop(report: CheckReport, path: Path, parameters: dict) -> None:
    try:
        rest = _closed_loop(path, parameters, 0.0)
    except Exception as exc:  # noqa: BLE001 - a controller that fails in the loop fails the check, with its message
        report.add("equilibrium", FAIL, f"the run failed: {exc}")
        return
    gap = np.abs(rest.channels["airgap"])
    worst, volts = float(np.nanmax(gap)), float(np.nanmax(np.abs(rest.channels["voltage"])))
    report.measured["rest"] = {"airgap_dev_max_m": worst, "voltage_dev_max_v": volts, "status": rest.status}
    if rest.status != "ok" or not worst <= REST_TOLERANCE_M:
        why = _stopped(rest) if rest.divergence else f"the gap drifts to {worst * 1e3:.4g} mm"
        report.add("equilibrium", FAIL, f"at rest on a smooth rail: {why} (allowed: {REST_TOLERANCE_M * 1e3:g} mm)")
    else:
        report.add(
            "equilibrium",
            PASS,
            f"holds at rest for {SMOKE_DURATION_S:g} s: |gap dev.| <= {worst * 1e3:.2g} mm, |voltage dev.| <= {volts:.2g} V",
        )
    step = _closed_loop(path, parameters, STEP_M)
    airgap = step.channels["airgap"]
    worst_t = np.nanmax(np.abs(airgap), axis=1)  # over the 16 magnets, per sample
    outside = np.flatnonzero(~(worst_t <= SETTLE_BAND * STEP_M))
    settled_at = float(step.time[outside[-1] + 1]) if len(outside) and outside[-1] + 1 < len(step.time) else None
    if not len(outside):
        settled_at = 0.0
    overshoot = max(0.0, -float(np.nanmin(airgap))) / STEP_M  # the gap closing past nominal, as a share of the step
    volts = float(np.nanmax(np.abs(step.channels["voltage"])))
    report.measured["step"] = {
        "status": step.status,
        "settling_time_s": settled_at,
        "overshoot": overshoot,
        "voltage_dev_max_v": volts,
        "current_dev_max_a": float(np.nanmax(np.abs(step.channels["current"]))),
    }
    if step.status != "ok":
        report.add("1 mm gap step", FAIL, f"every gap opened by 1 mm at t = 0: {_stopped(step)}")
    elif settled_at is None or settled_at > SETTLE_BY_S or not math.isfinite(settled_at):
        report.add(
            "1 mm gap step",
            FAIL,
            f"does not settle within {100 * SETTLE_BAND:g} % of the step by {SETTLE_BY_S:g} s "
            f"(|gap dev.| {float(worst_t[-1]) * 1e3:.3g} mm at the end)",
        )
    else:
        report.add(
            "1 mm gap step",
            PASS,
            f"settles to within {SETTLE_BAND * STEP_M * 1e3:g} mm in {settled_at:.3f} s (overshoot "
            f"{100 * overshoot:.0f} %, peak voltage dev. {volts:.1f} V)",
        )


__all__ = [
    "CheckReport",
    "check_controller",
    "measure_dependencies",
    "usable_problems",
    "smoke_scenario",
    "smoke_system",
    "N_CHANNELS",
]
