"""The ``maglev`` command line: each command checks its input and output paths, calls the
Python API (:mod:`maglev`, the same path as scripts and notebooks) and says what it wrote.

Exit codes: 0 ok, 1 unexpected error (or an FMU that failed during the run), 2 bad input
(scenario, option, FMU interface, a path that cannot be written), 3 the run diverged (a
magnet touched the rail or the state became non-finite), 130 interrupted (Ctrl-C; a run
keeps and writes what it computed, marked as interrupted), 143 the same for SIGTERM.
"""

from __future__ import annotations

import argparse
import math
import signal
import sys
from pathlib import Path
from typing import Any

from fmus.vehicle.maglev_vehicle_model import EM_MODELS
from orchestrator import engines
from orchestrator.results import EXIT_BAD_INPUT, EXIT_DIVERGED, EXIT_ERROR, EXIT_OK
from orchestrator.scenario import COSIM_SCHEMES, DEFAULT_SCENARIO_FILE, FMU_KINDS, SCENARIOS_DIR, Scenario, ScenarioError

EXIT_INTERRUPTED = 130  # 128 + SIGINT, as shells report it
EXIT_TERMINATED = 143  # 128 + SIGTERM
DEFAULT_SCENARIO = DEFAULT_SCENARIO_FILE  # found wherever the current folder is
DEFAULT_STABILITY_FILE = SCENARIOS_DIR / "sweeps" / "stability.toml"


def _api():
    import maglev

    return maglev


def _cosim_options(args: argparse.Namespace) -> dict[str, Any]:
    return {
        "scheme": getattr(args, "scheme", None),
        "macro_step_s": getattr(args, "macro_step", None),
        "iterations": getattr(args, "iterations", None),
        "fmus": getattr(args, "fmus", None),
    }


def _load(path: str, em: str | None, args: argparse.Namespace | None = None) -> Scenario:
    """The scenario file with the command line's overrides applied (and validated)."""
    from maglev.api import _with_options

    return _with_options(_api().load(path), em, **(_cosim_options(args) if args is not None else {}))


def _progress(args: argparse.Namespace) -> bool | None:
    return False if args.quiet else None


def _exit_code(status: str) -> int:
    """0 ok, 3 diverged, 130 interrupted by Ctrl-C (143 by SIGTERM), else 1."""
    from orchestrator.interrupt import exit_code_of, stop_signal

    if status == "interrupted":
        return exit_code_of(stop_signal())
    return {"ok": EXIT_OK, "diverged": EXIT_DIVERGED}.get(status, EXIT_ERROR)


def _text(value: Any, digits: int = 4) -> str:
    """A value as a user reads it: numbers short, null as 'n/a'."""
    if value is None:
        return "n/a"
    if isinstance(value, float):
        return f"{value:.{digits}g}"
    return str(value)


# --- run and compare --------------------------------------------------------------------------
def cmd_run(args: argparse.Namespace) -> int:
    from orchestrator.files import prepare_output_dir

    engine = args.engine or engines.default_engine()
    options = _cosim_options(args)
    _api().api._engine(engine, options)  # an unknown engine, or co-simulation options for another engine
    scenario = _load(args.scenario, args.em, args)
    engines.check(scenario, engine)  # e.g. a user's controller FMU for the monolithic engine: before any output
    out = prepare_output_dir(Path(args.out) if args.out else Path("results") / scenario.name)
    if args.parquet:
        _api().api._require_parquet()
    print(f"maglev: {engines.describe(scenario, engine)}", file=sys.stderr)
    result = _api().run(scenario, engine, progress=_progress(args))
    summary = result.save(out, parquet=args.parquet)
    _print_summary(summary, out, args.parquet)
    if result.interrupted:
        from orchestrator.interrupt import stop_signal

        by = " by SIGTERM" if stop_signal() == signal.SIGTERM else ""
        print(f"maglev: interrupted{by} at t = {result.time[-1]:.3f} s; the results so far are in {out}/", file=sys.stderr)
    return _exit_code(result.status)


