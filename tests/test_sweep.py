"""Sweeps: file validation, grid expansion, resumable execution, the CSV table, stability bisection."""

from __future__ import annotations

import csv
import dataclasses
import os
import re
import signal
import subprocess
import sys
import time
from concurrent.futures import Future
from concurrent.futures.process import BrokenProcessPool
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


# --- issue 21: workers that end with their parent, lost workers, long ids, empty grids ----------
def child_pids(pid: int) -> set[int]:
    """The processes whose parent is ``pid`` (Linux /proc)."""
    children = set()
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            children.add(int(stat.parent.name))
    return children


def alive(pids: set[int]) -> set[int]:
    return {p for p in pids if Path(f"/proc/{p}").exists() and "Z" not in Path(f"/proc/{p}/stat").read_text().split()[2]}


def wait_until_gone(pids: set[int], timeout_s: float) -> set[int]:
    deadline = time.monotonic() + timeout_s
    while alive(pids) and time.monotonic() < deadline:
        time.sleep(0.1)
    return alive(pids)


# a parent with a pool of 2 workers, each in a 120 s task: it prints "ready" once both run theirs
POOL_PARENT = """
import sys, time
from orchestrator.interrupt import Terminated, terminate_as_interrupt
from orchestrator.sweep.executors import WorkerPool, execute_runs
pool = WorkerPool(2)
def report_when_started():
    for _ in range(2):
        pool._started_tasks.get()  # each worker says so when it starts a task
    print("ready", flush=True)
import threading
threading.Thread(target=report_when_started, daemon=True).start()
try:
    with terminate_as_interrupt():
        execute_runs([120.0, 120.0], pool, lambda item, outcome: None, task=time.sleep, cost=lambda item: 0.0)
except Terminated:
    sys.exit(143)
"""


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="needs Linux /proc to find the workers")
@pytest.mark.parametrize("how", [signal.SIGKILL, signal.SIGTERM])
def test_pool_workers_end_with_their_parent_however_it_ends(how: signal.Signals) -> None:
    parent = subprocess.Popen([sys.executable, "-c", POOL_PARENT], stdout=subprocess.PIPE, text=True, cwd=REPO)
    try:
        assert parent.stdout.readline().strip() == "ready"
        children = child_pids(parent.pid)  # the two workers and multiprocessing's resource tracker
        assert len(children) == 3
        started = time.monotonic()
        parent.send_signal(how)
        assert parent.wait(timeout=60) == (143 if how == signal.SIGTERM else -signal.SIGKILL)
        assert wait_until_gone(children, timeout_s=20.0) == set()  # not the 120 s of their tasks
        assert time.monotonic() - started < 30.0
    finally:
        parent.kill()
        parent.wait()


@dataclasses.dataclass(frozen=True)
class PoolItem:
    run_id: str
    marker: str  # "slow" creates this file once it runs; "dies" waits for it, then kills its worker
    order: int


def sleep_or_die(item: PoolItem) -> str:
    """A task for the pool tests: "quick" returns, "slow" sleeps, "dies" ends its worker."""
    if item.run_id == "slow":
        Path(item.marker).touch()
        time.sleep(60.0)
    elif item.run_id == "dies":
        deadline = time.monotonic() + 60.0
        while not Path(item.marker).exists() and time.monotonic() < deadline:
            time.sleep(0.05)
        os.kill(os.getpid(), signal.SIGKILL)
    return item.run_id


def test_a_lost_worker_names_its_run_and_the_runs_lost_with_it(tmp_path: Path) -> None:
    from orchestrator.sweep import WorkerLost, WorkerPool, execute_runs

    marker = str(tmp_path / "slow-started")
    items = [PoolItem("quick", marker, 3), PoolItem("dies", marker, 2), PoolItem("slow", marker, 1)]
    done: list[str] = []
    pool = WorkerPool(2)
    started = time.monotonic()
    try:
        with pytest.raises(WorkerLost) as lost:
            execute_runs(items, pool, lambda item, outcome: done.append(outcome), task=sleep_or_die, cost=lambda i: i.order)
    finally:
        pool.shutdown(wait=True, cancel_futures=True)
    assert done == ["quick"] and lost.value.lost == ["dies", "slow"]
    assert re.fullmatch(
        r"a worker process ended abruptly \(pid \d+, killed by SIGKILL: by hand, or by the system when memory ran out\) "
        r"while running dies; the pool stopped with it, and slow \(in the other workers\) was lost too",
        str(lost.value),
    ), str(lost.value)
    assert time.monotonic() - started < 50.0  # "slow" was stopped, not waited for


