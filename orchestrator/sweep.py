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
"""

from __future__ import annotations

import csv
import dataclasses
import hashlib
import io
import itertools
import json
import math
import multiprocessing
import os
import re
import tempfile
import time
import traceback
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import Executor, Future, ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from orchestrator.scenario import SCHEMA, Scenario, ScenarioError, load_scenario, read_toml

SWEEP_KEYS = {"description", "base", "engine", "keep_timeseries", "scenario", "grid", "zip", "bisect"}
RUNS_DIR = "runs"
SUMMARY_FILE = "summary.json"
TIMESERIES_FILE = "timeseries.npz"
SCENARIO_FILE = "scenario.json"


# --- the sweep file ---------------------------------------------------------------------------
@dataclass(frozen=True)
class Axis:
    """One axis of the grid: ``keys`` (dotted) varied together through ``values`` (tuples)."""

    keys: tuple[str, ...]
    values: tuple[tuple[Any, ...], ...]


@dataclass(frozen=True)
class Sweep:
    """A validated sweep file."""

    name: str
    description: str
    base: Scenario
    axes: tuple[Axis, ...]
    engine: str | None = None
    keep_timeseries: bool = False
    bisect: dict[str, Any] = field(default_factory=dict)
    path: Path | None = None

    @property
    def parameter_keys(self) -> list[str]:
        return [k for axis in self.axes for k in axis.keys]


@dataclass(frozen=True)
class RunSpec:
    """Everything a worker needs to run one point of a sweep (picklable, no open files)."""

    run_id: str
    parameters: dict[str, Any]  # dotted key -> value
    scenario_values: dict[str, Any]  # Scenario.to_dict() of the run
    scenario_name: str
    base_dir: str
    engine: str
    keep_timeseries: bool

    @property
    def fingerprint(self) -> str:
        """Hash of what determines the result: the scenario values, engine, kept outputs."""
        text = json.dumps([self.scenario_values, self.engine, self.keep_timeseries], sort_keys=True, default=str)
        return hashlib.sha256(text.encode()).hexdigest()[:16]

    def scenario(self) -> Scenario:
        return Scenario.from_dict(self.scenario_values, name=self.scenario_name, base_dir=Path(self.base_dir))

    @property
    def expected_steps(self) -> int:
        """Time steps of the run (for ordering the work, longest first)."""
        run = self.scenario_values.get("run", {})
        length = float(run.get("run_length_m", 750.0))
        speed = float(run.get("speed_kmh", 300.0)) / 3.6
        return int(length / speed / float(run.get("time_step_s", 0.001)))


def split_key(key: str, where: str) -> tuple[str, str]:
    """``"run.speed_kmh"`` -> ``("run", "speed_kmh")``, or a ScenarioError naming ``key``."""
    parts = key.split(".")
    if len(parts) != 2 or parts[0] not in SCHEMA:
        raise ScenarioError(f"{where} key {key!r}: expected 'section.key' with a section in {list(SCHEMA)}")
    if parts[1] not in SCHEMA[parts[0]]:
        raise ScenarioError(f"{where} key {key!r}: unknown key {parts[1]!r} in [{parts[0]}]; allowed: {list(SCHEMA[parts[0]])}")
    return parts[0], parts[1]


def _values_list(key: str, values: Any, where: str) -> list[Any]:
    if not isinstance(values, list) or not values:
        raise ScenarioError(f"{where} {key!r} = {values!r}: expected a non-empty list of values")
    if len({json.dumps(v) for v in values}) != len(values):
        raise ScenarioError(f"{where} {key!r} = {values!r}: the values repeat")
    return values


def parse_axes(grid: Any, zipped: Any) -> tuple[Axis, ...]:
    """The axes of ``[grid]`` (one per key) and ``[zip.<group>]`` (one per group)."""
    axes: list[Axis] = []
    if not isinstance(grid, dict):
        raise ScenarioError(f"[grid] must be a table of 'section.key' = [values], got {grid!r}")
    for key, values in grid.items():
        split_key(key, "[grid]")
        axes.append(Axis((key,), tuple((v,) for v in _values_list(key, values, "[grid]"))))
    if not isinstance(zipped, dict):
        raise ScenarioError(f"[zip] must hold named tables [zip.<group>], got {zipped!r}")
    for group, table in zipped.items():
        where = f"[zip.{group}]"
        if not isinstance(table, dict) or not table:
            raise ScenarioError(f"{where} must be a table of 'section.key' = [values], got {table!r}")
        columns = {}
        for key, values in table.items():
            split_key(key, where)
            columns[key] = _values_list(key, values, where)
        lengths = {k: len(v) for k, v in columns.items()}
        if len(set(lengths.values())) != 1:
            raise ScenarioError(f"{where}: the lists must have the same length to be zipped, got {lengths}")
        axes.append(Axis(tuple(columns), tuple(zip(*columns.values()))))
    keys = [k for a in axes for k in a.keys]
    repeated = sorted({k for k in keys if keys.count(k) > 1})
    if repeated:
        raise ScenarioError(f"sweep keys {repeated} appear on more than one axis ([grid] and [zip])")
    return tuple(axes)


def sweep_from_dict(data: dict[str, Any], name: str, base_dir: Path) -> Sweep:
    """Validate a parsed sweep file (``base_dir`` resolves the base scenario path)."""
    unknown = sorted(set(data) - SWEEP_KEYS)
    if unknown:
        raise ScenarioError(f"sweep {name!r}: unknown keys {unknown}; allowed: {sorted(SWEEP_KEYS)}")
    description = data.get("description", "")
    if not isinstance(description, str):
        raise ScenarioError(f"description = {description!r}: expected a string")
    base_path = data.get("base")
    if base_path is not None and not isinstance(base_path, str):
        raise ScenarioError(f"base = {base_path!r}: expected a path to a scenario TOML file")
    base = load_scenario(base_dir / base_path) if base_path else Scenario.from_dict({}, name=name, base_dir=base_dir)
    inline = data.get("scenario", {})
    if not isinstance(inline, dict) or not all(isinstance(t, dict) for t in inline.values()):
        raise ScenarioError(f"[scenario] must hold scenario sections such as [scenario.run], got {inline!r}")
    base = base.with_values(**inline) if inline else base
    base = base.renamed(name)
    engine = data.get("engine")
    if engine is not None and not isinstance(engine, str):
        raise ScenarioError(f"engine = {engine!r}: expected an engine name")
    keep = data.get("keep_timeseries", False)
    if not isinstance(keep, bool):
        raise ScenarioError(f"keep_timeseries = {keep!r}: expected true or false")
    bisect = data.get("bisect", {})
    if not isinstance(bisect, dict):
        raise ScenarioError(f"[bisect] must be a table, got {bisect!r}")
    axes = parse_axes(data.get("grid", {}), data.get("zip", {}))
    return Sweep(name, description, base, axes, engine, keep, bisect, base_dir / f"{name}.toml")


def load_sweep(path: str | Path) -> Sweep:
    """Read and validate a sweep TOML file (every run is validated by :func:`expand_runs`)."""
    path = Path(path)
    sweep = sweep_from_dict(read_toml(path, "sweep"), name=path.stem, base_dir=path.resolve().parent)
    return dataclasses.replace(sweep, path=path.resolve())


# --- the runs of a sweep ----------------------------------------------------------------------
def format_value(value: Any) -> str:
    """A short text of a parameter value for run ids (300.0 -> '300', 'linear' -> 'linear')."""
    if isinstance(value, float):
        return f"{value:g}"
    return str(value)


def run_id_of(parameters: dict[str, Any]) -> str:
    """A readable, file-safe run id: ``speed_kmh-300__em_model-linear``."""
    text = "__".join(f"{key.split('.')[-1]}-{format_value(v)}" for key, v in parameters.items()) or "base"
    return re.sub(r"[^A-Za-z0-9._=-]", "_", text)


def grid_points(axes: Iterable[Axis]) -> Iterator[dict[str, Any]]:
    """Every combination of the axes, as ``{dotted key: value}`` (last axis varies fastest)."""
    axes = list(axes)
    for combo in itertools.product(*(a.values for a in axes)):
        point: dict[str, Any] = {}
        for axis, values in zip(axes, combo):
            point.update(zip(axis.keys, values))
        yield point


def sections_of(parameters: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """``{"run.speed_kmh": 300}`` -> ``{"run": {"speed_kmh": 300}}``."""
    sections: dict[str, dict[str, Any]] = {}
    for key, value in parameters.items():
        section, name = split_key(key, "sweep")
        sections.setdefault(section, {})[name] = value
    return sections


def make_spec(
    base: Scenario, parameters: dict[str, Any], engine: str, keep_timeseries: bool, run_id: str | None = None
) -> RunSpec:
    """The validated run of ``base`` with ``parameters``; a ScenarioError names the run."""
    run_id = run_id or run_id_of(parameters)
    try:
        scenario = base.with_values(**sections_of(parameters))
    except ScenarioError as exc:
        raise ScenarioError(f"sweep {base.name!r}, run {run_id} {parameters}: {exc}") from None
    return RunSpec(run_id, dict(parameters), scenario.to_dict(), base.name, str(base.base_dir), engine, keep_timeseries)


def expand_runs(sweep: Sweep, engine: str) -> list[RunSpec]:
    """All runs of ``sweep`` with ``engine``, each validated."""
    specs = [make_spec(sweep.base, p, engine, sweep.keep_timeseries) for p in grid_points(sweep.axes)]
    ids = [s.run_id for s in specs]
    if len(set(ids)) != len(ids):
        raise ScenarioError(f"sweep {sweep.name!r}: run ids repeat: {sorted({i for i in ids if ids.count(i) > 1})}")
    return specs


# --- running one point (in a worker process) --------------------------------------------------
def execute_run(spec: RunSpec) -> dict[str, Any]:
    """Run one spec and return ``{"summary", "time", "channels"}`` (time series only when kept).

    Never raises: an error comes back as a summary with status "error" and the traceback.
    """
    from orchestrator import engines
    from orchestrator.results import summarize

    try:
        result = engines.run(spec.scenario(), spec.engine, progress=False)
        summary = summarize(result)
    except Exception as exc:  # noqa: BLE001 - one bad run must not stop the sweep
        return {"summary": {"status": "error", "error": f"{type(exc).__name__}: {exc}", "traceback": traceback.format_exc()}}
    outcome: dict[str, Any] = {"summary": summary}
    if spec.keep_timeseries:
        outcome["time"] = result.time
        outcome["channels"] = result.channels
    return outcome


# --- files ------------------------------------------------------------------------------------
def write_atomic(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` via a temporary file in the same folder and a rename."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _json_bytes(obj: Any) -> bytes:
    def clean(v: Any) -> Any:
        if isinstance(v, float) and not math.isfinite(v):
            return None
        if isinstance(v, np.generic):
            return clean(v.item())
        if isinstance(v, dict):
            return {k: clean(x) for k, x in v.items()}
        if isinstance(v, (list, tuple)):
            return [clean(x) for x in v]
        return v

    return (json.dumps(clean(obj), indent=2) + "\n").encode()


def run_dir(out_dir: Path, run_id: str) -> Path:
    return Path(out_dir) / RUNS_DIR / run_id


def write_run_result(out_dir: Path, spec: RunSpec, outcome: dict[str, Any]) -> dict[str, Any]:
    """Write one finished run (``summary.json`` last, so it marks the run as done)."""
    folder = run_dir(out_dir, spec.run_id)
    summary = {"run_id": spec.run_id, **outcome["summary"], "parameters": spec.parameters, "fingerprint": spec.fingerprint}
    write_atomic(
        folder / SCENARIO_FILE,
        _json_bytes({"name": spec.scenario_name, "base_dir": spec.base_dir, "values": spec.scenario_values}),
    )
    if "time" in outcome:
        buffer = io.BytesIO()
        np.savez_compressed(buffer, time=outcome["time"], **outcome["channels"])
        write_atomic(folder / TIMESERIES_FILE, buffer.getvalue())
    if summary.get("status") == "error":
        write_atomic(folder / "error.json", _json_bytes(summary))
        (folder / SUMMARY_FILE).unlink(missing_ok=True)
    else:
        write_atomic(folder / SUMMARY_FILE, _json_bytes(summary))
    return summary


def read_summary(out_dir: Path, run_id: str) -> dict[str, Any] | None:
    """The stored summary of a run, or None when there is none (or it is unreadable)."""
    path = run_dir(out_dir, run_id) / SUMMARY_FILE
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def is_done(out_dir: Path, spec: RunSpec) -> bool:
    """True when the run's stored result belongs to this very spec (same fingerprint)."""
    summary = read_summary(out_dir, spec.run_id)
    if summary is None or summary.get("fingerprint") != spec.fingerprint:
        return False
    return not spec.keep_timeseries or (run_dir(out_dir, spec.run_id) / TIMESERIES_FILE).is_file()


