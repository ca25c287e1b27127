"""Stress test of process exit: many co-simulations per process, many processes (issue 13 item 8).

Run by hand, not in CI (a full run takes tens of minutes on two cores)::

    python bench/stress_exit.py [--processes 40] [--runs 40] [--workers 2] [--fmu-dir DIR]

Each child process runs ``--runs`` short co-simulations (scenarios/quick_100m.toml cut to a
few metres, every other one with a rollback corrector pass) and exits normally. The children
are spread over four configurations: numba on and off (``MAGLEV_JIT=0``) times kept unpack
folders (every run loads the same FMU binaries, as ``maglev`` does) and temporary ones (every
run copies the FMUs to a new folder, so every run loads new copies of the binaries, as a host
that unpacks to a fresh temporary folder does). A child that ends with a signal or a glibc
heap message (``corrupted``, ``free():``, ``double free``) counts as an abort at exit; its
results were all out before, so only the exit is at stake.

Prints one line per configuration: processes, clean exits, aborts (SIGABRT), crashes (SIGSEGV),
other failures, and the first heap message seen.
"""

from __future__ import annotations

import argparse
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SCENARIO = ROOT / "scenarios" / "quick_100m.toml"
HEAP_MESSAGES = ("corrupted", "free():", "double free", "malloc():", "munmap_chunk")
CONFIGS = [(jit, unpack) for jit in ("1", "0") for unpack in ("kept", "temp")]


def child(runs: int, unpack: str, fmu_dir: Path | None, length_m: float) -> int:
    """Run ``runs`` short co-simulations in this process; print one line when all are out."""
    sys.path.insert(0, str(ROOT))
    from fmus.build import CORE_FMUS, ensure_fmus
    from orchestrator.master import run_cosim
    from orchestrator.scenario import load_scenario
    from orchestrator.system import system_for_scenario

    scenario = load_scenario(SCENARIO)
    scenario = scenario.with_values(run={"run_length_m": length_m})
    built = ensure_fmus(fmu_dir, CORE_FMUS)
    for k in range(runs):
        if unpack == "temp":
            folder = Path(tempfile.mkdtemp(prefix="maglev-stress-"))
            for path in built.values():
                shutil.copy2(path, folder / path.name)  # same time stamps: not rebuilt
            system = system_for_scenario(scenario, folder)
        else:
            folder, system = None, system_for_scenario(scenario, fmu_dir)
        result = run_cosim(scenario, progress=False, system=system, iterations=k % 2)
        if result.divergence is not None:
            print(f"run {k} diverged: {result.divergence}", file=sys.stderr)
            return 1
        if folder is not None:
            shutil.rmtree(folder, ignore_errors=True)  # the binaries stay loaded, as in fmpy
    print(f"all {runs} runs done", flush=True)
    return 0


def run_child(jit: str, unpack: str, runs: int, fmu_dir: Path | None, length_m: float) -> tuple[int, str, str]:
    env = dict(os.environ, MAGLEV_JIT=jit)
    cmd = [sys.executable, str(Path(__file__).resolve()), "--child", "--runs", str(runs), "--unpack", unpack]
    cmd += ["--length-m", str(length_m)]
    if fmu_dir is not None:
        cmd += ["--fmu-dir", str(fmu_dir)]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=3600)
    return proc.returncode, proc.stdout, proc.stderr


def classify(rc: int, out: str, err: str) -> str:
    if "runs done" not in out:
        return "other"  # failed before its results were out
    if rc == -signal.SIGABRT or (rc != 0 and any(m in err for m in HEAP_MESSAGES)):
        return "abort"
    if rc == -signal.SIGSEGV:
        return "segv"
    return "clean" if rc == 0 else "other"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--processes", type=int, default=40, help="child processes in all (spread over 4 configurations)")
    parser.add_argument("--runs", type=int, default=40, help="co-simulations per child")
    parser.add_argument("--workers", type=int, default=2, help="children at once")
    parser.add_argument("--length-m", type=float, default=3.0, help="run length of each co-simulation (m)")
    parser.add_argument("--fmu-dir", type=Path, help="FMU folder (default: the project's build/fmus)")
    parser.add_argument("--only", choices=[f"jit{j}-{u}" for j, u in CONFIGS], nargs="+", help="only these configurations")
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--unpack", choices=["kept", "temp"], default="kept", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.child:
        return child(args.runs, args.unpack, args.fmu_dir, args.length_m)

    configs = [c for c in CONFIGS if not args.only or f"jit{c[0]}-{c[1]}" in args.only]
    jobs = [configs[i % len(configs)] for i in range(args.processes)]
    t0 = time.perf_counter()
    with ThreadPoolExecutor(args.workers) as pool:
        results = list(pool.map(lambda c: (c, run_child(*c, args.runs, args.fmu_dir, args.length_m)), jobs))
    print(f"{args.processes} processes x {args.runs} runs of {args.length_m} m in {time.perf_counter() - t0:.0f} s")
    print(f"{'configuration':26s} {'processes':>9s} {'clean':>6s} {'abort':>6s} {'segv':>5s} {'other':>6s}  first message")
    total_bad = 0
    for jit, unpack in configs:
        mine = [r for c, r in results if c == (jit, unpack)]
        kinds = [classify(*r) for r in mine]
        counts = {k: kinds.count(k) for k in ("clean", "abort", "segv", "other")}
        total_bad += len(mine) - counts["clean"]
        first = next((line for _, _, err in mine for line in err.splitlines() if any(m in line for m in HEAP_MESSAGES)), "")
        if not first:
            first = next(
                (err.strip().splitlines()[-1] for (rc, _, err), k in zip(mine, kinds) if k == "other" and err.strip()), ""
            )
        name = f"MAGLEV_JIT={jit}, {unpack} unpack"
        numbers = f"{len(mine):9d} {counts['clean']:6d} {counts['abort']:6d} {counts['segv']:5d} {counts['other']:6d}"
        print(f"{name:26s} {numbers}  {first[:60]}")
    return 1 if total_bad else 0


if __name__ == "__main__":
    sys.exit(main())
