"""The paper's Section 3.1, point by point: linear vs nonlinear magnets (Figs. 7, 8 and 9).

Each function takes the loaded :class:`~orchestrator.report.data.Studies` and returns one
:class:`~orchestrator.report.verdicts.Finding`: our numbers with the default stand-ins (the
``fig7``, ``fig8``, ``fig9`` grids) and, where those do not reproduce the paper, our numbers
under the condition that does (the start-up and critical-scale studies), if any.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from fmus.guideway.maglev_guideway_model import ROUGHNESS_SCALES
from orchestrator.report.data import (
    EM,
    FADE,
    RATIO,
    RESPONSES,
    STARTUP_WINDOW_M,
    BisectionStudy,
    Row,
    Studies,
    as_number,
    first_diverging_speed,
    paired,
    rel_diff,
    select,
)
from orchestrator.report.startup import (
    AROUND_10M,
    PAPER_SPEED_KMH,
    Band,
    SpeedWindow,
    StartupPoint,
    critical_text,
    speed_window,
    stable_up_to,
    startup_points,
)
from orchestrator.report.tables import text_of as fmt
from orchestrator.report.verdicts import (
    MAJORITY,
    NO_DATA,
    NOT_REPRODUCED,
    PARTLY,
    REPRODUCED,
    SMALL_DIFFERENCE,
    UNDER_CONDITION,
    Finding,
    reasons,
    topic,
)

KIMM03_SCALE = ROUGHNESS_SCALES["KIMM03"] / ROUGHNESS_SCALES["KIMM02"]  # Table 2: 1.5

# the peaks compared in Fig. 7 (all but the voltage)
FIG7_PEAKS = {
    "air gap": "airgap_dev_absmax_mm",
    "car body acc.": "carbody_acc_max_m_s2",
    "bogie acc.": "bogie_acc_max_m_s2",
    "current": "current_dev_max_a",
    "deflection": "deflection_max_mm",
}


def model_pair(rows: list[Row] | None, **where: Any) -> tuple[Row, Row] | None:
    """(linear row, nonlinear row) of ``rows`` matching ``where``, or None."""
    pair = {r.get(EM): r for r in select(rows or [], **where)}
    return (pair["linear"], pair["nonlinear"]) if "linear" in pair and "nonlinear" in pair else None


def peak_differences(lin: Row, non: Row) -> dict[str, float]:
    """Relative nonlinear - linear difference of each Fig. 7 peak (voltage excluded)."""
    out = {}
    for name, key in FIG7_PEAKS.items():
        a, b = as_number(non.get(key)), as_number(lin.get(key))
        if a is not None and b:
            out[name] = rel_diff(a, b)
    return out


def _ratio(non: Row, lin: Row, key: str = "voltage_dev_max_v") -> float:
    a, b = as_number(non.get(key)), as_number(lin.get(key))
    return a / b if a is not None and b else float("nan")


def _kimm02_points(studies: Studies) -> list[StartupPoint]:
    return [p for p in startup_points(studies.rows("startup")) if p.profile.upper() == "KIMM02"]


def _where(non: Row) -> str:
    """Where the nonlinear run's peak voltage and its local gap minimum occur."""
    at, gap, gap_at = non.get("voltage_peak_at_m"), non.get("startup_airgap_min_mm"), non.get("startup_airgap_at_m")
    text = f"nonlinear peak voltage at {fmt(at)} m" if at is not None else ""
    if gap is not None:
        text += f"; smallest gap in the first {STARTUP_WINDOW_M:g} m {fmt(gap)} mm at {fmt(gap_at)} m"
    if non.get("airgap_min_at_m") is not None:
        text += f"; over the run {fmt(non.get('airgap_dev_min_mm'))} mm at {fmt(non.get('airgap_min_at_m'))} m"
    return text


