"""The native FMUs against the Python FMUs, side by side: cost per macro step and start-up.

Run by hand, not in CI (prints a Markdown table; figures from one run, on a shared machine)::

    python bench/bench_native.py [--repeat 2] [--scenario scenarios/fig7_kimm02_300kmh.toml]

1. Our master (Gauss-Seidel, the scenario's macro step) with the Python and the native FMUs:
   wall time per macro step and real-time factor, the least of ``--repeat`` runs. With the
   native FMUs, how much of it is our master's own Python (the time outside the FMI calls).
2. ecos (ecospy) and libcosim (libcosimpy's SSP loader) on ``maglev export-ssp`` archives of
   either kind, each in a fresh process: the whole run (after 10 steps) in one call of the
   tool's own stepping loop, nothing recorded, timed.
3. A C host (tests/data/fmi2_c_master.c, compiled here) from process start to the end of the
   first step of the three native FMUs, unpacked to a new folder, with an empty HOME and no
   cache anywhere, and the same for a whole run (per-step cost with no Python at all).
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
import zipfile
from pathlib import Path
from xml.etree import ElementTree as ET

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

MASTER_C = ROOT / "tests" / "data" / "fmi2_c_master.c"


def _timed(fn, spent: list[float]):  # noqa: ANN001, ANN202 - wraps a ctypes function
    def call(*args):  # noqa: ANN002, ANN202
        t0 = time.perf_counter()
        status = fn(*args)
        spent[0] += time.perf_counter() - t0
        return status

    return call


def our_master(scenario: object, kind: str, repeat: int) -> tuple[float, float]:
    """(seconds per macro step, of it outside the FMUs' calls) of our master: the least of
    ``repeat`` plain runs, and the FMI calls' share timed in one more run (the timing adds its
    own cost to that run only)."""
    import maglev
    from orchestrator.fmu_unit import FmuUnit

    best = min(maglev.run(scenario, fmus=kind, progress=False).wall_time_s for _ in range(repeat))
    start, spent = FmuUnit.start, [0.0]

    def timing_start(self, t0):  # noqa: ANN001, ANN202
        start(self, t0)
        self._get_real, self._set_real, self._step = (_timed(f, spent) for f in (self._get_real, self._set_real, self._step))

    FmuUnit.start = timing_start
    try:
        result = maglev.run(scenario, fmus=kind, progress=False)
    finally:
        FmuUnit.start = start
    n = len(result.time) - 1
    return best / n, best / n - spent[0] / n


FOREIGN_RUN = {
    # each: the archive, loaded and initialised, 10 steps, then the timed steps in one call
    "libcosim": """
import sys, time
from libcosimpy.CosimExecution import CosimExecution
from libcosimpy.CosimLogging import CosimLogLevel, log_output_level
log_output_level(CosimLogLevel.ERROR)
ssp, n, h = sys.argv[1], int(sys.argv[2]), float(sys.argv[3])
execution = CosimExecution.from_ssp_file(ssp, int(round(h * 1e9)))
assert execution.step(10)
t0 = time.perf_counter()
assert execution.step(n)
print((time.perf_counter() - t0) / n)
""",
    "ecos": """