def csv_columns(parameter_keys: list[str], summaries: list[dict[str, Any]]) -> list[str]:
    """run_id, status, the parameters, then every summary key in first-seen order."""
    columns = ["run_id", "status", *parameter_keys]
    skip = {"parameters", "traceback"}
    for summary in summaries:
        columns += [k for k in summary if k not in columns and k not in skip]
    return columns


def write_sweep_csv(out_dir: Path, specs: list[RunSpec], parameter_keys: list[str]) -> Path:
    """``OUT/sweep.csv``: one row per run (status "missing" for a run not yet done)."""
    rows = []
    for spec in specs:
        summary = read_summary(out_dir, spec.run_id)
        if summary is None or summary.get("fingerprint") != spec.fingerprint:
            error = _read_error(out_dir, spec.run_id)
            summary = error or {"run_id": spec.run_id, "status": "missing"}
        rows.append({**{k: spec.parameters.get(k) for k in parameter_keys}, **summary})
    columns = csv_columns(parameter_keys, rows)
    text = io.StringIO()
    writer = csv.DictWriter(text, fieldnames=columns, extrasaction="ignore", lineterminator="\n")
    writer.writeheader()
    for row in rows:
        writer.writerow({k: ("" if row.get(k) is None else row.get(k)) for k in columns})
    path = Path(out_dir) / "sweep.csv"
    write_atomic(path, text.getvalue().encode())
    return path