# --- Fig. 7 -----------------------------------------------------------------------------------
@topic("little linear/nonlinear difference on the Fig. 7 run")
def fig7_little_difference(studies: Studies) -> Finding:
    paper = "Fig. 7 (300 km/h, KIMM02, ratio 3000): the time histories of linear and nonlinear analysis make little difference"
    pair = model_pair(studies.rows("fig7"))
    diffs = peak_differences(*pair) if pair is not None else {}
    if not diffs:
        return Finding("Fig. 7", paper, "-", NO_DATA)
    worst = max(diffs, key=lambda k: diffs[k])
    ours = f"largest relative difference of the peaks (all but the voltage): {diffs[worst]:.1%} ({worst}); " + ", ".join(
        f"{k} {v:.1%}" for k, v in diffs.items()
    )
    if diffs[worst] < SMALL_DIFFERENCE:
        return Finding("Fig. 7", paper, ours, REPRODUCED)
    for point in _kimm02_points(studies):
        d = peak_differences(point.linear, point.nonlinear)
        if d and max(d.values()) < SMALL_DIFFERENCE:
            return Finding(
                "Fig. 7",
                paper,
                ours,
                UNDER_CONDITION,
                f"fade_in_m = {point.fade_in_m:g}",
                f"largest relative difference {max(d.values()):.1%}",
                reasons("fade_in"),
            )
    return Finding("Fig. 7", paper, ours, NOT_REPRODUCED, reason=reasons("roughness", "controller"))


def _lower_except_voltage(lin: Row, non: Row) -> tuple[list[str], float]:
    lower = [k for k, m in FIG7_PEAKS.items() if (as_number(non.get(m)) or 0.0) < (as_number(lin.get(m)) or 0.0)]
    return lower, _ratio(non, lin)


@topic("nonlinear maxima slightly lower except the voltage (Fig. 7)")
def fig7_lower_except_voltage(studies: Studies) -> Finding:
    paper = "Fig. 7: the nonlinear maxima are slightly lower than the linear ones, except the voltage"
    pair = model_pair(studies.rows("fig7"))
    if pair is None:
        return Finding("Fig. 7", paper, "-", NO_DATA)

    def text(lower: list[str], ratio: float) -> str:
        return (
            f"nonlinear lower for {len(lower)} of {len(FIG7_PEAKS)} peaks ({', '.join(lower) or 'none'}); "
            f"voltage nonlinear / linear = {ratio:.2f}"
        )

    lower, ratio = _lower_except_voltage(*pair)
    ours = text(lower, ratio)
    if len(lower) == len(FIG7_PEAKS) and ratio > 1.0:
        return Finding("Fig. 7", paper, ours, REPRODUCED)
    points = _kimm02_points(studies)
    for point in points:
        low, r = _lower_except_voltage(point.linear, point.nonlinear)
        if point.both_ok and len(low) == len(FIG7_PEAKS) and r > 1.0:
            return Finding(
                "Fig. 7", paper, ours, UNDER_CONDITION, f"fade_in_m = {point.fade_in_m:g}", text(low, r), reasons("fade_in")
            )
    higher = [k for k in FIG7_PEAKS if k not in lower]
    why = f"our nonlinear {', '.join(higher)} peak is the higher one" if higher else ""
    no_fade = next((p for p in points if p.fade_in_m == 0.0), None)
    extra = f"with no fade-in: {text(*_lower_except_voltage(no_fade.linear, no_fade.nonlinear))}" if no_fade else ""
    return Finding("Fig. 7", paper, ours, PARTLY if lower else NOT_REPRODUCED, "", extra, why or reasons("roughness"))


