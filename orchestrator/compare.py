"""Co-simulation against the monolithic reference on the same scenario."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from orchestrator.results import RunResult, plot_timeseries

# response -> channel of RunResult.channels
COMPARED = {
    "airgap": "airgap",
    "carbody_acc": "carbody_acc",
    "bogie_acc": "bogie_acc",
    "deflection_mid": "deflection_mid",
    "current": "current",
    "voltage": "voltage",
}


def largest_differences(result: RunResult, reference: RunResult) -> dict[str, float | None]:
    """Largest |result - reference| of each response over the common samples, relative to
    the reference's peak |value| (None where the reference is identically zero).

    Samples are matched by time, so runs with different steps compare at shared instants.
    """
    t_ref = np.round(reference.time, 9)
    t_res = np.round(result.time, 9)
    common, i_ref, i_res = np.intersect1d(t_ref, t_res, return_indices=True)
    out: dict[str, float | None] = {}
    for name, key in COMPARED.items():
        ref = reference.channels[key][i_ref]
        res = result.channels[key][i_res]
        peak = float(np.nanmax(np.abs(ref))) if len(common) else 0.0
        out[name] = float(np.nanmax(np.abs(res - ref)) / peak) if peak > 0 else None
    return out


def compare_report(cosim: RunResult, mono: RunResult) -> dict[str, Any]:
    return {
        "scenario": mono.scenario.name,
        "reference": mono.engine,
        "engine": cosim.engine,
        "macro_step_s": cosim.extra.get("macro_step_s"),
        "status": {"reference": mono.status, "engine": cosim.status},
        "largest_difference_rel_peak": largest_differences(cosim, mono),
        "wall_time_s": {"reference": mono.wall_time_s, "engine": cosim.wall_time_s},
    }


def write_compare(cosim: RunResult, mono: RunResult, out_dir: Path) -> dict[str, Any]:
    """Write compare.json and the overlay plot compare.png into ``out_dir``."""
    out_dir.mkdir(parents=True, exist_ok=True)
    report = compare_report(cosim, mono)
    (out_dir / "compare.json").write_text(json.dumps(report, indent=2) + "\n")
    plot_timeseries([mono, cosim], out_dir / "compare.png", labels=[mono.engine, cosim.engine])
    return report
