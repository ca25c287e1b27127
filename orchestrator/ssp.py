"""The coupled system as an SSP 1.0 archive, and runs of it with other tools' masters.

``maglev export-ssp [SCENARIO] --out maglev.ssp`` writes a System Structure and
Parameterization archive: ``SystemStructure.ssd`` with the three FMUs as Components
(``resources/maglev_vehicle.fmu`` etc.), a Connector (with causality and Real type) for
every connected variable and every recorded response, the Connections of
:func:`orchestrator.system.default_connections` as a generic master makes them (:func:`links`:
values, rates and the guideway's previews as plain connections), the scenario's parameter
values inline as ``ParameterBindings`` (``ssv:ParameterSet``), unit definitions and a
``DefaultExperiment``. The FMUs go into ``resources/``, each with the scenario's parameter
values as its own defaults (:func:`with_start_values`), so a host that applies none or only
some of the bindings (fmpy's SSP master, ecos) runs the same system. Our FMUs read those
defaults; another tool's FMU, often compiled with its defaults, may not: the export then
instantiates it, reads the values it runs and warns (:class:`IgnoredStartValues`), naming the
hosts that apply the bindings and those that do not.

Other masters read the outputs right after ``doStep``, before the new inputs arrive (fmpy's
``simulate_ssp`` and libcosim's fixed-step algorithm do). Our FMUs evaluate their outputs
then as their inputs will stand at the end of the step (docs/interface.md), which makes
that scheme nearly as accurate as our own. The master runs it too (``scheme =
"jacobi-plain"``); :func:`run_outputs_after_step` records it output by output, to check the
other tools against (docs/own_controller.md).
"""

from __future__ import annotations

import warnings
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from xml.etree import ElementTree as ET

import numpy as np

from orchestrator.exchange import check_connections
from orchestrator.fmu_unit import CosimError
from orchestrator.scenario import Scenario
from orchestrator.system import SystemDescription, array_names, system_for_scenario

NS = {
    "ssd": "http://ssp-standard.org/SSP1/SystemStructureDescription",
    "ssc": "http://ssp-standard.org/SSP1/SystemStructureCommon",
    "ssv": "http://ssp-standard.org/SSP1/SystemStructureParameterValues",
    "osp": "http://opensimulationplatform.com/SSP/OSPAnnotations",
}
FMU_TYPE = "application/x-fmu-sharedlibrary"
PARAMETER_SET = "scenario"  # the name of the scenario's ssv:ParameterSet in every component
SSV_TYPES = {"Real": "Real", "Integer": "Integer", "Boolean": "Boolean", "String": "String", "Enumeration": "Integer"}


# Responses recorded besides the coupling signals (unconnected output Connectors).
MONITORED: dict[str, list[str]] = {
    "vehicle": [
        *array_names("airgap", 16),
        "carbody_acc",
        "carbody_pitch_acc",
        *array_names("bogie_acc", 4),
        *array_names("current", 8),
    ],
    "guideway": ["deflection_mid", "moment_mid"],
    "controller": [],
}

for _prefix, _uri in NS.items():
    ET.register_namespace(_prefix, _uri)


def _q(prefix: str, tag: str) -> str:
    return f"{{{NS[prefix]}}}{tag}"


@dataclass(frozen=True)
class Link:
    """One SSP Connection: ``src.src_var`` (output) -> ``dst.dst_var`` (input)."""

    src: str
    src_var: str
    dst: str
    dst_var: str


class _Described:
    """An FMU's variables from its model description (no instance), for interface checks."""

    def __init__(self, name: str, path: Path) -> None:
        from fmpy import read_model_description

        if not Path(path).is_file():
            raise CosimError(f"{name}: FMU file {str(path)!r} does not exist")
        self.name, self.path = name, Path(path)
        self.md = read_model_description(str(path))
        self.variables = {v.name: v for v in self.md.modelVariables}

    def has(self, var: str, causality: str) -> bool:
        v = self.variables.get(var)
        return v is not None and v.causality == causality and v.type == "Real"

    def require(self, var: str, causality: str, what: str) -> Any:
        v = self.variables.get(var)
        if v is None or v.causality != causality or v.type != "Real":
            got = "no such variable" if v is None else f"a {v.causality} {v.type}"
            raise CosimError(f"{self.name} ({self.path.name}): {var!r} must be a Real {causality} for {what}, found {got}")
        return v


