"""What a finding is, the words of its verdict and the thresholds every verdict uses."""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

# verdicts
REPRODUCED = "reproduced"  # with the default stand-ins
UNDER_CONDITION = "reproduced under a condition"  # only under the condition the finding names
PARTLY = "partly reproduced"
NOT_REPRODUCED = "not reproduced"
NO_DATA = "no data"
VERDICTS = (REPRODUCED, UNDER_CONDITION, PARTLY, NOT_REPRODUCED, NO_DATA)

# thresholds of the verdicts (stated in the report)
SMALL_DIFFERENCE = 0.10  # "little difference": relative difference below 10 %
INSENSITIVE_SPREAD = 0.05  # "insensitive": spread across z0 below 5 % of the mean
TREND_RANK = 0.7  # "grows/falls with": Spearman rank correlation beyond +-0.7
MAJORITY = 0.75  # "overall", "steadily": at least 75 % of the pairs
AMPLIFIED = 1.3  # "greatly amplified": nonlinear / linear peak at least 1.3

# the most likely reasons of a difference, one clause each (docs/studies.md explains them)
REASONS = {
    "roughness": "our irregularity is a synthetic stand-in for the measured KIMM profile",
    "controller": "our UTM-01 estimator matrix As is a reconstruction (Eq. 22a is scrambled in the source)",
    "geometry": "the magnet and bogie geometry is assumed (not in the paper)",
    "fade_in": "our profile fades in over 10 m, the paper's measured one starts at full height",
    "start_step": "the size of the start-up kick depends on how the measured profile begins, which we do not have",
    "resonance": "girder resonances (speed = f1 x span x k) make the DAF rise and fall",
}


def reasons(*keys: str) -> str:
    return "; ".join(REASONS[k] for k in keys)


@dataclass
class Finding:
    """One statement of the paper, our numbers beside it and the verdict."""

    ref: str  # where the paper says it: "Fig. 7", "Sec. 3.2", "Concl. 2"
    paper: str  # the paper's statement
    ours: str  # our numbers under the default stand-ins
    verdict: str  # one of VERDICTS
    condition: str = ""  # the condition under which we reproduce it (UNDER_CONDITION, PARTLY)
    ours_condition: str = ""  # our numbers under that condition (or further evidence)
    reason: str = ""  # the most likely reason where the default stand-ins do not reproduce it
    topic: str = ""  # a few words naming the finding (the README's summary), set by @topic

    def __post_init__(self) -> None:
        if self.verdict not in VERDICTS:
            raise ValueError(f"verdict {self.verdict!r}: allowed: {VERDICTS}")

    @property
    def verdict_line(self) -> str:
        """The one-line verdict: 'reproduced', 'reproduced under X', 'not reproduced (reason)'."""
        text = f"reproduced under {self.condition}" if self.verdict == UNDER_CONDITION and self.condition else self.verdict
        if self.reason and self.verdict != REPRODUCED:
            text += f" ({self.reason})"
        return text


def topic(words: str) -> Callable[[Callable[..., Finding]], Callable[..., Finding]]:
    """Decorate a finding function: its Finding gets ``topic = words``."""

    def decorate(fn: Callable[..., Finding]) -> Callable[..., Finding]:
        @functools.wraps(fn)
        def named(*args: Any, **kwargs: Any) -> Finding:
            finding = fn(*args, **kwargs)
            finding.topic = words
            return finding

        return named

    return decorate
