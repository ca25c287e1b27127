"""``maglev sweep --scheduler ADDRESS``: the runs on a Dask cluster give the local pool's table."""

from __future__ import annotations

import csv
import dataclasses
import json
import os
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest

from orchestrator.sweep import make_executor, run_sweep, sweep_from_dict

distributed = pytest.importorskip("distributed")
dask = pytest.importorskip("dask")

SWEEP = {
    "scenario": {"run": {"run_length_m": 20.0}, "guideway": {"n_spans": 2, "monitor_span": 1}},
    "grid": {"run.speed_kmh": [150.0, 300.0], "run.em_model": ["linear", "nonlinear"]},
}
WALL = ("wall_time_s", "wall")
DASK = Path(sys.executable).with_name("dask")
# loaded by each worker of the cluster below: this machine's files under MAGLEV_TEST_HIDDEN cannot be opened
HIDE_FOLDER = """
import os, sys
hidden = os.environ["MAGLEV_TEST_HIDDEN"]
def refuse(event, args):
    if event == "open" and isinstance(args[0], str) and os.path.abspath(args[0]).startswith(hidden):
        raise PermissionError(f"hidden from the workers: {args[0]}")
sys.addaudithook(refuse)
"""


def table(path: Path) -> dict[str, dict[str, str]]:
    with path.open() as fh:
        rows = list(csv.DictReader(fh))
    return {r["run_id"]: {k: v for k, v in r.items() if not any(w in k for w in WALL)} for r in rows}


def same(a: str, b: str) -> bool:
    try:
        x, y = float(a), float(b)
    except ValueError:
        return a == b
    return x == y or abs(x - y) <= 1e-12 * max(abs(x), abs(y))


def test_sweep_on_a_dask_cluster_matches_the_local_pool(tmp_path: Path) -> None:
    sweep = sweep_from_dict(SWEEP, name="dask_small", base_dir=tmp_path)
    local = make_executor(2)
    try:
        run_sweep(sweep, tmp_path / "local", engine="monolithic", executor=local, progress=False)
    finally:
        local.shutdown(wait=True)
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        dask = make_executor(scheduler=cluster.scheduler_address)
        try:
            run_sweep(sweep, tmp_path / "dask", engine="monolithic", executor=dask, progress=False)
        finally:
            dask.shutdown(wait=True)
    a, b = table(tmp_path / "local" / "sweep.csv"), table(tmp_path / "dask" / "sweep.csv")
    assert len(a) == 4 and a.keys() == b.keys()
    for run_id, row in a.items():
        assert row.keys() == b[run_id].keys()
        assert row["status"] == "ok"
        for key, value in row.items():
            assert same(value, b[run_id][key]), (run_id, key, value, b[run_id][key])


def test_unreachable_scheduler_is_a_clear_error() -> None:
    from orchestrator.scenario import ScenarioError

    with dask.config.set({"distributed.comm.timeouts.connect": "2s"}), pytest.raises(ScenarioError, match="Dask scheduler"):
        make_executor(scheduler="tcp://127.0.0.1:9")


QUIET = {"stdout": subprocess.DEVNULL, "stderr": subprocess.DEVNULL}


def start_scheduler(folder: Path, **popen) -> tuple[subprocess.Popen, Path]:
    """A ``dask scheduler`` process on a free port of this machine, and the file it writes its address to."""
    info = folder / "scheduler.json"
    command = [DASK, "scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard", "--scheduler-file", info]
    return subprocess.Popen(command, cwd=folder, **QUIET, **popen), info


def scheduler_address(info: Path) -> str:
    """The address in the scheduler's file, once it is written."""
    deadline = time.monotonic() + 60
    while not info.is_file() and time.monotonic() < deadline:
        time.sleep(0.1)
    return json.loads(info.read_text())["address"]


@contextmanager
def web_server() -> Iterator[str]:
    """A web server on a free port of this machine (as the Dask dashboard is): its tcp:// address."""
    import http.server
    import threading

    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), http.server.SimpleHTTPRequestHandler)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    try:
        yield f"tcp://127.0.0.1:{server.server_port}"
    finally:
        server.shutdown()


