"""Which levitation controller a scenario runs, with which parameters.

``[cosim] controller_fmu`` chooses it: not given, UTM-01 (``fmus/controller``); ``"pid"``, the
project's PID controller (``fmus/controller_pid``); anything else, the path of a user's
controller FMU. ``[cosim.controller_parameters]`` sets any of its parameters by name::

    [cosim.controller_parameters]
    k1 = 40.0          # UTM-01's gain on the acceleration

The names and types are checked against the controller's parameters: for UTM-01 and the
PID those of its model module's parameter dataclass (from which its FMU's
modelDescription is generated, so they are the same names; ``rate_outputs`` is an FMU
parameter only), for a user's FMU those of its ``modelDescription.xml``. Our two
controllers are also equations the monolithic engine integrates (:func:`state_space`, the
same model modules as their FMUs); a user's FMU is not, and the monolithic engine refuses
it (:func:`require_equations`).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from fmus.controller import maglev_controller_model as utm01_model
from fmus.controller_pid import maglev_pid_controller_model as pid_model
from fmus.maglev_fmu_channels import StateSpace
from orchestrator.scenario import ScenarioError

if TYPE_CHECKING:
    from orchestrator.scenario import Scenario

WHERE = "[cosim.controller_parameters]"


@dataclass(frozen=True)
class ControllerModel:
    """One of the project's controllers: the model module's parameters and matrices, its FMU."""

    name: str  # the controller's name in summaries: "utm01", "pid"
    title: str  # for people: "UTM-01", "PID"
    params: type  # the model module's parameter dataclass
    matrices: Callable[[Any], StateSpace]  # parameters -> the channel's state space
    fmu_key: str  # its key in fmus/build.py SPECS


MODELS: dict[str, ControllerModel] = {
    "utm01": ControllerModel("utm01", "UTM-01", utm01_model.ControllerParams, utm01_model.utm01_matrices, "controller"),
    "pid": ControllerModel("pid", "PID", pid_model.PidParams, pid_model.pid_matrices, "pid_controller"),
}
CONTROLLER_FMU_NAMES = {"pid": "pid"}  # [cosim] controller_fmu values that name one of MODELS
# parameters of our controller FMUs that are not model parameters: they change what the FMU
# outputs as rates in a co-simulation, and nothing the monolithic engine computes
FMU_ONLY_PARAMETERS = {"rate_outputs": "String"}


@dataclass(frozen=True)
class Parameter:
    """A settable parameter of a controller: its name, FMI type and start value."""

    name: str
    type: str  # "Real", "Integer", "Boolean", "String" or "Enumeration"
    start: Any = None


# --- which controller ---------------------------------------------------------------------------
def builtin_model(scenario: Scenario) -> ControllerModel | None:
    """The project's controller a scenario runs (UTM-01 or PID), or None for a user's FMU."""
    given = scenario.values["cosim"]["controller_fmu"]
    if given is None:
        return MODELS["utm01"]
    name = CONTROLLER_FMU_NAMES.get(given)
    return MODELS[name] if name else None


def user_fmu_path(scenario: Scenario) -> Path | None:
    """The path of the user's controller FMU a scenario names (None for UTM-01 and the PID)."""
    if builtin_model(scenario) is not None:
        return None
    return scenario.resolve(scenario.values["cosim"]["controller_fmu"])


def given_parameters(scenario: Scenario) -> dict[str, Any]:
    """``[cosim.controller_parameters]`` of a scenario (empty when not given)."""
    return dict(scenario.values["cosim"].get("controller_parameters") or {})


# --- the parameters a controller has ------------------------------------------------------------
def model_parameters(model: ControllerModel) -> dict[str, Parameter]:
    """The parameters of one of our controller FMUs: the model's dataclass fields (Real) and
    the FMU-only ones (``rate_outputs``), in the FMU's order."""
    out = {f.name: Parameter(f.name, "Real", f.default) for f in dataclasses.fields(model.params)}
    out.update({name: Parameter(name, kind, "secant") for name, kind in FMU_ONLY_PARAMETERS.items()})
    return out


_DESCRIPTIONS: dict[tuple[str, int, int], Any] = {}  # (path, mtime, size) -> model description


def fmu_description(path: Path) -> Any:
    """fmpy's model description of an FMU file, read once per file version; a ScenarioError
    if it is not a readable FMU."""
    from fmpy import read_model_description

    stat = path.stat()
    key = (str(path.resolve()), stat.st_mtime_ns, stat.st_size)
    if key not in _DESCRIPTIONS:
        try:
            _DESCRIPTIONS[key] = read_model_description(str(path))
        except Exception as exc:  # noqa: BLE001 - any unreadable FMU is a user error here
            raise ScenarioError(f"[cosim] controller_fmu: {path.name} is not a readable FMU: {exc}") from None
    return _DESCRIPTIONS[key]


def fmu_parameters(path: Path) -> dict[str, Parameter]:
    """The settable parameters of the FMU at ``path`` (causality parameter, by its
    modelDescription)."""
    return {
        v.name: Parameter(v.name, v.type, v.start)
        for v in fmu_description(path).modelVariables
        if v.causality == "parameter" and v.variability in ("fixed", "tunable")
    }


def describe(parameters: dict[str, Parameter]) -> str:
    """``k1 (Real), kp (Real), ...`` or ``none``."""
    return ", ".join(f"{p.name} ({p.type})" for p in parameters.values()) or "none"


