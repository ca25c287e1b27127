"""``maglev controller build SCRIPT``: a controller FMU from a user's pythonfmu class, valid by fmpy.

pythonfmu writes a modelDescription.xml without units, output dependencies or
InitialUnknowns, which ``fmpy validate`` refuses. The build here runs pythonfmu's builder on
the user's script, then :func:`fmus.build.finish_fmu` adds

- the **units** of the contract (``acc`` m/s2, ``gap`` m, ``voltage`` V, the rate ports),
  and those the class declares in a ``units`` dict (``{"kp": "V/m"}``; the names of
  ``fmus/build.py`` UNITS), as our own FMUs have them;
- the **output dependencies**: what the class's ``output_dependencies()`` returns
  (``{"voltage[1]": ["acc[1]", "gap[1]"], ...}``, the inputs each output depends on directly
  within a communication point; outputs it leaves out depend on every input), or, if it
  has no such method, every output on every input (the conservative declaration: the
  master then orders the exchange as if every input fed through);
- ``canGetAndSetFMUstate="true"`` when the class implements ``_get_fmu_state`` and
  ``_set_fmu_state`` (corrector passes, ``[cosim] iterations``, roll the FMU back with them);

and validates the result with fmpy. The build runs in a subprocess: importing the user's
script into this process would leave its module in ``sys.modules`` under the name the FMU
later loads it by (pythonfmu issue 228).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from orchestrator.scenario import ScenarioError

PROJECT_ROOT = Path(__file__).resolve().parents[2]
BUILD_TIMEOUT_S = 600.0


@dataclass
class BuiltController:
    """A controller FMU built from a user's script: its path and what the build found."""

    path: Path
    class_name: str
    notes: list[str] = field(default_factory=list)  # declared or assumed dependencies, units


def require_script(script: str | os.PathLike) -> Path:
    """``script`` as a Path, or a ScenarioError if it is not a Python file."""
    script = Path(script)
    if script.suffix != ".py" or not script.is_file():
        raise ScenarioError(
            f"controller script {str(script)!r}: no such Python file (a .py file with a pythonfmu Fmi2Slave class)"
        )
    return script


def build_controller(
    script: str | os.PathLike, out_dir: str | os.PathLike | None = None, files: list | None = None
) -> BuiltController:
    """Build the controller FMU of the pythonfmu class in ``script`` into ``out_dir`` (default:
    the script's folder) as ``<ClassName>.fmu``, with ``files`` (modules or folders it
    imports) in its resources; fmpy must validate it. A ScenarioError says what is wrong
    (no such script, no or several Fmi2Slave classes, an unknown unit or dependency, a
    validation problem)."""
    script = require_script(script)
    out = Path(out_dir) if out_dir is not None else script.resolve().parent
    cmd = [sys.executable, "-m", "orchestrator.controllers.build", str(script.resolve()), "--out", str(out.resolve())]
    for extra in files or []:
        path = Path(extra)
        if not path.exists():
            raise ScenarioError(f"--file {str(path)!r}: no such file or folder")
        cmd += ["--file", str(path.resolve())]
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(PROJECT_ROOT), env.get("PYTHONPATH")]))
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=BUILD_TIMEOUT_S)
    if proc.returncode != 0:
        lines = [line for line in proc.stderr.strip().splitlines() if line.strip()]
        raise ScenarioError(f"building {script.name} failed: {lines[-1] if lines else f'exit {proc.returncode}'}")
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    return BuiltController(Path(result["path"]), result["class_name"], result["notes"])


