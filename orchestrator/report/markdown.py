"""``report.md``: the paper's findings point by point, the comparison paragraph of the README,
then one section per study with its figures; :func:`write_report` writes it all."""

from __future__ import annotations

import re
import textwrap
from pathlib import Path

from orchestrator.report.data import EM, PROFILE, SPEED, Studies, bisection_names, load_studies
from orchestrator.report.figures import plot_fig9, plot_fig10, plot_fig11, plot_time_histories
from orchestrator.report.findings import paper_findings
from orchestrator.report.sections_bisection import (
    SPEED_SCALE_STUDY,
    STARTUP_STUDIES,
    bisection_section,
    speed_scale_section,
    startup_section,
)
from orchestrator.report.startup import (
    AROUND_10M,
    LOCATION_TOLERANCE_M,
    PAPER_VOLTAGE_RATIO,
    RATIO_TOLERANCE,
    SHARP_FACTOR,
)
from orchestrator.report.tables import cell, counts_text, table
from orchestrator.report.verdicts import (
    AMPLIFIED,
    INSENSITIVE_SPREAD,
    MAJORITY,
    NO_DATA,
    NOT_REPRODUCED,
    PARTLY,
    REPRODUCED,
    SMALL_DIFFERENCE,
    TREND_RANK,
    UNDER_CONDITION,
    VERDICTS,
    Finding,
)
from orchestrator.scenario import ScenarioError

COMPARISON_TITLE = "How our results compare with the paper"

METRIC_COLUMNS = [
    ("status", "status"),
    ("airgap_dev_absmax_mm", "max abs. gap dev. [mm]"),
    ("airgap_dev_rms_mm", "RMS gap [mm]"),
    ("carbody_acc_max_m_s2", "max car acc."),
    ("current_dev_max_a", "max current [A]"),
    ("voltage_dev_max_v", "max voltage [V]"),
    ("daf_deflection", "DAF defl."),
    ("sperling_wz", "Sperling Wz"),
    ("iso2631_wrms_m_s2", "ISO a_w [m/s²]"),
]


class ReportInputError(ScenarioError):
    """The report cannot be made from what it was given (the CLI exits with code 2)."""


# --- the findings ---------------------------------------------------------------------------
def verdict_counts(findings: list[Finding]) -> str:
    counts = {v: sum(1 for f in findings if f.verdict == v) for v in VERDICTS}
    return counts_text({v: n for v, n in counts.items() if n})


def findings_table(findings: list[Finding]) -> str:
    lines = [
        "| # | where | the paper | ours, default stand-ins | ours under a reproducing condition | verdict |",
        "|---|---|---|---|---|---|",
    ]
    for i, f in enumerate(findings, 1):
        extra = f"**{f.condition}**: {f.ours_condition}" if f.condition else f.ours_condition
        cells = (str(i), cell(f.ref), cell(f.paper), cell(f.ours), cell(extra or "-"), f"**{cell(f.verdict_line)}**")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def comparison_paragraph(findings: list[Finding], engine: str = "monolithic") -> str:
    """The README's paragraph on the paper comparison, from the findings (no number typed in)."""
    by = {v: [f for f in findings if f.verdict == v] for v in VERDICTS}
    words = [
        "The measured KIMM roughness, the exact UTM-01 estimator matrix and the vehicle geometry are not in the paper "
        "([docs/equations.md](docs/equations.md) says which stand-ins we chose), so the comparison is of trends. "
        "`maglev report` checks each of the paper's "
        f"{len(findings)} findings of Sections 3 and 4 against the sweeps (with the `{engine}` engine) and writes it "
        'down point by point, with the numbers, in `report.md` (section "The paper\'s findings, point by point"; '
        "[docs/studies.md](docs/studies.md) shows the figures). "
    ]
    if by[REPRODUCED]:
        words.append("**Reproduced** with the default stand-ins: " + "; ".join(f.topic for f in by[REPRODUCED]) + ". ")
    if by[UNDER_CONDITION]:
        words.append(
            "**Reproduced only under a condition**: "
            + "; ".join(f"{f.topic}, under {f.condition}" for f in by[UNDER_CONDITION])
            + ". "
        )
    if by[PARTLY]:
        words.append(
            "**Partly**: "
            + "; ".join(
                f.topic + (f", under {f.condition}" if f.condition else "") + (f" ({f.reason})" if f.reason else "")
                for f in by[PARTLY]
            )
            + ". "
        )
    if by[NOT_REPRODUCED]:
        words.append(
            "**Not reproduced**: "
            + "; ".join(f.topic + (f" ({f.reason})" if f.reason else "") for f in by[NOT_REPRODUCED])
            + ". "
        )
    if by[NO_DATA]:
        words.append("No data yet for: " + "; ".join(f.topic for f in by[NO_DATA]) + ". ")
    start = [f for f in by[UNDER_CONDITION] + by[PARTLY] if _short_fade_in(f.condition)]
    if start:
        words.append(
            f"{len(start)} of them need the irregularity to start with no or a short fade-in, as the paper's measured "
            "profile does (ours fades in over 10 m by default, docs/equations.md): " + "; ".join(f.topic for f in start) + "."
        )
    return textwrap.fill("".join(words).strip(), width=95, break_long_words=False, break_on_hyphens=False) + "\n"


