"""Your own levitation controller, end to end: build it from a pythonfmu class, check it, run it,
compare it with UTM-01 and measure its coupling.

python examples/own_controller.py          # the worked example of examples/controller_fmu/, 100 m of Fig. 7

The controller is examples/controller_fmu/maglev_example_pd_controller.py, a plain pythonfmu
class (PD on the gap + acceleration feedback); docs/own_controller.md walks through it. The
scorecard against UTM-01 and the PID is one more line (a few minutes):
``maglev.scorecard([fmu], out="results/scorecard")``.
"""

from __future__ import annotations

from pathlib import Path

import maglev

HERE = Path(__file__).resolve().parent
CONTROLLER = HERE / "controller_fmu" / "maglev_example_pd_controller.py"


def main(run_length_m: float = 100.0, out: Path = Path("results/example_own_controller")) -> dict:
    # 1. the FMU: pythonfmu's build + units + output dependencies, validated by fmpy
    built = maglev.build_controller(CONTROLLER, out_dir=out)
    print(f"built {built.path.name}: " + "; ".join(built.notes))

    # 2. is it fit to levitate our vehicle? (interface, units, dependencies, equilibrium, 1 mm step)
    report = maglev.check_controller(built.path)
    print(report.text())

    # 3. run it on the Fig. 7 track, beside UTM-01
    scenario = maglev.load(maglev.SCENARIOS / "fig7_kimm02_300kmh.toml").with_values(
        run={"run_length_m": run_length_m}, guideway={"n_spans": 5, "monitor_span": 2}
    )
    mine = maglev.run(scenario, controller_fmu=str(built.path))  # co-simulation (the only engine that runs an FMU)
    utm01 = maglev.run(scenario)
    versus = maglev.compare(utm01, mine, labels=("UTM-01", "mine"))
    metrics = ["status", "controller", "airgap_dev_min_mm", "carbody_acc_max_m_s2", "voltage_dev_max_v", "sperling_wz"]
    print(versus.to_dataframe().loc[metrics].to_string())

    # 4. a parameter from the scenario, no rebuild: more damping
    stiffer = maglev.run(scenario, controller_fmu=str(built.path), controller_parameters={"kd": 1500.0})
    for name, run in (("kd = 1000 V.s/m (its default)", mine), ("kd = 1500 V.s/m", stiffer)):
        s = run.summary
        print(f"{name}: smallest gap deviation {s['airgap_dev_min_mm']:.2f} mm, peak voltage {s['voltage_dev_max_v']:.0f} V")

    # 5. its coupling: the co-simulation at 1 ms against a converged co-simulation reference
    coupling = maglev.compare(scenario.with_values(cosim={"controller_fmu": str(built.path)}))
    print(f"coupling error at 1 ms against {coupling.reference_label}:")
    for response, value in coupling.differences.items():
        print(f"  {response:16s} {'n/a' if value is None else f'{100 * value:.2f} %'}")
    coupling.save(out / "coupling")
    return {"built": built, "report": report, "run": mine, "versus": versus, "stiffer": stiffer, "coupling": coupling}


if __name__ == "__main__":
    main()