def kill_after_first_run(out: Path, process: subprocess.Popen) -> None:
    """``kill -9`` of ``process`` once the first run of the sweep into ``out`` is stored (in a thread)."""
    import threading

    def kill() -> None:
        deadline = time.monotonic() + 120
        while not list(out.glob("runs/*/summary.json")) and time.monotonic() < deadline:
            time.sleep(0.02)
        process.kill()

    threading.Thread(target=kill, daemon=True).start()


@contextmanager
def started_cluster(tmp_path: Path, workers: int = 2) -> Iterator[tuple[str, Path, list[subprocess.Popen]]]:
    """A scheduler and ``workers`` worker processes, each in its own working folder and HOME,
    from which the client's folder ``tmp_path / "client"`` cannot be read: ``(address, client
    folder, [scheduler process, worker processes])``."""
    client = tmp_path / "client"
    client.mkdir()
    (tmp_path / "hide.py").write_text(HIDE_FOLDER)
    started: list[subprocess.Popen] = []
    try:
        scheduler, info = start_scheduler(tmp_path)
        started.append(scheduler)
        for n in range(1, workers + 1):
            home = tmp_path / f"worker{n}"
            home.mkdir()
            env = {**os.environ, "HOME": str(home), "MAGLEV_TEST_HIDDEN": str(client), "MAGLEV_SENT_FILES": str(home / "sent")}
            # this machine's compiled kernels (a cold worker compiles them first, for a minute)
            env["XDG_CACHE_HOME"] = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
            worker = [DASK, "worker", "--scheduler-file", info, "--nthreads", "1", "--no-nanny", "--no-dashboard"]
            started.append(subprocess.Popen([*worker, "--preload", tmp_path / "hide.py"], cwd=home, env=env, **QUIET))
        address = scheduler_address(info)
        with distributed.Client(address, timeout=30) as c:
            c.wait_for_workers(workers, timeout=60)
        yield address, client, started
    finally:
        for process in started:  # single processes (no nanny): nothing is left behind by a kill
            process.kill()
            process.wait(timeout=30)


@pytest.fixture(scope="module")
def cluster_without_the_client_files(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[str, Path]]:
    """:func:`started_cluster` for the tests of this module: ``(address, client folder)``."""
    with started_cluster(tmp_path_factory.mktemp("cluster")) as (address, client, _):
        yield address, client


def test_a_profile_file_and_a_users_fmu_travel_with_the_runs(cluster_without_the_client_files, tmp_path: Path) -> None:
    """Workers that cannot read the client's files run a sweep over a profile CSV and a user's
    controller FMU (sent by content, cached once per worker under its sha256), with the table
    of the local run; the fingerprint follows the files' content, not their path."""
    from orchestrator.sweep.definition import make_spec

    address, client = cluster_without_the_client_files
    fmu = _example_fmu(client)
    x = [0.0, 10.0, 20.0, 30.0, 40.0, 50.0]
    (client / "profile.csv").write_text("x_m,z_r_mm\n" + "".join(f"{v},{0.5 * (i % 2)}\n" for i, v in enumerate(x)))
    data = {
        "engine": "cosim",
        "scenario": {
            "run": {"run_length_m": 20.0},
            "guideway": {"n_spans": 2, "monitor_span": 1},
            "irregularity": {"file": "profile.csv"},
            "cosim": {"controller_fmu": fmu.name},
        },
        "grid": {"run.speed_kmh": [150.0, 300.0]},
    }
    sweep = sweep_from_dict(data, name="sent_files", base_dir=client)
    run_sweep(sweep, tmp_path / "local", executor=make_executor(1), progress=False)
    cluster = make_executor(scheduler=address)
    try:
        run_sweep(sweep, tmp_path / "dask", executor=cluster, progress=False)
    finally:
        cluster.shutdown(wait=True)
    a, b = table(tmp_path / "local" / "sweep.csv"), table(tmp_path / "dask" / "sweep.csv")
    assert [row["status"] for row in b.values()] == ["ok", "ok"], b
    for run_id, row in a.items():
        for key, value in row.items():
            assert same(value, b[run_id][key]), (run_id, key, value, b[run_id][key])
    cached = {p.name for p in client.parent.glob("worker*/sent/*/*") if not p.name.startswith(".")}
    assert cached == {"profile.csv", fmu.name}
    # a copy of the files elsewhere is the same run; another content is another run
    spec = make_spec(sweep.base, {"run.speed_kmh": 150.0}, "cosim", False)
    copy = tmp_path / "copy"
    copy.mkdir()
    for name in ("profile.csv", fmu.name):
        (copy / name).write_bytes((client / name).read_bytes())
    moved = dataclasses.replace(spec, base_dir=str(copy))
    assert moved.fingerprint == spec.fingerprint
    (copy / "profile.csv").write_text((client / "profile.csv").read_text().replace("0.5", "0.25"))
    assert moved.fingerprint != spec.fingerprint


