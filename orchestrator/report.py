"""Figures and findings of the paper's studies from sweep results (``maglev report``)."""

from __future__ import annotations

from typing import Any


def add_report_parsers(sub: Any) -> None:
    """Register ``maglev report``."""
