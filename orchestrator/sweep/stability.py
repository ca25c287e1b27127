"""Stability studies: per grid point, the lowest value of a key (speed) at which the run
diverges, by a scan and a bisection (``[bisect]`` of a sweep file)."""

from __future__ import annotations

import csv
import dataclasses
import io
import math
import time
from collections.abc import Callable
from concurrent.futures import Executor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from orchestrator.files import write_atomic
from orchestrator.scenario import Scenario, ScenarioError
from orchestrator.sweep.dask_cluster import DaskExecutor
from orchestrator.sweep.definition import (
    MAX_RUN_ID_CHARS,
    RunSpec,
    Sweep,
    grid_points,
    make_spec,
    refuse_unused_keys,
    run_id_of,
    short_id,
    split_key,
)
from orchestrator.sweep.executors import WorkerLost, execute_runs, make_executor
from orchestrator.sweep.runner import _progress_bar, execute_run
from orchestrator.sweep.sent_files import with_sent_files
from orchestrator.sweep.store import (
    RUNS_DIR,
    SUMMARY_FILE,
    csv_columns,
    folder_lock,
    is_done,
    json_bytes,
    read_summary,
    require_run_paths,
    sweep_manifest,
    write_run_result,
)


@dataclass(frozen=True)
class BisectSettings:
    """``[bisect]`` of a stability file: scan ``key`` from ``low`` to ``high`` in ``scan_step``,
    then bisect between the last stable and the first diverged value down to ``tolerance``."""

    key: str = "run.speed_kmh"
    low: float = 50.0
    high: float = 700.0
    scan_step: float = 100.0
    tolerance: float = 10.0

    def scan_values(self) -> list[float]:
        """low, low + step, ..., and high itself."""
        values = list(np.arange(self.low, self.high, self.scan_step, dtype=float))
        return [float(v) for v in values] + [float(self.high)]


MAX_SCAN_RUNS = 1000  # values of one scan: (high - low) / scan_step + 1
MAX_BISECTION_STEPS = 20  # halvings of a scan step down to the tolerance (tolerance >= scan_step / 2**20)


def parse_bisect(table: dict[str, Any]) -> BisectSettings:
    """Validate ``[bisect]``; errors name the key and value."""
    allowed = {f.name for f in dataclasses.fields(BisectSettings)}
    for key, value in table.items():
        if key not in allowed:
            raise ScenarioError(f"[bisect] unknown key {key!r} = {value!r}; allowed keys: {sorted(allowed)}")
        if key == "key" and not isinstance(value, str):
            raise ScenarioError(f"[bisect] key = {value!r}: expected a 'section.key' string, e.g. 'run.speed_kmh'")
        if key != "key" and (
            isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0
        ):
            raise ScenarioError(f"[bisect] {key} = {value!r}: expected a finite number > 0")
    settings = BisectSettings(**table)
    split_key(settings.key, "[bisect]")
    if settings.low >= settings.high:
        raise ScenarioError(f"[bisect] low = {settings.low!r}, high = {settings.high!r}: allowed: low < high")
    scan_runs = (settings.high - settings.low) / settings.scan_step + 1
    if scan_runs > MAX_SCAN_RUNS:
        raise ScenarioError(
            f"[bisect] low = {settings.low!r}, high = {settings.high!r}, scan_step = {settings.scan_step!r}: a scan of "
            f"{scan_runs:.3g} runs per case; allowed: at most {MAX_SCAN_RUNS} (a larger scan_step or a narrower range)"
        )
    if settings.tolerance < settings.scan_step / 2**MAX_BISECTION_STEPS:
        raise ScenarioError(
            f"[bisect] tolerance = {settings.tolerance!r}: more than {MAX_BISECTION_STEPS} halvings of scan_step = "
            f"{settings.scan_step!r}; allowed: a tolerance >= {settings.scan_step / 2**MAX_BISECTION_STEPS:.3g}"
        )
    return settings


def bisection_digits(tolerance: float) -> int:
    """Decimals the middle values of a bisection are rounded to (short run ids): 3, or more for
    a tolerance below 0.01, so that a value is always at least a tenth of the tolerance away
    from both ends of its bracket."""
    return max(3, math.ceil(-math.log10(tolerance)) + 1)


def describe_scan(sweep: Sweep) -> str:
    """What a stability study scans, in words (the defaults named as such)."""
    b = parse_bisect(sweep.bisect)
    given = "" if sweep.bisect else f" (the defaults: {sweep.name} has no [bisect] table)"
    return (
        f"each case scans {b.key} from {b.low:g} to {b.high:g} in steps of {b.scan_step:g}, then bisects the first "
        f"bracket down to {b.tolerance:g}{given}"
    )


def describe_case(row: dict[str, Any], key: str) -> str:
    """One stability row in words: where the case diverges."""
    low, high = row.get("last_stable"), row.get("first_diverged")
    result = row.get("result")
    if result == "diverges":
        where = f" (first diverged run stopped at {row['diverged_at_m']:.1f} m)" if row.get("diverged_at_m") is not None else ""
        return f"diverges between {key} = {low:g} (stable) and {high:g}{where}"
    if result == "stable":
        return f"stable over the whole scan (up to {key} = {low:g})"
    if result == "diverges at low":
        return f"diverges already at the lowest value, {key} = {high:g}"
    return f"error at {key} = {high:g} (see the run's error.json)" if high is not None else "error"


