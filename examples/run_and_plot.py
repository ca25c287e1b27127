"""Run a scenario, look at its summary and time series, plot it and keep the files.

python examples/run_and_plot.py            # the Fig. 7 case over its first 100 m
"""

from __future__ import annotations

from pathlib import Path

import maglev


def main(run_length_m: float = 100.0, out: Path = Path("results/example_run")) -> maglev.RunResult:
    scenario = maglev.load(maglev.SCENARIOS / "fig7_kimm02_300kmh.toml").with_values(
        run={"run_length_m": run_length_m}, guideway={"n_spans": 5, "monitor_span": 2}
    )
    result = maglev.run(scenario)  # the co-simulation of the three FMUs; engine="monolithic" for the reference

    print(f"{scenario.name}: {result.status}")
    for key in ("airgap_dev_min_mm", "carbody_acc_max_m_s2", "voltage_dev_max_v", "deflection_max_mm"):
        print(f"  {key:22s} {result.summary[key]:.3f}")

    frame = result.to_dataframe()  # index time_s, the columns of timeseries.csv
    front_gap = frame["airgap_dev_mm[16]"]
    print(f"  front magnet gap deviation: {front_gap.min():.2f} .. {front_gap.max():.2f} mm")

    out.mkdir(parents=True, exist_ok=True)
    result.plot().savefig(out / "panels.png", dpi=100)  # in a notebook, result.plot() shows the figure
    result.save(out)  # summary.json, timeseries.csv, timeseries.png, as `maglev run` writes them
    return result


if __name__ == "__main__":
    main()