def links(system: SystemDescription, fmus: dict[str, _Described]) -> list[Link]:
    """The SSP connections of ``system``, as a generic master makes them
    (``Connection.for_scheme("jacobi-plain")``): every connection, its rate output -> rate
    input and its preview output -> preview input where both sides offer them (as our master
    checks them: :func:`orchestrator.exchange.check_connections`); a rate input without a rate
    output stays unconnected (0, i.e. held)."""
    out = []
    for c in check_connections(fmus, [c.for_scheme("jacobi-plain") for c in system.connections]):
        out.append(Link(c.src_unit, c.src_var, c.dst_unit, c.dst_var))
        for rate_src, rate in ((c.rate_src, c.rate), (c.preview_src, c.preview)):
            if rate_src:
                out.append(Link(c.src_unit, rate_src, c.dst_unit, rate))
    return out


def _ssv_value(variable: Any, value: Any) -> tuple[str, str]:
    """(ssv element name, value text) of a parameter value for an FMU variable."""
    kind = SSV_TYPES.get(variable.type, "String")
    if kind == "Real":
        return kind, repr(float(value))
    if kind == "Integer":
        return kind, str(int(value))
    if kind == "Boolean":
        return kind, "true" if bool(value) else "false"
    return kind, str(value)


def system_structure(
    system: SystemDescription, fmus: dict[str, _Described], sources: dict[str, str], stop_time_s: float, step_s: float, name: str
) -> bytes:
    """The ``SystemStructure.ssd`` document (bytes, UTF-8)."""
    wires = links(system, fmus)
    root = ET.Element(_q("ssd", "SystemStructureDescription"), version="1.0", name=name)
    sys_el = ET.SubElement(root, _q("ssd", "System"), name="maglev", description="EMS maglev vehicle on elastic guideway")
    elements = ET.SubElement(sys_el, _q("ssd", "Elements"))
    units_used: set[str] = set()
    for unit, fmu in fmus.items():
        comp = ET.SubElement(elements, _q("ssd", "Component"), name=unit, type=FMU_TYPE, source=sources[unit])
        names: dict[str, str] = {}
        for w in wires:
            if w.src == unit:
                names.setdefault(w.src_var, "output")
            if w.dst == unit:
                names.setdefault(w.dst_var, "input")
        for var in MONITORED.get(unit, []):
            if fmu.has(var, "output"):
                names.setdefault(var, "output")
        connectors = ET.SubElement(comp, _q("ssd", "Connectors"))
        for var, kind in sorted(names.items(), key=lambda kv: fmu.variables[kv[0]].valueReference):
            con = ET.SubElement(connectors, _q("ssd", "Connector"), name=var, kind=kind)
            unit_name = getattr(fmu.variables[var], "unit", None)
            real = ET.SubElement(con, _q("ssc", "Real"))
            if unit_name:
                real.set("unit", unit_name)
                units_used.add(unit_name)
        params = system.units[unit].parameters
        if params:
            bindings = ET.SubElement(comp, _q("ssd", "ParameterBindings"))
            values = ET.SubElement(ET.SubElement(bindings, _q("ssd", "ParameterBinding")), _q("ssd", "ParameterValues"))
            # one name for every component's set: ecos and libcosim gather the sets of all
            # components by name, and ecos applies only the one named (--parameterSet scenario)
            pset = ET.SubElement(values, _q("ssv", "ParameterSet"), version="1.0", name=PARAMETER_SET)
            plist = ET.SubElement(pset, _q("ssv", "Parameters"))
            for key, value in params.items():
                variable = fmu.variables.get(key)
                if variable is None or variable.causality != "parameter":
                    raise CosimError(f"{unit} ({fmu.path.name}): has no parameter {key!r} (value {value!r})")
                kind, text = _ssv_value(variable, value)
                entry = ET.SubElement(ET.SubElement(plist, _q("ssv", "Parameter"), name=key), _q("ssv", kind), value=text)
                if kind == "Real" and getattr(variable, "unit", None):
                    entry.set("unit", variable.unit)
                    units_used.add(variable.unit)
    conns = ET.SubElement(sys_el, _q("ssd", "Connections"))
    for w in wires:
        ET.SubElement(
            conns, _q("ssd", "Connection"), startElement=w.src, startConnector=w.src_var, endElement=w.dst, endConnector=w.dst_var
        )
    _add_units(root, units_used)
    experiment = ET.SubElement(root, _q("ssd", "DefaultExperiment"), startTime="0.0", stopTime=repr(float(stop_time_s)))
    annotation = ET.SubElement(
        ET.SubElement(experiment, _q("ssd", "Annotations")), _q("ssc", "Annotation"), type="com.opensimulationplatform"
    )
    algorithm = ET.SubElement(annotation, _q("osp", "Algorithm"))
    ET.SubElement(algorithm, _q("osp", "FixedStepAlgorithm"), baseStepSize=repr(float(step_s)))
    ET.indent(root, space="  ")
    return ET.tostring(root, encoding="UTF-8", xml_declaration=True)


