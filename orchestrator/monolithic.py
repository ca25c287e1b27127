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
from collections.abc import Callable

import numpy as np

from orchestrator.coupled import CoupledSystem, RowRecorder, split_response
from orchestrator.interrupt import stop_requests
from orchestrator.results import Divergence, RunResult, find_divergence, surely_fine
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
    with stop_requests() as stop_requested:  # a Ctrl-C stops between steps (orchestrator.interrupt)
        if solver == "rk4":
            recorder, divergence = _rk4(system, scenario, progress, stop_requested)
        else:
            recorder, divergence = _adaptive(system, scenario, rtol, atol, stop_requested)
        interrupted = divergence is None and recorder.n < scenario.n_steps + 1 and stop_requested()
    return RunResult(
        scenario=scenario,
        engine=f"monolithic-{solver}",
        time=recorder.time[: recorder.n].copy(),
        channels=recorder.channels(),
        wall_time_s=_time.perf_counter() - t0,
        divergence=divergence,
        interrupted=interrupted,
    )


def _record(
    system: CoupledSystem, recorder: RowRecorder, scenario: Scenario, t: float, y: np.ndarray, response: np.ndarray
) -> Divergence | None:
    """Record the response vector of ``system.rates(t, y)`` and check for divergence."""
    recorder.add(t, y, response)
    z0 = system.vehicle.nominal_gap_m
    resp, dv = split_response(response)
    if surely_fine(y, resp.magnet_gap, dv, z0):  # the quick test first; find_divergence names what happened
        return None
    sample = system.sample(y, resp, dv, y[system.layout.girder_q].reshape(system.guideway.state_shape))
    return find_divergence(t, sample, y, scenario, system.car_position(t), z0)


GEOMETRY_BLOCK = 500  # steps whose time-only geometry is computed at once (vectorised)
KINK_GUARD_S = 1e-9  # [s] stages this close to a support crossing are moved to its proper side


def _rk4(
    system: CoupledSystem, scenario: Scenario, progress: bool | None, stop_requested: Callable[[], bool]
) -> tuple[RowRecorder, Divergence | None]:
    n, h = scenario.n_steps, scenario.time_step_s
    recorder = RowRecorder(system, n + 1)
    y = system.initial_state()
    divergence = None
    with np.errstate(all="ignore"), _progress(n, f"monolithic {scenario.name}", progress) as bar:
        for step in range(n + 1):
            t = step * h
            if step % GEOMETRY_BLOCK == 0:
                block_start = step
                block = _plan_block(system, np.arange(step, min(step + GEOMETRY_BLOCK, n) + 1) * h)
            k1, response = system.rates(t, y)  # k1 of this step doubles as the output sample at t
            divergence = _record(system, recorder, scenario, t, y, response)
            if divergence is not None or step == n or stop_requested():
                break
            for a, b, starts, ends in block[step - block_start]:
                y = _rk4_step(system, a, b, y, k1 if a == t else None, starts, ends)
            if step % 100 == 99:
                bar.update(100)
    return recorder, divergence


def _plan_block(system: CoupledSystem, times: np.ndarray) -> list[list[tuple[float, float, bool, bool]]]:
    """The RK4 (sub-)steps of the steps between consecutive ``times`` [s] (see
    :func:`_substeps`), with the geometry of all their stage times prepared at once
    (vectorised; the times are computed as :func:`_rk4_step` computes them, so that it finds
    them by exact value)."""
    g = KINK_GUARD_S
    crossings = system.support_crossings(times[0] - g, times[-1] + g)
    # the crossings within the guard of each step [t - g, t_next + g]
    first = np.searchsorted(crossings, times[:-1] - g, side="left")
    last = np.searchsorted(crossings, times[1:] + g, side="right")
    steps = []
    for t, t_next, i, j in zip(times[:-1].tolist(), times[1:].tolist(), first.tolist(), last.tolist()):
        steps.append(_substeps(t, t_next, crossings[i:j]) if j > i else [(t, t_next, False, False)])
    flat = [s for sub in steps for s in sub]
    a, b = (np.array([s[k] for s in flat], dtype=float) for k in (0, 1))
    starts, ends = (np.array([s[k] for s in flat], dtype=bool) for k in (2, 3))
    guard = 2 * g  # stages moved off a crossing (_rk4_step)
    stages = (times, a + 0.5 * (b - a), a[starts] + guard, b[ends] - guard, a[~starts], b[~ends])
    system.prepare_geometry(np.unique(np.concatenate(stages)))
    return steps


def _substeps(t: float, t_next: float, crossings: np.ndarray) -> list[tuple[float, float, bool, bool]]:
    """The step from ``t`` to ``t_next`` [s] split at the support ``crossings`` in it:
    ``(start, end, starts_at_kink, ends_at_kink)`` of each sub-step.

    The girder line has a slope kink at every support, so the surface rate seen by a
    moving magnet or sensor jumps there; a step across such an instant would lose the
    4th order of RK4 (measured: 3 % of peak voltage at 1 ms on the Fig. 7 case).
    """
    g = KINK_GUARD_S
    near_start = bool(np.any(np.abs(crossings - t) <= g))
    near_end = bool(np.any(np.abs(crossings - t_next) <= g))
    inner = crossings[(crossings > t + g) & (crossings < t_next - g)].tolist()
    edges = [t, *inner, t_next]
    last = len(edges) - 2
    return [
        (a, b, near_start if n == 0 else True, near_end if n == last else True)
        for n, (a, b) in enumerate(zip(edges[:-1], edges[1:]))
    ]


def _rk4_step(
    system: CoupledSystem, a: float, b: float, y: np.ndarray, k1: np.ndarray | None, starts_at_kink: bool, ends_at_kink: bool
) -> np.ndarray:
    """One classical RK4 step from time ``a`` to ``b`` [s]. A step that starts (ends) at a
    support crossing evaluates its first (last) stage just after (before) it, so every stage
    sees the girder slope of the span the point is on during the step."""
    g = 2 * KINK_GUARD_S
    h = b - a
    if k1 is None or starts_at_kink:
        k1 = system.rhs(a + g if starts_at_kink else a, y)
    return system.rk4_stages(y, h, k1, a + 0.5 * h, b - g if ends_at_kink else b)


def _adaptive(
    system: CoupledSystem, scenario: Scenario, rtol: float, atol: float, stop_requested: Callable[[], bool]
) -> tuple[RowRecorder, Divergence | None]:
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
    recorder = RowRecorder(system, n + 2)
    y = system.initial_state()
    done = 0  # samples recorded so far
    with np.errstate(all="ignore"):
        for a, b in zip(starts, ends):
            if stop_requested():  # checked between segments (one span crossing each)
                break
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
                divergence = _record(system, recorder, scenario, t, yi, system.rates(t, yi)[1])
                if divergence is not None:
                    return recorder, divergence
            if sol.status == 1 and len(sol.t_events[0]):
                te, ye = float(sol.t_events[0][0]), sol.y_events[0][0]
                return recorder, _record(system, recorder, scenario, te, ye, system.rates(te, ye)[1])
            if sol.status < 0:
                t_fail = float(sol.t[-1]) if len(sol.t) else a
                reason = f"solver failed: {sol.message}"
                return recorder, Divergence(t_fail, system.car_position(t_fail), t_fail * scenario.speed_m_s, reason)
            done += n_in
            y = sol.y[:, -1]
    return recorder, None
