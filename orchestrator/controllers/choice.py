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
it (:func:`require_equations`); the co-simulation refuses one it cannot run, in the words of
``maglev controller check`` (:func:`require_usable`).

A user's FMU is identified by its content, the SHA-256 of its file (:func:`fmu_sha256`,
:func:`content_id`), wherever the project fingerprints or caches by FMU; our two by the
sources their FMUs are built from (:func:`builtin_sources_sha256`). What a summary says of
the controller: :func:`summary_keys`.
"""

from __future__ import annotations

import dataclasses
import hashlib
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


# --- what identifies an FMU: its content ------------------------------------------------------
_HASHES: dict[tuple, str] = {}  # the stat of the sources of our FMU -> their SHA-256
_DESCRIPTIONS: dict[str, Any] = {}  # SHA-256 of the file -> its model description


def fmu_sha256(path: Path) -> str:
    """The SHA-256 (hex) of the FMU file's bytes: what identifies a user's FMU wherever the
    project fingerprints or caches by FMU (a GUID does not: hand-written FMUs and some tools
    keep it between builds). Hashed once per file version (:func:`orchestrator.files.file_sha256`)."""
    from orchestrator.files import file_sha256

    return file_sha256(path)


def builtin_sources_sha256(model: ControllerModel) -> str:
    """The SHA-256 (hex) of the sources our build makes the FMUs of UTM-01 or the PID from
    (the Python FMU's and the native FMU's, and the build scripts): their FMUs' content is a
    function of these, the same on every machine, whichever kind runs."""
    from fmus import build as python_build
    from fmus.native import build as native_build

    sources = [*python_build.SPECS[model.fmu_key].sources, *native_build.SPECS[model.fmu_key].sources]
    return files_sha256(list(dict.fromkeys([*sources, Path(native_build.__file__).resolve()])))


def files_sha256(files: list[Path], root: Path | None = None) -> str:
    """The SHA-256 (hex) of the names (relative to ``root``, else the bare names) and bytes of
    ``files`` in their order; hashed once per version of the files."""
    stats = [f.stat() for f in files]
    key = tuple((str(f), st.st_size, st.st_mtime_ns, st.st_ctime_ns) for f, st in zip(files, stats))
    if key not in _HASHES:
        digest = hashlib.sha256()
        for f in files:
            name = f.relative_to(root).as_posix() if root is not None else f.name
            digest.update(name.encode() + b"\0" + f.read_bytes() + b"\0")
        _HASHES[key] = digest.hexdigest()
    return _HASHES[key]


def fmu_description(path: Path) -> Any:
    """fmpy's model description of an FMU file, read once per file content; a ScenarioError
    if it is not a readable FMU."""
    from fmpy import read_model_description

    key = fmu_sha256(path)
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


def parameter_problem(name: str, value: Any, known: dict[str, Parameter], whose: str) -> str | None:
    """Why ``name = value`` cannot be set on the controller ``whose`` with the parameters
    ``known`` (None: it can), e.g. ``kq = 1.0: the controller FMU X.fmu has no parameter 'kq';
    its parameters: kp (Real), ...``."""
    parameter = known.get(name)
    if parameter is None:
        return f"{name} = {value!r}: {whose} has no parameter {name!r}; its parameters: {describe(known)}"
    problem = _type_problem(value, parameter.type)
    return f"{name} = {value!r}: {problem}; the parameters of {whose}: {describe(known)}" if problem else None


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
        problem = parameter_problem(name, value, known, whose)
        if problem:
            raise ScenarioError(f"{WHERE} {problem}")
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


def require_usable(scenario: Scenario) -> None:
    """A user's controller FMU that the co-simulation cannot run, or would run wrongly, is a
    CosimError (exit 2) before anything runs, naming every problem in the words of ``maglev
    controller check`` (:func:`~orchestrator.controllers.check.usable_problems`): no such file,
    no binary for this machine, the interface or units not the contract's, parameters it does
    not have, corrector passes without state rollback, an undeclared feedthrough."""
    from orchestrator.controllers.check import usable_problems
    from orchestrator.fmu_unit import CosimError

    path = user_fmu_path(scenario)
    if path is None:
        return
    cosim = scenario.values["cosim"]
    where = f"[cosim] controller_fmu = {cosim['controller_fmu']!r}"
    if not path.is_file():
        raise CosimError(f"{where}: no such FMU file ({path})")
    problems = usable_problems(path, given_parameters(scenario), cosim["iterations"])
    if problems:
        raise CosimError(
            f"{where}: not usable as the levitation controller: {'; '.join(problems)} "
            f"(`maglev controller check {path.name}` checks it line by line)"
        )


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


def content_id(controller_fmu: str | None, base_dir: Path, engine: str) -> str | None:
    """The content of the controller FMU a run of ``engine`` runs (``[cosim] controller_fmu``,
    relative to ``base_dir``): ``sha256:<hex>`` of a user's FMU file, ``sources:<hex>`` of the
    sources of UTM-01's or the PID's FMU in a co-simulation (:func:`builtin_sources_sha256`);
    None where no controller FMU runs (the monolithic engines integrate the model module) or
    a user's FMU does not exist (yet)."""
    name = CONTROLLER_FMU_NAMES.get(controller_fmu, "utm01" if controller_fmu is None else None)
    if name is not None:
        return f"sources:{builtin_sources_sha256(MODELS[name])}" if engine == "cosim" else None
    path = Path(controller_fmu) if Path(controller_fmu).is_absolute() else Path(base_dir) / controller_fmu
    return f"sha256:{fmu_sha256(path)}" if path.is_file() else None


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


def title_with_parameters(scenario: Scenario) -> str:
    """The controller and the parameters the scenario sets on it: ``PID (kd = 1400.0)``."""
    given = given_parameters(scenario)
    return title(scenario) + (f" ({', '.join(f'{k} = {v!r}' for k, v in given.items())})" if given else "")


_START_TYPES = {"Real": float, "Integer": int, "Enumeration": int, "String": str}


def _start_value(parameter: Parameter) -> Any:
    """A parameter's start value from a model description (fmpy gives the text) as a value."""
    if parameter.start is None:
        return None
    if parameter.type == "Boolean":
        return str(parameter.start).lower() in ("true", "1")
    return _START_TYPES.get(parameter.type, str)(parameter.start)


def ran_parameters(scenario: Scenario) -> dict[str, Any]:
    """Every parameter of the scenario's controller with the value it runs with: for UTM-01 and
    the PID their model's values (and FMU-only ones given); for a user's FMU the values given,
    the others at the start values of its modelDescription (none: the FMU does not exist, yet)."""
    if builtin_model(scenario) is not None:
        return fmu_parameter_values(scenario)
    path = user_fmu_path(scenario)
    if not path.is_file():
        return {}
    values = {name: _start_value(p) for name, p in fmu_parameters(path).items()}
    return {**values, **given_parameters(scenario)}


def summary_keys(scenario: Scenario) -> dict[str, Any]:
    """What a summary says of the controller that ran: ``controller`` (:func:`label`),
    ``controller_parameters`` (:func:`ran_parameters`) and ``controller_sha256`` (a user's FMU
    file's SHA-256, which identifies it; None for UTM-01 and the PID, built from the project)."""
    path = user_fmu_path(scenario)
    return {
        "controller": label(scenario),
        "controller_parameters": ran_parameters(scenario),
        "controller_sha256": fmu_sha256(path) if path is not None and path.is_file() else None,
    }