def _add_units(root: ET.Element, names: set[str]) -> None:
    """``ssd:Units`` with the SI base-unit exponents of every unit used (fmus/build.py UNITS)."""
    from fmus.build import UNITS

    known = sorted(n for n in names if n in UNITS)
    if not known:
        return
    units = ET.SubElement(root, _q("ssd", "Units"))
    for name in known:
        unit = ET.SubElement(units, _q("ssc", "Unit"), name=name)
        ET.SubElement(unit, _q("ssc", "BaseUnit"), {k: str(v) for k, v in UNITS[name].items()})


def export_ssp(
    scenario: Scenario,
    out: Path | str,
    system: SystemDescription | None = None,
    stop_time_s: float | None = None,
    step_s: float | None = None,
) -> Path:
    """Write the SSP archive of ``scenario`` (default system: :func:`system_for_scenario`).

    ``stop_time_s`` defaults to the scenario's duration [s], ``step_s`` to its
    ``[cosim] macro_step_s`` [s]. Returns the archive's path.
    """
    system = system or system_for_scenario(scenario)
    stop = scenario.duration_s if stop_time_s is None else stop_time_s
    step = scenario.values["cosim"]["macro_step_s"] if step_s is None else step_s
    fmus = {unit: _Described(unit, spec.path) for unit, spec in system.units.items()}
    sources = {unit: f"resources/{Path(spec.path).name}" for unit, spec in system.units.items()}
    if len(set(sources.values())) != len(sources):
        sources = {unit: f"resources/{unit}_{Path(spec.path).name}" for unit, spec in system.units.items()}
    ssd = system_structure(system, fmus, sources, stop, step, scenario.name)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    partial = out.with_name(f".{out.name}.part")
    notes = []
    with zipfile.ZipFile(partial, "w", zipfile.ZIP_DEFLATED) as zf:
        zf.writestr("SystemStructure.ssd", ssd)
        for unit, spec in system.units.items():
            fmu = with_start_values(Path(spec.path), spec.parameters, fmus[unit], (stop, step))
            with zipfile.ZipFile(Path(spec.path)) as original:
                theirs = not is_ours(original.namelist())
            if theirs and spec.parameters:  # another tool's FMU: does it run its start values?
                notes.append(start_value_warning(unit, fmu, spec.parameters, fmus[unit]))
            zf.writestr(sources[unit], fmu)
    partial.replace(out)
    for note in filter(None, notes):
        warnings.warn(note, IgnoredStartValues, stacklevel=2)
    return out


NATIVE_LAYER_SOURCE = "sources/maglev_fmu_support.c"  # in every native FMU of this project (fmus/native/build.py)


def is_ours(names: list[str]) -> bool:
    """True if the FMU whose archive holds the files ``names`` is one of this project's (native
    or Python): those read ``resources/start_values.json`` when they are instantiated."""
    return NATIVE_LAYER_SOURCE in names or any(n.endswith("_fmu_support.py") and n.startswith("resources/maglev_") for n in names)


# --- which hosts run an FMU of the archive with the scenario's values ---------------------------
HOSTS_WITH_BINDINGS = 'libcosim (CosimExecution.from_ssp_file) and ecos (init(parameter_set="scenario"))'
HOSTS_WITHOUT_BINDINGS = "fmpy's simulate_ssp, cofmupy and the fmu-manipulation-toolbox container"


