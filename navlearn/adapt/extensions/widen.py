"""S_r widened by other failures, or by time-outs once the relearning is stuck
(``[widen]``).

The paper widens S_r by the states around the new failures of each batch; the loop
takes those of relearn.s_r_from (collisions). This rule widens by other outcomes too, and
once ``stuck`` evaluations in a row have not beaten the best so far, by every failure:
a relearning that does not move gets the states where P actually fails, the loops of
its time-outs and the ways out of the field (which a room's walls would have made
collisions).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from navlearn.adapt.extension import Extension
from navlearn.codes import FAILURES
from navlearn.settings import Section, setting

if TYPE_CHECKING:
    from navlearn.adapt.loop import Evaluation, Relearning


@dataclass(frozen=True)
class Widen(Section):
    """S_r widened by other failures, or by time-outs when stuck."""

    name = "widen"
    on: tuple[str, ...] = setting((), choices=FAILURES, upper=True, flag="--widen-on")
    """the failures of relearning episodes whose last k states widen S_r (empty: those of
    relearn.s_r_from)"""
    stuck: int = setting(0, min=0, max=10_000, flag="--widen-stuck")
    """after this many evaluations in a row without a new best, widen by every failure
    (time-outs and leaving the field too; 0: never)"""


class WidenRule(Extension):
    def __init__(self, config: Widen) -> None:
        self.config = config
        self.since_best = 0
        self.stuck_at: int | None = None

    def prepare(self, loop: Relearning) -> None:
        if self.config.on:
            loop.widen_on = self.config.on
        loop.recorded["widen_on"] = list(loop.widen_on)
        loop.recorded["widen_stuck"] = self.config.stuck

    def evaluated(self, loop: Relearning, ev: Evaluation) -> bool:
        self.since_best = 0 if ev.improved else self.since_best + 1
        stuck = self.config.stuck
        if stuck and self.stuck_at is None and self.since_best >= stuck:
            self.stuck_at = ev.trials
            loop.widen_on = (*loop.widen_on, *(f for f in FAILURES if f not in loop.widen_on))
        return False

    def summary(self, loop: Relearning, keep_best: bool) -> dict[str, Any]:
        return {"stuck_at": self.stuck_at}
