"""``maglev scorecard [FMU ...] --out DIR``: UTM-01, the PID and a user's controllers on one suite of cases.

Every controller runs the same suite (:data:`CASES`), in the co-simulation (Gauss-Seidel),
the engine that runs any FMU:

==========================  =========================================================================
``fig7``                    the paper's Fig. 7 case: 300 km/h, KIMM02, ratio 3000, 750 m, nonlinear
``kimm03``                  the same on KIMM03 (poor) roughness (Fig. 8)
``ratio2000_500kmh``        the softer girder of ratio 2000 at 500 km/h
``z0_12mm``                 a nominal gap of 12 mm (i0 = 23.34 A, proportional to z0)
``payload``                 a heavier car body: :data:`PAYLOAD_KG` kg of payload (the default i0 rises
                            with the square root of the weight)
``critical_speed_kimm03``   the lowest speed at which the vehicle touches the rail on KIMM03 (300 m
                            runs, speed scanned 200..700 km/h by 100, the first bracket bisected to 10)
==========================  =========================================================================

Per controller and case (``scorecard.csv``, one row each): kept levitation or where it
touched; the air gap's peak |deviation|, its smallest value (closest approach) and RMS;
Sperling Wz and ISO 2631-1 weighted RMS of the car body; the peak voltage deviation and
the peak current; the coil power ``R i^2`` of the 8 circuits (mean and peak) and its energy
per km. ``scorecard.md`` has the tables, ``scorecard.png`` the controllers side by side.

**Fair to every controller.** All run at :data:`MACRO_STEP_S` (0.25 ms), with or without
the optional rate ports: the vehicle holds the voltage through a step, so the coupling error
of a controller with a large gain on fast signals (the PID) is first order in the macro step
(2 % of peak air gap at 1 ms, 0.5 % at 0.25 ms); at 0.25 ms UTM-01 and the PID, with the
ports and without, are close to their monolithic runs (bench/bench_controller_coupling.py,
docs/own_controller.md), and none is judged by our coupling rather than its design.

The runs of all controllers and cases execute in parallel (a process pool; the scan of the
critical speed too), then the bisections.
"""

from __future__ import annotations

import dataclasses
import io
import json
import math
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from orchestrator.scenario import SCENARIOS_DIR, Scenario, ScenarioError, load_scenario

MACRO_STEP_S = 2.5e-4  # every controller's (docstring)
SAMPLE_INTERVAL_S = 1e-3  # the metrics of every run are taken on this time grid
PAYLOAD_KG = 5000.0  # about 70 passengers of 70 kg: +26 % on the 19 t car body
BASE_SCENARIO = SCENARIOS_DIR / "fig7_kimm02_300kmh.toml"
BISECT = {"key": "run.speed_kmh", "low": 200.0, "high": 700.0, "scan_step": 100.0, "tolerance": 10.0}
CRITICAL_RUN_LENGTH_M = 300.0  # as the stability studies (scenarios/sweeps/stability*.toml)
BUILTIN = ("utm01", "pid")


@dataclass(frozen=True)
class Case:
    """One case of the suite: the scenario values it changes on the Fig. 7 case."""

    name: str
    description: str
    values: dict[str, dict[str, Any]]
    bisect: dict[str, Any] | None = None  # a [bisect] table: the lowest diverging value of its key instead of one run


CASES = (
    Case("fig7", "Fig. 7: 300 km/h, KIMM02, ratio 3000, 750 m", {}),
    Case("kimm03", "KIMM03 (poor) roughness, else Fig. 7", {"irregularity": {"profile": "KIMM03"}}),
    Case("ratio2000_500kmh", "ratio 2000 at 500 km/h", {"guideway": {"deflection_ratio": 2000}, "run": {"speed_kmh": 500.0}}),
    # i0 at its default: proportional to z0 (23.34 A), and to the square root of the weight (17.16 A)
    Case("z0_12mm", "nominal gap z0 = 12 mm (i0 = 23.34 A)", {"vehicle": {"z0_mm": 12.0, "i0_a": None}}),
    Case(
        "payload",
        f"car body + {PAYLOAD_KG:g} kg payload (i0 = 17.16 A)",
        {"vehicle": {"payload_kg": PAYLOAD_KG, "i0_a": None}},
    ),
    Case(
        "critical_speed_kimm03",
        f"lowest diverging speed on KIMM03 ({CRITICAL_RUN_LENGTH_M:g} m runs)",
        {"irregularity": {"profile": "KIMM03"}, "run": {"run_length_m": CRITICAL_RUN_LENGTH_M}},
        bisect=BISECT,
    ),
)


