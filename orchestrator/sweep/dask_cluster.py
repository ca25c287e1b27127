"""The runs of a sweep on a Dask distributed cluster (``--scheduler ADDRESS``).

This process (the client) sends each run to the scheduler, which gives it to a worker; the
workers only compute, the client writes every file. What is made sure of here:

- the address is a Dask scheduler (:func:`probe_scheduler`), said within seconds otherwise;
- the scheduler has workers, or gets one within the wait the user chose
  (``wait_for_workers``: 10 s by default, ``math.inf`` to keep waiting);
- every worker runs this very code (:func:`refuse_other_code`), checked when the sweep
  starts and again by each run before it computes;
- a worker of several threads is named (the runs hold Python's GIL most of their time:
  ``maglev worker`` starts one single-thread process per core instead);
- while the sweep waits, the scheduler still has workers (:meth:`DaskExecutor.health_check`):
  a cluster whose every worker is gone stops the sweep with what was done, instead of a
  progress bar that never moves.
"""

from __future__ import annotations

import math
import os
import socket
import sys
import time
from collections.abc import Callable
from concurrent.futures import Executor, Future
from pathlib import Path
from typing import Any

from orchestrator.code_version import code_identity, describe
from orchestrator.scenario import ScenarioError
from orchestrator.warm import say_on_stderr

SCHEDULER_CONNECT_S = 10.0  # how long a Dask scheduler is given to answer
SCHEDULER_FIRST_BYTES_S = 5.0  # a Dask scheduler greets a new connection at once; other servers wait for a request
NO_WORKERS_WAIT_S = 10.0  # the short wait for a worker, after which the user is told (and, by default, the sweep stops)
HEALTH_CHECK_S = 2.0  # how often a waiting sweep asks the scheduler for its workers


class SchedulerUnreachable(ScenarioError):
    """Nothing answers at the scheduler's address (not started yet, a wrong host or port)."""


def probe_scheduler(address: str) -> None:
    """A ScenarioError at once, instead of a wait without end, when ``address`` (tcp) answers
    but not as a Dask scheduler: a Dask scheduler sends its handshake (a length-prefixed frame)
    as soon as it accepts a connection; a web server (the dashboard port, a typo away) sends
    nothing until it gets a request. Other protocols (tls, ucx) are left to Dask."""
    from distributed.comm import parse_address, parse_host_port

    try:
        scheme, location = parse_address(address)
        host, port = parse_host_port(location)
    except (ValueError, TypeError):
        return  # Dask says what is wrong with it
    if scheme != "tcp" or port is None:
        return
    try:
        with socket.create_connection((host, int(port)), timeout=SCHEDULER_CONNECT_S) as connection:
            connection.settimeout(SCHEDULER_FIRST_BYTES_S)
            first = connection.recv(16)
    except TimeoutError:
        first = b""
    except OSError as exc:
        raise SchedulerUnreachable(f"--scheduler {address!r}: cannot reach the Dask scheduler: {exc}") from None
    frame_length = int.from_bytes(first[:8], "little") if len(first) >= 8 else 0
    if not 0 < frame_length < 2**30:
        heard = f"it sent {first[:16]!r}" if first else f"it sent nothing in {SCHEDULER_FIRST_BYTES_S:g} s"
        raise ScenarioError(
            f"--scheduler {address!r}: answers, but not as a Dask scheduler ({heard}; a web server, such as the Dask "
            "dashboard, waits for a request); allowed: the scheduler's address, as `dask scheduler` prints it "
            "(tcp://HOST:8786 by default)"
        )


def wait_text(seconds: float, more: str = "") -> str:
    """``until one joins`` (an endless wait) or ``up to 12 s`` (with ``more``: ``up to 12 s more``)."""
    return "until one joins" if math.isinf(seconds) else f"up to {seconds:.3g} s" + (f" {more}" if more else "")