@topic("the 1.33x nonlinear peak voltage at 10 m (Fig. 7h)")
def fig7_voltage_ratio(studies: Studies) -> Finding:
    paper = (
        "Fig. 7(h): the nonlinear peak voltage is 1.33 times the linear one, at the distance of 10 m, "
        "where the air gap is locally smallest"
    )
    pair = model_pair(studies.rows("fig7"))
    if pair is None:
        return Finding("Fig. 7", paper, "-", NO_DATA)
    lin, non = pair
    ours = (
        f"nonlinear / linear peak voltage = {_ratio(non, lin):.2f} (linear {fmt(lin.get('voltage_dev_max_v'))} V, "
        f"nonlinear {fmt(non.get('voltage_dev_max_v'))} V); {_where(non)}"
    )
    points = _kimm02_points(studies)
    default = StartupPoint("KIMM02", float(non.get(FADE) or 10.0), lin, non)
    if default.matches_paper():
        return Finding("Fig. 7", paper, ours, REPRODUCED)
    matching = [p for p in points if p.matches_paper()]
    no_fade = next((p for p in points if p.fade_in_m == 0.0), None)
    paper_start = ""
    if no_fade is not None:
        peak = fmt(no_fade.nonlinear.get("voltage_dev_max_v"))
        paper_start = f"with no fade-in (the paper's start): {no_fade.voltage_ratio:.2f} x ({peak} V); "
        paper_start += _where(no_fade.nonlinear)
    why = reasons("fade_in", "start_step")
    if matching:
        values = [f"{p.fade_in_m:g}" for p in matching]
        fades = ", ".join(values[:-1]) + " or " + values[-1] if len(values) > 1 else values[0]
        text = ". ".join(f"fade_in_m = {p.fade_in_m:g}: {p.voltage_ratio:.2f} x; {_where(p.nonlinear)}" for p in matching)
        if no_fade is not None and no_fade not in matching:
            text += f". {paper_start}"
        condition = f"fade_in_m = {fades} (KIMM02"
        condition += f"; {no_fade.voltage_ratio:.2f}x with none)" if no_fade is not None and no_fade not in matching else ")"
        return Finding("Fig. 7", paper, ours, UNDER_CONDITION, condition, text, why)
    if no_fade is not None and no_fade.voltage_ratio > 1.0:
        return Finding("Fig. 7", paper, ours, PARTLY, "no fade-in", paper_start, why)
    return Finding("Fig. 7", paper, ours, NOT_REPRODUCED, reason=reasons("roughness", "controller", "geometry"))


# --- Fig. 8 -----------------------------------------------------------------------------------
@topic("the nonlinear-only divergence near 10 m on KIMM03 (Fig. 8)")
def fig8_nonlinear_alone(studies: Studies) -> Finding:
    paper = (
        "Fig. 8 (KIMM03, 300 km/h, ratio 3000): the linear run stays stable, the nonlinear one diverges "
        "around 10 m, where the gap approaches -6.5 mm"
    )
    pair = model_pair(studies.rows("fig8"))
    if pair is None:
        ours, reproduced = "-", False
    else:
        lin, non = pair
        ours = (
            f"linear: {lin['status']} (smallest gap {fmt(lin.get('airgap_dev_min_mm'))} mm); "
            f"nonlinear: {non['status']} (smallest gap {fmt(non.get('airgap_dev_min_mm'))} mm"
            + (f", diverged at {fmt(non.get('diverged_at_m'))} m" if non["status"] == "diverged" else "")
            + f"); nonlinear / linear peak voltage = {_ratio(non, lin):.2f}"
        )
        reproduced = lin["status"] == "ok" and non["status"] == "diverged"
        at = as_number(non.get("diverged_at_m"))
        if reproduced and at is not None and AROUND_10M[0] < at <= AROUND_10M[1]:
            return Finding("Fig. 8", paper, ours, REPRODUCED)
    bands = nonlinear_alone_bands(studies.bisection("fig8_scale"), studies.bisection("startup_scale"))
    if not bands:
        verdict = PARTLY if reproduced else (NO_DATA if pair is None else NOT_REPRODUCED)
        return Finding("Fig. 8", paper, ours, verdict, reason=reasons("roughness", "controller"))
    near = [b for b in bands if b.at_m is not None and AROUND_10M[0] < b.at_m <= AROUND_10M[1]]
    chosen = (near or bands)[0]
    band = chosen.band
    condition = (
        f"fade_in_m = {chosen.fade_in_m:g} and roughness {band.text()} ({band.low / KIMM03_SCALE:.2f} to "
        f"{band.high / KIMM03_SCALE:.2f} x KIMM03)"
    )
    text = chosen.text()
    others = [b for b in bands if b is not chosen]
    if others:
        text += "; " + "; ".join(
            f"fade_in_m = {b.fade_in_m:g}, {b.where}: from scale {b.band.low:.2f}, at {fmt(b.at_m)} m" for b in others
        )
    return Finding("Fig. 8", paper, ours, UNDER_CONDITION if near else PARTLY, condition, text, reasons("fade_in", "roughness"))


