"""Sweep results as the report reads them: rows of ``sweep.csv``, bisection studies
(``stability.json`` and their runs), where peaks occur in kept time series, small statistics."""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from orchestrator.sweep import load_run_result, read_sweep_csv

Row = dict[str, Any]

# (column, label) of the four responses of Figs. 9 and 11; air gap is the largest |dz|
RESPONSES = [
    ("airgap", "air gap |dz| [mm]", "airgap_dev_absmax_mm", "airgap_dev_rms_mm"),
    ("carbody", "car body acc. [m/s²]", "carbody_acc_max_m_s2", "carbody_acc_rms_m_s2"),
    ("current", "current dev. [A]", "current_dev_max_a", "current_dev_rms_a"),
    ("voltage", "voltage dev. [V]", "voltage_dev_max_v", "voltage_dev_rms_v"),
]
SPEED = "run.speed_kmh"
EM = "run.em_model"
RATIO = "guideway.deflection_ratio"
Z0 = "vehicle.z0_mm"
FADE = "irregularity.fade_in_m"
PROFILE = "irregularity.profile"

# The start-up zone [m travelled]: the front magnet reaches the start of the irregularity
# (the first support) after approach_m = 3 m, the rear one 9.4 m later, and with the longest
# fade-in (10 m) the whole car is on the full profile after 22.4 m; 30 m covers that.
STARTUP_WINDOW_M = 30.0


def load_rows(sweeps_dir: Path, name: str) -> list[Row] | None:
    """The rows of ``sweeps_dir/name/sweep.csv`` with derived columns, or None if absent."""
    path = Path(sweeps_dir) / name / "sweep.csv"
    if not path.is_file():
        return None
    rows = read_sweep_csv(path)
    for row in rows:
        lo, hi = row.get("airgap_dev_min_mm"), row.get("airgap_dev_max_mm")
        row["airgap_dev_absmax_mm"] = max(abs(lo), abs(hi)) if lo is not None and hi is not None else None
    return rows


def select(rows: list[Row], **where: Any) -> list[Row]:
    """Rows whose parameters match ``where`` (keys with '.' written as '__')."""
    keys = {k.replace("__", "."): v for k, v in where.items()}
    return [r for r in rows if all(_same(r.get(k), v) for k, v in keys.items())]


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, (int, float)) and isinstance(b, (int, float)):
        return math.isclose(float(a), float(b))
    return a == b


def ok(rows: list[Row]) -> list[Row]:
    return [r for r in rows if r.get("status") == "ok"]


def by_speed(rows: list[Row]) -> dict[float, Row]:
    return {float(r[SPEED]): r for r in rows}


def rank_correlation(x: list[float], y: list[float]) -> float:
    """Spearman's rank correlation (nan for fewer than 3 points)."""
    if len(x) < 3:
        return float("nan")
    rx, ry = np.argsort(np.argsort(x)), np.argsort(np.argsort(y))
    return float(np.corrcoef(rx, ry)[0, 1])


def rel_diff(a: float, b: float) -> float:
    """|a - b| / |b|."""
    return abs(a - b) / abs(b) if b else float("nan")


def paired(rows: list[Row], metric: str, key: str, a: Any, b: Any, **where: Any) -> list[tuple[float, float, float]]:
    """(speed, value at key=a, value at key=b) where both runs are ok."""
    first = by_speed(ok(select(rows, **{key.replace(".", "__"): a}, **where)))
    second = by_speed(ok(select(rows, **{key.replace(".", "__"): b}, **where)))
    return [(v, first[v][metric], second[v][metric]) for v in sorted(set(first) & set(second))]


def first_diverging_speed(rows: list[Row]) -> float | None:
    speeds = [r[SPEED] for r in rows if r["status"] == "diverged"]
    return min(speeds) if speeds else None


def series(rows: list[Row], metric: str, **where: Any) -> tuple[list[float], list[float]]:
    subset = sorted((r for r in ok(select(rows, **where)) if r.get(metric) is not None), key=lambda r: r[SPEED])
    return [r[SPEED] for r in subset], [r[metric] for r in subset]


def smallest_total_gap(rows: list[Row]) -> float:
    """Smallest total gap z0 + dz [mm] over ``rows`` (nan if none)."""
    values = [r["z0_mm"] + r["airgap_dev_min_mm"] for r in rows if r.get("airgap_dev_min_mm") is not None]
    return min(values) if values else float("nan")


def load_stability(sweeps_dir: Path, name: str = "stability") -> dict[str, Any] | None:
    path = Path(sweeps_dir) / name / "stability.json"
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


