"""The co-simulation master: agreement with the monolithic reference, exchange ordering,
and what happens with bad connections, failing FMUs and diverging runs."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import zipfile
from dataclasses import replace
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from orchestrator.cli import main
from orchestrator.compare import largest_differences
from orchestrator.exchange import exchange_plan
from orchestrator.fmu_unit import CosimError, FmuFailure, unpack_fmu
from orchestrator.master import run_cosim
from orchestrator.monolithic import run_monolithic
from orchestrator.results import EXIT_DIVERGED, EXIT_ERROR
from orchestrator.scenario import Scenario, load_scenario
from orchestrator.system import Connection, UnitSpec, system_for_scenario

ROOT = Path(__file__).resolve().parents[1]
SHORT = {"run": {"run_length_m": 60.0}, "guideway": {"n_spans": 3, "monitor_span": 1}}


@pytest.fixture(scope="module")
def short_runs() -> tuple[Scenario, object]:
    sc = Scenario.from_dict(SHORT)
    return sc, run_monolithic(sc, progress=False)


def test_short_run_agrees_with_monolithic(short_runs) -> None:
    """At 1 ms: Gauss-Seidel with secant rates, and our Jacobi at the consistent point with
    the FMUs' lookahead secants, within 0.5 % of peak on gap, car body, deflection and
    current, 2 % on bogie acceleration, 10 % on voltage; the generic Jacobi of other tools
    (jacobi-plain) within issue 11's targets: 2 %, bogie 5 %, voltage 25 %."""
    sc, mono = short_runs
    for scheme in ("gauss-seidel", "jacobi"):
        d = largest_differences(run_cosim(sc, progress=False, scheme=scheme), mono)
        assert max(d["airgap"], d["carbody_acc"], d["deflection_mid"], d["current"]) < 0.005, (scheme, d)
        assert d["bogie_acc"] < 0.02 and d["voltage"] < 0.10, (scheme, d)
    plain = largest_differences(run_cosim(sc, progress=False, scheme="jacobi-plain"), mono)
    assert max(plain["airgap"], plain["carbody_acc"], plain["deflection_mid"], plain["current"]) < 0.02, plain
    assert plain["bogie_acc"] < 0.05 and plain["voltage"] < 0.25, plain


def test_corrector_pass_with_rollback_reduces_voltage_error(short_runs) -> None:
    """One corrector pass (FMU states set back, the step repeated with the secants of the
    first pass, the voltage's included) halves the voltage and bogie acceleration error."""
    sc, mono = short_runs
    plain = largest_differences(run_cosim(sc, progress=False, iterations=0), mono)
    corrected = largest_differences(run_cosim(sc, progress=False, iterations=1), mono)
    assert corrected["voltage"] < 0.5 * plain["voltage"], (plain, corrected)
    assert corrected["bogie_acc"] < 0.5 * plain["bogie_acc"], (plain, corrected)


def test_voltage_held_keeps_larger_macro_steps_stable() -> None:
    """Issue 11 regression: with the controller's voltage_rate connected the vehicle followed
    it through the step, which made the loop unstable from 1.5 ms on (the vehicle touched the
    rail at 2 ms). With the voltage held, 2 ms stays within 1 % of peak on the air gap."""
    sc = load_scenario(ROOT / "scenarios" / "quick_100m.toml").with_values(run={"run_length_m": 40.0})
    mono = run_monolithic(sc, progress=False)
    for scheme in ("gauss-seidel", "jacobi"):
        result = run_cosim(sc, progress=False, scheme=scheme, macro_step_s=2e-3)
        assert result.status == "ok", (scheme, result.divergence)
        assert largest_differences(result, mono)["airgap"] < 0.01, scheme


@pytest.mark.slow
def test_fig7_cosim_agrees_with_monolithic_and_converges_with_the_macro_step() -> None:
    """Issue 4: the Fig. 7 case, nonlinear, within 2 % of peak on air gap, car body
    acceleration and midspan deflection at 1 ms, and closer at 0.5 ms."""
    sc = load_scenario(ROOT / "scenarios" / "fig7_kimm02_300kmh.toml")
    mono = run_monolithic(sc, progress=False)
    at_1ms = largest_differences(run_cosim(sc, progress=False, macro_step_s=1e-3), mono)
    at_05ms = largest_differences(run_cosim(sc, progress=False, macro_step_s=5e-4), mono)
    print("1 ms:", at_1ms, "\n0.5 ms:", at_05ms)
    for key in ("airgap", "carbody_acc", "deflection_mid"):
        assert at_1ms[key] < 0.02, (key, at_1ms)
        assert at_05ms[key] < at_1ms[key], (key, at_1ms, at_05ms)


