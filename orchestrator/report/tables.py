"""Markdown tables whose cells never show raw Python values (None, nan, dicts)."""

from __future__ import annotations

import math
from typing import Any

Row = dict[str, Any]


def text_of(value: Any) -> str:
    """A value as a table cell shows it: '-' for missing or not finite, 3 significant digits."""
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "-"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, float):
        return f"{value:.3g}"
    if isinstance(value, dict):
        return ", ".join(f"{k}: {text_of(v)}" for k, v in value.items())
    if isinstance(value, (list, tuple)):
        return ", ".join(text_of(v) for v in value)
    return str(value)


def cell(value: Any) -> str:
    """Text safe inside a Markdown table cell."""
    return text_of(value).replace("|", "\\|").replace("\n", " ")


def table(rows: list[Row], columns: list[tuple[str, str]]) -> str:
    """A Markdown table of ``rows`` with ``columns`` = [(key, header), ...]."""
    head = "| " + " | ".join(label for _k, label in columns) + " |\n|" + "---|" * len(columns) + "\n"
    return head + "".join("| " + " | ".join(cell(r.get(k)) for k, _l in columns) + " |\n" for r in rows)


def counts_text(counts: dict[str, int]) -> str:
    """{'ok': 4, 'diverged': 1} -> '4 ok, 1 diverged'."""
    return ", ".join(f"{n} {what}" for what, n in counts.items()) or "none"
