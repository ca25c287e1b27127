"""How an 8-run sweep scales on a Dask cluster: 1 worker process, 2 worker processes, and one
process with 2 threads (what a plain ``dask worker`` starts on a 2-core machine).

A scheduler and the workers are started on this machine (``dask scheduler``, ``dask worker``
with the options of each layout), the compiled kernels and FMUs are made first (``maglev
worker --warm-only``), and the same sweep runs into a fresh folder for each layout. Printed:
the sweep's wall time per layout and its speed-up against 1 worker process in the same run.

    python bench/bench_cluster.py                       # cosim (native FMUs), ~1 min
    python bench/bench_cluster.py --engine monolithic --repeat 2
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

LAYOUTS = {  # name -> dask worker options
    "1 process, 1 thread": ["--nworkers", "1", "--nthreads", "1"],
    "2 processes, 1 thread each": ["--nworkers", "2", "--nthreads", "1"],
    "1 process, 2 threads": ["--nworkers", "1", "--nthreads", "2"],
}
SWEEP = {  # 8 runs of about the same cost
    "scenario": {"run": {"run_length_m": 400.0}, "guideway": {"n_spans": 20, "monitor_span": 10}},
    "grid": {"run.em_model": ["linear", "nonlinear"], "guideway.deflection_ratio": [1000, 2000, 3000, 4000]},
}
BIN = Path(sys.executable).parent


def started(cmd: list[str | Path], **kw) -> subprocess.Popen:
    return subprocess.Popen([str(c) for c in cmd], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, **kw)


def sweep_wall_s(options: list[str], engine: str, folder: Path) -> float:
    """Start a scheduler and workers with ``options``, run the sweep, return its wall time (s)."""
    from distributed import Client

    from orchestrator.sweep import make_executor, run_sweep, sweep_from_dict

    info = folder / "scheduler.json"
    scheduler = started(
        [BIN / "dask", "scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard", "--scheduler-file", info]
    )
    workers = None
    try:
        while not info.is_file():
            time.sleep(0.05)
        address = json.loads(info.read_text())["address"]
        workers = started([BIN / "dask", "worker", address, "--no-dashboard", *options], cwd=folder)
        wanted = int(options[options.index("--nworkers") + 1])
        with Client(address, timeout=30) as client:
            client.wait_for_workers(wanted, timeout=60)
        sweep = sweep_from_dict(SWEEP, name="bench", base_dir=folder)
        executor = make_executor(scheduler=address)
        try:
            started_at = time.perf_counter()
            run_sweep(sweep, folder / "out", engine=engine, executor=executor, progress=False)
            return time.perf_counter() - started_at
        finally:
            executor.shutdown(wait=True)
    finally:
        for process in (workers, scheduler):
            if process is not None:
                process.terminate()
                process.wait(timeout=30)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--engine", default="cosim", help="cosim (default) or monolithic")
    parser.add_argument("--repeat", type=int, default=1, help="runs of each layout (the best is printed)")
    args = parser.parse_args()
    subprocess.run([BIN / "maglev", "worker", "--warm-only", "--engine", args.engine], check=True)
    print(f"8-run sweep, engine {args.engine}, {os.cpu_count()} cores, best of {args.repeat}:")
    baseline = None
    for name, options in LAYOUTS.items():
        times = []
        for _ in range(args.repeat):
            with tempfile.TemporaryDirectory(prefix="bench_cluster_") as tmp:
                times.append(sweep_wall_s(options, args.engine, Path(tmp)))
        best = min(times)
        baseline = baseline or best
        print(f"  {name:28s} {best:6.1f} s   speed-up {baseline / best:4.2f}x")


if __name__ == "__main__":
    main()
