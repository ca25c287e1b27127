"""Time series of a run, its summary metrics, and the files a run writes.

Both engines (monolithic and co-simulation) fill a :class:`Recorder` with one
:class:`~orchestrator.coupled.Sample` per output step and return a :class:`RunResult`.
"""

from __future__ import annotations

import io
import json
import math
import os
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np

from fmus.guideway import maglev_guideway_model as gw
from fmus.vehicle.maglev_vehicle_model import VehicleParams
from orchestrator.coupled import Sample
from orchestrator.files import parquet_bytes, replace_files, write_atomic
from orchestrator.scenario import Scenario, ScenarioError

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


# --- memory: a run whose time series would not fit is refused before it allocates ------------
# bytes per output sample of a run and its files (the recorder, the channels, the CSV table and
# text, the plot): 1.7 KB measured (ru_maxrss of a monolithic run of 2 km against one of 8 km,
# written with RunResult.save), with a margin
MEMORY_PER_SAMPLE_B = 3000


def output_samples(scenario: Scenario, engine: str) -> int:
    """How many samples a run of ``scenario`` with ``engine`` records (one per macro step of
    the co-simulation, one per time step of the monolithic engines, and the first)."""
    if engine == "cosim":
        return scenario.steps_of(scenario.values["cosim"]["macro_step_s"]) + 1
    return scenario.n_steps + 2


