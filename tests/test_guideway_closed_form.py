"""Guideway alone under one constant force moving across a simply supported span,
against the classical closed-form series solution (Fryba, 'Vibration of solids and
structures under moving loads', undamped case)."""

from __future__ import annotations

import numpy as np
import pytest

from fmus.guideway import maglev_guideway_model as gw


def closed_form_midspan(t: np.ndarray, force_n: float, speed: float, p: gw.GuidewayParams, n_terms: int = 200) -> np.ndarray:
    """Midspan deflection [m] of an undamped simply supported beam under a constant force
    entering at t = 0 with speed ``speed``; free vibration once it has left (t > L/v).

    Each mode: q'' + w^2 q = P A sin(W t), A = sqrt(2/(m L)), W = n pi v / L, so that
    q = P A / (w^2 - W^2) (sin W t - (W/w) sin w t) while the force is on the span.
    """
    L, m = p.span_length_m, p.mass_per_length_kg_m
    A = np.sqrt(2.0 / (m * L))
    n = np.arange(1, n_terms + 1)
    w = (n * np.pi / L) ** 2 * np.sqrt(p.bending_stiffness_nm2 / m)
    W = n * np.pi * speed / L
    t_leave = L / speed
    tt = np.minimum(t, t_leave)[:, None]
    amp = force_n * A / (w**2 - W**2)
    q = amp * (np.sin(W * tt) - (W / w) * np.sin(w * tt))
    qd = amp * (W * np.cos(W * tt) - W * np.cos(w * tt))
    after = (t - t_leave)[:, None].clip(min=0.0)
    q = np.where(t[:, None] > t_leave, q * np.cos(w * after) + qd / w * np.sin(w * after), q)
    return (q * A * np.sin(n * np.pi / 2)).sum(axis=1)


@pytest.mark.parametrize("speed_ratio", [0.1, 0.5])
def test_moving_force_matches_closed_form(speed_ratio: float) -> None:
    # speed_ratio alpha = v / (2 f1 L): 0.1 is quasi-static, 0.5 strongly dynamic
    p = gw.GuidewayParams.from_deflection_ratio(3000, n_spans=1, n_modes=5, damping_ratio=0.0)
    speed = speed_ratio * 2.0 * p.first_frequency_hz * p.span_length_m
    force = np.array([100e3])
    dt = 0.0005
    n_steps = int(1.5 * p.span_length_m / speed / dt)
    q = np.zeros(p.state_shape)
    qd = np.zeros(p.state_shape)
    t = np.arange(n_steps + 1) * dt
    model = [gw.midspan_deflection(q, p)]
    for k in range(n_steps):
        q, qd = gw.advance(q, qd, np.array([speed * k * dt]), speed, force, np.zeros(1), dt, p)
        model.append(gw.midspan_deflection(q, p))
    exact = closed_form_midspan(t, force[0], speed, p)
    peak = np.abs(exact).max()
    assert peak > 0.5 * force[0] * p.span_length_m**3 / (48 * p.bending_stiffness_nm2)  # sanity: near PL^3/48EI
    error = np.abs(np.array(model) - exact).max() / peak
    assert error < 0.01, f"alpha={speed_ratio}: largest error {error:.4%} of peak"


def test_closed_form_tends_to_static_deflection() -> None:
    """The series itself: a very slow crossing peaks at the static P L^3 / (48 EI)."""
    p = gw.GuidewayParams.from_deflection_ratio(3000, n_spans=1, damping_ratio=0.0)
    speed = 0.1  # m/s
    t = np.linspace(0.0, p.span_length_m / speed, 2001)
    peak = closed_form_midspan(t, 1e5, speed, p).max()
    static = 1e5 * p.span_length_m**3 / (48 * p.bending_stiffness_nm2)
    assert peak == pytest.approx(static, rel=1e-3)