def test_exchange_order_follows_declared_dependencies() -> None:
    sc = Scenario.from_dict(SHORT)
    system = system_for_scenario(sc)
    from orchestrator.master import CoSimulation

    cosim = CoSimulation(system)
    try:
        order = [(t.src, t.dst) for t in cosim.plan]
    finally:
        cosim.free()
    # the surface first (the vehicle's outputs feed through from it), the controller's
    # voltage only after it got the accelerations; the forces need the surface only (their
    # rate, read with them, takes the voltage as it stands: orchestrator/exchange.py)
    assert order.index(("guideway", "vehicle")) < order.index(("vehicle", "controller"))
    assert order.index(("vehicle", "controller")) < order.index(("controller", "vehicle"))
    assert order.index(("guideway", "vehicle")) < order.index(("vehicle", "guideway"))
    assert len(order) == 4  # one transfer per pair of units: rates ride with their values


def _stub_unit(outputs: dict[str, set[str] | None], inputs: list[str]) -> SimpleNamespace:
    variables = {n: SimpleNamespace(causality="output") for n in outputs}
    variables.update({n: SimpleNamespace(causality="input") for n in inputs})
    return SimpleNamespace(direct_dependencies=lambda: outputs, variables=variables, refs=lambda names: list(range(len(names))))


def test_algebraic_loop_is_reported() -> None:
    units = {"a": _stub_unit({"y": {"u"}}, ["u"]), "b": _stub_unit({"v": {"w"}}, ["w"])}
    conns = [Connection("a", "y", "b", "w"), Connection("b", "v", "a", "u")]
    with pytest.raises(CosimError, match="algebraic loop"):
        exchange_plan(units, conns)
    # without the feedthrough in b there is no loop
    units["b"] = _stub_unit({"v": set()}, ["w"])
    assert len(exchange_plan(units, conns)) == 2


def test_mismatched_connection_names_the_fmu_and_the_variable() -> None:
    sc = Scenario.from_dict(SHORT)
    system = system_for_scenario(sc)
    bad_name = replace(system, connections=[*system.connections, Connection("vehicle", "gapp[1]", "controller", "gap[1]")])
    with pytest.raises(CosimError, match=r"vehicle .*'gapp\[1\]'"):
        run_cosim(sc, progress=False, system=bad_name)
    bad_causality = replace(
        system, connections=[*system.connections, Connection("vehicle", "voltage[1]", "guideway", "force[1]")]
    )
    with pytest.raises(CosimError, match=r"'voltage\[1\]' has causality 'input', needed 'output'"):
        run_cosim(sc, progress=False, system=bad_causality)


def test_missing_fmu_and_unknown_parameter() -> None:
    sc = Scenario.from_dict(SHORT)
    system = system_for_scenario(sc)
    missing = replace(system, units={**system.units, "controller": UnitSpec(Path("/no/such/controller.fmu"))})
    with pytest.raises(CosimError, match="controller: FMU file"):
        run_cosim(sc, progress=False, system=missing)
    vehicle = system.units["vehicle"]
    typo = replace(system, units={**system.units, "vehicle": UnitSpec(vehicle.path, {**vehicle.parameters, "z_0": 0.01})})
    with pytest.raises(CosimError, match="vehicle .*no parameter 'z_0'"):
        run_cosim(sc, progress=False, system=typo)


@pytest.fixture(scope="module")
def faulty_controller(tmp_path_factory: pytest.TempPathFactory) -> Path:
    # built in a subprocess: once an FMU has run in this process, `import pythonfmu` may
    # find the copy inside that FMU's resources/, which has no binaries to build with
    out = tmp_path_factory.mktemp("faulty")
    script = ROOT / "tests" / "data" / "maglev_faulty_controller.py"
    subprocess.run(
        [sys.executable, "-m", "pythonfmu", "build", "-f", str(script), "-d", str(out)], check=True, capture_output=True
    )
    return out / "MaglevFaultyController.fmu"


