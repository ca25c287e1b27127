"""Where the runs of a sweep execute: this process, a process pool or a Dask cluster.

The process pool (:class:`WorkerPool`) takes care of what a plain ``ProcessPoolExecutor``
leaves to chance: its workers end when this process ends, however it ends (``kill -9``
included: ``PR_SET_PDEATHSIG`` on Linux, and a thread in each worker that watches its
parent); on an interruption (Ctrl-C, SIGTERM) they are stopped at once instead of finishing
their runs; and a worker that ends abruptly (killed, out of memory, a crash) is reported with
the runs it and the others had in hand (:class:`WorkerLost`). The Dask cluster's executor
is in :mod:`orchestrator.sweep.dask_cluster`.
"""

from __future__ import annotations

import ast
import ctypes
import itertools
import linecache
import multiprocessing
import os
import signal
import sys
import threading
import time
from collections.abc import Callable
from concurrent.futures import FIRST_COMPLETED, CancelledError, Executor, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path
from typing import Any

from orchestrator.scenario import ScenarioError
from orchestrator.sweep.dask_cluster import NO_WORKERS_WAIT_S, DaskExecutor, NoWorkersLeft

PARENT_CHECK_INTERVAL_S = 1.0  # how often a worker's watch thread looks for its parent
PR_SET_PDEATHSIG = 1  # prctl(2) option: the signal a process gets when its parent ends (Linux)
WORKER_END_WAIT_S = 5.0  # how long a broken pool's workers are given to end before their exit codes are read


class SerialExecutor(Executor):
    """Runs each task at once in this process (``--workers 1``, debugging, tests)."""

    def submit(self, fn: Callable[..., Any], /, *args: Any, **kwargs: Any) -> Future:
        future: Future = Future()
        try:
            future.set_result(fn(*args, **kwargs))
        except BaseException as exc:  # noqa: BLE001 - handed to the caller through the future
            future.set_exception(exc)
        return future


