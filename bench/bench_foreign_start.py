"""Start-up of a foreign host on our FMUs: libcosim (libcosimpy) on ``maglev export-ssp`` output.

Run by hand, not in CI::

    python bench/bench_foreign_start.py [--runs 3] [--scenario scenarios/quick_100m.toml]

Exports the scenario as an SSP archive, then runs libcosim on it in ``--runs`` fresh
processes one after the other. libcosim unpacks the FMUs to a new temporary folder every
time, as most tools do. Each process prints how long it took from loading the archive to
the end of its first macro step (the FMUs instantiated, initialised, their kernels compiled
or loaded) and then to the end of 100 steps. The runs share one empty numba cache folder
(``XDG_CACHE_HOME``), so the first run compiles the kernels and the later ones show what a
user pays every other time.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

RUN = """
import sys, time
t0 = time.perf_counter()
from libcosimpy.CosimExecution import CosimExecution
from libcosimpy.CosimLogging import CosimLogLevel, log_output_level
log_output_level(CosimLogLevel.ERROR)
t1 = time.perf_counter()
execution = CosimExecution.from_ssp_file(sys.argv[1], 1_000_000)
assert execution.step(1)
t2 = time.perf_counter()
assert execution.step(99)
t3 = time.perf_counter()
print(f"import {t1 - t0:.2f} s, archive to first step {t2 - t1:.2f} s, 100 steps {t3 - t1:.2f} s")
"""


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--scenario", type=Path, default=ROOT / "scenarios" / "quick_100m.toml")
    args = parser.parse_args(argv)

    from orchestrator.scenario import load_scenario
    from orchestrator.ssp import export_ssp

    with tempfile.TemporaryDirectory(prefix="maglev-foreign-") as tmp:
        ssp = export_ssp(load_scenario(args.scenario), Path(tmp) / "system.ssp")
        env = dict(os.environ, XDG_CACHE_HOME=str(Path(tmp) / "cache"))
        env.pop("NUMBA_CACHE_DIR", None)
        for run in range(1, args.runs + 1):
            proc = subprocess.run([sys.executable, "-c", RUN, str(ssp)], env=env, capture_output=True, text=True, cwd=tmp)
            if proc.returncode != 0:
                print(f"run {run}: failed (exit {proc.returncode})\n{proc.stderr[-2000:]}")
                return 1
            print(f"run {run} (fresh process, fresh unpack folder): {proc.stdout.strip()}")
        folders = sorted(p.name for p in (Path(tmp) / "cache" / "maglev-numba").iterdir())
        print(f"numba cache after {args.runs} runs: {len(folders)} folders: {', '.join(folders)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
