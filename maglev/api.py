"""The functions of :mod:`maglev`: a thin layer over ``orchestrator/`` (nothing computed here).

Each function takes a :class:`Scenario` or the path of a scenario file, checks what it is
given (the same :class:`ScenarioError` messages as the command line, raised) and calls the
engine, sweep, FMU or SSP code of ``orchestrator`` and ``fmus``.
"""

from __future__ import annotations

import math
import os
import sys
import tempfile
from contextlib import contextmanager, nullcontext
from pathlib import Path
from typing import Any

from orchestrator import engines as _engines
from orchestrator.compare import Comparison
from orchestrator.files import prepare_output_dir, prepare_output_file
from orchestrator.results import RunResult
from orchestrator.scenario import SCENARIOS_DIR, Scenario, ScenarioError, load_scenario

SCENARIOS = SCENARIOS_DIR  # the scenario files shipped with the project (e.g. SCENARIOS / "quick_100m.toml")

PathLike = str | os.PathLike


class FmuValidationError(RuntimeError):
    """An FMU that was built but fails fmpy's validation; the message lists the problems."""


# --- scenarios --------------------------------------------------------------------------------
def load(path: PathLike) -> Scenario:
    """The scenario of a TOML file (relative paths in it are relative to the file)."""
    return load_scenario(path)


def _scenario(scenario_or_path: Scenario | PathLike) -> Scenario:
    if isinstance(scenario_or_path, Scenario):
        return scenario_or_path
    if isinstance(scenario_or_path, (str, os.PathLike)):
        return load_scenario(scenario_or_path)
    raise ScenarioError(f"expected a Scenario or the path of a scenario file, got {scenario_or_path!r}")


def _with_options(
    scenario: Scenario,
    em_model: str | None = None,
    scheme: str | None = None,
    macro_step_s: float | None = None,
    iterations: int | None = None,
    controller_fmu: str | None = None,
    controller_parameters: dict[str, Any] | None = None,
    fmus: str | None = None,
) -> Scenario:
    """``scenario`` with the given run, co-simulation and controller options (validated like
    its keys; ``controller_parameters`` are merged name by name into the scenario's)."""
    if em_model is not None:
        scenario = scenario.with_values(run={"em_model": em_model})
    cosim = {
        "scheme": scheme,
        "macro_step_s": macro_step_s,
        "iterations": iterations,
        "fmus": fmus,
        "controller_fmu": controller_fmu,
        "controller_parameters": controller_parameters,
    }
    cosim = {k: v for k, v in cosim.items() if v is not None}
    return scenario.with_values(cosim=cosim) if cosim else scenario


def _engine(engine: str | None, cosim_options: dict[str, Any]) -> str:
    name = _engines.resolve(engine)
    given = [k for k, v in cosim_options.items() if v is not None]
    if given and name != "cosim":
        raise ScenarioError(f"{', '.join(given)}: co-simulation options; engine {name!r} does not use them")
    return name


def engines() -> list[str]:
    """The names of the engines that can run here (``cosim``, ``monolithic``, ...)."""
    return sorted(_engines.available())


# --- runs -------------------------------------------------------------------------------------
def run(
    scenario_or_path: Scenario | PathLike,
    engine: str | None = None,
    *,
    em_model: str | None = None,
    scheme: str | None = None,
    macro_step_s: float | None = None,
    iterations: int | None = None,
    fmus: str | None = None,
    controller_fmu: str | None = None,
    controller_parameters: dict[str, Any] | None = None,
    progress: bool | None = None,
) -> RunResult:
    """Run a scenario and return its :class:`RunResult` (``.summary``, ``.to_dataframe()``,
    ``.plot()``, ``.save(dir)``).

    ``engine``: ``"cosim"`` (the three FMUs, the default), ``"monolithic"`` (RK4 on one state
    vector) or ``"monolithic-adaptive"`` (DOP853). The co-simulation options (``scheme``,
    ``macro_step_s``, ``iterations``, ``fmus``: ``"native"``, ``"python"`` or ``"auto"``; refused
    for another engine) override the scenario's ``[cosim]`` keys of the same names; ``em_model``
    its ``[run] em_model``. The controller:
    ``controller_fmu`` (``"pid"``, or the path of an FMU, which only the co-simulation runs)
    and ``controller_parameters`` (``{"k1": 40.0}``, merged into ``[cosim.controller_parameters]``).
    ``progress``: a progress bar (default: on a terminal). A run that diverges or is stopped
    with Ctrl-C returns what was computed (``result.status``); bad input raises ScenarioError.
    """
    options = {"scheme": scheme, "macro_step_s": macro_step_s, "iterations": iterations, "fmus": fmus}
    name = _engine(engine, options)
    scenario = _with_options(
        _scenario(scenario_or_path),
        em_model,
        **options,
        controller_fmu=controller_fmu,
        controller_parameters=controller_parameters,
    )
    return _engines.run(scenario, name, progress=progress)


