"""The paper's conclusions 1-3, point by point (conclusions 4 and 5 are the findings of
Section 3.2 with the same statement, :mod:`orchestrator.report.findings_section3_2`)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from orchestrator.report.data import (
    EM,
    PROFILE,
    RATIO,
    RESPONSES,
    SPEED,
    STARTUP_WINDOW_M,
    Row,
    Studies,
    by_speed,
    ok,
    rel_diff,
    select,
)
from orchestrator.report.startup import nonlinear_alone, startup_points
from orchestrator.report.verdicts import (
    AMPLIFIED,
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

LOW_SPEED_KMH = 150.0  # conclusion 1's "low vehicle speed": up to 150 km/h


def _differences(pairs: list[tuple[Row, Row]]) -> list[float]:
    """Relative nonlinear - linear difference of the four peaks of Fig. 9 over stable pairs."""
    out = []
    for lin, non in pairs:
        if lin.get("status") == non.get("status") == "ok":
            for _k, _l, metric, _r in RESPONSES:
                a, b = non.get(metric), lin.get(metric)
                if isinstance(a, (int, float)) and isinstance(b, (int, float)) and b:
                    out.append(rel_diff(a, b))
    return out


def _pairs(rows: list[Row], keys: list[str]) -> list[tuple[Row, Row]]:
    """(linear, nonlinear) rows that agree on ``keys``."""
    groups: dict[tuple, dict[str, Row]] = {}
    for r in rows:
        groups.setdefault(tuple(r.get(k) for k in keys), {})[r.get(EM)] = r
    return [(g["linear"], g["nonlinear"]) for g in groups.values() if "linear" in g and "nonlinear" in g]


@topic("little difference under good conditions (concl. 1)")
def conclusion1_good_conditions(studies: Studies) -> Finding:
    paper = (
        "Concl. 1: linear and nonlinear analysis differ little under good conditions (low speed, good roughness, "
        "large deflection ratio, large nominal gap)"
    )
    groups: dict[str, list[float]] = {}
    rough = studies.rows("roughness") or []
    if rough:
        fair = min(r[PROFILE] for r in rough)  # KIMM01, the fair roughness
        groups[f"{fair} (roughness sweep)"] = _differences(_pairs(select(rough, irregularity__profile=fair), [SPEED]))
    fig9 = studies.rows("fig9") or []
    if fig9:
        keys = [SPEED, RATIO]
        groups[f"<= {LOW_SPEED_KMH:g} km/h (Fig. 9)"] = _differences(_pairs([r for r in fig9 if r[SPEED] <= LOW_SPEED_KMH], keys))
        for ratio in sorted({r[RATIO] for r in fig9}):
            groups[f"ratio {ratio} (Fig. 9)"] = _differences(_pairs(select(fig9, guideway__deflection_ratio=ratio), keys))
    groups = {k: v for k, v in groups.items() if v}
    if not groups:
        return Finding("Concl. 1", paper, "-", NO_DATA)
    medians = {k: float(np.median(v)) for k, v in groups.items()}
    ours = "median (largest) relative difference of the four peaks: " + ", ".join(
        f"{k} {medians[k]:.1%} ({max(groups[k]):.1%})" for k in groups
    )
    ours += "; no linear runs at z0 > 8 mm (Figs. 10/11 are nonlinear only)"
    if all(m < SMALL_DIFFERENCE for m in medians.values()):
        return Finding("Concl. 1", paper, ours, REPRODUCED)
    some = any(m < SMALL_DIFFERENCE for m in medians.values())
    return Finding("Concl. 1", paper, ours, PARTLY if some else NOT_REPRODUCED, reason=reasons("controller"))


@dataclass
class Amplification:
    """Nonlinear / linear peak voltage against the smallest gap over a set of run pairs."""

    largest: float  # the largest ratio
    label: str  # the pair it belongs to
    gap_mm: float  # that pair's smallest nonlinear gap deviation [mm]
    in_smallest_gaps: bool  # that pair is among the quarter of pairs with the smallest gaps
    mean_small: float  # mean ratio over that quarter
    mean_rest: float  # ... and over the others
    pairs: int

    @property
    def amplified(self) -> bool:
        return self.largest >= AMPLIFIED and self.in_smallest_gaps and self.mean_small > self.mean_rest

    def text(self) -> str:
        return (
            f"largest nonlinear / linear peak voltage {self.largest:.2f} ({self.label}, smallest gap {self.gap_mm:.2f} mm); "
            f"mean ratio over the quarter of the {self.pairs} pairs with the smallest gaps {self.mean_small:.2f}, "
            f"over the others {self.mean_rest:.2f}"
        )


def amplification(points: list[tuple[float, float, str]]) -> Amplification | None:
    """``points`` = (ratio, smallest gap deviation [mm], label); None for fewer than 4."""
    points = sorted((p for p in points if math.isfinite(p[0]) and math.isfinite(p[1])), key=lambda p: p[1])
    if len(points) < 4:
        return None
    quarter = max(1, len(points) // 4)
    small, rest = points[:quarter], points[quarter:]
    worst = max(points, key=lambda p: p[0])
    return Amplification(
        worst[0],
        worst[2],
        worst[1],
        worst in small,
        float(np.mean([p[0] for p in small])),
        float(np.mean([p[0] for p in rest])),
        len(points),
    )


@topic("responses amplified by the nonlinear force where the gap is small (concl. 2)")
def conclusion2_amplified(studies: Studies) -> Finding:
    paper = "Concl. 2: the responses are greatly amplified by the nonlinear force when the total gap gets small"
    fig9 = studies.rows("fig9") or []
    points = []  # (nonlinear / linear peak voltage, smallest nonlinear gap [mm], label)
    for ratio in sorted({r[RATIO] for r in fig9}):
        lin = by_speed(ok(select(fig9, guideway__deflection_ratio=ratio, run__em_model="linear")))
        non = by_speed(ok(select(fig9, guideway__deflection_ratio=ratio, run__em_model="nonlinear")))
        for v in sorted(set(lin) & set(non)):
            ratio_v = non[v]["voltage_dev_max_v"] / lin[v]["voltage_dev_max_v"]
            points.append((ratio_v, non[v]["airgap_dev_min_mm"], f"ratio {ratio}, {v:g} km/h"))
    default = amplification(points)
    ours = f"Fig. 9: {default.text()}" if default else "-"
    if default is not None and default.amplified:
        return Finding("Concl. 2", paper, ours, REPRODUCED)
    start = [
        (p.voltage_ratio, float(p.nonlinear.get("startup_airgap_min_mm") or math.nan), f"{p.profile}, fade-in {p.fade_in_m:g} m")
        for p in startup_points(studies.rows("startup"))
        if p.both_ok
    ]
    condition = amplification(start)
    if condition is None:
        return Finding("Concl. 2", paper, ours, NO_DATA if default is None else NOT_REPRODUCED, reason=reasons("fade_in"))
    text = f"start-up study (smallest gap of the first {STARTUP_WINDOW_M:g} m): {condition.text()}"
    if condition.amplified:
        return Finding("Concl. 2", paper, ours, UNDER_CONDITION, "a start with no (or a short) fade-in", text, reasons("fade_in"))
    partly = condition.largest >= AMPLIFIED or (default is not None and default.largest >= AMPLIFIED)
    return Finding("Concl. 2", paper, ours, PARTLY if partly else NOT_REPRODUCED, "", text, reasons("fade_in", "controller"))


@topic("nonlinear-only divergence under bad conditions (concl. 3)")
def conclusion3_nonlinear_alone(studies: Studies) -> Finding:
    paper = "Concl. 3 / Fig. 8: under bad conditions the nonlinear analysis can diverge while the linear one stays stable"
    rough = studies.rows("roughness") or []
    pairs = [(lin, non) for lin, non in _pairs(rough, [PROFILE, SPEED])]
    split = [(lin, non) for lin, non in pairs if lin["status"] == "ok" and non["status"] == "diverged"]
    texts = []
    if pairs:
        texts.append(
            "roughness sweep: "
            + "; ".join(
                f"{non[PROFILE]} {non[SPEED]:g} km/h: linear {lin['status']}, nonlinear {non['status']}"
                for lin, non in sorted(pairs, key=lambda p: (p[1][PROFILE], p[1][SPEED]))
            )
        )
    bands = []
    for name in ("fig9_scale", "fig8_scale", "startup_scale"):
        study = studies.bisection(name)
        if study is None:
            continue
        groups = [k for k in study.varying_keys() if k != EM]
        count = total = 0
        for case in study.cases:
            if case.parameters.get(EM) != "nonlinear":
                continue
            total += 1
            count += nonlinear_alone(case, study.twin(case, "linear", groups), study.settings) is not None
        if total:
            bands.append(f"{name}: a band of roughness where only the nonlinear model diverges in {count} of {total} cases")
    ours = "; ".join(texts) or "-"
    if split:
        return Finding("Concl. 3", paper, ours, REPRODUCED, ours_condition="; ".join(bands))
    if bands and any(" 0 of " not in b for b in bands):
        return Finding("Concl. 3", paper, ours, UNDER_CONDITION, "a rougher profile", "; ".join(bands), reasons("roughness"))
    if not pairs and not bands:
        return Finding("Concl. 3", paper, "-", NO_DATA)
    return Finding("Concl. 3", paper, ours, NOT_REPRODUCED, reason=reasons("roughness", "controller"))


def conclusions(studies: Studies) -> list[Finding]:
    return [conclusion1_good_conditions(studies), conclusion2_amplified(studies), conclusion3_nonlinear_alone(studies)]
