"""One run of a sweep (in a worker process) and the whole sweep (:func:`run_sweep`)."""

from __future__ import annotations

import sys
import time
import traceback
from concurrent.futures import Executor
from pathlib import Path
from typing import Any

from orchestrator.code_version import code_identity
from orchestrator.files import WriteError, write_atomic
from orchestrator.sweep.dask_cluster import DaskExecutor
from orchestrator.sweep.definition import RunSpec, Sweep, expand_runs
from orchestrator.sweep.executors import WorkerLost, execute_runs, make_executor
from orchestrator.sweep.sent_files import with_sent_files
from orchestrator.sweep.store import (
    folder_lock,
    is_done,
    json_bytes,
    require_run_paths,
    sweep_manifest,
    sweep_rows,
    write_run_result,
    write_sweep_csv,
    write_sweep_parquet,
)


def execute_run(spec: RunSpec) -> dict[str, Any]:
    """Run one spec and return ``{"summary", "time", "channels"}`` (time series only when kept).

    Never raises: an error comes back as a summary with status "error" and the traceback;
    only a Ctrl-C (a run that stopped as interrupted) raises KeyboardInterrupt, so that the
    half-done run is not stored as done.
    """
    from orchestrator import engines
    from orchestrator.results import summarize

    try:
        result = engines.run(spec.scenario(), spec.engine, progress=False)
        summary = summarize(result)
    except Exception as exc:  # noqa: BLE001 - one bad run must not stop the sweep
        error = {"status": "error", "error": f"{type(exc).__name__}: {exc}", "traceback": traceback.format_exc()}
        return {"summary": {**error, "computed_by": code_identity()}}
    if result.interrupted:
        raise KeyboardInterrupt
    outcome: dict[str, Any] = {"summary": summary}  # its computed_by: the code, the host, the FMUs
    if spec.keep_timeseries:
        outcome["time"] = result.time
        outcome["channels"] = result.channels
    return outcome


def _progress_bar(total: int, desc: str, show: bool):
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit="run", disable=not show, dynamic_ncols=True)


def run_sweep(
    sweep: Sweep,
    out_dir: Path,
    engine: str | None = None,
    executor: Executor | None = None,
    progress: bool = True,
    parquet: bool = False,
    specs: list[RunSpec] | None = None,
) -> tuple[list[str], list[dict[str, Any]]]:
    """Run every not-yet-done run of ``sweep`` into ``out_dir``; return the sweep table
    ``(columns, rows)`` (:func:`orchestrator.sweep.store.sweep_rows`). ``specs``: the runs of
    ``expand_runs(sweep, engine)`` when the caller has made them already.

    Writes ``sweep.json`` (what the sweep is), the runs as they finish, then ``sweep.csv``
    (with ``parquet`` also ``sweep.parquet``), also after an interruption, with the runs
    done so far.
    """
    from orchestrator import engines

    engine = engines.resolve(engine or sweep.engine)
    out_dir = Path(out_dir)
    specs = expand_runs(sweep, engine) if specs is None else specs
    with folder_lock(out_dir):  # a second sweep into the same folder is refused, not run twice
        require_run_paths(out_dir, [s.run_id for s in specs])
        write_atomic(out_dir / "sweep.json", json_bytes(sweep_manifest(sweep, engine, specs)))
        pending = [s for s in specs if not is_done(out_dir, s)]
        own_executor = executor is None
        executor = executor or make_executor()
        started = time.perf_counter()
        counts = {"ok": 0, "diverged": 0, "error": 0}
        bar = _progress_bar(len(pending), f"sweep {sweep.name}", progress)

        def finished(spec: RunSpec, outcome: dict[str, Any]) -> None:
            summary = write_run_result(out_dir, spec, outcome)
            status = summary.get("status", "error")
            counts[status] = counts.get(status, 0) + 1
            bar.set_postfix(counts, refresh=False)
            bar.update(1)

        try:
            if pending:
                # workers of a cluster may not see this machine's files: the files the runs name go with them
                task = with_sent_files(execute_run, pending) if isinstance(executor, DaskExecutor) else execute_run
                execute_runs(pending, executor, finished, task=task)
        except WriteError as exc:  # a full disk: say what is kept
            done = len(specs) - len(pending) + sum(counts.values())
            kept = f"runs done before: {done}, kept in {out_dir}/runs/; running the sweep again resumes"
            raise exc.with_note(kept) from None
        except WorkerLost as exc:
            done = len(specs) - len(pending) + sum(counts.values())
            kept = (
                f"the {done} runs done are kept in {out_dir}/ (runs/, sweep.csv): running the sweep again resumes with the "
                f"{len(specs) - done} others"
                if done
                else f"no run was done yet: running the sweep again runs all {len(specs)}"
            )
            raise WorkerLost(f"sweep {sweep.name}: {exc}; {kept}", exc.lost) from None
        finally:
            bar.close()
            if own_executor:
                executor.shutdown(wait=True, cancel_futures=True)
            table = sweep_rows(out_dir, specs, sweep.parameter_keys)
            ending = sys.exc_info()[1]  # what stops the sweep, if anything (an interruption, a full disk, a lost worker)
            try:
                write_sweep_csv(out_dir, table)
                if parquet:
                    write_sweep_parquet(out_dir, table, sweep.parameter_keys)
            except WriteError:
                if ending is None:
                    raise  # else the first error is the one to tell (sweep.csv stays as it was)
    if progress:
        skipped = len(specs) - len(pending)
        done = ", ".join(f"{n} {status}" for status, n in counts.items())
        print(
            f"sweep {sweep.name}: {len(specs)} runs ({skipped} already done; now {done}) in "
            f"{time.perf_counter() - started:.1f} s -> {out_dir / 'sweep.csv'}"
        )
    return table
