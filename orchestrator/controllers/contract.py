"""The interface a levitation controller FMU must have (docs/own_controller.md, "Required interface").

Eight channels, one per magnet circuit, numbered from the rear. Required: inputs ``acc[c]``
and ``gap[c]``, outputs ``voltage[c]``; optional, connected when present: the inputs
``acc_rate[c]``, ``gap_rate[c]`` and the output ``voltage_rate[c]``. All Real, SI units,
deviations from static equilibrium. :func:`interface_problems` checks a model description
against it, names, causality, types and units; :func:`binary_problem` that the FMU has a
binary this machine loads. Every command that takes a controller FMU judges it by these
(``maglev controller check`` line by line, the others through
:func:`orchestrator.controllers.choice.require_usable`), with the same words.
:data:`CONTRACT_UNITS` are the units ``maglev controller build`` declares.
"""

from __future__ import annotations

import re
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

N_CHANNELS = 8


@dataclass(frozen=True)
class Port:
    """A variable array of the contract: ``name[1..8]``."""

    name: str
    causality: str  # "input" or "output"
    unit: str  # its SI unit (fmus/build.py UNITS spelling)
    base_unit: dict[str, int]  # the unit's SI base-unit exponents
    required: bool
    meaning: str

    def names(self) -> list[str]:
        return [f"{self.name}[{c}]" for c in range(1, N_CHANNELS + 1)]


PORTS = (
    Port("acc", "input", "m/s2", {"m": 1, "s": -2}, True, "absolute sensor acceleration, down +"),
    Port("gap", "input", "m", {"m": 1}, True, "sensor air gap deviation from z0, + = larger gap"),
    Port("voltage", "output", "V", {"kg": 1, "m": 2, "s": -3, "A": -1}, True, "voltage deviation of the circuit"),
    Port("acc_rate", "input", "m/s3", {"m": 1, "s": -3}, False, "rate of acc over the step"),
    Port("gap_rate", "input", "m/s", {"m": 1, "s": -1}, False, "rate of gap over the step"),
    Port("voltage_rate", "output", "V/s", {"kg": 1, "m": 2, "s": -4, "A": -1}, False, "rate of voltage over the step"),
)
CONTRACT_UNITS = {name: port.unit for port in PORTS for name in port.names()}


@dataclass
class InterfaceReport:
    """What a model description has of the contract: problems (the master would refuse it or
    run it wrongly), warnings (it runs, but check this) and which optional ports it has."""

    problems: list[str]
    warnings: list[str]
    optional: dict[str, bool]  # port name -> present (all 8 channels)


def _base_unit(md: Any, unit_name: str) -> tuple[dict[str, int], float, float] | None:
    """SI exponents, factor and offset of a unit of the model description (None: not defined)."""
    for unit in getattr(md, "unitDefinitions", None) or []:
        if unit.name == unit_name and unit.baseUnit is not None:
            b = unit.baseUnit
            exponents = {k: int(getattr(b, k) or 0) for k in ("kg", "m", "s", "A", "K", "mol", "cd", "rad")}
            return {k: v for k, v in exponents.items() if v}, float(b.factor or 1.0), float(b.offset or 0.0)
    return None


def _unit_problem(md: Any, variable: Any, port: Port) -> tuple[str | None, str | None]:
    """(problem, warning) of a variable's unit against the port's SI unit."""
    unit = variable.unit or (variable.declaredType.unit if getattr(variable, "declaredType", None) else None)
    if not unit:
        return None, f"{variable.name}: no unit declared (the contract: {port.unit})"
    base = _base_unit(md, unit)
    if base is None:
        if unit == port.unit:
            return None, None
        return None, f"{variable.name}: unit {unit!r} has no definition; the contract: {port.unit}"
    exponents, factor, offset = base
    if exponents != port.base_unit:
        return f"{variable.name}: unit {unit!r} is not {port.unit} (a different quantity)", None
    if abs(factor - 1.0) > 1e-12 or offset != 0.0:
        return f"{variable.name}: unit {unit!r} is {factor:g} {port.unit}; the contract is in SI ({port.unit})", None
    return None, None