# --- bisection studies (``maglev stability`` on any scenario key) ---------------------------
@dataclass
class Critical:
    """One case of a bisection study: the critical value of the bisected key lies in
    ``(last_stable, first_diverged]`` (the runs diverge at and above it)."""

    parameters: dict[str, Any]  # the grid point, dotted keys
    result: str  # "diverges", "stable" (up to the scan's end), "diverges at low", "error"
    last_stable: float | None
    first_diverged: float | None
    diverged_at_m: float | None = None  # where the first diverged run stopped [m travelled]
    evaluated: dict[float, str] = field(default_factory=dict)  # value -> status of its run
    runs: dict[float, Row] = field(default_factory=dict)  # value -> summary of its run (when stored)

    def diverges_at(self, value: float) -> bool | None:
        """True/False where the runs say so (above the bracket / up to its stable end), else None."""
        if value in self.evaluated and self.evaluated[value] in ("ok", "diverged"):
            return self.evaluated[value] == "diverged"
        if self.first_diverged is not None and value >= self.first_diverged:
            return True
        if self.last_stable is not None and value <= self.last_stable:
            return False
        return None


@dataclass
class BisectionStudy:
    """A study written by ``maglev stability``: one :class:`Critical` per grid point."""

    name: str
    description: str
    engine: str
    key: str  # the bisected scenario key, e.g. "run.speed_kmh" or "irregularity.scale"
    settings: dict[str, Any]  # low, high, scan_step, tolerance
    parameter_keys: list[str]
    cases: list[Critical]
    wall_time_s: float | None = None
    source: str | None = None  # the study file it was run from

    def find(self, **where: Any) -> Critical | None:
        """The case whose parameters match ``where`` (keys with '.' written as '__')."""
        keys = {k.replace("__", "."): v for k, v in where.items()}
        found = [c for c in self.cases if all(_same(c.parameters.get(k), v) for k, v in keys.items())]
        return found[0] if len(found) == 1 else None

    def twin(self, case: Critical, em_model: str, keys: list[str]) -> Critical | None:
        """The case of the magnet model ``em_model`` with ``case``'s values of ``keys``."""
        return self.find(run__em_model=em_model, **{k.replace(".", "__"): case.parameters[k] for k in keys})

    def values_of(self, key: str) -> list[Any]:
        """The distinct values of a grid key over the cases, sorted."""
        return sorted({c.parameters[key] for c in self.cases if key in c.parameters}, key=_sort_key)

    def varying_keys(self) -> list[str]:
        """Grid keys with more than one value."""
        return [k for k in self.parameter_keys if len(self.values_of(k)) > 1]


def _sort_key(v: Any) -> tuple[int, Any]:
    return (0, float(v)) if isinstance(v, (int, float)) else (1, str(v))


def as_number(v: Any) -> float | None:
    """``v`` as a float when it is a number (not a bool), else None (a missing or text cell)."""
    return float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) else None


def load_bisection(sweeps_dir: Path, name: str) -> BisectionStudy | None:
    """The study in ``sweeps_dir/name/stability.json`` with its runs, or None if absent."""
    folder = Path(sweeps_dir) / name
    data = load_stability(sweeps_dir, name)
    if not data or "bisect" not in data:
        return None
    key = data["bisect"].get("key", SPEED)
    runs = _run_summaries(folder)
    cases = []
    for row in data.get("cases", []):
        params = {k: row[k] for k in data.get("parameter_keys", []) if k in row}
        evaluated = {float(v): str(s) for v, s in (row.get("evaluated") or {}).items()}
        mine = {
            float(r["parameters"][key]): r
            for r in runs
            if key in r["parameters"] and all(_same(r["parameters"].get(k), v) for k, v in params.items())
        }
        cases.append(
            Critical(
                params,
                str(row.get("result", "error")),
                as_number(row.get("last_stable")),
                as_number(row.get("first_diverged")),
                as_number(row.get("diverged_at_m")),
                evaluated,
                mine,
            )
        )
    return BisectionStudy(
        name,
        str(data.get("description", "")),
        str(data.get("engine", "?")),
        key,
        dict(data["bisect"]),
        list(data.get("parameter_keys", [])),
        cases,
        as_number(data.get("wall_time_s")),
        data.get("source"),
    )


def _run_summaries(folder: Path) -> list[Row]:
    out = []
    for path in sorted((folder / "runs").glob("*/summary.json")):
        try:
            summary = json.loads(path.read_text())
        except (OSError, ValueError):
            continue
        if isinstance(summary.get("parameters"), dict):
            out.append(summary)
    return out


def bisection_names(sweeps_dir: Path) -> list[str]:
    """The folders of ``sweeps_dir`` that hold a bisection study, sorted."""
    return sorted(p.parent.name for p in Path(sweeps_dir).glob("*/stability.json"))


