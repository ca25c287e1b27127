"""The three FMUs in libcosim (the OSP C++ co-simulation engine), 2 s of the Fig. 7 case.

libcosim's fixed-step algorithm steps every FMU, then reads its outputs and passes them on:
outputs with direct feedthrough (vehicle ``w -> acc, gap, force``) are read *before* the
new inputs arrive. That is Jacobi, but not our Jacobi, which exchanges at the consistent
point (guideway -> vehicle -> controller -> vehicle, outputs re-read after each input).
So libcosim is checked against our FMU layer running its exchange rule
(:func:`orchestrator.ssp.run_outputs_after_step`), and both Jacobi variants against the
monolithic reference (numbers in docs/own_controller.md).
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("libcosimpy")

from orchestrator.master import run_cosim  # noqa: E402
from orchestrator.monolithic import run_monolithic  # noqa: E402
from orchestrator.scenario import Scenario, load_scenario  # noqa: E402
from orchestrator.ssp import export_ssp, run_outputs_after_step  # noqa: E402
from orchestrator.system import system_for_scenario  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
STEP_S = 1e-3


def _n(name: str, n: int) -> list[str]:
    return [f"{name}[{i + 1}]" for i in range(n)]


RECORD = {
    "vehicle": [*_n("airgap", 16), "carbody_acc", *_n("current", 8)],
    "guideway": ["deflection_mid"],
    "controller": _n("voltage", 8),
}
CHANNELS = {  # response -> (unit, variables)
    "airgap": ("vehicle", _n("airgap", 16)),
    "carbody_acc": ("vehicle", ["carbody_acc"]),
    "current": ("vehicle", _n("current", 8)),
    "deflection_mid": ("guideway", ["deflection_mid"]),
    "voltage": ("controller", _n("voltage", 8)),
}


def fig7_two_seconds() -> Scenario:
    """Fig. 7 (300 km/h, KIMM02, ratio 3000, nonlinear) cut to 167 m = 2.0 s, 7 spans."""
    return load_scenario(ROOT / "scenarios" / "fig7_kimm02_300kmh.toml").with_values(
        run={"run_length_m": 166.7}, guideway={"n_spans": 7, "monitor_span": 3}
    )


def run_libcosim_in_subprocess(n_steps: int, out: Path, ssp: Path | None = None) -> dict[str, np.ndarray]:
    """libcosim run of the Fig. 7 cut, in a process of its own: libcosim unloads the FMUs'
    libraries when the execution is destroyed, which pythonfmu FMUs do not survive in a
    process that still holds Python objects they made."""
    code = (
        "import json, sys, numpy as np\n"
        "from tests.test_libcosim import fig7_two_seconds, RECORD, STEP_S\n"
        "from orchestrator.system import system_for_scenario\n"
        "from orchestrator.ssp import simulate_with_libcosim\n"
        "n, out, ssp = int(sys.argv[1]), sys.argv[2], sys.argv[3] or None\n"
        "system = None if ssp else system_for_scenario(fig7_two_seconds())\n"
        "data = simulate_with_libcosim(n, STEP_S, RECORD, system=system, ssp=ssp)\n"
        "np.savez(out, **data)\n"
    )
    proc = subprocess.run(
        [sys.executable, "-c", code, str(n_steps), str(out), str(ssp or "")],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    return dict(np.load(out))


def stack(data: dict[str, np.ndarray], unit: str, names: list[str]) -> np.ndarray:
    return np.stack([data[f"{unit}.{n}"] for n in names], axis=-1)


def differences(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> dict[str, float]:
    """Largest |a - b| relative to the peak |b|, per response."""
    out = {}
    for key, (unit, names) in CHANNELS.items():
        x, y = stack(a, unit, names), stack(b, unit, names)
        peak = np.abs(y).max()
        out[key] = float(np.abs(x - y).max() / peak) if peak > 0 else float(np.abs(x).max())
    return out


def as_record(result, n: int) -> dict[str, np.ndarray]:
    """A RunResult (samples at t = 0 .. n h) as ``{"unit.var": values at t = h .. n h}``."""
    data = {}
    for key, (unit, names) in CHANNELS.items():
        values = np.asarray(result.channels[key])[1 : n + 1].reshape(n, -1)
        data.update({f"{unit}.{name}": values[:, i] for i, name in enumerate(names)})
    return data


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, dict[str, np.ndarray]]:
    sc = fig7_two_seconds()
    n = sc.n_steps
    tmp = tmp_path_factory.mktemp("libcosim")
    return {
        "libcosim": run_libcosim_in_subprocess(n, tmp / "libcosim.npz"),
        "after_step": run_outputs_after_step(system_for_scenario(sc), n, STEP_S, RECORD),
        "jacobi": as_record(run_cosim(sc, progress=False, scheme="jacobi"), n),
        "jacobi_plain": as_record(run_cosim(sc, progress=False, scheme="jacobi-plain"), n),
        "monolithic": as_record(run_monolithic(sc, progress=False), n),
    }


def test_libcosim_matches_its_exchange_rule_on_our_fmu_layer(runs) -> None:
    """Same FMUs, same wiring, same parameters, same scheme: within 1 % of peak."""
    diff = differences(runs["libcosim"], runs["after_step"])
    print("libcosim vs our outputs-after-step Jacobi:", json.dumps(diff))
    assert runs["libcosim"]["vehicle.airgap[1]"].shape == (2000,)
    for key in ("airgap", "carbody_acc", "current", "deflection_mid"):
        assert diff[key] < 0.01, (key, diff)
    assert np.abs(stack(runs["libcosim"], "vehicle", _n("airgap", 16))).max() < 0.008  # levitates: |gap| < z0


def test_libcosim_matches_our_master_in_the_same_scheme(runs) -> None:
    """Issue 6: libcosim against our master (run_cosim) in the same Jacobi scheme, 2 s of
    Fig. 7 at 1 ms: within 1 % of peak."""
    diff = differences(runs["libcosim"], runs["jacobi_plain"])
    print("libcosim vs our master, scheme jacobi-plain:", json.dumps(diff))
    for key in ("airgap", "carbody_acc", "current", "deflection_mid"):
        assert diff[key] < 0.01, (key, diff)
    # and the master's scheme is what the output-by-output recording saw
    same = differences(runs["after_step"], runs["jacobi_plain"])
    assert max(same.values()) < 1e-12, same


def test_libcosim_runs_our_ssp_archive(tmp_path: Path) -> None:
    """libcosim's own SSP loader (parameter bindings included) gives the same run as the
    system built by hand through its API."""
    sc = fig7_two_seconds()
    ssp = export_ssp(sc, tmp_path / "maglev.ssp", stop_time_s=0.3)
    from_ssp = run_libcosim_in_subprocess(300, tmp_path / "ssp.npz", ssp=ssp)
    reference = run_outputs_after_step(system_for_scenario(sc), 300, STEP_S, RECORD)
    diff = differences(from_ssp, reference)
    print("libcosim from SSP vs our outputs-after-step Jacobi (0.3 s):", json.dumps(diff))
    for key in ("airgap", "carbody_acc", "current"):  # the monitored span is not reached in 0.3 s:
        assert diff[key] < 0.01, (key, diff)