def default_workers() -> int:
    """All the cores this process may use."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


class WorkerLost(RuntimeError):
    """A worker process of the pool ended abruptly: the pool stops, and every run in hand is
    lost (``lost``: their labels; the first is the one in the worker that ended, when it is
    known). The runs finished before are kept."""

    def __init__(self, message: str, lost: list[str]) -> None:
        super().__init__(message)
        self.lost = lost


# --- in each worker of a WorkerPool ----------------------------------------------------------
_started_tasks: Any = None  # the pool's queue of (worker pid, task number), set by _worker_setup


def _end_with_parent(parent_pid: int) -> None:
    """End this worker when its parent process ends, however that ends: the kernel sends
    SIGKILL (Linux, ``PR_SET_PDEATHSIG``) and, everywhere, a thread looks every
    :data:`PARENT_CHECK_INTERVAL_S` whether the parent is still there (a worker whose parent
    is gone is given to another process, ``getppid()`` changes). The kernel's signal comes
    when the parent *thread* that started the worker ends: the pool starts its workers in the
    thread that submits the tasks, which waits for them (:func:`execute_runs`)."""
    if sys.platform.startswith("linux"):
        try:
            ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0)
        except (OSError, AttributeError):
            pass
    if os.getppid() != parent_pid:  # the parent ended before this worker got here
        os._exit(1)

    def watch() -> None:
        while os.getppid() == parent_pid:
            time.sleep(PARENT_CHECK_INTERVAL_S)
        os._exit(1)

    threading.Thread(target=watch, name="maglev-parent-watch", daemon=True).start()


def _worker_setup(parent_pid: int, started_tasks: Any) -> None:
    global _started_tasks
    _started_tasks = started_tasks
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # a Ctrl-C reaches the whole process group: the parent decides
    _end_with_parent(parent_pid)
    from tqdm import tqdm

    # tqdm's default lock is a named semaphore, which a worker ended by a signal leaves for the
    # resource tracker to remove with a warning; a worker's progress bars are off anyway
    tqdm.set_lock(threading.RLock())


def _announced(number: int, fn: Callable[..., Any], *args: Any, **kwargs: Any) -> Any:
    """Run ``fn`` in a worker, having told the pool which worker runs task ``number``."""
    _started_tasks.put((os.getpid(), number))
    return fn(*args, **kwargs)


# --- in this process -------------------------------------------------------------------------
class WorkerPool(ProcessPoolExecutor):
    """A pool of ``workers`` processes (started with ``spawn``) that end with this process,
    can be stopped at once (:meth:`stop_workers`) and say which tasks a lost worker took
    with it (:meth:`lost_tasks`)."""

    def __init__(self, workers: int) -> None:
        context = multiprocessing.get_context("spawn")
        self._started_tasks = context.SimpleQueue()
        super().__init__(
            max_workers=workers, mp_context=context, initializer=_worker_setup, initargs=(os.getpid(), self._started_tasks)
        )
        self._numbers = itertools.count()
        self._futures: dict[int, Future] = {}  # task number -> its future, until it is done
        self._running: dict[int, int] = {}  # worker pid -> the number of the task it took last

    def submit(self, fn: Callable[..., Any], /, *args: Any, **kwargs: Any) -> Future:
        number = next(self._numbers)
        future = super().submit(_announced, number, fn, *args, **kwargs)
        self._futures[number] = future
        future.add_done_callback(lambda done: self._forget(number, done))
        return future

    def _forget(self, number: int, future: Future) -> None:
        """Keep only the futures a broken pool may ask about (not their results: memory)."""
        if future.cancelled() or not isinstance(future.exception(), BrokenProcessPool):
            self._futures.pop(number, None)

    def stop_workers(self) -> None:
        """End every worker now (an interruption: what they compute would not be kept)."""
        for process in list((self._processes or {}).values()):
            if process.is_alive():
                process.terminate()

    def lost_tasks(self) -> list[tuple[Future, str | None]]:
        """After the pool broke: the futures of the tasks that were in a worker, each with how
        its worker ended (e.g. ``"pid 123, killed by SIGKILL"``) when that worker ended first;
        the first of the list is that one, when known."""
        while not self._started_tasks.empty():
            pid, number = self._started_tasks.get()
            self._running[pid] = number
        processes = dict(self._processes or {})
        deadline = time.monotonic() + WORKER_END_WAIT_S
        for process in processes.values():  # the pool ends the others now: their exit codes tell which one ended first
            process.join(max(0.0, deadline - time.monotonic()))
        lost = []
        for pid, number in self._running.items():
            future = self._futures.get(number)
            if future is None or not (future.done() and isinstance(future.exception(), BrokenProcessPool)):
                continue  # finished before the break
            process = processes.get(pid)
            code = None if process is None else process.exitcode
            culprit = code is not None and code != -signal.SIGTERM  # the others are ended with SIGTERM by the pool
            lost.append((future, _ending(pid, code) if culprit else None))
        return sorted(lost, key=lambda item: item[1] is None)


def _ending(pid: int, exit_code: int) -> str:
    if exit_code < 0:
        name = signal.Signals(-exit_code).name if -exit_code in signal.valid_signals() else str(-exit_code)
        why = ": by hand, or by the system when memory ran out" if -exit_code == signal.SIGKILL else ""
        return f"pid {pid}, killed by {name}{why}"
    return f"pid {pid}, exit code {exit_code}"


# --- a script that starts workers must guard its top level ------------------------------------
def _is_main_guard(node: ast.AST) -> bool:
    """``if __name__ == "__main__":`` (either way round)."""
    if not (isinstance(node, ast.If) and isinstance(node.test, ast.Compare) and len(node.test.comparators) == 1):
        return False
    sides = [node.test.left, node.test.comparators[0]]
    names = [n for n in sides if isinstance(n, ast.Name) and n.id == "__name__"]
    texts = [n for n in sides if isinstance(n, ast.Constant) and n.value == "__main__"]
    return isinstance(node.test.ops[0], ast.Eq) and len(names) == 1 and len(texts) == 1


def _unguarded_call_line(main: Any) -> int | None:
    """The line of the main script that is running now, if it lies outside every
    ``if __name__ == "__main__":`` block of the script (None: guarded, or not known)."""
    frame = sys._getframe()
    while frame is not None and not (frame.f_globals is vars(main) and frame.f_code.co_name == "<module>"):
        frame = frame.f_back
    if frame is None:
        return None
    try:
        tree = ast.parse(Path(main.__file__).read_text(), main.__file__)
    except (OSError, SyntaxError, UnicodeDecodeError, ValueError):
        return None
    line = frame.f_lineno
    for node in ast.walk(tree):
        if _is_main_guard(node) and any(s.lineno <= line <= (s.end_lineno or s.lineno) for s in node.body):
            return None
    return line


def require_main_guard() -> None:
    """Refuse at once, saying what to write, to start worker processes from the top level of
    a script outside ``if __name__ == "__main__":``. Each worker (started with ``spawn``)
    imports the main script again: unguarded, its every line would run again in each worker,
    the sweep too, and the workers would die in Python's bootstrapping error. A notebook, the
    interactive prompt, ``python -c`` and ``python -m package`` are not imported again."""
    main = sys.modules.get("__main__")
    path = getattr(main, "__file__", None)
    module = getattr(getattr(main, "__spec__", None), "name", None) or ""
    if path is None or module == "__main__" or module.endswith(".__main__"):
        return
    line = _unguarded_call_line(main)
    if line is None:
        return
    code = linecache.getline(path, line).strip()
    raise ScenarioError(
        f"{path}, line {line} ({code}): starts worker processes from the script's top level; each worker imports "
        'the script again and would run every line outside `if __name__ == "__main__":` once more (the sweep too). '
        "Put the work under that guard:\n\n"
        '    if __name__ == "__main__":\n'
        f"        {code}\n\n"
        "or run in this process only (workers=1, --workers 1)"
    )


def make_executor(
    workers: int | None = None, scheduler: str | None = None, wait_for_workers: float | None = None
) -> Executor:
    """A process pool of ``workers`` (default: all cores, :class:`WorkerPool`); 1 worker runs
    in this process.

    ``scheduler``: the address of a Dask scheduler (e.g. ``tcp://10.0.0.5:8786``); the runs
    go to its workers instead. ``wait_for_workers`` [s]: how long such a scheduler without
    workers is given to get one (default 10 s; ``math.inf``: until one joins). ``workers``
    with a scheduler, and ``wait_for_workers`` without one, are refused (they would do nothing).
    """
    if scheduler is not None:
        if workers is not None:
            raise ScenarioError(
                f"--workers {workers!r} with --scheduler: the cluster's workers compute, not local processes; "
                "allowed: one of the two"
            )
        return DaskExecutor(scheduler, NO_WORKERS_WAIT_S if wait_for_workers is None else wait_for_workers)
    if wait_for_workers is not None:
        raise ScenarioError(
            f"--wait-for-workers {wait_for_workers!r}: only with --scheduler (how long a Dask scheduler without workers "
            "is given to get one); allowed: --scheduler ADDRESS with it, or neither"
        )
    if workers is None:
        workers = default_workers()
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ScenarioError(f"--workers {workers!r}: not allowed; allowed: a whole number >= 1 (1 = in this process)")
    if workers == 1:
        return SerialExecutor()
    require_main_guard()
    return WorkerPool(workers)


def _lost_text(lost: list[tuple[str, str | None]]) -> str:
    """What a broken pool took with it, in words (``lost``: (label, how its worker ended, when
    that worker ended first) of every item in hand, that one first)."""
    if not lost:
        return "a worker process ended abruptly; the pool stopped"
    labels = [label for label, _ in lost]
    if lost[0][1] is None:
        return f"a worker process ended abruptly; the pool stopped, and the runs in hand were lost: {', '.join(labels)}"
    text = f"a worker process ended abruptly ({lost[0][1]}) while running {labels[0]}"
    if len(labels) > 1:
        others = ", ".join(labels[1:])
        text += (
            f"; the pool stopped with it, and {others} (in the other workers) {'was' if len(labels) == 2 else 'were'} lost too"
        )
    return text


def item_label(item: Any) -> str:
    """How a run (``run_id``) or a stability case (``case_id``) is named in messages and maps."""
    return str(getattr(item, "run_id", None) or getattr(item, "case_id", None) or item)


def execute_runs(
    items: list[Any],
    executor: Executor,
    on_done: Callable[[Any, Any], None],
    task: Callable[[Any], Any],
    cost: Callable[[Any], float] = lambda spec: spec.expected_steps,
) -> None:
    """Submit ``task(item)`` for every item (costliest first) to ``executor``; call
    ``on_done(item, outcome)`` in this process as each one finishes.

    On an interruption the tasks not yet started are cancelled and the workers of a
    :class:`WorkerPool` stopped; finished ones were handed to ``on_done`` already. A worker
    that ends abruptly stops the pool: :class:`WorkerLost` names the items that were lost. On
    a Dask cluster, the same when the scheduler is lost, when every worker is gone for longer
    than the executor's wait (its ``health_check``, asked while nothing finishes), or when a
    run ends each worker that takes it.
    """
    futures: dict[Future, Any] = {}
    health_check = getattr(executor, "health_check", None)  # a cluster: are there workers still?
    try:
        for item in sorted(items, key=lambda i: -cost(i)):
            future = executor.submit(task, item)
            if future.done():  # an in-process executor: hand it over before the next one starts
                on_done(item, future.result())
            else:
                futures[future] = item
        waiting = set(futures)
        while waiting:
            done, waiting = wait(waiting, timeout=1.0, return_when=FIRST_COMPLETED)
            for future in done:
                on_done(futures[future], _result_of(future, futures[future]))
            if health_check is not None and not done:
                health_check()
    except BrokenProcessPool:
        lost = (
            [(item_label(futures[f]), ending) for f, ending in executor.lost_tasks() if f in futures]
            if isinstance(executor, WorkerPool)
            else []
        )
        raise WorkerLost(_lost_text(lost), [label for label, _ in lost]) from None
    except (CancelledError, NoWorkersLeft) as exc:
        if not isinstance(executor, DaskExecutor):
            raise
        lost = [item_label(item) for future, item in futures.items() if not (future.done() and not future.cancelled())]
        _cancel(futures, executor)
        text = str(exc) if isinstance(exc, NoWorkersLeft) else executor.lost_text(exc)
        raise WorkerLost(f"{text}; {len(lost)} runs were not done", lost) from None
    except BaseException:
        _cancel(futures, executor)
        raise


def _cancel(futures: dict[Future, Any], executor: Executor) -> None:
    for future in futures:
        future.cancel()
    if isinstance(executor, WorkerPool):
        executor.stop_workers()


def _result_of(future: Future, item: Any) -> Any:
    """The future's result; a Dask ``KilledWorker`` (the run ended every worker that took it:
    killed, out of memory, a crash) as a :class:`WorkerLost` naming the run."""
    try:
        return future.result()
    except Exception as exc:
        if type(exc).__name__ != "KilledWorker":
            raise
        raise WorkerLost(
            f"run {item_label(item)} ended each Dask worker that took it (killed, out of memory, or a crash; {exc})",
            [item_label(item)],
        ) from None