SUMMARY_LINES = [
    ("status", ""),
    ("airgap_dev_min_mm", "mm"),
    ("airgap_dev_max_mm", "mm"),
    ("carbody_acc_max_m_s2", "m/s^2"),
    ("bogie_acc_max_m_s2", "m/s^2"),
    ("current_dev_max_a", "A"),
    ("voltage_dev_max_v", "V"),
    ("deflection_max_mm", "mm"),
    ("daf_deflection", ""),
    ("sim_time_s", "s"),
    ("wall_time_s", "s"),
]


def _print_summary(summary: dict, out: Path, parquet: bool = False) -> None:
    for key, unit in SUMMARY_LINES:
        value = summary.get(key)
        print(f"  {key:20s} {_text(value)}{f' {unit}' if unit and value is not None else ''}")
    if summary["status"] == "diverged":
        magnet = f", magnet {summary['diverged_magnet']}" if summary.get("diverged_magnet") is not None else ""
        print(
            f"  DIVERGED ({summary.get('diverged_reason')}) at t = {summary['diverged_at_s']:.4f} s, "
            f"{summary['diverged_at_m']:.2f} m travelled{magnet}",
        )
    files = "timeseries.csv, timeseries.parquet, timeseries.png" if parquet else "timeseries.csv, timeseries.png"
    print(f"  results in {out}/ ({files}, summary.json)")


def cmd_compare(args: argparse.Namespace) -> int:
    from orchestrator.controllers.choice import builtin_model
    from orchestrator.controllers.coupling import reference_options
    from orchestrator.files import prepare_output_dir

    scenario = _load(args.scenario, args.em, args)
    engines.check(scenario, "cosim")
    out = prepare_output_dir(Path(args.out) if args.out else Path("results") / f"{scenario.name}_compare")
    if builtin_model(scenario) is not None:
        print(f"maglev: {scenario.name}: co-simulation against the monolithic reference", file=sys.stderr)
    else:
        h = reference_options(scenario)["macro_step_s"]
        print(
            f"maglev: {scenario.name}: co-simulation against a converged co-simulation reference (Gauss-Seidel at "
            f"{h * 1e3:g} ms, checked at {2 * h * 1e3:g} ms): the monolithic engine has no equations of a controller FMU",
            file=sys.stderr,
        )
    print(f"maglev: {engines.describe(scenario, 'cosim')}", file=sys.stderr)
    comparison = _api().compare(scenario, progress=_progress(args))
    report = comparison.save(out)
    ref, other = comparison.reference, comparison.other
    print(f"  largest difference relative to the reference's peak ({comparison.other_label} vs {comparison.reference_label}):")
    for key, value in report["largest_difference_rel_peak"].items():
        print(f"  {key:16s} {'n/a' if value is None else f'{100 * value:.3f} %'}")
    check = comparison.reference_check
    if check is not None:
        worst = max((v for v in check["largest_difference_rel_peak"].values() if v is not None), default=0.0)
        print(
            f"  the reference against the same at {check['macro_step_s'] * 1e3:g} ms: within {100 * worst:.3f} % "
            "(its own error is about as large: the coupling error is first order in the macro step)"
        )
    print(f"  wall time: {ref.wall_time_s:.1f} s reference ({ref.engine}), {other.wall_time_s:.1f} s {other.engine}")
    print(f"  results in {out}/ (compare.png, compare.json)")
    if comparison.status == "interrupted":
        print(f"maglev: interrupted; the results so far are in {out}/", file=sys.stderr)
    return _exit_code(comparison.status)