@dataclass
class AloneBand:
    """Roughness scales at which only the nonlinear model diverges, at one fade-in length."""

    fade_in_m: float
    band: Band
    at_m: float | None  # where the nonlinear run at band.low diverged [m travelled]
    where: str  # "at the start" (start-up study) or "on the whole run"
    last_stable_gap_mm: float | None  # smallest gap of the last stable nonlinear run

    def text(self) -> str:
        return (
            f"fade_in_m = {self.fade_in_m:g}, {self.where}: nonlinear diverges from scale {self.band.low:.2f} on, "
            f"at {fmt(self.at_m)} m; linear stable over the whole run up to {self.band.high:.2f}; smallest gap of "
            f"the last stable nonlinear run {fmt(self.last_stable_gap_mm)} mm"
        )


def nonlinear_alone_bands(full: BisectionStudy | None, start: BisectionStudy | None) -> list[AloneBand]:
    """Per fade-in length of the whole-run study ``full``: the band in which only the nonlinear
    model diverges on the whole run, and the band in which it diverges at the start (the
    start-up study ``start``, short runs) while the linear one stays stable on the whole run."""
    out: list[AloneBand] = []
    if full is None:
        return out
    for fade in full.values_of(FADE) or [0.0]:
        lin = full.find(run__em_model="linear", irregularity__fade_in_m=fade)
        linear_ok = stable_up_to(lin, full.settings) if lin else None
        for study, where in ((start, "at the start"), (full, "on the whole run")):
            non = study.find(run__em_model="nonlinear", irregularity__fade_in_m=fade) if study else None
            if non is None or lin is None or non.result != "diverges" or non.first_diverged is None or linear_ok is None:
                continue
            if non.first_diverged <= linear_ok:
                last = non.runs.get(non.last_stable) if non.last_stable is not None else None
                gap = as_number(last.get("airgap_dev_min_mm")) if last else None
                out.append(AloneBand(float(fade), Band(non.first_diverged, linear_ok), non.diverged_at_m, where, gap))
    return out


# --- Fig. 9 -----------------------------------------------------------------------------------
def _at_threshold(value: float) -> str:
    """' (at the 10 % threshold)' for a value within a tenth of it, so a verdict that hinges on it says so."""
    return f" (at the {SMALL_DIFFERENCE:.0%} threshold)" if abs(value / SMALL_DIFFERENCE - 1.0) <= 0.1 else ""


@topic("little linear/nonlinear difference in the stable range (Fig. 9)")
def fig9_little_difference(studies: Studies) -> Finding:
    paper = "Fig. 9 (50-700 km/h, KIMM02, ratios 2000/3000): linear and nonlinear differ little in the stable range"
    rows = studies.rows("fig9")
    diffs = []
    gaps = {}
    for ratio in sorted({r[RATIO] for r in rows or []}):
        for _k, _label, mx, _rms in RESPONSES:
            diffs += [
                (rel_diff(n, lin), ratio, mx, v)
                for v, lin, n in paired(rows or [], mx, EM, "linear", "nonlinear", guideway__deflection_ratio=ratio)
            ]
        for v, _lin, gap in paired(rows or [], "airgap_dev_min_mm", EM, "linear", "nonlinear", guideway__deflection_ratio=ratio):
            gaps[(ratio, v)] = gap
    if not diffs:
        return Finding("Fig. 9", paper, "-", NO_DATA)
    median = float(np.median([d[0] for d in diffs]))
    per_response = {
        label.split(" [")[0]: float(np.median([d[0] for d in diffs if d[2] == mx]))
        for _k, label, mx, _rms in RESPONSES
        if any(d[2] == mx for d in diffs)
    }
    worst = max(diffs)
    ours = (
        f"median relative difference of the peaks over all stable pairs = {median:.1%} ("
        + ", ".join(f"{k} {100 * v:.3g}%" + _at_threshold(v) for k, v in per_response.items())
        + f"); largest {worst[0]:.1%} ({worst[2]}, ratio {worst[1]}, {worst[3]:g} km/h, smallest nonlinear gap "
        f"{fmt(gaps.get((worst[1], worst[3])))} mm)"
    )
    big = sorted({(d[1], d[3]) for d in diffs if d[0] >= 0.5})
    if big:
        ours += "; above 50 % only at " + ", ".join(f"ratio {r} {v:g} km/h (gap {fmt(gaps.get((r, v)))} mm)" for r, v in big)
    if all(v < SMALL_DIFFERENCE for v in per_response.values()):
        return Finding("Fig. 9", paper, ours, REPRODUCED)
    over = [k for k, v in per_response.items() if v >= SMALL_DIFFERENCE]
    verdict = PARTLY if median < SMALL_DIFFERENCE else NOT_REPRODUCED
    return Finding("Fig. 9", paper, ours, verdict, reason=f"the median difference of the {', '.join(over)} exceeds 10 %")


