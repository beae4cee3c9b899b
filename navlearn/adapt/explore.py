"""Relearning's exploration schedule, started again when a relearning stalls
(``RelearnConfig.explore_again``; docs/design.md, "Exploring again")."""

from __future__ import annotations

from dataclasses import dataclass, field

from navlearn.learn.learner import LearnConfig


@dataclass
class ExplorationRounds:
    """Epsilon by trial, in rounds: the first starts at trial 0; once epsilon has decayed,
    ``again`` evaluations in a row without a new best start the next (0: one round).
    Each round also has its own consolidation attempts: ``round_from`` is the number
    made before it."""

    learning: LearnConfig
    again: int = 0
    restarts: list[int] = field(default_factory=list)
    """the trials the schedule started again at"""
    round_from: int = 0
    _start: int = 0  # the trial the current round started at
    _stalled: int = 0  # evaluations without a new best since its epsilon decayed

    def epsilon(self, trial: int) -> float:
        """Epsilon for ``trial`` (trials counted from the relearning's start)."""
        return self.learning.epsilon(trial - self._start)

    def evaluated(self, trials: int, improved: bool, consolidations: int) -> None:
        """After the evaluation at ``trials``: whether it beat the best, and the
        consolidation attempts made so far. May start a new round at the next trial."""
        if not self.again or trials - self._start < self.learning.epsilon_decay_trials:
            return
        self._stalled = 0 if improved else self._stalled + 1
        if self._stalled >= self.again:
            self._start, self._stalled, self.round_from = trials, 0, consolidations
            self.restarts.append(trials)