@dataclass(frozen=True)
class Contender:
    """A controller on the scorecard: its name in the tables and how a scenario names it."""

    name: str  # "UTM-01", "PID", or the FMU's file stem
    controller_fmu: str | None  # [cosim] controller_fmu (None: UTM-01)
    label: str  # the summary's `controller`: utm01, pid, or file name with GUID
    has_rate_ports: bool

    @property
    def macro_step_s(self) -> float:
        return MACRO_STEP_S


def contenders(fmus: list[str | os.PathLike] | None = None, builtin: tuple[str, ...] = BUILTIN) -> list[Contender]:
    """UTM-01 and the PID (``builtin``) and each FMU, each checked to be a controller FMU (the
    interface of the contract; a ScenarioError names what is wrong)."""
    from fmus.build import ensure_fmus
    from orchestrator.controllers.choice import MODELS, fmu_description
    from orchestrator.controllers.contract import interface_problems

    unknown = sorted(set(builtin) - set(MODELS))
    if unknown:
        raise ScenarioError(f"controllers {unknown}: unknown; allowed: {sorted(MODELS)}")
    ensure_fmus(keys=["vehicle", "guideway", *(MODELS[b].fmu_key for b in builtin)])  # built once, here
    out = [Contender(MODELS[b].title, None if b == "utm01" else b, b, True) for b in builtin]
    names = {c.name for c in out}
    for fmu in fmus or []:
        path = Path(fmu).resolve()
        if not path.is_file():
            raise ScenarioError(f"controller FMU {str(fmu)!r}: no such file")
        md = fmu_description(path)
        interface = interface_problems(md)
        if interface.problems:
            raise ScenarioError(f"{path.name}: not a controller FMU of the contract: {'; '.join(interface.problems)}")
        name = path.stem if path.stem not in names else f"{path.stem} ({len(names)})"
        names.add(name)
        out.append(Contender(name, str(path), f"{path.name} (GUID {md.guid})", all(interface.optional.values())))
    return out


def case_scenario(contender: Contender, case: Case, base: Scenario | None = None) -> Scenario:
    """The scenario of ``case`` for ``contender`` (Gauss-Seidel at the contender's macro step)."""
    base = base or load_scenario(BASE_SCENARIO)
    cosim = {"controller_fmu": contender.controller_fmu, "scheme": "gauss-seidel", "macro_step_s": contender.macro_step_s}
    return base.with_values(**case.values, cosim=cosim).renamed(f"{case.name}__{contender.name}")


# --- the metrics of one run -----------------------------------------------------------------------
def coil_power_w(result: Any) -> np.ndarray:
    """The coil power ``R sum_c (i0 + di_c)^2`` of the 8 circuits at every sample [W]."""
    vp = result.scenario.vehicle_params()
    current = vp.nominal_current_a + np.asarray(result.channels["current"])
    return vp.resistance_ohm * np.sum(current**2, axis=-1)


def on_grid(result: Any, interval_s: float = SAMPLE_INTERVAL_S) -> Any:
    """``result`` with its samples every ``interval_s`` only (a run at a finer macro step has
    more samples, and so finds higher peaks of a spiky voltage: the scorecard compares all
    controllers on one time grid)."""
    from orchestrator.results import RunResult

    h = float(np.median(np.diff(result.time))) if len(result.time) > 1 else interval_s
    every = max(1, int(round(interval_s / h)))
    if every == 1:
        return result
    keep = np.flatnonzero(np.isclose(np.round(result.time / interval_s), result.time / interval_s, atol=1e-6))
    return RunResult(
        result.scenario,
        result.engine,
        result.time[keep],
        {k: v[keep] for k, v in result.channels.items()},
        result.wall_time_s,
        result.divergence,
        dict(result.extra),
        result.interrupted,
    )


