"""Wall time of the Fig. 7 case: monolithic RK4 engine vs co-simulation (issue 7).

Run by hand, not in CI (timings depend on the machine and its load)::

    /tmp/venv/bin/python bench/bench_fig7.py [--repeat 2] [--breakdown-s 1.0]

Prints, from one run on one machine: the wall time of the monolithic RK4 engine and of
the co-simulation (``run_cosim``, default Gauss-Seidel at 1 ms) for the 9 s Fig. 7 case,
their ratio, the real-time factor of each (simulated time / wall time), and a breakdown of
one co-simulation macro step: FMI calls and data exchange vs the model work inside each
unit's ``do_step``. Only ratios measured in the same run are meaningful.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections import defaultdict
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from orchestrator import fmu_unit, master  # noqa: E402
from orchestrator.master import run_cosim  # noqa: E402
from orchestrator.monolithic import run_monolithic  # noqa: E402
from orchestrator.scenario import load_scenario  # noqa: E402

SCENARIO = ROOT / "scenarios" / "fig7_kimm02_300kmh.toml"


def best_of(repeat: int, fn):
    """Smallest wall time of ``repeat`` runs of ``fn`` (the least disturbed by other load)."""
    best, result = float("inf"), None
    for _ in range(repeat):
        t0 = time.perf_counter()
        result = fn()
        best = min(best, time.perf_counter() - t0)
    return best, result


class Timers:
    """Accumulated wall time per label, filled by wrappers around methods."""

    def __init__(self) -> None:
        self.total: dict[str, float] = defaultdict(float)
        self.calls: dict[str, int] = defaultdict(int)
        self._undo: list[tuple[object, str, object]] = []

    def wrap(self, owner: object, name: str, label) -> None:
        original = getattr(owner, name)

        def timed(obj, *args, **kwargs):
            t0 = time.perf_counter()
            try:
                return original(obj, *args, **kwargs)
            finally:
                key = label(obj)
                self.total[key] += time.perf_counter() - t0
                self.calls[key] += 1

        self._undo.append((owner, name, original))
        setattr(owner, name, timed)

    def restore(self) -> None:
        for owner, name, original in reversed(self._undo):
            setattr(owner, name, original)
        self._undo.clear()


def model_step_classes() -> dict[str, type]:
    """The Python classes of our three FMUs as pythonfmu loads them (same interpreter)."""
    found = {}
    for unit, module, cls in (
        ("guideway", "maglev_guideway_fmu", "MaglevGuideway"),
        ("vehicle", "maglev_vehicle_fmu", "MaglevVehicle"),
        ("controller", "maglev_controller_fmu", "MaglevController"),
    ):
        mod = sys.modules.get(module)
        if mod is not None and hasattr(mod, cls):
            found[unit] = getattr(mod, cls)
    return found


def breakdown(scenario, duration_s: float) -> None:
    """Time the FmuUnit calls and the units' Python do_step during a short co-simulation."""
    short = scenario.with_values(run={"run_length_m": duration_s * scenario.speed_m_s})
    run_cosim(short, progress=False)  # FMUs built, libraries loaded, modules imported
    timers = Timers()
    for name in ("get", "set", "do_step", "get_state", "set_state"):
        timers.wrap(fmu_unit.FmuUnit, name, lambda u, name=name: f"FmuUnit.{name} {u.name}")
    for unit, cls in model_step_classes().items():
        timers.wrap(cls, "do_step", lambda s, unit=unit: f"model do_step {unit}")
    for name in ("exchange", "sample"):
        timers.wrap(master.CoSimulation, name, lambda c, name=name: f"CoSimulation.{name}")
    try:
        t0 = time.perf_counter()
        result = run_cosim(short, progress=False)
        wall = time.perf_counter() - t0
    finally:
        timers.restore()
    n = len(result.time) - 1
    per = {k: v / n * 1e6 for k, v in timers.total.items()}
    step_ms = short.values["cosim"]["macro_step_s"] * 1e3
    print(f"\nbreakdown of one co-simulation macro step ({n} steps of {step_ms:g} ms, timers on):")
    print(f"  {'total per macro step':44s} {wall / n * 1e6:8.1f} us")
    for key in sorted(per, key=lambda k: -per[k]):
        print(f"  {key:44s} {per[key]:8.1f} us   ({timers.calls[key] / n:.1f} calls/step)")
    model = sum(v for k, v in per.items() if k.startswith("model do_step"))
    fmi_step = sum(v for k, v in per.items() if k.startswith("FmuUnit.do_step")) - model
    exchange = sum(v for k, v in per.items() if k.startswith(("FmuUnit.get ", "FmuUnit.set ")))
    rest = wall / n * 1e6 - model - fmi_step - exchange
    print("  summary:")
    print(f"    model work in the units' do_step     {model:8.1f} us")
    print(f"    FMI doStep call overhead             {fmi_step:8.1f} us")
    print(f"    data exchange (getReal/setReal)      {exchange:8.1f} us")
    print(f"    master's own Python (plan, record)   {rest:8.1f} us")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=1, help="runs of each engine; the best is reported")
    ap.add_argument("--breakdown-s", type=float, default=1.0, help="simulated seconds of the timed co-simulation")
    args = ap.parse_args()
    scenario = load_scenario(SCENARIO)
    sim = scenario.duration_s
    print(
        f"Fig. 7 case: {scenario.run_length_m:g} m at {scenario.speed_m_s * 3.6:g} km/h, {sim:g} s simulated, "
        f"{scenario.n_steps} steps of {scenario.time_step_s * 1e3:g} ms"
    )
    short = scenario.with_values(run={"run_length_m": 5.0})
    run_cosim(short, progress=False)  # build the FMUs; load (or compile) their kernels
    run_monolithic(short, progress=False)  # load (or compile) the engine's kernels
    t_mono, r_mono = best_of(args.repeat, lambda: run_monolithic(scenario, progress=False))
    t_cos, r_cos = best_of(args.repeat, lambda: run_cosim(scenario, progress=False))
    for name, t, r in (("monolithic RK4", t_mono, r_mono), (f"co-simulation {r_cos.engine}", t_cos, r_cos)):
        status = "ok" if r.divergence is None else f"DIVERGED at {r.divergence.time_s:.3f} s"
        per_step = t / (len(r.time) - 1) * 1e6
        print(f"  {name:34s} {t:7.2f} s wall  {per_step:7.1f} us/step  real-time factor {sim / t:6.2f}x  ({status})")
    print(f"  ratio co-simulation / monolithic    {t_cos / t_mono:7.2f}")
    breakdown(scenario, args.breakdown_s)


if __name__ == "__main__":
    main()