def interface_problems(md: Any) -> InterfaceReport:
    """Check fmpy's model description ``md`` of a controller FMU against the contract."""
    problems: list[str] = []
    warnings: list[str] = []
    if md.fmiVersion != "2.0" or md.coSimulation is None:
        problems.append(
            f"an FMI 2.0 co-simulation FMU is needed (got FMI {md.fmiVersion}, co-simulation: {md.coSimulation is not None})"
        )
        return InterfaceReport(problems, warnings, {})
    variables = {v.name: v for v in md.modelVariables}
    optional: dict[str, bool] = {}
    for port in PORTS:
        present = [name for name in port.names() if name in variables]
        if not port.required:
            optional[port.name] = len(present) == N_CHANNELS
            if 0 < len(present) < N_CHANNELS:
                missing = [n for n in port.names() if n not in variables]
                warnings.append(f"{port.name}: only some channels ({', '.join(missing)} missing): the port is not connected")
            if not present:
                continue
        for name in port.names():
            v = variables.get(name)
            if v is None:
                if port.required:
                    problems.append(f"no variable {name!r} (required: {port.causality} Real [{port.unit}], {port.meaning})")
                continue
            if v.causality != port.causality:
                problems.append(f"{name}: causality {v.causality!r}, the contract: {port.causality!r}")
            if v.type != "Real":
                problems.append(f"{name}: type {v.type}, the contract: Real")
            problem, warning = _unit_problem(md, v, port)
            if problem:
                problems.append(problem)
            if warning:
                warnings.append(warning)
    # the same line for all 8 channels reads as one
    return InterfaceReport(_merge_channels(problems), _merge_channels(warnings), optional)


def _merge_channels(lines: list[str]) -> list[str]:
    """Lines that differ only in the channel read as one: ``acc[1]: no unit ...`` .. ``acc[8]:
    no unit ...`` -> ``acc[1..8]: no unit ...`` (``acc[2, 5]`` for some channels)."""
    groups: dict[str, list[int]] = {}
    for line in lines:
        match = _CHANNEL.search(line)
        generic = line if match is None else line[: match.start(2)] + "*" + line[match.end(2) :]
        groups.setdefault(generic, []).append(int(match.group(2)) if match else 0)
    out = []
    for generic, channels in groups.items():
        if "*" not in generic:
            out.append(generic)
            continue
        which = "1..8" if sorted(channels) == list(range(1, N_CHANNELS + 1)) else ", ".join(map(str, sorted(channels)))
        out.append(generic.replace("*", which, 1))
    return out


_CHANNEL = re.compile(r"\b(\w+)\[(\d+)\]")


def binary_problem(path: Path, md: Any) -> str | None:
    """Why this machine cannot load the FMU's binary (None: it can). FMI 2.0 loads
    ``binaries/<platform>/<modelIdentifier><extension>`` and nothing else: an FMU built for
    another platform only, or whose library has another name, cannot run here."""
    from fmpy import platform, sharedLibraryExtension

    ident = md.coSimulation.modelIdentifier
    expected = f"binaries/{platform}/{ident}{sharedLibraryExtension}"
    with zipfile.ZipFile(path) as archive:
        names = archive.namelist()
    if expected in names:
        return None
    binaries = sorted(n for n in names if n.startswith("binaries/") and not n.endswith("/"))
    here = [n for n in binaries if n.startswith(f"binaries/{platform}/")]
    if here:
        return (
            f"its {platform} binary {', '.join(here)} is not named after its modelIdentifier {ident!r} (FMI 2.0 loads {expected})"
        )
    if binaries:
        return f"no binary for this platform ({platform}: {expected}); it has only {', '.join(binaries)}"
    return f"no binary at all (FMI 2.0 loads {expected}): compile its sources for {platform} first"


def state_problem(md: Any, iterations: int) -> str | None:
    """Why the FMU cannot run ``iterations`` corrector passes (None: it can, or none asked)."""
    if iterations <= 0 or md.coSimulation.canGetAndSetFMUstate:
        return None
    return (
        f"[cosim] iterations = {iterations}: corrector passes roll every FMU back to the start of the step, and the "
        "FMU does not declare canGetAndSetFMUstate; allowed: iterations = 0, or an FMU that can get and set its state "
        "(a pythonfmu class: implement _get_fmu_state and _set_fmu_state and build it with `maglev controller build`)"
    )
