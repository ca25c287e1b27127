"""Parametric sweeps: a base scenario run over a grid of values, on all cores, resumable.

A sweep file is TOML::

    description = "Fig. 9: speed sweep"
    base = "../fig7_kimm02_300kmh.toml"   # optional base scenario, relative to this file
    engine = "monolithic"                 # optional; default engines.default_engine()
    keep_timeseries = false               # keep each run's time series (timeseries.npz)

    [scenario.run]                        # optional inline overrides of the base scenario
    run_length_m = 750

    [grid]                                # one axis per key: the runs are the product of all axes
    "run.speed_kmh" = [50, 100, 150]
    "run.em_model" = ["linear", "nonlinear"]

    [zip.gap]                             # a named group of keys varied together: one axis
    "vehicle.z0_mm" = [8, 10, 12, 16]
    "vehicle.i0_a" = [15.56, 19.45, 23.33, 31.11]

Keys are ``"section.key"`` of a scenario (see :mod:`orchestrator.scenario`); every run is
validated with :meth:`Scenario.with_values` before anything starts.

Each finished run is written at once to ``OUT/runs/<run-id>/`` (``scenario.json``,
``timeseries.npz`` when kept, then ``summary.json`` last, each written to a temporary file
and renamed), so an interrupted sweep loses no finished run and running it again skips every
run whose ``summary.json`` matches the run's fingerprint (scenario values + engine).
``OUT/sweep.csv`` has one row per run: run id, status, parameters, every summary metric.

Execution is pluggable: :func:`execute_runs` takes the run specs and any
:class:`concurrent.futures.Executor` (a process pool here; a Dask ``Client.get_executor()``
is used by the ``--scheduler`` option, since the parent process writes all files).

The modules, in the order a sweep goes through them:

* :mod:`~orchestrator.sweep.definition`: the sweep file, its axes and the runs it expands to;
* :mod:`~orchestrator.sweep.executors`: where the runs execute (this process, a process
  pool, a Dask cluster);
* :mod:`~orchestrator.sweep.runner`: one run in a worker, and :func:`run_sweep`;
* :mod:`~orchestrator.sweep.store`: the files of a sweep (run folders, ``sweep.csv``) and
  reading them back;
* :mod:`~orchestrator.sweep.stability`: ``[bisect]`` studies, the first diverging speed.
"""

from orchestrator.sweep.dask_cluster import DaskExecutor
from orchestrator.sweep.definition import (
    SWEEP_KEYS,
    Axis,
    RunSpec,
    Sweep,
    expand_runs,
    format_value,
    grid_points,
    load_sweep,
    make_spec,
    parse_axes,
    run_id_of,
    sections_of,
    split_key,
    sweep_from_dict,
    sweep_from_grid,
)
from orchestrator.sweep.executors import (
    SerialExecutor,
    WorkerLost,
    WorkerPool,
    default_workers,
    execute_runs,
    make_executor,
)
from orchestrator.sweep.runner import execute_run, run_sweep
from orchestrator.sweep.stability import (
    BisectSettings,
    StabilityCase,
    cached_run,
    first_divergence,
    parse_bisect,
    run_stability,
    stability_cases,
)
from orchestrator.sweep.store import (
    LOCK_FILE,
    RUNS_DIR,
    SCENARIO_FILE,
    SUMMARY_FILE,
    TIMESERIES_FILE,
    csv_columns,
    folder_lock,
    is_done,
    known_values,
    load_run_result,
    read_summary,
    read_sweep_csv,
    run_dir,
    sweep_frame,
    sweep_manifest,
    sweep_rows,
    write_atomic,
    write_run_result,
    write_sweep_csv,
    write_sweep_parquet,
)

__all__ = [
    "SWEEP_KEYS",
    "Axis",
    "RunSpec",
    "Sweep",
    "expand_runs",
    "format_value",
    "grid_points",
    "load_sweep",
    "make_spec",
    "parse_axes",
    "run_id_of",
    "sections_of",
    "split_key",
    "sweep_from_dict",
    "sweep_from_grid",
    "DaskExecutor",
    "SerialExecutor",
    "WorkerLost",
    "WorkerPool",
    "default_workers",
    "execute_runs",
    "make_executor",
    "execute_run",
    "run_sweep",
    "BisectSettings",
    "StabilityCase",
    "cached_run",
    "first_divergence",
    "parse_bisect",
    "run_stability",
    "stability_cases",
    "LOCK_FILE",
    "RUNS_DIR",
    "SCENARIO_FILE",
    "SUMMARY_FILE",
    "TIMESERIES_FILE",
    "csv_columns",
    "folder_lock",
    "is_done",
    "known_values",
    "load_run_result",
    "read_summary",
    "read_sweep_csv",
    "run_dir",
    "sweep_manifest",
    "sweep_frame",
    "sweep_rows",
    "write_sweep_parquet",
    "write_atomic",
    "write_run_result",
    "write_sweep_csv",
]
