"""Levitation controllers: which one a scenario runs, a user's own FMU end to end, and a scorecard.

* :mod:`~orchestrator.controllers.choice`: UTM-01, the PID or a user's FMU
  (``[cosim] controller_fmu``), its parameters (``[cosim.controller_parameters]``), checked;
  the equations of our two for the monolithic engine; the ``controller`` of a summary.
"""