# --- sweeps and stability ---------------------------------------------------------------------
def _sweep_out(args: argparse.Namespace, definition: Any, stability: bool = False) -> Path:
    """The study's folder, made (and checked to be writable) once every run of it is valid: a
    refused study leaves no folder."""
    from orchestrator.files import prepare_output_dir
    from orchestrator.sweep import expand_runs, stability_cases

    engine = _api().api._engine(args.engine or definition.engine, {})
    out = Path(args.out) if args.out else Path("results") / "sweeps" / definition.name
    if stability:
        stability_cases(definition, engine, out)
    else:
        expand_runs(definition, engine)
    return prepare_output_dir(out)


def _study_options(args: argparse.Namespace) -> dict[str, Any]:
    """The options ``maglev sweep`` and ``maglev stability`` share, as the API takes them."""
    return {
        "engine": args.engine,
        "workers": args.workers,
        "scheduler": args.scheduler,
        "wait_for_workers": args.wait_for_workers,
        "progress": not args.quiet,
    }


def cmd_sweep(args: argparse.Namespace) -> int:
    from orchestrator.sweep import load_sweep

    definition = load_sweep(args.sweep)
    out = _sweep_out(args, definition)
    if definition.bisect:
        print(f"maglev: note: {args.sweep}: [bisect] is for maglev stability; maglev sweep runs the grid only", file=sys.stderr)
    try:
        table = _api().sweep(definition, out=out, parquet=args.parquet, **_study_options(args))
    except KeyboardInterrupt:
        print(
            f"maglev: sweep {definition.name} interrupted; the runs done are in {out}/ (sweep.csv): running it again resumes",
            file=sys.stderr,
        )
        raise
    if args.quiet:  # the progress bar and its last line are off: still say where the results are
        counts = ", ".join(f"{n} {status}" for status, n in table["status"].value_counts().items())
        files = "sweep.csv, sweep.parquet" if args.parquet else "sweep.csv"
        print(f"sweep {definition.name}: {len(table)} runs ({counts}); results in {out}/ ({files}, runs/)")
    return EXIT_ERROR if (table["status"] == "error").any() else EXIT_OK


def cmd_stability(args: argparse.Namespace) -> int:
    from orchestrator.sweep import load_sweep
    from orchestrator.sweep.stability import describe_case, describe_scan, parse_bisect

    definition = load_sweep(args.sweep)
    out = _sweep_out(args, definition, stability=True)
    print(f"maglev: stability {definition.name}: {describe_scan(definition)}", file=sys.stderr)
    table = _api().stability(definition, out=out, **_study_options(args))
    key = parse_bisect(definition.bisect).key
    for case_id, row in table.iterrows():
        print(f"  {case_id}: {describe_case(row.to_dict(), key)}")
    if args.quiet:
        print(f"  results in {out}/ (stability.csv, stability.json, runs/)")
    return EXIT_ERROR if (table["result"] == "error").any() else EXIT_OK


def cmd_worker(args: argparse.Namespace) -> int:
    """Make this machine ready (FMUs built, kernels compiled: once), then run ``dask worker``
    with one single-thread process per core (it runs until stopped)."""
    import os

    from orchestrator.scenario import default_scenario
    from orchestrator.sweep.dask_cluster import SchedulerUnreachable, probe_scheduler, worker_command
    from orchestrator.sweep.executors import default_workers
    from orchestrator.system import fmu_kind
    from orchestrator.warm import marker, ready_for, run_kind, say_on_stderr

    kinds = []
    for engine in args.engine or ["cosim", "monolithic"]:
        engines.resolve(engine)
        fmus = fmu_kind(default_scenario()) if engine == "cosim" else ""
        kinds.append((engine, fmus))
    for engine, fmus in kinds:
        if not ready_for(engine, fmus) and marker(run_kind(engine, fmus)).is_file():
            say_on_stderr(f"{run_kind(engine, fmus)}: ready (compiled and built before)")
    if args.warm_only:
        ignored = [f"{name} {value}" for name, value in (("address", args.address), ("--nworkers", args.nworkers)) if value]
        if ignored:
            say_on_stderr(f"note: --warm-only starts no worker: {', '.join(ignored)} not used")
        return EXIT_OK
    if args.address is None:
        raise ScenarioError("maglev worker: the scheduler's address is missing (e.g. tcp://10.0.0.5:8786); or --warm-only")
    try:
        import distributed  # noqa: F401
    except ImportError:
        raise ScenarioError("maglev worker needs Dask: pip install 'maglev-cosim[dask]'") from None
    try:
        probe_scheduler(args.address)  # a web server (the dashboard port) is refused at once
    except SchedulerUnreachable as exc:  # not started yet, perhaps: Dask's worker keeps trying
        say_on_stderr(f"note: {exc}; the workers keep trying to connect (Ctrl-C stops)")
    command = worker_command(args.address, args.nworkers or default_workers())
    say_on_stderr(f"starting {' '.join(command)}")
    os.execv(command[0], command)
    return EXIT_ERROR  # not reached


