"""Issue 12: a user's own controller end to end, and the scorecard that judges it.

* the monolithic engine runs the PID's model module for ``controller_fmu = "pid"`` (and agrees
  with the PID FMU's co-simulation), refuses a user's FMU with exit 2 saying what to run;
* ``summary.json`` names the controller; ``[cosim.controller_parameters]`` reach UTM-01, the PID
  and a user's FMU in both engines, are checked (exit 2 naming the name and the parameters),
  merge name by name and can be swept;
* ``maglev controller build`` makes an fmpy-valid FMU of a pythonfmu class (a plain pythonfmu
  build is not), ``maglev controller check`` finds wrong units, undeclared feedthroughs and a
  controller that does not levitate, and passes ours;
* a controller without the optional rate ports is coupled nearly as well as with them (in
  Gauss-Seidel it steps with the mean of the vehicle's path): at the scorecard's macro step
  (0.25 ms, every controller's) its error is close to the one with the ports, and small;
* ``maglev compare`` of a user's FMU uses a converged co-simulation reference and says so;
* the scorecard writes one row per controller and case, coil power at rest is R i0^2 per circuit.
"""

from __future__ import annotations

import csv
import json
import re
import subprocess
import sys
import zipfile
from pathlib import Path
from xml.etree import ElementTree as ET

import numpy as np
import pytest

import maglev
from orchestrator.cli import main
from orchestrator.controllers import choice
from orchestrator.controllers.check import check_controller
from orchestrator.controllers.coupling import reference_options, without_rate_ports
from orchestrator.controllers.scorecard import Case, run_metrics, run_scorecard, write_scorecard
from orchestrator.coupled import CoupledSystem
from orchestrator.master import run_cosim
from orchestrator.results import EXIT_BAD_INPUT, EXIT_DIVERGED, EXIT_OK
from orchestrator.system import system_for_scenario

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "examples" / "controller_fmu" / "maglev_example_pd_controller.py"
SHORT = {"run": {"run_length_m": 60.0}, "guideway": {"n_spans": 3, "monitor_span": 1}}


def short(**sections) -> maglev.Scenario:
    values = {k: dict(v) for k, v in SHORT.items()}
    for section, table in sections.items():
        values.setdefault(section, {}).update(table)
    return maglev.Scenario("short", **values)


