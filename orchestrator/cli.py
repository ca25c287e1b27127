"""The ``maglev`` command line.

Exit codes: 0 ok, 1 unexpected error, 2 bad input (scenario, option, FMU interface),
3 the run diverged (a magnet touched the rail or the state became non-finite).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from fmus.vehicle.maglev_vehicle_model import EM_MODELS
from orchestrator import engines
from orchestrator.results import EXIT_BAD_INPUT, EXIT_DIVERGED, EXIT_ERROR, EXIT_OK, write_run_outputs
from orchestrator.scenario import COSIM_SCHEMES, Scenario, ScenarioError, load_scenario

DEFAULT_SCENARIO = Path("scenarios") / "fig7_kimm02_300kmh.toml"


def _load(path: str, em: str | None, args: argparse.Namespace | None = None) -> Scenario:
    """The scenario file with the command line's overrides applied (and validated)."""
    scenario = load_scenario(path)
    if em is not None:
        scenario = scenario.with_values(run={"em_model": em})
    cosim = {}
    for option, key in (("scheme", "scheme"), ("macro_step", "macro_step_s"), ("iterations", "iterations")):
        value = getattr(args, option, None) if args is not None else None
        if value is not None:
            cosim[key] = value
    if cosim:
        scenario = scenario.with_values(cosim=cosim)
    return scenario


def _add_scenario_options(parser: argparse.ArgumentParser, default_out: str) -> None:
    """The scenario argument and the options that ``run`` and ``compare`` share."""
    parser.add_argument("scenario", nargs="?", default=str(DEFAULT_SCENARIO), help="scenario TOML file")
    parser.add_argument("--em", choices=list(EM_MODELS), help="override the scenario's magnet model")
    parser.add_argument("--out", help=f"output folder (default {default_out})")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def _add_cosim_options(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scheme", choices=list(COSIM_SCHEMES), help="co-simulation coupling scheme")
    parser.add_argument("--macro-step", type=float, help="co-simulation macro step [s] (default 0.001)")
    parser.add_argument("--iterations", type=int, help="corrector passes per macro step with state rollback (default 0)")


def _note_compilation() -> None:
    """Say so before a run spends its first seconds compiling (the user would see nothing)."""
    from fmus.maglev_fmu_support import jit_cache_is_cold

    if jit_cache_is_cold():
        print("maglev: first run of this version: compiling the model kernels with numba (~10 s, cached after)", file=sys.stderr)


def cmd_compare(args: argparse.Namespace) -> int:
    from orchestrator.compare import write_compare

    scenario = _load(args.scenario, args.em, args)
    out = Path(args.out) if args.out else Path("results") / f"{scenario.name}_compare"
    print(f"maglev: {scenario.name}: co-simulation against the monolithic reference", file=sys.stderr)
    _note_compilation()
    progress = False if args.quiet else None
    mono = engines.run(scenario, "monolithic", progress=progress)
    cosim = engines.run(scenario, "cosim", progress=progress)
    report = write_compare(cosim, mono, out)
    print(f"  largest difference relative to the reference's peak ({cosim.engine} vs {mono.engine}):")
    for key, value in report["largest_difference_rel_peak"].items():
        print(f"  {key:16s} {'n/a' if value is None else f'{100 * value:.3f} %'}")
    print(f"  wall time: {mono.wall_time_s:.1f} s monolithic, {cosim.wall_time_s:.1f} s co-simulation")
    print(f"  results in {out}/ (compare.json, compare.png)")
    return EXIT_OK if mono.status == cosim.status == "ok" else EXIT_DIVERGED


def cmd_run(args: argparse.Namespace) -> int:
    engine = args.engine or engines.default_engine()
    if engine not in engines.available():
        raise ScenarioError(f"--engine {engine!r} is not available; choose one of {sorted(engines.available())}")
    scenario = _load(args.scenario, args.em, args)
    out = Path(args.out) if args.out else Path("results") / scenario.name
    print(
        f"maglev: {scenario.name} ({engine}, {scenario.em_model}): {scenario.values['run']['speed_kmh']:g} km/h, "
        f"{scenario.run_length_m:g} m, {scenario.n_steps} steps of {scenario.time_step_s * 1e3:g} ms",
        file=sys.stderr,
    )
    _note_compilation()
    result = engines.run(scenario, engine, progress=False if args.quiet else None)
    summary = write_run_outputs(result, out)
    _print_summary(summary, out)
    return EXIT_OK if result.status == "ok" else EXIT_DIVERGED


def _print_summary(summary: dict, out: Path) -> None:
    keys = [
        ("status", "", 1),
        ("airgap_dev_min_mm", "mm", 1),
        ("airgap_dev_max_mm", "mm", 1),
        ("carbody_acc_max_m_s2", "m/s^2", 1),
        ("bogie_acc_max_m_s2", "m/s^2", 1),
        ("current_dev_max_a", "A", 1),
        ("voltage_dev_max_v", "V", 1),
        ("deflection_max_mm", "mm", 1),
        ("daf_deflection", "", 1),
        ("wall_time_s", "s", 1),
    ]
    for key, unit, _ in keys:
        value = summary.get(key)
        text = f"{value:.4g}" if isinstance(value, float) else str(value)
        print(f"  {key:18s} {text} {unit}")
    if summary["status"] != "ok":
        print(
            f"  DIVERGED ({summary.get('diverged_reason')}) at t = {summary['diverged_at_s']:.4f} s, "
            f"{summary['diverged_at_m']:.2f} m travelled, magnet {summary.get('diverged_magnet')}",
        )
    print(f"  results in {out}/ (summary.json, timeseries.csv, timeseries.png)")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="maglev", description="EMS maglev vehicle / guideway co-simulation")
    sub = parser.add_subparsers(dest="command", required=True)

    run = sub.add_parser("run", help="run one scenario and write summary.json, timeseries.csv and timeseries.png")
    _add_scenario_options(run, "results/<scenario name>")
    run.add_argument("--engine", help="cosim (default when available), monolithic or monolithic-adaptive")
    _add_cosim_options(run)
    run.set_defaults(func=cmd_run)

    compare = sub.add_parser("compare", help="run co-simulation and monolithic engines; write compare.json and compare.png")
    _add_scenario_options(compare, "results/<scenario name>_compare")
    _add_cosim_options(compare)
    compare.set_defaults(func=cmd_compare)

    from orchestrator import report, sweep  # the parametric studies (issue 5)

    sweep.add_sweep_parser(sub)
    report.add_report_parsers(sub)

    from fmus.build import add_build_parser  # the FMUs (issue 3)

    add_build_parser(sub)

    from orchestrator.ssp import add_export_ssp_parser  # interoperability (issue 6)

    add_export_ssp_parser(sub, str(DEFAULT_SCENARIO))
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except ScenarioError as exc:
        print(f"maglev: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except RuntimeError as exc:  # an FMU that failed during the run (master.FmuFailure) and the like
        print(f"maglev: error: {exc}", file=sys.stderr)
        return EXIT_ERROR
    except KeyboardInterrupt:
        print("maglev: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:  # noqa: BLE001 - the command line must say what went wrong, not crash
        print(f"maglev: unexpected error: {type(exc).__name__}: {exc}", file=sys.stderr)
        return EXIT_ERROR


if __name__ == "__main__":
    sys.exit(main())
