"""Issues 12 and 22: a user's own controller end to end, from any tool, and the scorecard that judges it.

* the monolithic engine runs the PID's model module for ``controller_fmu = "pid"`` (and agrees
  with the PID FMU's co-simulation), refuses a user's FMU with exit 2 saying what to run;
* ``summary.json`` names the controller, its parameters and a user's FMU's content;
  ``[cosim.controller_parameters]`` reach UTM-01, the PID and a user's FMU in both engines, are
  checked (exit 2 naming the name and the parameters), merge name by name and can be swept;
* an FMU is identified by its content: one rebuilt with the same GUID is run again by a sweep;
* ``maglev controller build`` makes an fmpy-valid FMU of a pythonfmu class (a plain pythonfmu
  build is not), with state rollback when the class implements it; ``maglev controller check``
  finds wrong units, undeclared feedthroughs, a binary this machine cannot load and a
  controller that does not levitate, and passes ours; every other command refuses such an FMU
  with the same words;
* a controller FMU written in plain C with a hand-made modelDescription (tests/data/vendor_controller,
  compiled here) goes through check, run, compare, sweep, export-ssp in fmpy's SSP master (which
  runs its compiled defaults: the export says so) and the scorecard;
* a controller without the optional rate ports is coupled nearly as well as with them (in
  Gauss-Seidel it steps with the mean of the vehicle's path): at the scorecard's macro step
  (0.25 ms, every controller's) its error is close to the one with the ports, and small;
* ``maglev compare`` of a user's FMU uses a converged co-simulation reference and says so;
* the scorecard writes one row per controller and case, coil power at rest is R i0^2 per circuit,
  judges (the best per case, who is better at what) and takes unchanged rows again.
"""

from __future__ import annotations

import csv
import hashlib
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
from orchestrator.controllers import scorecard as scorecard_module
from orchestrator.controllers.check import check_controller
from orchestrator.controllers.coupling import reference_options, without_rate_ports
from orchestrator.controllers.scorecard import Case, run_metrics, run_scorecard, write_scorecard
from orchestrator.coupled import CoupledSystem
from orchestrator.master import run_cosim
from orchestrator.results import EXIT_BAD_INPUT, EXIT_DIVERGED, EXIT_OK
from orchestrator.system import system_for_scenario

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "examples" / "controller_fmu" / "maglev_example_pd_controller.py"
VENDOR = ROOT / "tests" / "data" / "vendor_controller"  # the C controller, as another tool exports one
VENDOR_GUID = "{6f1c3a52-9d0e-4b7a-8f21-3c5e7d9a0b14}"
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


def vendor_fmu(path: Path, kd_default: float | None = None, binary: str | None = None, transform=None) -> Path:
    """The C controller of tests/data/vendor_controller compiled with the system C compiler and
    zipped with its hand-written modelDescription.xml into the FMU ``path`` (the test is
    skipped without a compiler). ``kd_default``: compiled with another default kd (and that
    start value written), the GUID kept, as a hand-made FMU is rebuilt; ``binary``: the
    library's name in the archive (default ``binaries/<platform>/VendorPdController<ext>``);
    ``transform(root)``: a change to the model description."""
    from fmpy import platform, sharedLibraryExtension

    from fmus.build import c_compiler

    cc = c_compiler()
    if cc is None:
        pytest.skip("no C compiler")
    library = path.with_name(f".{path.stem}{sharedLibraryExtension}")
    flags = [] if kd_default is None else [f"-DDEFAULT_KD={kd_default!r}"]
    source = VENDOR / "vendor_pd_controller.c"
    cmd = [*cc, "-std=c99", "-O2", "-Wall", "-Wextra", "-shared", "-fPIC", f"-I{ROOT / 'fmus' / 'native' / 'fmi2'}", *flags]
    subprocess.run([*cmd, "-o", str(library), str(source), "-lm"], check=True, capture_output=True)
    xml = (VENDOR / "modelDescription.xml").read_text()
    if kd_default is not None:
        xml = xml.replace('start="1000.0"', f'start="{kd_default!r}"')  # kd's start value, the only one of 1000
    if transform is not None:
        root = ET.fromstring(xml)
        transform(root)
        xml = ET.tostring(root, encoding="unicode")
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as fmu:
        fmu.writestr("modelDescription.xml", xml)
        fmu.writestr(binary or f"binaries/{platform}/VendorPdController{sharedLibraryExtension}", library.read_bytes())
        fmu.writestr(f"sources/{source.name}", source.read_bytes())
    library.unlink()
    return path