def _short_fade_in(condition: str) -> bool:
    """The condition asks for a fade-in of at most 2 m ('fade_in_m = 0.5, 1 or 2 ...')."""
    match = re.search(r"fade_in_m = ([0-9., or]+)", condition)
    values = [float(v) for v in re.findall(r"[0-9]+(?:\.[0-9]+)?", match.group(1))] if match else []
    return bool(values) and max(values) <= 2.0


def thresholds_text() -> str:
    return (
        f"Verdict thresholds: 'little difference' = median relative difference < {SMALL_DIFFERENCE:.0%}; 'insensitive' = "
        f"spread < {INSENSITIVE_SPREAD:.0%} of the mean; a trend with speed or z0 = Spearman rank correlation beyond "
        f"{TREND_RANK:g}; a majority statement ('overall', 'steadily') = at least {MAJORITY:.0%} of the pairs; 'greatly "
        f"amplified' = nonlinear / linear peak >= {AMPLIFIED:g}; '1.33x at 10 m' = within {RATIO_TOLERANCE:.0%} of "
        f"{PAPER_VOLTAGE_RATIO:g}, at 10 +- {LOCATION_TOLERANCE_M:g} m, with a local gap minimum within "
        f"{LOCATION_TOLERANCE_M:g} m of the peak; 'diverges around 10 m' = within the first {AROUND_10M[1]:g} m; a "
        f"'sharp' drop above 300 km/h = at least {SHARP_FACTOR:g}x the median drop per km/h between other speeds. "
        "Bisections assume that a run which diverges at some roughness scale (or speed) also diverges at every larger "
        "one; a band of scales is what the runs prove (from the first diverged value of one case to the last stable "
        "one of another).\n"
    )


# --- the paper's grids ----------------------------------------------------------------------
def _study_section(studies: Studies, name: str, title: str, figure: str | None) -> str:
    rows = studies.rows(name)
    if rows is None:
        return f"## {title}\n\nNot run (no `{name}/sweep.csv`).\n\n"
    counts = {s: sum(1 for r in rows if r["status"] == s) for s in sorted({r["status"] for r in rows})}
    text = f"## {title}\n\n{len(rows)} runs: {counts_text(counts)}."
    meta = studies.manifest(name)
    if meta.get("engine"):
        text += f" Engine `{meta['engine']}`."
    if meta.get("description"):
        text += f" {meta['description']}"
    text += "\n\n"
    if figure:
        text += f"![{title}]({figure})\n\n"
    diverged = [r for r in rows if r["status"] == "diverged"]
    if diverged:
        params = [k for k in rows[0] if "." in k]
        text += (
            "Diverged runs:\n\n"
            + table(
                diverged,
                [(k, k.split(".")[-1]) for k in params]
                + [("diverged_at_m", "at [m]"), ("diverged_at_s", "at [s]"), ("diverged_magnet", "magnet")],
            )
            + "\n"
        )
    return text