@dataclass(frozen=True)
class StabilityCase:
    """One case of a stability study (picklable): a grid point bisected on ``settings.key``."""

    case_id: str
    parameters: dict[str, Any]
    base_values: dict[str, Any]
    base_name: str
    base_dir: str
    engine: str
    settings: BisectSettings
    out_dir: str

    def spec(self, value: float) -> RunSpec:
        base = Scenario.from_dict(self.base_values, name=self.base_name, base_dir=Path(self.base_dir))
        parameters = {**self.parameters, self.settings.key: value}
        run_id = short_id(f"{self.case_id}__{self.settings.key.split('.')[-1]}-{value:g}")
        return make_spec(base, parameters, self.engine, False, run_id=run_id)


def cached_run(spec: RunSpec, out_dir: Path) -> dict[str, Any]:
    """The summary of ``spec``: read from ``out_dir`` when done, else run and write it."""
    if is_done(out_dir, spec):
        return read_summary(out_dir, spec.run_id) or {}
    return write_run_result(out_dir, spec, execute_run(spec))


@dataclass(frozen=True)
class CaseOnWorker:
    """:func:`first_divergence` of a case in a worker that writes nothing (a cluster's, which
    may not see this machine's folder): the runs stored here already (``stored``: case id ->
    run id -> summary, read by :func:`stored_summaries`) are reused, and the new ones come back
    with the row, ``{"row", "new_runs": [(value of the bisected key, outcome)]}``, for this
    process to write."""

    stored: dict[str, dict[str, dict[str, Any]]]

    def __call__(self, case: StabilityCase) -> dict[str, Any]:
        known = self.stored.get(case.case_id, {})
        new_runs: list[tuple[float, dict[str, Any]]] = []

        def run(spec: RunSpec) -> dict[str, Any]:
            summary = known.get(spec.run_id)
            if summary is not None and spec.accepts(summary.get("fingerprint")):
                return summary
            outcome = execute_run(spec)
            new_runs.append((spec.parameters[case.settings.key], outcome))
            return outcome["summary"]

        return {"row": first_divergence(case, run), "new_runs": new_runs}


def stored_summaries(out_dir: Path, cases: list[StabilityCase]) -> dict[str, dict[str, dict[str, Any]]]:
    """The summaries under ``out_dir/runs`` of each case (case id -> run id -> summary), by
    their parameters (the case's, and the bisected key)."""
    import json

    by_parameters = {json.dumps(c.parameters, sort_keys=True): c.case_id for c in cases}
    bisected = cases[0].settings.key if cases else None
    stored: dict[str, dict[str, dict[str, Any]]] = {}
    for path in sorted((Path(out_dir) / RUNS_DIR).glob(f"*/{SUMMARY_FILE}")):
        try:
            summary = json.loads(path.read_text())
            parameters = dict(summary["parameters"])
            parameters.pop(bisected, None)
        except (OSError, ValueError, KeyError, TypeError):
            continue  # unreadable: run again
        case_id = by_parameters.get(json.dumps(parameters, sort_keys=True))
        if case_id is not None:
            stored.setdefault(case_id, {})[path.parent.name] = summary
    return stored


def first_divergence(case: StabilityCase, run: Callable[[RunSpec], dict[str, Any]] | None = None) -> dict[str, Any]:
    """Scan then bisect ``case`` for the lowest diverging value of ``case.settings.key``.

    Returns the case parameters with ``result`` ("diverges", "stable", "diverges at low" or
    "error"), ``last_stable`` and ``first_diverged`` (the bracket, within ``tolerance``),
    where the first diverged run stopped, and the number of runs.
    """
    settings = case.settings
    run = run or (lambda spec: cached_run(spec, Path(case.out_dir)))
    evaluated: dict[float, dict[str, Any]] = {}

    def status(value: float) -> str:
        if value not in evaluated:
            evaluated[value] = run(case.spec(value))
        return evaluated[value].get("status", "error")

    last_stable, first_diverged = None, None
    for value in settings.scan_values():
        state = status(value)
        if state == "error":
            return _case_row(case, "error", last_stable, value, evaluated)
        if state == "diverged":
            first_diverged = value
            break
        last_stable = value
    if first_diverged is None:
        return _case_row(case, "stable", last_stable, None, evaluated)
    if last_stable is None:
        return _case_row(case, "diverges at low", None, first_diverged, evaluated)
    while first_diverged - last_stable > settings.tolerance:
        middle = round(0.5 * (last_stable + first_diverged), bisection_digits(settings.tolerance))
        state = status(middle)
        if state == "error":
            return _case_row(case, "error", last_stable, middle, evaluated)
        if state == "diverged":
            first_diverged = middle
        else:
            last_stable = middle
    return _case_row(case, "diverges", last_stable, first_diverged, evaluated)