def _label(result: RunResult) -> str:
    from orchestrator.controllers.choice import title

    step = result.extra.get("macro_step_s")
    return f"{result.engine}{f' {step * 1e3:g} ms' if step else ''} ({title(result.scenario)})"


def compare(
    first: Scenario | PathLike | RunResult,
    second: RunResult | None = None,
    *,
    labels: tuple[str, str] | list[str] | None = None,
    reference_engine: str | None = None,
    engine: str = "cosim",
    em_model: str | None = None,
    scheme: str | None = None,
    macro_step_s: float | None = None,
    iterations: int | None = None,
    fmus: str | None = None,
    progress: bool | None = None,
) -> Comparison:
    """Two runs side by side (:class:`Comparison`: ``.differences``, ``.report``,
    ``.to_dataframe()``, ``.plot()``, ``.save(dir)``).

    ``compare(scenario)`` runs ``engine`` (co-simulation, with the co-simulation options)
    against a reference, as ``maglev compare`` does: ``reference_engine`` (default: the
    monolithic engine for UTM-01 and the PID; for a user's controller FMU, whose equations
    only the FMU has, a converged co-simulation: Gauss-Seidel at a quarter of the macro step,
    checked against the same at half the macro step, ``Comparison.reference_check``; also
    what ``reference_engine="cosim"`` gives). ``compare(result_a, result_b)`` compares two
    finished runs, ``result_a`` the reference (e.g. two controllers). ``labels`` name them in
    the report and the plot.
    """
    from orchestrator.controllers.choice import builtin_model

    check = None
    if second is None:
        if isinstance(first, RunResult):
            raise ScenarioError("compare(result): give a second RunResult to compare with, or a scenario to run twice")
        options = {"scheme": scheme, "macro_step_s": macro_step_s, "iterations": iterations, "fmus": fmus}
        _engine(engine, options)
        scenario = _with_options(_scenario(first), em_model, **options)
        if reference_engine is None:
            reference_engine = "monolithic" if builtin_model(scenario) is not None else "cosim"
        _engine(reference_engine, {})
        _engines.check(scenario, reference_engine)  # e.g. a user's controller FMU for the monolithic engine
        _engines.check(scenario, engine)
        if reference_engine == "cosim":
            reference, check = _converged_reference(scenario, progress)
        else:
            reference = _engines.run(scenario, reference_engine, progress=progress)
        other = reference if reference.interrupted else _engines.run(scenario, engine, progress=progress)
    else:
        if not (isinstance(first, RunResult) and isinstance(second, RunResult)):
            raise ScenarioError("compare(a, b): a and b must both be RunResults (from maglev.run)")
        reference, other = first, second
    if labels is None:
        labels = (_label(reference), _label(other))
        if labels[0] == labels[1]:
            labels = (
                (reference.scenario.name, other.scenario.name) if reference.scenario.name != other.scenario.name else ("a", "b")
            )
    if len(labels) != 2 or not all(isinstance(x, str) for x in labels):
        raise ScenarioError(f"labels = {labels!r}: expected two strings")
    return Comparison(reference, other, labels[0], labels[1], reference_check=check)


def _converged_reference(scenario: Scenario, progress: bool | None) -> tuple[RunResult, dict[str, Any] | None]:
    """The converged co-simulation reference of ``scenario`` and its check: the reference run
    and the same at twice its macro step, compared (orchestrator/controllers/coupling.py)."""
    from orchestrator.compare import largest_differences
    from orchestrator.controllers.coupling import reference_options

    options = reference_options(scenario)
    reference = _engines.run(scenario.with_values(cosim=options), "cosim", progress=progress)
    if reference.interrupted:
        return reference, None
    coarser = {**options, "macro_step_s": 2 * options["macro_step_s"]}
    twice = _engines.run(scenario.with_values(cosim=coarser), "cosim", progress=progress)
    check = {
        "macro_step_s": coarser["macro_step_s"],
        "status": twice.status,
        "largest_difference_rel_peak": largest_differences(twice, reference),
    }
    return reference, check


