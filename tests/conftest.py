"""Fixtures shared by the tests of other tools' masters (test_libcosim, test_ssp,
test_generic_masters): a scenario, its ``maglev export-ssp`` archive and its monolithic run,
made once per session."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import pytest

from orchestrator.monolithic import run_monolithic
from orchestrator.results import RunResult
from orchestrator.scenario import Scenario, load_scenario
from orchestrator.ssp import export_ssp

ROOT = Path(__file__).resolve().parents[1]


@dataclass
class Case:
    """A scenario, its SSP archive (step 1 ms, stop = its duration) and its monolithic run."""

    scenario: Scenario
    archive: Path
    monolithic: RunResult


def _case(name: str, folder: Path) -> Case:
    sc = load_scenario(ROOT / "scenarios" / name)
    return Case(sc, export_ssp(sc, folder / "maglev.ssp", step_s=1e-3), run_monolithic(sc, progress=False))


@pytest.fixture(scope="session")
def quick_case(tmp_path_factory: pytest.TempPathFactory) -> Case:
    """scenarios/quick_100m.toml (1.2 s, 5 spans, span 2 monitored: not the FMUs' defaults)."""
    return _case("quick_100m.toml", tmp_path_factory.mktemp("quick_100m"))


@pytest.fixture(scope="session")
def fig7_case(tmp_path_factory: pytest.TempPathFactory) -> Case:
    """scenarios/fig7_kimm02_300kmh.toml, the full 750 m (9 s) of the paper's Fig. 7."""
    return _case("fig7_kimm02_300kmh.toml", tmp_path_factory.mktemp("fig7"))


@pytest.fixture(scope="session")
def quick_jacobi_plain(quick_case: Case) -> RunResult:
    """Our master on quick_100m in the scheme of the generic masters (``jacobi-plain``)."""
    from orchestrator.master import run_cosim

    return run_cosim(quick_case.scenario, progress=False, scheme="jacobi-plain")
