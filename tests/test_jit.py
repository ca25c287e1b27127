"""The compiled kernels (numba) and the plain numpy path are one source and give one answer.

The model modules' kernels are compiled by ``fmus.maglev_fmu_support.jit`` where numba is
installed; with ``MAGLEV_JIT=0`` (or without numba, as inside an FMU run by a Python that
lacks it) the same functions run as plain numpy. A run in a subprocess with ``MAGLEV_JIT=0``
must give the same time series as the compiled run here, for the monolithic engine and for
the co-simulation (whose FMUs use the same kernels).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from fmus import maglev_fmu_support as support
from fmus.controller import maglev_controller_model as ctl
from fmus.guideway import maglev_guideway_model as gw
from fmus.vehicle import maglev_vehicle_model as veh
from orchestrator.master import run_cosim
from orchestrator.monolithic import run_monolithic
from orchestrator.scenario import Scenario

ROOT = Path(__file__).resolve().parents[1]

# three spans, the vehicle crosses two supports with every magnet, KIMM02 roughness
SCENARIO = {"run": {"run_length_m": 40.0, "speed_kmh": 300.0}, "guideway": {"n_spans": 3, "monitor_span": 1}}

_RUN_BOTH = """
import json, sys
import numpy as np
from fmus import maglev_fmu_support as support
from orchestrator.master import run_cosim
from orchestrator.monolithic import run_monolithic
from orchestrator.scenario import Scenario
sc = Scenario.from_dict(json.loads(sys.argv[1]))
out = {"jit": support.JIT_ENABLED}
for name, run in (("mono", run_monolithic), ("cosim", run_cosim)):
    r = run(sc, progress=False)
    out.update({f"{name}:{k}": v for k, v in r.channels.items()})
np.savez(sys.argv[2], **out)
"""


def rel(a: np.ndarray, b: np.ndarray) -> float:
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    scale = np.abs(b).max()
    return float(np.abs(a - b).max() / scale) if scale else float(np.abs(a).max())


def test_kernels_are_compiled_where_numba_is_installed() -> None:
    numba = pytest.importorskip("numba")
    if os.environ.get("MAGLEV_JIT", "1") == "0":
        pytest.skip("MAGLEV_JIT=0 is set")
    assert support.JIT_ENABLED
    for kernel in (veh.response_kernel, veh.advance_kernel, gw.surface_kernel, gw.modal_rates, ctl.rates_and_voltage):
        assert isinstance(kernel, numba.core.registry.CPUDispatcher), kernel


def test_plain_numpy_path_gives_the_compiled_results(tmp_path: Path) -> None:
    sc = Scenario.from_dict(SCENARIO)
    here = {"mono": run_monolithic(sc, progress=False), "cosim": run_cosim(sc, progress=False)}
    out = tmp_path / "plain.npz"
    env = {**os.environ, "MAGLEV_JIT": "0", "PYTHONPATH": str(ROOT)}
    proc = subprocess.run(
        [sys.executable, "-c", _RUN_BOTH, json.dumps(SCENARIO), str(out)], env=env, cwd=ROOT, capture_output=True, text=True
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    plain = np.load(out)
    assert not bool(plain["jit"])  # the subprocess really ran plain numpy
    for engine, result in here.items():
        assert result.status == "ok"
        for key, values in result.channels.items():
            # the same operations; only the summation order inside small matrix products may differ
            assert rel(values, plain[f"{engine}:{key}"]) < 1e-12, (engine, key)
