"""Figures and findings of the paper's studies, regenerated from sweep results.

``maglev report [--sweeps DIR] [--out DIR]`` reads the sweeps written by ``maglev sweep``
(``DIR/<name>/sweep.csv`` and the kept time series) and ``maglev stability``, draws

* ``fig7.png`` / ``fig8.png``: time histories, linear vs nonlinear (``results.plot_timeseries``);
* ``fig9.png``: max and RMS of air gap, car body acc., current, voltage vs speed, both
  deflection ratios and both magnet models, diverged runs marked;
* ``fig10.png``: DAF of midspan deflection and moment vs speed for each z0;
* ``fig11.png``: max and RMS vs speed for each z0;
* ``stability.png``: the first diverging speed per deflection ratio and z0;

and writes ``report.md``: each of the paper's findings, our numbers beside it and a verdict
computed from the data with the thresholds stated in the text (nothing is hard-coded).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from orchestrator.sweep import load_run_result, read_sweep_csv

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


# --- data -------------------------------------------------------------------------------------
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


# --- figures ----------------------------------------------------------------------------------
def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_time_histories(sweeps_dir: Path, name: str, path: Path) -> list[Any] | None:
    """Fig. 7/8: linear and nonlinear time histories overlaid; returns the two RunResults."""
    from orchestrator.results import plot_timeseries

    out = Path(sweeps_dir) / name
    try:
        results = [load_run_result(out, f"em_model-{em}") for em in ("linear", "nonlinear")]
    except (OSError, ValueError, KeyError) as exc:
        print(f"report: no time histories for {name}: {type(exc).__name__}: {exc}")
        return None
    plot_timeseries(results, path, labels=["linear", "nonlinear"])
    return results


def _panel_grid(plt, title: str):
    fig, axes = plt.subplots(2, 4, figsize=(16, 7.5), sharex=True)
    fig.suptitle(title)
    for ax, (_key, label, _mx, _rms) in zip(axes[0], RESPONSES):
        ax.set_title(label, fontsize=10)
    axes[0, 0].set_ylabel("maximum")
    axes[1, 0].set_ylabel("RMS")
    for ax in axes[1]:
        ax.set_xlabel("speed [km/h]")
    for ax in axes.ravel():
        ax.grid(True, alpha=0.3)
    return fig, axes


def _plot_curve(axes, rows: list[Row], label: str, color: str, style: str, marker: str) -> None:
    """One line per panel through the ok runs; diverged runs as red crosses."""
    rows = sorted(rows, key=lambda r: r[SPEED])
    for col, (_key, _label, mx, rms) in enumerate(RESPONSES):
        for row_i, metric in enumerate((mx, rms)):
            ax = axes[row_i, col]
            good = [(r[SPEED], r[metric]) for r in rows if r["status"] == "ok" and r.get(metric) is not None]
            bad = [(r[SPEED], r[metric]) for r in rows if r["status"] == "diverged" and r.get(metric) is not None]
            if good:
                ax.plot(*zip(*good), style, color=color, marker=marker, ms=4, lw=1.2, label=label)
            if bad:
                ax.plot(*zip(*bad), "x", color="red", ms=9, mew=2)


def _finish_legend(fig, axes) -> None:
    handles, labels = axes[0, 0].get_legend_handles_labels()
    from matplotlib.lines import Line2D

    handles.append(Line2D([], [], ls="", marker="x", color="red", ms=9, mew=2))
    labels.append("diverged (value up to the divergence)")
    fig.legend(handles, labels, loc="lower center", ncol=len(labels), fontsize=9)
    fig.tight_layout(rect=(0, 0.05, 1, 0.96))


def plot_fig9(rows: list[Row], path: Path) -> None:
    plt = _pyplot()
    fig, axes = _panel_grid(plt, "Fig. 9: responses vs speed, KIMM02 (stand-in), ratios 2000/3000, linear vs nonlinear")
    colors = {2000: "tab:orange", 3000: "tab:blue"}
    for ratio in sorted({r[RATIO] for r in rows}):
        for em, style, marker in (("linear", "--", "s"), ("nonlinear", "-", "o")):
            subset = select(rows, guideway__deflection_ratio=ratio, run__em_model=em)
            _plot_curve(axes, subset, f"ratio {ratio} {em}", colors.get(ratio, "k"), style, marker)
    _finish_legend(fig, axes)
    fig.savefig(path, dpi=100)
    plt.close(fig)


def _z0_colors(z0s: list[float]) -> dict[float, Any]:
    plt = _pyplot()
    cmap = plt.get_cmap("viridis")
    return {z: cmap(i / max(1, len(z0s) - 1) * 0.9) for i, z in enumerate(z0s)}


def plot_fig10(rows: list[Row], path: Path) -> None:
    plt = _pyplot()
    z0s = sorted({r[Z0] for r in rows})
    colors = _z0_colors(z0s)
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.8), sharey=True)
    for ax, metric, title in zip(axes, ("daf_deflection", "daf_moment"), ("DAF of midspan deflection", "DAF of midspan moment")):
        for z0 in z0s:
            subset = sorted(ok(select(rows, vehicle__z0_mm=z0)), key=lambda r: r[SPEED])
            points = [(r[SPEED], r[metric]) for r in subset if r.get(metric) is not None]
            if points:
                ax.plot(*zip(*points), "-o", ms=4, color=colors[z0], label=f"z0 = {z0:g} mm")
        ax.set_title(title)
        ax.set_xlabel("speed [km/h]")
        ax.grid(True, alpha=0.3)
    axes[0].set_ylabel("DAF = max dynamic / max quasi-static")
    axes[0].legend(fontsize=9)
    fig.suptitle("Fig. 10: DAF vs speed, nonlinear, ratio 2000, KIMM02 (stand-in); diverged runs omitted")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def plot_fig11(rows: list[Row], path: Path) -> None:
    plt = _pyplot()
    fig, axes = _panel_grid(plt, "Fig. 11: responses vs speed for each nominal gap z0 (i0 ~ z0), nonlinear, ratio 2000")
    z0s = sorted({r[Z0] for r in rows})
    colors = _z0_colors(z0s)
    for z0 in z0s:
        _plot_curve(axes, select(rows, vehicle__z0_mm=z0), f"z0 = {z0:g} mm", colors[z0], "-", "o")
    _finish_legend(fig, axes)
    fig.savefig(path, dpi=100)
    plt.close(fig)


def plot_stability(cases: list[Row], settings: dict[str, Any], path: Path, title: str = "Stability map (nonlinear)") -> None:
    """First diverging speed vs z0 per ratio; the bar spans the bracket (last stable, first diverged)."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(8, 5))
    ratios = sorted({c[RATIO] for c in cases})
    for i, ratio in enumerate(ratios):
        color = ["tab:orange", "tab:blue", "tab:green", "tab:purple"][i % 4]
        subset = sorted((c for c in cases if c[RATIO] == ratio), key=lambda c: c[Z0])
        shift = (i - (len(ratios) - 1) / 2) * 0.25
        for c in subset:
            x = c[Z0] + shift
            if c["result"] == "diverges":
                lo, hi = c["last_stable"], c["first_diverged"]
                ax.errorbar(x, hi, yerr=[[hi - lo], [0]], fmt="o", color=color, capsize=4)
            elif c["result"] == "stable":
                ax.annotate(
                    "", (x, settings["high"] + 40), (x, settings["high"]), arrowprops={"arrowstyle": "->", "color": color}
                )
                ax.plot(x, settings["high"], "^", color=color)
            elif c["result"] == "diverges at low":
                ax.plot(x, settings["low"], "v", color=color)
        ax.plot([], [], "o", color=color, label=f"ratio {ratio}")
    ax.axhline(settings["high"], color="gray", lw=0.8, ls=":")
    ax.set_xlabel("nominal air gap z0 [mm] (i0 ~ z0)")
    ax.set_ylabel("first diverging speed [km/h]")
    ax.set_ylim(0, settings["high"] + 80)
    ax.set_title(
        f"{title}\n▲ stable up to {settings['high']:g} km/h, ● with bar = bisection bracket, "
        f"▼ diverges already at {settings['low']:g} km/h",
        fontsize=10,
    )
    ax.grid(True, alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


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


def _paired(rows: list[Row], metric: str, key: str, a: Any, b: Any, **where: Any) -> list[tuple[float, float, float]]:
    """(speed, value at key=a, value at key=b) where both runs are ok."""
    first = by_speed(ok(select(rows, **{key.replace(".", "__"): a}, **where)))
    second = by_speed(ok(select(rows, **{key.replace(".", "__"): b}, **where)))
    return [(v, first[v][metric], second[v][metric]) for v in sorted(set(first) & set(second))]


def first_diverging_speed(rows: list[Row]) -> float | None:
    speeds = [r[SPEED] for r in rows if r["status"] == "diverged"]
    return min(speeds) if speeds else None


def findings_fig9(rows: list[Row] | None) -> list[Finding]:
    if not rows:
        return [Finding("Fig. 9", "speed sweep 50..700 km/h", "-", "no data")]
    out = []
    diffs = []
    for ratio in sorted({r[RATIO] for r in rows}):
        for _k, _label, mx, _rms in RESPONSES:
            diffs += [
                (rel_diff(n, lin), ratio, mx, v)
                for v, lin, n in _paired(rows, mx, EM, "linear", "nonlinear", guideway__deflection_ratio=ratio)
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
            smaller += [b < a for _v, a, b in _paired(rows, mx, RATIO, 2000, 3000, run__em_model=em)]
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


def _series(rows: list[Row], metric: str, **where: Any) -> tuple[list[float], list[float]]:
    subset = sorted((r for r in ok(select(rows, **where)) if r.get(metric) is not None), key=lambda r: r[SPEED])
    return [r[SPEED] for r in subset], [r[metric] for r in subset]


def findings_fig10(rows: list[Row] | None) -> list[Finding]:
    if not rows:
        return [Finding("Fig. 10", "DAF vs speed for each z0", "-", "no data")]
    z0s = sorted({r[Z0] for r in rows})
    rho = {z: rank_correlation(*_series(rows, "daf_deflection", vehicle__z0_mm=z)) for z in z0s}
    grows = all(r > TREND_RANK for r in rho.values() if math.isfinite(r))
    speeds, dafs = _series(rows, "daf_deflection", vehicle__z0_mm=z0s[0])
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
    margin = {z: _smallest_total_gap(ok(select(rows, vehicle__z0_mm=z))) for z in z0s}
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


def _smallest_total_gap(rows: list[Row]) -> float:
    """Smallest total gap z0 + dz [mm] over ``rows`` (nan if none)."""
    values = [r["z0_mm"] + r["airgap_dev_min_mm"] for r in rows if r.get("airgap_dev_min_mm") is not None]
    return min(values) if values else float("nan")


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


def load_stability(sweeps_dir: Path, name: str = "stability") -> dict[str, Any] | None:
    path = Path(sweeps_dir) / name / "stability.json"
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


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
    base = _study_base(study)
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
    base = _study_base(study)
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


def _study_base(study: dict[str, Any]):
    """The base Scenario of a stability study (None when its file is gone)."""
    try:
        from orchestrator.sweep import load_sweep

        return load_sweep(study["source"]).base
    except Exception:  # noqa: BLE001 - only labels depend on it
        return None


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


def cmd_report(args: Any) -> int:
    path = write_report(Path(args.sweeps), Path(args.out))
    print(f"report: {path} (figures beside it)")
    return 0


def add_report_parsers(sub: Any) -> None:
    """Register ``maglev report``."""
    report = sub.add_parser("report", help="figures (PNG) and findings (Markdown) of the paper's studies from sweep results")
    report.add_argument("--sweeps", default=str(Path("results") / "sweeps"), help="folder of the sweeps (default results/sweeps)")
    report.add_argument("--out", default=str(Path("results") / "report"), help="output folder (default results/report)")
    report.set_defaults(func=cmd_report)
