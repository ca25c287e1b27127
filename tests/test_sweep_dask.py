"""``maglev sweep --scheduler ADDRESS``: the runs on a Dask cluster give the local pool's table."""

from __future__ import annotations

import csv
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