def _read_error(out_dir: Path, run_id: str) -> dict[str, Any] | None:
    try:
        return json.loads((run_dir(out_dir, run_id) / "error.json").read_text())
    except (OSError, ValueError):
        return None


# --- executors --------------------------------------------------------------------------------
class SerialExecutor(Executor):
    """Runs each task at once in this process (``--workers 1``, debugging, tests)."""

    def submit(self, fn: Callable[..., Any], /, *args: Any, **kwargs: Any) -> Future:
        future: Future = Future()
        try:
            future.set_result(fn(*args, **kwargs))
        except BaseException as exc:  # noqa: BLE001 - handed to the caller through the future
            future.set_exception(exc)
        return future


def default_workers() -> int:
    """All the cores this process may use."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


class DaskExecutor(Executor):
    """The tasks go to a Dask distributed cluster (``distributed.Client(address)``); the
    futures are concurrent.futures ones, so :func:`execute_runs` works unchanged."""

    def __init__(self, address: str) -> None:
        try:
            from distributed import Client
        except ImportError:
            raise ScenarioError("--scheduler needs Dask: pip install 'maglev-cosim[dask]'") from None
        try:
            self.client = Client(address)
        except (OSError, TimeoutError, ValueError) as exc:
            raise ScenarioError(f"--scheduler {address!r}: cannot reach the Dask scheduler: {exc}") from None
        self._executor = self.client.get_executor(pure=False)  # every run is a task of its own
        self._submitted: list[Future] = []

    def submit(self, fn: Callable[..., Any], /, *args: Any, **kwargs: Any) -> Future:
        future = self._executor.submit(fn, *args, **kwargs)
        self._submitted.append(future)
        return future

    def shutdown(self, wait: bool = True, *, cancel_futures: bool = False) -> None:
        if cancel_futures:
            for future in self._submitted:
                future.cancel()
        self._executor.shutdown(wait=wait)
        self.client.close()


def make_executor(workers: int | None = None, scheduler: str | None = None) -> Executor:
    """A process pool of ``workers`` (default: all cores); 1 worker runs in this process.

    ``scheduler``: the address of a Dask scheduler (e.g. ``tcp://10.0.0.5:8786``); the runs
    go to its workers instead, and ``workers`` is ignored.
    """
    if scheduler is not None:
        return DaskExecutor(scheduler)
    workers = workers or default_workers()
    if workers < 1:
        raise ScenarioError(f"--workers {workers!r}: allowed: a whole number >= 1")
    if workers == 1:
        return SerialExecutor()
    return ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn"))


def execute_runs(
    items: list[Any],
    executor: Executor,
    on_done: Callable[[Any, Any], None],
    task: Callable[[Any], Any] = execute_run,
    cost: Callable[[Any], float] = lambda spec: spec.expected_steps,
) -> None:
    """Submit ``task(item)`` for every item (costliest first) to ``executor``; call
    ``on_done(item, outcome)`` in this process as each one finishes.

    On an interruption the tasks not yet started are cancelled; finished ones were handed
    to ``on_done`` already.
    """
    futures: dict[Future, Any] = {}
    try:
        for item in sorted(items, key=lambda i: -cost(i)):
            future = executor.submit(task, item)
            if future.done():  # an in-process executor: hand it over before the next one starts
                on_done(item, future.result())
            else:
                futures[future] = item
        for future in as_completed(futures):
            on_done(futures[future], future.result())
    except BaseException:
        for future in futures:
            future.cancel()
        raise


# --- the sweep command ------------------------------------------------------------------------
def _progress_bar(total: int, desc: str, show: bool):
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit="run", disable=not show, dynamic_ncols=True)


def run_sweep(
    sweep: Sweep,
    out_dir: Path,
    engine: str | None = None,
    executor: Executor | None = None,
    progress: bool = True,
) -> list[dict[str, Any]]:
    """Run every not-yet-done run of ``sweep`` into ``out_dir``; return all summaries.

    Writes ``sweep.json`` (what the sweep is), the runs as they finish, then ``sweep.csv``
    (also after an interruption, with the runs done so far).
    """
    from orchestrator import engines

    engine = engine or sweep.engine or engines.default_engine()
    if engine not in engines.available():
        raise ScenarioError(f"engine {engine!r} is not available; choose one of {sorted(engines.available())}")
    out_dir = Path(out_dir)
    specs = expand_runs(sweep, engine)
    write_atomic(out_dir / "sweep.json", _json_bytes(sweep_manifest(sweep, engine, specs)))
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
            execute_runs(pending, executor, finished)
    finally:
        bar.close()
        if own_executor:
            executor.shutdown(wait=True, cancel_futures=True)
        write_sweep_csv(out_dir, specs, sweep.parameter_keys)
    if progress:
        skipped = len(specs) - len(pending)
        print(
            f"sweep {sweep.name}: {len(specs)} runs ({skipped} already done), {counts} in {time.perf_counter() - started:.1f} s"
            f" -> {out_dir / 'sweep.csv'}"
        )
    return [read_summary(out_dir, s.run_id) or {"run_id": s.run_id, "status": "error"} for s in specs]


def sweep_manifest(sweep: Sweep, engine: str, specs: list[RunSpec]) -> dict[str, Any]:
    """What ``sweep.json`` holds: the sweep's name, description, engine, axes and run ids."""
    return {
        "name": sweep.name,
        "description": sweep.description,
        "source": str(sweep.path) if sweep.path else None,
        "engine": engine,
        "keep_timeseries": sweep.keep_timeseries,
        "parameter_keys": sweep.parameter_keys,
        "axes": [{"keys": list(a.keys), "values": [list(v) for v in a.values]} for a in sweep.axes],
        "runs": [s.run_id for s in specs],
    }


def read_sweep_csv(path: Path) -> list[dict[str, Any]]:
    """Rows of a ``sweep.csv`` with numbers parsed (empty cells -> None)."""

    def parse(text: str) -> Any:
        if text == "":
            return None
        try:
            return int(text)
        except ValueError:
            pass
        try:
            return float(text)
        except ValueError:
            return {"True": True, "False": False}.get(text, text)

    with open(path, newline="") as f:
        return [{k: parse(v) for k, v in row.items()} for row in csv.DictReader(f)]


def known_values(values: dict[str, Any]) -> dict[str, Any]:
    """Stored scenario values without the keys the current schema no longer has (older runs)."""
    out: dict[str, Any] = {k: v for k, v in values.items() if not isinstance(v, dict)}
    for section, table in values.items():
        if isinstance(table, dict) and section in SCHEMA:
            out[section] = {k: v for k, v in table.items() if k in SCHEMA[section]}
    return out


def load_run_result(out_dir: Path, run_id: str):
    """The :class:`~orchestrator.results.RunResult` of a run whose time series was kept."""
    from orchestrator.results import Divergence, RunResult

    folder = run_dir(out_dir, run_id)
    summary = json.loads((folder / SUMMARY_FILE).read_text())
    stored = json.loads((folder / SCENARIO_FILE).read_text())
    scenario = Scenario.from_dict(known_values(stored["values"]), name=stored["name"], base_dir=Path(stored.get("base_dir", ".")))
    with np.load(folder / TIMESERIES_FILE) as data:
        time_s = data["time"]
        channels = {k: data[k] for k in data.files if k != "time"}
    divergence = None
    if summary.get("status") == "diverged":
        divergence = Divergence(
            summary["diverged_at_s"],
            summary.get("diverged_at_x_m") or 0.0,
            summary["diverged_at_m"],
            summary.get("diverged_reason") or "diverged",
            summary.get("diverged_magnet"),
            summary.get("diverged_bogie"),
        )
    return RunResult(scenario, summary.get("engine", "?"), time_s, channels, summary.get("wall_time_s", 0.0), divergence)


# --- stability: the first speed at which a case diverges -------------------------------------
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


def parse_bisect(table: dict[str, Any]) -> BisectSettings:
    """Validate ``[bisect]``; errors name the key and value."""
    allowed = {f.name for f in dataclasses.fields(BisectSettings)}
    for key, value in table.items():
        if key not in allowed:
            raise ScenarioError(f"[bisect] unknown key {key!r} = {value!r}; allowed keys: {sorted(allowed)}")
        if key != "key" and (isinstance(value, bool) or not isinstance(value, (int, float)) or value <= 0):
            raise ScenarioError(f"[bisect] {key} = {value!r}: expected a number > 0")
    settings = BisectSettings(**table)
    split_key(settings.key, "[bisect]")
    if settings.low >= settings.high:
        raise ScenarioError(f"[bisect] low = {settings.low!r}, high = {settings.high!r}: allowed: low < high")
    return settings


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
        return make_spec(
            base, parameters, self.engine, False, run_id=f"{self.case_id}__{self.settings.key.split('.')[-1]}-{value:g}"
        )


def cached_run(spec: RunSpec, out_dir: Path) -> dict[str, Any]:
    """The summary of ``spec``: read from ``out_dir`` when done, else run and write it."""
    if is_done(out_dir, spec):
        return read_summary(out_dir, spec.run_id) or {}
    return write_run_result(out_dir, spec, execute_run(spec))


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
        middle = round(0.5 * (last_stable + first_diverged), 3)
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
        raise ScenarioError(f"[bisect] key = {settings.key!r} is also a grid key; it must be only the bisected one")
    cases = []
    for point in grid_points(sweep.axes):
        make_spec(sweep.base, {**point, settings.key: settings.low}, engine, False)  # validate early
        cases.append(
            StabilityCase(
                run_id_of(point),
                point,
                sweep.base.to_dict(),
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

    engine = engine or sweep.engine or engines.default_engine()
    if engine not in engines.available():
        raise ScenarioError(f"engine {engine!r} is not available; choose one of {sorted(engines.available())}")
    out_dir = Path(out_dir)
    cases = stability_cases(sweep, engine, out_dir)
    settings = parse_bisect(sweep.bisect)
    own_executor = executor is None
    executor = executor or make_executor()
    rows: dict[str, dict[str, Any]] = {}
    bar = _progress_bar(len(cases), f"stability {sweep.name}", progress)

    def finished(case: StabilityCase, row: dict[str, Any]) -> None:
        rows[case.case_id] = row
        bar.update(1)

    started = time.perf_counter()
    try:
        execute_runs(cases, executor, finished, task=first_divergence, cost=lambda c: 0.0)
    finally:
        bar.close()
        if own_executor:
            executor.shutdown(wait=True, cancel_futures=True)
    ordered = [rows[c.case_id] for c in cases if c.case_id in rows]
    manifest = {**sweep_manifest(sweep, engine, []), "bisect": dataclasses.asdict(settings), "cases": ordered}
    manifest["wall_time_s"] = time.perf_counter() - started
    write_atomic(out_dir / "stability.json", _json_bytes(manifest))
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


# --- command line -----------------------------------------------------------------------------
DEFAULT_STABILITY_FILE = Path("scenarios") / "sweeps" / "stability.toml"


def _run_from_args(args: Any, runner: Any) -> tuple[Sweep, list[dict[str, Any]]]:
    """Load the sweep file named on the command line and run ``runner`` (run_sweep or
    run_stability) on the executor the options ask for, shutting it down afterwards."""
    sweep = load_sweep(args.sweep)
    out = Path(args.out) if args.out else Path("results") / "sweeps" / sweep.name
    executor = make_executor(args.workers, args.scheduler)
    try:
        return sweep, runner(sweep, out, engine=args.engine, executor=executor, progress=not args.quiet)
    finally:
        executor.shutdown(wait=False, cancel_futures=True)


def cmd_sweep(args: Any) -> int:
    from orchestrator.results import EXIT_ERROR, EXIT_OK

    _sweep, summaries = _run_from_args(args, run_sweep)
    return EXIT_ERROR if any(s.get("status") == "error" for s in summaries) else EXIT_OK


def cmd_stability(args: Any) -> int:
    from orchestrator.results import EXIT_ERROR, EXIT_OK

    sweep, rows = _run_from_args(args, run_stability)
    for row in rows:
        text = {k: v for k, v in row.items() if k in (*sweep.parameter_keys, "result", "last_stable", "first_diverged")}
        print("  ", text)
    return EXIT_ERROR if any(r.get("result") == "error" for r in rows) else EXIT_OK


def _add_run_options(parser: Any, workers_help: str, engine_help: str) -> None:
    """Options that ``maglev sweep`` and ``maglev stability`` share."""
    parser.add_argument("--workers", type=int, help=workers_help)
    parser.add_argument("--scheduler", metavar="ADDRESS", help="run on a Dask distributed cluster (scheduler address)")
    parser.add_argument("--out", help="output folder (default results/sweeps/<sweep name>)")
    parser.add_argument("--engine", help=engine_help)
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def add_sweep_parser(sub: Any) -> None:
    """Register ``maglev sweep`` and ``maglev stability`` on the CLI's subparsers."""
    sweep = sub.add_parser("sweep", help="run a parametric sweep (grid of scenarios) on all cores, resumable")
    sweep.add_argument("sweep", help="sweep TOML file (e.g. scenarios/sweeps/fig9.toml)")
    _add_run_options(
        sweep,
        "parallel worker processes (default: all cores; 1 = in this process)",
        "engine for every run (default: the sweep file's, else the default engine)",
    )
    sweep.set_defaults(func=cmd_sweep)

    stab = sub.add_parser("stability", help="bisect the speed at which each case first diverges (stability map)")
    stab.add_argument("sweep", nargs="?", default=str(DEFAULT_STABILITY_FILE), help="stability TOML file with [bisect]")
    _add_run_options(stab, "parallel worker processes (default: all cores)", "engine for every run")
    stab.set_defaults(func=cmd_stability)
