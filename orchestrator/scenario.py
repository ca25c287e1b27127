"""Scenario files: load, validate, and turn into model parameters.

A scenario is a TOML file with the sections ``[run]``, ``[vehicle]``, ``[guideway]``,
``[irregularity]`` and ``[cosim]`` (the co-simulation's settings, and the controller:
``controller_fmu`` and ``[cosim.controller_parameters]``, which the monolithic engine applies
too for UTM-01 and the PID; orchestrator/controllers/choice.py). Every key is
optional and defaults to the paper's Fig. 7 case (Tables 1, 3 and 4). Units are in the
key names (mm, km/h, s). Unknown keys, wrong types and impossible values are rejected
with a :class:`ScenarioError` that names the key, the value and what is allowed.
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from fmus.guideway.maglev_guideway_model import (
    DEFLECTION_RATIO_TABLE,
    ROUGHNESS_SCALES,
    GuidewayParams,
    Irregularity,
    read_profile_csv,
    standard_profile,
)
from fmus.vehicle.maglev_vehicle_model import EM_MODELS, VehicleParams

COSIM_SCHEMES = ("gauss-seidel", "jacobi", "jacobi-plain")  # coupling schemes of orchestrator.master
# which FMUs the co-simulation runs: "native" (compiled C, no Python inside), "python" (pythonfmu),
# "auto" (native where a C compiler can build them, else python; docs/native_fmus.md)
FMU_KINDS = ("auto", "native", "python")
NOMINAL_I0_PER_Z0 = 15.56 / 8.0  # A/mm: the paper keeps i0 proportional to z0 (Sec. 3.2)
MAX_SPEED_KMH = 1000.0  # far beyond any maglev (the record is 603 km/h); the paper's studies end at 700
MAX_RUN_LENGTH_M = 100_000.0  # 100 km; a run must also fit in memory (results.require_memory)
MIN_STEP_S = 1e-6  # [s] the smallest time step and macro step: 1000x finer than the default

# the scenarios shipped with the project (found wherever the user's current folder is)
SCENARIOS_DIR = Path(__file__).resolve().parents[1] / "scenarios"
DEFAULT_SCENARIO_FILE = SCENARIOS_DIR / "fig7_kimm02_300kmh.toml"


class ScenarioError(ValueError):
    """A scenario file or value that cannot be run; the message says which key and why."""


# --- schema: section -> key -> (type, default, check, what is allowed) -----------------
Check = Callable[[Any], bool]


def _positive(v: Any) -> bool:
    return v > 0


SCHEMA: dict[str, dict[str, tuple[type | tuple[type, ...], Any, Check | None, str]]] = {
    "run": {
        "speed_kmh": (
            float,
            300.0,
            lambda v: 0 < v <= MAX_SPEED_KMH,
            f"a speed in (0, {MAX_SPEED_KMH:g}] km/h (the fastest maglev ran 603 km/h)",
        ),
        "run_length_m": (float, 750.0, lambda v: 0 < v <= MAX_RUN_LENGTH_M, f"a distance in (0, {MAX_RUN_LENGTH_M:g}] m"),
        "time_step_s": (float, 0.001, lambda v: MIN_STEP_S <= v <= 0.01, f"a step in [{MIN_STEP_S:g}, 0.01] s"),
        "em_model": (str, "nonlinear", lambda v: v in EM_MODELS, f"one of {list(EM_MODELS)}"),
        "approach_m": (float, 3.0, lambda v: 0 <= v <= 1000, "a distance in [0, 1000] m from the front magnet to the first span"),
        "allow_beyond_guideway": (
            bool,
            False,
            None,
            "true or false; true lets the vehicle run past the last span and the end of the irregularity profile "
            "(rigid, smooth track there)",
        ),
    },
    "vehicle": {
        "z0_mm": (float, 8.0, lambda v: 0 < v <= 100, "a nominal gap in (0, 100] mm"),
        "i0_a": (
            float,
            None,
            lambda v: 0 < v <= 1000,
            "a nominal current in (0, 1000] A (default: 15.56 A * z0/8 mm, times sqrt(weight / empty weight) with a payload_kg)",
        ),
        "resistance_ohm": (float, 0.6, lambda v: 0 < v <= 1000, "a resistance in (0, 1000] Ohm"),
        "payload_kg": (
            float,
            0.0,
            lambda v: 0 <= v <= 100_000,
            "an added mass in [0, 100000] kg on the car body (passengers, freight), spread like the car body's own mass",
        ),
    },
    "guideway": {
        "deflection_ratio": (
            int,
            3000,
            lambda v: v in DEFLECTION_RATIO_TABLE,
            f"one of Table 4: {sorted(DEFLECTION_RATIO_TABLE)}",
        ),
        "mass_t_per_m": (
            float,
            None,
            lambda v: 0 < v <= 1000,
            "a mass per length in (0, 1000] t/m (instead of deflection_ratio)",
        ),
        "first_frequency_hz": (float, None, lambda v: 0 < v <= 1000, "a frequency in (0, 1000] Hz (instead of deflection_ratio)"),
        "n_spans": (int, 30, lambda v: 1 <= v <= 10000, "a whole number of spans in 1..10000"),
        "n_modes": (int, 5, lambda v: 1 <= v <= 50, "a whole number of modes in 1..50"),
        "span_length_m": (float, 25.0, lambda v: 1 <= v <= 1000, "a span length in [1, 1000] m"),
        "damping_ratio": (float, 0.02, lambda v: 0 <= v < 1, "a damping ratio in [0, 1)"),
        "monitor_span": (int, None, _positive, "a span number in 1..n_spans (default: the middle one)"),
        "rigid": (bool, False, None, "true or false"),
    },
    "irregularity": {
        "profile": (
            str,
            "KIMM02",
            lambda v: v.upper() in {*ROUGHNESS_SCALES, "NONE"},
            f"one of {sorted(ROUGHNESS_SCALES)} or 'none'",
        ),
        "file": (str, None, None, "a CSV file with columns x_m and z_r_mm, relative to the scenario (instead of profile)"),
        "scale": (float, 1.0, lambda v: 0 <= v <= 100, "an amplitude factor in [0, 100]"),
        "fade_in_m": (float, 10.0, lambda v: 0 <= v <= MAX_RUN_LENGTH_M, f"a fade-in length in [0, {MAX_RUN_LENGTH_M:g}] m"),
    },
    "cosim": {
        "macro_step_s": (float, 0.001, lambda v: MIN_STEP_S <= v <= 0.01, f"a macro step in [{MIN_STEP_S:g}, 0.01] s"),
        "scheme": (str, "gauss-seidel", lambda v: v in COSIM_SCHEMES, f"one of {list(COSIM_SCHEMES)}"),
        "controller_fmu": (
            str,
            None,
            None,
            "a path to a controller FMU, relative to the scenario, or 'pid' (the project's PID controller FMU)",
        ),
        "iterations": (int, 0, lambda v: 0 <= v <= 10, "a whole number of corrector passes in 0..10 (0 = none)"),
        "fmus": (str, "auto", lambda v: v in FMU_KINDS, f"one of {list(FMU_KINDS)} (which of our FMUs the co-simulation runs)"),
        "controller_parameters": (
            dict,
            None,
            lambda v: all(isinstance(k, str) and isinstance(x, (bool, int, float, str)) for k, x in v.items()),
            "a table of the controller's parameters, name = value (a number, true/false or a string), "
            "e.g. [cosim.controller_parameters] k1 = 40.0",
        ),
    },
}
NESTED_KEYS = {("cosim", "controller_parameters")}  # tables of their own: merged name by name by with_values


def _coerce(section: str, key: str, value: Any) -> Any:
    typ, _default, check, allowed = SCHEMA[section][key]
    where = f"[{section}] {key} = {value!r}"
    if typ is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ScenarioError(f"{where}: expected a number; allowed: {allowed}")
        value = float(value)
        if not math.isfinite(value):
            raise ScenarioError(f"{where}: not a finite number; allowed: {allowed}")
    elif typ is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ScenarioError(f"{where}: expected a whole number; allowed: {allowed}")
    elif not isinstance(value, typ):
        raise ScenarioError(f"{where}: expected {typ.__name__}; allowed: {allowed}")  # type: ignore[union-attr]
    if check is not None and not check(value):
        raise ScenarioError(f"{where}: not allowed; allowed: {allowed}")
    return dict(value) if isinstance(value, dict) else value


# keys that describe the same thing another way: giving both is refused, naming both
CONFLICTS = (
    (("irregularity", "file"), ("irregularity", "profile")),
    (("guideway", "deflection_ratio"), ("guideway", "mass_t_per_m")),
    (("guideway", "deflection_ratio"), ("guideway", "first_frequency_hz")),
)


def _validated(sections: dict[str, Any]) -> tuple[dict[str, dict[str, Any]], frozenset[str]]:
    """``(values with defaults filled in, the "section.key"s given)``; a key given as None
    is not given (its default applies)."""
    values: dict[str, dict[str, Any]] = {s: {k: spec[1] for k, spec in keys.items()} for s, keys in SCHEMA.items()}
    given: set[str] = set()
    for section, table in sections.items():
        if section not in SCHEMA:
            raise ScenarioError(f"unknown section [{section}]; allowed sections: {list(SCHEMA)} and 'description'")
        if table is None:
            continue
        if not isinstance(table, dict):
            raise ScenarioError(f"[{section}] must be a table of keys, got {table!r}")
        for key, value in table.items():
            if key not in SCHEMA[section]:
                raise ScenarioError(f"[{section}] unknown key {key!r} = {value!r}; allowed keys: {list(SCHEMA[section])}")
            if value is None:  # None = not given (the default applies)
                continue
            values[section][key] = _coerce(section, key, value)
            given.add(f"{section}.{key}")
    for (s1, k1), (s2, k2) in CONFLICTS:
        if f"{s1}.{k1}" in given and f"{s2}.{k2}" in given:
            raise ScenarioError(
                f"[{s1}] {k1} = {values[s1][k1]!r} and [{s2}] {k2} = {values[s2][k2]!r} conflict: they set the same "
                f"thing two ways; allowed: one of them"
            )
    return values, frozenset(given)


@dataclass(frozen=True, init=False, repr=False)
class Scenario:
    """A validated scenario. ``values[section][key]`` holds every key, defaults filled in.

    Made from keyword sections, each a dict of keys (the same as a scenario file's tables)::

        Scenario(run={"speed_kmh": 400.0, "run_length_m": 100.0}, guideway={"n_spans": 5})

    or from a file with :func:`load_scenario`. ``base_dir`` resolves relative paths in the
    scenario (a profile ``file``, a ``controller_fmu``); default: the current folder.
    Any bad key or value raises a :class:`ScenarioError` that names it.
    """

    values: dict[str, dict[str, Any]]
    name: str
    base_dir: Path
    description: str
    given: frozenset[str] = field(compare=False)  # the "section.key"s given explicitly (the rest are defaults)

    def __init__(
        self, name: str = "scenario", *, description: str = "", base_dir: Path | str | None = None, **sections: Any
    ) -> None:
        if not isinstance(description, str):
            raise ScenarioError(f"description = {description!r}: expected a string")
        values, given = _validated(sections)
        self._set(values, name, Path(base_dir) if base_dir is not None else Path.cwd(), description, given)
        self._check_consistency()

    def _set(self, values: dict, name: str, base_dir: Path, description: str, given: frozenset[str]) -> None:
        for attr, value in (("values", values), ("name", name), ("base_dir", base_dir), ("description", description)):
            object.__setattr__(self, attr, value)
        object.__setattr__(self, "given", given)

    # --- construction -----------------------------------------------------------------
    @classmethod
    def from_dict(cls, data: dict[str, Any], name: str = "scenario", base_dir: Path | None = None) -> Scenario:
        """A scenario from the tables of a scenario file (``{"run": {...}, ...}``, and ``description``)."""
        return cls(name=name, base_dir=base_dir, **data)

    def with_values(self, **sections: dict[str, Any]) -> Scenario:
        """A copy with some keys changed, e.g. ``with_values(run={"em_model": "linear"})``;
        a key set to None goes back to its default."""
        data = self.to_dict(explicit=True)
        for section, table in sections.items():
            if section not in SCHEMA:
                raise ScenarioError(f"unknown section [{section}]; allowed sections: {list(SCHEMA)}")
            if not isinstance(table, dict):
                raise ScenarioError(f"[{section}] must be a dict of keys, got {table!r}")
            table = dict(table)
            for key in [k for s, k in NESTED_KEYS if s == section and isinstance(table.get(k), dict)]:
                # name by name: a sweep of k1 keeps the k2 of its base; a name set to None is dropped
                merged = {**(data.get(section, {}).get(key) or {}), **table[key]}
                table[key] = {k: v for k, v in merged.items() if v is not None} or None
            data.setdefault(section, {}).update(table)
        return Scenario.from_dict(data, name=self.name, base_dir=self.base_dir)

    def renamed(self, name: str) -> Scenario:
        """The same scenario under another name (the name of its output folder)."""
        copy = object.__new__(Scenario)
        copy._set(self.values, name, self.base_dir, self.description, self.given)
        return copy

    def __repr__(self) -> str:
        explicit = self.to_dict(explicit=True)
        explicit.pop("description", None)
        args = ", ".join(f"{s}={t!r}" for s, t in explicit.items())
        return f"Scenario({self.name!r}{', ' if args else ''}{args})"

    def _check_consistency(self) -> None:
        from orchestrator.controllers.choice import check_parameters

        check_parameters(self)  # [cosim.controller_parameters] against the controller's parameters
        run, g, irr = self.values["run"], self.values["guideway"], self.values["irregularity"]
        if g["monitor_span"] is not None and g["monitor_span"] > g["n_spans"]:
            raise ScenarioError(f"[guideway] monitor_span = {g['monitor_span']!r}: allowed: a span number in 1..{g['n_spans']}")
        if (g["mass_t_per_m"] is None) != (g["first_frequency_hz"] is None):
            raise ScenarioError("[guideway] mass_t_per_m and first_frequency_hz must be given together (or neither)")
        step = max(self.time_step_s, self.values["cosim"]["macro_step_s"])
        if self.run_length_m < self.speed_m_s * step:
            raise ScenarioError(
                f"[run] run_length_m = {self.run_length_m!r}: shorter than one step ({step:g} s) at "
                f"{run['speed_kmh']:g} km/h ({self.speed_m_s * step:.3g} m); allowed: a run of at least one step"
            )
        if irr["file"] is not None:
            path = self.resolve(irr["file"])
            if path.is_dir():
                raise ScenarioError(f"[irregularity] file = {irr['file']!r}: is a folder ({path}); allowed: a CSV file")
            if not path.is_file():
                raise ScenarioError(f"[irregularity] file = {irr['file']!r}: no such file ({path}); allowed: an existing CSV")
        if run["allow_beyond_guideway"]:
            return
        x_end = self.start_x_m + self.run_length_m + float(self.vehicle_params().matrices.magnet_x_m.max())
        guideway_end = g["n_spans"] * g["span_length_m"]
        if not g["rigid"] and x_end > guideway_end + 1e-9:
            spans = f"{g['n_spans']} span{'s' if g['n_spans'] > 1 else ''} of {g['span_length_m']:g} m"
            raise ScenarioError(
                f"[run] run_length_m = {self.run_length_m!r}: the front magnet reaches x = {x_end:.1f} m but the "
                f"guideway ends at {guideway_end:.1f} m ({spans}); allowed: a run that stays on the guideway "
                f"(run_length_m <= {guideway_end + run['approach_m']:.1f}), more spans, or [run] allow_beyond_guideway = true"
            )
        irregularity = self.irregularity()
        if self.profile_name != "none" and irregularity.scale > 0 and x_end > irregularity.end_m:
            raise ScenarioError(
                f"[run] run_length_m = {self.run_length_m!r}: the front magnet reaches x = {x_end:.1f} m but the "
                f"profile ends at {irregularity.end_m:.1f} m; allowed: a run that stays on the profile, "
                "or [run] allow_beyond_guideway = true"
            )

    def resolve(self, path: str) -> Path:
        p = Path(path)
        return p if p.is_absolute() else (self.base_dir / p)

    # --- derived quantities -------------------------------------------------------------
    @property
    def speed_m_s(self) -> float:
        return self.values["run"]["speed_kmh"] / 3.6

    @property
    def run_length_m(self) -> float:
        return self.values["run"]["run_length_m"]

    @property
    def time_step_s(self) -> float:
        return self.values["run"]["time_step_s"]

    @property
    def duration_s(self) -> float:
        return self.run_length_m / self.speed_m_s

    @property
    def n_steps(self) -> int:
        return self.steps_of(self.time_step_s)

    def steps_of(self, step_s: float) -> int:
        """How many fixed steps of ``step_s`` [s] make the run (at least one)."""
        return max(1, int(round(self.duration_s / step_s)))

    @property
    def em_model(self) -> str:
        return self.values["run"]["em_model"]

    @property
    def start_x_m(self) -> float:
        """Initial car-centre position [m]: front magnet ``approach_m`` before the first span."""
        return -self.values["run"]["approach_m"] - float(self.vehicle_params().matrices.magnet_x_m.max())

    @property
    def profile_name(self) -> str:
        irr = self.values["irregularity"]
        return "file" if irr["file"] is not None else irr["profile"].lower()

    def vehicle_params(self) -> VehicleParams:
        """The vehicle of Table 3 with this scenario's gap, current, resistance, magnet law and
        payload. A payload adds to the car body's mass and, with the same radius of gyration, to
        its pitch inertia. The static magnet force F_m0 follows from equilibrium (docs/equations.md), and
        the default i0 grows with the square root of the weight: the same magnets
        (``F = K (i/z)^2`` with K fixed) need that current to carry it at the same gap."""
        v = self.values["vehicle"]
        empty = VehicleParams()
        car = empty.car_mass_kg + v["payload_kg"]
        weight_ratio = (car + 4 * empty.bogie_mass_kg) / (empty.car_mass_kg + 4 * empty.bogie_mass_kg)
        i0 = v["i0_a"] if v["i0_a"] is not None else NOMINAL_I0_PER_Z0 * v["z0_mm"] * math.sqrt(weight_ratio)
        return VehicleParams(
            car_mass_kg=car,
            car_pitch_inertia_kgm2=empty.car_pitch_inertia_kgm2 * car / empty.car_mass_kg,
            nominal_gap_m=v["z0_mm"] * 1e-3,
            nominal_current_a=i0,
            resistance_ohm=v["resistance_ohm"],
            em_model=self.em_model,
        )

    def guideway_params(self) -> GuidewayParams:
        g = self.values["guideway"]
        monitor = (g["monitor_span"] - 1) if g["monitor_span"] is not None else g["n_spans"] // 2
        common = dict(
            span_length_m=g["span_length_m"],
            n_spans=g["n_spans"],
            n_modes=g["n_modes"],
            damping_ratio=g["damping_ratio"],
            rigid=g["rigid"],
            monitor_span=monitor,
        )
        if g["mass_t_per_m"] is not None:
            return GuidewayParams(
                mass_per_length_kg_m=g["mass_t_per_m"] * 1000.0, first_frequency_hz=g["first_frequency_hz"], **common
            )
        return GuidewayParams.from_deflection_ratio(g["deflection_ratio"], **common)

    def irregularity_samples(self) -> tuple[np.ndarray, np.ndarray, float]:
        """``(x [m], z_r [m], scale)`` of the profile (scale includes the KIMM factor)."""
        irr = self.values["irregularity"]
        if irr["file"] is not None:
            try:
                x, z = read_profile_csv(self.resolve(irr["file"]))
            except ValueError as exc:
                raise ScenarioError(f"[irregularity] file = {irr['file']!r}: {exc}") from None
            return x, z, irr["scale"]
        if irr["profile"].lower() == "none":
            return np.array([0.0, 1.0, 2.0, 3.0]), np.zeros(4), 0.0
        x, z, kimm_scale = standard_profile(irr["profile"])
        return x, z, kimm_scale * irr["scale"]

    def irregularity(self) -> Irregularity:
        x, z, scale = self.irregularity_samples()
        return Irregularity(x, z, scale=scale, fade_in_m=self.values["irregularity"]["fade_in_m"])

    def to_dict(self, explicit: bool = False) -> dict[str, Any]:
        """The scenario as the tables of a scenario file: every key with a value (defaults
        included; not the one of two conflicting keys that was not given), or with
        ``explicit`` only the keys given. ``Scenario.from_dict(s.to_dict())`` equals ``s``."""
        out: dict[str, Any] = {"description": self.description} if self.description else {}
        unused = {b if f"{a[0]}.{a[1]}" in self.given else a for a, b in CONFLICTS}
        unused = {f"{s}.{k}" for s, k in unused}
        for section, table in self.values.items():
            keys = {
                k: v
                for k, v in table.items()
                if v is not None and f"{section}.{k}" not in unused and (not explicit or f"{section}.{k}" in self.given)
            }
            if keys or not explicit:
                out[section] = keys
        return out


def read_toml(path: str | Path, what: str = "scenario") -> dict[str, Any]:
    """The tables of a TOML file; a missing or malformed file is a ScenarioError naming it."""
    path = Path(path)
    if path.is_dir():
        raise ScenarioError(f"{what} file {str(path)!r} is a folder; allowed: a {what} TOML file")
    if not path.is_file():
        raise ScenarioError(f"{what} file {str(path)!r} does not exist")
    try:
        return tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{what} file {str(path)!r} is not valid TOML: {exc}") from None
    except UnicodeDecodeError:
        raise ScenarioError(f"{what} file {str(path)!r} is not a text file") from None
    except OSError as exc:
        raise ScenarioError(f"{what} file {str(path)!r} cannot be read: {exc.strerror or exc}") from None


def load_scenario(path: str | Path) -> Scenario:
    """Read and validate a scenario TOML file."""
    path = Path(path)
    return Scenario.from_dict(read_toml(path, "scenario"), name=path.stem, base_dir=path.resolve().parent)


def default_scenario() -> Scenario:
    return Scenario.from_dict({}, name="default")


__all__ = ["Scenario", "ScenarioError", "load_scenario", "default_scenario", "SCHEMA", "DEFAULT_SCENARIO_FILE"]
