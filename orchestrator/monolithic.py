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
    return find_divergence(t, sample, y, scenario, system.car_position(t), system.vehicle.nominal_gap_m)


GEOMETRY_BLOCK = 500  # steps whose time-only geometry is computed at once (vectorised)


def _rk4(system: CoupledSystem, scenario: Scenario, progress: bool | None) -> tuple[Recorder, Divergence | None]:
    n, h = scenario.n_steps, scenario.time_step_s
    recorder = Recorder(n + 1)
    y = system.initial_state()
    divergence = None
    with np.errstate(all="ignore"), _progress(n, f"monolithic {scenario.name}", progress) as bar:
        for step in range(n + 1):
            t = step * h
            if step % GEOMETRY_BLOCK == 0:  # the stage times of the next block of steps
                t_block = np.arange(step, min(step + GEOMETRY_BLOCK, n + 1)) * h
                system.prepare_geometry(np.concatenate((t_block, t_block + 0.5 * h, t_block + h)))
            first = system.evaluate(t, y)  # k1 of this step doubles as the output sample at t
            divergence = _record(system, recorder, scenario, t, y, first)
            if divergence is not None or step == n:
                break
            y = _rk4_macro_step(system, t, y, h, first[0])
            if step % 100 == 99:
                bar.update(100)
    return recorder, divergence


KINK_GUARD_S = 1e-9  # [s] stages this close to a support crossing are moved to its proper side


def _rk4_step(
    system: CoupledSystem, t: float, y: np.ndarray, h: float, k1: np.ndarray | None, starts_at_kink: bool, ends_at_kink: bool
) -> np.ndarray:
    """One classical RK4 step. A step that starts (ends) at a support crossing evaluates its
    first (last) stage just after (before) it, so every stage sees the girder slope of the
    span the point is on during the step."""
    g = 2 * KINK_GUARD_S
    if k1 is None or starts_at_kink:
        k1 = system.rhs(t + g if starts_at_kink else t, y)
    k2 = system.rhs(t + 0.5 * h, y + 0.5 * h * k1)
    k3 = system.rhs(t + 0.5 * h, y + 0.5 * h * k2)
    k4 = system.rhs(t + h - g if ends_at_kink else t + h, y + h * k3)
    return y + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


def _rk4_macro_step(system: CoupledSystem, t: float, y: np.ndarray, h: float, k1: np.ndarray) -> np.ndarray:
    """One RK4 step of size h, split into sub-steps at support crossings.

    The girder line has a slope kink at every support, so the surface rate seen by a
    moving magnet or sensor jumps there; a step across such an instant would lose the
    4th order of RK4 (measured: 3 % of peak voltage at 1 ms on the Fig. 7 case).
    """
    g = KINK_GUARD_S
    crossings = system.support_crossings(t - g, t + h + g)
    if not len(crossings):
        return _rk4_step(system, t, y, h, k1, False, False)
    near_start = bool(np.any(np.abs(crossings - t) <= g))
    near_end = bool(np.any(np.abs(crossings - (t + h)) <= g))
    inner = crossings[(crossings > t + g) & (crossings < t + h - g)]
    edges = [t, *inner, t + h]
    for n, (a, b) in enumerate(zip(edges[:-1], edges[1:])):
        starts = near_start if n == 0 else True
        ends = near_end if n == len(edges) - 2 else True
        y = _rk4_step(system, a, y, b - a, k1 if n == 0 else None, starts, ends)
    return y


def _adaptive(system: CoupledSystem, scenario: Scenario, rtol: float, atol: float) -> tuple[Recorder, Divergence | None]:
    """DOP853 at tight tolerance, restarted at every support crossing (a kink of the
    right-hand side) so that no step and no dense-output interpolation spans one."""
    from scipy.integrate import solve_ivp

    n, h = scenario.n_steps, scenario.time_step_s
    t_samples = np.arange(n + 1) * h
    t_end = float(t_samples[-1])
    z0 = system.vehicle.nominal_gap_m

    def contact(t: float, y: np.ndarray) -> float:
        return float(np.min(z0 + system.evaluate(t, y)[1].magnet_gap))

    contact.terminal = True  # type: ignore[attr-defined]
    contact.direction = -1  # type: ignore[attr-defined]

    crossings = system.support_crossings(0.0, t_end)
    # segments end just before a crossing and the next starts just after it (2 ns skipped)
    starts = [0.0, *(crossings + KINK_GUARD_S)]
    ends = [*(crossings - KINK_GUARD_S), t_end]
    recorder = Recorder(n + 2)
    y = system.initial_state()
    done = 0  # samples recorded so far
    with np.errstate(all="ignore"):
        for a, b in zip(starts, ends):
            if b <= a:
                continue
            n_in = int(np.searchsorted(t_samples, b, side="right")) - done
            nominal = t_samples[done : done + n_in]
            t_eval = np.clip(nominal, a, b)  # a sample inside a skipped 2 ns window moves to its edge
            if not (n_in and t_eval[-1] == b):
                t_eval = np.append(t_eval, b)  # the segment's end state, not a sample
            sol = solve_ivp(system.rhs, (a, b), y, method="DOP853", t_eval=t_eval, rtol=rtol, atol=atol, events=contact)
            for i in range(min(n_in, len(sol.t))):
                t, yi = float(nominal[i]), sol.y[:, i]
                divergence = _record(system, recorder, scenario, t, yi, system.evaluate(t, yi))
                if divergence is not None:
                    return recorder, divergence
            if sol.status == 1 and len(sol.t_events[0]):
                te, ye = float(sol.t_events[0][0]), sol.y_events[0][0]
                return recorder, _record(system, recorder, scenario, te, ye, system.evaluate(te, ye))
            if sol.status < 0:
                t_fail = float(sol.t[-1]) if len(sol.t) else a
                reason = f"solver failed: {sol.message}"
                return recorder, Divergence(t_fail, system.car_position(t_fail), t_fail * scenario.speed_m_s, reason)
            done += n_in
            y = sol.y[:, -1]
    return recorder, None
