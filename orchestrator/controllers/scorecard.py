"""``maglev scorecard [FMU ...] --out DIR``: UTM-01, the PID and a user's controllers on one suite of cases, judged.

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
per km. ``scorecard.md`` has the verdict (:func:`judge`: the best of every case and metric,
lower is better, the critical speed higher; :func:`tally`: who is better at what) and the
tables, ``scorecard.png`` the controllers side by side.

**Only what changed runs.** A row's fingerprint (:func:`row_fingerprint`) hashes what it
depends on: the case, the controller FMU's content, the code. :func:`write_scorecard` keeps
each row under it, and :func:`run_scorecard` with ``reuse_dir`` takes a stored row again
instead of running it: scoring one new controller costs its suite only.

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
import hashlib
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
    rate_ports: tuple[str, ...]  # its optional rate ports, each connected on its own (all 8 channels)
    content: str  # what identifies its FMU: the sources of ours, the SHA-256 of a user's file

    @property
    def macro_step_s(self) -> float:
        return MACRO_STEP_S

    @property
    def rate_ports_text(self) -> str:
        """``acc_rate, gap_rate, voltage_rate``, ``acc_rate, gap_rate`` or ``none``."""
        return ", ".join(self.rate_ports) or "none"


def contenders(fmus: list[str | os.PathLike] | None = None, builtin: tuple[str, ...] = BUILTIN) -> list[Contender]:
    """UTM-01 and the PID (``builtin``) and each FMU, each checked as every command checks a
    controller FMU (:func:`~orchestrator.controllers.check.usable_problems`; a CosimError in its
    words names what is wrong)."""
    from fmus.build import ensure_fmus
    from orchestrator.controllers.check import usable_problems
    from orchestrator.controllers.choice import MODELS, content_id, fmu_description
    from orchestrator.controllers.contract import interface_problems
    from orchestrator.fmu_unit import CosimError

    unknown = sorted(set(builtin) - set(MODELS))
    if unknown:
        raise ScenarioError(f"controllers {unknown}: unknown; allowed: {sorted(MODELS)}")
    if not builtin and not fmus:
        raise ScenarioError("no controller to score: give controller FMUs, or some of our controllers (utm01, pid)")
    paths = ensure_fmus(keys=["vehicle", "guideway", *(MODELS[b].fmu_key for b in builtin)])  # built once, here
    out = []
    for b in builtin:
        ports = interface_problems(fmu_description(paths[MODELS[b].fmu_key])).optional
        given = None if b == "utm01" else b
        present = tuple(k for k, has in ports.items() if has)
        out.append(Contender(MODELS[b].title, given, b, present, content_id(given, Path("."), "cosim")))
    names = {c.name for c in out}
    for fmu in fmus or []:
        path = Path(fmu).resolve()
        if not path.is_file():
            raise ScenarioError(f"controller FMU {str(fmu)!r}: no such file")
        problems = usable_problems(path)
        if problems:
            raise CosimError(f"controller FMU {str(fmu)!r}: not usable as the levitation controller: {'; '.join(problems)}")
        md = fmu_description(path)
        present = tuple(k for k, has in interface_problems(md).optional.items() if has)
        name = path.stem if path.stem not in names else f"{path.stem} ({len(names)})"
        names.add(name)
        out.append(
            Contender(name, str(path), f"{path.name} (GUID {md.guid})", present, content_id(str(path), Path("."), "cosim"))
        )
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
    suite_run_time_s: dict[str, float]  # per controller: the sum of its runs' wall times (this time)
    reused: list[tuple[str, str]] = dataclasses.field(default_factory=list)  # (controller, case) of rows taken again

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
    cases: tuple[Case, ...] | None = None,
    base: Scenario | None = None,
    progress: bool = False,
    reuse_dir: str | os.PathLike | None = None,
) -> Scorecard:
    """Run the suite for UTM-01, the PID (``builtin``) and each FMU; ``workers`` processes
    (default all cores). ``cases`` (default :data:`CASES`) and ``base`` (default: the Fig. 7
    scenario) exist for tests and a shorter suite. ``reuse_dir``: a scorecard's folder, whose
    stored rows (:func:`write_scorecard`) are taken again where their fingerprint
    (:func:`row_fingerprint`) is the same instead of being run."""
    from tqdm import tqdm

    from orchestrator.sweep.executors import default_workers, execute_runs, make_executor

    started = time.perf_counter()
    base = base or load_scenario(BASE_SCENARIO)
    cases = tuple(cases or CASES)
    entrants = contenders(fmus, builtin)
    fingerprints = {(c.name, case.name): row_fingerprint(c, case, base) for c in entrants for case in cases}
    stored = {key: row for key, fp in fingerprints.items() if reuse_dir and (row := read_row(reuse_dir, fp))}
    tasks: list[tuple[str, str, dict, str]] = []
    scans: dict[tuple[str, str], Any] = {}
    for contender in entrants:
        for case in (c for c in cases if (contender.name, c.name) not in stored):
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
    executor = make_executor(n_workers) if tasks else None
    results: dict[tuple[str, str], dict[str, Any]] = {}
    bar = tqdm(total=len(tasks) + len(scans), desc="scorecard", unit="run", disable=not progress, leave=False)

    def done(task: tuple, outcome: dict[str, Any]) -> None:
        results[(task[0], task[1])] = outcome
        bar.update(1)

    rows_bisect: dict[tuple[str, str], dict[str, Any]] = {}
    try:
        if tasks:
            execute_runs(tasks, executor, done, task=_run_task, cost=_task_cost)
        bisect_tasks = []
        for (name, case_name), stability in scans.items():
            scanned = {v: results[(name, f"{case_name}@{v:g}")] for v in stability.settings.scan_values()}
            bisect_tasks.append((name, case_name, stability, scanned))

        def bisected(item: tuple, row: dict[str, Any]) -> None:
            rows_bisect[(item[0], item[1])] = row
            bar.update(1)

        if bisect_tasks:
            execute_runs(bisect_tasks, executor, bisected, task=_bisect_item, cost=lambda item: 0.0)
    finally:
        bar.close()
        if executor is not None:
            executor.shutdown(wait=True, cancel_futures=True)
    rows = []
    run_time = {c.name: 0.0 for c in entrants}
    for (name, _case), outcome in results.items():
        run_time[name] += float(outcome.get("wall_time_s") or 0.0)
    for contender in entrants:
        for case in cases:
            key = (contender.name, case.name)
            row: dict[str, Any] = {
                "controller": contender.name,
                "case": case.name,
                "controller_id": contender.label,
                "macro_step_s": contender.macro_step_s,
                "rate_ports": contender.rate_ports_text,
                "description": case.description,
                "fingerprint": fingerprints[key],
            }
            if key in stored:
                row.update(stored[key])
            elif case.bisect:
                row.update(_critical_row(rows_bisect.get(key, {}), case.bisect))
            else:
                row.update(results.get(key, {"status": "error"}))
            rows.append(row)
    for key, row in rows_bisect.items():
        run_time[key[0]] += float(row.get("bisection_wall_time_s") or 0.0)
    reused = [key for key in fingerprints if key in stored]
    return Scorecard(rows, entrants, cases, time.perf_counter() - started, n_workers, run_time, reused)


# --- rows taken again: by the fingerprint of what makes them --------------------------------------
ROWS_DIR = "rows"  # in a scorecard's folder: one JSON file per row, named by its fingerprint
ROW_KEYS = ("controller", "case", "controller_id", "macro_step_s", "rate_ports", "description", "fingerprint")  # not stored
CODE_FOLDERS = ("fmus", "orchestrator")  # the code a row comes from (not orchestrator/report, the paper's studies)
CODE_SUFFIXES = (".py", ".c", ".h", ".csv")


def code_sha256() -> str:
    """The SHA-256 of the code a row comes from: every model, FMU and build source under
    ``fmus/`` and the master, results, metrics and scorecard code under ``orchestrator/``."""
    from orchestrator.controllers.choice import files_sha256

    root = Path(__file__).resolve().parents[2]
    files = [
        f
        for folder in CODE_FOLDERS
        for f in sorted((root / folder).rglob("*"))
        if f.suffix in CODE_SUFFIXES and "__pycache__" not in f.parts and "report" not in f.relative_to(root).parts[1:2]
    ]
    return files_sha256(files, root)


def row_fingerprint(contender: Contender, case: Case, base: Scenario) -> str:
    """What a row depends on, hashed: the case's scenario (without where the controller FMU
    lies), its bisection, the controller FMU's content, the macro step, the sampling of the
    metrics and the code (:func:`code_sha256`). A row stored with the same fingerprint is the
    row this scorecard would compute."""
    scenario = case_scenario(contender, case, base).to_dict()
    scenario["cosim"].pop("controller_fmu", None)  # its content (below) identifies it, not its path
    identity = [scenario, case.bisect, contender.content, MACRO_STEP_S, SAMPLE_INTERVAL_S, code_sha256()]
    return hashlib.sha256(json.dumps(identity, sort_keys=True, default=str).encode()).hexdigest()[:16]


def read_row(folder: str | os.PathLike, fingerprint: str) -> dict[str, Any] | None:
    """The stored metrics of the row with ``fingerprint`` in a scorecard's folder (None: none)."""
    try:
        return json.loads((Path(folder) / ROWS_DIR / f"{fingerprint}.json").read_text())
    except (OSError, ValueError):
        return None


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


