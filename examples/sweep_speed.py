"""Sweep the speed for both magnet models and plot the peak voltage against it.

python examples/sweep_speed.py             # 100..500 km/h, linear and nonlinear magnets
"""

from __future__ import annotations

from pathlib import Path

import matplotlib.pyplot as plt

import maglev


def main(
    speeds_kmh: tuple[float, ...] = (100.0, 200.0, 300.0, 400.0, 500.0),
    run_length_m: float = 150.0,
    out: Path = Path("results/example_sweep"),
    workers: int | None = None,
):
    base = maglev.Scenario(
        "speed_sweep",
        run={"run_length_m": run_length_m},
        guideway={"n_spans": 7, "monitor_span": 3},
        irregularity={"profile": "KIMM02"},
    )
    grid = {"run.speed_kmh": list(speeds_kmh), "run.em_model": ["linear", "nonlinear"]}
    table = maglev.sweep(grid, base=base, engine="monolithic", out=out, workers=workers)  # one row per run

    fig, ax = plt.subplots(figsize=(6, 4))
    for model, rows in table.groupby("run.em_model"):
        rows = rows.sort_values("run.speed_kmh")
        ax.plot(rows["run.speed_kmh"], rows["voltage_dev_max_v"], "o-", label=model)
    ax.set_xlabel("speed [km/h]")
    ax.set_ylabel("peak voltage deviation [V]")
    ax.legend()
    ax.grid(True, alpha=0.3)
    fig.savefig(Path(out) / "voltage_vs_speed.png", dpi=100)
    print(table[["run.speed_kmh", "run.em_model", "status", "voltage_dev_max_v", "airgap_dev_min_mm"]].to_string())
    return table


if __name__ == "__main__":
    main()