class IgnoredStartValues(UserWarning):
    """An FMU of the archive does not run with the start values of its modelDescription.xml."""


def values_it_runs(fmu: bytes, names: list[str]) -> dict[str, Any]:
    """The values the FMU (its bytes) runs the parameters ``names`` with when a host sets none
    of them: it is instantiated and initialised here, and they are read back."""
    import tempfile

    from orchestrator.fmu_unit import FmuUnit
    from orchestrator.system import UnitSpec

    getters = {"Real": "getReal", "Integer": "getInteger", "Enumeration": "getInteger", "Boolean": "getBoolean"}
    with tempfile.TemporaryDirectory(prefix="maglev-start-values-") as folder:
        path = Path(folder) / "probe.fmu"
        path.write_bytes(fmu)
        unit = FmuUnit("probe", UnitSpec(path, {}))
        try:
            unit.start(0.0)
            out = {}
            for name in names:
                v = unit.variables[name]
                out[name] = unit.call(getters.get(v.type, "getString"), [v.valueReference])[0]
            return out
        finally:
            unit.free()


def start_value_warning(unit: str, fmu: bytes, values: dict[str, Any], described: _Described) -> str | None:
    """What to tell the user when the FMU (the archive's bytes of ``unit``, with ``values`` as
    start values) runs other values when no host sets them (None: it runs these)."""
    running = values_it_runs(fmu, list(values))
    ignored = {k: (v, running[k]) for k, v in values.items() if _typed(described.variables[k], v) != running[k]}
    if not ignored:
        return None
    wanted = ", ".join(f"{k} = {v!r}" for k, (v, _) in ignored.items())
    runs = ", ".join(f"{k} = {r!r}" for k, (_, r) in ignored.items())
    return (
        f"{unit} ({described.path.name}) does not read the start values of its modelDescription.xml: set nothing, it "
        f"runs {runs}, not the scenario's {wanted}. In the archive {HOSTS_WITH_BINDINGS} apply its parameter bindings "
        f"({wanted}); {HOSTS_WITHOUT_BINDINGS} apply none and run {runs} (give fmpy's simulate_ssp a parameter_set, "
        "or build the FMU with these values as its defaults)"
    )


def with_start_values(
    fmu: Path, values: dict[str, Any], described: _Described, experiment: tuple[float, float] | None = None
) -> bytes:
    """The FMU file at ``fmu`` with ``values`` as its parameters' start values: in
    modelDescription.xml, and, for FMUs built by this project (which read it when they are
    instantiated), in ``resources/start_values.json``. So the archive runs the scenario in a
    host that applies none of its parameter bindings (fmpy's SSP master), or only some of
    them. Another tool's FMU gets only the model description's start values changed.
    ``experiment``: ``(stop time, step)`` [s] of the scenario, for the model description's
    DefaultExperiment (a host that reads the run from an FMU, e.g. the fmu-manipulation-toolbox
    container, then runs the scenario's, not the Fig. 7 case's 9 s)."""
    import io
    import json

    # every key is a parameter of the FMU: system_structure has checked them
    texts = {key: _ssv_value(described.variables[key], value)[1] for key, value in values.items()}
    buffer = io.BytesIO()
    with zipfile.ZipFile(fmu) as src, zipfile.ZipFile(buffer, "w", zipfile.ZIP_DEFLATED) as dst:
        names = src.namelist()
        ours = is_ours(names)
        for item in src.infolist():
            data = src.read(item.filename)
            if item.filename == "modelDescription.xml":
                data = _start_values_xml(data, texts, experiment)
            if item.filename != "resources/start_values.json":
                dst.writestr(item, data)
        if ours and values:
            typed = {key: _typed(described.variables[key], value) for key, value in values.items()}
            dst.writestr("resources/start_values.json", json.dumps(typed, indent=1))
    return buffer.getvalue()


def _typed(variable: Any, value: Any) -> Any:
    """``value`` as the Python type of the FMU variable (what the FMU's parameter holds)."""
    return {"Real": float, "Integer": int, "Enumeration": int, "Boolean": bool}.get(variable.type, str)(value)