@topic("smaller responses at ratio 3000 than 2000 (Fig. 9)")
def fig9_ratio3000_smaller(studies: Studies) -> Finding:
    paper = "Fig. 9: the maximum responses at ratio 3000 are overall smaller than at ratio 2000"
    rows = studies.rows("fig9") or []
    smaller = []
    for em in ("linear", "nonlinear"):
        for _k, _label, mx, _rms in RESPONSES:
            smaller += [b < a for _v, a, b in paired(rows, mx, RATIO, 2000, 3000, run__em_model=em)]
    if not smaller:
        return Finding("Fig. 9", paper, "-", NO_DATA)
    share = sum(smaller) / len(smaller)
    ours = f"ratio-3000 peak below ratio-2000 peak in {share:.0%} of {len(smaller)} (speed, model, response) pairs"
    if share >= MAJORITY:
        return Finding("Fig. 9", paper, ours, REPRODUCED)
    return Finding("Fig. 9", paper, ours, PARTLY if share > 0.5 else NOT_REPRODUCED, reason=reasons("roughness", "geometry"))


def _grid_onsets(rows: list[Row]) -> str:
    parts = []
    for ratio in sorted({r[RATIO] for r in rows}):
        for em in ("linear", "nonlinear"):
            subset = select(rows, guideway__deflection_ratio=ratio, run__em_model=em)
            if not subset:
                continue
            v = first_diverging_speed(subset)
            top = max(r["run.speed_kmh"] for r in subset)
            parts.append(
                f"ratio {ratio} {em}: " + (f"first diverges at {v:g} km/h" if v else f"no divergence up to {top:g} km/h")
            )
    return "; ".join(parts)


def speed_window_text(window: SpeedWindow, settings: dict[str, Any]) -> str:
    """The critical scales per speed and how sharply they drop across 300 km/h."""
    speeds = sorted(window.nonlinear)
    text = "critical scale (x KIMM02), nonlinear: " + ", ".join(
        f"{v:g}: {critical_text(window.nonlinear[v], settings)}" for v in speeds
    )
    text += "; linear: " + ", ".join(f"{v:g}: {critical_text(window.linear.get(v), settings)}" for v in sorted(window.linear))
    if window.drop_across is not None:
        text += f"; drop across {PAPER_SPEED_KMH:g} km/h {window.drop_across:.0%}"
        if window.drop_rate_across is not None and window.median_drop_elsewhere is not None:
            text += (
                f" ({window.drop_rate_across * 50:.1%} per 50 km/h, elsewhere median {window.median_drop_elsewhere * 50:.1%}"
                f" per 50 km/h: {'sharp' if window.sharp else 'no sharp drop'})"
            )
    return text


