"""The native FMUs against the Python FMUs, side by side: cost per macro step and start-up.

Run by hand, not in CI (prints a Markdown table; figures from one run, on a shared machine)::

    python bench/bench_native.py [--repeat 2] [--scenario scenarios/fig7_kimm02_300kmh.toml]

1. Our master (Gauss-Seidel, the scenario's macro step) with the Python and the native FMUs:
   wall time per macro step and real-time factor, the least of ``--repeat`` runs. With the
   native FMUs, how much of it is our master's own Python (the time outside the FMI calls).
2. ecos (ecospy) and libcosim (libcosimpy's SSP loader) on ``maglev export-ssp`` archives of
   either kind: each run in a fresh process; the cost per step is the difference between a run
   of the whole scenario and a run of 10 steps, divided by the steps between (start-up cancels).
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
    """(seconds per macro step, of it outside the FMUs' calls) of our master, the least of ``repeat``."""
    import maglev
    from orchestrator.fmu_unit import FmuUnit

    start = FmuUnit.start
    best, outside = float("inf"), float("nan")
    for _ in range(repeat):
        spent = [0.0]

        def timing_start(self, t0, spent=spent):  # noqa: ANN001, ANN202
            start(self, t0)
            self._get_real, self._set_real, self._step = (_timed(f, spent) for f in (self._get_real, self._set_real, self._step))

        FmuUnit.start = timing_start
        try:
            result = maglev.run(scenario, fmus=kind, progress=False)
        finally:
            FmuUnit.start = start
        n = len(result.time) - 1
        if result.wall_time_s / n < best:
            best, outside = result.wall_time_s / n, (result.wall_time_s - spent[0]) / n
    return best, outside


def foreign(master: str, ssp: Path, stop_s: float, step_s: float) -> float:
    """Seconds per step of ``master`` on ``ssp``: (whole run - 10 steps) / steps between."""
    from orchestrator.foreign import run_in_subprocess

    short = float(run_in_subprocess(master, ssp, 10 * step_s, step_s)["wall_time_s"])
    whole = float(run_in_subprocess(master, ssp, stop_s, step_s)["wall_time_s"])
    return (whole - short) / (round(stop_s / step_s) - 10)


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
                rows.append((f"{master} (generic Jacobi), {kind} FMUs", foreign(master, ssp[kind], stop, h), None))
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
