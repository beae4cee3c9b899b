"""Phase summaries: what a recorded phase did, as the frozen record its function returns.

:class:`PhaseSummary` is what every phase has; :class:`TrainingSummary` (``train``,
phase ``learning``) and :class:`ApplicationSummary` (``run``, phase ``application``) are
the two phases of :mod:`navlearn.learn.runs`; the relearning's is
:class:`navlearn.adapt.relearn_summary.RelearningSummary`. ``to_dict()`` gives the
summary as the dict a recording stores as its result (without ``output``) and ``--json``
prints, in field order; an :func:`~navlearn.jsonvalues.optional` field is left out of it
when absent. ``from_result`` reads one back from a finished recording's result.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from typing import Any, Self

from navlearn.jsonvalues import optional, present_fields


@dataclass(frozen=True, kw_only=True)
class PhaseSummary:
    """What every recorded phase reports first: where it wrote, which phase, which world."""

    output: str
    """the recording written (not part of the recording's own result)"""
    phase: str = field(init=False, default="")
    """the phase, as in the recording's metadata (a constant of each summary class)"""
    world: str
    """the world's name"""
    noise: dict[str, float]
    """the robot's noise in the run (``NoiseSpec.to_dict()``)"""

    def to_dict(self) -> dict[str, Any]:
        """The summary as a dict in field order, the absent optional fields left out."""
        return present_fields(self)

    def result(self) -> dict[str, Any]:
        """What the recording stores as its result: :meth:`to_dict` without ``output``."""
        return {k: v for k, v in self.to_dict().items() if k != "output"}

    @classmethod
    def from_result(cls, result: dict[str, Any], output: str) -> Self:
        """The summary of a finished recording at ``output`` from its ``result`` (what
        :meth:`result` gave when it was written, so that ``to_dict()`` is that again). Keys
        that are not fields are ignored, and a field the result lacks (a recording from
        before it existed) is None, so that a run folder of an older version resumes."""
        names = [f.name for f in fields(cls) if f.init and f.name != "output"]
        values: dict[str, Any] = {k: result.get(k) for k in names}
        return cls(output=output, **values)


@dataclass(frozen=True, kw_only=True)
class TrainingSummary(PhaseSummary):
    """A learning run (``runs.record_training``): Q-learning in one world, from Q = 0 or
    from a given policy, until the budget, the target rate or a stop."""

    phase: str = field(init=False, default="learning")
    seed: int
    trials: int
    episodes: int
    """complete episodes in the recording"""
    decisions: int
    """decisions in the recording (one per held action)"""
    success_rate: float
    """the share of the training episodes that reached the goal (exploring)"""
    greedy_success_rate: float | None
    """the last greedy evaluation's rate (None: no evaluation ran)"""
    curve: list[dict[str, Any]]
    """the greedy evaluations: ``{"trials", "success_rate"}`` each"""
    outcomes: dict[str, int]
    """episodes by outcome name"""
    wall_time: float
    """seconds"""
    interrupted: bool
    """stopped early (a signal); the recording holds the complete episodes"""


@dataclass(frozen=True, kw_only=True)
class ApplicationSummary(PhaseSummary):
    """A fixed policy P applied in a world (``runs.record_application``): greedy, no
    learning. Under the change monitor (``adapt``) the run ends once it has declared a
    change; ``change_detected`` and ``detected_at`` say what it found."""

    phase: str = field(init=False, default="application")
    seed: int
    policy: str
    """the policy file applied"""
    trials: int
    episodes: int
    """complete episodes in the recording"""
    decisions: int
    """decisions in the recording (one per held action)"""
    success_rate: float
    outcomes: dict[str, int]
    """episodes by outcome name"""
    wall_time: float
    """seconds"""
    interrupted: bool
    """stopped early (a signal); the recording holds the complete episodes"""
    noise_note: str | None
    """that the run's noise differs from that of the policy's recording (None: it does not)"""
    change_detected: bool | None = optional()
    """whether the change monitor declared a change; absent (None) when run without one"""
    detected_at: int | None = optional(with_field="change_detected")
    """the trial at which the monitor declared it (None: it did not); absent with
    ``change_detected``"""
