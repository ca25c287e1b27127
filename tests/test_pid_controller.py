"""The PID controller FMU (an alternative to UTM-01) and the checks on a user's controller FMU.

* stability of the linearised vehicle + PID channels on a rigid guideway (eigenvalues),
  assembled from the model modules (no physics written here);
* the built FMU passes fmpy's validation and declares voltage[c] <- acc[c], gap[c];
* ``[cosim] controller_fmu = "pid"`` keeps the vehicle levitated on the Fig. 7 case, and a
  PID without its damping terms diverges with status "diverged";
* controller FMUs that lack a required variable or have it with the wrong causality are
  rejected before the run, with a message that names the variable (docs/own_controller.md).
"""

from __future__ import annotations

import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from fmus.build import ensure_fmus, validate
from fmus.controller_pid import maglev_pid_controller_model as pid
from fmus.vehicle import maglev_vehicle_model as veh
from orchestrator.cli import main
from orchestrator.fmu_unit import CosimError
from orchestrator.master import run_cosim
from orchestrator.results import EXIT_BAD_INPUT
from orchestrator.scenario import Scenario, load_scenario
from orchestrator.ssp import export_ssp
from orchestrator.system import UnitSpec, system_for_scenario

ROOT = Path(__file__).resolve().parents[1]


def closed_loop_matrix(p: pid.PidParams, vp: veh.VehicleParams, eps: float = 1e-7) -> np.ndarray:
    """Jacobian at equilibrium of vehicle (28 states) + 8 PID channels (16) on a rigid,
    smooth guideway, by central differences of the model modules' right-hand sides."""
    ss = pid.pid_matrices(p)
    nv = veh.STATE_SIZE
    w16, w8 = np.zeros(veh.N_MAGNETS), np.zeros(veh.N_CIRCUITS)

    def rhs(state: np.ndarray) -> np.ndarray:
        yv, xc = state[:nv], state[nv:].reshape(pid.N_CHANNELS, pid.N_STATES)
        resp = veh.respond(yv, w16, w8, w8, vp)
        y = pid.measurements(resp.sensor_acc, resp.sensor_gap)
        dv = pid.voltage(xc, y, ss)
        return np.concatenate((veh.derivatives(yv, resp, dv, vp), pid.derivatives(xc, y, ss).ravel()))

    n = nv + pid.N_CHANNELS * pid.N_STATES
    jac = np.zeros((n, n))
    for i in range(n):
        e = np.zeros(n)
        e[i] = eps
        jac[:, i] = (rhs(e) - rhs(-e)) / (2 * eps)
    return jac


@pytest.mark.parametrize("em_model", ["linear", "nonlinear"])
def test_default_gains_stabilise_the_vehicle(em_model: str) -> None:
    eig = np.linalg.eigvals(closed_loop_matrix(pid.PidParams(), veh.VehicleParams(em_model=em_model)))
    assert len(eig) == 44
    print(f"{em_model}: least stable {eig[np.argmax(eig.real)]:.3f}, fastest |lambda| {np.abs(eig).max():.1f} 1/s")
    assert eig.real.max() < -0.1, eig[np.argmax(eig.real)]
    fast = eig[np.abs(eig) > 20.0]  # the levitation modes (the car body on its springs is slower)
    assert (-fast.real / np.abs(fast)).min() > 0.5  # well damped
    assert np.abs(eig).max() * 1e-3 < 2.5  # inside RK4's stability region at 1 ms


def test_without_gap_rate_feedback_it_is_unstable() -> None:
    """The magnet's negative gap stiffness needs damping: kp and ka alone do not do."""
    eig = np.linalg.eigvals(closed_loop_matrix(pid.PidParams(kd=0.0), veh.VehicleParams()))
    assert eig.real.max() > 0


def test_pid_fmu_is_valid_and_declares_its_feedthrough() -> None:
    from fmpy import read_model_description

    path = ensure_fmus(keys=["pid_controller"])["pid_controller"]
    assert path.name == "maglev_pid_controller.fmu"
    assert validate({"pid": path}) == {"pid": []}
    md = read_model_description(str(path))
    deps = {u.variable.name: sorted(d.name for d in u.dependencies) for u in md.outputs}
    expected = {f"voltage[{c}]": [f"acc[{c}]", f"gap[{c}]"] for c in range(1, 9)}
    expected |= {f"voltage_rate[{c}]": [f"acc[{c}]", f"acc_rate[{c}]", f"gap[{c}]", f"gap_rate[{c}]"] for c in range(1, 9)}
    assert deps == expected
    units = {v.name: v.unit for v in md.modelVariables}
    assert units["kp"] == "V/m" and units["Tf"] == "s" and units["voltage[1]"] == "V" and units["gap[1]"] == "m"


