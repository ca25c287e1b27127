"""Sweeps: file validation, grid expansion, resumable execution, the CSV table, stability bisection."""

from __future__ import annotations

import csv
import dataclasses
from concurrent.futures import Future
from pathlib import Path

import pytest

from orchestrator import engines
from orchestrator.results import summarize
from orchestrator.scenario import Scenario, ScenarioError
from orchestrator.sweep import (
    BisectSettings,
    SerialExecutor,
    StabilityCase,
    expand_runs,
    first_divergence,
    load_run_result,
    load_sweep,
    make_executor,
    run_sweep,
    sweep_from_dict,
)

REPO = Path(__file__).resolve().parents[1]
ENGINE = "monolithic"
SHORT_RUN = {"run_length_m": 25.0, "speed_kmh": 300.0}
SHORT_GUIDEWAY = {"n_spans": 3, "monitor_span": 1}


def small_sweep(grid: dict, **extra) -> dict:
    return {"scenario": {"run": dict(SHORT_RUN), "guideway": dict(SHORT_GUIDEWAY)}, "grid": grid, **extra}


def load(data: dict, tmp_path: Path, name: str = "small"):
    return sweep_from_dict(data, name=name, base_dir=tmp_path)


# --- the file format ------------------------------------------------------------------------
def test_grid_and_zip_expand_to_the_product(tmp_path: Path) -> None:
    data = small_sweep(
        {"run.em_model": ["linear", "nonlinear"], "run.speed_kmh": [100, 200, 300]},
        zip={"gap": {"vehicle.z0_mm": [8.0, 10.0], "vehicle.i0_a": [15.56, 19.45]}},
    )
    specs = expand_runs(load(data, tmp_path), ENGINE)
    assert len(specs) == 2 * 3 * 2
    assert len({s.run_id for s in specs}) == 12
    zipped = {(s.parameters["vehicle.z0_mm"], s.parameters["vehicle.i0_a"]) for s in specs}
    assert zipped == {(8.0, 15.56), (10.0, 19.45)}
    assert specs[0].scenario().values["run"]["run_length_m"] == 25.0


@pytest.mark.parametrize(
    "data, words",
    [
        (small_sweep({"run.sped_kmh": [100]}), ["run.sped_kmh", "unknown key"]),
        (small_sweep({"drive.speed_kmh": [100]}), ["drive.speed_kmh"]),
        (small_sweep({"run.speed_kmh": [100, -5]}), ["speed_kmh", "-5"]),
        (small_sweep({"run.em_model": ["linear", "cubic"]}), ["em_model", "cubic"]),
        (small_sweep({"run.speed_kmh": []}), ["run.speed_kmh", "non-empty"]),
        (small_sweep({}, zip={"gap": {"vehicle.z0_mm": [8, 10], "vehicle.i0_a": [15.56]}}), ["zip.gap", "same length"]),
        (small_sweep({"run.speed_kmh": [100]}, zip={"g": {"run.speed_kmh": [5]}}), ["run.speed_kmh", "more than one axis"]),
        (small_sweep({}, bogus=1), ["bogus"]),
    ],
)
def test_bad_sweeps_name_the_key_and_value(tmp_path: Path, data: dict, words: list[str]) -> None:
    with pytest.raises(ScenarioError) as info:
        expand_runs(load(data, tmp_path), ENGINE)
    for word in words:
        assert word in str(info.value)


@pytest.mark.parametrize("name", ["fig7", "fig8", "fig9", "fig10_11", "roughness", "stability", "stability_kimm03"])
def test_shipped_sweep_files_are_valid(name: str) -> None:
    sweep = load_sweep(REPO / "scenarios" / "sweeps" / f"{name}.toml")
    specs = expand_runs(sweep, ENGINE)
    expected = {"fig7": 2, "fig8": 2, "fig9": 56, "fig10_11": 56, "roughness": 12, "stability": 8, "stability_kimm03": 8}
    assert len(specs) == expected[name]


