"""The paper's Section 3.2, point by point: the nominal air gap z0 (Figs. 10 and 11) and
conclusion 4 (a larger nominal gap removes the instability)."""

from __future__ import annotations

import math

import numpy as np

from orchestrator.report.data import (
    EM,
    RATIO,
    SPEED,
    Z0,
    BisectionStudy,
    Row,
    Studies,
    ok,
    rank_correlation,
    select,
    series,
    smallest_total_gap,
)
from orchestrator.report.findings_section3_1 import onset_text
from orchestrator.report.startup import critical_text
from orchestrator.report.verdicts import (
    INSENSITIVE_SPREAD,
    MAJORITY,
    NO_DATA,
    NOT_REPRODUCED,
    PARTLY,
    REPRODUCED,
    TREND_RANK,
    UNDER_CONDITION,
    Finding,
    reasons,
    topic,
)

DAF_SAME = 0.05  # "almost the same DAF": mean |DAF_deflection - DAF_moment| below 0.05
SMALL_SPREAD = 0.15  # Fig. 11 "not much different": median spread across z0 below 15 %
MEDIUM_SPEED_KMH = 300.0  # "low and medium speed" up to 300 km/h, "high speed" above


def _z0s(rows: list[Row]) -> list[float]:
    return sorted({r[Z0] for r in rows if r.get(Z0) is not None})


@topic("DAF growing steadily with speed (Fig. 10)")
def fig10_daf_grows(studies: Studies) -> Finding:
    paper = "Fig. 10 / concl. 5: the DAF grows steadily with speed (small at low speed, large at high speed)"
    rows = studies.rows("fig10_11")
    if not rows:
        return Finding("Fig. 10", paper, "-", NO_DATA)
    z0s = _z0s(rows)
    rho = {z: rank_correlation(*series(rows, "daf_deflection", vehicle__z0_mm=z)) for z in z0s}
    finite = [r for r in rho.values() if math.isfinite(r)]
    grows = bool(finite) and all(r > TREND_RANK for r in finite)
    speeds, dafs = series(rows, "daf_deflection", vehicle__z0_mm=z0s[0])
    ours = "rank correlation of DAF(deflection) with speed: " + ", ".join(
        f"z0 {z:g}: {v:.2f}" for z, v in rho.items() if math.isfinite(v)
    )
    if dafs:
        top = int(np.argmax(dafs))
        ours += f"; z0 {z0s[0]:g} mm: DAF {dafs[0]:.3f} at {speeds[0]:g} km/h, largest {dafs[top]:.3f} at {speeds[top]:g} km/h"
    return Finding("Fig. 10", paper, ours, REPRODUCED if grows else NOT_REPRODUCED, reason="" if grows else reasons("resonance"))


@topic("deflection DAF = moment DAF at low speed, above it at high speed (Fig. 10)")
def fig10_deflection_vs_moment(studies: Studies) -> Finding:
    paper = (
        "Fig. 10 / concl. 5: the DAF of deflection is almost that of the moment at low and medium speed, "
        "the deflection's is higher at high speed"
    )
    rows = studies.rows("fig10_11") or []
    low, high = [], []
    for r in ok(rows):
        if r.get("daf_deflection") is None or r.get("daf_moment") is None:
            continue
        (low if r[SPEED] <= MEDIUM_SPEED_KMH else high).append(r["daf_deflection"] - r["daf_moment"])
    if not (low and high):
        return Finding("Fig. 10", paper, "-", NO_DATA)
    low_gap = float(np.mean(np.abs(low)))
    high_share = float(np.mean(np.array(high) > 0))
    ours = (
        f"mean |DAF_defl - DAF_moment| at <= {MEDIUM_SPEED_KMH:g} km/h = {low_gap:.3f}; DAF_defl > DAF_moment in "
        f"{high_share:.0%} of runs above {MEDIUM_SPEED_KMH:g} km/h"
    )
    if low_gap < DAF_SAME and high_share >= MAJORITY:
        return Finding("Fig. 10", paper, ours, REPRODUCED)
    partly = low_gap < DAF_SAME or high_share > 0.5
    return Finding("Fig. 10", paper, ours, PARTLY if partly else NOT_REPRODUCED, reason=reasons("resonance"))


