"""Figures of the bisection studies: the start-up study, Fig. 9 by roughness scale, and a
generic plot of the critical value of any ``maglev stability`` study."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from orchestrator.report.data import (
    EM,
    FADE,
    SPEED,
    STARTUP_WINDOW_M,
    Z0,
    BisectionStudy,
    Critical,
    Row,
    select,
    start_geometry,
)
from orchestrator.report.figures import _pyplot
from orchestrator.report.startup import PAPER_PEAK_AT_M, PAPER_SPEED_KMH, PAPER_VOLTAGE_RATIO, speed_window, startup_points
from orchestrator.sweep import load_run_result

COLORS = ["tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple", "tab:brown", "tab:pink", "tab:gray"]
KEY_LABELS = {
    SPEED: "speed [km/h]",
    Z0: "nominal air gap z0 [mm] (i0 ~ z0)",
    FADE: "fade-in length of the irregularity [m]",
    "irregularity.scale": "roughness scale (x KIMM02; KIMM03 = 1.5)",
    "guideway.deflection_ratio": "deflection ratio",
}


def label_of(key: str) -> str:
    return KEY_LABELS.get(key, key)


def _draw_case(ax, x: float, case: Critical, settings: dict[str, Any], color: str) -> None:
    """A diverging case as its bracket (bar from last stable to first diverged, dot at the
    latter); a stable one as an arrow up from the scan's end; one diverging at the scan's
    start as a triangle down."""
    high, low = float(settings["high"]), float(settings["low"])
    if case.result == "diverges" and case.first_diverged is not None:
        lo = case.last_stable if case.last_stable is not None else case.first_diverged
        ax.errorbar(x, case.first_diverged, yerr=[[case.first_diverged - lo], [0]], fmt="o", color=color, capsize=3, ms=5)
    elif case.result == "stable":
        ax.annotate("", (x, high * 1.06), (x, high), arrowprops={"arrowstyle": "->", "color": color})
        ax.plot(x, high, "^", color=color, ms=6)
    elif case.result == "diverges at low":
        ax.plot(x, low, "v", color=color, ms=6)


def _x_key(study: BisectionStudy) -> str | None:
    """The grid key on the x axis: speed, z0 or fade-in if they vary, else the first numeric one."""
    varying = study.varying_keys()
    for key in (SPEED, Z0, FADE):
        if key in varying:
            return key
    numeric = [k for k in varying if all(isinstance(v, (int, float)) for v in study.values_of(k))]
    return numeric[0] if numeric else None


def _series_keys(study: BisectionStudy, x_key: str | None) -> list[str]:
    """Varying keys other than x that are not fixed by x (a zip partner such as i0 is)."""
    out = []
    for key in study.varying_keys():
        if key == x_key:
            continue
        if x_key is not None:
            pairs = {(c.parameters.get(x_key), c.parameters.get(key)) for c in study.cases}
            if len(pairs) == len(study.values_of(x_key)):
                continue  # one value of key per x: varied together with x
        out.append(key)
    return out


def plot_bisection(study: BisectionStudy, path: Path) -> None:
    """The critical value of ``study.key`` per case: x = a grid key, one series per combination
    of the other grid keys."""
    plt = _pyplot()
    x_key = _x_key(study)
    series_keys = _series_keys(study, x_key)
    groups: dict[tuple, list[Critical]] = {}
    for case in study.cases:
        groups.setdefault(tuple(case.parameters.get(k) for k in series_keys), []).append(case)
    fig, ax = plt.subplots(figsize=(8.5, 5))
    xs = study.values_of(x_key) if x_key else []
    step = (min(np.diff(xs)) if len(xs) > 1 else 1.0) * 0.06
    for i, (values, cases) in enumerate(sorted(groups.items(), key=lambda g: str(g[0]))):
        color = COLORS[i % len(COLORS)]
        shift = (i - (len(groups) - 1) / 2) * step
        for j, case in enumerate(cases):
            x = float(case.parameters[x_key]) if x_key else float(j)
            _draw_case(ax, x + shift, case, study.settings, color)
        label = ", ".join(f"{k.split('.')[-1]} {v}" for k, v in zip(series_keys, values)) or "all cases"
        ax.plot([], [], "o", color=color, label=label)
    high = float(study.settings["high"])
    ax.axhline(high, color="gray", lw=0.8, ls=":")
    ax.set_ylim(0, high * 1.12)
    ax.set_xlabel(label_of(x_key) if x_key else "case")
    ax.set_ylabel(f"critical {label_of(study.key)}")
    ax.set_title(
        f"{study.name}: smallest {study.key} at which the run diverges\n"
        f"● with bar = bisection bracket, ▲ stable up to {high:g}, ▼ diverges already at {float(study.settings['low']):g}",
        fontsize=10,
    )
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


# --- the start-up study ------------------------------------------------------------------------
def _history(sweep_dir: Path, rows: list[Row], **where: Any) -> dict[str, Any]:
    """The kept time series of the runs matching ``where``, by magnet model."""
    out = {}
    for row in select(rows, **where):
        try:
            out[row[EM]] = load_run_result(sweep_dir, row["run_id"])
        except (OSError, ValueError, KeyError):
            continue
    return out


def plot_startup(rows: list[Row], sweep_dir: Path, scale_study: BisectionStudy | None, path: Path) -> None:
    """Four panels: voltage and smallest gap over the first metres (KIMM02, no fade-in and the
    longest fade-in, both models); nonlinear / linear peak voltage and its location vs the
    fade-in length; the critical roughness scale vs the fade-in length."""
    plt = _pyplot()
    fig, axes = plt.subplots(2, 2, figsize=(13, 8.5))
    start = start_geometry(sweep_dir, rows[0]["run_id"]) if rows else None
    front = start.front_m if start else None
    fades = sorted({float(r[FADE]) for r in rows})
    shown = [f for f in (fades[0], fades[-1]) if f is not None] if fades else []
    styles = {"linear": "--", "nonlinear": "-"}
    for i, fade in enumerate(dict.fromkeys(shown)):
        for em, result in _history(sweep_dir, rows, irregularity__profile="KIMM02", irregularity__fade_in_m=fade).items():
            keep = result.distance <= STARTUP_WINDOW_M + 10.0
            volts = np.nanmax(np.abs(result.channels["voltage"]), axis=1)
            gaps = np.nanmin(result.channels["airgap"], axis=1) * 1e3
            label = f"fade-in {fade:g} m, {em}"
            axes[0, 0].plot(result.distance[keep], volts[keep], styles[em], color=COLORS[i], lw=1, label=label)
            axes[1, 0].plot(result.distance[keep], gaps[keep], styles[em], color=COLORS[i], lw=1, label=label)
    axes[0, 0].set_yscale("log")
    axes[0, 0].set_ylabel("largest |voltage dev.| of the 8 circuits [V]")
    axes[1, 0].set_ylabel("smallest gap dev. of the 16 magnets [mm]")
    for ax in axes[:, 0]:
        ax.axvline(PAPER_PEAK_AT_M, color="gray", lw=0.8, ls=":")
        ax.set_xlabel("distance travelled [m]" + (f" (front magnet at the first support after {front:g} m)" if front else ""))
        ax.legend(fontsize=8)
        ax.grid(True, alpha=0.3)
    axes[0, 0].set_title("KIMM02, 300 km/h, ratio 3000: the first metres", fontsize=10)

    ax = axes[0, 1]
    for i, profile in enumerate(sorted({r["irregularity.profile"] for r in rows})):
        points = [p for p in startup_points(rows) if p.profile == profile]
        ax.plot([p.fade_in_m for p in points], [p.voltage_ratio for p in points], "-o", color=COLORS[i], label=profile)
        for p in points:
            at = p.nonlinear.get("voltage_peak_at_m")
            if at is not None and math.isfinite(p.voltage_ratio):
                ax.annotate(f"{at:.0f} m", (p.fade_in_m, p.voltage_ratio), fontsize=7, xytext=(3, 3), textcoords="offset points")
    ax.axhline(PAPER_VOLTAGE_RATIO, color="k", lw=0.8, ls="--", label=f"paper: {PAPER_VOLTAGE_RATIO:g} x at 10 m")
    ax.axhline(1.0, color="gray", lw=0.6)
    ax.set_xlabel(label_of(FADE))
    ax.set_ylabel("nonlinear / linear peak voltage")
    ax.set_title("peak voltage ratio over the whole run (labels: where the nonlinear peak is)", fontsize=10)
    ax.legend(fontsize=8)
    ax.grid(True, alpha=0.3)

    ax = axes[1, 1]
    if scale_study is not None:
        for i, em in enumerate(("linear", "nonlinear")):
            cases = sorted((c for c in scale_study.cases if c.parameters.get(EM) == em), key=lambda c: c.parameters[FADE])
            for case in cases:
                _draw_case(ax, float(case.parameters[FADE]) + (i - 0.5) * 0.12, case, scale_study.settings, COLORS[i])
            values = [(c.parameters[FADE], c.first_diverged) for c in cases if c.first_diverged is not None]
            if values:
                ax.plot(*zip(*values), "-", color=COLORS[i], lw=0.8, label=em)
        for level, name in ((1.0, "KIMM02"), (1.5, "KIMM03")):
            ax.axhline(level, color="gray", lw=0.8, ls=":")
            ax.annotate(name, (0, level), fontsize=7, xytext=(2, 2), textcoords="offset points")
        ax.set_ylim(0, float(scale_study.settings["high"]) * 1.1)
        ax.legend(fontsize=8)
    ax.set_xlabel(label_of(FADE))
    ax.set_ylabel("critical roughness scale (x KIMM02)")
    ax.set_title("smallest roughness scale that diverges in the first 150 m", fontsize=10)
    ax.grid(True, alpha=0.3)
    fig.suptitle("Start-up study: the irregularity starts at the first support; the paper has no fade-in")
    fig.tight_layout(rect=(0, 0, 1, 0.96))
    fig.savefig(path, dpi=80)
    plt.close(fig)


def plot_speed_scale(study: BisectionStudy, path: Path) -> None:
    """Fig. 9 by roughness scale: the critical scale vs speed per magnet model and fade-in,
    with the band in which the paper's claim would hold shaded."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(9, 5.2))
    fades = study.values_of(FADE) or [None]
    i = 0
    for fade in fades:
        for em, style in (("linear", "--"), ("nonlinear", "-")):
            mine = [c for c in study.cases if c.parameters.get(EM) == em and (fade is None or c.parameters.get(FADE) == fade)]
            cases = sorted(mine, key=lambda c: c.parameters[SPEED])
            color = COLORS[i % len(COLORS)]
            i += 1
            for case in cases:
                _draw_case(ax, float(case.parameters[SPEED]), case, study.settings, color)
            values = [(c.parameters[SPEED], c.first_diverged) for c in cases if c.first_diverged is not None]
            label = f"{em}" + (f", fade-in {fade:g} m" if fade is not None else "")
            ax.plot(*(zip(*values) if values else ([], [])), style, color=color, lw=1, label=label)
        window = speed_window(study, fade) if fade is not None else None
        if window is not None and window.band is not None:
            ax.axhspan(window.band.low, window.band.high, color="tab:green", alpha=0.15)
    ax.axhline(1.0, color="k", lw=0.8, ls=":")
    ax.annotate("KIMM02", (float(min(study.values_of(SPEED) or [0])), 1.0), fontsize=8, xytext=(2, 2), textcoords="offset points")
    ax.axvline(PAPER_SPEED_KMH, color="gray", lw=0.8, ls="--")
    ax.set_ylim(0, float(study.settings["high"]) * 1.12)
    ax.set_xlabel(label_of(SPEED))
    ax.set_ylabel("critical roughness scale (x KIMM02)")
    ax.set_title(
        "Fig. 9 by roughness scale, ratio 2000, 750 m: smallest scale that diverges\n"
        "(paper: nonlinear diverges at KIMM02 above 300 km/h; shaded: scales at which ours would do so)",
        fontsize=10,
    )
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