@topic("the nonlinear divergence above 300 km/h at ratio 2000 (Fig. 9)")
def fig9_diverges_above_300(studies: Studies) -> Finding:
    paper = "Fig. 9: at ratio 2000 the nonlinear run diverges when the speed exceeds 300 km/h (the linear one does not)"
    rows = studies.rows("fig9")
    ours = _grid_onsets(rows) if rows else "-"
    if rows:
        nl = first_diverging_speed(select(rows, guideway__deflection_ratio=2000, run__em_model="nonlinear"))
        lin = first_diverging_speed(select(rows, guideway__deflection_ratio=2000, run__em_model="linear"))
        stable_to_300 = all(
            r["status"] == "ok"
            for r in select(rows, guideway__deflection_ratio=2000, run__em_model="nonlinear")
            if r["run.speed_kmh"] <= PAPER_SPEED_KMH
        )
        if nl is not None and nl > PAPER_SPEED_KMH and lin is None and stable_to_300:
            return Finding("Fig. 9", paper, ours, REPRODUCED)
    for name in sorted(studies.bisections):
        map_text = _speed_map_text(studies.bisection(name), ratio=2000)
        if map_text:
            ours += f"; {map_text}"
    study = studies.bisection("fig9_scale")
    windows = [w for w in (speed_window(study, f) for f in (study.values_of(FADE) if study else [])) if w is not None]
    if not windows:
        return Finding("Fig. 9", paper, ours, NO_DATA if rows is None else NOT_REPRODUCED, reason=reasons("roughness"))
    full = [w for w in windows if w.band_with_linear is not None]
    part = [w for w in windows if w.band is not None]
    chosen = (full or part or windows)[-1]  # the default fade-in (the largest) when several qualify
    text = speed_window_text(chosen, study.settings)  # type: ignore[union-attr]
    for w in windows:
        if w is not chosen:
            text += ". " + fade_difference(w, chosen, study.settings)  # type: ignore[union-attr]
    why = "the critical roughness falls gradually with speed, not sharply above 300 km/h" if not chosen.sharp else ""
    if chosen.band_with_linear is not None:
        band = chosen.band_with_linear
        condition = f"roughness {band.text()} (fade_in_m = {chosen.fade_in_m:g}), a band {band.width:.0%} wide"
        return Finding("Fig. 9", paper, ours, UNDER_CONDITION, condition, text, why or reasons("roughness"))
    if chosen.band is not None:
        condition = f"roughness {chosen.band.text()} (fade_in_m = {chosen.fade_in_m:g})"
        linear_too = [v for v, c in sorted(chosen.linear.items()) if c.diverges_at(chosen.band.low)]
        where = ", ".join(f"{v:g}" for v in linear_too) + " km/h" if linear_too else "some speeds"
        text += f"; at that roughness the linear model diverges too, at {where}"
        why = f"there the linear runs diverge too, at {where}; " + (why or "")
        return Finding("Fig. 9", paper, ours, PARTLY, condition, text, why.rstrip("; ") or reasons("controller"))
    return Finding("Fig. 9", paper, ours, NOT_REPRODUCED, "", text, why or reasons("roughness"))


def fade_difference(other: SpeedWindow, chosen: SpeedWindow, settings: dict[str, Any]) -> str:
    """Where another fade-in length changes the nonlinear critical scale per speed."""
    diff = [
        v
        for v in sorted(other.nonlinear)
        if critical_text(other.nonlinear[v], settings) != critical_text(chosen.nonlinear.get(v), settings)
    ]
    if not diff:
        return f"With fade_in_m = {other.fade_in_m:g} the nonlinear critical scales are the same"
    return f"With fade_in_m = {other.fade_in_m:g} the nonlinear critical scale differs only at " + ", ".join(
        f"{v:g} km/h ({critical_text(other.nonlinear[v], settings)})" for v in diff
    )


def _speed_map_text(study: BisectionStudy | None, ratio: int) -> str:
    """The speed-onset map's result at ``ratio`` and the smallest z0 (300 m runs)."""
    if study is None or study.key != "run.speed_kmh":
        return ""
    cases = [c for c in study.cases if c.parameters.get(RATIO) == ratio]
    if not cases:
        return ""
    z0 = min((c.parameters.get("vehicle.z0_mm", 8.0) for c in cases), default=8.0)
    case = next(c for c in cases if c.parameters.get("vehicle.z0_mm", 8.0) == z0)
    return f"stability map ({study.name}, ratio {ratio}, z0 {z0:g} mm): {onset_text(case, study.settings)}"


def onset_text(case: Any, settings: dict[str, Any], unit: str = "km/h") -> str:
    """'diverges between 343.75 and 350 km/h', 'stable up to 700 km/h', ..."""
    if case.result == "diverges" and case.last_stable is not None and case.first_diverged is not None:
        return f"diverges between {case.last_stable:g} and {case.first_diverged:g} {unit}"
    if case.result == "stable":
        return f"stable up to {fmt(stable_up_to(case, settings))} {unit}"
    if case.result == "diverges at low":
        return f"diverges already at {float(settings['low']):g} {unit}"
    return case.result


def section3_1(studies: Studies) -> list[Finding]:
    return [
        fig7_little_difference(studies),
        fig7_lower_except_voltage(studies),
        fig7_voltage_ratio(studies),
        fig8_nonlinear_alone(studies),
        fig9_little_difference(studies),
        fig9_ratio3000_smaller(studies),
        fig9_diverges_above_300(studies),
    ]