# --- in the subprocess -------------------------------------------------------------------------
def _class_interface(script: Path) -> tuple[type, dict[str, str], dict[str, list[str]] | None, list[str]]:
    """The script's Fmi2Slave class (pythonfmu's rule: the most derived one), the units to
    declare, its output dependencies (None: not declared) and notes on both."""
    from pythonfmu import Fmi2Causality
    from pythonfmu.builder import get_model_class

    from fmus.build import UNITS
    from orchestrator.controllers.contract import CONTRACT_UNITS

    sys.path.insert(0, str(script.parent))
    cls = get_model_class(script)
    instance = cls(instance_name="build", resources=str(script.parent))
    variables = {v.name: v for v in instance.vars.values()}
    inputs = [name for name, v in variables.items() if v.causality == Fmi2Causality.input]
    outputs = [name for name, v in variables.items() if v.causality == Fmi2Causality.output]
    declared_units = dict(getattr(instance, "units", None) or {})
    unknown = sorted(set(declared_units) - set(variables))
    if unknown:
        raise ValueError(f"units given for variables the class does not have: {unknown}")
    units = {name: unit for name, unit in CONTRACT_UNITS.items() if name in variables}
    units.update(declared_units)
    undefined = sorted({u for u in units.values() if u and u not in UNITS})
    if undefined:
        raise ValueError(f"units {undefined} are not defined; allowed: {sorted(UNITS)} (or none)")
    notes = [f"units: {len(units)} variables ({len(declared_units)} declared by the class, the rest from the contract)"]
    method = getattr(instance, "output_dependencies", None)
    if not callable(method):
        notes.append("output dependencies: not declared (no output_dependencies() method): every output depends on every input")
        return cls, units, None, notes
    declared = {k: list(v) for k, v in dict(method()).items()}
    bad_outputs = sorted(set(declared) - set(outputs))
    bad_inputs = sorted({d for deps in declared.values() for d in deps} - set(inputs))
    if bad_outputs or bad_inputs:
        raise ValueError(f"output_dependencies(): not outputs {bad_outputs}, not inputs {bad_inputs}")
    left = [name for name in outputs if name not in declared]
    dependencies = {name: declared.get(name, list(inputs)) for name in outputs}
    notes.append(
        f"output dependencies: declared by output_dependencies() for {len(declared)} outputs"
        + (f"; every input for the {len(left)} others ({', '.join(left[:3])}{', ...' if len(left) > 3 else ''})" if left else "")
    )
    return cls, units, dependencies, notes


def _declares_state(cls: type) -> bool:
    """True if the class implements FMU state get and set itself (both, or neither: a ValueError).
    pythonfmu's base class has a default of both, which saves the registered variables only,
    not a controller's internal state (its filters): so only a class's own pair counts."""
    from pythonfmu import Fmi2Slave

    get, put = (getattr(cls, name) is not getattr(Fmi2Slave, name) for name in ("_get_fmu_state", "_set_fmu_state"))
    if get != put:
        has, lacks = ("_get_fmu_state", "_set_fmu_state") if get else ("_set_fmu_state", "_get_fmu_state")
        raise ValueError(f"{cls.__name__} implements {has} but not {lacks}: a state rollback needs both")
    return get


def _build_here(script: Path, out_dir: Path, files: list[Path]) -> dict[str, Any]:
    """Build, finish and validate (in the subprocess); the JSON the parent reads."""
    from fmpy.validation import validate_fmu
    from pythonfmu.builder import FmuBuilder

    from fmus.build import SPECS, finish_fmu

    ours = set().union(*(spec.module_names for spec in SPECS.values()))
    if script.stem in ours:
        raise ValueError(f"the script's name {script.stem!r} is a module of our own FMUs; give it a name of its own")
    cls, units, dependencies, notes = _class_interface(script)
    rollback = _declares_state(cls)
    notes.append(
        "FMU state: get and set (the class implements _get_fmu_state and _set_fmu_state): corrector passes can roll it back"
        if rollback
        else "FMU state: not declared (the class does not implement _get_fmu_state and _set_fmu_state): no corrector passes"
    )
    out_dir.mkdir(parents=True, exist_ok=True)
    path = FmuBuilder.build_FMU(script, dest=out_dir, project_files=files, canGetAndSetFMUstate=rollback)
    finish_fmu(path, units, dependencies)
    problems = validate_fmu(str(path))
    if problems:
        raise ValueError(f"{Path(path).name} fails fmpy's validation: {'; '.join(problems)}")
    return {"path": str(Path(path).resolve()), "class_name": cls.__name__, "notes": notes}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m orchestrator.controllers.build", description=__doc__.splitlines()[0])
    parser.add_argument("script")
    parser.add_argument("--out", required=True)
    parser.add_argument("--file", action="append", default=[])
    args = parser.parse_args(argv)
    try:
        result = _build_here(Path(args.script), Path(args.out), [Path(f) for f in args.file])
    except Exception as exc:  # noqa: BLE001 - the parent turns the last line into a ScenarioError
        print(f"{type(exc).__name__}: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
