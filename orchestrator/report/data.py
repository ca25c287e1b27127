"""Sweep results as the report reads them: rows of ``sweep.csv``, selections, small statistics."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from orchestrator.sweep import read_sweep_csv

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


def fmt(v: Any, digits: int = 3) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    return f"{v:.{digits}g}" if isinstance(v, float) else str(v)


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


def study_base(study: dict[str, Any]):
    """The base Scenario of a stability study (None when its file is gone)."""
    try:
        from orchestrator.sweep import load_sweep

        return load_sweep(study["source"]).base
    except Exception:  # noqa: BLE001 - only labels depend on it
        return None
