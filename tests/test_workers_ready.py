"""Workers fast from their first run: kernels compiled and FMUs built once per machine, however
many processes or threads start together; the code digest covers the sources."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from orchestrator.code_version import SOURCE_FOLDERS, SOURCE_SUFFIXES, code_digest, source_digest

ROOT = Path(__file__).resolve().parents[1]

# one worker process: make the monolithic engine ready, then a real run; prints how many of its
# compiled kernels numba had to compile in this process (0: all loaded from the shared cache)
WORKER = """
import sys
from orchestrator import engines
from orchestrator.scenario import default_scenario
from orchestrator.warm import ready_for

ready_for("monolithic")
engines.run(default_scenario().with_values(run={"run_length_m": 5.0}), "monolithic", progress=False)
import numba.core.registry  # noqa: E402
from numba.core.dispatcher import Dispatcher  # noqa: E402
kernels = [v for m in list(sys.modules.values()) if (getattr(m, "__name__", "") or "").startswith(("orchestrator", "fmus"))
           for v in vars(m).values() if isinstance(v, Dispatcher)]
print("compiled here:", sum(sum(k.stats.cache_misses.values()) for k in kernels), "of", len(kernels))
"""


def test_two_worker_processes_starting_together_compile_the_kernels_once(tmp_path: Path) -> None:
    """Two processes with a fresh cache start at once: one compiles (under the machine lock),
    the other waits and then loads every kernel from the cache, compiling none."""
    from fmus.maglev_fmu_support import JIT_ENABLED

    if not JIT_ENABLED:
        pytest.skip("numba is not in use here: there is nothing to compile")
    env = {**os.environ, "XDG_CACHE_HOME": str(tmp_path / "cache"), "PYTHONPATH": str(ROOT)}
    env.pop("NUMBA_CACHE_DIR", None)
    script = tmp_path / "worker.py"
    script.write_text(WORKER)
    pipes = {"stdout": subprocess.PIPE, "stderr": subprocess.PIPE, "text": True}
    first = subprocess.Popen([sys.executable, script], env=env, cwd=ROOT, **pipes)
    time.sleep(0.5)
    second = subprocess.Popen([sys.executable, script], env=env, cwd=ROOT, **pipes)
    outputs = [p.communicate(timeout=600) for p in (first, second)]
    assert [p.returncode for p in (first, second)] == [0, 0], outputs
    compiling = [err for _, err in outputs if "first run of this code on this machine" in err]
    waited = [(out, err) for out, err in outputs if "compiled by another process of this machine" in err]
    assert len(compiling) == 1 and len(waited) == 1, outputs
    out, _ = waited[0]
    assert out.startswith("compiled here: 0 of ") and not out.startswith("compiled here: 0 of 0"), out
    markers = list((tmp_path / "cache" / "maglev-numba" / "warm").glob("monolithic-*"))
    assert [m.name for m in markers] == [f"monolithic-{code_digest()}"]


def test_fmus_are_built_once_when_threads_ask_together(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Two threads (a Dask worker of two threads) that need the FMUs of a fresh folder: one
    builds them, the other waits for it and finds them built."""
    from fmus import build

    builds: list[list[str]] = []

    def fake_build(cmd, **_):
        builds.append(cmd)
        time.sleep(0.5)  # long enough for the other thread to arrive
        out = Path(cmd[cmd.index("--out") + 1])
        for key in cmd[cmd.index("--only") + 1 :]:
            build.fmu_paths(out, [key])[key].write_bytes(b"an FMU")
        return subprocess.CompletedProcess(cmd, 0, "", "")

    monkeypatch.setattr(build.subprocess, "run", fake_build)
    out = tmp_path / "fmus"
    out.mkdir()
    results: list[dict] = []
    threads = [threading.Thread(target=lambda: results.append(build.ensure_fmus(out))) for _ in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=60)
    assert len(builds) == 1 and len(results) == 2 and results[0] == results[1]
    assert all(path.read_bytes() == b"an FMU" for path in results[0].values())


def test_fmus_are_built_once_when_processes_ask_together(tmp_path: Path) -> None:
    """The same with two processes: the lock is the machine's, not the process's."""
    script = tmp_path / "ask.py"
    script.write_text(
        "import sys, time\n"
        "from pathlib import Path\n"
        "from fmus import build\n"
        "def fake_build(cmd, **_):\n"
        "    print('built', flush=True)\n"
        "    time.sleep(1.0)\n"
        "    out = Path(cmd[cmd.index('--out') + 1])\n"
        "    for key in cmd[cmd.index('--only') + 1:]:\n"
        "        build.fmu_paths(out, [key])[key].write_bytes(b'an FMU')\n"
        "    return build.subprocess.CompletedProcess(cmd, 0, '', '')\n"
        "build.subprocess.run = fake_build\n"
        "build.ensure_fmus(Path(sys.argv[1]))\n"
    )
    out = tmp_path / "fmus"
    out.mkdir()
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    asks = [subprocess.Popen([sys.executable, script, out], env=env, stdout=subprocess.PIPE, text=True) for _ in range(2)]
    printed = [p.communicate(timeout=120)[0] for p in asks]
    assert [p.returncode for p in asks] == [0, 0]
    assert "".join(printed).count("built") == 1, printed


def test_the_code_digest_covers_every_source(tmp_path: Path) -> None:
    """A copy of the sources has our digest; one changed byte of a model, or a file more, another."""
    for folder in SOURCE_FOLDERS:
        for path in (ROOT / folder).rglob("*"):
            if path.suffix in SOURCE_SUFFIXES and path.is_file() and "__pycache__" not in path.parts:
                target = tmp_path / path.relative_to(ROOT)
                target.parent.mkdir(parents=True, exist_ok=True)
                shutil.copyfile(path, target)
    assert source_digest(tmp_path) == code_digest()
    model = tmp_path / "fmus" / "vehicle" / "maglev_vehicle_model.c"
    model.write_bytes(model.read_bytes().replace(b"0.5", b"0.6", 1))
    changed = source_digest(tmp_path)
    assert changed != code_digest()
    (tmp_path / "orchestrator" / "extra.py").write_text("")
    assert source_digest(tmp_path) not in (changed, code_digest())
    with pytest.raises(RuntimeError, match="no source files"):
        source_digest(tmp_path / "nothing")
