"""The maglev command line: outputs, exit codes and error messages."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

from orchestrator.cli import main
from orchestrator.results import EXIT_BAD_INPUT, EXIT_DIVERGED, EXIT_OK

SUMMARY_KEYS = (
    "status engine em_model speed_kmh airgap_dev_min_mm airgap_dev_max_mm airgap_dev_rms_mm "
    "carbody_acc_max_m_s2 carbody_acc_rms_m_s2 bogie_acc_max_m_s2 current_dev_max_a voltage_dev_max_v "
    "deflection_max_mm daf_deflection daf_moment sim_time_s wall_time_s"
).split()


def write_scenario(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "case.toml"
    path.write_text(text)
    return path


def test_run_writes_summary_timeseries_and_plot(tmp_path: Path) -> None:
    sc = write_scenario(
        tmp_path, "[run]\nrun_length_m = 60.0\n[guideway]\nn_spans = 3\nmonitor_span = 1\n[irregularity]\nprofile = 'KIMM02'\n"
    )
    out = tmp_path / "out"
    assert main(["run", str(sc), "--engine", "monolithic", "--out", str(out), "--quiet"]) == EXIT_OK
    summary = json.loads((out / "summary.json").read_text())
    for key in SUMMARY_KEYS:
        assert key in summary, key
    assert summary["status"] == "ok" and summary["engine"] == "monolithic-rk4"
    assert summary["daf_deflection"] > 0.9  # the whole vehicle crossed span 1
    assert summary["sim_time_s"] == 0.72
    with (out / "timeseries.csv").open() as fh:
        rows = list(csv.reader(fh))
    header = rows[0]
    assert header[:2] == ["time_s", "distance_m"] and "airgap_dev_mm[16]" in header and "voltage_dev_v[8]" in header
    assert len(rows) == 1 + 721
    assert (out / "timeseries.png").stat().st_size > 10_000


def test_em_override_and_diverged_exit_code(tmp_path: Path) -> None:
    sc = write_scenario(
        tmp_path, "[run]\nrun_length_m = 100.0\n[guideway]\nn_spans = 5\n[irregularity]\nprofile = 'KIMM03'\nscale = 3.0\n"
    )
    out = tmp_path / "div"
    assert main(["run", str(sc), "--engine", "monolithic", "--em", "linear", "--out", str(out), "--quiet"]) == EXIT_DIVERGED
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "diverged" and summary["em_model"] == "linear"
    assert summary["diverged_at_s"] > 0 and summary["diverged_at_m"] > 0 and 1 <= summary["diverged_magnet"] <= 16
    assert (out / "timeseries.csv").exists() and (out / "timeseries.png").exists()


def test_bad_scenario_exits_2_naming_the_key(tmp_path: Path) -> None:
    sc = write_scenario(tmp_path, "[run]\nspeed_kmh = -300.0\n")
    proc = subprocess.run(
        [sys.executable, "-m", "orchestrator.cli", "run", str(sc), "--engine", "monolithic"], capture_output=True, text=True
    )
    assert proc.returncode == EXIT_BAD_INPUT
    assert "speed_kmh" in proc.stderr and "-300.0" in proc.stderr
    assert "Traceback" not in proc.stderr