def _start_values_xml(xml: bytes, texts: dict[str, str], experiment: tuple[float, float] | None = None) -> bytes:
    """modelDescription.xml with ``start`` of the variables named in ``texts`` replaced by
    those texts (:func:`_ssv_value`'s), and the DefaultExperiment's stop time and step, if
    ``experiment`` is given."""
    root = ET.fromstring(xml)
    default = root.find("DefaultExperiment")
    if experiment is not None and default is not None:
        default.set("stopTime", repr(float(experiment[0])))
        default.set("stepSize", repr(float(experiment[1])))
    for sv in root.find("ModelVariables"):
        if sv.get("name") in texts:
            sv[0].set("start", texts[sv.get("name")])
    return ET.tostring(root, encoding="UTF-8", xml_declaration=True)


# --- running the archive with fmpy --------------------------------------------------------------
def simulate_with_fmpy(ssp: Path | str, stop_time_s: float, step_s: float) -> dict[str, np.ndarray]:
    """Run the archive with fmpy's SSP master; ``{"time": t, "unit.var": values}``.

    fmpy's ``simulate_ssp`` ignores the SSD's parameter bindings and its DefaultExperiment
    (its own defaults, 1 s in steps of 10 ms, are far too coarse for this system); the
    archive's FMUs carry the scenario's values as their defaults (:func:`with_start_values`),
    so the one line ``simulate_ssp("maglev.ssp", stop_time=9.0, step_size=1e-3)`` runs it.
    It labels each row with the time at the *start* of the step but records the outputs read
    after it; the times returned here are shifted to the end of the step, so row k holds the
    outputs at ``(k + 1) * step_s``.

    Its ``free_fmu`` unloads each FMU's shared library, which for pythonfmu FMUs may crash
    the interpreter later (docs/interface.md): call this in a process of its own.
    """
    from fmpy.ssp.simulation import simulate_ssp

    rows = simulate_ssp(str(ssp), stop_time=stop_time_s - 0.5 * step_s, step_size=step_s)
    data = {name: np.asarray(rows[name], dtype=float) for name in rows.dtype.names}
    data["time"] = data["time"] + step_s
    return data


# --- the other tools' fixed-step master on our FMU layer -----------------------------------------
def run_outputs_after_step(
    system: SystemDescription, n_steps: int, step_s: float, record: dict[str, list[str]], integer_ns_clock: bool = False
) -> dict:
    """Jacobi as fmpy's ``simulate_ssp`` and libcosim do it: the master's ``jacobi-plain``
    scheme, recorded output by output.

    Per step: every unit steps with the inputs it has; then every connected output is read
    (outputs with direct feedthrough still see the *old* inputs) and only then written to
    the inputs. Rate and preview outputs are plain connections. ``record`` maps a unit to output names
    read after each step. Returns ``{"time": (n,), "unit.var": (n,)}`` for t = h .. n h.
    ``integer_ns_clock``: communication times as libcosim makes them (``k * h_ns / 1e9``
    from integer nanoseconds) instead of ``k * h``; they differ in the last bit, which
    decides on which side of a support a magnet exactly at one is (docs/own_controller.md).
    """
    from orchestrator.master import CoSimulation

    step_ns = int(round(step_s * 1e9))

    def time_at(k: int) -> float:
        return (k * step_ns) / 1e9 if integer_ns_clock else k * step_s

    cosim = CoSimulation(system, scheme="jacobi-plain")
    try:
        cosim.start(0.0)
        cosim.communication_point(first=True)  # t = 0: everything at equilibrium, as theirs
        refs = {u: cosim.units[u].refs(names) for u, names in record.items()}
        out = {f"{u}.{n}": np.empty(n_steps) for u, names in record.items() for n in names}
        for k in range(n_steps):
            h = step_ns / 1e9 if integer_ns_clock else step_s
            failed = cosim.macro_step(h, time_at(k))
            if failed:
                raise CosimError(f"{failed} discarded the step at t = {time_at(k):.6f} s")
            for u, r in refs.items():  # what the units output right after their step
                for name, value in zip(record[u], cosim.units[u].get(r)):
                    out[f"{u}.{name}"][k] = value
            cosim.exchange_after_step()
    finally:
        cosim.free()
    out["time"] = step_s * np.arange(1, n_steps + 1)
    return out