def run_metrics(result: Any) -> dict[str, Any]:
    """The scorecard's numbers of one run (its physical samples, as summary.json's, on the
    time grid of :data:`SAMPLE_INTERVAL_S`)."""
    from orchestrator.results import valid_samples

    result = on_grid(result)
    s = result.summary
    n = valid_samples(result)
    power = coil_power_w(result)[:n]
    t = result.time[:n]
    vp = result.scenario.vehicle_params()
    energy_j = float(np.sum(0.5 * (power[1:] + power[:-1]) * np.diff(t))) if n > 1 else None
    distance_km = float(t[-1] - t[0]) * result.scenario.speed_m_s / 1000.0 if n > 1 else 0.0
    peak = [abs(v) for v in (s["airgap_dev_min_mm"], s["airgap_dev_max_mm"]) if v is not None]
    touched = s["status"] == "diverged"
    current = np.asarray(result.channels["current"])[:n]
    return {
        "status": s["status"],
        "kept_levitation": not touched,
        "touched_at_m": s.get("diverged_at_m") if touched else None,
        "touched_magnet": s.get("diverged_magnet") if touched else None,
        "airgap_dev_peak_mm": max(peak) if peak else None,
        "airgap_dev_min_mm": s["airgap_dev_min_mm"],
        "airgap_dev_rms_mm": s["airgap_dev_rms_mm"],
        "sperling_wz": s["sperling_wz"],
        "iso2631_wrms_m_s2": s["iso2631_wrms_m_s2"],
        "carbody_acc_max_m_s2": s["carbody_acc_max_m_s2"],
        "voltage_dev_max_v": s["voltage_dev_max_v"],
        "current_max_a": float(np.max(vp.nominal_current_a + current)) if n else None,
        "current_dev_max_a": s["current_dev_max_a"],
        "coil_power_mean_kw": float(np.mean(power)) * 1e-3 if n else None,
        "coil_power_max_kw": float(np.max(power)) * 1e-3 if n else None,
        "coil_energy_kj_per_km": energy_j * 1e-3 / distance_km if energy_j is not None and distance_km > 0 else None,
        "sim_time_s": s["sim_time_s"],
        "wall_time_s": s["wall_time_s"],
    }


# --- the tasks (run in worker processes: module-level, picklable arguments) ----------------------
def _run_task(task: tuple[str, str, dict, str]) -> dict[str, Any]:
    """One run: ``(contender name, case name, scenario values, base folder)`` -> its metrics."""
    from orchestrator import engines

    _name, case_name, values, base_dir = task
    scenario = Scenario.from_dict(values, name=case_name, base_dir=Path(base_dir))
    try:
        result = engines.run(scenario, "cosim", progress=False)
    except Exception as exc:  # noqa: BLE001 - one failing controller must not stop the scorecard
        return {"status": "error", "error": f"{type(exc).__name__}: {exc}"}
    if result.interrupted:
        raise KeyboardInterrupt
    return run_metrics(result)


def _bisect_task(task: tuple[Any, dict[float, dict[str, Any]]]) -> dict[str, Any]:
    """The bisection of a critical-speed case, with the scan's results given."""
    from orchestrator.sweep.stability import first_divergence

    case, scanned = task

    def run(spec: Any) -> dict[str, Any]:
        value = float(spec.parameters[case.settings.key])
        metrics = scanned[value] if value in scanned else _run_task(("", spec.run_id, spec.scenario_values, spec.base_dir))
        return {**metrics, "diverged_at_m": metrics.get("touched_at_m"), "diverged_magnet": metrics.get("touched_magnet")}

    return first_divergence(case, run)


# --- the scorecard ----------------------------------------------------------------------------------
@dataclass
class Scorecard:
    """The rows of ``scorecard.csv`` (one per controller and case) and how they were made."""

    rows: list[dict[str, Any]]
    contenders: list[Contender]
    cases: tuple[Case, ...]
    wall_time_s: float
    workers: int
    suite_run_time_s: dict[str, float]  # per controller: the sum of its runs' wall times

    def frame(self):
        import pandas as pd

        return pd.DataFrame.from_records(self.rows)


def _stability_case(contender: Contender, case: Case, base: Scenario):
    from orchestrator.sweep.stability import StabilityCase, parse_bisect

    scenario = case_scenario(contender, case, base)
    return StabilityCase(
        case_id=f"{case.name}__{contender.name}",
        parameters={},
        base_values=scenario.to_dict(explicit=True),
        base_name=scenario.name,
        base_dir=str(scenario.base_dir),
        engine="cosim",
        settings=parse_bisect(dict(case.bisect or {})),
        out_dir="",
    )


