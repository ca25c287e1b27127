"""Accuracy of every master and scheme against the monolithic engine, per macro step: the
table of docs/interface.md ("Measured") and docs/own_controller.md.

Run by hand, not in CI (some minutes; the cofmupy rows make cofmupy's environment on
first use, ~40 s)::

    .venv/bin/python bench/bench_masters.py                      # quick_100m at 2, 1, 0.5, 0.25 ms
    .venv/bin/python bench/bench_masters.py --scenario scenarios/fig7_kimm02_300kmh.toml --steps-ms 1

For each macro step h: the scenario with its integration step ``time_step_s = min(h, 1 ms)``
(the monolithic RK4 engine and the FMUs' RK4 sub-steps alike, so that only the coupling
differs), the monolithic run, our master in each scheme (``run_cosim``), and the
``maglev export-ssp`` archive of that scenario run by each other tool's master
(``orchestrator.foreign``, each in a process of its own, with no parameter set passed: the
archive's FMUs carry the scenario as their defaults). Prints one Markdown table: the
largest difference from the monolithic run relative to its peak, per response, in %,
and the wall time of each run (a foreign run includes its process start and numba's
compilation of the model kernels, where the host's Python has numba).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from orchestrator import foreign  # noqa: E402
from orchestrator.compare import largest_differences  # noqa: E402
from orchestrator.master import run_cosim  # noqa: E402
from orchestrator.monolithic import run_monolithic  # noqa: E402
from orchestrator.scenario import load_scenario  # noqa: E402
from orchestrator.ssp import export_ssp  # noqa: E402

OURS = {  # label -> (scheme, corrector passes)
    "ours, gauss-seidel": ("gauss-seidel", 0),
    "ours, gauss-seidel, 2 corrector passes": ("gauss-seidel", 2),
    "ours, jacobi": ("jacobi", 0),
    "ours, jacobi-plain": ("jacobi-plain", 0),
}
FOREIGN = {
    "libcosim (SSP loader)": "libcosim",
    "libcosim (API)": "libcosim-api",
    "fmpy simulate_ssp": "fmpy",
    "ecos (ecospy, SSP)": "ecos",
    "cofmupy, jacobi": "cofmupy",
    "cofmupy, gauss-seidel (g, v, c)": "cofmupy-gauss-seidel:guideway,vehicle,controller",
    "cofmupy, gauss-seidel (v, c, g)": "cofmupy-gauss-seidel:vehicle,controller,guideway",
    "fmu-container, parallel": "fmu-container",
    "fmu-container, sequential (g, v, c)": "fmu-container-sequential",
}
COLUMNS = ("airgap", "carbody_acc", "bogie_acc", "deflection_mid", "current", "voltage")


def row(label: str, step_ms: float, diff: dict, wall_s: float) -> str:
    cells = [f"{100 * diff[k]:.3g}" if diff.get(k) is not None else "-" for k in COLUMNS]
    return f"| {label} | {step_ms:g} | " + " | ".join(cells) + f" | {wall_s:.0f} |"


def contact_time(data: dict, z0_m: float) -> float | None:
    """The first recorded time at which a magnet's total gap is <= 0 (or a value is not finite)."""
    import numpy as np

    gaps = np.stack([data[f"vehicle.airgap[{k}]"] for k in range(1, 17)], axis=-1)
    bad = ~np.isfinite(gaps).all(axis=1) | (z0_m + gaps <= 0).any(axis=1)
    return float(data["time"][np.argmax(bad)]) if bad.any() else None


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenario", default=str(ROOT / "scenarios" / "quick_100m.toml"))
    ap.add_argument("--steps-ms", default="2,1,0.5,0.25", help="macro steps [ms], comma-separated")
    ap.add_argument("--only", default=None, help="comma-separated words: run the rows whose label has one (ours, cofmupy, ...)")
    args = ap.parse_args()
    base = load_scenario(args.scenario)
    words = None if args.only is None else args.only.split(",")

    def wanted(label: str) -> bool:
        return words is None or any(w in label for w in words)

    print(f"scenario {base.name}: {base.duration_s:.3f} s simulated; differences in % of the monolithic run's peak\n")
    header = ("master, scheme", "macro step [ms]", "air gap", "car body acc.", "bogie acc.", "deflection", "current", "voltage")
    print("| " + " | ".join(header) + " | wall [s] |")
    print("|---|---|---|---|---|---|---|---|---|")
    for step_ms in (float(s) for s in args.steps_ms.split(",")):
        h = step_ms / 1000
        sc = base.with_values(run={"time_step_s": min(h, base.time_step_s)}, cosim={"macro_step_s": h})
        mono = run_monolithic(sc, progress=False)
        for label, (scheme, iterations) in OURS.items():
            if not wanted(label):
                continue
            t0 = time.perf_counter()
            result = run_cosim(sc, progress=False, scheme=scheme, macro_step_s=h, iterations=iterations)
            wall = time.perf_counter() - t0
            if result.status != "ok":
                d = result.divergence
                why = f"{d.reason} at t = {d.time_s:.3f} s" if d else ""
                print(f"| {label} | {step_ms:g} | {result.status} {why} |")
                continue
            print(row(label, step_ms, largest_differences(result, mono), wall))
            sys.stdout.flush()
        with tempfile.TemporaryDirectory(prefix="maglev-bench-") as tmp:
            ssp = export_ssp(sc, Path(tmp) / "maglev.ssp", step_s=h)
            for label, master in FOREIGN.items():
                if not wanted(label):
                    continue
                why = foreign.available(master)
                if why:
                    print(f"| {label} | {step_ms:g} | not run: {why} |")
                    continue
                try:
                    data = foreign.run_in_subprocess(master, ssp, sc.duration_s, h)
                except RuntimeError as exc:  # a diverged or failed run: say so, go on
                    print(f"| {label} | {step_ms:g} | failed: {str(exc).splitlines()[-1][:120]} |")
                    continue
                contact = contact_time(data, sc.vehicle_params().nominal_gap_m)
                if contact is not None:  # a master that does not stop on the vehicle's discard
                    print(f"| {label} | {step_ms:g} | contact at t = {contact:.3f} s, the run went on |")
                    continue
                diff = largest_differences(foreign.as_run_result(data, sc, master), mono)
                print(row(label, step_ms, diff, float(data["wall_time_s"])))
                sys.stdout.flush()
    return 0


if __name__ == "__main__":
    sys.exit(main())
