"""Two runs of a scenario side by side: the co-simulation against the monolithic reference
(``maglev compare``), or any two runs, e.g. two controllers (``maglev.compare(a, b)``)."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from orchestrator.files import replace_files
from orchestrator.results import RunResult, figure_png_bytes, timeseries_figure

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


@dataclass(repr=False)
class Comparison:
    """A run against a reference run: the largest differences, both summaries, the overlay."""

    reference: RunResult
    other: RunResult
    reference_label: str
    other_label: str
    # a co-simulation reference checked against the same at twice its macro step: that step,
    # the check's status and its largest differences relative to the reference's peak
    reference_check: dict[str, Any] | None = None

    @property
    def differences(self) -> dict[str, float | None]:
        """Largest difference of each response relative to the reference's peak."""
        return largest_differences(self.other, self.reference)

    @property
    def report(self) -> dict[str, Any]:
        """What ``compare.json`` holds."""
        ref, other = self.reference, self.other
        return {
            "scenario": ref.scenario.name,
            "reference": self.reference_label,
            "engine": self.other_label,
            "macro_step_s": other.extra.get("macro_step_s", ref.extra.get("macro_step_s")),
            "reference_settings": self.reference_settings,
            "status": {"reference": ref.status, "engine": other.status},
            "largest_difference_rel_peak": self.differences,
            "wall_time_s": {"reference": ref.wall_time_s, "engine": other.wall_time_s},
            **({"reference_check": self.reference_check} if self.reference_check is not None else {}),
        }

    @property
    def reference_settings(self) -> dict[str, Any]:
        """What the reference run was: its engine and controller, and for a co-simulation its
        scheme, macro step and corrector passes."""
        from orchestrator.controllers.choice import label

        ref = self.reference
        settings: dict[str, Any] = {"engine": ref.engine, "controller": label(ref.scenario)}
        settings.update({k: ref.extra[k] for k in ("scheme", "macro_step_s", "iterations") if k in ref.extra})
        return settings

    @property
    def status(self) -> str:
        """ "ok" when both runs are, else the first other status (diverged, interrupted)."""
        statuses = [self.reference.status, self.other.status]
        return next((s for s in statuses if s != "ok"), "ok")

    def to_dataframe(self):
        """Both summaries side by side (one row per summary key, one column per run)."""
        import pandas as pd

        frame = pd.DataFrame(
            {self.reference_label: pd.Series(self.reference.summary), self.other_label: pd.Series(self.other.summary)}
        )
        frame.index.name = "metric"
        return frame

    def plot(self):
        """The Fig. 7 panels of both runs (the reference underneath), a matplotlib Figure."""
        return self.reference.plot([self.other], [self.reference_label, self.other_label])

    def save(self, out_dir: Path | str) -> dict[str, Any]:
        """Write ``compare.png`` and, last, ``compare.json`` into ``out_dir``; returns the report."""
        report = self.report
        figure = timeseries_figure([self.reference, self.other], labels=[self.reference_label, self.other_label])
        files = {"compare.png": figure_png_bytes(figure), "compare.json": (json.dumps(report, indent=2) + "\n").encode()}
        replace_files(Path(out_dir), files)  # one comparison in the folder, never the plot of another beside it
        return report

    def __repr__(self) -> str:
        return f"Comparison({self.other_label!r} against {self.reference_label!r}, status={self.status!r})"
