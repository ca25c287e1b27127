"""Sweep a controller gain from the scenario (no rebuild): the PID's derivative gain kd against the
speed, and the smallest air gap it leaves.

python examples/sweep_gains.py             # kd = 600..1600 V.s/m x 200, 300, 400 km/h on KIMM02

The same works for UTM-01 (``"cosim.controller_parameters.k1"``) and for any parameter of your
own controller FMU (with the co-simulation engine: the monolithic one has only our two
controllers' equations).
"""

from __future__ import annotations

from pathlib import Path

import matplotlib.pyplot as plt

import maglev


def main(
    gains: tuple[float, ...] = (600.0, 800.0, 1000.0, 1300.0, 1600.0),
    speeds_kmh: tuple[float, ...] = (200.0, 300.0, 400.0),
    run_length_m: float = 150.0,
    out: Path = Path("results/example_sweep_gains"),
    workers: int | None = None,
):
    base = maglev.Scenario(
        "pid_gains",
        run={"run_length_m": run_length_m},
        guideway={"n_spans": 7, "monitor_span": 3},
        cosim={"controller_fmu": "pid", "controller_parameters": {"ka": 10.0}},  # the sweep keeps ka, varies kd
    )
    grid = {"cosim.controller_parameters.kd": list(gains), "run.speed_kmh": list(speeds_kmh)}
    table = maglev.sweep(grid, base=base, engine="monolithic", out=out, workers=workers)  # the PID's model module

    fig, ax = plt.subplots(figsize=(6, 4))
    for speed, rows in table.groupby("run.speed_kmh"):
        rows = rows.sort_values("cosim.controller_parameters.kd")
        ax.plot(rows["cosim.controller_parameters.kd"], rows["airgap_dev_min_mm"], "o-", label=f"{speed:g} km/h")
    ax.set_xlabel("PID derivative gain kd [V.s/m]")
    ax.set_ylabel("smallest air gap deviation [mm]")
    ax.legend()
    ax.grid(True, alpha=0.3)
    fig.savefig(Path(out) / "airgap_vs_kd.png", dpi=100)
    columns = [
        "cosim.controller_parameters.kd",
        "run.speed_kmh",
        "status",
        "controller",
        "airgap_dev_min_mm",
        "voltage_dev_max_v",
    ]
    print(table[columns].to_string())
    return table


if __name__ == "__main__":
    main()
