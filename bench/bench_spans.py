"""Cost per step with 30 and 120 spans (issue 7): spans far from the vehicle must be cheap.

Run by hand, not in CI::

    /tmp/venv/bin/python bench/bench_spans.py [--seconds 1.5] [--repeat 3]

Same vehicle and girders as the Fig. 7 case, a short run (the shipped profile covers
1000 m, so the vehicle stays on it; the spans beyond still exist in the state). Prints
the wall time per step of the monolithic RK4 engine and of the co-simulation for 30 and
120 spans, and the ratio 120/30 measured in this run.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from orchestrator.master import run_cosim  # noqa: E402
from orchestrator.monolithic import run_monolithic  # noqa: E402
from orchestrator.scenario import load_scenario  # noqa: E402


def per_step(fn, scenario, repeat: int) -> float:
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        result = fn(scenario, progress=False)
        best = min(best, (time.perf_counter() - t0) / (len(result.time) - 1))
    return best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=1.5, help="simulated time of each run")
    ap.add_argument("--repeat", type=int, default=3, help="runs of each case; the best is reported")
    args = ap.parse_args()
    base = load_scenario(ROOT / "scenarios" / "fig7_kimm02_300kmh.toml")
    length = args.seconds * base.speed_m_s
    cases = {n: base.with_values(run={"run_length_m": length}, guideway={"n_spans": n, "monitor_span": 3}) for n in (30, 120)}
    short = cases[30].with_values(run={"run_length_m": 5.0})
    run_cosim(short, progress=False)  # build the FMUs; load (or compile) their kernels
    run_monolithic(short, progress=False)  # load (or compile) the engine's kernels
    print(f"{length:.0f} m at {base.speed_m_s * 3.6:g} km/h ({args.seconds:g} s), monitored span 3, best of {args.repeat}")
    for name, fn in (("monolithic RK4", run_monolithic), ("co-simulation", run_cosim)):
        cost = {n: per_step(fn, sc, args.repeat) for n, sc in cases.items()}
        print(
            f"  {name:16s} 30 spans {cost[30] * 1e6:7.1f} us/step   120 spans {cost[120] * 1e6:7.1f} us/step"
            f"   ratio 120/30 {cost[120] / cost[30]:5.2f}"
        )


if __name__ == "__main__":
    main()