def available_memory_bytes() -> int | None:
    """The memory this machine can give a run now (Linux: MemAvailable), or None if unknown."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (AttributeError, OSError, ValueError):
        return None


def bytes_text(n: float) -> str:
    """``27e15`` -> ``'24 PiB'``: a size as a user reads it."""
    for unit in ("B", "KiB", "MiB", "GiB", "TiB", "PiB"):
        if n < 1024 or unit == "PiB":
            return f"{n:.3g} {unit}"
        n /= 1024
    return f"{n:.3g} PiB"


def require_memory(scenario: Scenario, engine: str) -> None:
    """A ScenarioError, before anything is allocated, if the time series of the run would
    not fit in the memory available here (saying how much it needs and what to change)."""
    samples = output_samples(scenario, engine)
    needed = samples * MEMORY_PER_SAMPLE_B
    available = available_memory_bytes()
    if available is None or needed <= available:
        return
    run = scenario.values["run"]
    section, key = ("cosim", "macro_step_s") if engine == "cosim" else ("run", "time_step_s")
    raise ScenarioError(
        f"[run] run_length_m = {run['run_length_m']!r} at speed_kmh = {run['speed_kmh']!r} in steps of [{section}] {key} = "
        f"{scenario.values[section][key]!r} s: {samples:.3g} samples, which need about {bytes_text(needed)} of memory; "
        f"{bytes_text(available)} are available here; allowed: a run that fits: a shorter run_length_m, a larger {key} "
        "or a higher speed"
    )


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


@dataclass(repr=False)
class RunResult:
    """The time series of one run and what it came to.

    ``time`` [s] and ``channels`` (SI units, :data:`CHANNELS`) hold one sample per output
    step, up to where the run stopped. A run stops early when it diverged (``divergence``)
    or was interrupted with Ctrl-C (``interrupted``); ``status`` says which.
    """

    scenario: Scenario
    engine: str
    time: np.ndarray
    channels: dict[str, np.ndarray]
    wall_time_s: float = 0.0
    divergence: Divergence | None = None
    extra: dict[str, Any] = field(default_factory=dict)
    interrupted: bool = False  # stopped by Ctrl-C (orchestrator.interrupt)

    @property
    def status(self) -> str:
        """ "ok", "diverged" or "interrupted"."""
        if self.divergence is not None:
            return "diverged"
        return "interrupted" if self.interrupted else "ok"

    @property
    def distance(self) -> np.ndarray:
        """Distance travelled by the vehicle [m]."""
        return self.time * self.scenario.speed_m_s

    @cached_property
    def summary(self) -> dict[str, Any]:
        """The summary metrics (the keys of ``summary.json``, docs/results.md)."""
        return summarize(self)

    def to_dataframe(self):
        """The time series as a pandas DataFrame: index ``time_s``, the columns of
        ``timeseries.csv`` (docs/results.md)."""
        import pandas as pd

        names, table = timeseries_table(self)
        frame = pd.DataFrame(table[:, 1:], columns=names[1:], index=pd.Index(table[:, 0], name=names[0]))
        frame.attrs["units"] = timeseries_units()
        return frame

    def plot(self, other: list[RunResult] | None = None, labels: list[str] | None = None):
        """The Fig. 7 panels vs distance (a matplotlib Figure, shown in a notebook); ``other``:
        more runs drawn over this one, which stays visible underneath as the reference."""
        import matplotlib.pyplot as plt

        fig = plt.figure(figsize=FIGURE_SIZE)
        draw_timeseries(fig, [self, *(other or [])], labels)
        return fig

    def save(self, out_dir: Path | str, parquet: bool = False) -> dict[str, Any]:
        """Write what ``maglev run`` writes into ``out_dir`` (``timeseries.csv``,
        ``timeseries.png``, with ``parquet`` also ``timeseries.parquet``, ``scenario.json``,
        and ``summary.json`` last); returns the summary."""
        return write_run_outputs(self, Path(out_dir), parquet=parquet)

    def __repr__(self) -> str:
        return (
            f"RunResult({self.scenario.name!r}, engine={self.engine!r}, status={self.status!r}, "
            f"samples={len(self.time)}, sim_time_s={float(self.time[-1]) if len(self.time) else 0.0:g})"
        )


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


DAF_MIN_SAMPLES = 10  # samples with the vehicle on the monitored span for a DAF to mean anything


def valid_samples(result: RunResult) -> int:
    """How many leading samples describe a physical state: all of them, except for a run
    that diverged, the sample at the divergence and any after it (a magnet through the rail,
    a non-finite value or a step an FMU discarded)."""
    n = len(result.time)
    d = result.divergence
    if d is None:
        return n
    return int(np.searchsorted(result.time, d.time_s - 1e-12, side="left"))


def summarize(result: RunResult) -> dict[str, Any]:
    """Summary metrics of a run (the keys of ``summary.json``; docs/results.md).

    Air gap values are gap *deviations* dz over all 16 magnets (mm); current and voltage
    are deviations from i0 and R*i0 over all 8 circuits; accelerations are absolute values.
    The metrics cover the samples of a physical state (:func:`valid_samples`); for a run
    that stopped because a magnet touched the rail, ``airgap_dev_min_mm`` is ``-z0`` (the gap
    closed). DAF = max dynamic / max quasi-static midspan response of the monitored span;
    it is ``null`` where it is not defined: a rigid guideway, a run that did not take the
    whole vehicle across that span, fewer than :data:`DAF_MIN_SAMPLES` samples on it, or
    no downward deflection at all.
    """
    from orchestrator.controllers.choice import summary_keys as controller_keys

    sc = result.scenario
    n_valid = valid_samples(result)
    ch = {k: v[:n_valid] for k, v in result.channels.items()}
    gp = sc.guideway_params()
    vp = sc.vehicle_params()
    out: dict[str, Any] = {
        "scenario": sc.name,
        "status": result.status,
        "engine": result.engine,
        **controller_keys(sc),  # controller, controller_parameters, controller_sha256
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
    if result.divergence is not None and result.divergence.reason == "contact":
        out["airgap_dev_min_mm"] = -vp.nominal_gap_m * 1e3  # the gap closed; the sample past it is not physical
    out.update(_comfort(result.time[:n_valid], ch["carbody_acc"]))
    if _daf_defined(result, gp, vp, n_valid, out["deflection_max_mm"]):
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
    out.update({k: v for k, v in result.extra.items() if k != "fmu_guids"})
    out = {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in out.items()}
    out["computed_by"] = computed_by(result)
    return out


def computed_by(result: RunResult) -> dict[str, Any]:
    """The code that computed ``result``: package version, code digest, host and, for a
    co-simulation, the GUID of each FMU it ran (``{unit: guid}``)."""
    from orchestrator.code_version import code_identity

    guids = result.extra.get("fmu_guids")
    return {**code_identity(), **({"fmu_guids": guids} if guids else {})}


def _daf_defined(
    result: RunResult, gp: gw.GuidewayParams, vp: VehicleParams, n_valid: int, deflection_max_mm: float | None
) -> bool:
    """A DAF needs an elastic girder, the whole vehicle across the monitored span, enough
    samples while it was on the span, and some downward deflection to divide (``gp``, ``vp``:
    the run's guideway and vehicle parameters)."""
    sc = result.scenario
    if gp.rigid or deflection_max_mm is None or deflection_max_mm <= 0.0 or n_valid == 0:
        return False
    x_magnets = vp.matrices.magnet_x_m
    car = sc.start_x_m + sc.speed_m_s * result.time[:n_valid]
    span_start, span_end = gp.monitor_span * gp.span_length_m, (gp.monitor_span + 1) * gp.span_length_m
    rear = car[-1] + float(x_magnets.min())
    on_span = (car + float(x_magnets.max()) >= span_start) & (car + float(x_magnets.min()) <= span_end)
    return bool(rear >= span_end and int(on_span.sum()) >= DAF_MIN_SAMPLES)


def _comfort(time_s: np.ndarray, carbody_acc: np.ndarray) -> dict[str, float | None]:
    """Sperling Wz and ISO 2631-1 Wk-weighted RMS [m/s^2] of the car body vertical acceleration."""
    from orchestrator.comfort import ride_comfort

    if len(time_s) < 4:
        return {"sperling_wz": None, "iso2631_wrms_m_s2": None}
    return ride_comfort(carbody_acc, 1.0 / float(np.median(np.diff(time_s))))


# --- files -----------------------------------------------------------------------------------
# channel -> (column name in timeseries.csv, factor from SI to the column's unit, unit)
COLUMNS: dict[str, tuple[str, float, str]] = {
    "airgap": ("airgap_dev_mm", 1e3, "mm"),
    "force": ("magnet_force_kn", 1e-3, "kN"),
    "sensor_gap": ("sensor_gap_dev_mm", 1e3, "mm"),
    "sensor_acc": ("sensor_acc_m_s2", 1.0, "m/s^2"),
    "carbody_acc": ("carbody_acc_m_s2", 1.0, "m/s^2"),
    "carbody_pitch_acc": ("carbody_pitch_acc_rad_s2", 1.0, "rad/s^2"),
    "bogie_acc": ("bogie_acc_m_s2", 1.0, "m/s^2"),
    "current": ("current_dev_a", 1.0, "A"),
    "voltage": ("voltage_dev_v", 1.0, "V"),
    "deflection_mid": ("deflection_mid_mm", 1e3, "mm"),
    "moment_mid": ("moment_mid_knm", 1e-3, "kN m"),
}


def timeseries_columns() -> list[tuple[str, str, float]]:
    """(column name, channel, factor to the column's unit) of ``timeseries.csv`` after
    ``time_s`` and ``distance_m``; a channel of width n gives columns ``name[1]..name[n]``."""
    cols = []
    for key, width in CHANNELS.items():
        name, factor, _unit = COLUMNS[key]
        if width == 1:
            cols.append((name, key, factor))
        else:
            cols.extend((f"{name}[{i + 1}]", key, factor) for i in range(width))
    return cols


def timeseries_units() -> dict[str, str]:
    """Column name -> unit of every column of ``timeseries.csv``."""
    units = {"time_s": "s", "distance_m": "m"}
    units.update({name: COLUMNS[key][2] for name, key, _ in timeseries_columns()})
    return units


def timeseries_table(result: RunResult) -> tuple[list[str], np.ndarray]:
    """``(column names, table)`` of ``timeseries.csv``: one row per sample."""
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
    return ["time_s", "distance_m"] + [c[0] for c in cols], np.column_stack(table)


def timeseries_csv_bytes(result: RunResult) -> bytes:
    """``timeseries.csv``: a header line of :func:`timeseries_table`'s names, one row per sample."""
    names, table = timeseries_table(result)
    text = io.StringIO()
    np.savetxt(text, table, delimiter=",", header=",".join(names), comments="", fmt="%.8g")
    return text.getvalue().encode()


def timeseries_parquet_bytes(result: RunResult) -> bytes:
    """``timeseries.parquet``: the columns of the CSV (full precision), with the units and
    the summary in the file's metadata (key ``maglev``)."""
    frame = result.to_dataframe().reset_index()
    return parquet_bytes(frame, {"units": timeseries_units(), "summary": result.summary})


def summary_bytes(summary: dict[str, Any]) -> bytes:
    return (json.dumps(summary, indent=2) + "\n").encode()


def scenario_bytes(scenario: Scenario) -> bytes:
    """``scenario.json``: what ran, as a sweep's run folder has it (name, base folder, every
    value, defaults included); ``Scenario.from_dict(values, name, base_dir)`` makes it again."""
    record = {"name": scenario.name, "base_dir": str(scenario.base_dir), "values": scenario.to_dict()}
    return (json.dumps(record, indent=2, default=str) + "\n").encode()


FIGURE_SIZE = (12, 9)


def draw_timeseries(fig: Any, results: list[RunResult], labels: list[str] | None = None) -> None:
    """Fig. 7 style panels vs distance on ``fig``: front magnet gap, car body acc., midspan
    deflection, front circuit current, front bogie acc., front circuit voltage. The first
    run is drawn wide and light underneath, the others thin on top, so that where they agree
    the first one still shows."""
    labels = labels or [f"{r.engine} {r.scenario.em_model}" for r in results]
    panels = [
        ("airgap", 15, 1e3, "air gap dev. magnet 16 [mm]"),
        ("carbody_acc", None, 1.0, "car body acc. [m/s²]"),
        ("deflection_mid", None, 1e3, "midspan deflection [mm]"),
        ("current", 7, 1.0, "current dev. circuit 8 [A]"),
        ("bogie_acc", 3, 1.0, "bogie 4 acc. [m/s²]"),
        ("voltage", 7, 1.0, "voltage dev. circuit 8 [V]"),
    ]
    axes = fig.subplots(3, 2, sharex=True)
    for ax, (key, col, factor, ylabel) in zip(axes.T.ravel(), panels):
        for i, (r, label) in enumerate(zip(results, labels)):
            data = r.channels[key] if col is None else r.channels[key][:, col]
            style = {"lw": 0.8, "zorder": 2 + i} if i or len(results) == 1 else {"lw": 2.6, "alpha": 0.45, "zorder": 1}
            ax.plot(r.distance, data * factor, label=label, **style)
        ax.set_ylabel(ylabel)
        ax.grid(True, alpha=0.3)
    for ax in axes[-1]:
        ax.set_xlabel("distance travelled [m]")
    sc = results[0].scenario
    from orchestrator.controllers.choice import title_with_parameters

    controllers = ", ".join(dict.fromkeys(title_with_parameters(r.scenario) for r in results))
    title = f"{sc.name}: {sc.values['run']['speed_kmh']:g} km/h, profile {sc.profile_name}, controller {controllers}"
    stopped = [
        f"{lab} diverged at {r.divergence.distance_m:.1f} m" if r.divergence else f"{lab} interrupted at {r.distance[-1]:.1f} m"
        for r, lab in zip(results, labels)
        if r.divergence or r.interrupted
    ]
    if stopped:
        title += "  (" + ", ".join(stopped) + ")"
    fig.suptitle(title)
    axes[0, 0].legend(loc="best", fontsize=8)
    fig.tight_layout()


def timeseries_figure(results: list[RunResult], labels: list[str] | None = None) -> Any:
    """A Figure of :func:`draw_timeseries` outside pyplot (no GUI backend, nothing shown)."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=FIGURE_SIZE)
    draw_timeseries(fig, results, labels)
    return fig


def figure_png_bytes(fig: Any, dpi: int = 110) -> bytes:
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=dpi)
    return buffer.getvalue()


def write_figure(fig: Any, path: Path, dpi: int = 110) -> None:
    """Save a matplotlib figure as PNG via a temporary file and a rename."""
    write_atomic(path, figure_png_bytes(fig, dpi))


def plot_timeseries(results: list[RunResult], path: Path, labels: list[str] | None = None) -> None:
    """Write the panels of :func:`draw_timeseries` to the PNG file ``path``."""
    write_figure(timeseries_figure(results, labels), path)


# what `maglev run` writes into its folder; summary.json last: it marks the set as complete
RUN_FILES = ("timeseries.csv", "timeseries.parquet", "timeseries.png", "scenario.json", "summary.json")


def write_run_outputs(result: RunResult, out_dir: Path, parquet: bool = False) -> dict[str, Any]:
    """Write timeseries.csv, (timeseries.parquet,) timeseries.png, scenario.json and, last,
    summary.json into ``out_dir`` as one set (:func:`~orchestrator.files.replace_files`): whatever stops
    it, the folder holds this run complete, or the run it held before untouched; a file of
    an earlier run that this one does not write (its ``timeseries.parquet``) is removed."""
    summary = result.summary
    files = {"timeseries.csv": timeseries_csv_bytes(result)}
    if parquet:
        files["timeseries.parquet"] = timeseries_parquet_bytes(result)
    files["timeseries.png"] = figure_png_bytes(timeseries_figure([result]))
    files["scenario.json"] = scenario_bytes(result.scenario)
    files["summary.json"] = summary_bytes(summary)
    replace_files(out_dir, files, remove=RUN_FILES)
    return summary