class BrokenAfter(SerialExecutor):
    """Runs ``n`` tasks, then hands back the futures of a pool that broke."""

    def __init__(self, n: int) -> None:
        self.left = n

    def submit(self, fn, /, *args, **kwargs) -> Future:
        if self.left == 0:
            future: Future = Future()
            future.set_exception(BrokenProcessPool("A process in the process pool was terminated abruptly"))
            return future
        self.left -= 1
        return super().submit(fn, *args, **kwargs)


def test_a_sweep_that_lost_a_worker_says_what_is_kept_and_that_a_rerun_resumes(tmp_path: Path) -> None:
    from orchestrator.sweep import WorkerLost

    sweep = load(small_sweep({"run.em_model": ["linear", "nonlinear"], "run.speed_kmh": [250, 300]}), tmp_path)
    out = tmp_path / "out"
    with pytest.raises(WorkerLost) as lost:
        run_sweep(sweep, out, ENGINE, executor=BrokenAfter(2), progress=False)
    assert str(lost.value) == (
        f"sweep small: a worker process ended abruptly; the pool stopped; the 2 runs done are kept in {out}/ (runs/, "
        "sweep.csv): running the sweep again resumes with the 2 others"
    )
    assert sorted(r["status"] for r in read_csv(out / "sweep.csv")) == ["missing", "missing", "ok", "ok"]


def test_long_run_ids_are_shortened_before_any_work_and_still_resume(tmp_path: Path) -> None:
    profile = REPO / "fmus" / "guideway" / "profiles" / "kimm02_synthetic.csv"
    names = []
    for letter in "ab":  # two profiles, each at a path far longer than a file name may be
        name = f"{letter * 200}/{'p' * 200}.csv"
        (tmp_path / name).parent.mkdir()
        (tmp_path / name).write_bytes(profile.read_bytes())
        names.append(name)
    data = small_sweep({"irregularity.file": names})
    data["scenario"]["irregularity"] = {"profile": None}
    sweep = load(data, tmp_path)
    specs = expand_runs(sweep, ENGINE)
    ids = [s.run_id for s in specs]
    assert ids[0].startswith("file-aaaa") and ids[1].startswith("file-bbbb") and all(len(i) <= 120 for i in ids)
    out = tmp_path / "out"
    run_sweep(sweep, out, ENGINE, executor=SerialExecutor(), progress=False)
    assert sorted(r["status"] for r in read_csv(out / "sweep.csv")) == ["ok", "ok"]
    before = summary_mtimes(out)
    run_sweep(sweep, out, ENGINE, executor=SerialExecutor(), progress=False)
    assert summary_mtimes(out) == before and set(before) == set(ids)  # the same ids: nothing ran again


@pytest.mark.parametrize("grid", [{}, None])
def test_a_sweep_with_nothing_to_vary_is_refused(tmp_path: Path, grid: dict | None) -> None:
    data = small_sweep(grid or {})
    if grid is None:
        del data["grid"]
    with pytest.raises(ScenarioError, match=r"no \[grid\] or \[zip\] keys, nothing to vary.*maglev run"):
        expand_runs(load(data, tmp_path), ENGINE)


def test_stability_says_when_the_key_on_the_grid_is_the_default_one(tmp_path: Path) -> None:
    from orchestrator.sweep import stability_cases

    sweep = load(small_sweep({"run.speed_kmh": [100, 200]}), tmp_path, name="st")
    with pytest.raises(ScenarioError, match=r"key = 'run.speed_kmh' \(the default key: st gives no \[bisect\] key\) is also"):
        stability_cases(sweep, ENGINE, tmp_path)
    explicit = load(small_sweep({"run.speed_kmh": [100, 200]}, bisect={"key": "run.speed_kmh"}), tmp_path, name="st")
    with pytest.raises(ScenarioError) as info:
        stability_cases(explicit, ENGINE, tmp_path)
    assert "default" not in str(info.value)


