"""The sweep file, its axes and the runs it expands to (every run validated up front)."""

from __future__ import annotations

import dataclasses
import hashlib
import itertools
import json
import re
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from orchestrator.scenario import NESTED_KEYS, SCHEMA, Scenario, ScenarioError, load_scenario, read_toml

SWEEP_KEYS = {"description", "base", "engine", "keep_timeseries", "scenario", "grid", "zip", "bisect"}
# (section, key): default; keys added later, at their default out of the fingerprint (earlier results stay valid)
NOT_IN_FINGERPRINT = {("run", "allow_beyond_guideway"): False, ("vehicle", "payload_kg"): 0.0, ("cosim", "fmus"): "auto"}
COSIM_ONLY_KEYS = ("scheme", "macro_step_s", "iterations", "fmus")  # [cosim] keys that only the co-simulation uses


@dataclass(frozen=True)
class Axis:
    """One axis of the grid: ``keys`` (dotted) varied together through ``values`` (tuples)."""

    keys: tuple[str, ...]
    values: tuple[tuple[Any, ...], ...]


@dataclass(frozen=True)
class Sweep:
    """A validated sweep file."""

    name: str
    description: str
    base: Scenario
    axes: tuple[Axis, ...]
    engine: str | None = None
    keep_timeseries: bool = False
    bisect: dict[str, Any] = field(default_factory=dict)
    path: Path | None = None

    @property
    def parameter_keys(self) -> list[str]:
        return [k for axis in self.axes for k in axis.keys]


@dataclass(frozen=True)
class RunSpec:
    """Everything a worker needs to run one point of a sweep (picklable, no open files)."""

    run_id: str
    parameters: dict[str, Any]  # dotted key -> value
    scenario_values: dict[str, Any]  # Scenario.to_dict() of the run
    scenario_name: str
    base_dir: str
    engine: str
    keep_timeseries: bool

    @property
    def fingerprint(self) -> str:
        """Hash of what determines the result: the scenario values, engine, kept outputs
        (not the keys of :data:`NOT_IN_FINGERPRINT` at their default, which were added later
        with a default that changes nothing: adding them kept earlier results valid), and the
        content of the controller FMU that runs (:func:`~orchestrator.controllers.choice.content_id`:
        a user's FMU rebuilt with another default gain and the same GUID is another controller);
        the files the scenario names (a profile CSV, a user's FMU) count by their content, not their path;
        and the digest of the code that computes it (:func:`~orchestrator.code_version.code_digest`)."""
        content = self.controller_content
        return self._hash([] if content is None else [content])

    @property
    def controller_content(self) -> str | None:
        """The content of the run's controller FMU (None: the monolithic engines, or no such file)."""
        from orchestrator.controllers.choice import content_id

        given = self.scenario_values.get("cosim", {}).get("controller_fmu")
        return content_id(given, Path(self.base_dir), self.engine)

    def accepts(self, stored_fingerprint: str | None) -> bool:
        """True if a stored result with ``stored_fingerprint`` is this run's (the same
        fingerprint: results of other code, values or controller are computed again)."""
        return stored_fingerprint == self.fingerprint

    def _hash(self, extra: list[str]) -> str:
        from orchestrator.files import file_sha256
        from orchestrator.sweep.sent_files import named_files

        values = {s: dict(t) if isinstance(t, dict) else t for s, t in self.scenario_values.items()}
        # a file a scenario names counts by its content, wherever it lies (a worker's cache, a copy)
        for (section, key), path in named_files(values, Path(self.base_dir)).items():
            if path.is_file():
                values[section][key] = f"sha256:{file_sha256(path)}"
        for (section, key), default in NOT_IN_FINGERPRINT.items():
            if values.get(section, {}).get(key, default) == default:
                values.get(section, {}).pop(key, None)
        from orchestrator.code_version import code_digest

        # the code that computes the run counts: a result of other code is computed again
        text = json.dumps([values, self.engine, self.keep_timeseries, code_digest(), *extra], sort_keys=True, default=str)
        return hashlib.sha256(text.encode()).hexdigest()[:16]

    def scenario(self) -> Scenario:
        return Scenario.from_dict(self.scenario_values, name=self.scenario_name, base_dir=Path(self.base_dir))

    @property
    def expected_steps(self) -> int:
        """Time steps of the run (for ordering the work, longest first)."""
        run = self.scenario_values.get("run", {})
        length = float(run.get("run_length_m", 750.0))
        speed = float(run.get("speed_kmh", 300.0)) / 3.6
        return int(length / speed / float(run.get("time_step_s", 0.001)))