def _seconds_or_forever(text: str) -> float:
    if text.strip().lower() in ("forever", "inf"):
        return math.inf
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected seconds >= 0, or forever") from None
    if not value >= 0 or math.isinf(value):
        raise argparse.ArgumentTypeError(f"{text!r}: not allowed; allowed: seconds >= 0, or forever")
    return value


# --- FMUs and SSP -----------------------------------------------------------------------------
def cmd_build(args: argparse.Namespace) -> int:
    """Build, then validate with fmpy (an FMU that fails validation: exit 1)."""
    from fmus.build import native_note
    from fmus.native.build import missing_platforms

    paths = _api().build_fmus(args.out, args.only)
    note = native_note()  # the FMUs could not get our loader: what a host without Python needs
    if note:
        print(note, file=sys.stderr)
    for name, what in missing_platforms().items():
        print(f"note: the native FMUs have no {name} binary here (install {what})", file=sys.stderr)
    for key, path in paths.items():
        print(f"{key:24s} {path}  valid")
    return EXIT_OK


def cmd_export_ssp(args: argparse.Namespace) -> int:
    """Write the archive and say what is in it."""
    import warnings
    import zipfile
    from xml.etree import ElementTree as ET

    from orchestrator.ssp import NS, IgnoredStartValues

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", IgnoredStartValues)
        path = _api().export_ssp(args.scenario, args.out, stop_time_s=args.stop_time, fmus=args.fmus)
    for w in caught:  # ours as the command line's lines; any other as Python shows it
        if issubclass(w.category, IgnoredStartValues):
            print(f"maglev: warning: {w.message}", file=sys.stderr)
        else:
            warnings.showwarning(w.message, w.category, w.filename, w.lineno)
    with zipfile.ZipFile(path) as zf:
        root = ET.fromstring(zf.read("SystemStructure.ssd"))
        names = zf.namelist()
    n_conn = len(root.findall(".//ssd:Connection", NS))
    n_par = len(root.findall(".//ssv:Parameter", NS))
    print(f"{path}: {len(names) - 1} FMUs, {n_conn} connections, {n_par} parameter values", file=sys.stderr)
    return EXIT_OK


# --- your own controller --------------------------------------------------------------------------
def cmd_controller_build(args: argparse.Namespace) -> int:
    built = _api().build_controller(args.script, args.out, args.file)
    print(f"{built.path}  valid (fmpy validate: no problems)")
    for note in built.notes:
        print(f"  {note}")
    print(f"  next: maglev controller check {built.path}")
    return EXIT_OK


def _parameter_values(items: list[str] | None) -> dict[str, Any]:
    """``["kp=30000", "mode=fast", "on=true"]`` -> ``{"kp": 30000.0, "mode": "fast", "on": True}``."""
    import tomllib

    values: dict[str, Any] = {}
    for item in items or []:
        name, sep, text = item.partition("=")
        if not sep or not name.strip():
            raise ScenarioError(f"--parameter {item!r}: expected NAME=VALUE")
        try:
            values[name.strip()] = tomllib.loads(f"v = {text.strip()}")["v"]
        except tomllib.TOMLDecodeError:
            values[name.strip()] = text.strip()
    return values