# --- checks -------------------------------------------------------------------------------------
def _type_problem(value: Any, kind: str) -> str | None:
    """Why ``value`` cannot be set as an FMI variable of type ``kind`` (None: it can)."""
    if kind == "Real":
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            return "expected a number (the parameter is Real)"
        if not math.isfinite(value):
            return "expected a finite number"
    elif kind in ("Integer", "Enumeration"):
        if isinstance(value, bool) or not isinstance(value, int):
            return f"expected a whole number (the parameter is {kind})"
    elif kind == "Boolean":
        if not isinstance(value, bool):
            return "expected true or false (the parameter is Boolean)"
    elif kind == "String":
        if not isinstance(value, str):
            return "expected a string (the parameter is String)"
    return None


def check_parameters(scenario: Scenario) -> None:
    """Every ``[cosim.controller_parameters]`` name is a parameter of the scenario's controller,
    of the right type (and, for UTM-01 and the PID, an allowed value); a ScenarioError names
    the parameter and lists the controller's parameters. A user's FMU that does not exist
    (yet) is checked when it is run."""
    given = given_parameters(scenario)
    if not given:
        return
    model = builtin_model(scenario)
    if model is not None:
        known, whose = model_parameters(model), f"the {model.title} controller"
    else:
        path = user_fmu_path(scenario)
        if path is None or not path.is_file():
            return
        known, whose = fmu_parameters(path), f"the controller FMU {path.name}"
    for name, value in given.items():
        parameter = known.get(name)
        if parameter is None:
            raise ScenarioError(
                f"{WHERE} {name} = {value!r}: {whose} has no parameter {name!r}; its parameters: {describe(known)}"
            )
        problem = _type_problem(value, parameter.type)
        if problem:
            raise ScenarioError(f"{WHERE} {name} = {value!r}: {problem}; the parameters of {whose}: {describe(known)}")
    if model is not None:
        model_values(scenario)  # the model's own checks (time constants > 0, ...)


def model_values(scenario: Scenario) -> Any:
    """The parameter dataclass of UTM-01 or the PID with the scenario's values (a ScenarioError
    for a user's FMU, or for values the model refuses)."""
    model = require_equations(scenario)
    values = {k: float(v) for k, v in given_parameters(scenario).items() if k not in FMU_ONLY_PARAMETERS}
    try:
        return model.params(**values)
    except ValueError as exc:
        raise ScenarioError(f"{WHERE} {exc} (the {model.title} controller)") from None


def require_equations(scenario: Scenario, engine: str = "monolithic") -> ControllerModel:
    """The scenario's controller as equations (UTM-01 or the PID), or a ScenarioError that
    says why an engine without FMUs cannot run a user's controller FMU and what to run."""
    model = builtin_model(scenario)
    if model is None:
        given = scenario.values["cosim"]["controller_fmu"]
        raise ScenarioError(
            f"[cosim] controller_fmu = {given!r}: the {engine} engine integrates the equations of our own "
            "controllers (UTM-01, the PID: controller_fmu = 'pid') and cannot look inside an FMU; run this "
            "scenario with the co-simulation (maglev run --engine cosim), or check its coupling with "
            "`maglev compare`, which compares it against a converged co-simulation reference"
        )
    return model


def require_no_fmu_only_parameters(scenario: Scenario, engine: str = "monolithic") -> None:
    """The monolithic engine refuses FMU-only controller parameters (it would ignore them)."""
    given = [k for k in given_parameters(scenario) if k in FMU_ONLY_PARAMETERS]
    if given:
        raise ScenarioError(
            f"{WHERE} {given[0]} = {given_parameters(scenario)[given[0]]!r}: a parameter of the controller FMU "
            f"only (what it outputs as rates in a co-simulation); the {engine} engine does not use it"
        )


def state_space(scenario: Scenario) -> StateSpace:
    """The matrices of one channel of the scenario's controller, for the monolithic engine."""
    return require_equations(scenario).matrices(model_values(scenario))


# --- what the co-simulation sets and what a summary says ---------------------------------------
def fmu_parameter_values(scenario: Scenario) -> dict[str, Any]:
    """The parameter values the co-simulation sets on the controller FMU: for UTM-01 and the
    PID every model parameter (the scenario's, else the model's defaults) and the FMU-only
    ones given; for a user's FMU exactly the ones given (the rest stay at its start values)."""
    given = given_parameters(scenario)
    if builtin_model(scenario) is None:
        return given
    values = dataclasses.asdict(model_values(scenario))
    values.update({k: v for k, v in given.items() if k in FMU_ONLY_PARAMETERS})
    return values


def fmu_guid(path: Path) -> str:
    """The GUID of the FMU at ``path``."""
    return fmu_description(path).guid


def label(scenario: Scenario) -> str:
    """The controller in a summary: ``utm01``, ``pid``, or the FMU's file name with its GUID,
    e.g. ``my_controller.fmu (GUID 8a2822c6-f972-...)``."""
    model = builtin_model(scenario)
    if model is not None:
        return model.name
    path = user_fmu_path(scenario)
    if not path.is_file():
        return path.name
    return f"{path.name} (GUID {fmu_guid(path)})"


def title(scenario: Scenario) -> str:
    """The controller for people: ``UTM-01``, ``PID`` or the FMU's file name."""
    model = builtin_model(scenario)
    return model.title if model is not None else user_fmu_path(scenario).name
