"""Issue 11: communication times within 1e-9 s of a support crossing give the same answer
whichever way they round.

On quick_100m (300 km/h, 1 ms) magnets cross the supports exactly at communication points
(magnet 14 reaches the first support at x = 0 at t = 51 h, every other magnet at a multiple
of h; the support at 25 m 300 steps later). A master's time arithmetic puts such a magnet a
rounding error before or after the support: ``t0 + k h`` with the start time t0 shifted by
+-1e-12 s (the FMUs are told t0 in setupExperiment, so positions move by rounding only),
libcosim's integer-nanosecond clock ``k h_ns / 1e9``, fmpy's running sum ``t += h``. Every
response must agree with the plain ``k h`` run to 1e-6 of its peak.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from orchestrator.master import CoSimulation
from orchestrator.scenario import load_scenario
from orchestrator.system import system_for_scenario

ROOT = Path(__file__).resolve().parents[1]
STEP_S = 1e-3
N_STEPS = 480  # 0.48 s: all 16 magnets and 8 sensors cross the supports at 0 m and 25 m
RESPONSES = ("airgap", "carbody_acc", "bogie_acc", "deflection_mid", "current", "voltage")
CLOCKS = ("k*h", "t0=+1e-12", "t0=-1e-12", "integer ns", "t+=h")


def communication_times(clock: str) -> tuple[float, list[float], float]:
    """(start time, the communication times t_0 .. t_n, step size) of a master's clock."""
    if clock == "integer ns":
        step_ns = int(round(STEP_S * 1e9))
        return 0.0, [k * step_ns / 1e9 for k in range(N_STEPS + 1)], step_ns / 1e9
    if clock == "t+=h":
        times = [0.0]
        for _ in range(N_STEPS):
            times.append(times[-1] + STEP_S)
        return 0.0, times, STEP_S
    t0 = {"k*h": 0.0, "t0=+1e-12": 1e-12, "t0=-1e-12": -1e-12}[clock]
    return t0, [t0 + k * STEP_S for k in range(N_STEPS + 1)], STEP_S


def run(scheme: str, clock: str) -> dict[str, np.ndarray]:
    """Our master in ``scheme`` with the communication times of ``clock``: every response
    at every communication point."""
    system = system_for_scenario(load_scenario(ROOT / "scenarios" / "quick_100m.toml"))
    t0, times, h = communication_times(clock)
    cosim = CoSimulation(system, scheme=scheme)
    samples = []
    try:
        cosim.start(t0)
        samples.append(cosim.communication_point(first=True))
        for t in times[:-1]:
            assert cosim.macro_step(h, t) is None, (scheme, clock, t)
            samples.append(cosim.communication_point(first=False))
    finally:
        cosim.free()
    return {key: np.array([np.atleast_1d(getattr(s, key)) for s in samples]) for key in RESPONSES}


def test_the_runs_cross_supports_at_communication_points() -> None:
    """The premise: magnet positions at communication points land on supports (x = 0, 25 m)."""
    sc = load_scenario(ROOT / "scenarios" / "quick_100m.toml")
    x_rel = sc.vehicle_params().matrices.magnet_x_m
    t = STEP_S * np.arange(N_STEPS + 1)
    x = sc.start_x_m + sc.speed_m_s * t[:, None] + x_rel[None, :]
    span = sc.guideway_params().span_length_m
    on_support = np.abs(x - span * np.round(x / span)) < 1e-9
    crossings = {(k, int(round(x[k, m] / span))) for k, m in zip(*np.nonzero(on_support))}
    assert (51, 0) in crossings  # magnet 14 on the first support at t = 51 h
    assert len({m for _k, m in zip(*np.nonzero(on_support))}) >= 8  # every other magnet
    assert {s for _k, s in crossings} >= {0, 1}


@pytest.mark.parametrize("scheme", ["gauss-seidel", "jacobi-plain"])
def test_rounding_of_communication_times_does_not_change_the_answer(scheme: str) -> None:
    runs = {clock: run(scheme, clock) for clock in CLOCKS}
    reference = runs["k*h"]
    worst = {}
    for clock in CLOCKS[1:]:
        for key in RESPONSES:
            peak = np.abs(reference[key]).max()
            worst[(clock, key)] = float(np.abs(runs[clock][key] - reference[key]).max() / peak)
    print(scheme, {f"{c} {k}": f"{v:.1e}" for (c, k), v in worst.items()})
    bad = {k: v for k, v in worst.items() if not v <= 1e-6}
    assert not bad, bad