def cmd_controller_check(args: argparse.Namespace) -> int:
    import json

    from orchestrator.files import prepare_output_file, write_text_atomic

    json_path = prepare_output_file(args.json, "--json") if args.json else None  # before the check's 25 s, not after
    report = _api().check_controller(args.fmu, _parameter_values(args.parameter))
    print(report.text())
    if json_path is not None:
        write_text_atomic(json_path, json.dumps(report.to_dict(), indent=2, default=str) + "\n")
    return report.exit_code


def cmd_scorecard(args: argparse.Namespace) -> int:
    from orchestrator.controllers.scorecard import critical_text, levitation_text

    out = Path(args.out)  # made by the API once every controller FMU is valid: a refused scorecard leaves none
    table = _api().scorecard(
        args.fmus, out=out, workers=args.workers, builtin=tuple(args.builtin), cases=args.cases, progress=not args.quiet
    )
    for _, row in table.iterrows():
        row = {k: (None if v != v else v) for k, v in row.to_dict().items()}  # NaN -> None
        what = critical_text(row) if row.get("critical_speed_result") else levitation_text(row)
        print(f"  {row['controller']:26s} {row['case']:22s} {what}")
    reused = f", {table.attrs['reused']} rows taken again from {out}/" if table.attrs["reused"] else ""
    took = f"{table.attrs['wall_time_s']:.1f} s on {table.attrs['workers']} workers{reused}"
    print(f"  {took}; results in {out}/ (scorecard.csv, scorecard.md, scorecard.png, scorecard.json)")
    return EXIT_ERROR if (table["status"] == "error").any() else EXIT_OK