@topic("DAF insensitive to z0 (Fig. 10)")
def fig10_insensitive_to_z0(studies: Studies) -> Finding:
    paper = "Fig. 10: the DAF is not sensitive to z0"
    rows = studies.rows("fig10_11") or []
    z0s = _z0s(rows)
    spreads = []
    for v in sorted({r[SPEED] for r in rows}):
        values = [r["daf_deflection"] for r in ok(select(rows, run__speed_kmh=v)) if r.get("daf_deflection") is not None]
        if len(values) == len(z0s) > 1:
            spreads.append((max(values) - min(values)) / float(np.mean(values)))
    if not spreads:
        return Finding("Fig. 10", paper, "-", NO_DATA)
    worst, median = max(spreads), float(np.median(spreads))
    ours = f"largest spread of DAF(deflection) across z0 at one speed = {worst:.1%} (median {median:.1%})"
    if worst < INSENSITIVE_SPREAD:
        return Finding("Fig. 10", paper, ours, REPRODUCED)
    return Finding("Fig. 10", paper, ours, PARTLY if median < INSENSITIVE_SPREAD else NOT_REPRODUCED)


@topic("air gap and car body acceleration insensitive to z0 (Fig. 11)")
def fig11_gap_and_carbody(studies: Studies) -> Finding:
    paper = "Fig. 11: the maximum and RMS of the air gap and the car body acceleration differ little with z0"
    rows = studies.rows("fig10_11") or []
    spreads = {}
    for metric in ("airgap_dev_absmax_mm", "airgap_dev_rms_mm", "carbody_acc_max_m_s2", "carbody_acc_rms_m_s2"):
        values = []
        for v in sorted({r[SPEED] for r in rows}):
            at = [r[metric] for r in ok(select(rows, run__speed_kmh=v)) if r.get(metric) is not None]
            if len(at) > 1:
                values.append((max(at) - min(at)) / float(np.mean(at)))
        if values:
            spreads[metric] = float(np.median(values))
    if not spreads:
        return Finding("Fig. 11", paper, "-", NO_DATA)
    ours = "median spread across z0: " + ", ".join(f"{k} {v:.1%}" for k, v in spreads.items())
    if max(spreads.values()) < SMALL_SPREAD:
        return Finding("Fig. 11", paper, ours, REPRODUCED)
    return Finding("Fig. 11", paper, ours, PARTLY if min(spreads.values()) < SMALL_SPREAD else NOT_REPRODUCED)


def _trend_with_z0(rows: list[Row], metric: str) -> list[float]:
    """Per speed where every z0 is ok: the rank correlation of ``metric`` with z0."""
    z0s = _z0s(rows)
    out = []
    for v in sorted({r[SPEED] for r in rows}):
        at = {r[Z0]: r[metric] for r in ok(select(rows, run__speed_kmh=v)) if r.get(metric) is not None}
        if len(at) == len(z0s) > 2:
            out.append(rank_correlation(z0s, [at[z] for z in z0s]))
    return out


def _fig11_trend(studies: Studies, metric: str, word: str, sign: int) -> Finding:
    paper = f"Fig. 11: the {word} as z0 grows"
    trend = _trend_with_z0(studies.rows("fig10_11") or [], metric)
    if not trend:
        return Finding("Fig. 11", paper, "-", NO_DATA)
    share = float(np.mean([sign * t > TREND_RANK for t in trend]))
    ours = f"rank correlation with z0 beyond {sign * TREND_RANK:+.1f} at {share:.0%} of {len(trend)} speeds"
    if share >= MAJORITY:
        return Finding("Fig. 11", paper, ours, REPRODUCED)
    return Finding("Fig. 11", paper, ours, PARTLY if share >= 0.5 else NOT_REPRODUCED, reason=reasons("controller", "geometry"))


@topic("peak voltage falling with z0 (Fig. 11)")
def fig11_voltage_falls(studies: Studies) -> Finding:
    return _fig11_trend(studies, "voltage_dev_max_v", "maximum voltage falls", -1)


@topic("peak current rising with z0 (Fig. 11)")
def fig11_current_rises(studies: Studies) -> Finding:
    return _fig11_trend(studies, "current_dev_max_a", "maximum current rises", +1)


