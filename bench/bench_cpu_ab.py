"""CPU time per co-simulation macro step of two checkouts, A/B (issue 11's cost target).

Run by hand, not in CI (timings depend on the machine and its load)::

    git worktree add /tmp/base 8c3c5d5
    .venv/bin/python bench/bench_cpu_ab.py /tmp/base . [--rounds 6] [--length-m 250] [--fmus python]

Each round runs, for each checkout in turn, a fresh process that does a short warm-up run
and then three Gauss-Seidel runs of the Fig. 7 case shortened to ``--length-m`` and prints
the least CPU time (``time.process_time``) per macro step of the three. Alternating the
checkouts spreads slow phases of a shared machine over both; the figure kept per checkout is
the least over all rounds. Prints both and the ratio of the second to the first.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

# the measurement, run in a fresh process inside each checkout (its own modules first)
CHILD = """
import sys, time
sys.path.insert(0, sys.argv[1])
from orchestrator.master import run_cosim
from orchestrator.scenario import load_scenario
sc = load_scenario(sys.argv[1] + "/scenarios/fig7_kimm02_300kmh.toml")
if "fmus" in sc.values["cosim"]:  # a checkout with both kinds of FMUs (older ones have the Python FMUs only)
    sc = sc.with_values(cosim={"fmus": sys.argv[3]})
run_cosim(sc.with_values(run={"run_length_m": 20.0}), progress=False)
sc = sc.with_values(run={"run_length_m": float(sys.argv[2])})
best = float("inf")
for _ in range(3):
    c0 = time.process_time()
    r = run_cosim(sc, progress=False)
    best = min(best, (time.process_time() - c0) / (len(r.time) - 1))
print(best * 1e6)
"""


def cpu_us_per_step(checkout: Path, length_m: float, fmus: str) -> float:
    out = subprocess.run(
        [sys.executable, "-c", CHILD, str(checkout), repr(length_m), fmus],
        capture_output=True,
        text=True,
        check=True,
        cwd=checkout,
    )
    return float(out.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("baseline", type=Path, help="checkout of the baseline commit")
    ap.add_argument("candidate", type=Path, help="checkout to compare with it")
    ap.add_argument("--rounds", type=int, default=6, help="alternating runs of each checkout")
    ap.add_argument("--length-m", type=float, default=250.0, help="run length of the Fig. 7 case [m]")
    ap.add_argument(
        "--fmus",
        choices=["auto", "native", "python"],
        default="auto",
        help="which of our FMUs, in a checkout that has both kinds (older checkouts run their Python FMUs)",
    )
    args = ap.parse_args()
    checkouts = [args.baseline.resolve(), args.candidate.resolve()]
    best = {c: float("inf") for c in checkouts}
    for n in range(args.rounds):
        for c in checkouts:
            best[c] = min(best[c], cpu_us_per_step(c, args.length_m, args.fmus))
        print(f"round {n + 1}: " + ", ".join(f"{c.name} {best[c]:.1f}" for c in checkouts), file=sys.stderr)
    base, cand = (best[c] for c in checkouts)
    print(f"baseline  {checkouts[0]}: {base:.1f} us CPU per macro step")
    print(f"candidate {checkouts[1]}: {cand:.1f} us CPU per macro step")
    print(f"ratio candidate / baseline: {cand / base:.3f}")


if __name__ == "__main__":
    main()