def run_scorecard(
    fmus: list[str | os.PathLike] | None = None,
    *,
    builtin: tuple[str, ...] = BUILTIN,
    workers: int | None = None,
    cases: tuple[Case, ...] = CASES,
    base: Scenario | None = None,
    progress: bool = False,
) -> Scorecard:
    """Run the suite for UTM-01, the PID (``builtin``) and each FMU; ``workers`` processes
    (default all cores). ``cases`` and ``base`` (default: the Fig. 7 scenario) exist for tests."""
    from tqdm import tqdm

    from orchestrator.sweep.executors import default_workers, execute_runs, make_executor

    started = time.perf_counter()
    base = base or load_scenario(BASE_SCENARIO)
    entrants = contenders(fmus, builtin)
    tasks: list[tuple[str, str, dict, str]] = []
    scans: dict[tuple[str, str], Any] = {}
    for contender in entrants:
        for case in cases:
            if case.bisect:
                stability = _stability_case(contender, case, base)
                scans[(contender.name, case.name)] = stability
                for value in stability.settings.scan_values():
                    spec = stability.spec(value)
                    tasks.append((contender.name, f"{case.name}@{value:g}", spec.scenario_values, spec.base_dir))
            else:
                scenario = case_scenario(contender, case, base)
                tasks.append((contender.name, case.name, scenario.to_dict(), str(scenario.base_dir)))
    n_workers = workers or default_workers()
    executor = make_executor(n_workers)
    results: dict[tuple[str, str], dict[str, Any]] = {}
    bar = tqdm(total=len(tasks) + len(scans), desc="scorecard", unit="run", disable=not progress, leave=False)

    def done(task: tuple, outcome: dict[str, Any]) -> None:
        results[(task[0], task[1])] = outcome
        bar.update(1)

    rows_bisect: dict[tuple[str, str], dict[str, Any]] = {}
    try:
        execute_runs(tasks, executor, done, task=_run_task, cost=_task_cost)
        bisect_tasks = []
        for (name, case_name), stability in scans.items():
            scanned = {v: results[(name, f"{case_name}@{v:g}")] for v in stability.settings.scan_values()}
            bisect_tasks.append((name, case_name, stability, scanned))

        def bisected(item: tuple, row: dict[str, Any]) -> None:
            rows_bisect[(item[0], item[1])] = row
            bar.update(1)

        execute_runs(bisect_tasks, executor, bisected, task=_bisect_item, cost=lambda item: 0.0)
    finally:
        bar.close()
        executor.shutdown(wait=True, cancel_futures=True)
    rows = []
    run_time = {c.name: 0.0 for c in entrants}
    for (name, _case), outcome in results.items():
        run_time[name] += float(outcome.get("wall_time_s") or 0.0)
    for contender in entrants:
        for case in cases:
            row: dict[str, Any] = {
                "controller": contender.name,
                "case": case.name,
                "controller_id": contender.label,
                "macro_step_s": contender.macro_step_s,
                "rate_ports": contender.has_rate_ports,
                "description": case.description,
            }
            if case.bisect:
                row.update(_critical_row(rows_bisect.get((contender.name, case.name), {}), case.bisect))
            else:
                row.update(results.get((contender.name, case.name), {"status": "error"}))
            rows.append(row)
    for key, row in rows_bisect.items():
        run_time[key[0]] += float(row.get("bisection_wall_time_s") or 0.0)
    return Scorecard(rows, entrants, tuple(cases), time.perf_counter() - started, n_workers, run_time)


def _bisect_item(item: tuple[str, str, Any, dict]) -> dict[str, Any]:
    t0 = time.perf_counter()
    row = _bisect_task((item[2], item[3]))
    row["bisection_wall_time_s"] = time.perf_counter() - t0  # the runs after the scan
    return row


def _task_cost(task: tuple[str, str, dict, str]) -> float:
    """Simulated time over the macro step: the number of macro steps (longest first)."""
    run = task[2].get("run", {})
    steps = float(run.get("run_length_m", 750.0)) / (float(run.get("speed_kmh", 300.0)) / 3.6)
    return steps / float(task[2].get("cosim", {}).get("macro_step_s", MACRO_STEP_S))


def _critical_row(row: dict[str, Any], bisect: dict[str, Any]) -> dict[str, Any]:
    """The critical-speed case as a scorecard row."""
    result = row.get("result", "error")
    first, last = row.get("first_diverged"), row.get("last_stable")
    out: dict[str, Any] = {
        "status": {"diverges": "ok", "stable": "ok", "diverges at low": "ok"}.get(result, "error"),
        "critical_speed_result": result,
        "critical_speed_kmh": first if result in ("diverges", "diverges at low") else None,
        "last_stable_kmh": last,
        "touched_at_m": row.get("diverged_at_m"),
        "touched_magnet": row.get("diverged_magnet"),
        "runs": row.get("runs"),
        "scan_low_kmh": bisect["low"],
        "scan_high_kmh": bisect["high"],
        "evaluated": json.dumps(row.get("evaluated", {})),
    }
    return out


