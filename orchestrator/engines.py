"""The simulation engines by name: one call to run a scenario whatever the engine."""

from __future__ import annotations

from collections.abc import Callable

from orchestrator.results import RunResult
from orchestrator.scenario import Scenario, ScenarioError


def available() -> dict[str, Callable[..., RunResult]]:
    """Engine name -> ``f(scenario, progress=...) -> RunResult``."""
    from orchestrator.monolithic import run_monolithic

    engines: dict[str, Callable[..., RunResult]] = {
        "monolithic": lambda sc, **kw: run_monolithic(sc, solver="rk4", **kw),
        "monolithic-adaptive": lambda sc, **kw: run_monolithic(sc, solver="adaptive", **kw),
    }
    try:
        from orchestrator.master import run_cosim
    except ImportError:  # the co-simulation master is optional while it is being built
        return engines
    engines["cosim"] = run_cosim
    return engines


def default_engine() -> str:
    return "cosim" if "cosim" in available() else "monolithic"


def resolve(engine: str | None) -> str:
    """The engine ``engine`` names (None: :func:`default_engine`), checked to be available."""
    name = engine or default_engine()
    engines = available()
    if name not in engines:
        raise ScenarioError(f"engine {name!r} is not available; choose one of {sorted(engines)}")
    return name


def check(scenario: Scenario, engine: str) -> None:
    """Refuse what ``engine`` cannot do or would ignore: a monolithic engine runs the equations
    of UTM-01 and the PID only (a user's controller FMU is refused, saying what to run
    instead) and has no use for the controller FMU's own parameters (``rate_outputs``); the
    co-simulation refuses a user's controller FMU it cannot run or would run wrongly, in the
    words of ``maglev controller check``; a run whose time series would not fit in memory is
    refused before it allocates."""
    from orchestrator.results import require_memory

    require_memory(scenario, engine)
    if engine.startswith("monolithic"):
        from orchestrator.controllers.choice import require_equations, require_no_fmu_only_parameters

        require_equations(scenario, engine)
        require_no_fmu_only_parameters(scenario, engine)
    elif engine == "cosim":
        from orchestrator.controllers.choice import require_usable

        require_usable(scenario)


def run(scenario: Scenario, engine: str | None = None, progress: bool | None = None) -> RunResult:
    """Run ``scenario`` with ``engine`` (default: co-simulation when available)."""
    from orchestrator.warm import ready_for

    name = resolve(engine)
    check(scenario, name)
    if name == "cosim":
        from orchestrator.system import fmu_kind

        ready_for(name, fmu_kind(scenario))  # the FMUs built and kernels compiled once per machine
    else:
        ready_for(name)
    return available()[name](scenario, progress=progress)


def describe(scenario: Scenario, engine: str) -> str:
    """What a run of ``scenario`` with ``engine`` computes, for the run banner."""
    from orchestrator.controllers.choice import given_parameters, title

    run = scenario.values["run"]
    gains = given_parameters(scenario)
    controller = title(scenario) + (f" ({', '.join(f'{k} = {v}' for k, v in gains.items())})" if gains else "")
    head = f"{scenario.name} ({engine}, {scenario.em_model}): {run['speed_kmh']:g} km/h, {scenario.run_length_m:g} m"
    if engine == "cosim":
        cfg = scenario.values["cosim"]
        h = cfg["macro_step_s"]
        n = scenario.steps_of(h)
        passes = f", {cfg['iterations']} corrector pass{'es' if cfg['iterations'] > 1 else ''}" if cfg["iterations"] else ""
        return f"{head}, {n} macro steps of {h * 1e3:g} ms ({cfg['scheme']}{passes}), controller {controller}"
    if engine == "monolithic-adaptive":
        return f"{head}, DOP853 with adaptive steps, sampled every {scenario.time_step_s * 1e3:g} ms, controller {controller}"
    return f"{head}, {scenario.n_steps} RK4 steps of {scenario.time_step_s * 1e3:g} ms, controller {controller}"