import sys, time
sys.path.insert(0, sys.argv[4])
from orchestrator.foreign import load_tbb
load_tbb()
from ecospy import EcosLib, EcosSimulation
EcosLib.set_log_level("warn")
ssp, n, h = sys.argv[1], int(sys.argv[2]), float(sys.argv[3])
sim = EcosSimulation(ssp_path=ssp, step_size=h)
assert sim.init(parameter_set="scenario")
sim.step(10)
t0 = time.perf_counter()
sim.step(n)
print((time.perf_counter() - t0) / n)
sim.terminate()
sim.free()
""",
}


def foreign(master: str, ssp: Path, steps: int, step_s: float) -> float:
    """Seconds per step of ``master`` on ``ssp``: ``steps`` steps in one call, in a fresh process
    (no recording: the master's own cost and the FMUs')."""
    cmd = [sys.executable, "-c", FOREIGN_RUN[master], str(ssp), str(steps), repr(step_s), str(ROOT)]
    proc = subprocess.run(cmd, capture_output=True, text=True, cwd=ssp.parent, timeout=1800)
    if proc.returncode != 0:
        raise RuntimeError(f"{master} failed:\n{proc.stderr[-2000:]}")
    return float(proc.stdout.strip().splitlines()[-1])


def c_host(ssp: Path, work: Path, steps: int) -> float:
    """Wall time of the C master on the archive's native FMUs, unpacked anew, empty environment."""
    from orchestrator.foreign import read_archive

    exe = work / "fmi2_c_master"
    if not exe.is_file():
        cmd = ["cc", "-std=c99", "-O2", f"-I{ROOT / 'fmus' / 'native' / 'fmi2'}", str(MASTER_C), "-o", str(exe), "-ldl"]
        subprocess.run(cmd, check=True)
    run = Path(tempfile.mkdtemp(dir=work))
    archive = read_archive(ssp, run)
    lines, index = [], {}
    for unit, fmu in archive["fmus"].items():
        folder = run / unit
        with zipfile.ZipFile(fmu) as z:
            z.extractall(folder)
            root = ET.fromstring(z.read("modelDescription.xml"))
        refs = {sv.get("name"): sv.get("valueReference") for sv in root.find("ModelVariables")}
        index[unit] = (len(index), refs)
        lines.append(f"fmu {folder} {root.find('CoSimulation').get('modelIdentifier')} {root.get('guid')}")
    for src, src_var, dst, dst_var in archive["links"]:
        lines.append(f"connect {index[src][0]} {index[src][1][src_var]} {index[dst][0]} {index[dst][1][dst_var]}")
    lines.append(f"record {index['vehicle'][0]} {index['vehicle'][1]['airgap[16]']} airgap16")
    lines += [f"steps {steps}", "step 0.001"]
    config = run / "config.txt"
    config.write_text("\n".join(lines) + "\n")
    home = run / "home"
    home.mkdir()
    t0 = time.perf_counter()
    subprocess.run(["env", "-i", f"HOME={home}", str(exe), str(config), str(run / "out.csv")], check=True, capture_output=True)
    return time.perf_counter() - t0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=2)
    parser.add_argument("--scenario", type=Path, default=ROOT / "scenarios" / "fig7_kimm02_300kmh.toml")
    args = parser.parse_args(argv)

    import maglev
    from orchestrator.foreign import available

    scenario = maglev.load(args.scenario)
    h = scenario.values["cosim"]["macro_step_s"]
    stop = scenario.steps_of(h) * h
    rows = []
    for kind in ("python", "native"):
        per_step, outside = our_master(scenario, kind, args.repeat)
        rows.append((f"our master, Gauss-Seidel, {kind} FMUs", per_step, outside))
    with tempfile.TemporaryDirectory(prefix="maglev-bench-native-") as tmp:
        work = Path(tmp)
        ssp = {kind: maglev.export_ssp(scenario, work / f"{kind}.ssp", fmus=kind) for kind in ("python", "native")}
        for master in ("ecos", "libcosim"):
            if available(master) is not None:
                continue
            for kind in ("python", "native"):
                steps = scenario.steps_of(h) - 10
                rows.append((f"{master} (generic Jacobi), {kind} FMUs", foreign(master, ssp[kind], steps, h), None))
        first = min(c_host(ssp["native"], work, 1) for _ in range(3))
        whole = c_host(ssp["native"], work, scenario.steps_of(h))
        rows.append(("C host (generic Jacobi), native FMUs, env -i", (whole - first) / (scenario.steps_of(h) - 1), None))
    print(f"{args.scenario.name}: {scenario.steps_of(h)} macro steps of {h * 1e3:g} ms ({stop:g} s simulated)\n")
    print("| master | us per macro step | real-time factor | of it outside the FMUs |")
    print("|---|---|---|---|")
    for name, per_step, outside in rows:
        extra = "" if outside is None else f"{outside * 1e6:.0f} us ({100 * outside / per_step:.0f} %)"
        print(f"| {name} | {per_step * 1e6:.1f} | {h / per_step:.1f}x | {extra} |")
    print(
        f"\nC host from process start to the end of the first step (3 native FMUs, fresh folder, no cache): {first * 1e3:.1f} ms"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