@pytest.fixture(scope="module")
def c_fmu(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The C controller FMU with its defaults (kd = 1000 V.s/m)."""
    return vendor_fmu(tmp_path_factory.mktemp("vendor") / "VendorPdController.fmu")


def scenario_file(folder: Path, controller_fmu: Path, extra: str = "", length_m: float = 40.0) -> Path:
    path = folder / "mine.toml"
    text = f"[run]\nrun_length_m = {length_m}\n[guideway]\nn_spans = 2\n[cosim]\ncontroller_fmu = '{controller_fmu}'\n{extra}"
    path.write_text(text)
    return path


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


def test_summary_names_a_user_fmu_by_file_and_guid(example_fmu: Path) -> None:
    from fmpy import read_model_description

    result = maglev.run(short(cosim={"controller_fmu": str(example_fmu)}), progress=False)
    guid = read_model_description(str(example_fmu)).guid
    assert result.status == "ok" and result.summary["controller"] == f"{example_fmu.name} (GUID {guid})"
    assert result.summary["controller_sha256"] == hashlib.sha256(example_fmu.read_bytes()).hexdigest()


def test_a_rebuilt_fmu_with_the_same_guid_is_run_again(tmp_path: Path) -> None:
    """A hand-made FMU rebuilt with another default gain keeps its GUID: the sweep, which
    identifies an FMU by its content, runs it again instead of keeping the old results; so
    does every cache by FMU (its parameters' start values)."""
    from fmpy import read_model_description

    fmu = vendor_fmu(tmp_path / "VendorPdController.fmu")
    base = short(cosim={"controller_fmu": str(fmu)})
    out = tmp_path / "sweep"
    before = maglev.sweep({"run.speed_kmh": [300.0]}, base=base, out=out, workers=1, engine="cosim")
    assert choice.fmu_parameters(fmu)["kd"].start == "1000.0"
    vendor_fmu(fmu, kd_default=600.0)  # rebuilt in place: the same GUID, another default kd
    assert read_model_description(str(fmu)).guid == VENDOR_GUID and choice.fmu_parameters(fmu)["kd"].start == "600.0"
    after = maglev.sweep({"run.speed_kmh": [300.0]}, base=base, out=out, workers=1, engine="cosim")
    gap = [t.loc["speed_kmh-300", "airgap_dev_max_mm"] for t in (before, after)]
    print("largest gap deviation with kd = 1000 and 600 [mm]:", gap)
    assert abs(gap[1] - gap[0]) > 0.05 * abs(gap[0])  # run again, with the new default (not "already done")
    assert after.loc["speed_kmh-300", "controller_sha256"] == hashlib.sha256(fmu.read_bytes()).hexdigest()
    assert after.loc["speed_kmh-300", "controller_parameters"] != before.loc["speed_kmh-300", "controller_parameters"]


def test_fingerprints_of_our_controllers_follow_their_fmus_sources(monkeypatch: pytest.MonkeyPatch, c_fmu: Path) -> None:
    """UTM-01's and the PID's FMUs are built from the project's sources: a co-simulation's
    fingerprint changes with them; a monolithic run's does not (no FMU runs) and stays what it
    was; only the fingerprint of the run itself is accepted (not the same values without the FMU's content)."""
    from orchestrator.sweep import make_spec

    point = {"run.speed_kmh": 300.0}
    for controller in (None, "pid"):
        cosim = make_spec(short(cosim={"controller_fmu": controller}), point, "cosim", False)
        mono = make_spec(short(cosim={"controller_fmu": controller}), point, "monolithic", False)
        now, legacy = cosim.fingerprint, cosim._hash([])
        assert now != legacy and not cosim.accepts(legacy) and cosim.accepts(now)
        assert mono.fingerprint == mono._hash([])  # as before: the fingerprint of the values, engine and outputs
        monkeypatch.setattr(choice, "builtin_sources_sha256", lambda model: "0" * 64)  # a source changed
        assert cosim.fingerprint != now and mono.fingerprint == mono._hash([])
        monkeypatch.undo()
    theirs = make_spec(short(cosim={"controller_fmu": str(c_fmu)}), point, "cosim", False)
    assert not theirs.accepts(theirs._hash([]))  # a user's FMU: only its content counts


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
    measured = {}
    for name, fmu in (("UTM-01", paths["controller"]), ("PID", paths["pid_controller"]), ("example", example_fmu)):
        report = check_controller(fmu)
        print(report.text())
        assert report.verdict == "pass" and report.exit_code == 0
        step = report.measured["step"]
        assert 0 < step["settling_time_s"] < 1.0 and step["voltage_dev_max_v"] > 1.0  # it had to act
        assert report.measured["rest"]["airgap_dev_max_m"] <= 1e-6
        measured[name] = (f"{step['settling_time_s']:.3f}", f"{100 * step['overshoot']:.0f}", f"{step['voltage_dev_max_v']:.1f}")
    optional = next(i for i in report.items if i.name == "interface").details[0]
    assert "acc_rate, gap_rate, voltage_rate absent" in optional
    # the numbers docs/own_controller.md gives are what `maglev controller check` measures
    doc = (ROOT / "docs" / "own_controller.md").read_text()
    line = re.search(r"settles to within 0.1 mm in ([\d.]+) s \(overshoot (\d+) %, peak voltage dev. ([\d.]+) V\)", doc)
    assert line is not None and line.groups() == measured["example"], (line and line.groups(), measured["example"])
    said = re.search(
        r"UTM-01 settles the step in ([\d.]+) s \(overshoot (\d+) %\), the PID in ([\d.]+) s \((\d+) %\), "
        r"the example in ([\d.]+) s \((\d+) %\)",
        doc.replace("\n", " "),
    )
    assert said is not None and said.groups() == tuple(v for k in ("UTM-01", "PID", "example") for v in measured[k][:2])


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
    def no_feedthrough(root: ET.Element) -> None:
        for unknown in root.find("ModelStructure/Outputs"):
            unknown.set("dependencies", "")

    report = check_controller(_rewritten(example_fmu, tmp_path / "mm.fmu", _gaps_in_millimetres))
    units = next(i for i in report.items if i.name == "units")
    assert units.verdict == "fail" and "gap[1..8]: unit 'mm' is 0.001 m" in units.details[0] and report.exit_code == 2
    report = check_controller(_rewritten(example_fmu, tmp_path / "stale.fmu", no_feedthrough))
    deps = next(i for i in report.items if i.name == "dependencies")
    assert deps.verdict == "fail" and "voltage[1] moves with acc[1], gap[1] but declares nothing" in deps.details[0]
    assert report.exit_code == 2


def _gaps_in_millimetres(root: ET.Element) -> None:
    """The gaps declared in mm (with the unit's definition), as a tool with other units might."""
    unit = ET.SubElement(root.find("UnitDefinitions"), "Unit", name="mm")
    ET.SubElement(unit, "BaseUnit", m="1", factor="0.001")
    for sv in root.find("ModelVariables"):
        if sv.get("name").startswith("gap["):
            sv[0].set("unit", "mm")


def test_every_command_judges_a_controller_fmu_as_controller_check_does(tmp_path: Path, capsys) -> None:
    """Gaps in mm, a Windows-only FMU and a binary not named after its modelIdentifier: `maglev
    controller check` fails each (exit 2) and run, compare, sweep, scorecard and export-ssp
    refuse it with exit 2, the same words and no output."""
    from fmpy import platform, sharedLibraryExtension

    broken = {
        "mm": vendor_fmu(tmp_path / "mm.fmu", transform=_gaps_in_millimetres),
        "windows": vendor_fmu(tmp_path / "windows.fmu", binary="binaries/win64/VendorPdController.dll"),
        "misnamed": vendor_fmu(tmp_path / "misnamed.fmu", binary=f"binaries/{platform}/vendor_pd{sharedLibraryExtension}"),
    }
    expected = {
        "mm": "gap[1..8]: unit 'mm' is 0.001 m; the contract is in SI (m)",
        "windows": f"no binary for this platform ({platform}: binaries/{platform}/VendorPdController{sharedLibraryExtension}); "
        "it has only binaries/win64/VendorPdController.dll",
        "misnamed": f"its {platform} binary binaries/{platform}/vendor_pd{sharedLibraryExtension} is not named after its "
        "modelIdentifier 'VendorPdController'",
    }
    for key, fmu in broken.items():
        report = check_controller(fmu)
        failed = [line for item in report.items if item.verdict == "fail" for line in (item.text, *item.details)]
        assert report.exit_code == 2 and any(expected[key] in line for line in failed), (key, report.text())
        folder = tmp_path / key
        folder.mkdir()
        scenario = scenario_file(folder, fmu)
        sweep = folder / "sweep.toml"
        sweep.write_text(f'base = "{scenario}"\nengine = "cosim"\n[grid]\n"run.speed_kmh" = [200.0, 300.0]\n')
        commands = {
            "run": ["run", str(scenario), "--out", str(folder / "run"), "--quiet"],
            "compare": ["compare", str(scenario), "--out", str(folder / "compare"), "--quiet"],
            "sweep": ["sweep", str(sweep), "--out", str(folder / "sweep"), "--workers", "1", "--quiet"],
            "scorecard": ["scorecard", str(fmu), "--builtin", "--out", str(folder / "scorecard"), "--quiet"],
            "export-ssp": ["export-ssp", str(scenario), "--out", str(folder / "export" / "x.ssp")],
        }
        for name, argv in commands.items():
            assert main(argv) == EXIT_BAD_INPUT, (key, name)
            err = capsys.readouterr().err
            assert expected[key] in err and "not usable as the levitation controller" in err, (key, name, err)
            assert not (folder / name).exists(), (key, name)  # refused before any output


def test_iterations_need_state_rollback_said_before_the_run(example_fmu: Path, tmp_path: Path) -> None:
    """`maglev controller build` declares canGetAndSetFMUstate for a class that implements
    _get_fmu_state and _set_fmu_state, and corrector passes run with it; without them a run
    with iterations is refused before it starts, naming the FMU, the setting and the fix."""
    from fmpy import read_model_description

    text = EXAMPLE.read_text().replace("class MaglevExamplePdController", "class MaglevTestRollbackController")
    text = text.replace(
        "    def exit_initialization_mode(self) -> None:",
        """    def _get_fmu_state(self) -> dict:
        return {"x_f": list(self.x_f), "acc": list(self.acc), "gap": list(self.gap)}

    def _set_fmu_state(self, state: dict) -> None:
        self.x_f, self.acc, self.gap = list(state["x_f"]), list(state["acc"]), list(state["gap"])

    def exit_initialization_mode(self) -> None:""",
    )
    script = tmp_path / "maglev_test_rollback_controller.py"
    script.write_text(text)
    built = maglev.build_controller(script, tmp_path / "out")
    assert read_model_description(str(built.path)).coSimulation.canGetAndSetFMUstate
    assert any(note.startswith("FMU state: get and set") for note in built.notes)
    corrected = maglev.run(short(cosim={"controller_fmu": str(built.path)}), iterations=1, progress=False)
    assert corrected.status == "ok" and corrected.summary["iterations"] == 1
    assert not read_model_description(str(example_fmu)).coSimulation.canGetAndSetFMUstate
    with pytest.raises(maglev.ScenarioError) as refused:
        maglev.run(short(cosim={"controller_fmu": str(example_fmu)}), iterations=1, progress=False)
    message = str(refused.value)
    assert example_fmu.name in message and "[cosim] iterations = 1" in message and "canGetAndSetFMUstate" in message
    assert "_get_fmu_state and _set_fmu_state" in message and "['controller']" not in message


def test_check_of_a_controller_that_does_not_levitate_exits_3(example_fmu: Path, capsys) -> None:
    assert main(["controller", "check", str(example_fmu), "--parameter", "kd=0", "--parameter", "ka=0"]) == EXIT_DIVERGED
    out = capsys.readouterr().out
    assert re.search(r"FAIL\s+1 mm gap step", out) and "NOT USABLE" in out
    assert main(["controller", "check", str(example_fmu), "--parameter", "kq=1"]) == EXIT_BAD_INPUT
    assert "kq = 1: the controller FMU MaglevExamplePdController.fmu has no parameter 'kq'" in capsys.readouterr().out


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


def test_compare_of_a_user_fmu_uses_a_converged_cosimulation_reference(example_fmu: Path, tmp_path: Path, capsys) -> None:
    scenario = tmp_path / "mine.toml"
    scenario.write_text(f"[run]\nrun_length_m = 40.0\n[guideway]\nn_spans = 2\n[cosim]\ncontroller_fmu = '{example_fmu}'\n")
    out = tmp_path / "cmp"
    assert main(["compare", str(scenario), "--out", str(out), "--quiet"]) == EXIT_OK
    said = capsys.readouterr().out  # the coupling error is first order in the macro step (docs/own_controller.md)
    assert "about as large: the coupling error is first order in the macro step" in said and "second order" not in said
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


# --- a controller FMU from another tool, in C -----------------------------------------------------------
def test_a_c_controller_from_another_tool_is_checked_run_compared_and_swept(c_fmu: Path, tmp_path: Path, capsys) -> None:
    assert main(["controller", "check", str(c_fmu)]) == EXIT_OK
    said = capsys.readouterr().out
    assert "verdict: usable as the levitation controller" in said and "can get and set its state" in said
    scenario = scenario_file(tmp_path, c_fmu)
    assert main(["run", str(scenario), "--out", str(tmp_path / "run"), "--quiet", "--iterations", "1"]) == EXIT_OK
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["status"] == "ok" and summary["controller"] == f"{c_fmu.name} (GUID {VENDOR_GUID})"
    assert main(["compare", str(scenario), "--out", str(tmp_path / "compare"), "--quiet"]) == EXIT_OK
    assert json.loads((tmp_path / "compare" / "compare.json").read_text())["reference_settings"]["engine"] == "cosim-gauss-seidel"
    sweep = tmp_path / "gains.toml"
    sweep.write_text(f'base = "{scenario}"\nengine = "cosim"\n[grid]\n"cosim.controller_parameters.kd" = [800.0, 1200.0]\n')
    assert main(["sweep", str(sweep), "--out", str(tmp_path / "sweep"), "--workers", "1", "--quiet"]) == EXIT_OK
    with (tmp_path / "sweep" / "sweep.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert [r["status"] for r in rows] == ["ok", "ok"] and rows[0]["voltage_dev_max_v"] != rows[1]["voltage_dev_max_v"]


def test_export_ssp_says_which_hosts_run_a_compiled_fmus_defaults(c_fmu: Path, tmp_path: Path, capsys) -> None:
    """The C controller reads no start values: exported with kd = 1400, fmpy's SSP master (which
    applies no parameter binding) runs its compiled kd = 1000, and the export says so, naming
    the hosts that apply the bindings; our own FMUs read theirs (no warning)."""
    from orchestrator.compare import largest_differences
    from orchestrator.foreign import as_run_result, run_in_subprocess

    scenario = scenario_file(tmp_path, c_fmu, "[cosim.controller_parameters]\nkd = 1400.0\n")
    archive = tmp_path / "vendor.ssp"
    assert main(["export-ssp", str(scenario), "--out", str(archive)]) == EXIT_OK
    err = capsys.readouterr().err
    assert "maglev: warning: controller (VendorPdController.fmu) does not read the start values" in err
    assert "it runs kd = 1000.0, not the scenario's kd = 1400.0" in err and "libcosim" in err and "fmpy's simulate_ssp" in err
    sc = maglev.load(scenario)
    fmpy_run = as_run_result(run_in_subprocess("fmpy", archive, sc.duration_s, 1e-3), sc, "fmpy")
    ours = {
        kd: maglev.run(sc, scheme="jacobi-plain", controller_parameters={"kd": kd}, progress=False) for kd in (1000.0, 1400.0)
    }
    same, other = (max(largest_differences(fmpy_run, ours[kd]).values()) for kd in (1000.0, 1400.0))
    print(f"fmpy's SSP master against our jacobi-plain: kd = 1000: {same:.2e}, kd = 1400: {other:.2e} of peak")
    assert same < 1e-9 and other > 1e-3  # the compiled default ran, as the warning said
    pid = tmp_path / "pid.toml"
    pid.write_text("[run]\nrun_length_m = 40.0\n[cosim]\ncontroller_fmu = 'pid'\n[cosim.controller_parameters]\nkd = 1400.0\n")
    assert main(["export-ssp", str(pid), "--out", str(tmp_path / "pid.ssp")]) == EXIT_OK
    assert "warning" not in capsys.readouterr().err


# --- a run records what ran, a refused command leaves nothing ------------------------------------------
def test_a_run_records_its_controller(c_fmu: Path, tmp_path: Path) -> None:
    """The folder of `maglev run` says exactly what ran: scenario.json (the scenario again),
    the controller's every parameter in summary.json (a user's FMU: its start values and the
    ones set) with the FMU's SHA-256, and the controller in the plot's title."""
    from orchestrator.results import timeseries_figure
    from orchestrator.scenario import Scenario

    pid = maglev.run(short(cosim={"controller_fmu": "pid", "controller_parameters": {"kd": 1400.0}}), engine="monolithic")
    pid.save(tmp_path / "pid")
    stored = json.loads((tmp_path / "pid" / "scenario.json").read_text())
    again = Scenario.from_dict(stored["values"], name=stored["name"], base_dir=Path(stored["base_dir"]))
    assert again.to_dict() == pid.scenario.to_dict()
    summary = json.loads((tmp_path / "pid" / "summary.json").read_text())
    assert summary["controller_parameters"] == {"kp": 20000.0, "kd": 1400.0, "ka": 10.0, "ki": 100000.0, "Tf": 0.002}
    assert summary["controller_sha256"] is None  # ours: named by "pid", built from the project's sources
    assert "controller PID (kd = 1400.0)" in timeseries_figure([pid])._suptitle.get_text()
    theirs = maglev.run(short(cosim={"controller_fmu": str(c_fmu), "controller_parameters": {"ka": 12.0}}), progress=False)
    assert theirs.summary["controller_parameters"] == {"kp": 20000.0, "kd": 1000.0, "ka": 12.0, "Tf": 0.002}
    assert theirs.summary["controller_sha256"] == hashlib.sha256(c_fmu.read_bytes()).hexdigest()
    assert "controller VendorPdController.fmu (ka = 12.0)" in timeseries_figure([theirs])._suptitle.get_text()


def test_refused_commands_leave_no_output_folder(c_fmu: Path, tmp_path: Path, capsys) -> None:
    """A sweep, a stability study, a scorecard or a controller build refused for its input makes no folder."""
    scenario = scenario_file(tmp_path, c_fmu)
    sweep = tmp_path / "sweep.toml"  # a user's FMU for the monolithic engine: every run refused
    sweep.write_text(f'base = "{scenario}"\nengine = "monolithic"\n[grid]\n"run.speed_kmh" = [200.0]\n')
    stability = tmp_path / "stability.toml"
    stability.write_text(sweep.read_text().replace('"run.speed_kmh" = [200.0]', '"vehicle.z0_mm" = [8.0]'))
    commands = {
        "sweep": ["sweep", str(sweep), "--out", str(tmp_path / "sweep"), "--quiet"],
        "stability": ["stability", str(stability), "--out", str(tmp_path / "stability"), "--quiet"],
        "scorecard": ["scorecard", str(tmp_path / "missing.fmu"), "--out", str(tmp_path / "scorecard"), "--quiet"],
        "build": ["controller", "build", str(tmp_path / "missing.py"), "--out", str(tmp_path / "build")],
    }
    for name, argv in commands.items():
        assert main(argv) == EXIT_BAD_INPUT, name
        assert "error" in capsys.readouterr().err and not (tmp_path / name).exists(), name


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


def test_scorecard_of_a_c_controller_takes_unchanged_rows_again(monkeypatch: pytest.MonkeyPatch, tmp_path: Path, capsys) -> None:
    """`maglev scorecard X.fmu --builtin utm01 --cases ...` scores the controllers and cases
    asked for; run again after X is rebuilt (the same GUID, another default gain) it takes
    UTM-01's rows again (their fingerprint is the same) and runs X's."""
    base = tmp_path / "base.toml"
    base.write_text("[run]\nrun_length_m = 40.0\n[guideway]\nn_spans = 3\nmonitor_span = 1\n")
    monkeypatch.setattr(scorecard_module, "BASE_SCENARIO", base)  # the cases on 40 m instead of 750 m
    fmu = vendor_fmu(tmp_path / "VendorPdController.fmu")
    out = tmp_path / "card"
    argv = ["scorecard", str(fmu), "--builtin", "utm01", "--cases", "fig7", "kimm03", "--out", str(out), "--workers", "1"]

    def rows() -> dict[tuple[str, str], dict[str, str]]:
        with (out / "scorecard.csv").open() as fh:
            return {(r["controller"], r["case"]): r for r in csv.DictReader(fh)}

    assert main([*argv, "--quiet"]) == EXIT_OK
    first = rows()
    assert set(first) == {(c, k) for c in ("UTM-01", "VendorPdController") for k in ("fig7", "kimm03")}
    assert first[("VendorPdController", "fig7")]["rate_ports"] == "none"
    assert first[("UTM-01", "fig7")]["rate_ports"] == "acc_rate, gap_rate, voltage_rate"
    vendor_fmu(fmu, kd_default=600.0)
    capsys.readouterr()
    assert main([*argv, "--quiet"]) == EXIT_OK
    assert "2 rows taken again" in capsys.readouterr().out
    second = rows()
    reused = json.loads((out / "scorecard.json").read_text())["reused"]
    assert reused == [{"controller": "UTM-01", "case": "fig7"}, {"controller": "UTM-01", "case": "kimm03"}]
    for case in ("fig7", "kimm03"):
        assert second[("UTM-01", case)] == first[("UTM-01", case)]
        kept, rebuilt = (float(r[("VendorPdController", case)]["airgap_dev_peak_mm"]) for r in (first, second))
        assert abs(rebuilt - kept) > 0.01 * kept  # run again: kd = 600
    assert main(["scorecard", str(fmu), "--builtin", "--cases", "fig7", "--out", str(out), "--quiet"]) == EXIT_OK
    assert set(rows()) == {("VendorPdController", "fig7")} and "1 rows taken again" in capsys.readouterr().out
    assert "## Verdict" in (out / "scorecard.md").read_text()


def _synthetic_card():
    """A scorecard of three made-up controllers on two cases and a critical speed (no runs)."""
    from orchestrator.controllers.scorecard import Contender, Scorecard

    crit = {"key": "run.speed_kmh", "low": 200.0, "high": 700.0, "scan_step": 100.0, "tolerance": 10.0}
    cases = (Case("fig7", "Fig. 7", {}), Case("kimm03", "KIMM03", {}), Case("critical_speed_kimm03", "critical", {}, bisect=crit))
    entrants = [
        Contender("Stiff", "stiff.fmu", "stiff.fmu (GUID 1)", ("acc_rate", "gap_rate"), "sha256:1"),
        Contender("Soft", None, "utm01", ("acc_rate", "gap_rate", "voltage_rate"), "sources:2"),
        Contender("Bare", "bare.fmu", "bare.fmu (GUID 3)", (), "sha256:3"),
    ]
    metrics = {  # peak gap, RMS gap, Wz, ISO, voltage, current, power, energy
        "Stiff": (2.0, 0.8, 3.6, 0.8, 105.0, 24.3, 1.21, 14.5),
        "Soft": (5.1, 2.0, 3.3, 0.55, 30.0, 27.5, 1.28, 15.3),
        "Bare": (2.01, 0.9, 3.7, 0.81, 100.0, 24.0, 1.20, 14.4),
    }
    columns = [m[0] for m in scorecard_module.METRICS]
    rows = []
    for c in entrants:
        for case in cases[:2]:
            touched = c.name == "Bare" and case.name == "kimm03"  # the lowest values, but on part of the run only
            values = [v * (0.5 if touched else 1.0) for v in metrics[c.name]]
            rows.append(
                {"controller": c.name, "case": case.name, "description": case.description, "status": "ok"}
                | {
                    "kept_levitation": not touched,
                    "touched_at_m": 12.0 if touched else None,
                    "touched_magnet": 3 if touched else None,
                }
                | dict(zip(columns, values))
            )
        critical = {"Stiff": ("stable", None, 700.0), "Soft": ("diverges", 456.2, 450.0), "Bare": ("diverges", 460.0, 455.0)}
        result, speed, last = critical[c.name]
        rows.append(
            {"controller": c.name, "case": cases[2].name, "description": "critical", "status": "ok"}
            | {"critical_speed_result": result, "critical_speed_kmh": speed, "last_stable_kmh": last, "touched_at_m": 200.0}
            | {"scan_low_kmh": 200.0, "scan_high_kmh": 700.0, "runs": 9}
        )
    return Scorecard(rows, entrants, cases, 10.0, 2, {c.name: 1.0 for c in entrants})


def test_the_scorecard_judges_who_is_better_at_what(tmp_path: Path) -> None:
    from orchestrator.controllers.scorecard import judge, markdown

    card = _synthetic_card()
    best = judge(card)
    assert best[("fig7", "airgap_dev_peak_mm")] == ["Stiff", "Bare"]  # 2.01 is within 1 % of 2.0: as good
    assert best[("fig7", "sperling_wz")] == ["Soft"] and best[("fig7", "coil_power_mean_kw")] == ["Stiff", "Bare"]
    assert "Bare" not in best[("kimm03", "airgap_dev_peak_mm")]  # it touched the rail there: not ranked
    assert best[("critical_speed_kimm03", "critical_speed_kmh")] == ["Stiff"]  # no contact up to 700 km/h
    text = markdown(card)
    assert "| air gap | 4 of 4 | 0 of 4 | 1 of 4 |" in text and "| comfort | 0 of 4 | 4 of 4 | 0 of 4 |" in text
    assert "- **air gap**: Stiff (4 of 4)" in text and "- **critical speed**: Stiff (1 of 1)" in text
    assert "| air gap: largest deviation (either way) [mm] | lower | **2** | 5.1 | **2.01** |" in text
    assert "| stiff.fmu (GUID 1) | acc_rate, gap_rate |" in text and "| bare.fmu (GUID 3) | none |" in text
    paths = write_scorecard(card, tmp_path)
    with paths["csv"].open() as fh:
        won = {(r["controller"], r["case"]): r["best_in"] for r in csv.DictReader(fh)}
    assert won[("Soft", "fig7")] == "sperling_wz, iso2631_wrms_m_s2, voltage_dev_max_v"


def test_the_scorecard_figure_keeps_every_title_inside(tmp_path: Path) -> None:
    """No panel title runs past the figure's edge or over its neighbour's (the critical
    speed's, the last panel's, was clipped)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    from orchestrator.controllers.scorecard import figure

    fig = figure(_synthetic_card())
    renderer = FigureCanvasAgg(fig).get_renderer()
    width = fig.bbox.width
    for ax in (a for a in fig.axes if a.get_visible()):
        box = ax.title.get_window_extent(renderer)
        assert box.x0 >= 0 and box.x1 <= width and box.width <= width / 3, ax.get_title()
        assert "better" in ax.get_title()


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
    columns |= {"fingerprint", "best_in", "controller_parameters", "controller_sha256"}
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
