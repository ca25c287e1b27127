"""Fast from the first run: the FMUs built and the model kernels compiled once per machine.

The first run of a kind (an engine, and for the co-simulation the kind of FMUs) after an
install or a change of the code compiles the numba kernels it uses (~20 s) and builds the
FMUs it loads. Several processes that start together (the workers of a sweep, a Dask worker's
processes and threads) would each do that work. Before the first run of a kind in a process,
:func:`ready_for` makes sure it is done once on this machine: the first process runs a short
run of the default scenario (which compiles every kernel a run of that kind calls, into the
cache all processes of this user share) while holding a lock; the others wait for it, then
load the compiled kernels. A marker file per kind and code digest says it is done.
"""

from __future__ import annotations

import re
import sys
import time
from collections.abc import Callable
from pathlib import Path

WARM_RUN_M = 2.0  # the short run that compiles the kernels: 2 m of the default scenario (~25 macro steps at 300 km/h)
WARM_FOLDER = "warm"  # under fmus.maglev_fmu_support.cache_root(): the markers and their lock
WARM_LOCK = ".warm.lock"

WORK = {  # what the first run of a kind does
    "monolithic": "compiling the model kernels",
    "cosim-native": "building the FMUs",
    "cosim-python": "building the FMUs and compiling their kernels",
}

_ready: set[str] = set()  # the kinds this process has made sure of


def say_on_stderr(text: str) -> None:
    """``maglev: text`` on stderr, at once (what the user is told while a command works)."""
    print(f"maglev: {text}", file=sys.stderr, flush=True)


def run_kind(engine: str, fmus: str) -> str:
    """``monolithic``, ``monolithic-adaptive``, ``cosim-native`` or ``cosim-python``: what a run
    compiles and builds (``fmus``: the FMU kind the co-simulation runs, native or python)."""
    return f"cosim-{fmus}" if engine == "cosim" else engine


def marker(kind: str) -> Path:
    """``<numba cache>/warm/<kind>-<code digest>``: there once ``kind`` is ready on this machine."""
    from fmus.maglev_fmu_support import cache_root
    from orchestrator.code_version import code_digest

    return cache_root() / WARM_FOLDER / f"{kind}-{code_digest()}"


def warm_run(kind: str) -> None:
    """A short run of the default scenario of ``kind`` (builds the FMUs, compiles the kernels)."""
    from orchestrator import engines
    from orchestrator.scenario import default_scenario

    engine, _, fmus = kind.partition("-") if kind.startswith("cosim") else (kind, "", "")
    values: dict = {"run": {"run_length_m": WARM_RUN_M}}
    if fmus:
        values["cosim"] = {"fmus": fmus}
    engines.available()[engine](default_scenario().with_values(**values), progress=False)


def ready_for(engine: str, fmus: str = "native", say: Callable[[str], None] = say_on_stderr) -> bool:
    """Make sure runs of ``engine`` (with FMUs of kind ``fmus``) find their kernels compiled and
    their FMUs built on this machine: done at once when it is (a file test), else done here or
    waited for while another process does it. True if this call did the work. A short run
    that fails is not retried in this process: the real run then says what is wrong."""
    from fmus.maglev_fmu_support import JIT_ENABLED

    kind = run_kind(engine, fmus)
    if kind in _ready:
        return False
    if kind.startswith("monolithic") and not JIT_ENABLED:  # plain numpy (MAGLEV_JIT=0, no numba): nothing to compile
        _ready.add(kind)
        return False
    try:
        done = marker(kind)
    except OSError:  # no cache (a read-only home): each run compiles what it needs
        _ready.add(kind)
        return False
    if done.is_file():
        _ready.add(kind)
        return False
    from fmus.build import machine_lock

    started = time.perf_counter()
    with machine_lock(done.parent / WARM_LOCK):
        if done.is_file():  # another process did it while this one waited
            say(f"{kind}: compiled by another process of this machine (waited {time.perf_counter() - started:.1f} s)")
            _ready.add(kind)
            return False
        say(f"{kind}: first run of this code on this machine: {WORK.get(kind, WORK['monolithic'])}, once ...")
        try:
            warm_run(kind)
        except Exception as exc:  # noqa: BLE001 - the real run says what is wrong, in its words
            say(f"{kind}: the short run that compiles the kernels failed ({type(exc).__name__}: {exc})")
            _ready.add(kind)
            return False
        took = time.perf_counter() - started
        try:
            done.parent.mkdir(parents=True, exist_ok=True)
            done.write_text(f"{took:.1f} s\n")
            for old in done.parent.iterdir():  # markers of other code
                if old != done and re.fullmatch(re.escape(kind) + r"-[0-9a-f]{16}", old.name):
                    old.unlink(missing_ok=True)
        except OSError:
            pass
        say(f"{kind}: ready in {took:.1f} s")
    _ready.add(kind)
    return True
