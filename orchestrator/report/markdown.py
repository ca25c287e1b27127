"""``report.md``: the findings table and one section per study, with the figures beside it."""

from __future__ import annotations

import json
from pathlib import Path

from orchestrator.report.data import EM, RATIO, SPEED, Z0, Row, fmt, load_rows, load_stability, study_base
from orchestrator.report.figures import plot_fig9, plot_fig10, plot_fig11, plot_stability, plot_time_histories
from orchestrator.report.findings import (
    INSENSITIVE_SPREAD,
    SMALL_DIFFERENCE,
    TREND_RANK,
    Finding,
    findings_fig7,
    findings_fig8,
    findings_fig9,
    findings_fig10,
    findings_fig11,
    findings_roughness,
    findings_stability,
    grid_onsets,
)


# --- the report -------------------------------------------------------------------------------
def _cell(text: str) -> str:
    """Text safe inside a Markdown table cell."""
    return str(text).replace("|", "\\|")


def _table(rows: list[Row], columns: list[tuple[str, str]]) -> str:
    head = "| " + " | ".join(label for _k, label in columns) + " |\n|" + "---|" * len(columns) + "\n"
    return head + "".join("| " + " | ".join(_cell(fmt(r.get(k))) for k, _l in columns) + " |\n" for r in rows)


def _findings_table(findings: list[Finding]) -> str:
    lines = ["| study | paper's finding | ours | verdict |", "|---|---|---|---|"]
    for f in findings:
        cells = (_cell(f.study), _cell(f.paper), _cell(f.ours), f"**{f.verdict}**")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def _study_section(title: str, rows: list[Row] | None, manifest: Path, figure: str | None) -> str:
    if rows is None:
        return f"## {title}\n\nNot run (no `{manifest.parent.name}/sweep.csv`).\n\n"
    counts = {s: sum(1 for r in rows if r["status"] == s) for s in sorted({r["status"] for r in rows})}
    text = f"## {title}\n\n{len(rows)} runs: {counts}."
    try:
        meta = json.loads(manifest.read_text())
        text += f" Engine `{meta['engine']}`. {meta['description']}"
    except (OSError, ValueError, KeyError):
        pass
    text += "\n\n"
    if figure:
        text += f"![{title}]({figure})\n\n"
    diverged = [r for r in rows if r["status"] == "diverged"]
    if diverged:
        params = [k for k in rows[0] if "." in k]
        text += (
            "Diverged runs:\n\n"
            + _table(
                diverged,
                [(k, k.split(".")[-1]) for k in params]
                + [("diverged_at_m", "at [m]"), ("diverged_at_s", "at [s]"), ("diverged_magnet", "magnet")],
            )
            + "\n"
        )
    return text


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


def write_report(sweeps_dir: Path, out_dir: Path) -> Path:
    """Draw every figure that has data and write ``report.md``; returns its path."""
    sweeps_dir, out_dir = Path(sweeps_dir), Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    findings: list[Finding] = []
    sections: list[str] = []

    for name, title in (("fig7", "Fig. 7: KIMM02, 300 km/h, linear vs nonlinear"), ("fig8", "Fig. 8: KIMM03, 300 km/h")):
        rows = load_rows(sweeps_dir, name)
        results = plot_time_histories(sweeps_dir, name, out_dir / f"{name}.png") if rows else None
        findings += findings_fig7(rows, results) if name == "fig7" else findings_fig8(rows)
        section = _study_section(title, rows, sweeps_dir / name / "sweep.json", f"{name}.png" if results else None)
        if rows:
            section += _table(rows, [(EM, "model"), *METRIC_COLUMNS]) + "\n"
        sections.append(section)

    rows = load_rows(sweeps_dir, "fig9")
    if rows:
        plot_fig9(rows, out_dir / "fig9.png")
    findings += findings_fig9(rows)
    sections.append(
        _study_section(
            "Fig. 9: speed sweep, ratios 2000/3000", rows, sweeps_dir / "fig9" / "sweep.json", "fig9.png" if rows else None
        )
    )

    rows = load_rows(sweeps_dir, "fig10_11")
    if rows:
        plot_fig10(rows, out_dir / "fig10.png")
        plot_fig11(rows, out_dir / "fig11.png")
    findings += findings_fig10(rows) + findings_fig11(rows)
    section = _study_section(
        "Figs. 10 and 11: nominal gap z0", rows, sweeps_dir / "fig10_11" / "sweep.json", "fig10.png" if rows else None
    )
    sections.append(section + ("![Fig. 11](fig11.png)\n\n" if rows else ""))

    rows = load_rows(sweeps_dir, "roughness")
    findings += findings_roughness(rows)
    if rows:
        sections.append(
            _study_section("Roughness KIMM01/02/03", rows, sweeps_dir / "roughness" / "sweep.json", None)
            + _table(rows, [("irregularity.profile", "profile"), (EM, "model"), (SPEED, "km/h"), *METRIC_COLUMNS])
            + "\n"
        )

    for folder in sorted(p.parent for p in sweeps_dir.glob("*/stability.json")):
        findings_part, section = _stability_section(sweeps_dir, folder.name, out_dir)
        findings += findings_part
        sections.append(section)
    if not list(sweeps_dir.glob("*/stability.json")):
        findings += findings_stability(None)

    path = out_dir / "report.md"
    path.write_text(_report_text(findings, sections))
    return path


