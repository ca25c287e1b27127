"""Monolithic reference engine: the whole coupled system in one state vector.

Two solvers:

* ``rk4`` - classical fixed-step 4th-order Runge-Kutta, the paper's method (Eq. 30),
  default step 1 ms from the scenario;
* ``adaptive`` - scipy's DOP853 at tight tolerances, for accuracy checks.

A run stops with status "diverged" at the first output step where a magnet touches the
rail (total gap <= 0) or any state is non-finite, keeping the data up to that point.
"""

from __future__ import annotations

import time as _time

import numpy as np

from orchestrator.coupled import CoupledSystem
from orchestrator.results import Divergence, Recorder, RunResult, find_divergence
from orchestrator.scenario import Scenario

SOLVERS = ("rk4", "adaptive")


def _progress(total: int, desc: str, show: bool | None):
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit="step", disable=(None if show is None else not show), mininterval=0.5, leave=False)


def run_monolithic(
    scenario: Scenario,
    solver: str = "rk4",
    rtol: float = 1e-9,
    atol: float = 1e-11,
    progress: bool | None = None,
) -> RunResult:
    """Simulate ``scenario`` and return its time series (one sample per time step)."""
    if solver not in SOLVERS:
        raise ValueError(f"solver {solver!r} is not one of {SOLVERS}")
    system = CoupledSystem(scenario)
    t0 = _time.perf_counter()
    if solver == "rk4":
        recorder, divergence = _rk4(system, scenario, progress)
    else:
        recorder, divergence = _adaptive(system, scenario, rtol, atol)
    return RunResult(
        scenario=scenario,
        engine=f"monolithic-{solver}",
        time=recorder.time[: recorder.n].copy(),
        channels=recorder.channels(),
        wall_time_s=_time.perf_counter() - t0,
        divergence=divergence,
    )


def _record(
    system: CoupledSystem, recorder: Recorder, scenario: Scenario, t: float, y: np.ndarray, evaluated
) -> Divergence | None:
    _dy, resp, dv, q = evaluated
    sample = system.sample(y, resp, dv, q)
    recorder.add(t, sample)
    return find_divergence(t, sample, y, scenario, system.car_position(t))


def _rk4(system: CoupledSystem, scenario: Scenario, progress: bool | None) -> tuple[Recorder, Divergence | None]:
    n, h = scenario.n_steps, scenario.time_step_s
    recorder = Recorder(n + 1)
    y = system.initial_state()
    divergence = None
    with np.errstate(all="ignore"), _progress(n, f"monolithic {scenario.name}", progress) as bar:
        for step in range(n + 1):
            t = step * h
            first = system.evaluate(t, y)  # k1 of this step doubles as the output sample at t
            divergence = _record(system, recorder, scenario, t, y, first)
            if divergence is not None or step == n:
                break
            k1 = first[0]
            k2 = system.rhs(t + 0.5 * h, y + 0.5 * h * k1)
            k3 = system.rhs(t + 0.5 * h, y + 0.5 * h * k2)
            k4 = system.rhs(t + h, y + h * k3)
            y = y + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
            if step % 100 == 99:
                bar.update(100)
    return recorder, divergence


def _adaptive(system: CoupledSystem, scenario: Scenario, rtol: float, atol: float) -> tuple[Recorder, Divergence | None]:
    from scipy.integrate import solve_ivp

    n, h = scenario.n_steps, scenario.time_step_s
    t_eval = np.arange(n + 1) * h
    z0 = system.vehicle.nominal_gap_m

    def contact(t: float, y: np.ndarray) -> float:
        return float(np.min(z0 + system.evaluate(t, y)[1].magnet_gap))

    contact.terminal = True  # type: ignore[attr-defined]
    contact.direction = -1  # type: ignore[attr-defined]
    with np.errstate(all="ignore"):
        sol = solve_ivp(
            system.rhs,
            (0.0, float(t_eval[-1])),
            system.initial_state(),
            method="DOP853",
            t_eval=t_eval,
            rtol=rtol,
            atol=atol,
            events=contact,
            max_step=10 * h,
        )
    recorder = Recorder(len(sol.t) + 1)
    divergence = None
    with np.errstate(all="ignore"):
        for i, t in enumerate(sol.t):
            y = sol.y[:, i]
            divergence = _record(system, recorder, scenario, float(t), y, system.evaluate(float(t), y))
            if divergence is not None:
                break
        if divergence is None and sol.status == 1 and len(sol.t_events[0]):
            te, ye = float(sol.t_events[0][0]), sol.y_events[0][0]
            divergence = _record(system, recorder, scenario, te, ye, system.evaluate(te, ye))
        if divergence is None and sol.status < 0:
            t_fail = float(sol.t[-1]) if len(sol.t) else 0.0
            divergence = Divergence(
                t_fail, system.car_position(t_fail), t_fail * scenario.speed_m_s, f"solver failed: {sol.message}"
            )
    return recorder, divergence
