"""The three FMUs in libcosim (the OSP C++ co-simulation engine, libcosimpy), from the
``maglev export-ssp`` archive of quick_100m: through libcosim's own SSP loader, and through
its API (our FMUs as built, whose defaults are the Fig. 7 case, with the archive's
parameter values set by libcosim's initial-value calls).

libcosim's fixed-step algorithm steps every FMU, then reads its outputs and passes them on:
the generic Jacobi that our master runs as ``jacobi-plain``. Checked: libcosim reproduces
our master in that scheme to rounding (same FMUs, same wiring; its integer-nanosecond clock
against our ``k h``), and against the monolithic engine it meets issue 11's targets for a
generic master (2 % of peak on air gap, car body acceleration, midspan deflection and
current, 5 % on bogie acceleration, 25 % on voltage), on quick_100m and, slow, on the full
Fig. 7 case. Each run is in a process of its own (orchestrator.foreign).
"""

from __future__ import annotations

import json

import pytest

pytest.importorskip("libcosimpy")

from orchestrator.compare import largest_differences  # noqa: E402
from orchestrator.foreign import as_run_result, missed_targets, run_in_subprocess  # noqa: E402

ROUTES = ("libcosim", "libcosim-api")


@pytest.fixture(scope="module")
def runs(quick_case) -> dict:
    sc = quick_case.scenario
    return {r: as_run_result(run_in_subprocess(r, quick_case.archive, sc.duration_s, 1e-3), sc, r) for r in ROUTES}


@pytest.mark.parametrize("route", ROUTES)
def test_libcosim_reproduces_our_master_in_the_same_scheme(runs, quick_jacobi_plain, route: str) -> None:
    diff = largest_differences(runs[route], quick_jacobi_plain)
    print(route, "vs our jacobi-plain:", json.dumps(diff))
    assert len(runs[route].time) == len(quick_jacobi_plain.time) - 1 == 1200
    assert max(diff.values()) < 1e-9, diff


@pytest.mark.parametrize("route", ROUTES)
def test_libcosim_meets_the_targets_against_the_monolithic_engine(runs, quick_case, route: str) -> None:
    diff = largest_differences(runs[route], quick_case.monolithic)
    print(route, "vs monolithic:", json.dumps(diff))
    assert not missed_targets(diff), diff


@pytest.mark.slow
def test_libcosim_meets_the_targets_on_fig7(fig7_case) -> None:
    sc = fig7_case.scenario
    result = as_run_result(run_in_subprocess("libcosim", fig7_case.archive, sc.duration_s, 1e-3), sc, "libcosim")
    diff = largest_differences(result, fig7_case.monolithic)
    print("libcosim vs monolithic, Fig. 7:", json.dumps(diff))
    assert len(result.time) == 9000 and not missed_targets(diff), diff
