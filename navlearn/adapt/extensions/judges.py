"""Each relearning judged in the earlier worlds too (``[judges]``; not the paper's
method, whose robot is in one world and judges P there only).

Every evaluation also evaluates the candidate in each earlier world, on the same
evaluation starts, against a floor: P's rate there before this world's first relearning,
less ``drop``. A candidate that keeps every floor ranks above one that does not (among
those, the higher rate here first; among the others, the smaller sum of shortfalls); the
relearning ends only on evaluations that reach RS_d and keep the floors. It runs the
simulators of worlds the robot has left: an oracle, an upper bound.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from navlearn.adapt.extension import Extension
from navlearn.learn.learner import evaluate
from navlearn.settings import Section, setting
from navlearn.sim.world import World

if TYPE_CHECKING:
    from navlearn.adapt.loop import Relearning


@dataclass(frozen=True)
class Judges(Section):
    """Judge each relearning in the earlier worlds (an oracle: their simulators)."""

    name = "judges"
    drop: float = setting(0.05, min=0.0, max=1.0, flag="--judge-drop")
    """a relearned policy keeps in each earlier world P's rate there less this much"""


class JudgesRule(Extension):
    def __init__(self, judged: list[tuple[World, float]]) -> None:
        self.judged = judged

    def prepare(self, loop: Relearning) -> None:
        loop.floors = [floor for _, floor in self.judged]
        loop.recorded["judges"] = [[w.name, floor] for w, floor in self.judged]

    def judge(self, loop: Relearning, actions: list[int]) -> list[float]:
        cfg = loop.judge_learning
        return [evaluate(actions, w, loop.spec, cfg).success_rate for w, _ in self.judged]

    def summary(self, loop: Relearning, keep_best: bool) -> dict[str, Any]:
        assert loop.best is not None
        rates = loop.best.judges if keep_best else loop.judge_rates
        return {
            "judges": [
                {"world": w.name, "floor": floor, "success_rate": r}
                for (w, floor), r in zip(self.judged, rates, strict=True)
            ]
        }
