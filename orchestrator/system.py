"""The coupled system: which FMU plays which part, its parameters, and the wiring.

A :class:`SystemDescription` names the units (FMU path and parameter values), the
:class:`Connection` s between their variables and the order Gauss-Seidel steps them.
:func:`system_for_scenario` makes the standard system of a scenario (our three FMUs, or a
user's controller FMU), :func:`scenario_parameters` the FMU parameter values of a scenario.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from orchestrator.fmu_unit import CosimError
from orchestrator.scenario import Scenario

N_MAGNETS, N_CIRCUITS, N_BOGIES = 16, 8, 4


@dataclass(frozen=True)
class Connection:
    """``src_unit.src_var`` (an output) feeds ``dst_unit.dst_var`` (an input).

    ``rate``, if given, names the input of ``dst_unit`` that takes the time rate of this
    signal (e.g. ``wdot_magnet[3]`` for ``w_magnet[3]``); the Gauss-Seidel scheme and the
    corrector passes set it to the secant rate of the source over the step.
    ``rate_src`` names the source's own output for that rate, exchanged at communication
    points (``None``: the rate input is left at 0 by Jacobi, i.e. the signal is held).
    ``preview`` / ``preview_src``: the destination input and source output of the signal's
    rate over the step after the next (the guideway's ``wdot_*_step2``), for a master that
    reads outputs right after the step and sets inputs only then (``jacobi-plain`` and the
    generic masters of other tools): the receiver's outputs after the step then follow the
    source's path instead of one step stale.
    """

    src_unit: str
    src_var: str
    dst_unit: str
    dst_var: str
    rate: str | None = None
    rate_src: str | None = None
    preview: str | None = None
    preview_src: str | None = None

    def for_scheme(self, scheme: str) -> Connection:
        """The links a master of ``scheme`` makes: ``jacobi-plain`` (a generic master) moves
        the previews, the consistent-point schemes need none."""
        return self if scheme == "jacobi-plain" else replace(self, preview=None, preview_src=None)


@dataclass
class UnitSpec:
    path: Path
    parameters: dict[str, Any] = field(default_factory=dict)


@dataclass
class SystemDescription:
    """Which FMU is which unit, their parameters and the connections between them."""

    units: dict[str, UnitSpec]
    connections: list[Connection]
    step_order: list[str]  # order in which Gauss-Seidel steps the units
    fmus: str = "python"  # the kind of our FMUs in it: "native" or "python"


def array_names(name: str, n: int) -> list[str]:
    return [f"{name}[{i + 1}]" for i in range(n)]


def default_connections() -> list[Connection]:
    """The wiring of docs/interface.md: surface -> vehicle -> controller -> vehicle -> guideway."""
    conns: list[Connection] = []
    for point, n in (("magnet", N_MAGNETS), ("sensor", N_CIRCUITS)):
        names = (array_names(f"w_{point}", n), array_names(f"wdot_{point}", n), array_names(f"wdot_{point}_step2", n))
        for v, r, r2 in zip(*names):
            conns.append(Connection("guideway", v, "vehicle", v, rate=r, rate_src=r, preview=r2, preview_src=r2))
    for v, r in zip(array_names("force", N_MAGNETS), array_names("force_rate", N_MAGNETS)):
        conns.append(Connection("vehicle", v, "guideway", v, rate=r, rate_src=r))
    for i in range(N_CIRCUITS):
        acc, gap = f"acc[{i + 1}]", f"gap[{i + 1}]"
        conns.append(Connection("vehicle", acc, "controller", acc, rate=f"acc_rate[{i + 1}]", rate_src=f"acc_rate[{i + 1}]"))
        conns.append(Connection("vehicle", gap, "controller", gap, rate=f"gap_rate[{i + 1}]", rate_src=f"gap_rate[{i + 1}]"))
        # The voltage is held through a step (its rate input is set only by corrector passes, to
        # the secant of the last pass). Extrapolating it with the controller's voltage_rate
        # makes the loop unstable: a generic Jacobi at 1 ms (spectral radius 1.23), our
        # Gauss-Seidel and Jacobi from 1.5 ms on (docs/interface.md).
        voltage = f"voltage[{i + 1}]"
        conns.append(Connection("controller", voltage, "vehicle", voltage, rate=f"voltage_rate[{i + 1}]"))
    return conns


def scenario_parameters(scenario: Scenario) -> dict[str, dict[str, Any]]:
    """FMU parameter values of each unit for a scenario (names of docs/interface.md)."""
    from orchestrator.controllers.choice import fmu_parameter_values

    vp, gp = scenario.vehicle_params(), scenario.guideway_params()
    irr = scenario.values["irregularity"]
    m = vp.matrices
    # the vehicle integrates with sub-steps no longer than the scenario's time step
    max_substep = scenario.time_step_s
    vehicle = {
        "car_mass": vp.car_mass_kg,
        "car_pitch_inertia": vp.car_pitch_inertia_kgm2,
        "bogie_mass": vp.bogie_mass_kg,
        "bogie_pitch_inertia": vp.bogie_pitch_inertia_kgm2,
        "spring_stiffness": vp.spring_stiffness_n_m,
        "spring_damping": vp.spring_damping_ns_m,
        "coil_turns": vp.coil_turns,
        "pole_area": vp.pole_area_m2,
        "i0": vp.nominal_current_a,
        "z0": vp.nominal_gap_m,
        "R": vp.resistance_ohm,
        "em_model": vp.em_model,
        "speed": scenario.speed_m_s,
        "x_car0": scenario.start_x_m,
        "max_substep": max_substep,
    }
    if irr["file"] is not None:
        profile, scale = str(scenario.resolve(irr["file"]).resolve()), irr["scale"]
    else:
        profile, scale = irr["profile"].upper() if irr["profile"].lower() != "none" else "none", irr["scale"]
    guideway = {
        "span_length": gp.span_length_m,
        "n_spans": gp.n_spans,
        "n_modes": gp.n_modes,
        "mass_per_length": gp.mass_per_length_kg_m,
        "first_frequency": gp.first_frequency_hz,
        "deflection_ratio": 0,
        "damping_ratio": gp.damping_ratio,
        "rigid": gp.rigid,
        "monitor_span": gp.monitor_span + 1,
        "profile": profile,
        "profile_scale": scale,
        "fade_in_length": irr["fade_in_m"],
        "speed": scenario.speed_m_s,
        "x_car0": scenario.start_x_m,
        "max_substep": max_substep,
    }
    guideway.update({f"x_magnet_rel[{k + 1}]": float(x) for k, x in enumerate(m.magnet_x_m)})
    guideway.update({f"x_sensor_rel[{c + 1}]": float(x) for c, x in enumerate(m.sensor_x_m)})
    # UTM-01 and the PID: every model parameter; a user's FMU: [cosim.controller_parameters] only
    controller = fmu_parameter_values(scenario)
    return {"vehicle": vehicle, "guideway": guideway, "controller": controller}


def system_for_scenario(scenario: Scenario, fmu_dir: Path | None = None) -> SystemDescription:
    """The standard system: our three FMUs (built on first use), with UTM-01, our PID
    controller FMU (``[cosim] controller_fmu = "pid"``) or a user's controller FMU (a path)
    as the controller; ``[cosim.controller_parameters]`` are set on it (a user's FMU keeps
    its start values for the rest)."""
    from fmus.build import CORE_FMUS
    from orchestrator.controllers.choice import builtin_model, check_parameters, user_fmu_path

    model = builtin_model(scenario)
    built = (*CORE_FMUS, model.fmu_key) if model is not None and model.fmu_key not in CORE_FMUS else CORE_FMUS
    kind = fmu_kind(scenario)
    paths = ensure_kind(kind, fmu_dir, built)
    controller_path = paths[model.fmu_key] if model is not None else user_fmu_path(scenario)
    if not controller_path.is_file():
        given = scenario.values["cosim"]["controller_fmu"]
        raise CosimError(f"[cosim] controller_fmu = {given!r}: no such FMU file ({controller_path})")
    check_parameters(scenario)  # a user's FMU that did not exist when the scenario was made
    params = scenario_parameters(scenario)
    units = {
        "guideway": UnitSpec(paths["guideway"], params["guideway"]),
        "vehicle": UnitSpec(paths["vehicle"], params["vehicle"]),
        "controller": UnitSpec(controller_path, params["controller"]),
    }
    order = ["guideway", "vehicle", "controller"]
    return SystemDescription(units=units, connections=default_connections(), step_order=order, fmus=kind)


_AUTO_NOTE_SHOWN: list[str] = []


def fmu_kind(scenario: Scenario) -> str:
    """The kind of FMUs ``[cosim] fmus`` asks for: ``native`` or ``python`` (``auto``: native
    where a C compiler can build them, else python, said once per process)."""
    from fmus.native.build import PLATFORMS, compiler

    kind = scenario.values["cosim"]["fmus"]
    if kind != "auto":
        return kind
    if compiler(PLATFORMS[0]) is not None:
        return "native"
    if not _AUTO_NOTE_SHOWN:
        print("maglev: no C compiler (cc): running the Python FMUs (install gcc for the native ones)", file=sys.stderr)
        _AUTO_NOTE_SHOWN.append(kind)
    return "python"


def ensure_kind(kind: str, fmu_dir: Path | None, keys: tuple[str, ...]) -> dict[str, Path]:
    """The FMUs ``keys`` of ``kind`` (built if missing or stale; native ones go to ``native/``
    inside ``fmu_dir``). A native build that cannot be done is a CosimError saying why."""
    from fmus import build
    from fmus.native import build as native

    if kind == "python":
        return build.ensure_fmus(fmu_dir, keys)
    try:
        return native.ensure_fmus(None if fmu_dir is None else Path(fmu_dir) / "native", keys)
    except RuntimeError as exc:
        raise CosimError(f"[cosim] fmus = 'native': {exc}; set [cosim] fmus = 'python' to run the Python FMUs") from None
