"""Markdown sections of the bisection studies: the start-up study, Fig. 9 by roughness scale
and any other ``maglev stability`` study (figure and table of its cases)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from orchestrator.report.data import (
    EM,
    FADE,
    RATIO,
    SPEED,
    STARTUP_WINDOW_M,
    Z0,
    BisectionStudy,
    Critical,
    Row,
    Studies,
    first_diverging_speed,
    start_geometry,
)
from orchestrator.report.figures_bisection import label_of, plot_bisection, plot_speed_scale, plot_startup
from orchestrator.report.findings_section3_1 import onset_text
from orchestrator.report.startup import PAPER_SPEED_KMH, critical_text, nonlinear_alone, speed_window, startup_points
from orchestrator.report.tables import table
from orchestrator.report.tables import text_of as fmt

STARTUP_STUDIES = ("startup", "startup_scale", "startup_scale_z0", "fig8_scale")
SPEED_SCALE_STUDY = "fig9_scale"


def _settings_text(study: BisectionStudy) -> str:
    s = study.settings
    unit = "km/h" if study.key == SPEED else ""
    wall = f" Wall time {study.wall_time_s:.0f} s." if study.wall_time_s is not None else ""
    return (
        f"`{study.key}` scanned every {float(s['scan_step']):g} {unit} from {float(s['low']):g} to {float(s['high']):g}, "
        f"then the first bracket (last stable, first diverged) bisected to {float(s['tolerance']):g}. "
        f"Engine `{study.engine}`.{wall}"
    ).replace("  ", " ")


def _band_text(study: BisectionStudy, case: Critical, keys: list[str]) -> str:
    band = nonlinear_alone(study.twin(case, "nonlinear", keys), study.twin(case, "linear", keys), study.settings)
    return band.text() if band else "none"


def startup_section(studies: Studies, out_dir: Path) -> str:
    """The start-up study: figure, peak locations per set-up, critical scales per fade-in."""
    rows = studies.rows("startup")
    scale = studies.bisection("startup_scale")
    if rows is None and scale is None:
        return "## The start-up study\n\nNot run (`maglev sweep scenarios/sweeps/startup.toml`, `maglev stability ...`).\n\n"
    start = start_geometry(studies.sweeps_dir / "startup", rows[0]["run_id"]) if rows else None
    where = (
        f", which the front magnet reaches after {start.front_m:g} m and the rear one after {start.rear_m:.1f} m; the step "
        f"is {start.step_mm:+.2f} mm for KIMM02 (the first sample of our stand-in) times the roughness scale"
        if start
        else ""
    )
    text = [
        "## The start-up study\n",
        "The paper's two 10 m phenomena (the 1.33x peak voltage of Fig. 7(h), the divergence of Fig. 8) sit where its "
        "measured irregularity starts; it has no fade-in. Ours fades in over `fade_in_m` = 10 m by default; with "
        f"`fade_in_m = 0` the profile starts with a step at the first support{where}. 'First {STARTUP_WINDOW_M:g} m' "
        "below is the start-up zone.\n",
    ]
    if rows is not None:
        plot_startup(rows, studies.sweeps_dir / "startup", scale, out_dir / "startup.png")
        text.append(f"{studies.manifest('startup').get('description', '')}\n\n![start-up study](startup.png)\n")
        table_rows = []
        for p in startup_points(rows):
            lin, non = p.linear, p.nonlinear
            table_rows.append(
                {
                    "profile": p.profile,
                    "fade": p.fade_in_m,
                    "status": f"{lin['status']} / {non['status']}",
                    "lin": f"{fmt(lin.get('voltage_dev_max_v'))} at {fmt(lin.get('voltage_peak_at_m'))}",
                    "non": f"{fmt(non.get('voltage_dev_max_v'))} at {fmt(non.get('voltage_peak_at_m'))}",
                    "ratio": p.voltage_ratio,
                    "gap": f"{fmt(non.get('startup_airgap_min_mm'))} at {fmt(non.get('startup_airgap_at_m'))}",
                    "gap_run": f"{fmt(non.get('airgap_dev_min_mm'))} at {fmt(non.get('airgap_min_at_m'))}",
                    "match": "yes" if p.matches_paper() else "no",
                }
            )
        text.append(
            table(
                table_rows,
                [
                    ("profile", "profile"),
                    ("fade", "fade-in [m]"),
                    ("status", "linear / nonlinear"),
                    ("lin", "linear peak voltage [V] at [m]"),
                    ("non", "nonlinear peak voltage [V] at [m]"),
                    ("ratio", "ratio"),
                    ("gap", f"nonlinear smallest gap, first {STARTUP_WINDOW_M:g} m [mm] at [m]"),
                    ("gap_run", "nonlinear smallest gap, whole run [mm] at [m]"),
                    ("match", "as Fig. 7(h)?"),
                ],
            )
        )
    for name, what in (
        ("startup_scale", "first 150 m, per fade-in length"),
        ("fig8_scale", "whole 750 m run, default fade-in and none"),
        ("startup_scale_z0", "first 150 m, no fade-in, per nominal gap z0"),
    ):
        study = studies.bisection(name)
        if study is None:
            continue
        plot_bisection(study, out_dir / f"{name}.png")
        groups = [k for k in study.varying_keys() if k != EM and k != "vehicle.i0_a"]
        table_rows = []
        for case in study.cases:
            if case.parameters.get(EM) != "nonlinear":
                continue
            lin = study.twin(case, "linear", groups)
            table_rows.append(
                {
                    **{k: case.parameters[k] for k in groups},
                    "nl": critical_text(case, study.settings),
                    "nl_at": case.diverged_at_m,
                    "lin": critical_text(lin, study.settings),
                    "lin_at": lin.diverged_at_m if lin else None,
                    "band": _band_text(study, case, groups),
                }
            )
        text.append(
            f"\n### Critical roughness scale ({what}): `{name}`\n\n{study.description}. {_settings_text(study)}\n\n"
            f"![{name}]({name}.png)\n\n"
        )
        text.append(
            table(
                table_rows,
                [(k, label_of(k)) for k in groups]
                + [
                    ("nl", "nonlinear: critical scale"),
                    ("nl_at", "diverged at [m]"),
                    ("lin", "linear: critical scale"),
                    ("lin_at", "diverged at [m]"),
                    ("band", "only the nonlinear model diverges"),
                ],
            )
        )
    return "\n".join(text) + "\n"


def speed_scale_section(studies: Studies, out_dir: Path) -> str:
    """Fig. 9 by roughness scale: the critical scale per speed, fade-in and magnet model."""
    study = studies.bisection(SPEED_SCALE_STUDY)
    if study is None:
        return ""
    plot_speed_scale(study, out_dir / f"{SPEED_SCALE_STUDY}.png")
    fades = study.values_of(FADE) or [None]
    table_rows = []
    for v in study.values_of(SPEED):
        row: Row = {"speed": v}
        for fade in fades:
            where = {"run__speed_kmh": v, **({"irregularity__fade_in_m": fade} if fade is not None else {})}
            for em in ("linear", "nonlinear"):
                case = study.find(run__em_model=em, **where)
                row[f"{em}_{fade}"] = critical_text(case, study.settings)
                if case is not None and em == "nonlinear":
                    at_1 = case.diverges_at(1.0)
                    row[f"kimm02_{fade}"] = {True: "diverged", False: "ok", None: "-"}[at_1]
                    row[f"at_{fade}"] = case.diverged_at_m
        table_rows.append(row)
    columns = [("speed", "speed [km/h]")]
    for fade in fades:
        tag = f"fade-in {fade:g} m" if fade is not None else ""
        columns += [
            (f"nonlinear_{fade}", f"nonlinear, {tag}"),
            (f"at_{fade}", "diverged at [m]"),
            (f"linear_{fade}", f"linear, {tag}"),
            (f"kimm02_{fade}", "nonlinear at KIMM02"),
        ]
    bands = []
    for fade in fades:
        window = speed_window(study, fade) if fade is not None else None
        if window is None:
            continue
        band = window.band.text() if window.band else "none"
        with_lin = window.band_with_linear.text() if window.band_with_linear else "none"
        bands.append(
            f"- fade-in {fade:g} m: nonlinear diverges above {PAPER_SPEED_KMH:g} km/h and not below for roughness {band}; "
            f"with the linear model stable at every speed: {with_lin}"
        )
    return (
        "## Fig. 9 by roughness scale\n\n"
        "The paper's Fig. 9 needs the nonlinear model to diverge on KIMM02 at ratio 2000 above 300 km/h and not "
        "below. Our KIMM02 runs do not diverge at any speed; this study asks at which roughness scale they would, "
        f"speed by speed. {study.description}. {_settings_text(study)}\n\n"
        f"![Fig. 9 by roughness scale]({SPEED_SCALE_STUDY}.png)\n\n"
        "Critical roughness scale (x KIMM02) by speed:\n\n"
        + table(table_rows, columns)
        + ("\nThe scales at which our runs would show the paper's pattern:\n\n" + "\n".join(bands) + "\n" if bands else "")
        + "\n"
    )


def grid_onsets(*grids: list[Row] | None) -> dict[tuple[Any, Any], str]:
    """(ratio, z0) -> first diverging speed of the nonlinear runs of the full-length grids."""
    groups: dict[tuple[Any, Any], list[Row]] = {}
    for rows in grids:
        for row in rows or []:
            if row.get("em_model") == "nonlinear":
                z0 = row.get("z0_mm")
                key = (row.get("deflection_ratio"), round(z0, 6) if isinstance(z0, float) else z0)
                groups.setdefault(key, []).append(row)
    out = {}
    for key, subset in groups.items():
        onset = first_diverging_speed(subset)
        out[key] = f"{onset:g}" if onset else f"none up to {max(r[SPEED] for r in subset):g}"
    return out


def _exact(value: Any) -> Any:
    """A parameter or bracket value as given (343.75, not 344)."""
    return f"{value:g}" if isinstance(value, float) else value


def bisection_section(studies: Studies, name: str, out_dir: Path) -> str:
    """Figure and table of any bisection study (the speed-onset maps among them)."""
    study = studies.bisection(name)
    if study is None:
        return ""
    if not study.cases:
        return f"## Bisection study `{name}`\n\nNo cases in `{name}/stability.json`.\n\n"
    plot_bisection(study, out_dir / f"{name}.png")
    keys = [k for k in study.parameter_keys if any(k in c.parameters for c in study.cases)]
    unit = " [km/h]" if study.key == SPEED else ""
    rows = []
    onsets: dict[tuple[Any, Any], str] = {}
    if study.key == SPEED and {RATIO, Z0} <= set(keys) and "kimm02" in study.description.lower():
        onsets = grid_onsets(studies.rows("fig9"), studies.rows("fig10_11"))
    for case in study.cases:
        row: Row = {k: _exact(v) for k, v in case.parameters.items()}
        row["result"] = onset_text(case, study.settings, unit.strip(" []"))
        row.update(last_stable=_exact(case.last_stable), first_diverged=_exact(case.first_diverged), at=case.diverged_at_m)
        row["runs"] = len(case.evaluated)
        if onsets:
            z0 = case.parameters.get(Z0)
            row["grid"] = onsets.get((case.parameters.get(RATIO), round(z0, 6) if isinstance(z0, float) else z0), "-")
        rows.append(row)
    columns = [(k, k.split(".")[-1]) for k in keys] + [
        ("result", "result"),
        ("last_stable", f"last stable{unit}"),
        ("first_diverged", f"first diverged{unit}"),
        ("at", "diverged at [m]"),
        ("runs", "runs"),
    ]
    if onsets:
        columns.append(("grid", "first diverged on the 750 m grids [km/h]"))
    return (
        f"## Bisection study `{name}`\n\n{study.description.rstrip('.')}. {_settings_text(study)}\n\n"
        f"![{name}]({name}.png)\n\n" + table(rows, columns) + "\n"
    )