def split_key(key: str, where: str) -> tuple[str, str] | tuple[str, str, str]:
    """``"run.speed_kmh"`` -> ``("run", "speed_kmh")``; a name in a table of its own
    (``NESTED_KEYS``): ``"cosim.controller_parameters.k1"`` -> ``("cosim", "controller_parameters",
    "k1")``; or a ScenarioError naming ``key``."""
    parts = key.split(".")
    if len(parts) not in (2, 3) or parts[0] not in SCHEMA:
        raise ScenarioError(f"{where} key {key!r}: expected 'section.key' with a section in {list(SCHEMA)}")
    if parts[1] not in SCHEMA[parts[0]]:
        raise ScenarioError(f"{where} key {key!r}: unknown key {parts[1]!r} in [{parts[0]}]; allowed: {list(SCHEMA[parts[0]])}")
    nested = (parts[0], parts[1]) in NESTED_KEYS
    if nested != (len(parts) == 3) or (nested and not parts[2]):
        expected = f"'{parts[0]}.{parts[1]}.<name>'" if nested else f"'{parts[0]}.{parts[1]}'"
        raise ScenarioError(f"{where} key {key!r}: expected {expected}")
    return tuple(parts)  # type: ignore[return-value]


def _values_list(key: str, values: Any, where: str) -> list[Any]:
    if not isinstance(values, list) or not values:
        raise ScenarioError(f"{where} {key!r} = {values!r}: expected a non-empty list of values")
    if len({json.dumps(v) for v in values}) != len(values):
        raise ScenarioError(f"{where} {key!r} = {values!r}: the values repeat")
    return values


def parse_axes(grid: Any, zipped: Any) -> tuple[Axis, ...]:
    """The axes of ``[grid]`` (one per key) and ``[zip.<group>]`` (one per group)."""
    axes: list[Axis] = []
    if not isinstance(grid, dict):
        raise ScenarioError(f"[grid] must be a table of 'section.key' = [values], got {grid!r}")
    for key, values in grid.items():
        split_key(key, "[grid]")
        axes.append(Axis((key,), tuple((v,) for v in _values_list(key, values, "[grid]"))))
    if not isinstance(zipped, dict):
        raise ScenarioError(f"[zip] must hold named tables [zip.<group>], got {zipped!r}")
    for group, table in zipped.items():
        where = f"[zip.{group}]"
        if not isinstance(table, dict) or not table:
            raise ScenarioError(f"{where} must be a table of 'section.key' = [values], got {table!r}")
        columns = {}
        for key, values in table.items():
            split_key(key, where)
            columns[key] = _values_list(key, values, where)
        lengths = {k: len(v) for k, v in columns.items()}
        if len(set(lengths.values())) != 1:
            got = ", ".join(f"{k}: {n}" for k, n in lengths.items())
            raise ScenarioError(f"{where}: the lists must have the same length to be zipped, got lengths {got}")
        axes.append(Axis(tuple(columns), tuple(zip(*columns.values()))))
    keys = [k for a in axes for k in a.keys]
    repeated = sorted({k for k in keys if keys.count(k) > 1})
    if repeated:
        raise ScenarioError(f"sweep keys {repeated} appear on more than one axis ([grid] and [zip])")
    return tuple(axes)


