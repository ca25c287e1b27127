"""Ctrl-C during a run: stop between two steps and keep what was computed.

Python turns SIGINT into a KeyboardInterrupt raised wherever the interpreter happens to be.
During a co-simulation that is most often inside the Python code of a pythonfmu FMU, which
catches it and reports a fatal FMI status: the run then ends as a fake FMU failure and its
data is lost. While :func:`stop_requests` is active, SIGINT only sets a flag; the engines
check it between two steps, stop there and return the samples so far, marked as interrupted
(:attr:`~orchestrator.results.RunResult.interrupted`).

Only the main thread can own the signal, and only a handler that is Python's default is
replaced (a process that ignores SIGINT keeps ignoring it); elsewhere the flag never gets set
and a Ctrl-C behaves as before. Nested uses share one flag.
"""

from __future__ import annotations

import signal
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager

_state = {"depth": 0, "requested": False}


def _on_sigint(signum: int, frame: object) -> None:
    _state["requested"] = True


def _requested() -> bool:
    return _state["requested"]


@contextmanager
def stop_requests() -> Iterator[Callable[[], bool]]:
    """Within the block, Ctrl-C sets a flag instead of raising; yields ``requested()``."""
    owner = (
        _state["depth"] == 0
        and threading.current_thread() is threading.main_thread()
        and signal.getsignal(signal.SIGINT) is signal.default_int_handler
    )
    counted = owner or _state["depth"] > 0  # inside an owner's block: share its flag
    previous = None
    if owner:
        _state["requested"] = False
        previous = signal.signal(signal.SIGINT, _on_sigint)
    if counted:
        _state["depth"] += 1
    try:
        yield _requested
    finally:
        if counted:
            _state["depth"] -= 1
        if owner:
            signal.signal(signal.SIGINT, previous)
            _state["requested"] = False