# --- the judgement: which controller is better at what -------------------------------------------
# (column, what, unit, category): the panels of scorecard.png and the rows of scorecard.md.
# Every one is better lower: a smaller gap deviation, a smoother ride, less voltage, current and
# power for the same guideway; the critical speed (a case of its own) is better higher.
METRICS = (
    ("airgap_dev_peak_mm", "air gap: largest deviation (either way)", "mm", "air gap"),
    ("airgap_dev_rms_mm", "air gap: RMS deviation", "mm", "air gap"),
    ("sperling_wz", "car body: Sperling Wz", "", "comfort"),
    ("iso2631_wrms_m_s2", "car body: ISO 2631 weighted RMS", "m/s²", "comfort"),
    ("voltage_dev_max_v", "peak voltage deviation", "V", "voltage"),
    ("current_max_a", "peak current", "A", "current and power"),
    ("coil_power_mean_kw", "coil power R i², mean (8 circuits)", "kW", "current and power"),
    ("coil_energy_kj_per_km", "coil energy per km", "kJ/km", "current and power"),
)
CRITICAL = "critical speed"  # the category of the bisected cases
CATEGORIES = (*dict.fromkeys(m[3] for m in METRICS), CRITICAL)
# values within 1 % of the best are as good: the coupling at the scorecard's 0.25 ms moves every
# metric by less (UTM-01 0.022 %, the PID 0.38 %, peak voltages 0.9 %: docs/own_controller.md)
TIE_REL = 0.01


