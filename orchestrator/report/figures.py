"""The report's figures of the paper's grids (PNG, matplotlib's Agg backend): Figs. 7-11."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from orchestrator.report.data import RATIO, RESPONSES, SPEED, Z0, Row, ok, select
from orchestrator.sweep import load_run_result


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
