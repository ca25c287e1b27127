"""The paper's findings, each computed from the sweep results with the thresholds stated here."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from orchestrator.report.data import (
    EM,
    RATIO,
    RESPONSES,
    SPEED,
    Z0,
    Row,
    by_speed,
    first_diverging_speed,
    fmt,
    ok,
    paired,
    rank_correlation,
    rel_diff,
    select,
    series,
    smallest_total_gap,
    study_base,
)

# thresholds of the verdicts (stated in the report)
SMALL_DIFFERENCE = 0.10  # "little difference": relative difference below 10 %
INSENSITIVE_SPREAD = 0.05  # "insensitive": spread across z0 below 5 % of the mean
TREND_RANK = 0.7  # "grows/falls with": Spearman rank correlation beyond +-0.7


@dataclass
class Finding:
    study: str
    paper: str
    ours: str
    verdict: str  # "reproduced", "partly", "not reproduced", "no data"
    reason: str = ""


# --- findings ---------------------------------------------------------------------------------
REASONS = {
    "roughness": "stand-in irregularity (synthetic PSD profile, not the measured KIMM data): the local "
    "gap minima, where the nonlinear terms matter, fall elsewhere and are of another size",
    "controller": "reconstructed UTM-01 estimator matrix As (Eq. 22a is scrambled in the source); its "
    "damping sets how close the gap gets to the rail",
    "geometry": "assumed magnet/bogie geometry and F_m0 from equilibrium (not given in the paper)",
}


def _reasons(*keys: str) -> str:
    return "; ".join(REASONS[k] for k in keys)


def _peak_location(result, channel: str, mode: str) -> tuple[float, float]:
    """(value, distance [m]) of the largest |channel| ("abs") or smallest ("min") value."""
    data = result.channels[channel]
    data = data.reshape(len(result.time), -1)
    if mode == "min":
        i = int(np.nanargmin(data.min(axis=1)))
        return float(data[i].min()), float(result.distance[i])
    i = int(np.nanargmax(np.abs(data).max(axis=1)))
    return float(np.abs(data[i]).max()), float(result.distance[i])


def findings_fig7(rows: list[Row] | None, results: list[Any] | None) -> list[Finding]:
    if not rows or len(ok(rows)) < 2:
        return [Finding("Fig. 7", "linear vs nonlinear at 300 km/h, KIMM02, ratio 3000", "-", "no data")]
    lin, non = (select(rows, run__em_model=em)[0] for em in ("linear", "nonlinear"))
    metrics = {
        "air gap": "airgap_dev_absmax_mm",
        "car body acc.": "carbody_acc_max_m_s2",
        "bogie acc.": "bogie_acc_max_m_s2",
        "current": "current_dev_max_a",
        "deflection": "deflection_max_mm",
    }
    diffs = {name: rel_diff(non[m], lin[m]) for name, m in metrics.items()}
    worst = max(diffs, key=lambda k: diffs[k])
    out = [
        Finding(
            "Fig. 7",
            "time histories of linear and nonlinear analysis make little difference",
            "largest relative difference of the peaks (gap, car body, bogie, current, deflection): "
            f"{diffs[worst]:.1%} ({worst}); " + ", ".join(f"{k} {v:.1%}" for k, v in diffs.items()),
            "reproduced" if diffs[worst] < SMALL_DIFFERENCE else "not reproduced",
            "" if diffs[worst] < SMALL_DIFFERENCE else _reasons("roughness", "controller"),
        )
    ]
    lower = [k for k, m in metrics.items() if non[m] < lin[m]]
    out.append(
        Finding(
            "Fig. 7",
            "nonlinear maxima slightly lower than linear ones, except the voltage",
            f"nonlinear lower for {len(lower)} of {len(metrics)} peaks ({', '.join(lower) or 'none'}); "
            f"voltage nonlinear/linear = {non['voltage_dev_max_v'] / lin['voltage_dev_max_v']:.2f}",
            "reproduced"
            if len(lower) == len(metrics) and non["voltage_dev_max_v"] > lin["voltage_dev_max_v"]
            else ("partly" if lower else "not reproduced"),
            _reasons("roughness"),
        )
    )
    ratio = non["voltage_dev_max_v"] / lin["voltage_dev_max_v"]
    where = ""
    if results:
        _v, at_v = _peak_location(results[1], "voltage", "abs")
        gap, at_gap = _peak_location(results[1], "airgap", "min")
        where = f"; nonlinear peak voltage at {at_v:.0f} m, smallest gap {gap * 1e3:.2f} mm at {at_gap:.0f} m"
    out.append(
        Finding(
            "Fig. 7",
            "nonlinear peak voltage about 1.33 x the linear one, at ~10 m where the gap is smallest",
            f"nonlinear / linear peak voltage = {ratio:.2f} (linear {lin['voltage_dev_max_v']:.1f} V, "
            f"nonlinear {non['voltage_dev_max_v']:.1f} V){where}",
            "reproduced" if ratio >= 1.2 else ("partly" if ratio > 1.0 else "not reproduced"),
            "" if ratio >= 1.2 else _reasons("roughness", "controller", "geometry"),
        )
    )
    return out


def findings_fig8(rows: list[Row] | None) -> list[Finding]:
    if not rows or len(rows) < 2:
        return [Finding("Fig. 8", "KIMM03: linear stable, nonlinear diverges", "-", "no data")]
    lin, non = (select(rows, run__em_model=em)[0] for em in ("linear", "nonlinear"))
    text = (
        f"linear: {lin['status']} (smallest gap {fmt(lin['airgap_dev_min_mm'])} mm); "
        f"nonlinear: {non['status']} (smallest gap {fmt(non['airgap_dev_min_mm'])} mm"
        + (f", diverged at {non['diverged_at_m']:.1f} m" if non["status"] == "diverged" else "")
        + f"); nonlinear / linear peak voltage = {non['voltage_dev_max_v'] / lin['voltage_dev_max_v']:.2f}"
    )
    reproduced = lin["status"] == "ok" and non["status"] == "diverged"
    return [
        Finding(
            "Fig. 8",
            "with KIMM03 the linear run stays stable, the nonlinear run diverges near 10 m (gap near -6.5 mm)",
            text,
            "reproduced" if reproduced else "not reproduced",
            "" if reproduced else _reasons("roughness", "controller"),
        )
    ]


def findings_fig9(rows: list[Row] | None) -> list[Finding]:
    if not rows:
        return [Finding("Fig. 9", "speed sweep 50..700 km/h", "-", "no data")]
    out = []
    diffs = []
    for ratio in sorted({r[RATIO] for r in rows}):
        for _k, _label, mx, _rms in RESPONSES:
            diffs += [
                (rel_diff(n, lin), ratio, mx, v)
                for v, lin, n in paired(rows, mx, EM, "linear", "nonlinear", guideway__deflection_ratio=ratio)
            ]
    if diffs:
        median = float(np.median([d[0] for d in diffs]))
        worst = max(diffs)
        out.append(
            Finding(
                "Fig. 9",
                "linear and nonlinear differ little in the stable range",
                f"median relative difference of the peaks over all stable pairs = {median:.1%}; largest {worst[0]:.1%} "
                f"({worst[2]}, ratio {worst[1]}, {worst[3]:g} km/h)",
                "reproduced" if median < SMALL_DIFFERENCE else "not reproduced",
            )
        )
    out += _amplification_finding(rows)
    smaller = []
    for em in ("linear", "nonlinear"):
        for _k, _label, mx, _rms in RESPONSES:
            smaller += [b < a for _v, a, b in paired(rows, mx, RATIO, 2000, 3000, run__em_model=em)]
    if smaller:
        share = sum(smaller) / len(smaller)
        out.append(
            Finding(
                "Fig. 9",
                "maximum responses at ratio 3000 are overall smaller than at ratio 2000",
                f"ratio-3000 peak below ratio-2000 peak in {share:.0%} of {len(smaller)} (speed, model, response) pairs",
                "reproduced" if share >= 0.75 else ("partly" if share > 0.5 else "not reproduced"),
                "" if share >= 0.75 else _reasons("roughness", "geometry"),
            )
        )
    onset = {
        (ratio, em): first_diverging_speed(select(rows, guideway__deflection_ratio=ratio, run__em_model=em))
        for ratio in (2000, 3000)
        for em in ("linear", "nonlinear")
    }
    text = "; ".join(
        f"ratio {r} {em}: " + (f"first diverges at {v:g} km/h" if v else "no divergence up to 700 km/h")
        for (r, em), v in onset.items()
    )
    nl2000 = onset[(2000, "nonlinear")]
    reproduced = nl2000 is not None and nl2000 > 300 and onset[(2000, "linear")] is None
    out.append(
        Finding(
            "Fig. 9",
            "at ratio 2000 the nonlinear run diverges above 300 km/h (the linear one does not)",
            text,
            "reproduced" if reproduced and nl2000 <= 400 else ("partly" if reproduced else "not reproduced"),
            "" if reproduced and nl2000 <= 400 else _reasons("roughness", "controller", "geometry"),
        )
    )
    return out


def _amplification_finding(rows: list[Row]) -> list[Finding]:
    """Conclusion 2: the nonlinear force amplifies the responses where the gap gets small."""
    pairs = []  # (nonlinear/linear peak voltage, smallest nonlinear gap [mm], ratio, speed)
    for ratio in sorted({r[RATIO] for r in rows}):
        lin = by_speed(ok(select(rows, guideway__deflection_ratio=ratio, run__em_model="linear")))
        non = by_speed(ok(select(rows, guideway__deflection_ratio=ratio, run__em_model="nonlinear")))
        for v in sorted(set(lin) & set(non)):
            pairs.append((non[v]["voltage_dev_max_v"] / lin[v]["voltage_dev_max_v"], non[v]["airgap_dev_min_mm"], ratio, v))
    if len(pairs) < 3:
        return []
    worst = max(pairs)
    rho = rank_correlation([p[0] for p in pairs], [p[1] for p in pairs])
    amplified = worst[0] >= 1.3 and rho < -0.5
    return [
        Finding(
            "Fig. 9",
            "responses are greatly amplified by the nonlinear force where the total gap gets small (conclusion 2)",
            f"largest nonlinear / linear peak voltage = {worst[0]:.2f} (ratio {worst[2]}, {worst[3]:g} km/h, smallest gap "
            f"{worst[1]:.2f} mm); rank correlation of that ratio with the smallest gap = {rho:.2f} over {len(pairs)} pairs",
            "reproduced" if amplified else ("partly" if worst[0] >= 1.3 or rho < -0.5 else "not reproduced"),
            "" if amplified else _reasons("roughness", "controller"),
        )
    ]


def findings_fig10(rows: list[Row] | None) -> list[Finding]:
    if not rows:
        return [Finding("Fig. 10", "DAF vs speed for each z0", "-", "no data")]
    z0s = sorted({r[Z0] for r in rows})
    rho = {z: rank_correlation(*series(rows, "daf_deflection", vehicle__z0_mm=z)) for z in z0s}
    grows = all(r > TREND_RANK for r in rho.values() if math.isfinite(r))
    speeds, dafs = series(rows, "daf_deflection", vehicle__z0_mm=z0s[0])
    out = [
        Finding(
            "Fig. 10",
            "DAF grows steadily with speed (small at low speed, large at high speed)",
            "rank correlation of DAF(deflection) with speed: "
            + ", ".join(f"z0 {z:g}: {v:.2f}" for z, v in rho.items())
            + (f"; z0 {z0s[0]:g} mm: DAF {dafs[0]:.3f} at {speeds[0]:g} km/h, {max(dafs):.3f} max" if dafs else ""),
            "reproduced" if grows else "not reproduced",
            "" if grows else "girder resonances (speed = f1 x span x k) make the DAF rise and fall, not steadily grow",
        )
    ]
    low, high = [], []
    for r in ok(rows):
        if r.get("daf_deflection") is None or r.get("daf_moment") is None:
            continue
        (low if r[SPEED] <= 300 else high).append(r["daf_deflection"] - r["daf_moment"])
    if low and high:
        low_gap = float(np.mean(np.abs(low)))
        high_share = float(np.mean(np.array(high) > 0))
        out.append(
            Finding(
                "Fig. 10",
                "DAF of deflection ~ DAF of moment at low and medium speed, deflection's higher at high speed",
                f"mean |DAF_defl - DAF_moment| at <= 300 km/h = {low_gap:.3f}; DAF_defl > DAF_moment in "
                f"{high_share:.0%} of runs above 300 km/h",
                "reproduced"
                if low_gap < 0.05 and high_share >= 0.75
                else ("partly" if low_gap < 0.05 or high_share > 0.5 else "not reproduced"),
            )
        )
    spreads = []
    for v in sorted({r[SPEED] for r in rows}):
        values = [r["daf_deflection"] for r in ok(select(rows, run__speed_kmh=v)) if r.get("daf_deflection") is not None]
        if len(values) == len(z0s):
            spreads.append((max(values) - min(values)) / float(np.mean(values)))
    if spreads:
        worst = max(spreads)
        out.append(
            Finding(
                "Fig. 10",
                "DAF is not sensitive to z0",
                f"largest spread of DAF(deflection) across z0 at one speed = {worst:.1%} "
                f"(median {float(np.median(spreads)):.1%})",
                "reproduced"
                if worst < INSENSITIVE_SPREAD
                else ("partly" if float(np.median(spreads)) < INSENSITIVE_SPREAD else "not reproduced"),
            )
        )
    return out


def _trend_with_z0(rows: list[Row], metric: str) -> list[float]:
    """Per speed where every z0 is ok: the rank correlation of ``metric`` with z0."""
    z0s = sorted({r[Z0] for r in rows})
    out = []
    for v in sorted({r[SPEED] for r in rows}):
        at = {r[Z0]: r[metric] for r in ok(select(rows, run__speed_kmh=v)) if r.get(metric) is not None}
        if len(at) == len(z0s):
            out.append(rank_correlation(z0s, [at[z] for z in z0s]))
    return out


def findings_fig11(rows: list[Row] | None) -> list[Finding]:
    if not rows:
        return [Finding("Fig. 11", "responses vs speed for each z0", "-", "no data")]
    out = []
    spreads = {}
    for metric in ("airgap_dev_absmax_mm", "airgap_dev_rms_mm", "carbody_acc_max_m_s2", "carbody_acc_rms_m_s2"):
        values = []
        for v in sorted({r[SPEED] for r in rows}):
            at = [r[metric] for r in ok(select(rows, run__speed_kmh=v)) if r.get(metric) is not None]
            if len(at) > 1:
                values.append((max(at) - min(at)) / float(np.mean(at)))
        spreads[metric] = float(np.median(values)) if values else float("nan")
    out.append(
        Finding(
            "Fig. 11",
            "max and RMS of air gap and car body acc. differ little with z0",
            "median spread across z0: " + ", ".join(f"{k} {v:.1%}" for k, v in spreads.items()),
            "reproduced" if max(spreads.values()) < 0.15 else ("partly" if min(spreads.values()) < 0.15 else "not reproduced"),
            "",
        )
    )
    for metric, word, sign in (("voltage_dev_max_v", "peak voltage falls", -1), ("current_dev_max_a", "peak current rises", +1)):
        trend = _trend_with_z0(rows, metric)
        share = float(np.mean([sign * t > TREND_RANK for t in trend])) if trend else float("nan")
        out.append(
            Finding(
                "Fig. 11",
                f"{word} as z0 grows",
                f"rank correlation with z0 beyond {sign * TREND_RANK:+.1f} at {share:.0%} of {len(trend)} speeds",
                "reproduced" if share >= 0.75 else ("partly" if share >= 0.5 else "not reproduced"),
                "" if share >= 0.75 else _reasons("controller", "geometry"),
            )
        )
    diverged = {
        z: len([r for r in select(rows, vehicle__z0_mm=z) if r["status"] == "diverged"]) for z in sorted({r[Z0] for r in rows})
    }
    z0s = sorted(diverged)
    removes = diverged[z0s[0]] > 0 and diverged[z0s[-1]] == 0
    margin = {z: smallest_total_gap(ok(select(rows, vehicle__z0_mm=z))) for z in z0s}
    margin_grows = all(b > a for a, b in zip(margin.values(), list(margin.values())[1:]))
    if removes:
        verdict = "reproduced"
    elif not any(diverged.values()):
        verdict = "partly" if margin_grows else "not reproduced"
    else:
        verdict = "not reproduced"
    out.append(
        Finding(
            "Fig. 11",
            "a larger z0 removes the instability (conclusion 4: enlarge the nominal gap)",
            "diverged runs per z0: "
            + ", ".join(f"{z:g} mm: {n}" for z, n in diverged.items())
            + "; smallest total gap z0 + dz over the stable runs: "
            + ", ".join(f"{z:g} mm: {m:.2f} mm" for z, m in margin.items()),
            verdict,
            ""
            if removes
            else "no run diverges at z0 = 8 mm here, so there is no instability to remove; the margin to the "
            "rail grows with z0 instead; " + _reasons("roughness", "controller"),
        )
    )
    return out


def findings_roughness(rows: list[Row] | None) -> list[Finding]:
    """Conclusions 1 and 3 from the KIMM01/02/03 sweep."""
    if not rows:
        return []
    pairs = []  # (profile, speed, linear row, nonlinear row)
    for profile in sorted({r["irregularity.profile"] for r in rows}):
        for v in sorted({r[SPEED] for r in rows}):
            pair = {r[EM]: r for r in select(rows, irregularity__profile=profile, run__speed_kmh=v)}
            if len(pair) == 2:
                pairs.append((profile, v, pair["linear"], pair["nonlinear"]))
    best = min(r["irregularity.profile"] for r in rows)  # KIMM01, the fair roughness
    diffs = [
        rel_diff(n[m], lin[m])
        for profile, _v, lin, n in pairs
        if profile == best and lin["status"] == n["status"] == "ok"
        for _k, _l, m, _r in RESPONSES
    ]
    out = []
    if diffs:
        worst = max(diffs)
        out.append(
            Finding(
                "Roughness",
                "under good conditions (fair roughness) linear and nonlinear differ little (conclusion 1)",
                f"{best}: largest relative difference of the peaks (gap, car body, current, voltage) = {worst:.1%}",
                "reproduced" if worst < SMALL_DIFFERENCE else ("partly" if worst < 2 * SMALL_DIFFERENCE else "not reproduced"),
                ""
                if worst < SMALL_DIFFERENCE
                else "the linear model gives the higher peak voltage here; " + _reasons("controller"),
            )
        )
    split = [(p, v) for p, v, lin, n in pairs if lin["status"] == "ok" and n["status"] == "diverged"]
    text = "; ".join(f"{p} {v:g} km/h: linear {lin['status']}, nonlinear {n['status']}" for p, v, lin, n in pairs)
    out.append(
        Finding(
            "Roughness",
            "under bad conditions the nonlinear model can diverge while the linear one stays stable (conclusion 3)",
            text,
            "reproduced" if split else "not reproduced",
            "" if split else _reasons("roughness", "controller"),
        )
    )
    return out


# the paper's reference onset per roughness: (ratio, claim, lowest and highest speed that agree)
PAPER_ONSET = {
    "kimm02": (2000, "ratio 2000, z0 = 8 mm: the nonlinear model diverges above ~300 km/h (Fig. 9)", 300.0, 400.0),
    "kimm03": (3000, "ratio 3000, z0 = 8 mm: the nonlinear model diverges at 300 km/h (Fig. 8)", 0.0, 300.0),
}


def findings_stability(study: dict[str, Any] | None, label: str = "Stability") -> list[Finding]:
    if not study or not study.get("cases"):
        return [Finding(label, "onset speed of divergence per ratio and z0", "-", "no data")]
    cases = study["cases"]
    onset = {(c[RATIO], c[Z0]): c for c in cases}
    out = []
    base = study_base(study)
    reference = PAPER_ONSET.get(base.profile_name if base else "")
    z_min = min(x[Z0] for x in cases)
    if reference and (reference[0], z_min) in onset:
        c = onset[(reference[0], z_min)]
        agrees = c["result"] == "diverges" and reference[2] < c["first_diverged"] <= reference[3] + study["bisect"]["tolerance"]
        out.append(
            Finding(
                label,
                reference[1],
                _onset_text(c),
                "reproduced" if agrees else ("partly" if c["result"] in ("diverges", "diverges at low") else "not reproduced"),
                "" if agrees else _reasons("roughness", "controller", "geometry"),
            )
        )
    high = study["bisect"]["high"]
    for ratio in sorted({c[RATIO] for c in cases}):
        speeds = [
            (z, onset[(ratio, z)]["first_diverged"] or (high + 1.0))
            for z in sorted({c[Z0] for c in cases})
            if (ratio, z) in onset
        ]
        rising = all(b >= a for (_z, a), (_w, b) in zip(speeds, speeds[1:]))
        out.append(
            Finding(
                label,
                f"ratio {ratio}: a larger z0 raises (or removes) the onset of divergence",
                "; ".join(f"z0 {z:g} mm: {_onset_text(onset[(ratio, z)])}" for z, _ in speeds),
                "reproduced"
                if rising and any(onset[(ratio, z)]["result"] == "diverges" for z, _ in speeds)
                else (
                    "no divergence found" if all(onset[(ratio, z)]["result"] == "stable" for z, _ in speeds) else "not reproduced"
                ),
            )
        )
    return out


def grid_onsets(*grids: list[Row] | None) -> dict[tuple[int, float], str]:
    """(ratio, z0) -> first diverging speed of the nonlinear runs of the full-length grids."""
    groups: dict[tuple[int, float], list[Row]] = {}
    for rows in grids:
        for row in rows or []:
            if row.get("em_model") == "nonlinear":
                groups.setdefault((row["deflection_ratio"], row["z0_mm"]), []).append(row)
    out = {}
    for key, subset in groups.items():
        onset = first_diverging_speed(subset)
        out[key] = f"{onset:g}" if onset else f"none up to {max(r[SPEED] for r in subset):g}"
    return out


def _onset_text(case: Row) -> str:
    if case["result"] == "diverges":
        return f"diverges between {case['last_stable']:g} and {case['first_diverged']:g} km/h"
    if case["result"] == "stable":
        return f"stable up to {case['last_stable']:g} km/h"
    return case["result"]