# --- sweeps -----------------------------------------------------------------------------------
def _sweep_of(path_or_grid: Any, base: Scenario | PathLike | None, zipped: dict | None, name: str | None):
    from orchestrator.sweep import Sweep, load_sweep, sweep_from_grid

    if isinstance(path_or_grid, Sweep):
        return path_or_grid
    if isinstance(path_or_grid, dict):
        scenario = _scenario(base) if base is not None else Scenario(name=name or "sweep")
        return sweep_from_grid(path_or_grid, scenario, name=name, zipped=zipped)
    if isinstance(path_or_grid, (str, os.PathLike)):
        if base is not None or zipped is not None:
            raise ScenarioError("base= and zipped= are for a grid given as a dict; a sweep file names its own base and [zip]")
        return load_sweep(path_or_grid)
    raise ScenarioError(f"expected a sweep file or a grid {{'section.key': [values]}}, got {path_or_grid!r}")


def _executor(workers: int | None, scheduler: str | None, wait_for_workers: float | None):
    from orchestrator.sweep import make_executor

    return make_executor(workers, scheduler, wait_for_workers)


@contextmanager
def _study_folder(
    out: PathLike | None, prefix: str, workers: int | None, scheduler: str | None, wait_for_workers: float | None
):
    """``(folder, executor)`` of a sweep or stability study: ``out`` (checked to be writable),
    or a temporary folder removed afterwards; the executor is shut down at the end."""
    if out is not None:
        prepare_output_dir(out, "out")
    with tempfile.TemporaryDirectory(prefix=prefix) if out is None else nullcontext(out) as folder:
        executor = _executor(workers, scheduler, wait_for_workers)
        try:
            yield Path(folder), executor
        finally:
            executor.shutdown(wait=False, cancel_futures=True)


def _progress(progress: bool | None) -> bool:
    return sys.stderr.isatty() if progress is None else bool(progress)


def sweep(
    path_or_grid: PathLike | dict[str, list[Any]],
    base: Scenario | PathLike | None = None,
    *,
    zipped: dict[str, dict[str, list[Any]]] | None = None,
    name: str | None = None,
    out: PathLike | None = None,
    engine: str | None = None,
    workers: int | None = None,
    scheduler: str | None = None,
    wait_for_workers: float | None = None,
    parquet: bool = False,
    progress: bool | None = None,
):
    """Run a parametric sweep and return its table (pandas DataFrame indexed by ``run_id``:
    status, the parameters, every summary metric; the columns of ``sweep.csv``).

    ``path_or_grid``: a sweep TOML file (docs/studies.md), or a grid ``{"run.speed_kmh":
    [100, 200, 300]}`` over ``base`` (a Scenario or scenario file; default: the defaults),
    with ``zipped`` groups of keys varied together (``{"gap": {"vehicle.z0_mm": [8, 10],
    "vehicle.i0_a": [15.56, 19.45]}}``). ``out``: the sweep's folder (runs, ``sweep.csv``,
    with ``parquet`` also ``sweep.parquet``), resumed when run again; default a temporary
    folder, removed afterwards. ``workers``: processes (default all cores, 1 = this process).
    ``scheduler``: a Dask scheduler's address (its workers compute instead, docs/studies.md);
    ``wait_for_workers`` [s]: how long it is given to get a worker when it has none
    (default 10; ``math.inf``: until one joins).
    """
    from orchestrator.sweep import expand_runs, run_sweep, sweep_frame

    definition = _sweep_of(path_or_grid, base, zipped, name)
    name = _engine(engine or definition.engine, {})
    specs = expand_runs(definition, name)  # every run validated before anything starts
    if parquet:
        _require_parquet()
    with _study_folder(out, "maglev-sweep-", workers, scheduler, wait_for_workers) as (folder, executor):
        table = run_sweep(definition, folder, name, executor, progress=_progress(progress), parquet=parquet, specs=specs)
    frame = sweep_frame(*table)
    frame.attrs.update(sweep=definition.name, out_dir=None if out is None else str(out))
    return frame


