"""The start-up and critical-roughness studies, reduced to the numbers the findings need.

* ``startup`` (a sweep with kept time series): fade-in length x KIMM02/KIMM03 x magnet model;
  :func:`startup_points` pairs the linear and nonlinear run of each set-up.
* ``startup_scale``, ``startup_scale_z0``, ``fig8_scale``, ``fig9_scale`` (bisections of
  ``irregularity.scale`` with ``maglev stability``): the smallest roughness scale (x KIMM02)
  at which a model diverges; :func:`nonlinear_alone` is the band of scales in which the
  nonlinear model diverges and the linear one does not, :func:`speed_window` the band in
  which the nonlinear model diverges above a speed and not below it (Fig. 9's claim).

Every band is what the runs prove, under one assumption stated in the report: at a
fixed set-up a run that diverges at some scale also diverges at every larger scale. A case
"diverges" from its ``first_diverged`` scale on and is stable up to its ``last_stable`` one.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from orchestrator.report.data import EM, FADE, PROFILE, SPEED, BisectionStudy, Critical, Row, select

PAPER_VOLTAGE_RATIO = 1.33  # Fig. 7(h): nonlinear peak voltage / linear one
PAPER_PEAK_AT_M = 10.0  # ... "at the distance of 10 m", where the gap is smallest locally
RATIO_TOLERANCE = 0.15  # "about 1.33x": within +-15 % of it
LOCATION_TOLERANCE_M = 5.0  # "at ~10 m": within +-5 m; the local gap minimum within 5 m of the peak
AROUND_10M = (0.0, 20.0)  # Fig. 8: "diverges around 10 m": the divergence within the first 20 m
PAPER_SPEED_KMH = 300.0  # Fig. 9: ratio 2000 diverges "when the speed exceeds 300 km/h"
SHARP_FACTOR = 2.0  # a "sharp" drop: at least twice the median relative drop per km/h elsewhere


# --- the start-up grid ------------------------------------------------------------------------
@dataclass
class StartupPoint:
    """The linear and the nonlinear run of one start-up set-up (profile, fade-in length)."""

    profile: str
    fade_in_m: float
    linear: Row
    nonlinear: Row

    @property
    def voltage_ratio(self) -> float:
        """Nonlinear / linear peak voltage over the run."""
        return _ratio(self.nonlinear.get("voltage_dev_max_v"), self.linear.get("voltage_dev_max_v"))

    @property
    def both_ok(self) -> bool:
        return self.linear.get("status") == self.nonlinear.get("status") == "ok"

    def matches_paper(self) -> bool:
        """Fig. 7(h): about 1.33x, at ~10 m, next to a local minimum of the gap."""
        non = self.nonlinear
        at, gap_at = non.get("voltage_peak_at_m"), non.get("startup_airgap_at_m")
        if not self.both_ok or at is None or gap_at is None or not math.isfinite(self.voltage_ratio):
            return False
        return (
            abs(self.voltage_ratio / PAPER_VOLTAGE_RATIO - 1.0) <= RATIO_TOLERANCE
            and abs(at - PAPER_PEAK_AT_M) <= LOCATION_TOLERANCE_M
            and abs(gap_at - at) <= LOCATION_TOLERANCE_M
        )


def _ratio(a: Any, b: Any) -> float:
    if not isinstance(a, (int, float)) or not isinstance(b, (int, float)) or not b:
        return float("nan")
    return float(a) / float(b)


def startup_points(rows: list[Row] | None) -> list[StartupPoint]:
    """One point per (profile, fade-in length) with both magnet models, sorted."""
    points = []
    for profile in sorted({r[PROFILE] for r in rows or []}):
        for fade in sorted({float(r[FADE]) for r in rows or [] if r[PROFILE] == profile}):
            pair = {r[EM]: r for r in select(rows or [], irregularity__profile=profile, irregularity__fade_in_m=fade)}
            if "linear" in pair and "nonlinear" in pair:
                points.append(StartupPoint(profile, fade, pair["linear"], pair["nonlinear"]))
    return points


# --- bands of roughness scale ------------------------------------------------------------------
@dataclass(frozen=True)
class Band:
    """Scales ``low <= s <= high`` (x KIMM02) for which the runs prove a statement."""

    low: float
    high: float

    @property
    def width(self) -> float:
        """Relative width (high - low) / low."""
        return (self.high - self.low) / self.low if self.low else float("inf")

    def text(self, unit: str = "x KIMM02") -> str:
        return f"{self.low:.2f} to {self.high:.2f} {unit}" if self.high > self.low else f"{self.low:.2f} {unit}"


def stable_up_to(case: Critical, settings: dict[str, Any]) -> float | None:
    """The largest scale the case is known to be stable at (the scan's end for a stable case)."""
    if case.result == "stable":
        return float(case.last_stable if case.last_stable is not None else settings["high"])
    return case.last_stable


def nonlinear_alone(nonlinear: Critical | None, linear: Critical | None, settings: dict[str, Any]) -> Band | None:
    """The scales at which the nonlinear model diverges while the linear one does not."""
    if nonlinear is None or linear is None or nonlinear.result != "diverges" or nonlinear.first_diverged is None:
        return None
    linear_ok = stable_up_to(linear, settings)
    if linear_ok is None or linear_ok < nonlinear.first_diverged:
        return None
    return Band(nonlinear.first_diverged, linear_ok)


@dataclass
class SpeedWindow:
    """Fig. 9's claim at one fade-in length: the scales at which the nonlinear model diverges
    at every speed above ``PAPER_SPEED_KMH`` and at none up to it (``band``), and in addition
    the linear model at none (``band_with_linear``); the critical scale per speed."""

    fade_in_m: float
    nonlinear: dict[float, Critical]
    linear: dict[float, Critical]
    band: Band | None
    band_with_linear: Band | None
    drop_across: float | None  # relative drop of the nonlinear critical scale from the last speed <= 300 to the next
    median_drop_elsewhere: float | None  # median relative drop per km/h between other neighbouring speeds [1/(km/h)]
    drop_rate_across: float | None  # the drop across 300 km/h per km/h

    @property
    def sharp(self) -> bool:
        return (
            self.drop_rate_across is not None
            and self.median_drop_elsewhere is not None
            and self.drop_rate_across >= SHARP_FACTOR * max(self.median_drop_elsewhere, 0.0)
            and self.drop_rate_across > 0
        )


def speed_window(study: BisectionStudy, fade_in_m: float, threshold_kmh: float = PAPER_SPEED_KMH) -> SpeedWindow | None:
    """:class:`SpeedWindow` of a scale bisection over ``run.speed_kmh`` x ``run.em_model``."""
    settings = study.settings
    by_model: dict[str, dict[float, Critical]] = {"linear": {}, "nonlinear": {}}
    for case in study.cases:
        if _close(case.parameters.get(FADE, fade_in_m), fade_in_m) and case.parameters.get(EM) in by_model:
            by_model[case.parameters[EM]][float(case.parameters[SPEED])] = case
    non, lin = by_model["nonlinear"], by_model["linear"]
    above = [v for v in non if v > threshold_kmh]
    below = [v for v in non if v <= threshold_kmh]
    if not above or not below:
        return None
    band = band_with_linear = None
    if all(non[v].result == "diverges" for v in above):
        low = max(float(non[v].first_diverged) for v in above)  # type: ignore[arg-type]
        ok_below = [stable_up_to(non[v], settings) for v in below]
        if all(x is not None for x in ok_below):
            high = min(ok_below)  # type: ignore[type-var]
            band = Band(low, high) if high >= low else None
            linear_ok = [stable_up_to(c, settings) for c in lin.values()]
            if band and lin and all(x is not None for x in linear_ok):
                high_lin = min(high, *linear_ok)  # type: ignore[type-var]
                band_with_linear = Band(low, high_lin) if high_lin >= low else None
    drop, rate, elsewhere = _drops(non, threshold_kmh)
    return SpeedWindow(fade_in_m, non, lin, band, band_with_linear, drop, elsewhere, rate)


def _drops(cases: dict[float, Critical], threshold_kmh: float) -> tuple[float | None, float | None, float | None]:
    """(relative drop across the threshold, its rate per km/h, median rate elsewhere) of the
    critical scale; stable cases count at the scan's end, which understates their scale."""
    speeds = sorted(v for v, c in cases.items() if c.first_diverged is not None)
    pairs = list(zip(speeds, speeds[1:]))
    rates = {}
    for a, b in pairs:
        ca, cb = cases[a].first_diverged, cases[b].first_diverged
        rates[(a, b)] = (1.0 - cb / ca) / (b - a)  # type: ignore[operator]
    across = [(a, b) for a, b in pairs if a <= threshold_kmh < b]
    if not across:
        return None, None, None
    a, b = across[0]
    drop = 1.0 - cases[b].first_diverged / cases[a].first_diverged  # type: ignore[operator]
    others = [r for k, r in rates.items() if k != (a, b)]
    return drop, rates[(a, b)], (float(np.median(others)) if others else None)


def _close(a: Any, b: Any) -> bool:
    return isinstance(a, (int, float)) and isinstance(b, (int, float)) and math.isclose(float(a), float(b))


def critical_text(case: Critical | None, settings: dict[str, Any], digits: int = 2) -> str:
    """A short text of one case's critical value: '2.13', '> 4', '< 0.5', 'error'."""
    if case is None:
        return "-"
    if case.result == "diverges" and case.first_diverged is not None:
        return f"{case.first_diverged:.{digits}f}"
    if case.result == "stable":
        return f"> {float(settings['high']):g}"
    if case.result == "diverges at low":
        return f"<= {float(settings['low']):g}"
    return case.result