class NoWorkersLeft(RuntimeError):
    """Every worker of the scheduler is gone, and none came back within the wait."""


class DaskExecutor(Executor):
    """The tasks go to a Dask distributed cluster (``distributed.Client(address)``); the
    futures are concurrent.futures ones, so :func:`~orchestrator.sweep.executors.execute_runs`
    works unchanged.

    ``wait_for_workers`` [s]: how long a scheduler without workers (when the sweep starts, or
    after every worker was lost) is given to get one; after the first
    :data:`NO_WORKERS_WAIT_S` the user is told. ``math.inf``: wait until one joins."""

    def __init__(
        self, address: str, wait_for_workers: float = NO_WORKERS_WAIT_S, say: Callable[[str], None] = say_on_stderr
    ) -> None:
        try:
            from distributed import Client
        except ImportError:
            raise ScenarioError("--scheduler needs Dask: pip install 'maglev-cosim[dask]'") from None
        if not (isinstance(wait_for_workers, (int, float)) and wait_for_workers >= 0) or isinstance(wait_for_workers, bool):
            raise ScenarioError(f"--wait-for-workers {wait_for_workers!r}: not allowed; allowed: seconds >= 0, or 'forever'")
        probe_scheduler(address)
        try:
            self.client = Client(address, timeout=SCHEDULER_CONNECT_S)
        except (OSError, TimeoutError, ValueError) as exc:
            raise ScenarioError(f"--scheduler {address!r}: cannot reach the Dask scheduler: {exc}") from None
        self.address = address
        self.wait_for_workers = float(wait_for_workers)
        self.say = say
        self.code = code_identity()
        try:
            self._await_first_worker()
            workers = self.client.scheduler_info()["workers"]
            for worker, theirs in self.client.run(code_identity).items():  # the workers there now; later ones: on_same_code
                refuse_other_code(self.code, {**theirs, "worker": worker})
            self._name_threaded_workers(workers)
        except BaseException:
            self.client.close()
            raise
        self._executor = self.client.get_executor(pure=False)  # every run is a task of its own
        self._submitted: list[Future] = []
        self._last_seen_workers = time.monotonic()
        self._last_check = 0.0
        self._said_none_left = False

    def _await_first_worker(self) -> None:
        short = min(NO_WORKERS_WAIT_S, self.wait_for_workers)
        try:
            self.client.wait_for_workers(1, timeout=short)
            return
        except TimeoutError:
            pass
        start = f"start workers first, on each machine: maglev worker {self.address}"
        if self.wait_for_workers <= short:
            raise ScenarioError(
                f"--scheduler {self.address!r}: the Dask scheduler has no workers (waited {short:g} s); nothing was run; "
                f"allowed: {start}; or --wait-for-workers SECONDS (or forever) to wait for them"
            ) from None
        rest = self.wait_for_workers - short
        self.say(
            f"the Dask scheduler {self.address} has no workers yet; waiting {wait_text(rest, 'more')} (--wait-for-workers; "
            f"Ctrl-C stops); {start}"
        )
        try:
            self.client.wait_for_workers(1, timeout=None if math.isinf(rest) else rest)
        except TimeoutError:
            raise ScenarioError(
                f"--scheduler {self.address!r}: the Dask scheduler got no worker in {self.wait_for_workers:g} s; nothing "
                f"was run; allowed: {start}"
            ) from None

    def _name_threaded_workers(self, workers: dict[str, Any]) -> None:
        """Say which workers run several threads in one process (they compute about one run at a time)."""
        threaded = {w: info.get("nthreads", 1) for w, info in workers.items() if info.get("nthreads", 1) > 1}
        if threaded:
            names = ", ".join(f"{w} ({n} threads)" for w, n in threaded.items())
            self.say(
                f"workers with several threads in one process: {names}; a run holds Python's GIL most of its time, so "
                "the threads of one process compute about one run at a time (docs/studies.md); start workers with "
                f"`maglev worker {self.address}` (one single-thread process per core)"
            )

    def submit(self, fn: Callable[..., Any], /, *args: Any, **kwargs: Any) -> Future:
        future = self._executor.submit(on_same_code, self.code, fn, *args, **kwargs)
        self._submitted.append(future)
        return future

    def health_check(self) -> None:
        """While the sweep waits for its runs (called about every :data:`HEALTH_CHECK_S`): a
        :class:`NoWorkersLeft` when the scheduler has had no worker for longer than the wait
        (the user is told once the short wait is over)."""
        now = time.monotonic()
        if now - self._last_check < HEALTH_CHECK_S:
            return
        self._last_check = now
        try:
            workers = self.client.scheduler_info()["workers"]
        except Exception:  # noqa: BLE001 - a scheduler that is gone: its futures are cancelled, said there
            return
        if workers:
            self._last_seen_workers, self._said_none_left = now, False
            return
        gone = now - self._last_seen_workers
        if gone > self.wait_for_workers:
            raise NoWorkersLeft(
                f"every worker of the Dask scheduler {self.address} was lost (killed, out of memory, their machine "
                f"stopped) and none joined for {gone:.0f} s"
            )
        if gone > min(NO_WORKERS_WAIT_S, self.wait_for_workers) and not self._said_none_left:
            self._said_none_left = True
            self.say(
                f"the Dask scheduler {self.address} has no workers left; waiting "
                f"{wait_text(self.wait_for_workers - gone, 'more')} for one (--wait-for-workers); start one with: "
                f"maglev worker {self.address}"
            )

    def lost_text(self, exc: BaseException) -> str:
        """What a cancelled future means here: Dask cancels every task of a client whose
        scheduler is gone (its error says nothing)."""
        detail = f": {exc}" if str(exc) else ""
        return (
            f"the connection to the Dask scheduler {self.address} was lost (the scheduler ended, or the network failed){detail}"
        )

    def shutdown(self, wait: bool = True, *, cancel_futures: bool = False) -> None:
        if cancel_futures:
            for future in self._submitted:
                future.cancel()
        self._executor.shutdown(wait=wait)
        self.client.close()


