"""Ctrl-C and SIGTERM during a run: stop between two steps and keep what was computed.

Python turns SIGINT into a KeyboardInterrupt raised wherever the interpreter happens to be.
During a co-simulation that is most often inside the Python code of a pythonfmu FMU, which
catches it and reports a fatal FMI status: the run then ends as a fake FMU failure and its
data is lost. While :func:`stop_requests` is active, SIGINT only sets a flag; the engines
check it between two steps, stop there and return the samples so far, marked as interrupted
(:attr:`~orchestrator.results.RunResult.interrupted`).

SIGTERM (what ``kill``, systemd, Slurm and Docker send) ends a Python process at once by
default. The command line runs within :func:`terminate_as_interrupt` so that it is handled
as Ctrl-C is: it raises :class:`Terminated` (a KeyboardInterrupt) and, within
:func:`stop_requests`, sets the same flag; :func:`stop_signal` says which signal it was
(the exit code is 128 + its number: 130 for SIGINT, 143 for SIGTERM). A script that uses the
Python API keeps Python's default: SIGTERM ends it.

Only the main thread can own the signals, and only a handler that raises (Python's default
one for SIGINT, :func:`terminate_as_interrupt`'s for SIGTERM) is replaced: a process that
ignores SIGINT (``nohup``, ``&`` in a script) keeps ignoring it. Elsewhere the flag never
gets set and a signal behaves as before. Nested uses share one flag.

:func:`signals_deferred` holds both signals back for a few lines that must not be cut in
two (the renames that put a run's files in place).
"""

from __future__ import annotations

import os
import signal
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

_state: dict[str, Any] = {"depth": 0, "requested": False, "signal": None}
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised as Ctrl-C raises KeyboardInterrupt (see :func:`terminate_as_interrupt`)."""


def _raise_terminated(signum: int, frame: object) -> None:
    raise Terminated


@contextmanager
def terminate_as_interrupt() -> Iterator[None]:
    """Within the block SIGTERM raises :class:`Terminated` in the main thread (as SIGINT raises
    KeyboardInterrupt), so that the command line stops as it does on Ctrl-C: between two
    steps of a run, writing what was computed. A SIGTERM that is ignored, or has a handler
    of its own, is left so."""
    install = threading.current_thread() is threading.main_thread() and signal.getsignal(signal.SIGTERM) is signal.SIG_DFL
    if install:
        signal.signal(signal.SIGTERM, _raise_terminated)
    try:
        yield
    finally:
        if install:
            signal.signal(signal.SIGTERM, signal.SIG_DFL)


def _raising_handler(signum: int) -> Callable[..., Any]:
    return signal.default_int_handler if signum == signal.SIGINT else _raise_terminated


def _on_stop_signal(signum: int, frame: object) -> None:
    _state["requested"] = True
    _state["signal"] = _state["signal"] or signum


def _requested() -> bool:
    return _state["requested"]


def stop_signal() -> int | None:
    """The signal (``signal.SIGINT`` or ``signal.SIGTERM``) that stopped the last run of
    :func:`stop_requests`, or None; kept after the block, until the next run starts."""
    return _state["signal"]


def exit_code_of(signum: int | None) -> int:
    """What a shell reports for a process ended by ``signum``: 128 + its number (130 for
    SIGINT, 143 for SIGTERM; None: SIGINT)."""
    return 128 + int(signum or signal.SIGINT)


@contextmanager
def stop_requests() -> Iterator[Callable[[], bool]]:
    """Within the block, Ctrl-C (and a SIGTERM the command line handles) sets a flag instead
    of raising; yields ``requested()``."""
    owner = _state["depth"] == 0 and threading.current_thread() is threading.main_thread()
    replaced = {}
    if owner:
        replaced = {s: signal.getsignal(s) for s in STOP_SIGNALS if signal.getsignal(s) is _raising_handler(s)}
        owner = bool(replaced)
    counted = owner or _state["depth"] > 0  # inside an owner's block: share its flag
    if owner:
        _state["requested"], _state["signal"] = False, None
        for signum in replaced:
            signal.signal(signum, _on_stop_signal)
    if counted:
        _state["depth"] += 1
    try:
        yield _requested
    finally:
        if counted:
            _state["depth"] -= 1
        if owner:
            for signum, previous in replaced.items():
                signal.signal(signum, previous)
            _state["requested"] = False


@contextmanager
def signals_deferred() -> Iterator[None]:
    """Hold SIGINT and SIGTERM back within the block; one that arrived takes effect at its
    end (its Python handler runs then, or, where it had the default action, the process
    ends then). Only in the main thread (elsewhere no Python handler can interrupt anyway,
    and the block runs as it is)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    arrived: list[int] = []
    previous = {s: signal.getsignal(s) for s in STOP_SIGNALS}
    held = {s: h for s, h in previous.items() if h not in (signal.SIG_IGN, None)}
    for signum in held:
        signal.signal(signum, lambda s, frame: arrived.append(s))
    try:
        yield
    finally:
        for signum, handler in held.items():
            signal.signal(signum, handler)
        for signum in dict.fromkeys(arrived):
            handler = held[signum]
            if callable(handler):
                handler(signum, None)
            else:  # SIG_DFL: the default action, now
                os.kill(os.getpid(), signum)