def _case_row(
    case: StabilityCase, result: str, last_stable: float | None, first_diverged: float | None, evaluated: dict
) -> dict[str, Any]:
    row: dict[str, Any] = {"case_id": case.case_id, **case.parameters, "result": result}
    row.update(last_stable=last_stable, first_diverged=first_diverged, runs=len(evaluated))
    if first_diverged is not None and first_diverged in evaluated:
        s = evaluated[first_diverged]
        row.update(
            diverged_at_m=s.get("diverged_at_m"),
            diverged_at_s=s.get("diverged_at_s"),
            diverged_magnet=s.get("diverged_magnet"),
        )
    row["evaluated"] = {f"{v:g}": evaluated[v].get("status") for v in sorted(evaluated)}
    return row


def stability_cases(sweep: Sweep, engine: str, out_dir: Path) -> list[StabilityCase]:
    """One case per grid point of ``sweep`` (its ``[bisect]`` key must not be on the grid)."""
    settings = parse_bisect(sweep.bisect)
    if settings.key in sweep.parameter_keys:
        default = "" if "key" in sweep.bisect else f" (the default key: {sweep.name} gives no [bisect] key)"
        raise ScenarioError(
            f"[bisect] key = {settings.key!r}{default} is also a grid key; it must be only the bisected one; allowed: "
            "another [bisect] key, or that key off the grid"
        )
    refuse_unused_keys(sweep.name, [*sweep.parameter_keys, settings.key], engine)
    cases = []
    for point in grid_points(sweep.axes):
        for value in (settings.low, settings.high):  # both ends of the scan valid before anything runs
            make_spec(sweep.base, {**point, settings.key: value}, engine, False)
        cases.append(
            StabilityCase(
                run_id_of(point),
                point,
                sweep.base.to_dict(explicit=True),
                sweep.name,
                str(sweep.base.base_dir),
                engine,
                settings,
                str(out_dir),
            )
        )
    return cases


def run_stability(
    sweep: Sweep, out_dir: Path, engine: str | None = None, executor: Executor | None = None, progress: bool = True
) -> list[dict[str, Any]]:
    """Bisect every case of ``sweep`` (in parallel, one case per worker); write
    ``stability.csv`` and ``stability.json``. Every run is kept under ``OUT/runs`` and
    reused when the study is run again."""
    from orchestrator import engines

    engine = engines.resolve(engine or sweep.engine)
    out_dir = Path(out_dir)
    cases = stability_cases(sweep, engine, out_dir)
    settings = parse_bisect(sweep.bisect)
    own_executor = executor is None
    executor = executor or make_executor()
    rows: dict[str, dict[str, Any]] = {}
    bar = _progress_bar(len(cases), f"stability {sweep.name}", progress)

    def finished(case: StabilityCase, result: dict[str, Any]) -> None:
        if "new_runs" in result:  # computed on a cluster: its runs are written here
            for value, outcome in result["new_runs"]:
                write_run_result(out_dir, case.spec(value), outcome)
            result = result["row"]
        rows[case.case_id] = result
        bar.update(1)

    started = time.perf_counter()
    try:
        with folder_lock(out_dir):  # a second study into the same folder is refused, not run twice
            require_run_paths(out_dir, ["x" * MAX_RUN_ID_CHARS])  # the longest a run id may be
            task: Callable[[StabilityCase], dict[str, Any]] = first_divergence
            if isinstance(executor, DaskExecutor):  # its workers compute only, this process writes every file
                task = with_sent_files(CaseOnWorker(stored_summaries(out_dir, cases)), cases)
            execute_runs(cases, executor, finished, task=task, cost=lambda c: 0.0)
    except WorkerLost as exc:
        raise WorkerLost(
            f"stability {sweep.name}: {exc}; every run done is kept in {out_dir}/runs/: running the study again "
            "resumes from them",
            exc.lost,
        ) from None
    finally:
        bar.close()
        if own_executor:
            executor.shutdown(wait=True, cancel_futures=True)
    ordered = [rows[c.case_id] for c in cases if c.case_id in rows]
    manifest = {**sweep_manifest(sweep, engine, []), "bisect": dataclasses.asdict(settings), "cases": ordered}
    manifest["wall_time_s"] = time.perf_counter() - started
    write_atomic(out_dir / "stability.json", json_bytes(manifest))
    columns = csv_columns(sweep.parameter_keys, [{k: v for k, v in r.items() if k != "evaluated"} for r in ordered])
    columns = [c for c in columns if c not in ("run_id", "status")]
    text = io.StringIO()
    writer = csv.DictWriter(text, fieldnames=columns, extrasaction="ignore", lineterminator="\n")
    writer.writeheader()
    for row in ordered:
        writer.writerow({k: ("" if row.get(k) is None else row.get(k)) for k in columns})
    write_atomic(out_dir / "stability.csv", text.getvalue().encode())
    if progress:
        print(f"stability {sweep.name}: {len(ordered)} cases in {manifest['wall_time_s']:.1f} s -> {out_dir / 'stability.csv'}")
    return ordered
