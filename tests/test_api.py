"""The Python API (import maglev): the same results, files and errors as the command line."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

import maglev
from orchestrator.cli import main
from orchestrator.results import EXIT_BAD_INPUT

SHORT = {"run": {"run_length_m": 40.0}, "guideway": {"n_spans": 2, "monitor_span": 1}}


@pytest.fixture(scope="module")
def short_result() -> maglev.RunResult:
    return maglev.run(maglev.Scenario("short", **SHORT), engine="monolithic", progress=False)


def test_run_result_table_files_and_plot(short_result: maglev.RunResult, tmp_path: Path) -> None:
    result = short_result
    assert result.status == "ok" and result.summary["status"] == "ok"
    frame = result.to_dataframe()
    summary = result.save(tmp_path, parquet=True)
    assert json.loads((tmp_path / "summary.json").read_text()) == json.loads(json.dumps(summary))
    with (tmp_path / "timeseries.csv").open() as fh:
        header = next(csv.reader(fh))
    # index time_s, then exactly the CSV's columns, values the CSV's to its 8 digits
    assert frame.index.name == "time_s" and header == ["time_s", *frame.columns]
    assert "airgap_dev_mm[16]" in frame.columns and "magnet_force_kn[1]" in frame.columns
    csv_values = np.loadtxt(tmp_path / "timeseries.csv", delimiter=",", skiprows=1)
    assert np.allclose(csv_values[:, 1:], frame.to_numpy(), rtol=1e-7, atol=1e-12)
    parquet = pd.read_parquet(tmp_path / "timeseries.parquet")
    assert list(parquet.columns) == header
    assert np.array_equal(parquet.to_numpy()[:, 1:], frame.to_numpy())  # Parquet keeps full precision
    assert frame["airgap_dev_mm[1]"].iloc[0] == 0.0  # a deviation: zero in the initial equilibrium
    fig = result.plot()
    assert len(fig.axes) == 6
    assert "monolithic-rk4" in repr(result) and "status='ok'" in repr(result)


def test_load_with_values_and_keyword_scenario_agree(tmp_path: Path) -> None:
    path = tmp_path / "s.toml"
    path.write_text("[run]\nrun_length_m = 40.0\n[guideway]\nn_spans = 2\nmonitor_span = 1\n")
    loaded = maglev.load(path).with_values(run={"speed_kmh": 400.0})
    made = maglev.Scenario("s", run={"run_length_m": 40.0, "speed_kmh": 400.0}, guideway=SHORT["guideway"], base_dir=tmp_path)
    assert loaded == made
    assert maglev.run(path, engine="monolithic", progress=False).scenario.name == "s"


def test_errors_are_the_command_lines_scenario_errors(tmp_path: Path, capsys) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("[run]\nspeed_kmh = -300.0\n")
    with pytest.raises(maglev.ScenarioError) as err:
        maglev.run(bad, engine="monolithic")
    assert main(["run", str(bad), "--engine", "monolithic", "--quiet"]) == EXIT_BAD_INPUT
    assert capsys.readouterr().err.strip() == f"maglev: error: {err.value}"
    with pytest.raises(maglev.ScenarioError, match="speed_kmh"):
        maglev.Scenario(run={"speed_kmh": -1.0})
    with pytest.raises(maglev.ScenarioError, match="co-simulation options"):
        maglev.run(maglev.Scenario(**SHORT), engine="monolithic", scheme="jacobi")
    with pytest.raises(maglev.ScenarioError, match="not available"):
        maglev.run(maglev.Scenario(**SHORT), engine="warp")


def test_sweep_of_a_grid_is_the_table_of_sweep_csv(tmp_path: Path) -> None:
    base = maglev.Scenario("grid", run={"run_length_m": 25.0}, guideway={"n_spans": 3, "monitor_span": 1})
    out = tmp_path / "sw"
    table = maglev.sweep({"run.speed_kmh": [200.0, 300.0]}, base=base, engine="monolithic", workers=1, out=out, parquet=True)
    assert list(table.index) == ["speed_kmh-200", "speed_kmh-300"] and table.index.name == "run_id"
    assert (table["status"] == "ok").all()
    with (out / "sweep.csv").open() as fh:
        header = next(csv.reader(fh))
    assert header == ["run_id", *table.columns]
    assert table.loc["speed_kmh-300", "run.speed_kmh"] == 300.0
    parquet = pd.read_parquet(out / "sweep.parquet")
    assert list(parquet.columns) == header
    assert np.allclose(parquet["voltage_dev_max_v"], table["voltage_dev_max_v"].astype(float))
    # without out: a temporary folder, nothing left behind, the same numbers
    again = maglev.sweep({"run.speed_kmh": [300.0]}, base=base, engine="monolithic", workers=1)
    assert again.loc["speed_kmh-300", "voltage_dev_max_v"] == table.loc["speed_kmh-300", "voltage_dev_max_v"]
    with pytest.raises(maglev.ScenarioError, match="speed_kmh"):
        maglev.sweep({"run.speed_kmh": [-5.0]}, base=base, engine="monolithic", workers=1)


def test_compare_two_finished_runs(short_result: maglev.RunResult, tmp_path: Path) -> None:
    linear = maglev.run(short_result.scenario, engine="monolithic", em_model="linear", progress=False)
    comparison = maglev.compare(short_result, linear, labels=("nonlinear", "linear"))
    diffs = comparison.differences
    assert set(diffs) == {"airgap", "carbody_acc", "bogie_acc", "deflection_mid", "current", "voltage"}
    assert 0 < diffs["voltage"] < 0.5  # the two magnet models differ, a little, on KIMM02 at 300 km/h
    report = comparison.save(tmp_path)
    assert json.loads((tmp_path / "compare.json").read_text())["reference"] == "nonlinear" == report["reference"]
    table = comparison.to_dataframe()
    assert list(table.columns) == ["nonlinear", "linear"] and table.loc["em_model", "linear"] == "linear"


def test_build_fmus_checks_its_folder_and_names(tmp_path: Path) -> None:
    with pytest.raises(maglev.ScenarioError, match="unknown"):
        maglev.build_fmus(tmp_path, only=["flux_capacitor"])
    (tmp_path / "file").write_text("")
    with pytest.raises(maglev.ScenarioError, match="is a file, not a folder"):
        maglev.build_fmus(tmp_path / "file")
    paths = maglev.build_fmus(tmp_path / "fmus", only=["controller"])
    assert paths["controller"].is_file() and paths["controller"].parent == tmp_path / "fmus"


def test_results_doc_names_every_column_and_key(short_result: maglev.RunResult) -> None:
    """docs/results.md documents every timeseries.csv column and summary.json key (issue 15)."""
    import re

    from orchestrator.results import timeseries_units

    doc = (Path(__file__).resolve().parents[1] / "docs" / "results.md").read_text()
    documented = set(re.findall(r"^\| `([^`]+)`", doc, flags=re.M))
    columns = {re.sub(r"\[\d+\]$", "", name) for name in timeseries_units()}  # airgap_dev_mm[3] -> airgap_dev_mm
    missing = {c for c in columns if c not in documented and not any(d.startswith(f"{c}[") for d in documented)}
    assert not missing, f"timeseries columns not in docs/results.md: {sorted(missing)}"
    cosim = maglev.run(short_result.scenario, progress=False).summary
    diverged = {"diverged_at_s", "diverged_at_m", "diverged_at_x_m", "diverged_reason", "diverged_magnet", "diverged_bogie"}
    keys = set(short_result.summary) | set(cosim) | diverged
    assert not keys - documented, f"summary keys not in docs/results.md: {sorted(keys - documented)}"
    for name in columns | keys:  # the unit is in the name (or the quantity has none)
        assert "_dev" in name or not any(word in name for word in ("airgap", "current", "voltage", "sensor_gap")), name


# --- a script that sweeps on worker processes ---------------------------------------------------
UNGUARDED_SCRIPT = """\
import maglev

