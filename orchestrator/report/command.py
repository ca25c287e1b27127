"""``maglev report``: the command line front of the report."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from orchestrator.report.markdown import COMPARISON_TITLE, ReportInputError, write_report

README_START = "<!-- maglev report: comparison start (generated from results/report/comparison.md) -->"
README_END = "<!-- maglev report: comparison end -->"


def update_readme(readme: Path, paragraph: str) -> None:
    """Replace the text between the README's comparison markers by ``paragraph``."""
    try:
        text = readme.read_text()
    except OSError as exc:
        raise ReportInputError(f"--readme {str(readme)!r}: cannot read it ({exc.strerror or exc})") from None
    if README_START not in text or README_END not in text or text.index(README_START) > text.index(README_END):
        raise ReportInputError(
            f"--readme {str(readme)!r}: no comparison markers; put the lines {README_START!r} and {README_END!r} "
            f"where the paragraph {COMPARISON_TITLE!r} goes"
        )
    head, rest = text.split(README_START, 1)
    _old, tail = rest.split(README_END, 1)
    readme.write_text(f"{head}{README_START}\n{paragraph.strip()}\n{README_END}{tail}")


def cmd_report(args: Any) -> int:
    sweeps = Path(args.sweeps)
    path = write_report(sweeps, Path(args.out))
    if not any(sweeps.glob("*/sweep.csv")) and not any(sweeps.glob("*/stability.json")):
        print(f"report: no sweep results in {sweeps} (run `maglev sweep` or `maglev stability` first): all 'no data'")
    print(f"report: {path} (figures beside it)")
    if getattr(args, "readme", None):
        update_readme(Path(args.readme), (path.parent / "comparison.md").read_text())
        print(f"report: the paragraph {COMPARISON_TITLE!r} of {args.readme} regenerated")
    return 0


def add_report_parsers(sub: Any) -> None:
    """Register ``maglev report``."""
    report = sub.add_parser("report", help="figures (PNG) and findings (Markdown) of the paper's studies from sweep results")
    report.add_argument("--sweeps", default=str(Path("results") / "sweeps"), help="folder of the sweeps (default results/sweeps)")
    report.add_argument("--out", default=str(Path("results") / "report"), help="output folder (default results/report)")
    report.add_argument(
        "--readme",
        metavar="README.md",
        help="also regenerate the paragraph between the comparison markers of this README from the findings",
    )
    report.set_defaults(func=cmd_report)