@pytest.mark.parametrize(
    ("bisect", "words"),
    [
        ({"key": 5}, ["[bisect] key = 5", "'section.key' string"]),
        ({"high": float("inf")}, ["high = inf", "finite number"]),
        ({"low": 1.0, "high": 1e300}, ["a scan of", "at most 1000"]),
        ({"tolerance": 1e-9}, ["tolerance = 1e-09", "more than 20 halvings"]),
        ({"high": 5000.0}, ["speed_kmh = 5000.0"]),  # the end of the scan is checked before any run
    ],
)
def test_bad_bisect_tables_are_refused_naming_the_key(tmp_path: Path, bisect: dict, words: list[str]) -> None:
    from orchestrator.sweep import stability_cases

    sweep = load(small_sweep({"vehicle.z0_mm": [8.0]}, bisect=bisect), tmp_path)
    with pytest.raises(ScenarioError) as info:
        stability_cases(sweep, ENGINE, tmp_path)
    assert all(w in str(info.value) for w in words), str(info.value)


def test_a_fine_bisection_ends_and_keeps_its_bracket() -> None:
    """A tolerance below the 3 decimals of the middle values: more decimals, the bisection ends."""

    def fake_run(spec):
        return {"status": "diverged" if spec.parameters["irregularity.scale"] >= 1.23456 else "ok"}

    base = Scenario.from_dict({"run": dict(SHORT_RUN), "guideway": dict(SHORT_GUIDEWAY)})
    settings = BisectSettings("irregularity.scale", 0.5, 2.0, 0.5, 1e-4)
    row = first_divergence(StabilityCase("c", {}, base.to_dict(), "s", str(REPO), ENGINE, settings, ""), run=fake_run)
    assert row["result"] == "diverges" and row["last_stable"] < 1.23456 <= row["first_diverged"]
    assert row["first_diverged"] - row["last_stable"] <= 1e-4


def test_a_full_disk_during_a_sweep_names_the_file_and_says_a_rerun_resumes(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import errno

    from orchestrator import files

    sweep = load(small_sweep({"run.speed_kmh": [250, 300]}), tmp_path)
    out = tmp_path / "out"
    real, written = files._write_new_file, []

    def full_after_the_first_run(path: Path, data: bytes) -> None:
        if "summary.json" in path.name and written:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        real(path, data)
        written.extend(["summary"] if "summary.json" in path.name else [])

    monkeypatch.setattr(files, "_write_new_file", full_after_the_first_run)
    with pytest.raises(files.WriteError) as full:
        run_sweep(sweep, out, ENGINE, executor=SerialExecutor(), progress=False)
    second = out / "runs" / "speed_kmh-300"  # the slower, costlier run goes first
    assert str(full.value) == (
        f"cannot write summary.json in {second}/ (No space left on device); nothing of the new files was put in: "
        f"{second}/ holds what it held before; runs done before: 1, kept in {out}/runs/; running the sweep again resumes"
    )
    monkeypatch.undo()  # space again: the rerun does the one run that is missing
    run_sweep(sweep, out, ENGINE, executor=SerialExecutor(), progress=False)
    assert sorted(r["status"] for r in read_csv(out / "sweep.csv")) == ["ok", "ok"]


def test_a_run_whose_paths_would_be_too_long_is_refused_before_any_run(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from orchestrator.sweep import store

    out = tmp_path / "out"
    limits = {"PC_NAME_MAX": 255, "PC_PATH_MAX": len(str(out.resolve())) + 40}  # a file system with short paths
    monkeypatch.setattr(store.os, "pathconf", lambda path, name: limits[name])
    monkeypatch.setattr(engines, "run", lambda *a, **k: pytest.fail("a run started"))
    sweep = load(small_sweep({"run.speed_kmh": [250, 300]}), tmp_path)
    with pytest.raises(ScenarioError, match=r"the files of run speed_kmh-250 would have paths of \d+ bytes; this file system"):
        run_sweep(sweep, out, ENGINE, executor=SerialExecutor(), progress=False)
    assert not (out / "runs").exists()