def test_fmu_that_errors_mid_run_stops_the_run_naming_it(faulty_controller: Path, tmp_path: Path, capsys) -> None:
    sc = Scenario.from_dict({**SHORT, "cosim": {"controller_fmu": str(faulty_controller)}})
    with pytest.raises(FmuFailure, match=r"controller \(MaglevFaultyController.fmu\): doStep at t = 0.010000 s"):
        run_cosim(sc, progress=False)
    scenario_file = tmp_path / "faulty.toml"
    scenario_file.write_text(
        f"[run]\nrun_length_m = 60.0\n[guideway]\nn_spans = 3\n[cosim]\ncontroller_fmu = '{faulty_controller}'\n"
    )
    assert main(["run", str(scenario_file), "--engine", "cosim", "--out", str(tmp_path / "o"), "--quiet"]) == EXIT_ERROR
    assert "MaglevFaultyController.fmu" in capsys.readouterr().err


def test_diverging_scenario_stops_with_status_diverged(tmp_path: Path) -> None:
    scenario_file = tmp_path / "div.toml"
    scenario_file.write_text(
        "[run]\nrun_length_m = 100.0\n[guideway]\nn_spans = 5\n[irregularity]\nprofile = 'KIMM03'\nscale = 3.0\n"
    )
    out = tmp_path / "out"
    assert main(["run", str(scenario_file), "--engine", "cosim", "--out", str(out), "--quiet"]) == EXIT_DIVERGED
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "diverged" and summary["engine"].startswith("cosim")
    assert summary["diverged_reason"] == "contact" and 1 <= summary["diverged_magnet"] <= 16
    mono = run_monolithic(load_scenario(scenario_file), progress=False)
    # both engines see the same contact within a few macro steps
    assert abs(summary["diverged_at_s"] - mono.divergence.time_s) < 0.005
    data = np.loadtxt(out / "timeseries.csv", delimiter=",", skiprows=1)
    assert data.shape[0] == int(round(summary["diverged_at_s"] / 1e-3)) + 1


def test_compare_command_writes_report(tmp_path: Path) -> None:
    scenario_file = tmp_path / "c.toml"
    scenario_file.write_text("[run]\nrun_length_m = 40.0\n[guideway]\nn_spans = 2\nmonitor_span = 1\n")
    out = tmp_path / "cmp"
    assert main(["compare", str(scenario_file), "--out", str(out), "--quiet"]) == 0
    report = json.loads((out / "compare.json").read_text())
    diffs = report["largest_difference_rel_peak"]
    assert set(diffs) == {"airgap", "carbody_acc", "bogie_acc", "deflection_mid", "current", "voltage"}
    assert 0 < diffs["airgap"] < 0.01
    assert (out / "compare.png").stat().st_size > 10_000


def test_fmus_are_unpacked_once_per_content(tmp_path: Path) -> None:
    """A kept folder per FMU content (no temporary folder per run; numba's cache of the FMU's
    kernels is found again), a new one when the FMU is rebuilt, the old one removed."""
    fmu = tmp_path / "maglev_controller.fmu"
    shutil.copy(system_for_scenario(Scenario.from_dict(SHORT)).units["controller"].path, fmu)
    other = tmp_path / "maglev_controller-x.fmu"  # another FMU whose name starts the same
    shutil.copy(fmu, other)
    kept = Path(unpack_fmu(other))
    first = Path(unpack_fmu(fmu))
    assert (first / "modelDescription.xml").is_file() and first.parent == tmp_path / ".unpacked"
    assert Path(unpack_fmu(fmu)) == first
    with zipfile.ZipFile(fmu, "a") as z:  # rebuilt: other content
        z.writestr("documentation/note.txt", "rebuilt")
    second = Path(unpack_fmu(fmu))
    assert second != first and (second / "documentation" / "note.txt").is_file()
    assert sorted(p.name for p in (tmp_path / ".unpacked").iterdir()) == sorted([second.name, kept.name])


def test_fmu_given_by_a_relative_path_runs(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    shutil.copy(system_for_scenario(Scenario.from_dict(SHORT)).units["controller"].path, tmp_path / "mine.fmu")
    monkeypatch.chdir(tmp_path)
    assert Path(unpack_fmu(Path("mine.fmu"))).is_absolute()
    sc = Scenario.from_dict({**SHORT, "run": {"run_length_m": 5.0}, "cosim": {"controller_fmu": "mine.fmu"}})
    assert run_cosim(sc, progress=False).status == "ok"
