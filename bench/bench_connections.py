"""Which connections a generic master needs: the coupling error with one kind left out.

A generic master (our ``jacobi-plain``: every output read after the step, then set) runs a
scenario with every connection of the ``maglev export-ssp`` archive, and then with one kind
of connection left out (the input then stays at its start value, 0): the vehicle's surface
rates ``wdot_*`` (and their previews), the guideway's previews ``wdot_*_step2``, the
guideway's ``force_rate``. Printed: the largest difference from the monolithic run,
relative to its peak, in %, or where the vehicle was lost.

    python bench/bench_connections.py                              # quick_100m at 1 ms, ~10 s
    python bench/bench_connections.py --scenario scenarios/fig7_kimm02_300kmh.toml
"""

from __future__ import annotations

import argparse
import dataclasses

import maglev
from orchestrator.compare import largest_differences
from orchestrator.master import run_cosim
from orchestrator.scenario import SCENARIOS_DIR, load_scenario
from orchestrator.system import Connection, SystemDescription, system_for_scenario

LEFT_OUT = ("nothing", "wdot", "step2", "force_rate")


def without(connection: Connection, left_out: str) -> Connection:
    """``connection`` as a master that leaves out the links ``left_out`` (one of LEFT_OUT) makes it."""
    if left_out == "wdot" and connection.dst_unit == "vehicle" and connection.rate:
        return dataclasses.replace(connection, rate_src=None, preview=None, preview_src=None)
    if left_out == "step2" and connection.preview:
        return dataclasses.replace(connection, preview=None, preview_src=None)
    if left_out == "force_rate" and connection.dst_unit == "guideway" and connection.rate:
        return dataclasses.replace(connection, rate_src=None)
    return connection


def system_without(system: SystemDescription, left_out: str) -> SystemDescription:
    return dataclasses.replace(system, connections=[without(c, left_out) for c in system.connections])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", default=str(SCENARIOS_DIR / "quick_100m.toml"))
    parser.add_argument("--macro-step", type=float, default=1e-3, help="[s]")
    args = parser.parse_args()
    monolithic = maglev.run(args.scenario, "monolithic", progress=False)
    for left_out in LEFT_OUT:
        scenario = load_scenario(args.scenario)
        system = system_without(system_for_scenario(scenario), left_out)
        run = run_cosim(scenario, progress=False, scheme="jacobi-plain", macro_step_s=args.macro_step, system=system)
        if run.divergence is not None:
            print(f"{left_out}: vehicle lost at t = {run.divergence.time_s:.3f} s ({run.divergence.reason})")
            continue
        worst = {k: "-" if v is None else f"{100 * v:.3g}" for k, v in largest_differences(run, monolithic).items()}
        print(f"{left_out}: " + ", ".join(f"{k} {v} %" for k, v in worst.items()))


if __name__ == "__main__":
    main()