def sweep_from_dict(data: dict[str, Any], name: str, base_dir: Path) -> Sweep:
    """Validate a parsed sweep file (``base_dir`` resolves the base scenario path)."""
    unknown = sorted(set(data) - SWEEP_KEYS)
    if unknown:
        raise ScenarioError(f"sweep {name!r}: unknown keys {unknown}; allowed: {sorted(SWEEP_KEYS)}")
    description = data.get("description", "")
    if not isinstance(description, str):
        raise ScenarioError(f"description = {description!r}: expected a string")
    base_path = data.get("base")
    if base_path is not None and not isinstance(base_path, str):
        raise ScenarioError(f"base = {base_path!r}: expected a path to a scenario TOML file")
    base = load_scenario(base_dir / base_path) if base_path else Scenario.from_dict({}, name=name, base_dir=base_dir)
    inline = data.get("scenario", {})
    if not isinstance(inline, dict) or not all(isinstance(t, dict) for t in inline.values()):
        raise ScenarioError(f"[scenario] must hold scenario sections such as [scenario.run], got {inline!r}")
    base = base.with_values(**inline) if inline else base
    base = base.renamed(name)
    engine = data.get("engine")
    if engine is not None and not isinstance(engine, str):
        raise ScenarioError(f"engine = {engine!r}: expected an engine name")
    keep = data.get("keep_timeseries", False)
    if not isinstance(keep, bool):
        raise ScenarioError(f"keep_timeseries = {keep!r}: expected true or false")
    bisect = data.get("bisect", {})
    if not isinstance(bisect, dict):
        raise ScenarioError(f"[bisect] must be a table, got {bisect!r}")
    axes = parse_axes(data.get("grid", {}), data.get("zip", {}))
    return Sweep(name, description, base, axes, engine, keep, bisect, base_dir / f"{name}.toml")


def sweep_from_grid(
    grid: dict[str, list[Any]],
    base: Scenario,
    name: str | None = None,
    zipped: dict[str, dict[str, list[Any]]] | None = None,
    engine: str | None = None,
    keep_timeseries: bool = False,
) -> Sweep:
    """A sweep without a file: ``grid`` and ``zipped`` as a sweep file's ``[grid]`` and
    ``[zip.<group>]`` (``{"run.speed_kmh": [100, 200]}``), over ``base``."""
    if not isinstance(base, Scenario):
        raise ScenarioError(f"base = {base!r}: expected a Scenario (maglev.load or maglev.Scenario)")
    name = name or base.name
    if not isinstance(keep_timeseries, bool):
        raise ScenarioError(f"keep_timeseries = {keep_timeseries!r}: expected true or false")
    axes = parse_axes(grid, zipped or {})
    return Sweep(name, base.description, base.renamed(name), axes, engine, keep_timeseries)


def load_sweep(path: str | Path) -> Sweep:
    """Read and validate a sweep TOML file (every run is validated by :func:`expand_runs`)."""
    path = Path(path)
    sweep = sweep_from_dict(read_toml(path, "sweep"), name=path.stem, base_dir=path.resolve().parent)
    return dataclasses.replace(sweep, path=path.resolve())


# --- the runs of a sweep ----------------------------------------------------------------------
def format_value(value: Any) -> str:
    """A short text of a parameter value for run ids (300.0 -> '300', 'linear' -> 'linear')."""
    if isinstance(value, float):
        return f"{value:g}"
    return str(value)


MAX_RUN_ID_CHARS = 120  # a run id is a folder name (at most 255 bytes on most file systems), with room to spare


def short_id(run_id: str) -> str:
    """``run_id`` as it is, or, longer than :data:`MAX_RUN_ID_CHARS`, its start and a hash of
    the whole (the same id always gives the same short one, so a sweep still resumes)."""
    if len(run_id) <= MAX_RUN_ID_CHARS:
        return run_id
    digest = hashlib.sha256(run_id.encode()).hexdigest()[:12]
    return f"{run_id[: MAX_RUN_ID_CHARS - len(digest) - 2]}__{digest}"


