"""Physics checks of the coupled model: equilibrium, stability, limits, solver accuracy."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from fmus.vehicle import maglev_vehicle_model as veh
from orchestrator.coupled import CoupledSystem
from orchestrator.monolithic import run_monolithic
from orchestrator.scenario import Scenario, load_scenario

SCENARIOS = Path(__file__).resolve().parents[1] / "scenarios"
RESPONSES = ("airgap", "carbody_acc", "bogie_acc", "current", "voltage", "deflection_mid")


def scenario(**sections: dict) -> Scenario:
    return Scenario.from_dict(sections)


def largest_relative_difference(a: np.ndarray, b: np.ndarray) -> float:
    """max |a - b| relative to the peak of |b|."""
    return float(np.abs(a - b).max() / np.abs(b).max())


def linearised_matrix(system: CoupledSystem, t: float = -10.0, eps: float = 1e-7) -> np.ndarray:
    """Jacobian of the right-hand side at the equilibrium (central differences)."""
    y0 = system.initial_state()
    n = len(y0)
    jac = np.zeros((n, n))
    for i in range(n):
        e = np.zeros(n)
        e[i] = eps
        jac[:, i] = (system.rhs(t, y0 + e) - system.rhs(t, y0 - e)) / (2 * eps)
    return jac


def test_state_size_matches_paper() -> None:
    """One span, 5 modes: 20 vehicle + 10 girder + 8 currents + 40 controller = 78."""
    system = CoupledSystem(scenario(guideway={"n_spans": 1, "n_modes": 5, "monitor_span": 1}, run={"run_length_m": 10.0}))
    assert system.layout.size == 78


def test_static_equilibrium_stays_at_zero() -> None:
    """No irregularity, rigid guideway: every deviation state stays at zero."""
    sc = scenario(run={"run_length_m": 50.0}, guideway={"rigid": True}, irregularity={"profile": "none"})
    result = run_monolithic(sc, progress=False)
    assert result.status == "ok"
    for key in RESPONSES[:-1] + ("force",):
        data = result.channels[key] - (veh.VehicleParams().static_magnet_force_n if key == "force" else 0.0)
        assert np.abs(data).max() < 1e-9, key


def test_equilibrium_is_a_fixed_point_of_the_rhs() -> None:
    system = CoupledSystem(scenario(guideway={"rigid": True}, irregularity={"profile": "none"}))
    assert np.abs(system.rhs(0.3, system.initial_state())).max() == 0.0


@pytest.mark.parametrize("z0_mm", [8.0, 10.0, 12.0, 16.0])
@pytest.mark.parametrize("em_model", ["linear", "nonlinear"])
def test_linearised_vehicle_and_controller_are_stable(z0_mm: float, em_model: str) -> None:
    """Vehicle + UTM-01 on a rigid guideway at rest: every eigenvalue in the left half plane."""
    sc = scenario(
        run={"em_model": em_model}, vehicle={"z0_mm": z0_mm}, guideway={"rigid": True}, irregularity={"profile": "none"}
    )
    eig = np.linalg.eigvals(linearised_matrix(CoupledSystem(sc)))
    assert len(eig) == 68
    assert eig.real.max() < -0.1, f"least stable eigenvalue {eig[np.argmax(eig.real)]}"
    # and RK4 at 1 ms stays inside its stability region (|lambda h| < 2.78 on the real axis)
    assert np.abs(eig).max() * 1e-3 < 2.5


def test_open_loop_magnet_is_unstable() -> None:
    """Without the controller the EMS is unstable: the gap stiffness k_z is negative."""
    p = veh.VehicleParams()
    f0 = veh.magnet_force(np.zeros(8), np.zeros(16), p)
    f1 = veh.magnet_force(np.zeros(8), np.full(16, 1e-6), p)
    assert np.all(f1 < f0)  # larger gap, weaker pull: a bogie that drops keeps dropping


def test_nonlinear_force_and_current_reduce_to_linear_for_small_deviations() -> None:
    p_lin, p_non = veh.VehicleParams(em_model="linear"), veh.VehicleParams(em_model="nonlinear")
    rng = np.random.default_rng(1)
    di, dz = rng.normal(0, 1e-3, 8), rng.normal(0, 1e-7, 16)
    f_lin, f_non = veh.magnet_force(di, dz, p_lin), veh.magnet_force(di, dz, p_non)
    assert np.allclose(f_non - p_non.static_magnet_force_n, f_lin - p_lin.static_magnet_force_n, rtol=1e-3)
    g, gd, dv = rng.normal(0, 1e-7, 8), rng.normal(0, 1e-4, 8), rng.normal(0, 1e-2, 8)
    assert np.allclose(veh.current_rate(di, g, gd, dv, p_non), veh.current_rate(di, g, gd, dv, p_lin), rtol=1e-3)


def _linear_and_nonlinear(base: dict) -> dict[str, float]:
    results = {
        em: run_monolithic(Scenario.from_dict({**base, "run": {**base["run"], "em_model": em}}), progress=False)
        for em in ("linear", "nonlinear")
    }
    assert all(r.status == "ok" for r in results.values())
    return {k: largest_relative_difference(results["nonlinear"].channels[k], results["linear"].channels[k]) for k in RESPONSES}


def test_linear_equals_nonlinear_for_tiny_gap_deviations() -> None:
    """Irregularity / 1000 on a very stiff girder (f1 = 100 Hz): the two models agree within 1 %."""
    tiny = {
        "run": {"run_length_m": 60.0},
        "guideway": {"n_spans": 3, "n_modes": 1, "mass_t_per_m": 3.36, "first_frequency_hz": 100.0, "monitor_span": 2},
        "irregularity": {"profile": "KIMM02", "scale": 1e-3},
    }
    diff = _linear_and_nonlinear(tiny)
    assert max(diff.values()) < 0.01, diff


def test_linear_and_nonlinear_differ_on_a_real_girder_with_poor_roughness() -> None:
    """KIMM03 on the ratio-3000 girder: gap deviations are a good part of z0, the models part."""
    real = {"run": {"run_length_m": 60.0}, "guideway": {"n_spans": 3, "monitor_span": 2}, "irregularity": {"profile": "KIMM03"}}
    diff = _linear_and_nonlinear(real)
    assert diff["voltage"] > 0.05 and diff["current"] > 0.02, diff


def test_contact_stops_the_run_as_diverged() -> None:
    """A roughness far beyond z0 drives a magnet onto the rail: status diverged, data kept."""
    sc = scenario(run={"run_length_m": 100.0}, guideway={"n_spans": 5}, irregularity={"profile": "KIMM03", "scale": 3.0})
    result = run_monolithic(sc, progress=False)
    assert result.status == "diverged"
    d = result.divergence
    assert d is not None and d.reason == "contact" and 1 <= d.magnet <= 16
    assert 0 < d.time_s < sc.duration_s
    assert len(result.time) == int(round(d.time_s / sc.time_step_s)) + 1
    assert np.all(np.isfinite(result.channels["airgap"][:-1]))
    assert (sc.vehicle_params().nominal_gap_m + result.channels["airgap"][-1]).min() <= 0


@pytest.mark.slow
def test_adaptive_solver_and_rk4_agree_on_fig7() -> None:
    """The paper's RK4 at 1 ms against DOP853 at tight tolerance, Fig. 7 case, within 1 % of peak."""
    sc = load_scenario(SCENARIOS / "fig7_kimm02_300kmh.toml")
    rk4 = run_monolithic(sc, solver="rk4", progress=False)
    ref = run_monolithic(sc, solver="adaptive", progress=False)
    assert rk4.status == ref.status == "ok"
    for key in RESPONSES:
        assert largest_relative_difference(rk4.channels[key], ref.channels[key]) < 0.01, key
