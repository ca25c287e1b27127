"""The UTM-01 controller against the project's PID controller FMU on the same track.

python examples/compare_controllers.py     # the Fig. 7 case over its first 100 m
"""

from __future__ import annotations

from pathlib import Path

import maglev


def main(run_length_m: float = 100.0, out: Path = Path("results/example_controllers")) -> maglev.Comparison:
    scenario = maglev.load(maglev.SCENARIOS / "fig7_kimm02_300kmh.toml").with_values(
        run={"run_length_m": run_length_m}, guideway={"n_spans": 5, "monitor_span": 2}
    )
    utm01 = maglev.run(scenario)  # the co-simulation with the UTM-01 controller FMU
    pid = maglev.run(scenario, controller_fmu="pid")  # or the path of your own controller FMU

    comparison = maglev.compare(utm01, pid, labels=("UTM-01", "PID"))
    print("largest difference relative to UTM-01's peak:")
    for response, value in comparison.differences.items():
        print(f"  {response:16s} {100 * value:6.1f} %")
    metrics = ["status", "airgap_dev_min_mm", "carbody_acc_max_m_s2", "current_dev_max_a", "voltage_dev_max_v"]
    print(comparison.to_dataframe().loc[metrics].to_string())
    comparison.save(out)  # compare.png (both runs' panels) and compare.json
    return comparison


if __name__ == "__main__":
    main()