def run_id_of(parameters: dict[str, Any]) -> str:
    """A readable, file-safe run id: ``speed_kmh-300__em_model-linear`` (shortened, with a
    hash, when it would be too long a folder name: :func:`short_id`)."""
    text = "__".join(f"{key.split('.')[-1]}-{format_value(v)}" for key, v in parameters.items()) or "base"
    return short_id(re.sub(r"[^A-Za-z0-9._=-]", "_", text))


def grid_points(axes: Iterable[Axis]) -> Iterator[dict[str, Any]]:
    """Every combination of the axes, as ``{dotted key: value}`` (last axis varies fastest)."""
    axes = list(axes)
    for combo in itertools.product(*(a.values for a in axes)):
        point: dict[str, Any] = {}
        for axis, values in zip(axes, combo):
            point.update(zip(axis.keys, values))
        yield point


def sections_of(parameters: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """``{"run.speed_kmh": 300}`` -> ``{"run": {"speed_kmh": 300}}`` (and a controller parameter
    ``"cosim.controller_parameters.k1"`` into ``{"cosim": {"controller_parameters": {"k1": ...}}}``)."""
    sections: dict[str, dict[str, Any]] = {}
    for key, value in parameters.items():
        section, name, *inner = split_key(key, "sweep")
        if inner:  # "cosim.controller_parameters.k1" -> {"cosim": {"controller_parameters": {"k1": v}}}
            sections.setdefault(section, {}).setdefault(name, {})[inner[0]] = value
        else:
            sections.setdefault(section, {})[name] = value
    return sections


def make_spec(
    base: Scenario, parameters: dict[str, Any], engine: str, keep_timeseries: bool, run_id: str | None = None
) -> RunSpec:
    """The validated run of ``base`` with ``parameters``; a ScenarioError names the run."""
    from orchestrator.engines import check

    run_id = run_id or run_id_of(parameters)
    try:
        scenario = base.with_values(**sections_of(parameters))
        check(scenario, engine)  # e.g. a user's controller FMU for the monolithic engine
    except ScenarioError as exc:
        values = ", ".join(f"{k} = {v!r}" for k, v in parameters.items())
        raise ScenarioError(f"sweep {base.name!r}, run {run_id} ({values}): {exc}") from None
    return RunSpec(run_id, dict(parameters), scenario.to_dict(), base.name, str(base.base_dir), engine, keep_timeseries)


def refuse_unused_keys(name: str, keys: list[str], engine: str) -> None:
    """A monolithic engine refuses to vary a co-simulation setting (every run would be the same)."""
    if not engine.startswith("monolithic"):
        return
    unused = [k for k in keys if k.split(".")[0] == "cosim" and k.split(".")[1] in COSIM_ONLY_KEYS]
    if unused:
        raise ScenarioError(
            f"sweep {name!r}: {', '.join(unused)}: co-simulation settings; the {engine} engine does not use "
            "them (every run would be the same); allowed: engine = 'cosim', or no such key varied"
        )


def expand_runs(sweep: Sweep, engine: str) -> list[RunSpec]:
    """All runs of ``sweep`` with ``engine``, each validated. A sweep without axes is refused
    (one run of the base is ``maglev run``), and so is a grid over a co-simulation setting
    for a monolithic engine (every run would be the same)."""
    if not sweep.axes:
        raise ScenarioError(
            f"sweep {sweep.name!r}: no [grid] or [zip] keys, nothing to vary (it would be one run of the base scenario); "
            "allowed: at least one 'section.key' = [values] in [grid], e.g. \"run.speed_kmh\" = [100, 200] (one run: maglev run)"
        )
    refuse_unused_keys(sweep.name, sweep.parameter_keys, engine)
    specs = [make_spec(sweep.base, p, engine, sweep.keep_timeseries) for p in grid_points(sweep.axes)]
    ids = [s.run_id for s in specs]
    if len(set(ids)) != len(ids):
        raise ScenarioError(f"sweep {sweep.name!r}: run ids repeat: {sorted({i for i in ids if ids.count(i) > 1})}")
    return specs
