"""The files of a sweep: one folder per run (``summary.json`` last), ``sweep.csv``, and
reading them back. Every file is written whole or not at all (:func:`write_atomic`)."""

from __future__ import annotations

import csv
import io
import json
import math
import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

from orchestrator.files import parquet_bytes, replace_files, write_atomic
from orchestrator.scenario import SCHEMA, Scenario, ScenarioError
from orchestrator.sweep.definition import RunSpec, Sweep

RUNS_DIR = "runs"
SUMMARY_FILE = "summary.json"
TIMESERIES_FILE = "timeseries.npz"
SCENARIO_FILE = "scenario.json"
ERROR_FILE = "error.json"


def json_bytes(obj: Any) -> bytes:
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
    """Write one finished run as one set (:func:`~orchestrator.files.replace_files`):
    ``scenario.json``, ``timeseries.npz`` when kept, then ``summary.json`` (or ``error.json``),
    which marks the run as done; the files of an earlier run in its folder that this one does
    not write go."""
    summary = {"run_id": spec.run_id, **outcome["summary"], "parameters": spec.parameters, "fingerprint": spec.fingerprint}
    files = {SCENARIO_FILE: json_bytes({"name": spec.scenario_name, "base_dir": spec.base_dir, "values": spec.scenario_values})}
    if "time" in outcome:
        buffer = io.BytesIO()
        np.savez_compressed(buffer, time=outcome["time"], **outcome["channels"])
        files[TIMESERIES_FILE] = buffer.getvalue()
    files[ERROR_FILE if summary.get("status") == "error" else SUMMARY_FILE] = json_bytes(summary)
    replace_files(run_dir(out_dir, spec.run_id), files, remove=(TIMESERIES_FILE, SUMMARY_FILE, ERROR_FILE))
    return summary


LOCK_FILE = ".maglev.lock"  # in a sweep's folder: held by the process that writes there


@contextmanager
def folder_lock(out_dir: Path) -> Iterator[None]:
    """Hold ``OUT/.maglev.lock`` within the block: a second sweep or stability study into the
    same folder is refused at once (a ScenarioError naming the folder and the process that
    writes there) instead of running every run a second time. The lock is the operating
    system's (``flock``): it goes with the process however that ends, kill -9 included. Where
    there is no ``fcntl`` (Windows) there is no lock."""
    try:
        import fcntl
    except ImportError:
        yield
        return
    Path(out_dir).mkdir(parents=True, exist_ok=True)
    fd = os.open(Path(out_dir) / LOCK_FILE, os.O_RDWR | os.O_CREAT, 0o666)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 64, 0).decode(errors="replace").strip() or "?"
            raise ScenarioError(
                f"--out {str(out_dir)!r}: another maglev sweep or stability (process {holder}) is writing there; "
                "allowed: wait for it to end (running this again then resumes), or another folder"
            ) from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        yield
    finally:
        os.close(fd)  # releases the lock


def require_run_paths(out_dir: Path, run_ids: list[str]) -> None:
    """A ScenarioError before any run if the files of a run would have a path (or the run's
    folder a name) too long for the file system of ``out_dir`` (an existing folder), which
    would fail only once the run was computed."""
    try:
        name_max, path_max = os.pathconf(out_dir, "PC_NAME_MAX"), os.pathconf(out_dir, "PC_PATH_MAX")
    except (OSError, ValueError, AttributeError):  # not known here (e.g. Windows)
        return
    longest = max(run_ids, key=len, default="")
    probe = Path(out_dir).resolve() / RUNS_DIR / longest / f".{TIMESERIES_FILE}.{2**22}-0123abcd.tmp"  # the longest file
    if len(longest.encode()) > name_max or len(str(probe).encode()) >= path_max:
        raise ScenarioError(
            f"--out {str(out_dir)!r}: the files of run {longest} would have paths of {len(str(probe).encode())} bytes; "
            f"this file system allows {path_max - 1} ({name_max} per name); allowed: a folder with a shorter path"
        )