# --- files ----------------------------------------------------------------------------------------
METRICS = (  # (column, what, unit): the panels of scorecard.png and the rows of scorecard.md
    ("airgap_dev_peak_mm", "air gap: largest deviation (either way)", "mm"),
    ("airgap_dev_rms_mm", "air gap: RMS deviation", "mm"),
    ("sperling_wz", "car body: Sperling Wz", ""),
    ("iso2631_wrms_m_s2", "car body: ISO 2631 weighted RMS", "m/s²"),
    ("voltage_dev_max_v", "peak voltage deviation", "V"),
    ("current_max_a", "peak current", "A"),
    ("coil_power_mean_kw", "coil power R i², mean (8 circuits)", "kW"),
    ("coil_energy_kj_per_km", "coil energy per km", "kJ/km"),
)


def _fmt(value: Any, digits: int = 4) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "–"
    if isinstance(value, float):
        return f"{value:.{digits}g}"
    return str(value)


def levitation_text(row: dict[str, Any]) -> str:
    """``kept`` or where the vehicle touched the rail."""
    if row.get("status") == "error":
        return "error: " + str(row.get("error", "?"))
    if row.get("kept_levitation", True) and not row.get("touched_at_m"):
        return "kept"
    magnet = f", magnet {row['touched_magnet']}" if row.get("touched_magnet") else ""
    return f"touched at {row['touched_at_m']:.1f} m{magnet}"


def critical_text(row: dict[str, Any]) -> str:
    result = row.get("critical_speed_result")
    if result == "diverges":
        return (
            f"{_fmt(row['last_stable_kmh'])} to {_fmt(row['critical_speed_kmh'])} km/h (touched at {row['touched_at_m']:.1f} m)"
        )
    if result == "stable":
        return f"> {row['scan_high_kmh']:g} km/h (no contact up to it)"
    if result == "diverges at low":
        return f"<= {row['scan_low_kmh']:g} km/h"
    return "error"


def markdown(card: Scorecard) -> str:
    """``scorecard.md``: what ran, then one table per case (controllers side by side)."""
    names = [c.name for c in card.contenders]
    lines = ["# Controller scorecard", ""]
    lines.append("| controller | FMU | rate ports | macro step | runs' wall time (sum) |")
    lines.append("|---|---|---|---|---|")
    for c in card.contenders:
        ports = "all" if c.has_rate_ports else "not all"
        lines.append(f"| {c.name} | {c.label} | {ports} | {c.macro_step_s * 1e3:g} ms | {card.suite_run_time_s[c.name]:.1f} s |")
    lines += [
        "",
        f"Co-simulation, Gauss-Seidel; {card.workers} worker processes; the whole scorecard took {card.wall_time_s:.1f} s.",
        "Every case is the Fig. 7 case (300 km/h, KIMM02, deflection ratio 3000, 750 m, nonlinear) with one change.",
        "",
    ]
    by = {(r["controller"], r["case"]): r for r in card.rows}
    for case in dict.fromkeys(r["case"] for r in card.rows):
        first = by[(names[0], case)]
        lines += [f"## {case}: {first['description']}", ""]
        lines.append("| | " + " | ".join(names) + " |")
        lines.append("|---|" + "---|" * len(names))
        if first.get("critical_speed_result") is not None or "critical_speed_kmh" in first:
            lines.append(
                "| first speed that touches the rail | " + " | ".join(critical_text(by[(n, case)]) for n in names) + " |"
            )
            lines.append("| runs | " + " | ".join(_fmt(by[(n, case)].get("runs")) for n in names) + " |")
            lines.append("")
            continue
        lines.append("| levitation | " + " | ".join(levitation_text(by[(n, case)]) for n in names) + " |")
        for column, what, unit in METRICS:
            lines.append(
                f"| {what}{f' [{unit}]' if unit else ''} | " + " | ".join(_fmt(by[(n, case)].get(column)) for n in names) + " |"
            )
        lines.append("")
    lines.append("Metrics of a run that touched the rail cover it up to the contact.")
    return "\n".join(lines) + "\n"