def stability(
    path: PathLike,
    *,
    out: PathLike | None = None,
    engine: str | None = None,
    workers: int | None = None,
    scheduler: str | None = None,
    wait_for_workers: float | None = None,
    progress: bool | None = None,
):
    """Run a stability study (a sweep file with ``[bisect]``, or its loaded ``Sweep``) and return one row per case:
    its parameters, ``result``, ``last_stable`` and ``first_diverged`` (a pandas DataFrame).
    ``out`` as for :func:`sweep` (``stability.csv``, ``stability.json``, the runs)."""
    import pandas as pd

    from orchestrator.sweep import run_stability, stability_cases

    definition = _sweep_of(path, None, None, None)
    name = _engine(engine or definition.engine, {})
    stability_cases(definition, name, Path(out or "."))  # every case valid before its folder is made
    with _study_folder(out, "maglev-stability-", workers, scheduler, wait_for_workers) as (folder, executor):
        rows = run_stability(definition, folder, engine=name, executor=executor, progress=_progress(progress))
    frame = pd.DataFrame.from_records([{k: v for k, v in r.items() if k != "evaluated"} for r in rows])
    frame.attrs.update(sweep=definition.name, out_dir=None if out is None else str(out))
    return frame.set_index("case_id") if len(frame) else frame


def _require_parquet() -> None:
    try:
        import pyarrow  # noqa: F401
    except ImportError:
        raise ScenarioError("Parquet output needs pyarrow: pip install 'maglev-cosim[parquet]'") from None


# --- FMUs and SSP -----------------------------------------------------------------------------
def build_fmus(out_dir: PathLike | None = None, only: list[str] | None = None, native: bool = True) -> dict[str, Path]:
    """Build the FMUs (vehicle, guideway, UTM-01 and PID controllers; ``only`` some of them)
    into ``out_dir`` (default ``build/fmus`` of the project), and with ``native`` (where a C
    compiler is found) their native twins into its ``native/`` folder, and validate them with
    fmpy; returns ``{key: path}`` (native ones as ``"<key> (native)"``). An FMU that fails
    validation raises FmuValidationError."""
    from fmus.build import SPECS, build_all, default_out_dir, validate
    from fmus.native import build as native_build

    unknown = sorted(set(only or []) - set(SPECS))
    if unknown:
        raise ScenarioError(f"FMUs {unknown}: unknown; allowed: {sorted(SPECS)}")
    folder = prepare_output_dir(out_dir) if out_dir is not None else None
    paths = build_all(folder, list(only) if only else None)
    if native and native_build.compiler(native_build.PLATFORMS[0]) is not None:
        native_dir = (folder or default_out_dir()) / "native"
        for key, python_fmu in list(paths.items()):
            paths[f"{key} (native)"] = native_build.build_fmu(key, native_dir, python_fmu)
    problems = {key: p for key, p in validate(paths).items() if p}
    if problems:
        text = "; ".join(f"{key} ({paths[key]}): {', '.join(p)}" for key, p in problems.items())
        raise FmuValidationError(f"FMUs failed validation: {text}")
    return paths


def export_ssp(
    scenario_or_path: Scenario | PathLike,
    out: PathLike = "maglev.ssp",
    *,
    stop_time_s: float | None = None,
    step_s: float | None = None,
    fmus: str = "native",
) -> Path:
    """Write the coupled system of a scenario as an SSP 1.0 archive (the FMUs, their
    connections and parameter values) that fmpy and libcosim run; returns its path.

    ``fmus``: ``"native"`` (default: compiled C, linux64 and win64, nothing else needed where
    the archive goes) or ``"python"`` (the pythonfmu FMUs: they need this project's Python).

    The FMUs are checked as strictly as for a run (readable FMI 2.0 co-simulation FMUs with
    every connected variable; a user's controller FMU as ``maglev controller check`` does);
    ``stop_time_s`` (default the scenario's duration) and ``step_s`` (default its macro step)
    must be times > 0. A user's controller FMU that does not run the start values it is given
    (a compiled one, a pythonfmu class) gets an ``orchestrator.ssp.IgnoredStartValues``
    warning naming the hosts that apply the archive's parameter bindings and those that run
    the FMU's own defaults.
    """
    from orchestrator.controllers.choice import require_usable
    from orchestrator.master import CoSimulation
    from orchestrator.ssp import export_ssp as write_ssp
    from orchestrator.system import system_for_scenario

    scenario = _with_options(_scenario(scenario_or_path), fmus=fmus)
    for option, value in (("stop time (--stop-time, stop_time_s)", stop_time_s), ("step (step_s)", step_s)):
        if value is not None and (
            isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0
        ):
            raise ScenarioError(f"{option} = {value!r}: not allowed; allowed: a time > 0 s")
    require_usable(scenario)  # a user's controller FMU: the contract, as for a run
    path = prepare_output_file(out)
    system = system_for_scenario(scenario)
    CoSimulation(system).free()  # loads and checks every FMU and connection, as a run does
    return write_ssp(scenario, path, system=system, stop_time_s=stop_time_s, step_s=step_s)


