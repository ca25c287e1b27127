"""Figures and findings of the paper's studies, regenerated from sweep results.

``maglev report [--sweeps DIR] [--out DIR] [--readme README.md]`` reads the grids written by
``maglev sweep`` (``DIR/<name>/sweep.csv`` and the kept time series) and the bisection studies
written by ``maglev stability`` on any scenario key (``DIR/<name>/stability.json`` and their
runs), draws

* ``fig7.png`` / ``fig8.png``: time histories, linear vs nonlinear;
* ``fig9.png``, ``fig10.png``, ``fig11.png``: the paper's speed sweeps;
* ``startup.png``: the start-up study (fade-in length of the irregularity);
* ``fig9_scale.png``: the critical roughness scale vs speed at ratio 2000;
* ``<name>.png`` for every other bisection study (e.g. the speed-onset maps over z0);

and writes ``report.md`` (the paper's findings point by point, each with our numbers under the
default stand-ins and under the condition that reproduces it, and a verdict computed with the
thresholds stated in it) and ``comparison.md`` (the README's paragraph on the comparison).

Modules, by what a newcomer looks for:

* reading results: ``data`` (grids, bisection studies, peak locations), ``startup`` (the
  start-up and critical-scale analysis: bands of roughness, Fig. 9's speed window);
* verdicts: ``verdicts`` (Finding, thresholds, reasons), ``findings_section3_1`` (Figs. 7-9),
  ``findings_section3_2`` (Figs. 10-11, conclusion 4), ``findings_conclusions``, ``findings``
  (all of them in the paper's order);
* figures: ``figures`` (the paper's grids), ``figures_bisection``;
* Markdown: ``tables``, ``sections_bisection``, ``markdown`` (``write_report``);
* ``command``: the CLI (``maglev report``).
"""

from __future__ import annotations

from orchestrator.report.command import add_report_parsers, cmd_report
from orchestrator.report.markdown import write_report

__all__ = ["add_report_parsers", "cmd_report", "write_report"]
