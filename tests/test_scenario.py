"""Scenario files: defaults, validation messages, the shipped profile."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

from fmus.guideway import maglev_guideway_model as gw
from orchestrator.scenario import Scenario, ScenarioError, load_scenario

ROOT = Path(__file__).resolve().parents[1]


def test_fig7_scenario_is_the_papers_case() -> None:
    sc = load_scenario(ROOT / "scenarios" / "fig7_kimm02_300kmh.toml")
    assert sc.values["run"]["speed_kmh"] == 300.0
    assert sc.run_length_m == 750.0
    assert sc.time_step_s == 0.001
    assert sc.profile_name == "kimm02"
    gp = sc.guideway_params()
    assert (gp.mass_per_length_kg_m, gp.first_frequency_hz) == (3360.0, 5.13)
    assert gp.omega[0] == pytest.approx(2 * np.pi * 5.13)  # EI reproduces f1 exactly


@pytest.mark.parametrize("path", sorted((ROOT / "scenarios").glob("*.toml")))
def test_every_shipped_scenario_loads(path: Path) -> None:
    load_scenario(path)


@pytest.mark.parametrize(
    ("data", "words"),
    [
        ({"run": {"speed_kmh": 0.0}}, ["speed_kmh", "0.0", "(0, 1000] km/h"]),
        ({"run": {"speed_kmh": 1e6}}, ["speed_kmh", "1000000.0", "(0, 1000] km/h"]),  # issue 13 item 5
        ({"run": {"run_length_m": 0.05}}, ["run_length_m", "0.05", "shorter than one step", "at least one step"]),
        (
            {"guideway": {"n_spans": 5}, "run": {"run_length_m": 400.0}},
            ["run_length_m", "400.0", "guideway ends at 125.0 m", "allow_beyond_guideway"],
        ),
        # conflicting keys name both (issue 13 item 6)
        ({"irregularity": {"file": "p.csv", "profile": "KIMM03"}}, ["file = 'p.csv'", "profile = 'KIMM03'", "conflict"]),
        (
            {"guideway": {"deflection_ratio": 2000, "mass_t_per_m": 3.0, "first_frequency_hz": 5.0}},
            ["deflection_ratio = 2000", "mass_t_per_m = 3.0", "conflict"],
        ),
        ({"run": {"speed_kmh": -5}}, ["speed_kmh", "-5"]),
        ({"run": {"speed_kmh": "fast"}}, ["speed_kmh", "'fast'", "number"]),
        ({"vehicle": {"z0_mm": 0}}, ["z0_mm", "0", "(0, 100] mm"]),
        ({"vehicle": {"z0_mm": -8.0}}, ["z0_mm", "-8.0"]),
        ({"run": {"sped_kmh": 300}}, ["sped_kmh", "unknown key", "speed_kmh"]),
        ({"vehicel": {}}, ["vehicel", "unknown section"]),
        ({"guideway": {"deflection_ratio": 2200}}, ["deflection_ratio", "2200", "3000"]),
        ({"guideway": {"n_modes": 2.5}}, ["n_modes", "2.5", "whole number"]),
        ({"run": {"em_model": "quadratic"}}, ["em_model", "quadratic", "nonlinear"]),
        ({"irregularity": {"profile": "KIMM09"}}, ["profile", "KIMM09", "KIMM02"]),
        ({"irregularity": {"file": "no/such/profile.csv"}}, ["file", "no/such/profile.csv", "no such file"]),
        ({"run": {"run_length_m": 5000.0}, "guideway": {"n_spans": 300}}, ["run_length_m", "5000.0", "profile ends"]),
        ({"guideway": {"n_spans": 3, "monitor_span": 4}}, ["monitor_span", "4", "1..3"]),
    ],
)
def test_bad_values_are_rejected_naming_key_and_value(data: dict, words: list[str]) -> None:
    with pytest.raises(ScenarioError) as err:
        Scenario.from_dict(data)
    for word in words:
        assert word in str(err.value), str(err.value)


def test_bad_toml_and_missing_file(tmp_path: Path) -> None:
    with pytest.raises(ScenarioError, match="does not exist"):
        load_scenario(tmp_path / "nope.toml")
    with pytest.raises(ScenarioError, match="is a folder"):  # issue 13 item 9
        load_scenario(tmp_path)
    bad = tmp_path / "bad.toml"
    bad.write_text("[run]\nspeed_kmh = \n")
    with pytest.raises(ScenarioError, match="not valid TOML"):
        load_scenario(bad)


def test_i0_follows_z0_by_default() -> None:
    """The paper keeps i0 proportional to z0: 10 mm -> 19.45 A, 16 mm -> 31.11 A (Sec. 3.2)."""
    assert Scenario.from_dict({"vehicle": {"z0_mm": 10.0}}).vehicle_params().nominal_current_a == pytest.approx(19.45)
    assert Scenario.from_dict({"vehicle": {"z0_mm": 16.0}}).vehicle_params().nominal_current_a == pytest.approx(31.12)
    assert Scenario.from_dict({"vehicle": {"z0_mm": 16.0, "i0_a": 31.11}}).vehicle_params().nominal_current_a == 31.11


def test_user_profile_file_relative_to_scenario(tmp_path: Path) -> None:
    x = np.arange(0.0, 1001.0, 1.0)
    (tmp_path / "bump.csv").write_text("x_m,z_r_mm\n" + "".join(f"{a},{np.sin(a / 7):.6f}\n" for a in x))
    (tmp_path / "s.toml").write_text('[irregularity]\nfile = "bump.csv"\nscale = 2.0\nfade_in_m = 0.0\n')
    irr = load_scenario(tmp_path / "s.toml").irregularity()
    z, _ = irr(np.array([70.0]))
    assert z[0] == pytest.approx(2e-3 * np.sin(10.0), rel=1e-4)
    (tmp_path / "broken.csv").write_text("position,height\n1,2\n")
    (tmp_path / "b.toml").write_text('[irregularity]\nfile = "broken.csv"\n')
    with pytest.raises(ScenarioError, match="x_m"):
        load_scenario(tmp_path / "b.toml")


def test_shipped_kimm02_profile() -> None:
    """Extremes exactly -3.704 / +4.124 mm, 1.25 m spacing, covers the longest run."""
    x, z = gw.read_profile_csv(gw.PROFILE_DIR / gw.KIMM02_FILE)
    assert z.min() * 1e3 == pytest.approx(-3.704, abs=1e-6)
    assert z.max() * 1e3 == pytest.approx(4.124, abs=1e-6)
    assert np.allclose(np.diff(x), 1.25)
    assert x[0] == 0.0 and x[-1] >= 750.0 + 10.0


def test_profile_script_reproduces_the_file() -> None:
    spec = importlib.util.spec_from_file_location("make_kimm02_profile", gw.PROFILE_DIR / "make_kimm02_profile.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    x_new, z_new_mm = module.generate()
    x, z = gw.read_profile_csv(gw.PROFILE_DIR / gw.KIMM02_FILE)
    assert np.allclose(x_new, x) and np.allclose(z_new_mm * 1e-3, z, atol=1e-9)


def test_irregularity_fades_in_smoothly_and_is_scaled() -> None:
    kimm03 = Scenario.from_dict({"irregularity": {"profile": "KIMM03"}}).irregularity()
    kimm02 = Scenario.from_dict({"irregularity": {"profile": "KIMM02"}}).irregularity()
    x = np.array([-5.0, 0.0, 3.0, 50.0, 123.4])
    z3, s3 = kimm03(x)
    z2, s2 = kimm02(x)
    assert z3[0] == 0.0 and z3[1] == 0.0 and s3[1] == 0.0  # rigid approach, C1 at the fade start
    assert np.allclose(z3, 1.5 * z2) and np.allclose(s3, 1.5 * s2)
    # the slope is the derivative of the value (finite-difference check across the fade-in)
    xs = np.linspace(0.5, 30.0, 50)
    h = 1e-5
    fd = (kimm02(xs + h)[0] - kimm02(xs - h)[0]) / (2 * h)
    assert np.allclose(kimm02(xs)[1], fd, atol=1e-7)


def test_a_run_may_leave_the_guideway_when_the_scenario_says_so() -> None:
    """Past the last span (and the profile's end) only with [run] allow_beyond_guideway."""
    sc = Scenario.from_dict({"guideway": {"n_spans": 1}, "run": {"run_length_m": 40.0, "allow_beyond_guideway": True}})
    assert sc.run_length_m == 40.0
    with pytest.raises(ScenarioError, match="allow_beyond_guideway"):
        Scenario.from_dict({"run": {"run_length_m": 5000.0}, "guideway": {"n_spans": 300}})  # past the profile
    Scenario.from_dict({"run": {"run_length_m": 5000.0, "allow_beyond_guideway": True}, "guideway": {"n_spans": 300}})
    Scenario.from_dict({"run": {"run_length_m": 400.0}, "guideway": {"n_spans": 5, "rigid": True}})  # nothing to leave


def test_keyword_sections_with_values_and_round_trip() -> None:
    """Scenario(...) from keyword sections; with_values keeps what was given; to_dict round-trips."""
    sc = Scenario("mine", run={"speed_kmh": 400.0}, guideway={"mass_t_per_m": 3.0, "first_frequency_hz": 5.0})
    assert sc.values["run"]["speed_kmh"] == 400.0 and sc.guideway_params().first_frequency_hz == 5.0
    assert Scenario.from_dict(sc.to_dict(), name="mine", base_dir=sc.base_dir) == sc
    # the default deflection ratio is not 'given': a girder by mass and frequency does not conflict with it
    girder = Scenario().with_values(guideway={"mass_t_per_m": 3.0, "first_frequency_hz": 5.0})
    assert girder.guideway_params().mass_per_length_kg_m == 3000.0
    assert "deflection_ratio" not in girder.to_dict()["guideway"]
    back = girder.with_values(guideway={"mass_t_per_m": None, "first_frequency_hz": None, "deflection_ratio": 2000})
    assert back.guideway_params().first_frequency_hz == 4.41
    with pytest.raises(ScenarioError, match="unknown section"):
        Scenario(runn={"speed_kmh": 300.0})
    assert "speed_kmh" in repr(sc) and "mine" in repr(sc)