class OtherCode(ScenarioError):
    """A worker of the cluster runs other code than this process (another version, or changed
    sources): its results would not be this code's, so it computes nothing."""


def refuse_other_code(ours: dict[str, Any], theirs: dict[str, Any]) -> None:
    """An :class:`OtherCode` naming both when ``theirs`` (a worker's :func:`code_identity`) is not ``ours``."""
    if theirs.get("code_digest") != ours.get("code_digest"):
        raise OtherCode(
            f"worker {theirs.get('worker') or theirs.get('host')} (host {theirs.get('host')}) runs {describe(theirs)}; "
            f"this machine ({ours.get('host')}) runs {describe(ours)}: refused, nothing was computed there; allowed: "
            "workers with the same maglev-cosim installed (the same version and sources)"
        )


def on_same_code(ours: dict[str, Any], fn: Callable[..., Any], /, *args: Any, **kwargs: Any) -> Any:
    """In a worker: ``fn(*args, **kwargs)`` if this worker runs the code ``ours`` describes, else :class:`OtherCode`."""
    refuse_other_code(ours, {**code_identity(), "worker": f"pid {os.getpid()}"})
    return fn(*args, **kwargs)


def worker_command(address: str, nworkers: int) -> list[str]:
    """The ``dask worker`` command line ``maglev worker`` runs: ``nworkers`` processes of one
    thread each (the runs hold the GIL: threads would share one core), each with a nanny that
    restarts it if it dies."""
    dask = Path(sys.executable).with_name("dask")
    program = [str(dask), "worker"] if dask.is_file() else [sys.executable, "-m", "distributed.cli.dask_worker"]
    return [*program, address, "--nworkers", str(nworkers), "--nthreads", "1"]