# --- where peaks occur (kept time series) ---------------------------------------------------
def peak_location(result: Any, channel: str, mode: str, within_m: float | None = None) -> tuple[float, float]:
    """(value, distance travelled [m]) of the largest |channel| ("abs") or the smallest value
    ("min") over all its columns; ``within_m`` looks only at the first metres."""
    data = np.asarray(result.channels[channel]).reshape(len(result.time), -1)
    distance = np.asarray(result.distance)
    if within_m is not None:
        keep = distance <= within_m
        data, distance = data[keep], distance[keep]
    if not len(distance):
        return float("nan"), float("nan")
    if mode == "min":
        per_step = np.nanmin(data, axis=1)
        i = int(np.nanargmin(per_step))
        return float(per_step[i]), float(distance[i])
    per_step = np.nanmax(np.abs(data), axis=1)
    i = int(np.nanargmax(per_step))
    return float(per_step[i]), float(distance[i])


def add_peak_locations(rows: list[Row], sweep_dir: Path, window_m: float = STARTUP_WINDOW_M) -> list[Row]:
    """Add where the peak voltage and the smallest gap occur, over the run and in its first
    ``window_m``, to each row whose time series was kept (columns ``voltage_peak_at_m``,
    ``airgap_min_at_m``, ``startup_voltage_max_v``, ``startup_voltage_at_m``,
    ``startup_airgap_min_mm``, ``startup_airgap_at_m``)."""
    for row in rows:
        try:
            result = load_run_result(Path(sweep_dir), row["run_id"])
        except (OSError, ValueError, KeyError):
            continue
        _v, row["voltage_peak_at_m"] = peak_location(result, "voltage", "abs")
        _g, row["airgap_min_at_m"] = peak_location(result, "airgap", "min")
        row["startup_voltage_max_v"], row["startup_voltage_at_m"] = peak_location(result, "voltage", "abs", window_m)
        gap, row["startup_airgap_at_m"] = peak_location(result, "airgap", "min", window_m)
        row["startup_airgap_min_mm"] = gap * 1e3
    return rows


@dataclass(frozen=True)
class StartGeometry:
    """Where a run meets the start of its irregularity (the first support, x = 0)."""

    front_m: float  # distance travelled when the front magnet reaches it [m]
    rear_m: float  # ... the rear magnet [m]
    step_mm: float  # the profile's first sample before any scale: the step there with no fade-in [mm]


def start_geometry(sweep_dir: Path, run_id: str) -> StartGeometry | None:
    """The :class:`StartGeometry` of a stored run (None when its scenario is not readable)."""
    from orchestrator.scenario import Scenario
    from orchestrator.sweep import RUNS_DIR, SCENARIO_FILE, known_values

    try:
        stored = json.loads((Path(sweep_dir) / RUNS_DIR / run_id / SCENARIO_FILE).read_text())
        scenario = Scenario.from_dict(known_values(stored["values"]), name=stored.get("name", "run"))
    except (OSError, ValueError, KeyError):
        return None
    magnets = scenario.vehicle_params().matrices.magnet_x_m
    front = scenario.values["run"]["approach_m"]
    _x, z, _scale = scenario.irregularity_samples()  # the samples before any scale (KIMM02 for KIMM01/02/03)
    return StartGeometry(float(front), float(front + magnets.max() - magnets.min()), float(z[0] * 1e3))


# --- everything the report reads ----------------------------------------------------------
@dataclass
class Studies:
    """The sweeps of one folder, loaded once: grids (``sweep.csv``) by name, with the peak
    locations of kept time series added, and bisection studies (``stability.json``) by name."""

    sweeps_dir: Path
    grids: dict[str, list[Row]] = field(default_factory=dict)
    bisections: dict[str, BisectionStudy] = field(default_factory=dict)
    manifests: dict[str, dict[str, Any]] = field(default_factory=dict)  # sweep.json by grid, read once

    def rows(self, name: str) -> list[Row] | None:
        return self.grids.get(name)

    def bisection(self, name: str) -> BisectionStudy | None:
        return self.bisections.get(name)

    def manifest(self, name: str) -> dict[str, Any]:
        """``sweep.json`` of a grid ({} if unreadable)."""
        if name not in self.manifests:
            try:
                self.manifests[name] = json.loads((self.sweeps_dir / name / "sweep.json").read_text())
            except (OSError, ValueError):
                self.manifests[name] = {}
        return self.manifests[name]


def load_studies(sweeps_dir: Path) -> Studies:
    """Every grid and bisection study under ``sweeps_dir``."""
    sweeps_dir = Path(sweeps_dir)
    studies = Studies(sweeps_dir)
    for path in sorted(sweeps_dir.glob("*/sweep.csv")):
        name = path.parent.name
        rows = load_rows(sweeps_dir, name)
        if rows is None:
            continue
        if studies.manifest(name).get("keep_timeseries"):
            add_peak_locations(rows, path.parent)
        studies.grids[name] = rows
    for name in bisection_names(sweeps_dir):
        study = load_bisection(sweeps_dir, name)
        if study is not None:
            studies.bisections[name] = study
    return studies