# --- running, resuming, the table -------------------------------------------------------------
class InterruptAfter(SerialExecutor):
    """Runs ``n`` tasks, then raises KeyboardInterrupt as Ctrl-C would."""

    def __init__(self, n: int) -> None:
        self.left = n

    def submit(self, fn, /, *args, **kwargs) -> Future:
        if self.left == 0:
            raise KeyboardInterrupt
        self.left -= 1
        return super().submit(fn, *args, **kwargs)


def summary_mtimes(out: Path) -> dict[str, int]:
    return {p.parent.name: p.stat().st_mtime_ns for p in out.glob("runs/*/summary.json")}


def read_csv(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def test_interrupted_sweep_keeps_finished_runs_and_resumes(tmp_path: Path) -> None:
    sweep = load(small_sweep({"run.em_model": ["linear", "nonlinear"], "run.speed_kmh": [250, 300]}), tmp_path)
    out = tmp_path / "out"
    with pytest.raises(KeyboardInterrupt):
        run_sweep(sweep, out, ENGINE, executor=InterruptAfter(2), progress=False)
    assert len(summary_mtimes(out)) == 2
    statuses = sorted(r["status"] for r in read_csv(out / "sweep.csv"))
    assert statuses == ["missing", "missing", "ok", "ok"]

    before = summary_mtimes(out)
    run_sweep(sweep, out, ENGINE, executor=SerialExecutor(), progress=False)
    after = summary_mtimes(out)
    assert len(after) == 4
    assert all(after[k] == v for k, v in before.items())  # finished runs were not redone

    # delete one result: only that run runs again
    victim = sorted(after)[0]
    (out / "runs" / victim / "summary.json").unlink()
    run_sweep(sweep, out, ENGINE, executor=SerialExecutor(), progress=False)
    again = summary_mtimes(out)
    assert {k for k in again if again[k] != after[k]} == {victim}
    assert not list(out.glob("runs/*/.*.tmp"))  # no temporary files left behind


def test_changed_scenario_is_not_taken_as_done(tmp_path: Path) -> None:
    grid = {"run.speed_kmh": [300]}
    out = tmp_path / "out"
    run_sweep(load(small_sweep(grid), tmp_path), out, ENGINE, executor=SerialExecutor(), progress=False)
    first = summary_mtimes(out)
    changed = small_sweep(grid)
    changed["scenario"]["run"]["run_length_m"] = 20.0  # same run id, different scenario
    run_sweep(load(changed, tmp_path), out, ENGINE, executor=SerialExecutor(), progress=False)
    assert summary_mtimes(out) != first


def test_csv_has_parameters_status_metrics_and_divergence(tmp_path: Path) -> None:
    # a huge roughness makes the magnets hit the rail within metres: a "diverged" row
    data = small_sweep({"irregularity.scale": [1.0, 25.0], "run.em_model": ["nonlinear"]}, keep_timeseries=True)
    out = tmp_path / "out"
    executor = make_executor(2)  # the real process pool
    try:
        run_sweep(load(data, tmp_path), out, ENGINE, executor=executor, progress=False)
    finally:
        executor.shutdown()
    rows = {r["irregularity.scale"]: r for r in read_csv(out / "sweep.csv")}
    columns = list(next(iter(rows.values())))
    assert columns[:4] == ["run_id", "status", "irregularity.scale", "run.em_model"]
    for metric in (
        "airgap_dev_max_mm",
        "airgap_dev_rms_mm",
        "carbody_acc_max_m_s2",
        "carbody_acc_rms_m_s2",
        "current_dev_max_a",
        "voltage_dev_max_v",
        "deflection_max_mm",
        "daf_deflection",
        "daf_moment",
        "sperling_wz",
        "iso2631_wrms_m_s2",
        "diverged_at_m",
        "diverged_magnet",
    ):
        assert metric in columns
    assert rows["1.0"]["status"] == "ok" and rows["1.0"]["diverged_at_m"] == ""
    assert rows["25.0"]["status"] == "diverged"
    assert 0.0 < float(rows["25.0"]["diverged_at_m"]) < 25.0
    assert rows["25.0"]["diverged_magnet"] != ""

    # the kept time series comes back as a RunResult with its divergence
    result = load_run_result(out, rows["25.0"]["run_id"])
    assert result.status == "diverged"
    assert result.channels["airgap"].shape[1] == 16
    assert result.divergence.distance_m == pytest.approx(float(rows["25.0"]["diverged_at_m"]))


# --- physics checks through the sweep metrics -------------------------------------------------
def test_daf_of_a_slow_crossing_is_close_to_one() -> None:
    scenario = Scenario.from_dict(
        {
            # the whole vehicle crosses the one span, so it runs past it (onto rigid track)
            "run": {
                "speed_kmh": 10.0,
                "run_length_m": 40.0,
                "approach_m": 3.0,
                "em_model": "linear",
                "allow_beyond_guideway": True,
            },
            "guideway": {"n_spans": 1, "monitor_span": 1, "deflection_ratio": 3000},
            "irregularity": {"profile": "none"},
        }
    )
    summary = summarize(engines.run(scenario, ENGINE, progress=False))
    assert summary["status"] == "ok"
    assert summary["daf_deflection"] == pytest.approx(1.0, abs=0.03)
    assert summary["daf_moment"] == pytest.approx(1.0, abs=0.03)


def test_stability_bisection_brackets_the_first_divergence() -> None:
    # a stand-in run: diverges at and above 333 km/h
    def fake_run(spec):
        return {"status": "diverged" if spec.parameters["run.speed_kmh"] >= 333 else "ok", "diverged_at_m": 12.0}

    base = Scenario.from_dict({"run": dict(SHORT_RUN), "guideway": dict(SHORT_GUIDEWAY)})
    case = StabilityCase(
        "c", {"vehicle.z0_mm": 8.0}, base.to_dict(), "s", str(REPO), ENGINE, BisectSettings("run.speed_kmh", 50, 700, 100, 10), ""
    )
    row = first_divergence(case, run=fake_run)
    assert row["result"] == "diverges"
    assert row["last_stable"] < 333 <= row["first_diverged"]
    assert row["first_diverged"] - row["last_stable"] <= 10
    assert row["diverged_at_m"] == 12.0
    stable = first_divergence(case, run=lambda spec: {"status": "ok"})
    assert stable["result"] == "stable" and stable["last_stable"] == 700


def test_report_from_small_sweeps(tmp_path: Path) -> None:
    from orchestrator.report import write_report

    sweeps = tmp_path / "sweeps"
    fig7 = small_sweep({"run.em_model": ["linear", "nonlinear"]}, keep_timeseries=True)
    fig9 = small_sweep(
        {"guideway.deflection_ratio": [2000, 3000], "run.em_model": ["linear", "nonlinear"], "run.speed_kmh": [200, 300]}
    )
    for name, data in (("fig7", fig7), ("fig9", fig9)):
        run_sweep(load(data, tmp_path, name), sweeps / name, ENGINE, executor=SerialExecutor(), progress=False)
    report = write_report(sweeps, tmp_path / "report")
    text = report.read_text()
    assert (tmp_path / "report" / "fig7.png").stat().st_size > 10_000
    assert (tmp_path / "report" / "fig9.png").stat().st_size > 10_000
    assert "nonlinear / linear peak voltage =" in text
    assert "ratio-3000 peak below ratio-2000 peak" in text
    assert "no data" in text  # Figs. 10/11 and the stability study were not run


def test_allow_beyond_guideway_at_its_default_leaves_the_fingerprint_as_before() -> None:
    """The key only decides whether a run is allowed: adding it kept earlier sweep results valid."""
    from orchestrator.sweep import make_spec

    base = Scenario.from_dict({"run": SHORT_RUN, "guideway": SHORT_GUIDEWAY})
    spec = make_spec(base, {"run.speed_kmh": 300.0}, ENGINE, False)
    without = dict(
        spec.scenario_values, run={k: v for k, v in spec.scenario_values["run"].items() if k != "allow_beyond_guideway"}
    )
    assert "allow_beyond_guideway" in spec.scenario_values["run"]
    assert spec.fingerprint == dataclasses.replace(spec, scenario_values=without).fingerprint
    allowed = make_spec(base, {"run.speed_kmh": 300.0, "run.allow_beyond_guideway": True}, ENGINE, False)
    assert allowed.fingerprint != spec.fingerprint
