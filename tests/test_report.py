"""The report: bisection bands, the start-up analysis and each finding's verdict logic on small
synthetic data; the report and its command on very short real runs (issue 13's failures)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from orchestrator.cli import main
from orchestrator.report.command import README_END, README_START, update_readme
from orchestrator.report.data import (
    EM,
    FADE,
    PROFILE,
    RATIO,
    SPEED,
    BisectionStudy,
    Critical,
    Studies,
    load_bisection,
    peak_location,
    start_geometry,
)
from orchestrator.report.findings import paper_findings
from orchestrator.report.findings_conclusions import amplification, conclusion2_amplified
from orchestrator.report.findings_section3_1 import (
    fig7_lower_except_voltage,
    fig7_voltage_ratio,
    fig8_nonlinear_alone,
    fig9_diverges_above_300,
)
from orchestrator.report.markdown import ReportInputError, comparison_paragraph, write_report
from orchestrator.report.startup import (
    PAPER_PEAK_AT_M,
    PAPER_VOLTAGE_RATIO,
    StartupPoint,
    nonlinear_alone,
    speed_window,
    startup_points,
)
from orchestrator.report.tables import table, text_of
from orchestrator.report.verdicts import (
    NO_DATA,
    NOT_REPRODUCED,
    PARTLY,
    REPRODUCED,
    UNDER_CONDITION,
    VERDICTS,
    Finding,
)
from orchestrator.scenario import Scenario
from orchestrator.sweep import SerialExecutor, run_stability, run_sweep, sweep_from_dict

SCALE_SETTINGS = {"key": "irregularity.scale", "low": 0.5, "high": 4.0, "scan_step": 0.5, "tolerance": 0.05}


def critical(scale: float | None, tol: float = 0.05, at_m: float | None = 200.0, **parameters) -> Critical:
    """A case whose runs diverge from ``scale`` on (None: stable up to the scan's end)."""
    if scale is None:
        return Critical(parameters, "stable", SCALE_SETTINGS["high"], None)
    return Critical(parameters, "diverges", scale - tol, scale, at_m)


def scale_study(cases: list[Critical], keys: list[str], name: str = "s") -> BisectionStudy:
    return BisectionStudy(name, "synthetic", "monolithic", "irregularity.scale", dict(SCALE_SETTINGS), keys, cases)


# --- bands of roughness scale ---------------------------------------------------------------
def test_critical_knows_only_what_its_runs_say() -> None:
    case = Critical({}, "diverges", 1.5, 1.6, evaluated={1.0: "ok", 2.0: "diverged"})
    assert case.diverges_at(2.0) is True and case.diverges_at(1.0) is False
    assert case.diverges_at(1.7) is True and case.diverges_at(1.2) is False
    assert case.diverges_at(1.55) is None  # inside the bracket


def test_nonlinear_alone_band_runs_from_the_nonlinear_onset_to_the_linear_stable_end() -> None:
    band = nonlinear_alone(critical(2.1), critical(2.5), SCALE_SETTINGS)
    assert band is not None and band.low == pytest.approx(2.1) and band.high == pytest.approx(2.45)
    stable_linear = nonlinear_alone(critical(2.1), critical(None), SCALE_SETTINGS)
    assert stable_linear is not None and stable_linear.high == SCALE_SETTINGS["high"]
    assert nonlinear_alone(critical(2.5), critical(2.1), SCALE_SETTINGS) is None  # the linear model goes first
    assert nonlinear_alone(critical(None), critical(2.0), SCALE_SETTINGS) is None


def speed_study(nonlinear: dict[float, float | None], linear: dict[float, float | None]) -> BisectionStudy:
    cases = [critical(s, **{SPEED: v, FADE: 10.0, EM: "nonlinear"}) for v, s in nonlinear.items()]
    cases += [critical(s, **{SPEED: v, FADE: 10.0, EM: "linear"}) for v, s in linear.items()]
    return scale_study(cases, [SPEED, FADE, EM], "fig9_scale")


SPEEDS = [100.0, 200.0, 250.0, 300.0, 350.0, 400.0, 500.0]


def test_speed_window_of_a_sharp_drop_above_300_kmh() -> None:
    nonlinear = dict(zip(SPEEDS, [3.0, 2.9, 2.85, 2.8, 0.9, 0.85, 0.8]))
    window = speed_window(speed_study(nonlinear, dict.fromkeys(SPEEDS)), 10.0)
    assert window is not None and window.sharp
    assert window.band is not None and window.band.low == pytest.approx(0.9) and window.band.high == pytest.approx(2.75)
    assert window.band_with_linear == window.band  # the linear runs never diverge


def test_speed_window_of_a_gradual_decline_is_narrow_and_not_sharp() -> None:
    nonlinear = dict(zip(SPEEDS, [3.0, 2.6, 2.2, 1.8, 1.5, 1.3, 1.1]))
    linear = dict(zip(SPEEDS, [3.5, 3.0, 2.6, 2.1, 1.7, 1.5, 1.2]))
    window = speed_window(speed_study(nonlinear, linear), 10.0)
    assert window is not None and not window.sharp
    assert window.band is not None and window.band.low == pytest.approx(1.5) and window.band.high == pytest.approx(1.75)
    assert window.band_with_linear is None  # at 1.5 the linear run at 500 km/h diverges too


def test_speed_window_without_divergence_above_300_has_no_band() -> None:
    nonlinear = dict(zip(SPEEDS, [3.0, 2.6, 2.2, 1.8, None, 1.3, 1.1]))
    window = speed_window(speed_study(nonlinear, {}), 10.0)
    assert window is not None and window.band is None


# --- the start-up grid --------------------------------------------------------------------------
def startup_row(profile: str, fade: float, em: str, volts: float, at_m: float, gap_at_m: float, **extra) -> dict:
    return {
        PROFILE: profile,
        FADE: fade,
        EM: em,
        "status": "ok",
        "voltage_dev_max_v": volts,
        "voltage_peak_at_m": at_m,
        "startup_airgap_at_m": gap_at_m,
        "startup_airgap_min_mm": -3.0 - volts / 1000.0,
        **extra,
    }


def test_a_startup_point_matches_fig7h_only_near_its_ratio_and_place() -> None:
    near = PAPER_VOLTAGE_RATIO * 1.05
    good = StartupPoint(
        "KIMM02",
        0.0,
        startup_row("KIMM02", 0, "linear", 100.0, 3.0, 14.0),
        startup_row("KIMM02", 0, "nonlinear", 100.0 * near, PAPER_PEAK_AT_M + 1.0, PAPER_PEAK_AT_M + 3.0),
    )
    assert good.matches_paper()
    far_place = StartupPoint("KIMM02", 0.0, good.linear, {**good.nonlinear, "voltage_peak_at_m": 500.0})
    too_large = StartupPoint("KIMM02", 0.0, good.linear, {**good.nonlinear, "voltage_dev_max_v": 200.0})
    gap_elsewhere = StartupPoint("KIMM02", 0.0, good.linear, {**good.nonlinear, "startup_airgap_at_m": 25.0})
    assert not far_place.matches_paper() and not too_large.matches_paper() and not gap_elsewhere.matches_paper()


def test_peak_location_over_the_run_and_in_the_first_metres() -> None:
    import numpy as np

    class Result:
        time = np.arange(5.0)
        distance = 10.0 * np.arange(5.0)
        channels = {"voltage": np.array([[1.0, -2.0], [0.0, 9.0], [3.0, 0.0], [0.0, -20.0], [1.0, 1.0]])}

    assert peak_location(Result, "voltage", "abs") == (20.0, 30.0)
    assert peak_location(Result, "voltage", "abs", within_m=25.0) == (9.0, 10.0)
    assert peak_location(Result, "voltage", "min") == (-20.0, 30.0)


# --- the findings' verdicts on synthetic studies ------------------------------------------------
def fig7_pair(volts_lin: float, volts_non: float, current_non: float = 10.0) -> list[dict]:
    common = {"airgap_dev_absmax_mm": 5.0, "carbody_acc_max_m_s2": 1.3, "bogie_acc_max_m_s2": 8.0, "deflection_max_mm": 5.0}
    lin = {EM: "linear", "status": "ok", **common, "current_dev_max_a": 11.0, "voltage_dev_max_v": volts_lin}
    non = {EM: "nonlinear", "status": "ok", **{k: 0.99 * v for k, v in common.items()}}
    non.update(current_dev_max_a=current_non, voltage_dev_max_v=volts_non, voltage_peak_at_m=571.0, **{FADE: 10.0})
    return [lin, non]


def startup_grid(ratio_at: dict[float, tuple[float, float]]) -> list[dict]:
    """KIMM02 rows: fade -> (nonlinear / linear peak voltage, where the nonlinear peak is)."""
    rows = []
    for fade, (ratio, at_m) in ratio_at.items():
        lin, non = fig7_pair(100.0, 100.0 * ratio, current_non=10.5)
        lin.update({PROFILE: "KIMM02", FADE: fade, "run_id": f"l{fade}"})
        non.update({PROFILE: "KIMM02", FADE: fade, "voltage_peak_at_m": at_m, "startup_airgap_at_m": at_m + 2.0})
        rows += [lin, non]
    return rows


def test_the_133x_voltage_is_reproduced_only_under_the_fade_in_that_gives_it(tmp_path: Path) -> None:
    studies = Studies(tmp_path, {"fig7": fig7_pair(33.0, 30.0)})
    assert fig7_voltage_ratio(studies).verdict == NOT_REPRODUCED
    studies.grids["startup"] = startup_grid({0.0: (1.9, 10.5), 2.0: (1.35, 11.5), 10.0: (0.9, 571.0)})
    finding = fig7_voltage_ratio(studies)
    assert finding.verdict == UNDER_CONDITION
    assert "fade_in_m = 2 " in finding.condition and "1.35 x" in finding.ours_condition
    assert "1.90 x" in finding.ours_condition  # the paper's start (no fade-in) is always shown
    assert "reproduced under fade_in_m = 2" in finding.verdict_line
    studies.grids["startup"] = startup_grid({0.0: (1.9, 10.5), 10.0: (0.9, 571.0)})
    assert fig7_voltage_ratio(studies).verdict == PARTLY  # larger at 10 m, but not about 1.33x
    assert fig7_voltage_ratio(Studies(tmp_path, {"fig7": fig7_pair(30.0, 40.0)})).verdict in (UNDER_CONDITION, NOT_REPRODUCED)


def test_lower_maxima_except_the_voltage(tmp_path: Path) -> None:
    assert fig7_lower_except_voltage(Studies(tmp_path, {"fig7": fig7_pair(30.0, 33.0, 10.5)})).verdict == REPRODUCED
    partly = fig7_lower_except_voltage(Studies(tmp_path, {"fig7": fig7_pair(33.0, 30.0, 12.0)}))
    assert partly.verdict == PARTLY and "current" in partly.reason
    studies = Studies(tmp_path, {"fig7": fig7_pair(33.0, 30.0, 12.0), "startup": startup_grid({0.0: (1.6, 10.5)})})
    assert fig7_lower_except_voltage(studies).verdict == UNDER_CONDITION


def test_fig8_is_reproduced_under_the_band_where_only_the_nonlinear_model_diverges_at_the_start(tmp_path: Path) -> None:
    fig8 = [
        {EM: "linear", "status": "ok", "airgap_dev_min_mm": -5.5},
        {EM: "nonlinear", "status": "ok", "airgap_dev_min_mm": -5.6},
    ]
    studies = Studies(tmp_path, {"fig8": fig8})
    assert fig8_nonlinear_alone(studies).verdict == NOT_REPRODUCED
    full = [
        critical(2.09, at_m=269.0, **{FADE: 0.0, EM: "nonlinear"}),
        critical(2.44, at_m=268.0, **{FADE: 0.0, EM: "linear"}),
    ]
    studies.bisections["fig8_scale"] = scale_study(full, [FADE, EM], "fig8_scale")
    assert fig8_nonlinear_alone(studies).verdict == PARTLY  # only the divergence far from the start
    start = [critical(2.11, at_m=12.7, **{FADE: 0.0, EM: "nonlinear"}), critical(2.55, at_m=12.1, **{FADE: 0.0, EM: "linear"})]
    studies.bisections["startup_scale"] = scale_study(start, [FADE, EM], "startup_scale")
    finding = fig8_nonlinear_alone(studies)
    assert finding.verdict == UNDER_CONDITION
    assert "fade_in_m = 0" in finding.condition and "2.11 to 2.39" in finding.condition  # up to the linear stable end
    fig8_diverged = [fig8[0], {**fig8[1], "status": "diverged", "diverged_at_m": 9.0}]
    assert fig8_nonlinear_alone(Studies(tmp_path, {"fig8": fig8_diverged})).verdict == REPRODUCED


def test_fig9_divergence_above_300_kmh_by_roughness_scale(tmp_path: Path) -> None:
    grid = [
        {RATIO: 2000, EM: em, SPEED: v, "status": "ok"} for em in ("linear", "nonlinear") for v in (100.0, 300.0, 400.0, 700.0)
    ]
    studies = Studies(tmp_path, {"fig9": grid})
    assert fig9_diverges_above_300(studies).verdict == NOT_REPRODUCED
    sharp = dict(zip(SPEEDS, [3.0, 2.9, 2.85, 2.8, 0.9, 0.85, 0.8]))
    studies.bisections["fig9_scale"] = speed_study(sharp, dict.fromkeys(SPEEDS))
    finding = fig9_diverges_above_300(studies)
    assert finding.verdict == UNDER_CONDITION and "0.90 to 2.75" in finding.condition and "sharp" in finding.ours_condition
    gradual = dict(zip(SPEEDS, [3.0, 2.6, 2.2, 1.8, 1.5, 1.3, 1.1]))
    studies.bisections["fig9_scale"] = speed_study(gradual, dict(zip(SPEEDS, [3.5, 3.0, 2.6, 2.1, 1.7, 1.5, 1.2])))
    finding = fig9_diverges_above_300(studies)
    assert finding.verdict == PARTLY and "500 km/h" in finding.reason and "gradually" in finding.reason
    grid_diverging = [{**r, "status": "diverged"} if r[EM] == "nonlinear" and r[SPEED] > 300 else r for r in grid]
    assert fig9_diverges_above_300(Studies(tmp_path, {"fig9": grid_diverging})).verdict == REPRODUCED


def test_amplification_looks_at_the_pairs_with_the_smallest_gaps() -> None:
    wide = [(1.0, -1.0 - i * 0.5, f"p{i}") for i in range(8)]
    assert not amplification(wide).amplified  # type: ignore[union-attr]
    near_rail = [*wide[:-1], (2.5, -7.6, "near the rail")]
    result = amplification(near_rail)
    assert result is not None and result.amplified and result.label == "near the rail"
    far = [*wide[:-1], (2.5, -0.5, "far from the rail")]
    assert not amplification(far).amplified  # type: ignore[union-attr]


def test_conclusion2_falls_back_on_the_startup_study(tmp_path: Path) -> None:
    rows = startup_grid({0.0: (2.0, 10.5), 0.5: (1.6, 10.8), 2.0: (1.2, 11.0), 10.0: (0.9, 571.0)})
    for row in rows:
        if row[EM] == "nonlinear":
            row["startup_airgap_min_mm"] = -3.0 - row["voltage_dev_max_v"] / 100.0  # larger ratio, smaller gap
    finding = conclusion2_amplified(Studies(tmp_path, {"startup": rows}))
    assert finding.verdict == UNDER_CONDITION and "fade-in 0 m" in finding.ours_condition


def test_every_finding_says_no_data_without_sweeps(tmp_path: Path) -> None:
    findings = paper_findings(Studies(tmp_path))
    assert len(findings) >= 17 and all(f.verdict == NO_DATA for f in findings)
    assert all(f.topic for f in findings)


def test_verdicts_and_their_lines() -> None:
    with pytest.raises(ValueError, match="verdict"):
        Finding("x", "p", "o", "maybe")
    under = Finding("x", "p", "o", UNDER_CONDITION, "fade_in_m = 0", "1.6 x", "no fade-in in the paper")
    assert under.verdict_line == "reproduced under fade_in_m = 0 (no fade-in in the paper)"
    assert Finding("x", "p", "o", REPRODUCED, reason="ignored").verdict_line == "reproduced"
    assert set(VERDICTS) >= {REPRODUCED, UNDER_CONDITION, PARTLY, NOT_REPRODUCED, NO_DATA}


def test_the_comparison_paragraph_names_each_verdict_from_the_findings() -> None:
    findings = [
        Finding("a", "p", "o", REPRODUCED, topic="topic one"),
        Finding("b", "p", "o", UNDER_CONDITION, "fade_in_m = 0 and roughness 2.1 x KIMM02", topic="topic two"),
        Finding("c", "p", "o", NOT_REPRODUCED, reason="a reason", topic="topic three"),
    ]
    text = " ".join(comparison_paragraph(findings).split())
    assert "3 findings" in text and "topic one" in text and "topic two, under fade_in_m = 0 and roughness" in text
    assert "topic three (a reason)" in text and "1 of them need the irregularity to start" in text


def test_tables_never_show_raw_python_values() -> None:
    text = table([{"a": None, "b": float("nan"), "c": {"ok": 4}, "d": True, "e": 1.23456}], [(k, k) for k in "abcde"])
    assert "None" not in text and "nan" not in text and "{" not in text
    assert "| - | - | ok: 4 | yes | 1.23 |" in text
    assert text_of([1.0, None]) == "1, -"


def test_readme_paragraph_is_replaced_between_the_markers(tmp_path: Path) -> None:
    readme = tmp_path / "README.md"
    readme.write_text(f"# x\n\n## How\n\n{README_START}\nold text\n{README_END}\n\n## Next\n")
    update_readme(readme, "new text\n")
    assert readme.read_text() == f"# x\n\n## How\n\n{README_START}\nnew text\n{README_END}\n\n## Next\n"
    readme.write_text("# no markers\n")
    with pytest.raises(ReportInputError, match="markers"):
        update_readme(readme, "new text")


# --- the report on very short real runs (issue 13) ----------------------------------------------
SHORT = {"run": {"run_length_m": 25.0, "speed_kmh": 300.0}, "guideway": {"n_spans": 3, "monitor_span": 1}}


def small_studies(tmp_path: Path) -> Path:
    """A Fig. 7 grid with time series and a stability study that varies neither z0 nor the
    ratio (the default output of `maglev stability my.toml` with one grid key)."""
    sweeps = tmp_path / "sweeps"
    grid = {"run.em_model": ["linear", "nonlinear"]}
    fig7 = sweep_from_dict({"scenario": SHORT, "grid": grid, "keep_timeseries": True}, "fig7", tmp_path)
    run_sweep(fig7, sweeps / "fig7", "monolithic", executor=SerialExecutor(), progress=False)
    mine = sweep_from_dict(
        {
            "scenario": SHORT,
            "grid": {"run.em_model": ["nonlinear"]},
            "bisect": {"key": "run.speed_kmh", "low": 100.0, "high": 300.0, "scan_step": 100.0, "tolerance": 10.0},
        },
        "my",
        tmp_path,
    )
    run_stability(mine, sweeps / "my", "monolithic", executor=SerialExecutor(), progress=False)
    return sweeps


def test_report_of_a_stability_study_without_z0_has_no_raw_values(tmp_path: Path) -> None:
    sweeps = small_studies(tmp_path)
    study = load_bisection(sweeps, "my")
    assert study is not None and study.key == SPEED and len(study.cases) == 1
    assert len(study.cases[0].runs) == len(study.cases[0].evaluated) == 3  # the runs found by their parameters
    start = start_geometry(sweeps / "fig7", "em_model-linear")
    scenario = Scenario.from_dict(SHORT)
    magnets = scenario.vehicle_params().matrices.magnet_x_m
    assert start is not None and start.front_m == scenario.values["run"]["approach_m"]
    assert start.rear_m - start.front_m == pytest.approx(magnets.max() - magnets.min())
    assert start.step_mm == pytest.approx(scenario.irregularity_samples()[1][0] * 1e3)
    report = write_report(sweeps, tmp_path / "report")
    text = report.read_text()
    assert "## Bisection study `my`" in text and (tmp_path / "report" / "my.png").stat().st_size > 5_000
    assert "The paper's findings, point by point" in text and "no data" in text
    for raw in ("None", "nan", "{'", "Verdicts: {"):
        assert raw not in text, raw
    assert (tmp_path / "report" / "comparison.md").read_text() in text


def test_report_command_refuses_a_missing_sweeps_folder(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    missing = tmp_path / "nonexistent"
    assert main(["report", "--sweeps", str(missing), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert "--sweeps" in err and "nonexistent" in err and "no such folder" in err
    assert not (tmp_path / "out").exists()  # nothing written
    a_file = tmp_path / "file"
    a_file.write_text("x")
    assert main(["report", "--sweeps", str(a_file), "--out", str(tmp_path / "out")]) == 2
    assert main(["report", "--sweeps", str(tmp_path), "--out", str(a_file / "sub")]) == 2
    assert "--out" in capsys.readouterr().err


def test_report_command_regenerates_the_readme_paragraph(tmp_path: Path) -> None:
    (tmp_path / "sweeps").mkdir()
    readme = tmp_path / "README.md"
    readme.write_text(f"intro\n{README_START}\nold\n{README_END}\nend\n")
    assert main(["report", "--sweeps", str(tmp_path / "sweeps"), "--out", str(tmp_path / "r"), "--readme", str(readme)]) == 0
    text = readme.read_text()
    assert "old" not in text and (tmp_path / "r" / "comparison.md").read_text().strip() in text
    assert text.startswith("intro\n") and text.endswith("end\n")


def test_startup_points_pair_the_models_of_each_setup() -> None:
    rows = startup_grid({0.0: (1.5, 10.0), 5.0: (1.0, 300.0)})
    rows.append(startup_row("KIMM03", 0.0, "linear", 10.0, 3.0, 12.0))  # no nonlinear partner
    points = startup_points(rows)
    assert [(p.profile, p.fade_in_m) for p in points] == [("KIMM02", 0.0), ("KIMM02", 5.0)]
    assert points[0].voltage_ratio == pytest.approx(1.5)


def test_load_bisection_reads_a_written_study(tmp_path: Path) -> None:
    folder = tmp_path / "s"
    (folder / "runs" / "a").mkdir(parents=True)
    case = {FADE: 0.0, EM: "nonlinear", "result": "diverges", "last_stable": 2.0, "first_diverged": 2.1, "diverged_at_m": 12.0}
    data = {
        "description": "d",
        "engine": "monolithic",
        "parameter_keys": [FADE, EM],
        "bisect": SCALE_SETTINGS,
        "cases": [{**case, "evaluated": {"2": "ok", "2.1": "diverged"}}],
    }
    (folder / "stability.json").write_text(json.dumps(data))
    summary = {
        "status": "diverged",
        "airgap_dev_min_mm": -8.0,
        "parameters": {FADE: 0.0, EM: "nonlinear", "irregularity.scale": 2.1},
    }
    (folder / "runs" / "a" / "summary.json").write_text(json.dumps(summary))
    study = load_bisection(tmp_path, "s")
    assert study is not None and study.find(irregularity__fade_in_m=0.0) is not None
    c = study.cases[0]
    assert c.first_diverged == 2.1 and c.evaluated == {2.0: "ok", 2.1: "diverged"} and c.runs[2.1]["airgap_dev_min_mm"] == -8.0


def test_scenario_of_the_small_studies_is_valid() -> None:
    Scenario.from_dict(SHORT)  # the runs above use it; a schema change shows here first