# --- conclusion 4 -------------------------------------------------------------------------------
def _speed_maps(studies: Studies) -> list[BisectionStudy]:
    """The speed-onset maps over z0 (``maglev stability`` with key run.speed_kmh)."""
    return [s for s in studies.bisections.values() if s.key == SPEED and Z0 in s.parameter_keys and len(s.values_of(Z0)) > 1]


def _map_removes(study: BisectionStudy) -> tuple[bool, str]:
    """(a larger z0 removes or raises every onset found, text) of one speed-onset map."""
    parts, removes = [], False
    groups = study.values_of(RATIO) or [None]
    for ratio in groups:
        where = {"guideway__deflection_ratio": ratio} if ratio is not None else {}
        cases = sorted(
            (c for c in study.cases if ratio is None or c.parameters.get(RATIO) == ratio), key=lambda c: c.parameters[Z0]
        )
        onsets = [c.first_diverged if c.result == "diverges" else (math.inf if c.result == "stable" else None) for c in cases]
        if any(o is None for o in onsets):
            continue
        rising = all(b >= a for a, b in zip(onsets, onsets[1:]))  # type: ignore[operator]
        if rising and onsets[0] < onsets[-1]:  # type: ignore[operator]
            removes = True
        label = f"ratio {ratio}" if where else "all"
        parts.append(f"{label}: " + ", ".join(f"z0 {c.parameters[Z0]:g}: {onset_text(c, study.settings)}" for c in cases))
    return removes, f"{study.name}: " + "; ".join(parts)


@topic("a larger nominal gap removing the instability (concl. 4)")
def z0_removes_instability(studies: Studies) -> Finding:
    paper = "Sec. 3.2 / concl. 4: a larger nominal gap z0 (i0 ~ z0) removes the instability of the nonlinear analysis"
    rows = studies.rows("fig10_11") or []
    texts, removed = [], False
    if rows:
        z0s = _z0s(rows)
        diverged = {z: len([r for r in select(rows, vehicle__z0_mm=z) if r["status"] == "diverged"]) for z in z0s}
        margin = {z: smallest_total_gap(ok(select(rows, vehicle__z0_mm=z))) for z in z0s}
        texts.append(
            "Fig. 10/11 grid, diverged runs per z0: "
            + ", ".join(f"{z:g} mm: {n}" for z, n in diverged.items())
            + "; smallest total gap z0 + dz of the stable runs: "
            + ", ".join(f"{z:g} mm: {m:.2f} mm" for z, m in margin.items() if math.isfinite(m))
        )
        removed = bool(z0s) and diverged[z0s[0]] > 0 and diverged[z0s[-1]] == 0
    for study in _speed_maps(studies):
        removes, text = _map_removes(study)
        removed = removed or removes
        texts.append(text)
    start = studies.bisection("startup_scale_z0")
    start_text, start_rises = "", False
    if start is not None:
        cases = sorted((c for c in start.cases if c.parameters.get(EM) == "nonlinear"), key=lambda c: c.parameters[Z0])
        values = [c.first_diverged if c.result == "diverges" else math.inf for c in cases]
        start_rises = len(values) > 1 and all(b > a for a, b in zip(values, values[1:]))
        start_text = "no fade-in, critical roughness scale of the nonlinear model (x KIMM02, first 150 m): " + ", ".join(
            f"z0 {c.parameters[Z0]:g} mm: {critical_text(c, start.settings)}" for c in cases
        )
    ours = "; ".join(texts) or "-"
    if removed:
        return Finding("Sec. 3.2", paper, ours, REPRODUCED, ours_condition=start_text)
    if start_rises:
        return Finding(
            "Sec. 3.2",
            paper,
            ours,
            UNDER_CONDITION,
            "no fade-in and a roughness the z0 = 8 mm run does not survive",
            start_text,
            reasons("roughness"),
        )
    if not texts and start is None:
        return Finding("Sec. 3.2", paper, "-", NO_DATA)
    return Finding("Sec. 3.2", paper, ours, NOT_REPRODUCED, reason=reasons("roughness", "controller"))


def section3_2(studies: Studies) -> list[Finding]:
    return [
        fig10_daf_grows(studies),
        fig10_deflection_vs_moment(studies),
        fig10_insensitive_to_z0(studies),
        fig11_gap_and_carbody(studies),
        fig11_voltage_falls(studies),
        fig11_current_rises(studies),
        z0_removes_instability(studies),
    ]