def _grid_sections(studies: Studies, out_dir: Path) -> list[str]:
    sections = []
    for name, title in (("fig7", "Fig. 7: KIMM02, 300 km/h, linear vs nonlinear"), ("fig8", "Fig. 8: KIMM03, 300 km/h")):
        rows = studies.rows(name)
        results = plot_time_histories(studies.sweeps_dir, name, out_dir / f"{name}.png") if rows else None
        section = _study_section(studies, name, title, f"{name}.png" if results else None)
        if rows:
            section += table(rows, [(EM, "model"), *METRIC_COLUMNS]) + "\n"
        sections.append(section)
    rows = studies.rows("fig9")
    if rows:
        plot_fig9(rows, out_dir / "fig9.png")
    sections.append(_study_section(studies, "fig9", "Fig. 9: speed sweep, ratios 2000/3000", "fig9.png" if rows else None))
    rows = studies.rows("fig10_11")
    if rows:
        plot_fig10(rows, out_dir / "fig10.png")
        plot_fig11(rows, out_dir / "fig11.png")
    section = _study_section(studies, "fig10_11", "Figs. 10 and 11: nominal gap z0", "fig10.png" if rows else None)
    sections.append(section + ("![Fig. 11](fig11.png)\n\n" if rows else ""))
    rows = studies.rows("roughness")
    if rows:
        sections.append(
            _study_section(studies, "roughness", "Roughness KIMM01/02/03", None)
            + table(rows, [(PROFILE, "profile"), (EM, "model"), (SPEED, "km/h"), *METRIC_COLUMNS])
            + "\n"
        )
    return sections


def _other_grids(studies: Studies) -> list[str]:
    """Sections of grids the report does not know (a user's own sweeps): their table."""
    known = {"fig7", "fig8", "fig9", "fig10_11", "roughness", *STARTUP_STUDIES}
    out = []
    for name, rows in studies.grids.items():
        if name in known:
            continue
        params = [k for k in (rows[0] if rows else {}) if "." in k]
        out.append(
            _study_section(studies, name, f"Sweep `{name}`", None) + table(rows, [(k, k) for k in params] + METRIC_COLUMNS)
        )
    return out


# --- the report -------------------------------------------------------------------------------
def check_folders(sweeps_dir: Path, out_dir: Path) -> None:
    """Refuse a sweeps folder that is not there and an output folder that cannot be made,
    before any work."""
    if not sweeps_dir.exists():
        raise ReportInputError(f"--sweeps {str(sweeps_dir)!r}: no such folder; run `maglev sweep` first or give its --out folder")
    if not sweeps_dir.is_dir():
        raise ReportInputError(f"--sweeps {str(sweeps_dir)!r}: not a folder")
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ReportInputError(f"--out {str(out_dir)!r}: cannot create it ({exc.strerror or exc})") from None
    if not out_dir.is_dir():
        raise ReportInputError(f"--out {str(out_dir)!r}: not a folder")


def write_report(sweeps_dir: Path, out_dir: Path) -> Path:
    """Draw every figure that has data and write ``report.md`` and ``comparison.md`` (the
    README's paragraph); returns the path of ``report.md``."""
    sweeps_dir, out_dir = Path(sweeps_dir), Path(out_dir)
    check_folders(sweeps_dir, out_dir)
    studies = load_studies(sweeps_dir)
    findings = paper_findings(studies)
    sections = _grid_sections(studies, out_dir)
    sections.insert(0, startup_section(studies, out_dir))
    sections.insert(1, speed_scale_section(studies, out_dir))
    for name in bisection_names(sweeps_dir):
        if name not in (*STARTUP_STUDIES, SPEED_SCALE_STUDY):
            sections.append(bisection_section(studies, name, out_dir))
    sections += _other_grids(studies)
    engines = sorted({studies.manifest(n).get("engine") for n in studies.grids} - {None})
    engines += sorted({s.engine for s in studies.bisections.values()} - set(engines))
    comparison = comparison_paragraph(findings, ", ".join(engines) or "?")
    (out_dir / "comparison.md").write_text(comparison)
    path = out_dir / "report.md"
    path.write_text(report_text(findings, comparison, sections))
    return path


def report_text(findings: list[Finding], comparison: str, sections: list[str]) -> str:
    text = [
        "# The paper's studies, reproduced\n",
        "Generated by `maglev report` from the sweep results; every number and verdict below is computed from them.\n",
        "Our roughness (synthetic stand-in for the KIMM profiles), the reconstructed UTM-01 matrix As and the vehicle "
        "geometry are not the paper's, so the comparison is of trends; differences are reported, not tuned away. "
        "Roughness scales are multiples of our KIMM02 stand-in (KIMM03 = 1.5).\n",
        thresholds_text(),
        "## The paper's findings, point by point\n",
        f"Verdicts: {verdict_counts(findings)}.\n",
        findings_table(findings),
        f"\n## {COMPARISON_TITLE}\n",
        comparison,
    ]
    return "\n".join(text) + "\n" + "".join(s for s in sections if s)
