"""SSP export: the archive's structure, and a run of it with fmpy's SSP master.

fmpy 0.3.32's ``simulate_ssp`` is a plain fixed-step Jacobi master: every FMU steps with
the inputs it has, then all outputs are read and passed on. It is compared, to rounding,
with our master running that same exchange rule (``jacobi-plain``), and with the
monolithic engine against issue 11's targets (the other tools: tests/test_libcosim.py and
tests/test_generic_masters.py).
"""

from __future__ import annotations

import json
import zipfile
from pathlib import Path
from xml.etree import ElementTree as ET

import pytest

from orchestrator.cli import main
from orchestrator.compare import largest_differences
from orchestrator.foreign import RECORD, as_run_result, missed_targets, run_in_subprocess
from orchestrator.scenario import Scenario
from orchestrator.ssp import NS, PARAMETER_SET, export_ssp, run_outputs_after_step
from orchestrator.system import default_connections, scenario_parameters, system_for_scenario

SHORT = {"run": {"run_length_m": 60.0}, "guideway": {"n_spans": 3, "monitor_span": 1}}
STOP_S, STEP_S = 0.3, 1e-3


@pytest.fixture(scope="module")
def archive(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return export_ssp(Scenario.from_dict(SHORT), tmp_path_factory.mktemp("ssp") / "maglev.ssp", stop_time_s=STOP_S)


def test_archive_structure(archive: Path) -> None:
    """Three FMU components in resources/, a Real connector for each connected variable,
    every connection of the interface contract (with the rate outputs), inline parameters."""
    from fmpy.ssp.ssd import read_ssd

    ssd = read_ssd(str(archive))  # validates against the SSP 1.0 schema
    with zipfile.ZipFile(archive) as zf:
        names = set(zf.namelist())
        root = ET.fromstring(zf.read("SystemStructure.ssd"))
    comps = {c.get("name"): c for c in root.iterfind(".//ssd:Component", NS)}
    assert {n: c.get("source") for n, c in comps.items()} == {
        "guideway": "resources/maglev_guideway.fmu",
        "vehicle": "resources/maglev_vehicle.fmu",
        "controller": "resources/maglev_controller.fmu",
    }
    assert {c.get("source") for c in comps.values()} <= names
    conns = {
        (c.get("startElement"), c.get("startConnector"), c.get("endElement"), c.get("endConnector"))
        for c in root.iterfind(".//ssd:Connection", NS)
    }
    expected = set()
    for c in (c.for_scheme("jacobi-plain") for c in default_connections()):  # as a generic master links them
        expected.add((c.src_unit, c.src_var, c.dst_unit, c.dst_var))
        if c.rate_src:
            expected.add((c.src_unit, c.rate_src, c.dst_unit, c.rate))
        if c.preview_src:
            expected.add((c.src_unit, c.preview_src, c.dst_unit, c.preview))
    # 64 values; the rates of the surface (24), forces (16), accelerations and gaps (16), but
    # not the voltage's (it destabilises a generic master); the surface's previews (24)
    assert conns == expected and len(conns) == 144
    assert ("vehicle", "acc_rate[3]", "controller", "acc_rate[3]") in conns
    assert ("guideway", "wdot_magnet_step2[7]", "vehicle", "wdot_magnet_step2[7]") in conns
    assert not any(sv.startswith("voltage_rate") for _s, sv, _d, _dv in conns)
    for unit, comp in comps.items():
        kinds = {c.get("name"): c.get("kind") for c in comp.iterfind("ssd:Connectors/ssd:Connector", NS)}
        assert all(comp.find(f"ssd:Connectors/ssd:Connector[@name='{n}']/ssc:Real", NS) is not None for n in kinds)
        for src, sv, dst, dv in conns:
            if src == unit:
                assert kinds[sv] == "output"
            if dst == unit:
                assert kinds[dv] == "input"
    force = comps["vehicle"].find("ssd:Connectors/ssd:Connector[@name='force[1]']/ssc:Real", NS)
    assert force.get("unit") == "N"
    params = scenario_parameters(Scenario.from_dict(SHORT))
    # one set name in every component: ecos applies the sets of one name (--parameterSet scenario)
    assert {p.get("name") for p in root.iterfind(".//ssv:ParameterSet", NS)} == {PARAMETER_SET}
    n_values = len(root.findall(".//ssv:Parameter", NS))
    assert n_values == sum(len(p) for p in params.values())
    experiment = root.find("ssd:DefaultExperiment", NS)
    assert float(experiment.get("stopTime")) == STOP_S
    assert ssd.system.name == "maglev"


def test_archive_fmus_carry_the_scenario_as_their_defaults(archive: Path, tmp_path: Path) -> None:
    """Each FMU in the archive has the scenario's values as the start values of its model
    description and, for our FMUs, in resources/start_values.json, which an instance takes
    as its defaults: a host that applies no parameter binding runs the scenario."""
    from fmpy import read_model_description

    params = scenario_parameters(Scenario.from_dict(SHORT))
    assert params["guideway"]["n_spans"] == 3  # not the FMU's default (30): the check below can fail
    with zipfile.ZipFile(archive) as zf:
        for unit in ("vehicle", "guideway", "controller"):
            fmu = tmp_path / f"{unit}.fmu"
            fmu.write_bytes(zf.read(f"resources/maglev_{unit}.fmu"))
            md = read_model_description(str(fmu))
            starts = {v.name: v.start for v in md.modelVariables}
            assert float(md.defaultExperiment.stopTime) == STOP_S  # the scenario's run, not the Fig. 7 case's 9 s
            with zipfile.ZipFile(fmu) as inner:
                shipped = json.loads(inner.read("resources/start_values.json"))
            assert shipped == params[unit], unit
            for key, value in params[unit].items():
                if isinstance(value, bool):
                    assert starts[key] == ("true" if value else "false"), (unit, key)
                elif isinstance(value, str):
                    assert starts[key] == value, (unit, key)
                else:
                    assert float(starts[key]) == value, (unit, key)


def test_fmpy_runs_the_archive(quick_case, quick_jacobi_plain) -> None:
    """fmpy's simulate_ssp on the quick_100m archive with only stop_time and step_size (no
    parameter set: the archive's FMUs carry the scenario, which is not their default, as
    their start values) reproduces our master's jacobi-plain to rounding and meets issue
    11's targets against the monolithic engine."""
    sc = quick_case.scenario
    data = run_in_subprocess("fmpy", quick_case.archive, sc.duration_s, STEP_S)
    assert data["time"].shape == (1200,) and abs(data["time"][-1] - sc.duration_s) < 1e-9
    result = as_run_result(data, sc, "fmpy")
    same = largest_differences(result, quick_jacobi_plain)
    diff = largest_differences(result, quick_case.monolithic)
    print("fmpy vs our jacobi-plain:", json.dumps(same), "\nfmpy vs monolithic:", json.dumps(diff))
    assert max(same.values()) < 1e-9, same
    assert not missed_targets(diff), diff


@pytest.mark.slow
def test_fmpy_meets_the_targets_on_fig7(fig7_case) -> None:
    sc = fig7_case.scenario
    result = as_run_result(run_in_subprocess("fmpy", fig7_case.archive, sc.duration_s, STEP_S), sc, "fmpy")
    diff = largest_differences(result, fig7_case.monolithic)
    print("fmpy vs monolithic, Fig. 7:", json.dumps(diff))
    assert len(result.time) == 9000 and not missed_targets(diff), diff


def test_outputs_after_step_recording_is_the_masters_jacobi_plain(quick_jacobi_plain) -> None:
    """run_outputs_after_step (the generic masters' rule, recorded output by output, with
    k h or libcosim's integer-nanosecond times) is what the master's jacobi-plain samples."""
    sc = quick_jacobi_plain.scenario
    record = {u: names for u, names in RECORD.items()}
    for integer_ns in (False, True):
        data = run_outputs_after_step(system_for_scenario(sc), 1200, STEP_S, record, integer_ns_clock=integer_ns)
        diff = largest_differences(as_run_result(data, sc, "after-step"), quick_jacobi_plain)
        assert max(diff.values()) < 1e-12, (integer_ns, diff)


def test_export_ssp_command(tmp_path: Path, capsys) -> None:
    scenario_file = tmp_path / "s.toml"
    scenario_file.write_text("[run]\nrun_length_m = 30.0\n[guideway]\nn_spans = 2\nmonitor_span = 1\n")
    out = tmp_path / "x.ssp"
    assert main(["export-ssp", str(scenario_file), "--out", str(out)]) == 0
    assert "144 connections" in capsys.readouterr().err
    with zipfile.ZipFile(out) as zf:
        root = ET.fromstring(zf.read("SystemStructure.ssd"))
    stop = float(root.find("ssd:DefaultExperiment", NS).get("stopTime"))
    assert abs(stop - 30.0 / (300 / 3.6)) < 1e-12