def test_the_task_sent_with_every_run_holds_each_file_once(tmp_path: Path) -> None:
    """Dask sends the task with each run: a file that 20 runs name is in it once, not 20 times."""
    import pickle

    from orchestrator.sweep import expand_runs
    from orchestrator.sweep.runner import execute_run
    from orchestrator.sweep.sent_files import with_sent_files

    (tmp_path / "profile.csv").write_text("x_m,z_r_mm\n" + "".join(f"{i},{0.001 * i:.6f}\n" for i in range(10000)))
    size = (tmp_path / "profile.csv").stat().st_size
    data = {
        "scenario": {**SWEEP["scenario"], "irregularity": {"file": "profile.csv"}},
        "grid": {"run.speed_kmh": [100.0 + 10 * n for n in range(20)]},
    }
    specs = expand_runs(sweep_from_dict(data, name="one_file", base_dir=tmp_path), "monolithic")
    task = with_sent_files(execute_run, specs)
    assert len(specs) == 20 and size < len(pickle.dumps(task)) < 1.5 * size


def _example_fmu(folder: Path) -> Path:
    from orchestrator.cli import EXIT_OK, main

    example = Path(__file__).resolve().parents[1] / "examples" / "controller_fmu" / "maglev_example_pd_controller.py"
    assert main(["controller", "build", str(example), "--out", str(folder)]) == EXIT_OK
    return folder / "MaglevExamplePdController.fmu"


def test_a_stability_study_on_a_cluster_writes_every_file_on_the_client(cluster_without_the_client_files, tmp_path: Path) -> None:
    """Workers that cannot read the client's folder: the study's runs/ is the local one, run by
    run, and a second study reuses every run (none is computed again)."""
    from orchestrator.sweep import run_stability

    address, client = cluster_without_the_client_files
    data = {
        "scenario": {"run": {"run_length_m": 20.0}, "guideway": {"n_spans": 2, "monitor_span": 1}},
        "grid": {"run.em_model": ["linear", "nonlinear"]},
        "bisect": {"low": 100.0, "high": 500.0, "scan_step": 200.0, "tolerance": 100.0},
    }
    sweep = sweep_from_dict(data, name="study", base_dir=client)
    local_rows = run_stability(sweep, tmp_path / "local", engine="monolithic", executor=make_executor(1), progress=False)
    out = client / "study"  # hidden from the workers
    for attempt in (1, 2):
        cluster = make_executor(scheduler=address)
        try:
            rows = run_stability(sweep, out, engine="monolithic", executor=cluster, progress=False)
        finally:
            cluster.shutdown(wait=True)
        if attempt == 1:
            written = {p: p.stat().st_mtime_ns for p in out.glob("runs/*/summary.json")}
    assert [r["result"] for r in rows] == [r["result"] for r in local_rows]
    assert [r["last_stable"] for r in rows] == [r["last_stable"] for r in local_rows]
    local_runs = {p.parent.name: json.loads(p.read_text()) for p in (tmp_path / "local").glob("runs/*/summary.json")}
    cluster_runs = {p.parent.name: json.loads(p.read_text()) for p in out.glob("runs/*/summary.json")}
    assert len(local_runs) >= 4 and cluster_runs.keys() == local_runs.keys()
    for run_id, summary in local_runs.items():
        for key, value in summary.items():
            if "wall" not in key:
                assert cluster_runs[run_id][key] == value, (run_id, key)
    assert {p: p.stat().st_mtime_ns for p in out.glob("runs/*/summary.json")} == written  # the second study ran nothing


