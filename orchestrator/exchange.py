"""The exchange plan: connections ordered by direct feedthrough and batched per unit pair.

:func:`check_connections` checks every connection against the FMUs' model descriptions,
:func:`exchange_plan` orders them so that each value is read only after the inputs it
depends on directly have been set, and groups consecutive ones between the same two units
into one :class:`Transfer` (one ``getReal`` and one ``setReal``), rates and previews with
their values.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from orchestrator.fmu_unit import CosimError, FmuUnit
from orchestrator.system import Connection


def transfer_values(got: np.ndarray, n_moved: int, n_set: int) -> np.ndarray:
    """What a transfer sets from what it read (values, rates, extras): the first ``n_moved``
    values, then zeros up to ``n_set`` (rate inputs of held signals)."""
    if n_set > n_moved:
        values = np.zeros(n_set)
        values[:n_moved] = got[:n_moved]
        return values
    return got[:n_set]


@dataclass
class Transfer:
    """A batch of connections from one unit to another, moved with one get and one set."""

    src: str
    dst: str
    src_refs: list[int]  # source outputs of the values
    dst_refs: list[int]  # matching destination inputs
    rate_src_refs: list[int]  # source rate and preview outputs moved by this transfer
    rate_dst_refs: list[int]  # matching destination rate and preview inputs
    rate_index: list[int]  # index into src_refs of the values that have a rate input ...
    secant_dst_refs: list[int]  # ... and those rate inputs (the secant rates of Gauss-Seidel go there)
    zero_refs: list[int] = field(default_factory=list)  # rate inputs of values whose source has no rate: 0, held
    # values whose destination has no rate input (a user's controller without acc_rate/gap_rate):
    # their index into src_refs and the destination inputs (Gauss-Seidel sets the mean over the step)
    held_index: list[int] = field(default_factory=list)
    held_dst_refs: list[int] = field(default_factory=list)
    # further outputs of the source read with the same getReal at a communication point
    # (what the sample needs; set by CoSimulation)
    extra_refs: list[int] = field(default_factory=list)

    @property
    def get_refs(self) -> list[int]:
        """What the exchange reads from the source in one getReal: values, rates, extras."""
        return self.src_refs + self.rate_src_refs + self.extra_refs

    @property
    def set_refs(self) -> list[int]:
        """What the exchange sets on the destination in one setReal: values, rates, zeros."""
        return self.dst_refs + self.rate_dst_refs + self.zero_refs


def exchange_plan(units: dict[str, FmuUnit], connections: list[Connection]) -> list[Transfer]:
    """Order the connections so that each value is read after the inputs it depends on
    directly have been set, then batch consecutive ones between the same two units; a
    connection's rate and preview are moved with its value.

    Rates are read with their values, not after what they depend on: the rate outputs of our
    FMUs (secants of a lookahead, or derivatives) depend on inputs that the same exchange may
    set later (the vehicle's ``force_rate`` and ``acc_rate`` on the controller's ``voltage``,
    which depends on ``acc``), but only through the path within the step, and with inputs
    that are signals in time (fmus/maglev_fmu_support.py) the inputs they are read with are
    the extrapolated values, one exchange level early. Ordering rates by their own
    dependencies costs an extra getReal and setReal per macro step for changes of the
    order of 1e-6 of the peak voltage (3e-6 measured on quick_100m), and rates that depend on each other (a
    lookahead depends on every input) would form loops.
    """
    deps = {name: u.direct_dependencies() for name, u in units.items()}
    feeding: dict[tuple[str, str], int] = {(c.dst_unit, c.dst_var): i for i, c in enumerate(connections)}
    level: dict[int, int] = {}

    def level_of(i: int, path: tuple[int, ...] = ()) -> int:
        if i in level:
            return level[i]
        if i in path:
            loop = " -> ".join(f"{connections[j].src_unit}.{connections[j].src_var}" for j in (*path, i))
            raise CosimError(f"algebraic loop between FMUs: {loop}")
        c = connections[i]
        inputs = deps[c.src_unit].get(c.src_var)
        if inputs is None:  # undeclared: depends on every input of the source
            inputs = {n for n, v in units[c.src_unit].variables.items() if v.causality == "input"}
        before = [feeding[(c.src_unit, n)] for n in inputs if (c.src_unit, n) in feeding]
        level[i] = 1 + max((level_of(j, (*path, i)) for j in before), default=-1)
        return level[i]

    groups: dict[tuple[int, str, str], list[Connection]] = {}
    for i, c in enumerate(connections):
        groups.setdefault((level_of(i), c.src_unit, c.dst_unit), []).append(c)
    plan = []
    for (_lvl, src, dst), conns in sorted(groups.items(), key=lambda kv: kv[0][0]):
        s, d = units[src], units[dst]
        with_rate = [(k, c) for k, c in enumerate(conns) if c.rate is not None]
        moved = [(c.rate_src, c.rate) for _, c in with_rate if c.rate_src]
        moved += [(c.preview_src, c.preview) for c in conns if c.preview]
        plan.append(
            Transfer(
                src=src,
                dst=dst,
                src_refs=s.refs([c.src_var for c in conns]),
                dst_refs=d.refs([c.dst_var for c in conns]),
                rate_src_refs=s.refs([a for a, _ in moved]),
                rate_dst_refs=d.refs([b for _, b in moved]),
                rate_index=[k for k, _ in with_rate],
                secant_dst_refs=d.refs([c.rate for _, c in with_rate]),
                zero_refs=d.refs([c.rate for _, c in with_rate if not c.rate_src]),
                held_index=[k for k, c in enumerate(conns) if c.rate is None],
                held_dst_refs=d.refs([c.dst_var for c in conns if c.rate is None]),
            )
        )
    return plan


def check_connections(units: dict[str, Any], connections: list[Connection]) -> list[Connection]:
    """Check every connection against the model descriptions; drop optional rate links
    the destination does not offer (a user's controller need not take rates). ``units``:
    anything with ``has`` and ``require`` by unit name (FmuUnit, or ssp's model descriptions)."""
    checked = []
    for c in connections:
        for unit in (c.src_unit, c.dst_unit):
            if unit not in units:
                raise CosimError(f"connection {c.src_unit}.{c.src_var} -> {c.dst_unit}.{c.dst_var}: no unit named {unit!r}")
        what = f"connection {c.src_unit}.{c.src_var} -> {c.dst_unit}.{c.dst_var}"
        units[c.src_unit].require(c.src_var, "output", what)
        units[c.dst_unit].require(c.dst_var, "input", what)
        src, dst = units[c.src_unit], units[c.dst_unit]
        rate = c.rate if c.rate and dst.has(c.rate, "input") else None
        rate_src = c.rate_src if rate and c.rate_src and src.has(c.rate_src, "output") else None
        both = bool(c.preview and c.preview_src and dst.has(c.preview, "input") and src.has(c.preview_src, "output"))
        preview, preview_src = (c.preview, c.preview_src) if both and rate_src else (None, None)
        checked.append(replace(c, rate=rate, rate_src=rate_src, preview=preview, preview_src=preview_src))
    return checked