def _stability_section(sweeps_dir: Path, name: str, out_dir: Path) -> tuple[list[Finding], str]:
    """Findings, figure and Markdown section of one stability study."""
    study = load_stability(sweeps_dir, name)
    label = "Stability" + (f" ({name.removeprefix('stability_')})" if name != "stability" else "")
    findings = findings_stability(study, label)
    if not study or not study.get("cases"):
        return findings, f"## {label}\n\nNo cases in `{name}/stability.json`.\n\n"
    base = study_base(study)
    onsets = grid_onsets(load_rows(sweeps_dir, "fig9"), load_rows(sweeps_dir, "fig10_11"))
    for case in study["cases"]:  # the full-length grids are KIMM02
        case["grid_onset"] = onsets.get((case[RATIO], case[Z0]), "-") if base and base.profile_name == "kimm02" else "-"
    b = study["bisect"]
    run_length = f"{base.run_length_m:g}" if base else "?"
    profile = base.profile_name.upper() if base else "?"
    title = f"{label}: first diverging speed, nonlinear, {profile}, runs of {run_length} m"
    plot_stability(study["cases"], study["bisect"], out_dir / f"{name}.png", title)
    text = (
        f"## {label} map\n\n"
        f"{study['description'].rstrip('.')}. Engine `{study['engine']}`. Speeds scanned every {b['scan_step']:g} km/h from "
        f"{b['low']:g} to {b['high']:g} km/h, then the first bracket bisected to {b['tolerance']:g} km/h; "
        f"runs of {run_length} m. Wall time {study.get('wall_time_s', 0):.0f} s.\n\n"
        f"![{label}]({name}.png)\n\n"
    )
    columns = [
        (RATIO, "ratio"),
        (Z0, "z0 [mm]"),
        ("result", "result"),
        ("last_stable", "last stable [km/h]"),
        ("first_diverged", "first diverged [km/h]"),
        ("diverged_at_m", "at [m]"),
        ("runs", "runs"),
        ("grid_onset", "first diverged on the 750 m grids [km/h]"),
    ]
    return findings, text + _table(study["cases"], columns) + "\n"


def _report_text(findings: list[Finding], sections: list[str]) -> str:
    verdicts = {v: sum(1 for f in findings if f.verdict == v) for v in sorted({f.verdict for f in findings})}
    reasons = [f for f in findings if f.reason and f.verdict != "reproduced"]
    text = [
        "# The paper's studies, reproduced\n",
        "Generated by `maglev report` from the sweep results; every number and verdict below is computed from them.\n",
        "Our roughness (synthetic stand-in for the KIMM profiles), the reconstructed UTM-01 matrix As and the vehicle "
        "geometry are not the paper's, so the comparison is of trends; differences are reported, not tuned away.\n",
        f"Verdict thresholds: 'little difference' = relative difference < {SMALL_DIFFERENCE:.0%}; 'insensitive' = spread "
        f"< {INSENSITIVE_SPREAD:.0%} of the mean; a trend with speed or z0 = Spearman rank correlation beyond "
        f"{TREND_RANK:g}; a majority statement ('overall smaller') = at least 75 % of the pairs.\n",
        f"## Findings\n\nVerdicts: {verdicts}\n",
        _findings_table(findings),
    ]
    if reasons:
        text.append("\n### Where we do not reproduce the paper: likely reasons\n")
        text += [f"- **{f.study}, {f.paper}** ({f.verdict}): {f.reason}." for f in reasons]
        text.append("")
    text.append("")
    return "\n".join(text) + "\n" + "".join(sections)
