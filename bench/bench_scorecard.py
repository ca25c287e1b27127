"""Wall time of the scorecard's suite for one controller at a time (orchestrator/controllers/scorecard.py).

    python bench/bench_scorecard.py                          # UTM-01, then the PID, on 2 workers
    python bench/bench_scorecard.py --fmus build/mine/MaglevExamplePdController.fmu

Prints per controller: the wall time of its suite, the CPU time of the worker processes
(user + system; on an otherwise idle machine wall ~ CPU / workers), the sum of its runs'
wall times, and the load average before and after (the machine may be shared: say so).
"""

from __future__ import annotations

import argparse
import os
import resource
import time

from orchestrator.controllers.scorecard import run_scorecard


def children_cpu_s() -> float:
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--builtin", nargs="*", default=["utm01", "pid"], help="our controllers to time (default both)")
    parser.add_argument("--fmus", nargs="*", default=[], help="controller FMUs to time")
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args()
    entries = [((name,), []) for name in args.builtin] + [((), [fmu]) for fmu in args.fmus]
    print(f"{'controller':28s} {'wall [s]':>9s} {'CPU [s]':>8s} {'runs [s]':>9s}  load average before -> after")
    for builtin, fmus in entries:
        load0, cpu0, t0 = os.getloadavg()[0], children_cpu_s(), time.perf_counter()
        card = run_scorecard(fmus, builtin=builtin, workers=args.workers)
        wall, cpu, load1 = time.perf_counter() - t0, children_cpu_s() - cpu0, os.getloadavg()[0]
        name = card.contenders[0].name
        print(f"{name:28s} {wall:9.1f} {cpu:8.1f} {card.suite_run_time_s[name]:9.1f}  {load0:.2f} -> {load1:.2f}", flush=True)


if __name__ == "__main__":
    main()