def pid_scenario(length_m: float = 300.0) -> Scenario:
    return load_scenario(ROOT / "scenarios" / "fig7_pid_controller.toml").with_values(
        run={"run_length_m": length_m}, guideway={"n_spans": int(np.ceil(length_m / 25.0)) + 1, "monitor_span": 5}
    )


def test_pid_controller_levitates_on_fig7() -> None:
    """300 m of the Fig. 7 case (the full 750 m: docs/own_controller.md) with the PID FMU."""
    sc = pid_scenario()
    system = system_for_scenario(sc)
    assert system.units["controller"].path.name == "maglev_pid_controller.fmu"
    result = run_cosim(sc, progress=False, system=system)
    assert result.status == "ok", result.divergence
    gap = np.abs(result.channels["airgap"]).max()
    print(f"PID, 300 m: peak |air gap| {gap * 1e3:.2f} mm, peak voltage {np.abs(result.channels['voltage']).max():.1f} V")
    assert 1e-4 < gap < 0.004  # half of z0
    assert np.abs(result.channels["current"]).max() < 15.56  # never switches the magnet off


def test_pid_without_damping_diverges_clearly() -> None:
    sc = pid_scenario(100.0)
    system = system_for_scenario(sc)
    ctl = system.units["controller"]
    undamped = replace(system, units={**system.units, "controller": UnitSpec(ctl.path, {"kd": 0.0, "ka": 0.0})})
    result = run_cosim(sc, progress=False, system=undamped)
    assert result.status == "diverged"
    assert result.divergence is not None and result.divergence.time_s < sc.duration_s


# --- a user's controller FMU with a broken interface -----------------------------------------------
BROKEN = """
from pythonfmu import Fmi2Causality, Fmi2Slave, Real


class {cls}(Fmi2Slave):
    description = "test controller with a broken interface"

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.values = {{}}
        for i in range(1, 9):
            for name, causality in (("acc", "input"), ("gap", "input"), ("voltage", "output")):
                key = f"{{name}}[{{i}}]"
                if key == "{var}":
                    if "{causality}" == "missing":
                        continue
                    causality = "{causality}"
                self.values[key] = 0.0
                self.register_variable(
                    Real(
                        key,
                        causality=getattr(Fmi2Causality, causality),
                        getter=lambda key=key: self.values[key],
                        setter=(lambda v, key=key: self.values.__setitem__(key, v)) if causality == "input" else None,
                    )
                )

    def do_step(self, current_time, step_size):
        return True
"""


@pytest.fixture(scope="module")
def broken_controllers(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """Two tiny FMUs, built in a subprocess (pythonfmu in this process may be an FMU's copy)."""
    out = tmp_path_factory.mktemp("broken")
    cases = {
        "missing": ("MaglevNoGap3Controller", "gap[3]", "missing"),
        "causality": ("MaglevGap3OutController", "gap[3]", "output"),
    }
    paths = {}
    for key, (cls, var, causality) in cases.items():
        script = out / f"maglev_broken_{key}_controller.py"  # unique module names (pythonfmu issue 228)
        script.write_text(BROKEN.format(cls=cls, var=var, causality=causality))
        subprocess.run(
            [sys.executable, "-m", "pythonfmu", "build", "-f", str(script), "-d", str(out)], check=True, capture_output=True
        )
        paths[key] = out / f"{cls}.fmu"
    return paths


def test_controller_without_a_required_input_is_rejected_before_the_run(broken_controllers, tmp_path: Path, capsys) -> None:
    fmu = broken_controllers["missing"]
    sc = Scenario.from_dict({"run": {"run_length_m": 30.0}, "guideway": {"n_spans": 2}, "cosim": {"controller_fmu": str(fmu)}})
    with pytest.raises(CosimError, match=r"controller \(MaglevNoGap3Controller.fmu\): has no variable 'gap\[3\]'"):
        run_cosim(sc, progress=False)
    with pytest.raises(CosimError, match=r"'gap\[3\]' must be a Real input"):
        export_ssp(sc, tmp_path / "x.ssp")
    scenario_file = tmp_path / "s.toml"
    scenario_file.write_text(f"[run]\nrun_length_m = 30.0\n[guideway]\nn_spans = 2\n[cosim]\ncontroller_fmu = '{fmu}'\n")
    assert main(["run", str(scenario_file), "--engine", "cosim", "--out", str(tmp_path / "o"), "--quiet"]) == EXIT_BAD_INPUT
    err = capsys.readouterr().err
    assert "gap[3]" in err and not (tmp_path / "o" / "summary.json").exists()


def test_controller_with_an_output_where_an_input_belongs_is_rejected(broken_controllers) -> None:
    fmu = broken_controllers["causality"]
    sc = Scenario.from_dict({"run": {"run_length_m": 30.0}, "guideway": {"n_spans": 2}, "cosim": {"controller_fmu": str(fmu)}})
    with pytest.raises(CosimError, match=r"'gap\[3\]' has causality 'output', needed 'input'"):
        run_cosim(sc, progress=False)