@pytest.fixture(scope="module")
def example_fmu(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The worked example controller, built with `maglev controller build`."""
    out = tmp_path_factory.mktemp("mine")
    assert main(["controller", "build", str(EXAMPLE), "--out", str(out)]) == EXIT_OK
    return out / "MaglevExamplePdController.fmu"


def largest(a: maglev.RunResult, b: maglev.RunResult) -> dict[str, float]:
    return {k: v for k, v in maglev.compare(a, b).differences.items() if v is not None}


# --- the monolithic engine and the controller ----------------------------------------------------
def test_monolithic_engine_runs_the_pid_model() -> None:
    sc = short(cosim={"controller_fmu": "pid"})
    system = CoupledSystem(sc)
    assert system.controller_states == 2 and system.layout.controller.stop - system.layout.controller.start == 16
    mono = maglev.run(sc, engine="monolithic", progress=False)
    cosim = maglev.run(sc, macro_step_s=2.5e-4, progress=False)  # the PID's coupling error is first order
    utm01 = maglev.run(short(), engine="monolithic", progress=False)
    assert mono.summary["controller"] == cosim.summary["controller"] == "pid" and utm01.summary["controller"] == "utm01"
    same = largest(mono, cosim)
    print("PID monolithic vs PID FMU:", {k: f"{100 * v:.3f} %" for k, v in same.items()})
    assert same["airgap"] < 0.01 and same["voltage"] < 0.05  # the same controller in both engines
    other = largest(mono, utm01)
    assert other["voltage"] > 0.5 and other["airgap"] > 0.1  # and not UTM-01's


def test_monolithic_engine_refuses_a_controller_fmu_saying_what_to_run(example_fmu: Path, tmp_path: Path, capsys) -> None:
    scenario = tmp_path / "mine.toml"
    scenario.write_text(f"[run]\nrun_length_m = 30.0\n[guideway]\nn_spans = 2\n[cosim]\ncontroller_fmu = '{example_fmu}'\n")
    out = tmp_path / "out"
    assert main(["run", str(scenario), "--engine", "monolithic", "--out", str(out), "--quiet"]) == EXIT_BAD_INPUT
    err = capsys.readouterr().err
    assert "controller_fmu" in err and "--engine cosim" in err and "maglev compare" in err and "Traceback" not in err
    assert not out.exists()  # refused before any output
    with pytest.raises(maglev.ScenarioError, match="cannot look inside an FMU"):
        maglev.sweep({"run.speed_kmh": [100.0]}, base=maglev.load(scenario), engine="monolithic", workers=1)
    with pytest.raises(maglev.ScenarioError, match="does not use"):  # a co-simulation setting swept with the monolithic engine
        maglev.sweep({"cosim.macro_step_s": [1e-3, 5e-4]}, base=short(), engine="monolithic", workers=1)
    with pytest.raises(maglev.ScenarioError, match="rate_outputs"):
        maglev.run(short(cosim={"controller_parameters": {"rate_outputs": "secant"}}), engine="monolithic")


def test_summary_names_a_user_fmu_by_file_and_guid(example_fmu: Path, tmp_path: Path) -> None:
    """... and a sweep's fingerprint knows it: a rebuilt FMU at the same path is run again."""
    import shutil

    from fmpy import read_model_description

    from orchestrator.sweep import make_spec

    result = maglev.run(short(cosim={"controller_fmu": str(example_fmu)}), progress=False)
    guid = read_model_description(str(example_fmu)).guid
    assert result.status == "ok" and result.summary["controller"] == f"{example_fmu.name} (GUID {guid})"
    copy = tmp_path / example_fmu.name
    shutil.copy2(example_fmu, copy)
    spec = make_spec(short(cosim={"controller_fmu": str(copy)}), {"run.speed_kmh": 300.0}, "cosim", False)
    before = spec.fingerprint
    rebuilt = maglev.build_controller(EXAMPLE, tmp_path)  # the same class, a new GUID, the same path
    assert rebuilt.path == copy and read_model_description(str(copy)).guid != guid and spec.fingerprint != before


# --- controller parameters -------------------------------------------------------------------------
def test_controller_parameters_reach_both_engines() -> None:
    """A changed UTM-01 gain and a changed PID gain change the run, equally in both engines."""
    for controller, params in ((None, {"k1": 45.0}), ("pid", {"kd": 1400.0, "ki": 50000})):
        base = short(cosim={"controller_fmu": controller})
        changed = base.with_values(cosim={"controller_parameters": params})
        runs = {
            (e, p): maglev.run(sc, engine=e, progress=False)
            for e in ("monolithic", "cosim")
            for p, sc in ((0, base), (1, changed))
        }
        effect = largest(runs[("monolithic", 0)], runs[("monolithic", 1)])
        agree = largest(runs[("monolithic", 1)], runs[("cosim", 1)])
        print(controller, params, "effect", {k: f"{100 * v:.2f} %" for k, v in effect.items()})
        print(controller, params, "engines", {k: f"{100 * v:.3f} %" for k, v in agree.items()})
        for response in ("airgap", "current", "carbody_acc"):
            assert effect[response] > 0.02  # the gain changed the run ...
            assert agree[response] < 0.1 * effect[response]  # ... the same way in both engines
    system = system_for_scenario(short(cosim={"controller_parameters": {"k1": 45.0}}))
    assert system.units["controller"].parameters["k1"] == 45.0 and system.units["controller"].parameters["k2"] == 495.0


def test_controller_parameters_of_a_user_fmu(example_fmu: Path) -> None:
    mine = short(cosim={"controller_fmu": str(example_fmu)})
    undamped = maglev.run(mine, controller_parameters={"kd": 0.0, "ka": 0.0}, progress=False)
    assert maglev.run(mine, progress=False).status == "ok" and undamped.status == "diverged"  # the values reached the FMU
    with pytest.raises(maglev.ScenarioError, match=r"has no parameter 'kq'; its parameters: kp \(Real\), kd \(Real\)"):
        mine.with_values(cosim={"controller_parameters": {"kq": 1.0}})


def test_unknown_or_mistyped_controller_parameters_exit_2_naming_them(tmp_path: Path, capsys) -> None:
    with pytest.raises(maglev.ScenarioError, match=r"k7 = 1.0: the UTM-01 controller has no parameter 'k7'; its parameters: k1"):
        short(cosim={"controller_parameters": {"k7": 1.0}})
    with pytest.raises(maglev.ScenarioError, match=r"kp = 'stiff': expected a number \(the parameter is Real\)"):
        short(cosim={"controller_fmu": "pid", "controller_parameters": {"kp": "stiff"}})
    with pytest.raises(maglev.ScenarioError, match=r"T2 = -0.1 is a time constant"):
        short(cosim={"controller_parameters": {"T2": -0.1}})
    scenario = tmp_path / "bad.toml"
    scenario.write_text("[run]\nrun_length_m = 30.0\n[cosim.controller_parameters]\nkp = 1.0\n")
    assert main(["run", str(scenario), "--engine", "monolithic", "--quiet", "--out", str(tmp_path / "o")]) == EXIT_BAD_INPUT
    err = capsys.readouterr().err
    assert "kp" in err and "k1 (Real)" in err and "V3 (Real)" in err


def test_controller_parameters_merge_name_by_name_and_sweep() -> None:
    base = short(cosim={"controller_fmu": "pid", "controller_parameters": {"ka": 12.0, "kd": 900.0}})
    merged = base.with_values(cosim={"controller_parameters": {"kd": 1100.0}})
    assert merged.values["cosim"]["controller_parameters"] == {"ka": 12.0, "kd": 1100.0}
    assert base.with_values(cosim={"controller_parameters": {"kd": None}}).values["cosim"]["controller_parameters"] == {
        "ka": 12.0
    }
    table = maglev.sweep({"cosim.controller_parameters.kd": [800.0, 1500.0]}, base=base, engine="monolithic", workers=1)
    assert list(table.index) == ["kd-800", "kd-1500"] and (table["controller"] == "pid").all()
    assert table.loc["kd-800", "voltage_dev_max_v"] != table.loc["kd-1500", "voltage_dev_max_v"]
    with pytest.raises(maglev.ScenarioError, match="controller_parameters.<name>"):
        maglev.sweep({"cosim.controller_parameters": [1.0]}, base=base, engine="monolithic", workers=1)


def test_the_gain_sweep_file_and_a_bisection_over_a_cosimulation_setting(tmp_path: Path) -> None:
    from orchestrator.sweep import expand_runs, load_sweep, stability_cases

    definition = load_sweep(ROOT / "scenarios" / "sweeps" / "utm01_gains.toml")
    specs = expand_runs(definition, "monolithic")
    gains = {
        (s.scenario_values["cosim"]["controller_parameters"]["k1"], s.scenario_values["cosim"]["controller_parameters"]["k4"])
        for s in specs
    }
    assert len(specs) == len(gains) == 9 and all(
        s.scenario_values["cosim"]["controller_parameters"]["k5"] == 49500.0 for s in specs
    )
    path = tmp_path / "bisect_step.toml"
    path.write_text('[grid]\n"run.speed_kmh" = [300.0]\n[bisect]\nkey = "cosim.macro_step_s"\nlow = 0.0002\nhigh = 0.002\n')
    with pytest.raises(maglev.ScenarioError, match="cosim.macro_step_s: co-simulation settings"):
        stability_cases(load_sweep(path), "monolithic", tmp_path)


def test_payload_keeps_equilibrium_and_raises_the_current() -> None:
    """A heavier car body: the static force carries it (equilibrium stays at zero on a rigid,
    smooth track in both engines), i0 grows with the square root of the weight."""
    from orchestrator.sweep import make_spec

    sc = short(vehicle={"payload_kg": 5000.0}, guideway={"rigid": True}, irregularity={"profile": "none"})
    vp, empty = sc.vehicle_params(), short().vehicle_params()
    weight = (vp.car_mass_kg + 4 * vp.bogie_mass_kg) / (empty.car_mass_kg + 4 * empty.bogie_mass_kg)
    assert vp.nominal_current_a == pytest.approx(empty.nominal_current_a * np.sqrt(weight))
    assert vp.static_magnet_force_n == pytest.approx(empty.static_magnet_force_n * weight)
    for engine in ("monolithic", "cosim"):
        result = maglev.run(sc, engine=engine, progress=False)
        assert np.abs(result.channels["airgap"]).max() < 1e-12 and np.abs(result.channels["current"]).max() < 1e-9
    spec = make_spec(short(), {"run.speed_kmh": 300.0}, "monolithic", False)
    values = dict(spec.scenario_values, vehicle={k: v for k, v in spec.scenario_values["vehicle"].items() if k != "payload_kg"})
    import dataclasses

    assert spec.fingerprint == dataclasses.replace(spec, scenario_values=values).fingerprint  # earlier sweeps stay valid


# --- build and check --------------------------------------------------------------------------------
def test_build_gives_a_valid_fmu_where_plain_pythonfmu_does_not(example_fmu: Path, tmp_path: Path) -> None:
    from fmpy import read_model_description
    from fmpy.validation import validate_fmu

    subprocess.run(
        [sys.executable, "-m", "pythonfmu", "build", "-f", str(EXAMPLE), "-d", str(tmp_path)], check=True, capture_output=True
    )
    assert validate_fmu(str(tmp_path / example_fmu.name))  # pythonfmu alone: no ModelStructure fmpy accepts
    assert validate_fmu(str(example_fmu)) == []
    md = read_model_description(str(example_fmu))
    deps = {u.variable.name: sorted(d.name for d in u.dependencies) for u in md.outputs}
    assert deps == {f"voltage[{c}]": [f"acc[{c}]", f"gap[{c}]"] for c in range(1, 9)}
    units = {v.name: v.unit for v in md.modelVariables}
    assert units["gap[3]"] == "m" and units["acc[1]"] == "m/s2" and units["voltage[8]"] == "V" and units["kp"] == "V/m"


def test_build_of_a_class_without_declared_dependencies(tmp_path: Path) -> None:
    """No output_dependencies(): every output declared on every input, still valid."""
    text = EXAMPLE.read_text().replace("def output_dependencies", "def _not_declared")
    script = tmp_path / "maglev_test_undeclared_controller.py"
    script.write_text(text.replace("class MaglevExamplePdController", "class MaglevTestUndeclaredController"))
    built = maglev.build_controller(script, tmp_path / "out")
    assert any("not declared" in note for note in built.notes)
    from fmpy import read_model_description

    md = read_model_description(str(built.path))
    assert all(len(u.dependencies) == 16 for u in md.outputs)
    report = check_controller(built.path)
    deps = next(i for i in report.items if i.name == "dependencies")
    assert report.exit_code == 0 and deps.verdict == "pass" and "8 declare more than measured (conservative)" in deps.text
    with pytest.raises(maglev.ScenarioError, match="no such Python file"):
        maglev.build_controller(tmp_path / "missing.py")


def test_check_passes_our_controllers_and_the_example(example_fmu: Path) -> None:
    from fmus.build import ensure_fmus

    paths = ensure_fmus(keys=["controller", "pid_controller"])
    for fmu in (paths["controller"], paths["pid_controller"], example_fmu):
        report = check_controller(fmu)
        print(report.text())
        assert report.verdict == "pass" and report.exit_code == 0
        step = report.measured["step"]
        assert 0 < step["settling_time_s"] < 1.0 and step["voltage_dev_max_v"] > 1.0  # it had to act
        assert report.measured["rest"]["airgap_dev_max_m"] <= 1e-6
    optional = next(i for i in report.items if i.name == "interface").details[0]
    assert "acc_rate, gap_rate, voltage_rate absent" in optional


def _rewritten(fmu: Path, out: Path, transform) -> Path:
    """A copy of ``fmu`` with its modelDescription.xml changed by ``transform(root)`` (an FMU
    as another tool might write it)."""
    with zipfile.ZipFile(fmu) as src, zipfile.ZipFile(out, "w") as dst:
        for item in src.infolist():
            data = src.read(item.filename)
            if item.filename == "modelDescription.xml":
                root = ET.fromstring(data)
                transform(root)
                data = ET.tostring(root, encoding="UTF-8", xml_declaration=True)
            dst.writestr(item, data)
    return out


def test_check_finds_wrong_units_and_undeclared_feedthrough(example_fmu: Path, tmp_path: Path) -> None:
    def millimetres(root: ET.Element) -> None:
        unit = ET.SubElement(root.find("UnitDefinitions"), "Unit", name="mm")
        ET.SubElement(unit, "BaseUnit", m="1", factor="0.001")
        for sv in root.find("ModelVariables"):
            if sv.get("name").startswith("gap["):
                sv[0].set("unit", "mm")

    def no_feedthrough(root: ET.Element) -> None:
        for unknown in root.find("ModelStructure/Outputs"):
            unknown.set("dependencies", "")

    report = check_controller(_rewritten(example_fmu, tmp_path / "mm.fmu", millimetres))
    units = next(i for i in report.items if i.name == "units")
    assert units.verdict == "fail" and "gap[1..8]: unit 'mm' is 0.001 m" in units.details[0] and report.exit_code == 2
    report = check_controller(_rewritten(example_fmu, tmp_path / "stale.fmu", no_feedthrough))
    deps = next(i for i in report.items if i.name == "dependencies")
    assert deps.verdict == "fail" and "voltage[1] moves with acc[1], gap[1] but declares nothing" in deps.details[0]
    assert report.exit_code == 2


def test_check_of_a_controller_that_does_not_levitate_exits_3(example_fmu: Path, capsys) -> None:
    assert main(["controller", "check", str(example_fmu), "--parameter", "kd=0", "--parameter", "ka=0"]) == EXIT_DIVERGED
    out = capsys.readouterr().out
    assert re.search(r"FAIL\s+1 mm gap step", out) and "NOT USABLE" in out
    assert main(["controller", "check", str(example_fmu), "--parameter", "kq=1"]) == EXIT_BAD_INPUT
    assert "kq = 1: no such parameter" in capsys.readouterr().out


# --- coupling of a controller without rate ports, and the compare reference -------------------------
def test_a_controller_without_rate_ports_is_coupled_fairly() -> None:
    """The PID with and without its rate ports, against its own monolithic run: the error
    falls with the macro step, and at the scorecard's (0.25 ms) the PID without ports is
    within 1.3x the error with them and within 1 % of peak on gap, car body and current."""
    sc = short(cosim={"controller_fmu": "pid"}, run={"run_length_m": 100.0}, guideway={"n_spans": 5, "monitor_span": 2})
    mono = maglev.run(sc, engine="monolithic", progress=False)
    full, bare = system_for_scenario(sc), without_rate_ports(system_for_scenario(sc))
    err = {
        (ports, h): largest(mono, run_cosim(sc, macro_step_s=h, system=system))
        for ports, system in (("all", full), ("none", bare))
        for h in (1e-3, 2.5e-4)
    }
    for key, e in err.items():
        print(key, {k: f"{100 * v:.3f} %" for k, v in e.items()})
    for response in ("airgap", "carbody_acc", "current", "voltage"):
        for ports in ("all", "none"):
            assert err[(ports, 2.5e-4)][response] < 0.5 * err[(ports, 1e-3)][response], (ports, response)
        assert err[("none", 2.5e-4)][response] <= 1.3 * err[("all", 2.5e-4)][response], response
    assert max(err[("none", 2.5e-4)][k] for k in ("airgap", "carbody_acc", "current")) < 0.01


def test_compare_of_a_user_fmu_uses_a_converged_cosimulation_reference(example_fmu: Path, tmp_path: Path) -> None:
    scenario = tmp_path / "mine.toml"
    scenario.write_text(f"[run]\nrun_length_m = 40.0\n[guideway]\nn_spans = 2\n[cosim]\ncontroller_fmu = '{example_fmu}'\n")
    out = tmp_path / "cmp"
    assert main(["compare", str(scenario), "--out", str(out), "--quiet"]) == EXIT_OK
    report = json.loads((out / "compare.json").read_text())
    ref = report["reference_settings"]
    assert (
        ref["engine"] == "cosim-gauss-seidel" and ref["macro_step_s"] == reference_options(maglev.load(scenario))["macro_step_s"]
    )
    assert ref["macro_step_s"] == pytest.approx(0.25e-3) and ref["controller"].startswith(example_fmu.name)
    check, diff = report["reference_check"], report["largest_difference_rel_peak"]
    assert check["macro_step_s"] == pytest.approx(0.5e-3)
    # converged: the reference moves less between 0.5 and 0.25 ms than the 1 ms run differs from it
    assert all(check["largest_difference_rel_peak"][k] < 0.5 * diff[k] for k in ("airgap", "current", "voltage"))


# --- the scorecard ------------------------------------------------------------------------------------
def test_scorecard_rows_files_and_coil_power(example_fmu: Path, tmp_path: Path) -> None:
    rest = {"guideway": {"rigid": True}, "irregularity": {"profile": "none"}}
    cases = (
        Case("rest", "rigid smooth track", rest),
        Case("rough", "KIMM02, 40 m", {}),
        Case(
            "critical",
            "critical speed",
            {"irregularity": {"profile": "KIMM03", "scale": 2.5}, "run": {"run_length_m": 50.0}},
            bisect={"key": "run.speed_kmh", "low": 100.0, "high": 400.0, "scan_step": 100.0, "tolerance": 50.0},
        ),
    )
    base = maglev.Scenario("base", run={"run_length_m": 40.0}, guideway={"n_spans": 3, "monitor_span": 1})
    card = run_scorecard([example_fmu], builtin=("utm01",), workers=2, cases=cases, base=base)
    paths = write_scorecard(card, tmp_path)
    with paths["csv"].open() as fh:
        rows = list(csv.DictReader(fh))
    assert [(r["controller"], r["case"]) for r in rows] == [
        (c, case.name) for c in ("UTM-01", "MaglevExamplePdController") for case in cases
    ]
    by = {(r["controller"], r["case"]): r for r in rows}
    # the same macro step for every controller, with the rate ports (UTM-01) or without (the example)
    steps = {float(by[(name, "rough")]["macro_step_s"]) for name in ("UTM-01", "MaglevExamplePdController")}
    assert steps == {2.5e-4}
    for name in ("UTM-01", "MaglevExamplePdController"):
        at_rest = by[(name, "rest")]
        vp, speed = base.vehicle_params(), base.speed_m_s
        static_w = 8 * vp.resistance_ohm * vp.nominal_current_a**2  # R i0^2 per circuit
        assert float(at_rest["coil_power_mean_kw"]) == pytest.approx(static_w * 1e-3, rel=1e-9)
        assert float(at_rest["coil_energy_kj_per_km"]) == pytest.approx(static_w / speed, rel=1e-6)  # P * (1 km / V)
        assert at_rest["levitation"] == "kept" and float(at_rest["airgap_dev_peak_mm"]) < 1e-9
        rough = by[(name, "rough")]
        mean_w = float(rough["coil_power_mean_kw"]) * 1e3
        assert float(rough["coil_energy_kj_per_km"]) == pytest.approx(mean_w / speed, rel=0.01)  # the same power, integrated
        assert float(rough["coil_power_max_kw"]) > float(rough["coil_power_mean_kw"]) > 0
        crit = by[(name, "critical")]
        assert crit["critical_speed_result"] in ("diverges", "stable", "diverges at low")
        if crit["critical_speed_result"] == "diverges":
            assert 0 < float(crit["critical_speed_kmh"]) - float(crit["last_stable_kmh"]) <= 50.0
            assert crit["levitation"].endswith(" m)") and "km/h" in crit["levitation"]
    text = paths["md"].read_text()
    assert "| levitation | kept | kept |" in text and "## critical: critical speed" in text
    assert paths["png"].stat().st_size > 20_000
    info = json.loads(paths["json"].read_text())
    assert [c["name"] for c in info["controllers"]] == ["UTM-01", "MaglevExamplePdController"]


def test_scorecard_metrics_on_one_time_grid() -> None:
    """A run at the scorecard's macro step (0.25 ms) is measured on the 1 ms grid of the
    monolithic engine's outputs: its metrics are those of every fourth sample, not of all
    (the extra samples would find higher peaks of the spiky voltage)."""
    from orchestrator.results import RunResult

    run = maglev.run(short(), macro_step_s=2.5e-4, progress=False)
    every_fourth = RunResult(run.scenario, run.engine, run.time[::4], {k: v[::4] for k, v in run.channels.items()})
    assert np.allclose(every_fourth.time, np.arange(len(every_fourth.time)) * 1e-3)
    ma, mb = run_metrics(run), run_metrics(every_fourth)
    for key in ("airgap_dev_peak_mm", "voltage_dev_max_v", "sperling_wz", "coil_energy_kj_per_km"):
        assert ma[key] == pytest.approx(mb[key], rel=1e-12), key

def test_results_doc_names_the_new_keys_and_columns() -> None:
    doc = (ROOT / "docs" / "results.md").read_text()
    first_cells = re.findall(r"^\| ([^|]*`[^|]*) \|", doc, flags=re.M)  # a table row's first cell
    documented = {name for cell in first_cells for name in re.findall(r"`([^`]+)`", cell)}
    columns = set(run_metrics(maglev.run(short(), progress=False))) | {"controller", "case", "levitation", "macro_step_s"}
    columns |= {"controller_id", "rate_ports", "description", "critical_speed_kmh", "critical_speed_result", "last_stable_kmh"}
    assert not columns - documented, sorted(columns - documented)
    assert {"reference_settings", "reference_check"} <= documented


def test_choice_of_controller_names() -> None:
    assert choice.builtin_model(short()).name == "utm01"
    assert choice.builtin_model(short(cosim={"controller_fmu": "pid"})).name == "pid"
    assert choice.builtin_model(short(cosim={"controller_fmu": "mine.fmu"})) is None
    # our FMUs' parameters are the model's dataclass fields (+ rate_outputs), in the FMU's order
    from fmpy import read_model_description

    from fmus.build import ensure_fmus

    for key, model in (("controller", choice.MODELS["utm01"]), ("pid_controller", choice.MODELS["pid"])):
        md = read_model_description(str(ensure_fmus(keys=[key])[key]))
        params = [(v.name, v.type) for v in md.modelVariables if v.causality == "parameter"]
        assert params == [(p.name, p.type) for p in choice.model_parameters(model).values()]