def _number(value: Any) -> float | None:
    return float(value) if isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value) else None


def _critical_value(row: dict[str, Any]) -> float | None:
    """The critical speed to rank by (higher is better): no contact up to the scan's top counts
    as infinite, a contact already at its bottom as that speed; None for an error."""
    result = row.get("critical_speed_result")
    if result == "stable":
        return math.inf
    if result == "diverges":
        return _number(row.get("critical_speed_kmh"))
    return _number(row.get("scan_low_kmh")) if result == "diverges at low" else None


def best_of(values: dict[str, float | None], lower_is_better: bool = True, tie: float = TIE_REL) -> list[str]:
    """The names whose value is the best, or within ``tie`` (relative) of it; none without values."""
    known = {k: v for k, v in values.items() if v is not None}
    if not known:
        return []
    best = min(known.values()) if lower_is_better else max(known.values())
    if math.isinf(best):
        return [k for k, v in known.items() if v == best]
    return [k for k, v in known.items() if abs(v - best) <= tie * abs(best) + 1e-12]


def judge(card: Scorecard) -> dict[tuple[str, str], list[str]]:
    """``(case, column) -> the best controllers``: per metric of every case the lowest values
    (:func:`best_of`) among the controllers that kept levitation there (a run that touched the
    rail has metrics of part of the run only); per bisected case the highest critical speed
    (``critical_speed_kmh``), within the bisection's tolerance."""
    names = [c.name for c in card.contenders]
    by = {(r["controller"], r["case"]): r for r in card.rows}
    best: dict[tuple[str, str], list[str]] = {}
    for case in card.cases:
        rows = {n: by[(n, case.name)] for n in names}
        if case.bisect:
            speeds = {n: _critical_value(r) for n, r in rows.items()}
            tolerance = float(case.bisect.get("tolerance", 0.0))
            top = max((v for v in speeds.values() if v is not None), default=None)
            if top is not None:
                best[(case.name, "critical_speed_kmh")] = [
                    n for n, v in speeds.items() if v is not None and (v == top or top - v <= tolerance)
                ]
            continue
        kept = {n: r for n, r in rows.items() if r.get("status") == "ok" and r.get("kept_levitation")}
        for column, *_ in METRICS:
            best[(case.name, column)] = best_of({n: _number(r.get(column)) for n, r in kept.items()})
    return best


