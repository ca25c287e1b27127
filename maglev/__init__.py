"""maglev-cosim from Python: scenarios, runs, comparisons, sweeps, FMUs and SSP archives.

The public, documented API for notebooks and scripts (the ``maglev`` command line calls the
same functions)::

    import maglev

    scenario = maglev.load("scenarios/fig7_kimm02_300kmh.toml").with_values(run={"speed_kmh": 400.0})
    result = maglev.run(scenario, engine="monolithic")
    result.summary["airgap_dev_min_mm"]     # the dict of summary.json
    frame = result.to_dataframe()           # pandas, index time_s, the columns of timeseries.csv
    result.plot()                           # the Fig. 7 panels
    result.save("results/mine")             # the files `maglev run` writes

    table = maglev.sweep({"run.speed_kmh": [100, 200, 300]}, base=scenario)   # one row per run

    fmu = maglev.build_controller("my_controller.py").path    # your own controller (docs/own_controller.md)
    print(maglev.check_controller(fmu).text())
    card = maglev.scorecard([fmu], out="results/scorecard")   # against UTM-01 and the PID

Every bad input raises :class:`ScenarioError` with the message the command line prints.
Result names and units: docs/results.md.
"""

from __future__ import annotations

from maglev.api import (
    SCENARIOS,
    Comparison,
    FmuValidationError,
    RunResult,
    Scenario,
    ScenarioError,
    build_controller,
    build_fmus,
    check_controller,
    compare,
    engines,
    export_ssp,
    load,
    run,
    scorecard,
    stability,
    sweep,
)


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("maglev-cosim")
    except PackageNotFoundError:  # a source tree that is not installed
        return "0+unknown"


__version__ = _version()

__all__ = [
    "SCENARIOS",
    "Comparison",
    "FmuValidationError",
    "RunResult",
    "Scenario",
    "ScenarioError",
    "__version__",
    "build_controller",
    "build_fmus",
    "check_controller",
    "compare",
    "engines",
    "export_ssp",
    "load",
    "run",
    "scorecard",
    "stability",
    "sweep",
]
