"""Scenario files: load, validate, and turn into model parameters.

A scenario is a TOML file with the sections ``[run]``, ``[vehicle]``, ``[guideway]``,
``[irregularity]`` and, for the co-simulation engine, ``[cosim]``. Every key is
optional and defaults to the paper's Fig. 7 case (Tables 1, 3 and 4). Units are in the
key names (mm, km/h, s). Unknown keys, wrong types and impossible values are rejected
with a :class:`ScenarioError` that names the key, the value and what is allowed.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from fmus.controller.maglev_controller_model import ControllerParams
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
NOMINAL_I0_PER_Z0 = 15.56 / 8.0  # A/mm: the paper keeps i0 proportional to z0 (Sec. 3.2)


class ScenarioError(ValueError):
    """A scenario file or value that cannot be run; the message says which key and why."""


# --- schema: section -> key -> (type, default, check, what is allowed) -----------------
Check = Callable[[Any], bool]


def _positive(v: Any) -> bool:
    return v > 0


def _nonneg(v: Any) -> bool:
    return v >= 0


SCHEMA: dict[str, dict[str, tuple[type | tuple[type, ...], Any, Check | None, str]]] = {
    "run": {
        "speed_kmh": (float, 300.0, _positive, "a speed > 0 km/h"),
        "run_length_m": (float, 750.0, _positive, "a distance > 0 m"),
        "time_step_s": (float, 0.001, lambda v: 0 < v <= 0.01, "a step in (0, 0.01] s"),
        "em_model": (str, "nonlinear", lambda v: v in EM_MODELS, f"one of {list(EM_MODELS)}"),
        "approach_m": (float, 3.0, _nonneg, "a distance >= 0 m from the front magnet to the first span"),
    },
    "vehicle": {
        "z0_mm": (float, 8.0, _positive, "a nominal gap > 0 mm"),
        "i0_a": (float, None, _positive, "a nominal current > 0 A (default: 15.56 A * z0/8 mm)"),
        "resistance_ohm": (float, 0.6, _positive, "a resistance > 0 Ohm"),
    },
    "guideway": {
        "deflection_ratio": (
            int,
            3000,
            lambda v: v in DEFLECTION_RATIO_TABLE,
            f"one of Table 4: {sorted(DEFLECTION_RATIO_TABLE)}",
        ),
        "mass_t_per_m": (float, None, _positive, "a mass per length > 0 t/m (overrides deflection_ratio)"),
        "first_frequency_hz": (float, None, _positive, "a frequency > 0 Hz (overrides deflection_ratio)"),
        "n_spans": (int, 30, lambda v: 1 <= v <= 10000, "a whole number of spans in 1..10000"),
        "n_modes": (int, 5, lambda v: 1 <= v <= 50, "a whole number of modes in 1..50"),
        "span_length_m": (float, 25.0, _positive, "a span length > 0 m"),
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
        "file": (str, None, None, "a CSV file with columns x_m and z_r_mm, relative to the scenario"),
        "scale": (float, 1.0, _nonneg, "an amplitude factor >= 0"),
        "fade_in_m": (float, 10.0, _nonneg, "a fade-in length >= 0 m"),
    },
    "cosim": {
        "macro_step_s": (float, 0.001, lambda v: 0 < v <= 0.01, "a macro step in (0, 0.01] s"),
        "scheme": (str, "gauss-seidel", lambda v: v in COSIM_SCHEMES, f"one of {list(COSIM_SCHEMES)}"),
        "controller_fmu": (
            str,
            None,
            None,
            "a path to a controller FMU, relative to the scenario, or 'pid' (the project's PID controller FMU)",
        ),
        "iterations": (int, 0, lambda v: 0 <= v <= 10, "a whole number of corrector passes in 0..10 (0 = none)"),
    },
}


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
    return value


@dataclass(frozen=True)
class Scenario:
    """A validated scenario. ``values[section][key]`` holds every key, defaults filled in."""

    values: dict[str, dict[str, Any]]
    name: str = "scenario"
    base_dir: Path = field(default_factory=Path.cwd)
    description: str = ""

    # --- construction -----------------------------------------------------------------
    @classmethod
    def from_dict(cls, data: dict[str, Any], name: str = "scenario", base_dir: Path | None = None) -> Scenario:
        data = dict(data)
        description = data.pop("description", "")
        if not isinstance(description, str):
            raise ScenarioError(f"description = {description!r}: expected a string")
        values: dict[str, dict[str, Any]] = {s: {k: spec[1] for k, spec in keys.items()} for s, keys in SCHEMA.items()}
        for section, table in data.items():
            if section not in SCHEMA:
                raise ScenarioError(f"unknown section [{section}]; allowed sections: {list(SCHEMA)} and 'description'")
            if not isinstance(table, dict):
                raise ScenarioError(f"[{section}] must be a table of keys, got {table!r}")
            for key, value in table.items():
                if key not in SCHEMA[section]:
                    raise ScenarioError(f"[{section}] unknown key {key!r} = {value!r}; allowed keys: {list(SCHEMA[section])}")
                values[section][key] = _coerce(section, key, value)
        scenario = cls(values=values, name=name, base_dir=base_dir or Path.cwd(), description=description)
        scenario._check_consistency()
        return scenario

    def with_values(self, **sections: dict[str, Any]) -> Scenario:
        """A copy with some keys changed, e.g. ``with_values(run={"em_model": "linear"})``."""
        data: dict[str, Any] = {s: dict(v) for s, v in self.values.items()}
        for section, table in sections.items():
            if section not in SCHEMA:
                raise ScenarioError(f"unknown section [{section}]")
            data[section].update(table)
        # drop Nones so that defaults that depend on other keys are re-derived
        clean = {s: {k: v for k, v in t.items() if v is not None} for s, t in data.items()}
        clean["description"] = self.description
        return Scenario.from_dict(clean, name=self.name, base_dir=self.base_dir)

    def _check_consistency(self) -> None:
        g, irr = self.values["guideway"], self.values["irregularity"]
        if g["monitor_span"] is not None and g["monitor_span"] > g["n_spans"]:
            raise ScenarioError(f"[guideway] monitor_span = {g['monitor_span']!r}: allowed: a span number in 1..{g['n_spans']}")
        if (g["mass_t_per_m"] is None) != (g["first_frequency_hz"] is None):
            raise ScenarioError("[guideway] mass_t_per_m and first_frequency_hz must be given together (or neither)")
        if irr["file"] is not None:
            path = self.resolve(irr["file"])
            if not path.is_file():
                raise ScenarioError(f"[irregularity] file = {irr['file']!r}: no such file ({path}); allowed: an existing CSV")
        irregularity = self.irregularity()
        if self.profile_name != "none" and irregularity.scale > 0:
            x_end = self.start_x_m + self.run_length_m + float(self.vehicle_params().matrices.magnet_x_m.max())
            if x_end > irregularity.end_m:
                raise ScenarioError(
                    f"[run] run_length_m = {self.run_length_m!r}: the front magnet reaches x = {x_end:.1f} m but the "
                    f"profile ends at {irregularity.end_m:.1f} m; allowed: a run that stays on the profile"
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
        return max(1, int(round(self.duration_s / self.time_step_s)))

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
        v = self.values["vehicle"]
        i0 = v["i0_a"] if v["i0_a"] is not None else NOMINAL_I0_PER_Z0 * v["z0_mm"]
        return VehicleParams(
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

    def controller_params(self) -> ControllerParams:
        return ControllerParams()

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

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {"description": self.description} if self.description else {}
        out.update({s: {k: v for k, v in t.items() if v is not None} for s, t in self.values.items()})
        return out


def read_toml(path: str | Path, what: str = "scenario") -> dict[str, Any]:
    """The tables of a TOML file; a missing or malformed file is a ScenarioError naming it."""
    path = Path(path)
    if not path.is_file():
        raise ScenarioError(f"{what} file {str(path)!r} does not exist")
    try:
        return tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{what} file {str(path)!r} is not valid TOML: {exc}") from None


def load_scenario(path: str | Path) -> Scenario:
    """Read and validate a scenario TOML file."""
    path = Path(path)
    return Scenario.from_dict(read_toml(path, "scenario"), name=path.stem, base_dir=path.resolve().parent)


def default_scenario() -> Scenario:
    return Scenario.from_dict({}, name="default")


__all__ = ["Scenario", "ScenarioError", "load_scenario", "default_scenario", "SCHEMA", "dataclasses"]
