"""How the co-simulation couples a controller FMU: with or without its optional rate ports.

A user's controller FMU needs only ``acc[1..8]``, ``gap[1..8]`` in and ``voltage[1..8]`` out;
the rate ports (``acc_rate``, ``gap_rate`` in, ``voltage_rate`` out) are connected when it has
them (orchestrator/exchange.py ``check_connections``). :func:`without_rate_ports` gives the
system that a controller without them gets, so that the coupling error of both cases can be
measured on UTM-01 and the PID, whose monolithic runs are the truth
(``bench/bench_controller_coupling.py``; docs/own_controller.md).
"""

from __future__ import annotations

from dataclasses import replace

from orchestrator.system import SystemDescription

CONTROLLER = "controller"


def without_rate_ports(system: SystemDescription) -> SystemDescription:
    """``system`` as the master wires a controller FMU without the optional rate ports: its
    ``acc`` and ``gap`` have no rate inputs (the FMU holds them over a step, zero-order hold)
    and its ``voltage`` no rate output (the vehicle's ``voltage_rate`` input is left to the
    master: 0, held, or a secant where the scheme makes one), as ``check_connections`` makes
    of such an FMU."""
    connections = []
    for c in system.connections:
        if c.dst_unit == CONTROLLER:
            c = replace(c, rate=None, rate_src=None)
        elif c.src_unit == CONTROLLER:
            c = replace(c, rate_src=None)
        connections.append(c)
    return replace(system, connections=connections)