# --- the parser -------------------------------------------------------------------------------
def _whole_number_at_least_1(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected a whole number >= 1") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"{value}: not allowed; allowed: a whole number >= 1 (1 = in this process)")
    return value


def _add_scenario_options(parser: argparse.ArgumentParser, default_out: str) -> None:
    """The scenario argument and the options that ``run`` and ``compare`` share."""
    parser.add_argument(
        "scenario", nargs="?", default=str(DEFAULT_SCENARIO), help=f"scenario TOML file (default {DEFAULT_SCENARIO.name})"
    )
    parser.add_argument("--em", choices=list(EM_MODELS), help="override the scenario's magnet model")
    parser.add_argument("--out", help=f"output folder (default {default_out})")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def _add_cosim_options(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scheme", choices=list(COSIM_SCHEMES), help="co-simulation coupling scheme")
    parser.add_argument("--macro-step", type=float, help="co-simulation macro step [s] (default 0.001)")
    parser.add_argument("--iterations", type=int, help="corrector passes per macro step with state rollback (default 0)")
    parser.add_argument(
        "--fmus",
        choices=list(FMU_KINDS),
        help="our FMUs as compiled C ('native') or pythonfmu ('python'); default 'auto': native where cc builds them",
    )


def _add_sweep_options(parser: argparse.ArgumentParser, engine_help: str) -> None:
    """Options that ``maglev sweep`` and ``maglev stability`` share."""
    parser.add_argument(
        "--workers", type=_whole_number_at_least_1, help="parallel worker processes (default: all cores; 1 = in this process)"
    )
    parser.add_argument("--scheduler", metavar="ADDRESS", help="run on a Dask distributed cluster (scheduler address)")
    parser.add_argument(
        "--wait-for-workers",
        type=_seconds_or_forever,
        metavar="SECONDS",
        help="with --scheduler: how long to wait for a worker when there is none (default 10; forever: until one joins)",
    )
    parser.add_argument("--out", help="output folder (default results/sweeps/<sweep name>)")
    parser.add_argument("--engine", help=engine_help)
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def build_parser() -> argparse.ArgumentParser:
    from fmus.build import SPECS, default_out_dir

    parser = argparse.ArgumentParser(prog="maglev", description="EMS maglev vehicle / guideway co-simulation")
    parser.add_argument("--version", action="version", version=f"%(prog)s {_api().__version__}")
    sub = parser.add_subparsers(dest="command", required=True)

    run = sub.add_parser("run", help="run one scenario and write summary.json, timeseries.csv and timeseries.png")
    _add_scenario_options(run, "results/<scenario name>")
    run.add_argument("--engine", help="cosim (default when available), monolithic or monolithic-adaptive")
    run.add_argument("--parquet", action="store_true", help="also write timeseries.parquet (needs pyarrow)")
    _add_cosim_options(run)
    run.set_defaults(func=cmd_run)

    compare = sub.add_parser(
        "compare", help="the co-simulation against its reference (monolithic; a converged co-simulation for a controller FMU)"
    )
    _add_scenario_options(compare, "results/<scenario name>_compare")
    _add_cosim_options(compare)
    compare.set_defaults(func=cmd_compare)

    sweep = sub.add_parser("sweep", help="run a parametric sweep (grid of scenarios) on all cores, resumable")
    sweep.add_argument("sweep", help="sweep TOML file (e.g. scenarios/sweeps/fig9.toml)")
    _add_sweep_options(sweep, "engine for every run (default: the sweep file's, else the default engine)")
    sweep.add_argument("--parquet", action="store_true", help="also write sweep.parquet (needs pyarrow)")
    sweep.set_defaults(func=cmd_sweep)

    stability = sub.add_parser(
        "stability", help="the smallest value of a scenario key (speed, roughness, ...) at which each case diverges"
    )
    stability.add_argument(
        "sweep",
        nargs="?",
        default=str(DEFAULT_STABILITY_FILE),
        help="stability TOML file with [bisect] (default: the shipped one)",
    )
    _add_sweep_options(stability, "engine for every run")
    stability.set_defaults(func=cmd_stability)

    worker = sub.add_parser(
        "worker", help="start the workers of a Dask cluster on this machine: one process per core, ready from the first run"
    )
    worker.add_argument("address", nargs="?", help="the scheduler's address, as `dask scheduler` prints it (tcp://HOST:8786)")
    worker.add_argument("--nworkers", type=_whole_number_at_least_1, help="worker processes (default: all cores)")
    worker.add_argument(
        "--engine",
        action="append",
        help="engine whose kernels and FMUs to make ready first (repeatable; default cosim and monolithic)",
    )
    worker.add_argument("--warm-only", action="store_true", help="only build the FMUs and compile the kernels, then end")
    worker.set_defaults(func=cmd_worker)

    from orchestrator import report  # the paper's studies (figures and findings)

    report.add_report_parsers(sub)

    build = sub.add_parser("build", help="build the vehicle, guideway and controller FMUs (FMI 2.0 co-simulation)")
    build.add_argument("--out", help=f"output folder (default {default_out_dir()})")
    build.add_argument("--only", nargs="+", choices=list(SPECS), help="build only these FMUs")
    build.set_defaults(func=cmd_build)

    controller = sub.add_parser("controller", help="your own levitation controller FMU: build it, check it")
    controller_sub = controller.add_subparsers(dest="controller_command", required=True)
    cbuild = controller_sub.add_parser(
        "build", help="build a controller FMU from a pythonfmu class (units and output dependencies declared, fmpy-valid)"
    )
    cbuild.add_argument("script", help="Python file with one pythonfmu Fmi2Slave class")
    cbuild.add_argument("--out", help="output folder (default: the script's folder); the FMU is <ClassName>.fmu")
    cbuild.add_argument("--file", action="append", help="a module or folder the script imports (shipped in the FMU; repeatable)")
    cbuild.set_defaults(func=cmd_controller_build)
    ccheck = controller_sub.add_parser(
        "check", help="check a controller FMU from any tool: interface, units, dependencies, equilibrium, a 1 mm gap step"
    )
    ccheck.add_argument("fmu", help="the controller FMU")
    ccheck.add_argument("--parameter", action="append", metavar="NAME=VALUE", help="set a parameter of the FMU (repeatable)")
    ccheck.add_argument("--json", metavar="FILE", help="also write the report as JSON")
    ccheck.set_defaults(func=cmd_controller_check)

    from orchestrator.controllers.scorecard import BUILTIN, CASES

    score = sub.add_parser("scorecard", help="UTM-01, the PID and your controller FMUs on a fixed suite of cases")
    score.add_argument("fmus", nargs="*", metavar="FMU", help="controller FMUs to score beside UTM-01 and the PID")
    score.add_argument(
        "--builtin",
        nargs="*",
        choices=list(BUILTIN),
        default=list(BUILTIN),
        metavar="NAME",
        help=f"our controllers to score beside the FMUs: {', '.join(BUILTIN)} (default both; --builtin alone: none)",
    )
    score.add_argument(
        "--cases", nargs="+", choices=[c.name for c in CASES], metavar="CASE", help="only these cases (default all six)"
    )
    score.add_argument("--out", default="results/scorecard", help="output folder (default results/scorecard)")
    score.add_argument(
        "--workers", type=_whole_number_at_least_1, help="parallel worker processes (default: all cores; 1 = in this process)"
    )
    score.add_argument("--quiet", action="store_true", help="no progress bar")
    score.set_defaults(func=cmd_scorecard)

    ssp = sub.add_parser("export-ssp", help="write the coupled system as an SSP 1.0 archive (SystemStructure.ssd + FMUs)")
    ssp.add_argument("scenario", nargs="?", default=str(DEFAULT_SCENARIO), help="scenario TOML file")
    ssp.add_argument("--out", default="maglev.ssp", help="archive to write (default maglev.ssp)")
    ssp.add_argument("--stop-time", type=float, help="DefaultExperiment stop time [s] (default: the scenario's duration)")
    ssp.add_argument(
        "--fmus",
        choices=["native", "python"],
        default="native",
        help="pack the native FMUs (compiled C, default: what a colleague needs) or the Python ones",
    )
    ssp.set_defaults(func=cmd_export_ssp)
    return parser


def _os_error_text(exc: OSError) -> str:
    """What went wrong with a file, naming it: a WriteError says it all (the file, its folder,
    what was kept); another OSError as ``path: reason``."""
    from orchestrator.files import WriteError

    if isinstance(exc, WriteError):
        return str(exc)
    reason = exc.strerror or str(exc)
    return f"{exc.filename}: {reason}" if exc.filename else reason


def main(argv: list[str] | None = None) -> int:
    from orchestrator.interrupt import Terminated, terminate_as_interrupt

    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        with terminate_as_interrupt():  # SIGTERM (kill, systemd, Slurm, Docker) is handled as Ctrl-C is
            return args.func(args)
    except ScenarioError as exc:
        print(f"maglev: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except Terminated:
        print("maglev: terminated (SIGTERM)", file=sys.stderr)
        return EXIT_TERMINATED
    except KeyboardInterrupt:
        print("maglev: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except OSError as exc:  # a file that cannot be read or written: say which, no traceback
        print(f"maglev: error: {_os_error_text(exc)}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except RuntimeError as exc:  # an FMU that failed during the run (FmuFailure), an invalid FMU build
        print(f"maglev: error: {exc}", file=sys.stderr)
        return EXIT_ERROR
    except Exception as exc:  # noqa: BLE001 - the command line must say what went wrong, not crash
        print(f"maglev: unexpected error: {type(exc).__name__}: {exc}", file=sys.stderr)
        return EXIT_ERROR


if __name__ == "__main__":
    sys.exit(main())
