"""The exchange plan: connections ordered by direct feedthrough and batched per unit pair.

:func:`check_connections` checks every connection against the FMUs' model descriptions,
:func:`exchange_plan` orders them so that each output is read only after the inputs it
depends on directly have been set, and groups consecutive ones between the same two units
into one :class:`Transfer` (one ``getReal`` and one ``setReal``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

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
    src_refs: list[int]
    dst_refs: list[int]
    rate_src_refs: list[int]  # source rate outputs (for connections that have one)
    rate_dst_refs: list[int]  # matching destination rate inputs
    rate_index: list[int]  # index into src_refs of the connections with a rate input
    secant_dst_refs: list[int]  # rate inputs of every connection that has one
    # further outputs of the source read with the same getReal at a communication point
    # (what the sample needs; set by CoSimulation)
    extra_refs: list[int] = field(default_factory=list)

    @property
    def get_refs(self) -> list[int]:
        """What the exchange reads from the source in one getReal: values, rates, extras."""
        return self.src_refs + self.rate_src_refs + self.extra_refs

    @property
    def zero_refs(self) -> list[int]:
        """Rate inputs the exchange sets to 0 (the signal is held): only when the source
        offers none of the rates."""
        return [] if self.rate_src_refs else self.secant_dst_refs

    @property
    def set_refs(self) -> list[int]:
        """What the exchange sets on the destination in one setReal: values, rates, zeros."""
        return self.dst_refs + self.rate_dst_refs + self.zero_refs


def exchange_plan(units: dict[str, FmuUnit], connections: list[Connection]) -> list[Transfer]:
    """Order the connections so that each output is read after the inputs it depends on
    directly have been set, then batch consecutive ones between the same two units."""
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
        inputs: set[str] = set()
        for out in (c.src_var, c.rate_src):  # the transfer moves the rate output too
            if out is None:
                continue
            d = deps[c.src_unit].get(out)
            if d is None:  # undeclared: depends on every input of the source
                d = {n for n, v in units[c.src_unit].variables.items() if v.causality == "input"}
            inputs |= d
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
        with_rate_src = [(k, c) for k, c in with_rate if c.rate_src is not None]
        plan.append(
            Transfer(
                src=src,
                dst=dst,
                src_refs=s.refs([c.src_var for c in conns]),
                dst_refs=d.refs([c.dst_var for c in conns]),
                rate_src_refs=s.refs([c.rate_src for _, c in with_rate_src]),
                rate_dst_refs=d.refs([c.rate for _, c in with_rate_src]),
                rate_index=[k for k, _ in with_rate],
                secant_dst_refs=d.refs([c.rate for _, c in with_rate]),
            )
        )
    return plan


def check_connections(units: dict[str, FmuUnit], connections: list[Connection]) -> list[Connection]:
    """Check every connection against the model descriptions; drop optional rate links
    the destination does not offer (a user's controller need not take rates)."""
    checked = []
    for c in connections:
        for unit in (c.src_unit, c.dst_unit):
            if unit not in units:
                raise CosimError(f"connection {c.src_unit}.{c.src_var} -> {c.dst_unit}.{c.dst_var}: no unit named {unit!r}")
        what = f"connection {c.src_unit}.{c.src_var} -> {c.dst_unit}.{c.dst_var}"
        units[c.src_unit].require(c.src_var, "output", what)
        units[c.dst_unit].require(c.dst_var, "input", what)
        rate = c.rate if c.rate and units[c.dst_unit].has(c.rate, "input") else None
        rate_src = c.rate_src if rate and c.rate_src and units[c.src_unit].has(c.rate_src, "output") else None
        checked.append(Connection(c.src_unit, c.src_var, c.dst_unit, c.dst_var, rate, rate_src))
    return checked
