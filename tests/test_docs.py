"""The project's own docs: complete, current and checked against the code.

- No file of the repository cites the physics specification the project was started from
  (it is not in the repository): docs/equations.md carries every equation and parameter.
- Every value in the tables of docs/equations.md that name their place in the code equals
  the code's default, to the digits printed; Table 4 row by row.
- README speaks to a user: no internal issue numbers.
"""

from __future__ import annotations

import importlib.util
import math
import re
import subprocess
from pathlib import Path
from types import ModuleType
from typing import Any

import pytest

from fmus.controller.maglev_controller_model import ControllerParams
from fmus.controller_pid.maglev_pid_controller_model import PidParams
from fmus.guideway.maglev_guideway_model import DEFLECTION_RATIO_TABLE, PROFILE_DIR, ROUGHNESS_SCALES, GuidewayParams
from fmus.vehicle.maglev_vehicle_model import GRAVITY, MU0, VehicleParams
from orchestrator.scenario import SCHEMA

ROOT = Path(__file__).resolve().parents[1]
EQUATIONS = ROOT / "docs" / "equations.md"
SPEC_NAME = "MODEL" + ".md"  # spelled in two parts, so that this file does not cite it either
TEXT_SUFFIXES = {".py", ".md", ".c", ".h", ".toml", ".txt", ".cfg", ".ini", ".yml", ".yaml", ".json", ".csv"}


def repository_files() -> list[Path]:
    """The files of the repository: tracked or new, not ignored (build output, results, the venv)."""
    try:
        out = subprocess.run(
            ["git", "ls-files", "--cached", "--others", "--exclude-standard"],
            cwd=ROOT,
            capture_output=True,
            text=True,
            check=True,
            timeout=60,
        ).stdout
    except (OSError, subprocess.CalledProcessError):
        pytest.skip("not a git checkout")
    return [ROOT / line for line in out.splitlines() if line]


def test_no_file_cites_a_specification_outside_the_repository() -> None:
    citing = []
    for path in repository_files():
        if path.suffix not in TEXT_SUFFIXES or not path.is_file():
            continue
        text = path.read_text(encoding="utf-8", errors="replace")
        citing += [f"{path.relative_to(ROOT)}:{n}" for n, line in enumerate(text.splitlines(), 1) if SPEC_NAME in line]
    assert not citing, f"these lines cite {SPEC_NAME}, which the repository does not have (use docs/equations.md): {citing}"


# --- the parameter tables of docs/equations.md ------------------------------------------------
def markdown_tables(text: str) -> list[tuple[list[str], list[list[str]]]]:
    """Every table of a markdown text as ``(header, rows)``, cells stripped."""
    tables, block = [], []
    for line in [*text.splitlines(), ""]:
        if line.startswith("|"):
            block.append([cell.strip() for cell in line.strip().strip("|").split("|")])
            continue
        if len(block) >= 2 and set("".join(block[1])) <= set("-: "):
            tables.append((block[0], block[2:]))
        block = []
    return tables