print("script started", flush=True)
base = maglev.Scenario("s", run={"run_length_m": 25.0}, guideway={"n_spans": 3})
table = maglev.sweep({"run.speed_kmh": [100, 200, 300]}, base=base, engine="monolithic", workers=2)
"""


def test_a_script_that_sweeps_outside_the_main_guard_is_refused_at_once(tmp_path: Path) -> None:
    import subprocess
    import sys

    script = tmp_path / "my_sweep.py"
    script.write_text(UNGUARDED_SCRIPT)
    proc = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, cwd=tmp_path, timeout=120)
    assert proc.returncode == 1 and proc.stdout.count("script started") == 1  # not again in every worker
    assert "BrokenProcessPool" not in proc.stderr and "bootstrapping" not in proc.stderr
    assert f"ScenarioError: {script}, line 5 (table = maglev.sweep(" in proc.stderr
    assert 'if __name__ == "__main__":\n        table = maglev.sweep({"run.speed_kmh"' in proc.stderr
    assert not (tmp_path / "results").exists()


@pytest.mark.parametrize(
    ("source", "refused"),
    [
        ("check()\n", True),
        ("def main():\n    check()\n\nmain()\n", True),
        ('if __name__ == "__main__":\n    check()\n', False),
        ("if '__main__' == __name__:\n    x = 1\n    check()\n", False),
        ('def main():\n    check()\n\nif __name__ == "__main__":\n    main()\n', False),
    ],
)
def test_the_main_guard_is_found_where_the_script_calls(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, source: str, refused: bool
) -> None:
    import types

    from orchestrator.sweep.executors import require_main_guard

    path = tmp_path / "script.py"
    path.write_text(source)
    module = types.ModuleType("__main__")
    module.__file__ = str(path)
    module.check = require_main_guard
    monkeypatch.setitem(__import__("sys").modules, "__main__", module)
    code = compile(source, str(path), "exec")
    if refused:
        with pytest.raises(maglev.ScenarioError, match=r'outside `if __name__ == "__main__":`'):
            exec(code, vars(module))
    else:
        exec(code, vars(module))
