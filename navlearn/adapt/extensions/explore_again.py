"""Exploring again once a relearning stalls (``[explore_again]``).

Relearning's epsilon decays to 0 (``relearn_config``); a greedy policy that has stopped
changing short of RS_d would spend the rest of the budget on itself. Once epsilon has
decayed, ``after`` evaluations in a row without a new best start the exploration schedule
again, and again after as many more. Each restart begins a new round of the loop
(:meth:`~navlearn.adapt.loop.Relearning.start_round`), in which consolidation has its
attempts anew.

This module is the shortest complete extension: a section, and a rule that fills three
hooks (``epsilon``, ``evaluated``, ``summary``) and records its setting.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from navlearn.adapt.extension import Extension
from navlearn.settings import Section, setting

if TYPE_CHECKING:
    from navlearn.adapt.loop import Evaluation, Relearning


@dataclass(frozen=True)
class ExploreAgain(Section):
    """Start the exploration schedule again when a relearning stalls."""

    name = "explore_again"
    after: int = setting(10, min=1, max=10_000, flag="--explore-again")
    """evaluations in a row without a new best, once epsilon has decayed, that restart it"""


class ExploreAgainRule(Extension):
    def __init__(self, config: ExploreAgain) -> None:
        self.config = config
        self.round_start = 0  # the trial the current round started at
        self.stalled = 0  # evaluations without a new best since its epsilon decayed
        self.restarts: list[int] = []

    def prepare(self, loop: Relearning) -> None:
        loop.recorded["explore_again"] = self.config.after

    def epsilon(self, loop: Relearning, trial: int) -> float | None:
        return loop.learning.epsilon(trial - self.round_start)

    def evaluated(self, loop: Relearning, ev: Evaluation) -> bool:
        if ev.trials - self.round_start < loop.learning.epsilon_decay_trials:
            return False
        self.stalled = 0 if ev.improved else self.stalled + 1
        if self.stalled >= self.config.after:
            self.round_start, self.stalled = ev.trials, 0
            self.restarts.append(ev.trials)
            loop.start_round()
        return False

    def summary(self, loop: Relearning, keep_best: bool) -> dict[str, Any]:
        return {"explore_restarts": self.restarts}
