"""The trial loop that learning, application and relearning share.

A phase is a stream of trials: :func:`run_trials` takes them one at a time from an
iterator of finished episodes (the phase's own: how it draws its starts, sets epsilon and
runs an episode, one by one or with the batched simulator), counts their outcomes and
decisions, asks ``should_stop`` before each, and calls two hooks: ``on_episode`` after
every trial and ``on_batch`` after every ``every`` trials and at the budget (where the
phases evaluate, widen S_r and decide to stop). Either hook ends the loop by returning
True; a KeyboardInterrupt ends it too, with the trials completed so far.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Protocol, TypeVar

import numpy as np

from navlearn.codes import Outcome
from navlearn.sim.world import World

Pose = tuple[float, float, float]


def outcome_counts() -> dict[str, int]:
    """Zero trials of each outcome, by name (REACHED, COLLIDED, TIMEOUT, OUT_OF_FIELD)."""
    return {o.name: 0 for o in Outcome if o != Outcome.NONE}


@dataclass
class TrialCounts:
    """What :func:`run_trials` ran."""

    outcomes: dict[str, int] = field(default_factory=outcome_counts)
    trials: int = 0
    decisions: int = 0
    interrupted: bool = False
    """stopped by ``should_stop`` or a KeyboardInterrupt"""
    ended: bool = False
    """ended by a hook (``on_episode`` or ``on_batch`` returned True)"""


class Finished(Protocol):
    """What an episode gives the loop: its outcome and its number of decisions."""

    outcome: Outcome
    decisions: int


E = TypeVar("E", bound=Finished)


def run_trials(
    episodes: Iterator[E],
    budget: int,
    *,
    should_stop: Callable[[], bool] | None = None,
    on_episode: Callable[[TrialCounts, E], bool] | None = None,
    every: int = 0,
    on_batch: Callable[[TrialCounts, list[E]], bool] | None = None,
) -> TrialCounts:
    """At most ``budget`` trials, each the next episode of ``episodes`` (drawn only once
    ``should_stop`` has been asked). ``on_episode(counts, episode)`` after each trial, then
    ``on_batch(counts, batch)`` with the episodes since the last call, after every
    ``every`` trials and at the budget (``counts``: the trials so far, this one included)."""
    counts = TrialCounts()
    batch: list[E] = []
    try:
        while counts.trials < budget:
            if should_stop is not None and should_stop():
                counts.interrupted = True
                break
            res = next(episodes, None)
            if res is None:
                break
            counts.outcomes[res.outcome.name] += 1
            counts.trials += 1
            counts.decisions += res.decisions
            if on_episode is not None and on_episode(counts, res):
                counts.ended = True
                break
            if on_batch is None:
                continue
            batch.append(res)
            if counts.trials % every == 0 or counts.trials == budget:
                ended = on_batch(counts, batch)
                batch = []
                if ended:
                    counts.ended = True
                    break
    except KeyboardInterrupt:
        counts.interrupted = True
    return counts


def free_start(world: World, rng: np.random.Generator) -> Pose:
    """A start-region draw, drawn again until it is clear of every obstacle."""
    pose = world.sample_start(rng)
    while not world.pose_is_free(pose[0], pose[1]):
        pose = world.sample_start(rng)
    return pose