OTHER_CODE = """
from orchestrator import code_version
code_version.code_digest = lambda: "0123456789abcdef"  # as if a constant of the model had been changed
"""


def test_a_worker_running_other_code_is_refused_naming_both(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A worker whose sources differ is refused before anything runs; every run records the code
    that computed it and the host, and the fingerprint follows the code."""
    from fmpy import read_model_description

    from orchestrator import code_version
    from orchestrator.sweep.dask_cluster import OtherCode
    from orchestrator.sweep.definition import make_spec
    from orchestrator.system import ensure_kind

    (tmp_path / "other_code.py").write_text(OTHER_CODE)
    ours = code_version.code_identity()
    options = {"threads_per_worker": 1, "processes": True, "dashboard_address": None}
    with distributed.LocalCluster(n_workers=1, preload=[str(tmp_path / "other_code.py")], **options) as cluster:
        with pytest.raises(OtherCode) as refused:
            make_executor(scheduler=cluster.scheduler_address)
    message = str(refused.value)
    assert "code digest 0123456789abcdef" in message and f"code digest {ours['code_digest']}" in message
    assert ours["version"] in message
    sweep = sweep_from_dict(SWEEP, name="recorded", base_dir=tmp_path)
    run_sweep(sweep, tmp_path / "out", engine="monolithic", executor=make_executor(1), progress=False)
    summaries = [json.loads(p.read_text()) for p in (tmp_path / "out").glob("runs/*/summary.json")]
    assert len(summaries) == 4 and all(s["computed_by"] == ours for s in summaries)
    # a co-simulation records the GUIDs of the FMUs it ran
    cosim = sweep_from_dict({**SWEEP, "grid": {"run.speed_kmh": [150.0]}}, name="recorded_fmus", base_dir=tmp_path)
    run_sweep(cosim, tmp_path / "cosim", engine="cosim", executor=make_executor(1), progress=False)
    [summary] = [json.loads(p.read_text()) for p in (tmp_path / "cosim").glob("runs/*/summary.json")]
    guids = summary["computed_by"].pop("fmu_guids")
    assert summary["computed_by"] == ours
    for unit, path in ensure_kind("native", None, ("vehicle", "guideway", "controller")).items():
        assert guids[unit] == read_model_description(str(path)).guid, unit
    spec = make_spec(sweep.base, {"run.speed_kmh": 150.0}, "monolithic", False)
    before = spec.fingerprint
    monkeypatch.setattr(code_version, "code_digest", lambda: "0123456789abcdef")
    assert spec.fingerprint != before


def test_an_address_that_is_not_a_dask_scheduler_exits_2_at_once(tmp_path: Path, capsys, monkeypatch: pytest.MonkeyPatch) -> None:
    """A web server (the dashboard port, a typo away) is told apart in seconds, not waited on forever."""
    from orchestrator.cli import main
    from orchestrator.sweep import dask_cluster

    monkeypatch.setattr(dask_cluster, "SCHEDULER_FIRST_BYTES_S", 1.0)

    (tmp_path / "small.toml").write_text('[grid]\n"run.speed_kmh" = [150.0, 300.0]\n')
    started = time.monotonic()
    with web_server() as address:
        code = main(["sweep", str(tmp_path / "small.toml"), "--scheduler", address, "--quiet"])
    err = capsys.readouterr().err
    assert code == 2 and "not as a Dask scheduler" in err and "it sent nothing in 1 s" in err, err
    assert time.monotonic() - started < 10


def test_a_scheduler_without_workers_is_said_after_a_short_wait() -> None:
    from orchestrator.scenario import ScenarioError

    with distributed.LocalCluster(n_workers=0, processes=False, dashboard_address=None) as cluster:
        started = time.monotonic()
        with pytest.raises(ScenarioError, match="no workers .waited 1 s.; nothing was run.*maglev worker .*--wait-for-workers"):
            make_executor(scheduler=cluster.scheduler_address, wait_for_workers=1.0)
        assert time.monotonic() - started < 10


def test_waiting_for_workers_as_the_user_chose(monkeypatch: pytest.MonkeyPatch) -> None:
    """After the short wait the user is told and the wait goes on as chosen: it ends with an
    error when no worker came, or goes on with the sweep when one joins (``forever``); a
    worker of several threads is named."""
    import math
    import threading

    from orchestrator.scenario import ScenarioError
    from orchestrator.sweep import dask_cluster

    monkeypatch.setattr(dask_cluster, "NO_WORKERS_WAIT_S", 1.0)
    said: list[str] = []
    with distributed.LocalCluster(n_workers=0, threads_per_worker=2, processes=False, dashboard_address=None) as cluster:
        with pytest.raises(ScenarioError, match="got no worker in 3 s; nothing was run"):
            dask_cluster.DaskExecutor(cluster.scheduler_address, 3.0, say=said.append)
        assert len(said) == 1 and "has no workers yet; waiting up to 2 s more" in said[0], said
        said.clear()
        threading.Timer(3.0, lambda: cluster.scale(1)).start()
        executor = dask_cluster.DaskExecutor(cluster.scheduler_address, math.inf, say=said.append)
        try:
            assert executor.submit(sum, [1, 2]).result(timeout=30) == 3
        finally:
            executor.shutdown()
        assert "has no workers yet; waiting until one joins (--wait-for-workers" in said[0], said
        # the worker that joined is one process of two threads: said too
        assert len(said) == 2 and "several threads in one process" in said[1] and "maglev worker" in said[1], said


def test_a_scheduler_lost_mid_sweep_says_what_was_done_and_a_rerun_resumes(tmp_path: Path) -> None:
    from orchestrator.sweep import WorkerLost

    data = {**SWEEP, "grid": {"run.speed_kmh": [100.0, 150.0, 200.0, 250.0, 300.0, 350.0]}}
    with started_cluster(tmp_path, workers=1) as (address, client, processes):
        sweep = sweep_from_dict(data, name="lost", base_dir=client)
        out = tmp_path / "out"
        kill_after_first_run(out, processes[0])  # the scheduler
        cluster = make_executor(scheduler=address)
        with pytest.raises(WorkerLost) as lost:
            try:
                run_sweep(sweep, out, engine="monolithic", executor=cluster, progress=False)
            finally:
                cluster.shutdown(wait=False)
    done = len(list(out.glob("runs/*/summary.json")))
    message = str(lost.value)
    assert 1 <= done < 6 and "Dask scheduler" in message and "was lost" in message
    assert f"the {done} runs done are kept" in message and "running the sweep again resumes" in message, message
    assert len(lost.value.lost) == 6 - done
    run_sweep(sweep, out, engine="monolithic", executor=make_executor(1), progress=False)  # the rerun does the others
    assert len(list(out.glob("runs/*/summary.json"))) == 6


LONGER = {  # runs of about a second each, so that a worker can be killed in the middle of one
    "scenario": {"run": {"run_length_m": 150.0}, "guideway": {"n_spans": 8, "monitor_span": 4}},
    "grid": {"run.speed_kmh": [150.0, 200.0, 250.0, 300.0, 350.0, 400.0]},
}


def test_a_worker_killed_mid_sweep_the_other_finishes_it(tmp_path: Path) -> None:
    """``kill -9`` of one of two workers in the middle of a sweep: the scheduler gives its run to
    the other, and the table is the local one."""
    with started_cluster(tmp_path, workers=2) as (address, client, processes):
        sweep = sweep_from_dict(LONGER, name="killed", base_dir=client)
        kill_after_first_run(tmp_path / "dask", processes[1])
        cluster = make_executor(scheduler=address)
        try:
            run_sweep(sweep, tmp_path / "dask", engine="monolithic", executor=cluster, progress=False)
        finally:
            cluster.shutdown(wait=True)
        assert processes[1].poll() is not None  # it was killed during the sweep
    run_sweep(sweep, tmp_path / "local", engine="monolithic", executor=make_executor(1), progress=False)
    a, b = table(tmp_path / "local" / "sweep.csv"), table(tmp_path / "dask" / "sweep.csv")
    assert len(b) == 6 and all(row["status"] == "ok" for row in b.values())
    for run_id, row in a.items():
        for key, value in row.items():
            assert same(value, b[run_id][key]), (run_id, key, value, b[run_id][key])


def test_every_worker_lost_mid_sweep_says_what_was_done_and_a_rerun_resumes(tmp_path: Path, capsys) -> None:
    """The only worker killed: after the chosen wait the sweep stops (exit 1) with the runs done,
    kept, and that a rerun resumes; no bar that never moves."""
    from orchestrator.cli import main

    (tmp_path / "sweep.toml").write_text(
        '[scenario.run]\nrun_length_m = 150.0\n[scenario.guideway]\nn_spans = 8\nmonitor_span = 4\n'
        '[grid]\n"run.speed_kmh" = [150.0, 200.0, 250.0, 300.0, 350.0, 400.0]\n'
    )
    out = tmp_path / "out"
    with started_cluster(tmp_path, workers=1) as (address, client, processes):
        kill_after_first_run(out, processes[1])
        started = time.monotonic()
        command = ["sweep", str(tmp_path / "sweep.toml"), "--engine", "monolithic", "--out", str(out), "--quiet"]
        code = main([*command, "--scheduler", address, "--wait-for-workers", "3"])
        took = time.monotonic() - started
    err = capsys.readouterr().err
    done = len(list(out.glob("runs/*/summary.json")))
    assert code == 1 and 1 <= done < 6, (code, done, err)
    assert f"every worker of the Dask scheduler {address} was lost" in err and "none joined for" in err, err
    assert f"the {done} runs done are kept in {out}/" in err and "running the sweep again resumes" in err, err
    assert took < 60, took
    assert main([*command, "--workers", "1"]) == 0  # the rerun does the others
    assert len(list(out.glob("runs/*/summary.json"))) == 6


def test_maglev_worker_starts_one_single_thread_process_per_core_that_runs_a_sweep(tmp_path: Path, capsys) -> None:
    """The one command of docs/studies.md: ``maglev worker ADDRESS --nworkers 2`` makes the
    machine ready, then starts two worker processes of one thread each, which run a sweep."""
    import signal

    from orchestrator.cli import main

    assert main(["worker"]) == 2 and "the scheduler's address is missing" in capsys.readouterr().err
    with web_server() as web:  # a web server (the dashboard port) is refused before any worker starts
        assert main(["worker", web, "--warm-only"]) == 0  # warming needs no address
        assert main(["worker", web]) == 2
    assert "not as a Dask scheduler" in capsys.readouterr().err
    scheduler, info = start_scheduler(tmp_path, start_new_session=True)
    processes = [scheduler]
    try:
        address = scheduler_address(info)
        maglev = Path(sys.executable).with_name("maglev")
        log = (tmp_path / "worker.log").open("w")
        processes.append(
            subprocess.Popen([maglev, "worker", address, "--nworkers", "2"], stdout=log, stderr=log, start_new_session=True)
        )
        with distributed.Client(address, timeout=30) as c:
            c.wait_for_workers(2, timeout=120)
            assert [w["nthreads"] for w in c.scheduler_info()["workers"].values()] == [1, 1]
        sweep = sweep_from_dict(SWEEP, name="maglev_worker", base_dir=tmp_path)
        cluster = make_executor(scheduler=address)
        try:
            run_sweep(sweep, tmp_path / "out", engine="monolithic", executor=cluster, progress=False)
        finally:
            cluster.shutdown(wait=True)
        assert [r["status"] for r in table(tmp_path / "out" / "sweep.csv").values()] == ["ok"] * 4
        said = (tmp_path / "worker.log").read_text()
        assert "--nworkers 2 --nthreads 1" in said and "monolithic: ready" in said, said
    finally:
        for process in processes:  # the worker's nannies and processes are in its session
            os.killpg(process.pid, signal.SIGKILL)
            process.wait(timeout=30)


CRASHING_RUNS = """
import os
from orchestrator import engines
engines.run = lambda *args, **kwargs: os._exit(1)  # every run ends its worker process (as a crash would)
"""


def test_a_run_that_ends_every_worker_that_takes_it_stops_the_sweep_naming_it(tmp_path: Path) -> None:
    """Dask gives a run whose worker died to another worker, a few times (its nanny restarts
    the worker); a run that ends each of them stops the sweep with its name, not a bare
    ``KilledWorker``, and nothing is stored for it."""
    from orchestrator.sweep import WorkerLost

    (tmp_path / "crash.py").write_text(CRASHING_RUNS)
    sweep = sweep_from_dict({**SWEEP, "grid": {"run.speed_kmh": [150.0]}}, name="crashing", base_dir=tmp_path)
    options = {"threads_per_worker": 1, "processes": True, "dashboard_address": None}
    with dask.config.set({"distributed.scheduler.allowed-failures": 1}):
        with distributed.LocalCluster(n_workers=1, preload=[str(tmp_path / "crash.py")], **options) as cluster:
            executor = make_executor(scheduler=cluster.scheduler_address)
            try:
                with pytest.raises(WorkerLost) as lost:
                    run_sweep(sweep, tmp_path / "out", engine="monolithic", executor=executor, progress=False)
            finally:
                executor.shutdown(wait=False)
    [run_id] = lost.value.lost
    message = str(lost.value)
    assert f"run {run_id} ended each Dask worker that took it" in message and "running the sweep again runs all 1" in message
    assert not list((tmp_path / "out").glob("runs/*/summary.json"))


@pytest.mark.parametrize("given", ["abc", "-1", "nan"])
def test_a_wrong_wait_for_workers_is_refused_naming_it(given: str, capsys) -> None:
    from orchestrator.cli import main

    with pytest.raises(SystemExit) as ended:
        main(["sweep", "x.toml", "--scheduler", "tcp://127.0.0.1:1", "--wait-for-workers", given])
    err = capsys.readouterr().err
    assert ended.value.code == 2 and f"--wait-for-workers: '{given}'" in err and "seconds >= 0, or forever" in err, err


def test_options_that_would_do_nothing_are_refused_naming_them(tmp_path: Path, capsys) -> None:
    """``--workers`` with ``--scheduler`` (the cluster computes) and ``--wait-for-workers``
    without it are refused before anything runs; ``maglev worker --warm-only`` says what it
    does not use."""
    from orchestrator.cli import main

    (tmp_path / "small.toml").write_text('[grid]\n"run.speed_kmh" = [150.0, 300.0]\n')
    sweep = ["sweep", str(tmp_path / "small.toml"), "--out", str(tmp_path / "out"), "--quiet"]
    assert main([*sweep, "--workers", "2", "--scheduler", "tcp://127.0.0.1:1"]) == 2
    assert "--workers 2 with --scheduler" in capsys.readouterr().err
    assert main([*sweep, "--wait-for-workers", "30"]) == 2
    assert "--wait-for-workers 30.0: only with --scheduler" in capsys.readouterr().err
    assert not list((tmp_path / "out").glob("runs/*"))
    assert main(["worker", "tcp://127.0.0.1:1", "--nworkers", "3", "--warm-only"]) == 0
    assert "--warm-only starts no worker: address tcp://127.0.0.1:1, --nworkers 3 not used" in capsys.readouterr().err
