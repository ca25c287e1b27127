"""Where the runs of a sweep execute: this process, a process pool or a Dask cluster."""

from __future__ import annotations

import multiprocessing
import os
from collections.abc import Callable
from concurrent.futures import Executor, Future, ProcessPoolExecutor, as_completed
from typing import Any

from orchestrator.scenario import ScenarioError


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


class DaskExecutor(Executor):
    """The tasks go to a Dask distributed cluster (``distributed.Client(address)``); the
    futures are concurrent.futures ones, so :func:`execute_runs` works unchanged."""

    def __init__(self, address: str) -> None:
        try:
            from distributed import Client
        except ImportError:
            raise ScenarioError("--scheduler needs Dask: pip install 'maglev-cosim[dask]'") from None
        try:
            self.client = Client(address)
        except (OSError, TimeoutError, ValueError) as exc:
            raise ScenarioError(f"--scheduler {address!r}: cannot reach the Dask scheduler: {exc}") from None
        self._executor = self.client.get_executor(pure=False)  # every run is a task of its own
        self._submitted: list[Future] = []

    def submit(self, fn: Callable[..., Any], /, *args: Any, **kwargs: Any) -> Future:
        future = self._executor.submit(fn, *args, **kwargs)
        self._submitted.append(future)
        return future

    def shutdown(self, wait: bool = True, *, cancel_futures: bool = False) -> None:
        if cancel_futures:
            for future in self._submitted:
                future.cancel()
        self._executor.shutdown(wait=wait)
        self.client.close()


def make_executor(workers: int | None = None, scheduler: str | None = None) -> Executor:
    """A process pool of ``workers`` (default: all cores); 1 worker runs in this process.

    ``scheduler``: the address of a Dask scheduler (e.g. ``tcp://10.0.0.5:8786``); the runs
    go to its workers instead, and ``workers`` is ignored.
    """
    if scheduler is not None:
        return DaskExecutor(scheduler)
    if workers is None:
        workers = default_workers()
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ScenarioError(f"--workers {workers!r}: not allowed; allowed: a whole number >= 1 (1 = in this process)")
    if workers == 1:
        return SerialExecutor()
    return ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn"))


def execute_runs(
    items: list[Any],
    executor: Executor,
    on_done: Callable[[Any, Any], None],
    task: Callable[[Any], Any],
    cost: Callable[[Any], float] = lambda spec: spec.expected_steps,
) -> None:
    """Submit ``task(item)`` for every item (costliest first) to ``executor``; call
    ``on_done(item, outcome)`` in this process as each one finishes.

    On an interruption the tasks not yet started are cancelled; finished ones were handed
    to ``on_done`` already.
    """
    futures: dict[Future, Any] = {}
    try:
        for item in sorted(items, key=lambda i: -cost(i)):
            future = executor.submit(task, item)
            if future.done():  # an in-process executor: hand it over before the next one starts
                on_done(item, future.result())
            else:
                futures[future] = item
        for future in as_completed(futures):
            on_done(futures[future], future.result())
    except BaseException:
        for future in futures:
            future.cancel()
        raise
