"""Coupling error of a controller with and without its optional rate ports.

For UTM-01 and the PID (whose equations the monolithic engine has) the co-simulation runs
with every rate link of the controller (acc_rate, gap_rate in; voltage_rate out) and with
none (what a user's controller FMU with only acc, gap and voltage gets), in each scheme and
at each macro step given, against the monolithic run of the same controller; printed: the
largest difference relative to the monolithic run's peak.

    python bench/bench_controller_coupling.py                  # Fig. 7 case, 750 m, 1 ms
    python bench/bench_controller_coupling.py --length 300 --macro-step 0.001 0.0005 --iterations 0 1
    python bench/bench_controller_coupling.py --metrics --macro-step 0.001 0.0005 0.00025 --schemes gauss-seidel

With ``--metrics`` it prints instead the scorecard's numbers (orchestrator/controllers/scorecard.py)
of each run relative to the monolithic run's: what the coupling changes in a scorecard.
"""

from __future__ import annotations

import argparse
import time

import maglev
from orchestrator.controllers.coupling import without_rate_ports
from orchestrator.controllers.scorecard import run_metrics
from orchestrator.master import run_cosim
from orchestrator.system import system_for_scenario

METRICS = ("airgap_dev_peak_mm", "airgap_dev_rms_mm", "sperling_wz", "iso2631_wrms_m_s2", "voltage_dev_max_v", "current_max_a")


def metric_differences(reference, run) -> dict[str, float]:
    """|metric(run) - metric(reference)| / |metric(reference)| of the scorecard's metrics."""
    a, b = run_metrics(reference), run_metrics(run)
    return {k: abs(b[k] - a[k]) / abs(a[k]) for k in METRICS}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--length", type=float, default=750.0, help="run length [m] (default 750, the Fig. 7 case)")
    parser.add_argument("--macro-step", type=float, nargs="+", default=[0.001])
    parser.add_argument("--iterations", type=int, nargs="+", default=[0])
    parser.add_argument("--schemes", nargs="+", default=["gauss-seidel", "jacobi"])
    parser.add_argument("--controllers", nargs="+", default=["utm01", "pid"])
    parser.add_argument("--metrics", action="store_true", help="the scorecard's metrics instead of the time series")
    args = parser.parse_args()
    base = maglev.load(maglev.SCENARIOS / "fig7_kimm02_300kmh.toml")
    if args.length != 750.0:
        base = base.with_values(run={"run_length_m": args.length})
    keys = METRICS if args.metrics else ("airgap", "carbody_acc", "bogie_acc", "current", "voltage")
    print(
        f"{'controller':10s} {'ports':6s} {'scheme':13s} {'h [ms]':>6s} {'it':>2s} "
        + " ".join(f"{k[:11]:>11s}" for k in keys)
        + "  wall [s]"
    )
    for name in args.controllers:
        scenario = base.with_values(cosim={"controller_fmu": None if name == "utm01" else name})
        reference = maglev.run(scenario, engine="monolithic", progress=False)
        for scheme in args.schemes:
            for h in args.macro_step:
                for iterations in args.iterations if scheme != "jacobi-plain" else [0]:
                    for ports in ("all", "none"):
                        system = system_for_scenario(scenario)
                        if ports == "none":
                            system = without_rate_ports(system)
                        t0 = time.perf_counter()
                        run = run_cosim(scenario, scheme=scheme, macro_step_s=h, iterations=iterations, system=system)
                        wall = time.perf_counter() - t0
                        d = metric_differences(reference, run) if args.metrics else maglev.compare(reference, run).differences
                        status = "" if run.status == "ok" else f"  {run.status}"
                        print(
                            f"{name:10s} {ports:6s} {scheme:13s} {h * 1e3:6.3g} {iterations:2d} "
                            + " ".join(f"{100 * d[k]:10.3f}%" for k in keys)
                            + f"  {wall:6.1f}{status}",
                            flush=True,
                        )


if __name__ == "__main__":
    main()
