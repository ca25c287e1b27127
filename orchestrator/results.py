"""Time series of a run, its summary metrics, and the files a run writes.

Both engines (monolithic and co-simulation) fill a :class:`Recorder` with one
:class:`~orchestrator.coupled.Sample` per output step and return a :class:`RunResult`.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from fmus.guideway import maglev_guideway_model as gw
from orchestrator.coupled import Sample
from orchestrator.scenario import Scenario

# channel name -> width (1 = scalar per sample)
CHANNELS: dict[str, int] = {
    "airgap": 16,
    "force": 16,
    "sensor_gap": 8,
    "sensor_acc": 8,
    "carbody_acc": 1,
    "carbody_pitch_acc": 1,
    "bogie_acc": 4,
    "current": 8,
    "voltage": 8,
    "deflection_mid": 1,
    "moment_mid": 1,
}

EXIT_OK = 0
EXIT_ERROR = 1
EXIT_BAD_INPUT = 2
EXIT_DIVERGED = 3


class Recorder:
    """Preallocated storage for up to ``capacity`` samples."""

    def __init__(self, capacity: int) -> None:
        self.time = np.full(capacity, np.nan)
        self.data = {k: np.full((capacity, w) if w > 1 else capacity, np.nan) for k, w in CHANNELS.items()}
        self.n = 0

    def add(self, t: float, sample: Sample) -> None:
        i = self.n
        self.time[i] = t
        for key in CHANNELS:
            self.data[key][i] = getattr(sample, key)
        self.n += 1

    def channels(self) -> dict[str, np.ndarray]:
        return {k: v[: self.n] for k, v in self.data.items()}


@dataclass
class Divergence:
    """Where and why a run stopped early."""

    time_s: float
    position_m: float  # track position of the car centre [m]
    distance_m: float  # distance travelled [m]
    reason: str  # "contact" or "non-finite"
    magnet: int | None = None  # 1-based magnet number for a contact
    bogie: int | None = None


@dataclass
class RunResult:
    scenario: Scenario
    engine: str
    time: np.ndarray
    channels: dict[str, np.ndarray]
    wall_time_s: float = 0.0
    divergence: Divergence | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def status(self) -> str:
        return "ok" if self.divergence is None else "diverged"

    @property
    def distance(self) -> np.ndarray:
        """Distance travelled by the vehicle [m]."""
        return self.time * self.scenario.speed_m_s


def surely_fine(state: np.ndarray, airgap: np.ndarray, voltage: np.ndarray, nominal_gap_m: float) -> bool:
    """The quick test of every step: everything finite (a sum is finite only if every term
    is) and no gap deviation at or below ``-z0``. False does not mean diverged (a sum of
    finite values may overflow): :func:`find_divergence` then looks closely."""
    return bool(np.isfinite(state.sum() + airgap.sum() + voltage.sum()) and airgap.min() > -nominal_gap_m)


def find_divergence(
    t: float, sample: Sample, state: np.ndarray, scenario: Scenario, x_car: float, nominal_gap_m: float | None = None
) -> Divergence | None:
    """Contact (a total gap <= 0) or a non-finite state or response (``nominal_gap_m``:
    the scenario's z0, if the caller has it at hand)."""
    z0 = scenario.vehicle_params().nominal_gap_m if nominal_gap_m is None else nominal_gap_m
    if surely_fine(state, sample.airgap, sample.voltage, z0):
        return None
    distance = t * scenario.speed_m_s
    if not (np.all(np.isfinite(state)) and np.all(np.isfinite(sample.airgap)) and np.all(np.isfinite(sample.voltage))):
        return Divergence(t, x_car, distance, "non-finite")
    total = z0 + sample.airgap
    if np.any(total <= 0.0):
        k = int(np.argmin(total))
        return Divergence(t, x_car, distance, "contact", magnet=k + 1, bogie=k // 4 + 1)
    return None


# --- summary -------------------------------------------------------------------------------
def _finite_max(a: np.ndarray) -> float | None:
    a = np.asarray(a, dtype=float)
    a = a[np.isfinite(a)]
    return float(a.max()) if a.size else None


def _finite_min(a: np.ndarray) -> float | None:
    a = np.asarray(a, dtype=float)
    a = a[np.isfinite(a)]
    return float(a.min()) if a.size else None


def _rms(a: np.ndarray) -> float | None:
    a = np.asarray(a, dtype=float)
    a = a[np.isfinite(a)]
    return float(np.sqrt(np.mean(a * a))) if a.size else None


def _scaled(v: float | None, factor: float) -> float | None:
    return None if v is None else v * factor


def summarize(result: RunResult) -> dict[str, Any]:
    """Summary metrics of a run (the keys of ``summary.json``).

    Air gap values are gap *deviations* dz over all 16 magnets (mm); current and voltage
    are deviations from i0 and R*i0 over all 8 circuits; accelerations are absolute values.
    DAF = max dynamic / max quasi-static midspan response of the monitored span; it is
    ``null`` when the run did not take the whole vehicle across that span.
    """
    sc = result.scenario
    ch = result.channels
    gp = sc.guideway_params()
    vp = sc.vehicle_params()
    out: dict[str, Any] = {
        "scenario": sc.name,
        "status": result.status,
        "engine": result.engine,
        "em_model": sc.em_model,
        "speed_kmh": sc.values["run"]["speed_kmh"],
        "z0_mm": vp.nominal_gap_m * 1e3,
        "i0_a": vp.nominal_current_a,
        "profile": sc.profile_name,
        "deflection_ratio": sc.values["guideway"]["deflection_ratio"] if sc.values["guideway"]["mass_t_per_m"] is None else None,
        "airgap_dev_min_mm": _scaled(_finite_min(ch["airgap"]), 1e3),
        "airgap_dev_max_mm": _scaled(_finite_max(ch["airgap"]), 1e3),
        "airgap_dev_rms_mm": _scaled(_rms(ch["airgap"]), 1e3),
        "carbody_acc_max_m_s2": _finite_max(np.abs(ch["carbody_acc"])),
        "carbody_acc_rms_m_s2": _rms(ch["carbody_acc"]),
        "bogie_acc_max_m_s2": _finite_max(np.abs(ch["bogie_acc"])),
        "bogie_acc_rms_m_s2": _rms(ch["bogie_acc"]),
        "current_dev_max_a": _finite_max(np.abs(ch["current"])),
        "current_dev_rms_a": _rms(ch["current"]),
        "voltage_dev_max_v": _finite_max(np.abs(ch["voltage"])),
        "voltage_dev_rms_v": _rms(ch["voltage"]),
        "deflection_max_mm": _scaled(_finite_max(ch["deflection_mid"]), 1e3),
        "moment_max_knm": _scaled(_finite_max(ch["moment_mid"]), 1e-3),
        "monitor_span": gp.monitor_span + 1,
        "daf_deflection": None,
        "daf_moment": None,
        "sim_time_s": float(result.time[-1]) if len(result.time) else 0.0,
        "wall_time_s": result.wall_time_s,
    }
    out.update(_comfort(result))
    crossed = _crossed_monitored_span(result)
    if crossed and not gp.rigid and out["deflection_max_mm"] is not None:
        static_defl, static_moment = gw.static_midspan_response(vp.matrices.magnet_x_m, vp.static_magnet_force_n, gp)
        out["daf_deflection"] = float(np.nanmax(ch["deflection_mid"]) / static_defl)
        out["daf_moment"] = float(np.nanmax(ch["moment_mid"]) / static_moment)
        out["static_deflection_mm"] = static_defl * 1e3
        out["static_moment_knm"] = static_moment * 1e-3
    if result.divergence is not None:
        d = result.divergence
        out.update(
            diverged_at_s=d.time_s,
            diverged_at_m=d.distance_m,
            diverged_at_x_m=d.position_m,
            diverged_reason=d.reason,
            diverged_magnet=d.magnet,
            diverged_bogie=d.bogie,
        )
    out.update(result.extra)
    return {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in out.items()}


def _comfort(result: RunResult) -> dict[str, float | None]:
    """Sperling Wz and ISO 2631-1 Wk-weighted RMS [m/s^2] of the car body vertical acceleration."""
    from orchestrator.comfort import ride_comfort

    if len(result.time) < 4:
        return {"sperling_wz": None, "iso2631_wrms_m_s2": None}
    return ride_comfort(result.channels["carbody_acc"], 1.0 / float(np.median(np.diff(result.time))))


def _crossed_monitored_span(result: RunResult) -> bool:
    sc = result.scenario
    gp = sc.guideway_params()
    if not len(result.time):
        return False
    rear = sc.start_x_m + sc.speed_m_s * float(result.time[-1]) + float(sc.vehicle_params().matrices.magnet_x_m.min())
    return rear >= (gp.monitor_span + 1) * gp.span_length_m


# --- files -----------------------------------------------------------------------------------
def timeseries_columns() -> list[tuple[str, str, float]]:
    """(column name, channel, factor to the column's unit) of ``timeseries.csv``."""
    units = {
        "airgap": ("airgap_dev_mm", 1e3),
        "force": ("force_kn", 1e-3),
        "sensor_gap": ("sensor_gap_dev_mm", 1e3),
        "sensor_acc": ("sensor_acc_m_s2", 1.0),
        "carbody_acc": ("carbody_acc_m_s2", 1.0),
        "carbody_pitch_acc": ("carbody_pitch_acc_rad_s2", 1.0),
        "bogie_acc": ("bogie_acc_m_s2", 1.0),
        "current": ("current_dev_a", 1.0),
        "voltage": ("voltage_dev_v", 1.0),
        "deflection_mid": ("deflection_mid_mm", 1e3),
        "moment_mid": ("moment_mid_knm", 1e-3),
    }
    cols = []
    for key, width in CHANNELS.items():
        name, factor = units[key]
        if width == 1:
            cols.append((name, key, factor))
        else:
            cols.extend((f"{name}[{i + 1}]", key, factor) for i in range(width))
    return cols


def write_timeseries_csv(result: RunResult, path: Path) -> None:
    cols = timeseries_columns()
    table = [result.time, result.distance]
    counters: dict[str, int] = {}
    for _name, key, factor in cols:
        data = result.channels[key]
        if data.ndim == 1:
            table.append(data * factor)
        else:
            i = counters.get(key, 0)
            table.append(data[:, i] * factor)
            counters[key] = i + 1
    header = ",".join(["time_s", "distance_m"] + [c[0] for c in cols])
    np.savetxt(path, np.column_stack(table), delimiter=",", header=header, comments="", fmt="%.8g")


def write_summary(summary: dict[str, Any], path: Path) -> None:
    path.write_text(json.dumps(summary, indent=2) + "\n")


def plot_timeseries(results: list[RunResult], path: Path, labels: list[str] | None = None) -> None:
    """Fig. 7 style panels vs distance: front magnet gap, car body acc., midspan
    deflection, front circuit current, front bogie acc., front circuit voltage."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels = labels or [f"{r.engine} {r.scenario.em_model}" for r in results]
    panels = [
        ("airgap", 15, 1e3, "air gap dev. magnet 16 [mm]"),
        ("carbody_acc", None, 1.0, "car body acc. [m/s²]"),
        ("deflection_mid", None, 1e3, "midspan deflection [mm]"),
        ("current", 7, 1.0, "current dev. circuit 8 [A]"),
        ("bogie_acc", 3, 1.0, "bogie 4 acc. [m/s²]"),
        ("voltage", 7, 1.0, "voltage dev. circuit 8 [V]"),
    ]
    fig, axes = plt.subplots(3, 2, figsize=(12, 9), sharex=True)
    for ax, (key, col, factor, ylabel) in zip(axes.T.ravel(), panels):
        for r, label in zip(results, labels):
            data = r.channels[key] if col is None else r.channels[key][:, col]
            ax.plot(r.distance, data * factor, lw=0.8, label=label)
        ax.set_ylabel(ylabel)
        ax.grid(True, alpha=0.3)
    for ax in axes[-1]:
        ax.set_xlabel("distance travelled [m]")
    sc = results[0].scenario
    title = f"{sc.name}: {sc.values['run']['speed_kmh']:g} km/h, profile {sc.profile_name}"
    if any(r.divergence for r in results):
        title += (
            "  (diverged: "
            + ", ".join(f"{lab} at {r.divergence.distance_m:.1f} m" for r, lab in zip(results, labels) if r.divergence)
            + ")"
        )
    fig.suptitle(title)
    axes[0, 0].legend(loc="best", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_run_outputs(result: RunResult, out_dir: Path) -> dict[str, Any]:
    """Write summary.json, timeseries.csv and timeseries.png into ``out_dir``."""
    out_dir.mkdir(parents=True, exist_ok=True)
    summary = summarize(result)
    write_summary(summary, out_dir / "summary.json")
    write_timeseries_csv(result, out_dir / "timeseries.csv")
    plot_timeseries([result], out_dir / "timeseries.png")
    return summary