# --- your own controller ----------------------------------------------------------------------
def build_controller(script: PathLike, out_dir: PathLike | None = None, files: list[PathLike] | None = None):
    """Build the controller FMU of the pythonfmu class in ``script`` (``maglev controller
    build``): pythonfmu's build, then the units of the contract and the class's
    ``output_dependencies()`` in its modelDescription, validated by fmpy. Returns a
    ``BuiltController`` (``.path``, ``.class_name``, ``.notes``); ``files``: modules or folders
    the script imports, shipped in the FMU's resources. docs/own_controller.md."""
    from orchestrator.controllers.build import build_controller as build
    from orchestrator.controllers.build import require_script

    require_script(script)  # before its folder is made: a refused build leaves none
    if out_dir is not None:
        prepare_output_dir(out_dir, "out")
    return build(script, out_dir, files)


def check_controller(fmu: PathLike, parameters: dict[str, Any] | None = None):
    """Check a controller FMU made by any tool (``maglev controller check``): the interface
    (names, causality, types, units), its output dependencies (declared against measured),
    equilibrium at rest and a 1 mm gap step in a closed loop with our vehicle. Returns a
    ``CheckReport`` (``.verdict``, ``.items``, ``.text()``, ``.exit_code``)."""
    from orchestrator.controllers.check import check_controller as check

    return check(fmu, parameters)


def scorecard(
    fmus: list[PathLike] | tuple[PathLike, ...] = (),
    *,
    out: PathLike | None = None,
    workers: int | None = None,
    builtin: tuple[str, ...] = ("utm01", "pid"),
    cases: list[str] | tuple[str, ...] | None = None,
    progress: bool | None = None,
):
    """Our controllers ``builtin`` (UTM-01 and the PID; ``()``: none) and each controller FMU of
    ``fmus`` on the scorecard's suite of cases (``cases``: the names of some of them; default
    all) (``maglev scorecard``; orchestrator/controllers/scorecard.py); returns the table of
    ``scorecard.csv`` (pandas, one row per controller and case) and, with ``out``, writes
    ``scorecard.csv``, ``scorecard.md`` (with the verdict: who is best at what),
    ``scorecard.png`` and ``scorecard.json`` there, taking again the rows of earlier runs in
    ``out`` whose fingerprint is the same (the case, the controller FMU's content, the code).
    ``workers``: processes (default all cores). Every FMU is checked before ``out`` is made."""
    from orchestrator.controllers.scorecard import CASES, contenders, run_scorecard, write_scorecard

    if workers is not None and (isinstance(workers, bool) or not isinstance(workers, int) or workers < 1):
        raise ScenarioError(f"workers = {workers!r}: not allowed; allowed: a whole number >= 1")
    known = {c.name: c for c in CASES}
    unknown = [name for name in cases or () if name not in known]
    if unknown:
        raise ScenarioError(f"cases {unknown}: unknown; allowed: {list(known)}")
    suite = tuple(known[name] for name in cases) if cases else None
    contenders(list(fmus), tuple(builtin))  # every FMU usable before anything is made
    folder = prepare_output_dir(out, "out") if out is not None else None
    card = run_scorecard(
        list(fmus), builtin=tuple(builtin), workers=workers, cases=suite, progress=_progress(progress), reuse_dir=folder
    )
    if folder is not None:
        write_scorecard(card, folder)
    frame = card.frame()
    frame.attrs.update(
        wall_time_s=card.wall_time_s, workers=card.workers, suite_run_time_s=card.suite_run_time_s, reused=len(card.reused)
    )
    return frame