# --- the OSP engine (libcosim) -------------------------------------------------------------------
def simulate_with_libcosim(
    n_steps: int,
    step_s: float,
    record: dict[str, list[str]],
    system: SystemDescription | None = None,
    ssp: Path | str | None = None,
) -> dict[str, np.ndarray]:
    """Run the system in libcosim (libcosimpy) with its fixed-step algorithm.

    Either from ``system``: each FMU added as a local slave, its parameters set with
    libcosim's initial-value API and every :func:`links` connection made with
    ``connect_real_variables``; or from an SSP archive ``ssp`` (libcosim's own SSP loader,
    which applies the archive's parameter bindings). ``record`` maps a unit to outputs
    read after each step (last-value observer). Returns ``{"time", "unit.var"}`` for
    t = h .. n h. libcosim frees the FMUs (and unloads their libraries) when the execution
    is destroyed: run it in a process of its own (docs/interface.md, pythonfmu quirks).
    """
    from libcosimpy.CosimEnums import CosimVariableType
    from libcosimpy.CosimExecution import CosimExecution
    from libcosimpy.CosimLogging import CosimLogLevel, log_output_level
    from libcosimpy.CosimObserver import CosimObserver
    from libcosimpy.CosimSlave import CosimLocalSlave

    log_output_level(CosimLogLevel.WARNING)
    step_ns = int(round(step_s * 1e9))
    keep: list[Any] = []  # local slaves must outlive the execution's use of them
    if ssp is not None:
        execution = CosimExecution.from_ssp_file(str(ssp), step_ns)
        index = {s.name.decode(): s.index for s in execution.slave_infos()}
    else:
        if system is None:
            raise ValueError("give a system or an SSP archive")
        execution = CosimExecution.from_step_size(step_ns)
        index = {}
        for unit, spec in system.units.items():
            slave = CosimLocalSlave(fmu_path=str(Path(spec.path).resolve()), instance_name=unit)
            keep.append(slave)
            index[unit] = execution.add_local_slave(slave)
            if index[unit] < 0:
                raise CosimError(f"libcosim could not load {unit} ({spec.path})")
    variables = {u: {v.name.decode(): v for v in execution.slave_variables(i)} for u, i in index.items()}
    if ssp is None:
        assert system is not None
        setters = {
            CosimVariableType.REAL: (execution.real_initial_value, float),
            CosimVariableType.INTEGER: (execution.integer_initial_value, int),
            CosimVariableType.BOOLEAN: (execution.boolean_initial_value, bool),
            CosimVariableType.STRING: (execution.string_initial_value, str),
        }
        for unit, spec in system.units.items():
            for key, value in spec.parameters.items():
                if key not in variables[unit]:
                    raise CosimError(f"{unit}: has no parameter {key!r} (value {value!r})")
                v = variables[unit][key]
                setter, convert = setters[CosimVariableType(v.type)]
                if not setter(index[unit], v.reference, convert(value)):
                    raise CosimError(f"libcosim refused {unit}.{key} = {value!r}")
        fmus = {unit: _Described(unit, spec.path) for unit, spec in system.units.items()}
        for w in links(system, fmus):
            src, dst = variables[w.src][w.src_var], variables[w.dst][w.dst_var]
            if execution.connect_real_variables(index[w.src], src.reference, index[w.dst], dst.reference) != 0:
                raise CosimError(f"libcosim refused the connection {w.src}.{w.src_var} -> {w.dst}.{w.dst_var}")
    observer = CosimObserver.create_last_value()
    execution.add_observer(observer)
    refs = {u: [variables[u][n].reference for n in names] for u, names in record.items()}
    out = {f"{u}.{n}": np.empty(n_steps) for u, names in record.items() for n in names}
    for k in range(n_steps):
        if not execution.step(1):
            raise CosimError(f"libcosim: step {k + 1} (t = {(k + 1) * step_s:.6f} s) failed: {execution.status()}")
        for u, r in refs.items():
            for name, value in zip(record[u], observer.last_real_values(index[u], r)):
                out[f"{u}.{name}"][k] = value
    out["time"] = step_s * np.arange(1, n_steps + 1)
    del keep
    return out