def load_profile_generator() -> ModuleType:
    path = PROFILE_DIR / "make_kimm02_profile.py"
    spec = importlib.util.spec_from_file_location("make_kimm02_profile", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def code_value(reference: str) -> Any:
    """The code's value a table names: `` `[section] key` `` (a scenario default) or an
    expression over the model's parameter classes and constants (`` `VehicleParams.car_mass_kg` ``)."""
    scenario_key = re.fullmatch(r"\[(\w+)\] (\w+)", reference)
    if scenario_key:
        section, key = scenario_key.groups()
        return SCHEMA[section][key][1]
    names = {
        "VehicleParams": VehicleParams,
        "GuidewayParams": GuidewayParams,
        "ControllerParams": ControllerParams,
        "PidParams": PidParams,
        "ROUGHNESS_SCALES": ROUGHNESS_SCALES,
        "GRAVITY": GRAVITY,
        "MU0": MU0,
        "profile": load_profile_generator(),
    }
    return eval(reference, {"__builtins__": {}}, names)  # noqa: S307 - the expressions of our own doc


def matches_printed(printed: str, value: float) -> bool:
    """True when ``value`` rounds to the number as printed (``14138.66``, ``3.5347e6``, ``0.008``)."""
    mantissa = printed.lower().split("e")[0]
    decimals = len(mantissa.split(".")[1]) if "." in mantissa else 0
    exponent = int(printed.lower().split("e")[1]) if "e" in printed.lower() else 0
    half_unit = 0.5 * 10.0 ** (exponent - decimals)
    return abs(float(printed) - float(value)) <= half_unit * (1 + 1e-9)


def parameter_rows() -> list[tuple[str, str, str]]:
    """``(symbol, printed value, code reference)`` of every table with "value" and "in the code" columns."""
    rows = []
    for header, body in markdown_tables(EQUATIONS.read_text(encoding="utf-8")):
        if "value" in header and "in the code" in header:
            iv, ic = header.index("value"), header.index("in the code")
            rows += [(row[0], row[iv], row[ic].strip("`")) for row in body]
    return rows


def test_equations_doc_has_the_parameter_tables() -> None:
    symbols = {symbol for symbol, _, _ in parameter_rows()}
    expected_symbols = ("m_c", "I_c", "k_s", "N", "i0", "z0", "R", "F_m0", "L0", "a_j", "e_k", "L", "xi", "k1", "T4", "V3", "kp")
    for expected in expected_symbols:
        assert expected in symbols, f"docs/equations.md has no table row for {expected}"


@pytest.mark.parametrize("symbol, printed, reference", parameter_rows())
def test_equations_doc_values_are_the_code_defaults(symbol: str, printed: str, reference: str) -> None:
    value = code_value(reference)
    numbers = [p.strip() for p in printed.split(",")]
    values = list(value) if isinstance(value, (tuple, list)) else [value]
    assert len(numbers) == len(values), f"{symbol}: docs/equations.md gives {printed}, {reference} is {value!r}"
    for number, actual in zip(numbers, values):
        assert matches_printed(number, actual), f"{symbol}: docs/equations.md gives {printed}, {reference} is {value!r}"


def test_equations_doc_has_table_4_as_the_code() -> None:
    tables = markdown_tables(EQUATIONS.read_text(encoding="utf-8"))
    table = next((body for header, body in tables if header[0].startswith("deflection ratio")), None)
    assert table is not None, "docs/equations.md has no Table 4"
    documented = {int(row[0]): row[1:] for row in table}
    assert sorted(documented) == sorted(DEFLECTION_RATIO_TABLE)
    span_mm = GuidewayParams().span_length_m * 1e3
    for ratio, (deflection, mass, frequency) in documented.items():
        assert matches_printed(deflection, span_mm / ratio), (ratio, deflection)
        assert (float(mass), float(frequency)) == DEFLECTION_RATIO_TABLE[ratio], (ratio, mass, frequency)


def test_matches_printed_compares_to_the_printed_digits() -> None:
    assert matches_printed("14138.66", 14138.6625) and not matches_printed("14138.66", 14138.67)
    assert matches_printed("3.5347e6", 3534665.6) and not matches_printed("3.5347e6", 3534800.0)
    assert matches_printed("0.008", 0.008) and not matches_printed("0.008", 0.0086)
    assert math.isclose(float("1.2566e-6"), MU0, rel_tol=1e-4)


# --- README ------------------------------------------------------------------------------------
def test_readme_names_no_internal_issue_numbers() -> None:
    """A reader of README cannot look up our issue tracker: say what a target is instead."""
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    found = [m.group(0) for m in re.finditer(r"\bissues? \d+", text, flags=re.I)]
    assert not found, f"README.md names internal issues: {found}"
