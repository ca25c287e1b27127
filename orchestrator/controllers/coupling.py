"""How the co-simulation couples a controller FMU: with or without its optional rate ports.

A user's controller FMU needs only ``acc[1..8]``, ``gap[1..8]`` in and ``voltage[1..8]`` out;
the rate ports (``acc_rate``, ``gap_rate`` in, ``voltage_rate`` out) are connected when it has
them (orchestrator/exchange.py ``check_connections``). :func:`without_rate_ports` gives the
system that a controller without them gets, so that the coupling error of both cases can be
measured on UTM-01 and the PID, whose monolithic runs are the truth
(``bench/bench_controller_coupling.py``; docs/own_controller.md). :func:`reference_options`:
the settings of the converged co-simulation that ``maglev compare`` takes as the reference of
a user's controller FMU.
"""

from __future__ import annotations

from dataclasses import replace
from typing import Any

from orchestrator.scenario import Scenario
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


# --- the converged co-simulation reference ------------------------------------------------------
# ``maglev compare`` of a user's controller FMU, whose equations only the FMU has, compares
# against a co-simulation at a quarter of the run's macro step (Gauss-Seidel, no corrector
# pass). Measured on UTM-01 and the PID against their monolithic runs
# (bench/bench_controller_coupling.py, docs/own_controller.md): the coupling error falls in
# proportion to the macro step (first order: the vehicle holds the voltage through a step),
# with the rate ports and without them (then through the mean inputs); so the reference's own
# error is about its difference from the same at twice its step. Corrector passes hardly help a controller
# without rate ports (PID: 2.4 % -> 2.3 % of peak air gap at 1 ms) and cost 3x a pass each.
REFERENCE_STEP_DIVISOR = 4
REFERENCE_SCHEME = "gauss-seidel"


def reference_options(scenario: Scenario) -> dict[str, Any]:
    """The ``[cosim]`` settings of the converged reference of ``scenario``'s co-simulation."""
    h = scenario.values["cosim"]["macro_step_s"]
    return {"scheme": REFERENCE_SCHEME, "macro_step_s": h / REFERENCE_STEP_DIVISOR, "iterations": 0}