def read_summary(out_dir: Path, run_id: str) -> dict[str, Any] | None:
    """The stored summary of a run, or None when there is none (or it is unreadable)."""
    path = run_dir(out_dir, run_id) / SUMMARY_FILE
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def is_done(out_dir: Path, spec: RunSpec) -> bool:
    """True when the run's stored result belongs to this very spec (its fingerprint: :meth:`RunSpec.accepts`)."""
    summary = read_summary(out_dir, spec.run_id)
    if summary is None or not spec.accepts(summary.get("fingerprint")):
        return False
    return not spec.keep_timeseries or (run_dir(out_dir, spec.run_id) / TIMESERIES_FILE).is_file()


def csv_columns(parameter_keys: list[str], summaries: list[dict[str, Any]]) -> list[str]:
    """run_id, status, the parameters, then every summary key in first-seen order."""
    columns = ["run_id", "status", *parameter_keys]
    skip = {"parameters", "traceback", "computed_by"}
    for summary in summaries:
        columns += [k for k in summary if k not in columns and k not in skip]
    return columns


def sweep_rows(out_dir: Path, specs: list[RunSpec], parameter_keys: list[str]) -> tuple[list[str], list[dict[str, Any]]]:
    """``(columns, rows)`` of the sweep table: one row per run (status "missing" for a run
    not yet done), the columns of :func:`csv_columns`."""
    rows = []
    for spec in specs:
        summary = read_summary(out_dir, spec.run_id)
        if summary is None or not spec.accepts(summary.get("fingerprint")):
            error = _read_error(out_dir, spec.run_id)
            summary = error or {"run_id": spec.run_id, "status": "missing"}
        rows.append({**{k: spec.parameters.get(k) for k in parameter_keys}, **summary})
    columns = csv_columns(parameter_keys, rows)
    return columns, [{k: row.get(k) for k in columns} for row in rows]


def write_sweep_csv(out_dir: Path, table: tuple[list[str], list[dict[str, Any]]]) -> Path:
    """``OUT/sweep.csv``: the sweep table ``(columns, rows)`` of :func:`sweep_rows`, empty
    cells for null."""
    columns, rows = table
    text = io.StringIO()
    writer = csv.DictWriter(text, fieldnames=columns, extrasaction="ignore", lineterminator="\n")
    writer.writeheader()
    for row in rows:
        writer.writerow({k: ("" if row.get(k) is None else row.get(k)) for k in columns})
    path = Path(out_dir) / "sweep.csv"
    write_atomic(path, text.getvalue().encode())
    return path


def sweep_frame(columns: list[str], rows: list[dict[str, Any]]):
    """The sweep table as a pandas DataFrame indexed by ``run_id`` (nullable column types:
    a metric that is null for some runs stays a number column)."""
    import pandas as pd

    frame = pd.DataFrame.from_records(rows, columns=columns).convert_dtypes()
    for name in frame.columns:  # a column that mixes kinds of values (rare) becomes text
        kinds = {type(v) for v in frame[name] if v is not None and v is not pd.NA}
        if frame[name].dtype == object and len(kinds) > 1:
            frame[name] = frame[name].map(lambda v: None if v is None or v is pd.NA else str(v)).astype("string")
    return frame.set_index("run_id")


def write_sweep_parquet(out_dir: Path, table: tuple[list[str], list[dict[str, Any]]], parameter_keys: list[str]) -> Path:
    """``OUT/sweep.parquet``: the table of ``sweep.csv`` with typed columns (pyarrow)."""
    columns, rows = table
    path = Path(out_dir) / "sweep.parquet"
    write_atomic(path, parquet_bytes(sweep_frame(columns, rows).reset_index(), {"parameter_keys": parameter_keys}))
    return path


def _read_error(out_dir: Path, run_id: str) -> dict[str, Any] | None:
    try:
        return json.loads((run_dir(out_dir, run_id) / ERROR_FILE).read_text())
    except (OSError, ValueError):
        return None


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
    """Stored scenario values without the keys the current schema no longer has (older runs),
    nor the default of two conflicting keys that older versions stored beside the other."""
    out: dict[str, Any] = {k: v for k, v in values.items() if not isinstance(v, dict)}
    for section, table in values.items():
        if isinstance(table, dict) and section in SCHEMA:
            out[section] = {k: v for k, v in table.items() if k in SCHEMA[section]}
    # older versions stored the default profile beside a file, the default ratio beside a girder by mass
    for section, used, unused in (("irregularity", "file", "profile"), ("guideway", "mass_t_per_m", "deflection_ratio")):
        if used in out.get(section, {}):
            out[section].pop(unused, None)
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
