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


def run(scenario: Scenario, engine: str | None = None, progress: bool | None = None) -> RunResult:
    """Run ``scenario`` with ``engine`` (default: co-simulation when available)."""
    engines = available()
    name = engine or default_engine()
    if name not in engines:
        raise ScenarioError(f"engine {name!r} is not available; choose one of {sorted(engines)}")
    return engines[name](scenario, progress=progress)
