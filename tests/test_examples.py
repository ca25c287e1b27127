"""Every script in examples/ runs (with short settings) and produces what it says."""

from __future__ import annotations

import runpy
from pathlib import Path

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def example(name: str):
    return runpy.run_path(str(EXAMPLES / f"{name}.py"), run_name="example")["main"]


def test_run_and_plot(tmp_path: Path, capsys) -> None:
    result = example("run_and_plot")(run_length_m=30.0, out=tmp_path)
    assert result.status == "ok" and result.engine.startswith("cosim")
    assert {"panels.png", "summary.json", "timeseries.csv", "timeseries.png"} <= {p.name for p in tmp_path.iterdir()}
    assert "voltage_dev_max_v" in capsys.readouterr().out


def test_sweep_speed(tmp_path: Path) -> None:
    table = example("sweep_speed")(speeds_kmh=(200.0, 400.0), run_length_m=20.0, out=tmp_path, workers=1)
    assert len(table) == 4 and (table["status"] == "ok").all()
    assert (tmp_path / "voltage_vs_speed.png").stat().st_size > 5_000 and (tmp_path / "sweep.csv").is_file()


def test_compare_controllers(tmp_path: Path) -> None:
    comparison = example("compare_controllers")(run_length_m=30.0, out=tmp_path)
    assert comparison.reference.status == comparison.other.status == "ok"
    assert comparison.other.scenario.values["cosim"]["controller_fmu"] == "pid"
    assert comparison.differences["voltage"] > 0.1  # two different controllers: clearly different voltages
    assert (tmp_path / "compare.png").is_file() and (tmp_path / "compare.json").is_file()


def test_own_controller(tmp_path: Path, capsys) -> None:
    """The worked example controller: built, checked, run beside UTM-01, a parameter set from
    the scenario, and its coupling measured against a converged reference."""
    done = example("own_controller")(run_length_m=40.0, out=tmp_path)
    assert done["built"].path.is_file() and done["report"].verdict == "pass"
    assert done["run"].status == "ok" and done["run"].summary["controller"].startswith("MaglevExamplePdController.fmu (GUID ")
    assert done["versus"].differences["voltage"] > 0.1  # not UTM-01
    assert done["stiffer"].summary["airgap_dev_min_mm"] != done["run"].summary["airgap_dev_min_mm"]  # kd reached the FMU
    assert done["coupling"].reference_check is not None and (tmp_path / "coupling" / "compare.json").is_file()
    assert "verdict: usable" in capsys.readouterr().out


def test_sweep_gains(tmp_path: Path) -> None:
    table = example("sweep_gains")(gains=(800.0, 1400.0), speeds_kmh=(300.0,), run_length_m=20.0, out=tmp_path, workers=1)
    assert len(table) == 2 and (table["status"] == "ok").all() and (table["controller"] == "pid").all()
    assert table["voltage_dev_max_v"].nunique() == 2  # the gain changed the runs
    assert (tmp_path / "airgap_vs_kd.png").stat().st_size > 5_000