def tally(card: Scorecard, best: dict[tuple[str, str], list[str]]) -> dict[str, dict[str, tuple[int, int]]]:
    """``category -> controller -> (times best, times judged)`` over the cases and metrics."""
    category = {m[0]: m[3] for m in METRICS} | {"critical_speed_kmh": CRITICAL}
    out: dict[str, dict[str, list[int]]] = {cat: {c.name: [0, 0] for c in card.contenders} for cat in CATEGORIES}
    for (_case, column), winners in best.items():
        for name in out[category[column]]:
            out[category[column]][name][1] += 1
            out[category[column]][name][0] += name in winners
    return {
        cat: {name: (n[0], n[1]) for name, n in counts.items()}
        for cat, counts in out.items()
        if any(n[1] for n in counts.values())
    }


def verdict_lines(card: Scorecard, best: dict[tuple[str, str], list[str]]) -> list[str]:
    """The summary of ``scorecard.md``: per category how often each controller is the best, and
    who is better at what."""
    names = [c.name for c in card.contenders]
    counts = tally(card, best)
    lines = ["## Verdict", ""]
    lines.append(
        f"Lower is better for every metric, higher for the critical speed; the best of a case is **bold** (values within "
        f"{100 * TIE_REL:g} % of it count as as good: the coupling error at 0.25 ms is smaller); a controller that touched "
        "the rail in a case is not ranked on that case's metrics."
    )
    lines += ["", "| best in (cases x metrics) | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]
    for cat, per in counts.items():
        lines.append(f"| {cat} | " + " | ".join(f"{per[n][0]} of {per[n][1]}" for n in names) + " |")
    lines.append("")
    for cat, per in counts.items():
        most = max(k for k, _ in per.values())
        winners = [n for n in names if per[n][0] == most]
        text = "no controller kept levitation to be judged" if most == 0 else " and ".join(winners)
        lines.append(f"- **{cat}**: {text}" + (f" ({most} of {per[winners[0]][1]})" if most else ""))
    return lines + [""]


# --- files ----------------------------------------------------------------------------------------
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


def _bold(text: str, best: bool) -> str:
    return f"**{text}**" if best else text


def markdown(card: Scorecard) -> str:
    """``scorecard.md``: what ran, the verdict, then one table per case (controllers side by
    side, the best in bold)."""
    names = [c.name for c in card.contenders]
    best = judge(card)
    lines = ["# Controller scorecard", ""]
    lines.append("| controller | FMU | rate ports | macro step | runs' wall time (sum) |")
    lines.append("|---|---|---|---|---|")
    for c in card.contenders:
        step, took = f"{c.macro_step_s * 1e3:g} ms", f"{card.suite_run_time_s[c.name]:.1f} s"
        lines.append(f"| {c.name} | {c.label} | {c.rate_ports_text} | {step} | {took} |")
    reused = f" {len(card.reused)} of its {len(card.rows)} rows are taken again from earlier runs (the same fingerprint)."
    lines += [
        "",
        f"Co-simulation, Gauss-Seidel; {card.workers} worker processes; the whole scorecard took {card.wall_time_s:.1f} s."
        + (reused if card.reused else ""),
        "Every case is the Fig. 7 case (300 km/h, KIMM02, deflection ratio 3000, 750 m, nonlinear) with one change.",
        "",
        *verdict_lines(card, best),
    ]
    by = {(r["controller"], r["case"]): r for r in card.rows}
    for case in card.cases:
        first = by[(names[0], case.name)]
        lines += [f"## {case.name}: {first['description']}", ""]
        lines.append("| | better | " + " | ".join(names) + " |")
        lines.append("|---|---|" + "---|" * len(names))
        if case.bisect:
            winners = best.get((case.name, "critical_speed_kmh"), [])
            cells = [_bold(critical_text(by[(n, case.name)]), n in winners) for n in names]
            lines.append("| first speed that touches the rail | higher | " + " | ".join(cells) + " |")
            lines.append("| runs | | " + " | ".join(_fmt(by[(n, case.name)].get("runs")) for n in names) + " |")
            lines.append("")
            continue
        lines.append("| levitation | kept | " + " | ".join(levitation_text(by[(n, case.name)]) for n in names) + " |")
        for column, what, unit, _category in METRICS:
            winners = best.get((case.name, column), [])
            cells = [_bold(_fmt(by[(n, case.name)].get(column)), n in winners) for n in names]
            lines.append(f"| {what}{f' [{unit}]' if unit else ''} | lower | " + " | ".join(cells) + " |")
        lines.append("")
    lines.append("Metrics of a run that touched the rail cover it up to the contact.")
    return "\n".join(lines) + "\n"


def figure(card: Scorecard):
    """The controllers side by side: a panel per metric, grouped bars per case (hatched where
    the vehicle touched the rail), and the critical speed; each panel says which way is better."""
    from matplotlib.figure import Figure

    names = [c.name for c in card.contenders]
    by = {(r["controller"], r["case"]): r for r in card.rows}
    runs = [c.name for c in card.cases if not c.bisect]
    critical = [c.name for c in card.cases if c.bisect]
    panels = len(METRICS) + len(critical)
    cols = 3
    fig = Figure(figsize=(15, 3.4 * math.ceil(panels / cols)))
    axes = fig.subplots(math.ceil(panels / cols), cols, squeeze=False).ravel()
    width = 0.8 / max(1, len(names))
    x = np.arange(len(runs))
    colors = [f"C{i}" for i in range(len(names))]
    for ax, (column, what, unit, _category) in zip(axes, METRICS):
        for i, name in enumerate(names):
            values = [by[(name, c)].get(column) for c in runs]
            heights = [v if isinstance(v, (int, float)) and v is not None and math.isfinite(v) else 0.0 for v in values]
            touched = [not by[(name, c)].get("kept_levitation", False) for c in runs]
            bars = ax.bar(x + (i - (len(names) - 1) / 2) * width, heights, width, label=name, color=colors[i])
            for bar, hit in zip(bars, touched):
                if hit:
                    bar.set_hatch("xx")
                    bar.set_alpha(0.6)
        ax.set_title(what + (f" [{unit}]" if unit else "") + "\n(lower is better)", fontsize=9)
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
        ax.set_xticklabels(names, rotation=20, fontsize=7)
        ax.set_title(f"{case}: first speed touching the rail [km/h]\n(higher is better; light: none up to the top)", fontsize=9)
        ax.grid(True, axis="y", alpha=0.3)
    for ax in axes[panels:]:
        ax.set_visible(False)
    axes[0].legend(fontsize=8)
    fig.suptitle("Controller scorecard (hatched: the vehicle touched the rail; the metrics cover the run up to it)")
    fig.tight_layout()
    return fig


CSV_FIRST = ("controller", "case", "status", "levitation")


def write_scorecard(card: Scorecard, out_dir: str | os.PathLike) -> dict[str, Path]:
    """Write ``scorecard.csv`` (with ``best_in``: the metrics of the case in which the
    controller is the best), ``scorecard.md``, ``scorecard.png`` and ``scorecard.json`` (what
    ran, the timings, the rows taken again) into ``out_dir``, each whole or not at all, and
    each row that ran well into ``rows/<fingerprint>.json``, to be taken again
    (:func:`run_scorecard` ``reuse_dir``)."""
    import csv

    from orchestrator.files import write_atomic, write_text_atomic
    from orchestrator.results import write_figure

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    best = judge(card)
    critical = {c.name for c in card.cases if c.bisect}
    rows = []
    for r in card.rows:
        won = [column for (case, column), names in best.items() if case == r["case"] and r["controller"] in names]
        text = critical_text(r) if r["case"] in critical else levitation_text(r)
        rows.append({**r, "levitation": text, "best_in": ", ".join(won)})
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
    for row in card.rows:
        if row.get("status") != "error" and row.get("fingerprint"):
            stored = {k: v for k, v in row.items() if k not in ROW_KEYS}
            write_atomic(out / ROWS_DIR / f"{row['fingerprint']}.json", (json.dumps(stored, indent=1) + "\n").encode())
    write_text_atomic(paths["csv"], text.getvalue())
    write_text_atomic(paths["md"], markdown(card))
    write_figure(figure(card), paths["png"])
    info = {
        "controllers": [dataclasses.asdict(c) | {"macro_step_s": c.macro_step_s} for c in card.contenders],
        "cases": [dataclasses.asdict(c) for c in card.cases],
        "workers": card.workers,
        "wall_time_s": card.wall_time_s,
        "suite_run_time_s": card.suite_run_time_s,
        "reused": [{"controller": name, "case": case} for name, case in card.reused],
    }
    write_atomic(paths["json"], (json.dumps(info, indent=2) + "\n").encode())
    return paths
