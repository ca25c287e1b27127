"""The paper's findings point by point: Section 3.1 (Figs. 7-9), Section 3.2 (Figs. 10-11,
conclusion 4) and the conclusions, each computed from the sweep results
(:mod:`findings_section3_1`, :mod:`findings_section3_2`, :mod:`findings_conclusions`)."""

from __future__ import annotations

from orchestrator.report.data import Studies
from orchestrator.report.findings_conclusions import conclusions
from orchestrator.report.findings_section3_1 import section3_1
from orchestrator.report.findings_section3_2 import section3_2
from orchestrator.report.verdicts import Finding


def paper_findings(studies: Studies) -> list[Finding]:
    """Every finding of Sections 3 and 4 of the paper, in the paper's order."""
    return section3_1(studies) + section3_2(studies) + conclusions(studies)
