"""``maglev report``: the command line front of the report."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from orchestrator.report.markdown import write_report


def cmd_report(args: Any) -> int:
    path = write_report(Path(args.sweeps), Path(args.out))
    print(f"report: {path} (figures beside it)")
    return 0


def add_report_parsers(sub: Any) -> None:
    """Register ``maglev report``."""
    report = sub.add_parser("report", help="figures (PNG) and findings (Markdown) of the paper's studies from sweep results")
    report.add_argument("--sweeps", default=str(Path("results") / "sweeps"), help="folder of the sweeps (default results/sweeps)")
    report.add_argument("--out", default=str(Path("results") / "report"), help="output folder (default results/report)")
    report.set_defaults(func=cmd_report)
