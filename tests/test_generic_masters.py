"""Our FMUs in other tools' generic masters, against the monolithic engine (issue 11):
ecos (ecospy), cofmupy and the fmu-manipulation-toolbox's FMU container, each on the
``maglev export-ssp`` archive of quick_100m (and, slow, of the full Fig. 7 case) with no
parameter set passed by hand, and ecos's command-line tool (a C++ host with no Python in its
environment). libcosim and fmpy: tests/test_libcosim.py, tests/test_ssp.py.

Targets (issue 11, a generic master at 1 ms): air gap, car body acceleration, midspan
deflection and current within 2 % of the monolithic run's peak, bogie acceleration 5 %,
voltage 25 %. quick_100m is not the FMUs' default system (5 spans, span 2 monitored instead
of 30 and 15): a host that ran the defaults would miss the deflection by 100 %.

- ecos applies the archive's parameter sets of the name ``init`` gives, here ``scenario``
  (the name of every component's set); the FMUs' start values are the same values.
- cofmupy handles Real variables only: the run counts every non-Real get/set (none allowed).
  It cannot share the project's environment (it pins fmpy 0.3.20, pythonfmu 0.6.3): its own
  is made once under ~/.cache/maglev-cosim (about 50 s; ``MAGLEV_COFMUPY_PYTHON`` names
  another). Its Jacobi (the default) is tested; its Gauss-Seidel is not a target (see
  docs/interface.md, "Measured").
- The container is built with ``-no-auto-link`` (its default would also link the
  controller's ``voltage_rate`` to the vehicle, which makes a generic master unstable) and
  run in its default, parallel mode by fmpy.
"""

from __future__ import annotations

import importlib.util
import json

import numpy as np
import pytest

from orchestrator.compare import largest_differences
from orchestrator.foreign import as_run_result, available, cofmupy_python, missed_targets, run_in_subprocess

STEP_S = 1e-3


def run_against_monolithic(master: str, case) -> tuple[dict, dict]:
    """The record of ``master`` on the case's archive and its largest differences."""
    why = available(master)
    if why:
        pytest.skip(why)
    sc = case.scenario
    data = run_in_subprocess(master, case.archive, sc.duration_s, STEP_S)
    assert data["time"].shape == (int(round(sc.duration_s / STEP_S)),)
    diff = largest_differences(as_run_result(data, sc, master), case.monolithic)
    print(master, "vs monolithic:", json.dumps(diff), f"({float(data['wall_time_s']):.1f} s)")
    return data, diff


@pytest.fixture(scope="module")
def cofmupy_env() -> None:
    try:
        cofmupy_python()
    except (RuntimeError, OSError, TimeoutError) as exc:  # no index reachable, no disk: not our FMUs' fault
        pytest.skip(f"cannot make cofmupy's environment here: {exc}")


def test_quick_case_is_not_the_fmus_defaults(quick_case) -> None:
    """The premise that makes the checks below fail for a host running the defaults."""
    from orchestrator.foreign import read_archive

    guideway = read_archive(quick_case.archive)["parameters"]["guideway"]
    assert (guideway["n_spans"], guideway["monitor_span"]) == (5, 2)  # defaults: 30, 15
    assert np.abs(quick_case.monolithic.channels["deflection_mid"]).max() > 1e-3


@pytest.fixture(scope="module")
def ecos_quick(quick_case) -> dict:
    """ecospy's record of quick_100m and its largest differences from the monolithic engine."""
    if importlib.util.find_spec("ecospy") is None:
        pytest.skip("ecospy is not installed")
    data, diff = run_against_monolithic("ecos", quick_case)
    return {"data": data, "diff": diff}


def test_ecos_meets_the_targets(ecos_quick) -> None:
    assert not missed_targets(ecos_quick["diff"]), ecos_quick["diff"]


def test_ecos_command_line_tool_runs_the_archive_with_no_python_in_its_environment(quick_case, ecos_quick) -> None:
    """``ecos simulate`` (a C++ host) with only PATH, tbb's folder and the cache locations in
    its environment: the archive's native FMUs need nothing else, the run exits 0, and it
    records what ecospy records, to the 6 decimals of its CSV."""
    data, diff = run_against_monolithic("ecos-cli", quick_case)
    assert not missed_targets(diff), diff
    for key, values in ecos_quick["data"].items():
        if key not in ("time", "wall_time_s"):
            assert np.abs(data[key] - values).max() <= 5.0001e-7, key  # half the CSV's last digit


def test_cofmupy_runs_real_variables_only_and_meets_the_targets(quick_case, cofmupy_env) -> None:
    data, diff = run_against_monolithic("cofmupy", quick_case)
    assert int(data["non_real_calls"]) == 0, data["non_real_names"]
    assert not missed_targets(diff), diff


@pytest.mark.skipif(importlib.util.find_spec("fmu_manipulation_toolbox") is None, reason="no fmu-manipulation-toolbox")
def test_fmu_container_meets_the_targets(quick_case) -> None:
    _data, diff = run_against_monolithic("fmu-container", quick_case)
    assert not missed_targets(diff), diff


@pytest.mark.slow
@pytest.mark.skipif(importlib.util.find_spec("ecospy") is None, reason="ecospy is not installed")
def test_ecos_meets_the_targets_on_fig7(fig7_case) -> None:
    _data, diff = run_against_monolithic("ecos", fig7_case)
    assert not missed_targets(diff), diff


@pytest.mark.slow
@pytest.mark.skipif(importlib.util.find_spec("ecospy") is None, reason="ecospy is not installed")
def test_ecos_command_line_tool_meets_the_targets_on_fig7(fig7_case) -> None:
    _data, diff = run_against_monolithic("ecos-cli", fig7_case)
    assert not missed_targets(diff), diff


@pytest.mark.slow
def test_cofmupy_meets_the_targets_on_fig7(fig7_case, cofmupy_env) -> None:
    data, diff = run_against_monolithic("cofmupy", fig7_case)
    assert int(data["non_real_calls"]) == 0, data["non_real_names"]
    assert not missed_targets(diff), diff