def figure(card: Scorecard):
    """The controllers side by side: a panel per metric, grouped bars per case (hatched where
    the vehicle touched the rail), and the critical speed."""
    from matplotlib.figure import Figure

    names = [c.name for c in card.contenders]
    by = {(r["controller"], r["case"]): r for r in card.rows}
    runs = [c for c in dict.fromkeys(r["case"] for r in card.rows) if "critical_speed_result" not in by[(names[0], c)]]
    critical = [c for c in dict.fromkeys(r["case"] for r in card.rows) if c not in runs]
    panels = len(METRICS) + len(critical)
    cols = 3
    fig = Figure(figsize=(15, 3.2 * math.ceil(panels / cols)))
    axes = fig.subplots(math.ceil(panels / cols), cols, squeeze=False).ravel()
    width = 0.8 / max(1, len(names))
    x = np.arange(len(runs))
    colors = [f"C{i}" for i in range(len(names))]
    for ax, (column, what, unit) in zip(axes, METRICS):
        for i, name in enumerate(names):
            values = [by[(name, c)].get(column) for c in runs]
            heights = [v if isinstance(v, (int, float)) and v is not None and math.isfinite(v) else 0.0 for v in values]
            touched = [not by[(name, c)].get("kept_levitation", False) for c in runs]
            bars = ax.bar(x + (i - (len(names) - 1) / 2) * width, heights, width, label=name, color=colors[i])
            for bar, hit in zip(bars, touched):
                if hit:
                    bar.set_hatch("xx")
                    bar.set_alpha(0.6)
        ax.set_title(what + (f" [{unit}]" if unit else ""), fontsize=9)
        ax.set_xticks(x)
        ax.set_xticklabels(runs, rotation=20, fontsize=7)
        ax.grid(True, axis="y", alpha=0.3)
    for ax, case in zip(axes[len(METRICS) :], critical):
        for i, name in enumerate(names):
            row = by[(name, case)]
            speed = row.get("critical_speed_kmh")
            height = speed if speed is not None else row["scan_high_kmh"]
            bar = ax.bar(i, height, 0.6, color=colors[i])[0]
            if speed is None:
                bar.set_alpha(0.35)  # no contact up to the top of the scan
            ax.text(i, height, critical_text(row).split(" (")[0], ha="center", va="bottom", fontsize=7)
        ax.set_xticks(range(len(names)))
        ax.set_xticklabels(names, fontsize=8)
        ax.set_title(f"{case}: first speed that touches the rail [km/h] (light: none up to the scan's top)", fontsize=8)
        ax.grid(True, axis="y", alpha=0.3)
    for ax in axes[panels:]:
        ax.set_visible(False)
    axes[0].legend(fontsize=8)
    fig.suptitle("Controller scorecard (hatched: the vehicle touched the rail; the metrics cover the run up to it)")
    fig.tight_layout()
    return fig


CSV_FIRST = ("controller", "case", "status", "levitation")


def write_scorecard(card: Scorecard, out_dir: str | os.PathLike) -> dict[str, Path]:
    """Write ``scorecard.csv``, ``scorecard.md``, ``scorecard.png`` and ``scorecard.json`` (what
    ran, the timings) into ``out_dir``, each whole or not at all."""
    import csv

    from orchestrator.files import write_atomic, write_text_atomic
    from orchestrator.results import write_figure

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rows = [{**r, "levitation": levitation_text(r) if "critical_speed_result" not in r else critical_text(r)} for r in card.rows]
    columns = list(CSV_FIRST)
    for row in rows:
        columns += [k for k in row if k not in columns]
    text = io.StringIO()
    writer = csv.DictWriter(text, fieldnames=columns, lineterminator="\n")
    writer.writeheader()
    for row in rows:
        writer.writerow({k: "" if row.get(k) is None else row.get(k) for k in columns})
    paths = {
        "csv": out / "scorecard.csv",
        "md": out / "scorecard.md",
        "png": out / "scorecard.png",
        "json": out / "scorecard.json",
    }
    write_text_atomic(paths["csv"], text.getvalue())
    write_text_atomic(paths["md"], markdown(card))
    write_figure(figure(card), paths["png"])
    info = {
        "controllers": [dataclasses.asdict(c) | {"macro_step_s": c.macro_step_s} for c in card.contenders],
        "cases": [dataclasses.asdict(c) for c in card.cases],
        "workers": card.workers,
        "wall_time_s": card.wall_time_s,
        "suite_run_time_s": card.suite_run_time_s,
    }
    write_atomic(paths["json"], (json.dumps(info, indent=2) + "\n").encode())
    return paths
