"""Figures and findings of the paper's studies, regenerated from sweep results.

``maglev report [--sweeps DIR] [--out DIR]`` reads the sweeps written by ``maglev sweep``
(``DIR/<name>/sweep.csv`` and the kept time series) and ``maglev stability``, draws

* ``fig7.png`` / ``fig8.png``: time histories, linear vs nonlinear (``results.plot_timeseries``);
* ``fig9.png``: max and RMS of air gap, car body acc., current, voltage vs speed, both
  deflection ratios and both magnet models, diverged runs marked;
* ``fig10.png``: DAF of midspan deflection and moment vs speed for each z0;
* ``fig11.png``: max and RMS vs speed for each z0;
* ``stability.png``: the first diverging speed per deflection ratio and z0;

and writes ``report.md``: each of the paper's findings, our numbers beside it and a verdict
computed from the data with the thresholds stated in the text (nothing is hard-coded).

Modules: ``data`` (reading sweep results), ``figures`` (the PNGs), ``findings`` (each finding
and its verdict), ``markdown`` (``report.md`` and ``write_report``), ``command`` (the CLI).
"""

from __future__ import annotations

from orchestrator.report.command import add_report_parsers, cmd_report
from orchestrator.report.markdown import write_report

__all__ = ["add_report_parsers", "cmd_report", "write_report"]
