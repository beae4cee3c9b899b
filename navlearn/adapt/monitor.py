"""Environmental change adaptation, the pure parts (paper section 4, the method (docs/method.md)).

- :func:`desired_rate`: RS_d = RS_c + beta (RS_p - RS_c), paper equation (2).
- :func:`collision_states`: S_r, the states visited in the last k decisions before
  each collision, with their counts.
- :func:`unexperienced_states`: S_u, the states never experienced (no visit to any action).
- :class:`ChangeMonitor`: decides from the outcomes of recent trials that the world has
  changed (a Bernoulli CUSUM against RS_p).
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

K = 3  # decisions before a failure whose states join S_r (the paper's k)


def desired_rate(rs_p: float, rs_c: float, beta: float = 0.5) -> float:
    """RS_d = RS_c + beta (RS_p - RS_c) (paper eq. 2); beta is the adaptability rate."""
    if not 0.0 <= beta <= 1.0:
        raise ValueError(f"beta must lie in [0, 1], got {beta}")
    return rs_c + beta * (rs_p - rs_c)


def collision_states(
    episodes: Iterable[object], k: int = K, outcomes: tuple[str, ...] = ("COLLIDED",)
) -> Counter[int]:
    """S_r with counts: the states of the last ``k`` decisions of every episode that
    ended in one of ``outcomes`` (a collision, by default).

    Each episode needs ``outcome`` (a name or a ``codes.Outcome``) and ``states`` (the
    state of each decision), as :class:`navlearn.replay.reader.Episode` and
    :class:`navlearn.learn.learner.EpisodeResult` have.
    """
    if k < 1:
        raise ValueError(f"k must be at least 1, got {k}")
    counts: Counter[int] = Counter()
    for ep in episodes:
        outcome = ep.outcome  # type: ignore[attr-defined]
        if getattr(outcome, "name", outcome) in outcomes:
            tail = list(ep.states[-k:])  # type: ignore[attr-defined]
            counts.update(int(s) for s in dict.fromkeys(tail))  # a state once per collision
    return counts


ANGULAR_FEATURES = ("theta_min", "theta_max", "theta_mean")  # bins wrap around 360 degrees


def state_neighbours(states: Iterable[int], spec: Any, radius: int = 1) -> set[int]:
    """``states`` and the states around them in the quantised space: every state whose
    sonar-feature bins are each within ``radius`` bins of one of ``states`` (angles wrap
    around), with the same camera bin. The paper's S_r is "around states where the
    robot makes a collision"; this is "around" in the state space.
    """
    radices = spec.radices  # (image block, *sonar features), most significant first
    sonar = spec.sonar
    out: set[int] = set()
    for s in states:
        digits = []
        rest = int(s)
        for r in reversed(radices):
            digits.append(rest % r)
            rest //= r
        digits.reverse()
        combos = [[digits[0]]]
        for f, d, r in zip(sonar, digits[1:], radices[1:], strict=True):
            if f.feature in ANGULAR_FEATURES:
                near = {(d + o) % r for o in range(-radius, radius + 1)}
            else:
                near = {d + o for o in range(-radius, radius + 1) if 0 <= d + o < r}
            combos = [c + [x] for c in combos for x in sorted(near)]
        for c in combos:
            idx = 0
            for r, d in zip(radices, c, strict=True):
                idx = idx * r + d
            out.add(idx)
    return out


def unexperienced_states(visits: np.ndarray) -> np.ndarray:
    """S_u: the states (sorted indices) in which no action was ever taken."""
    return np.flatnonzero(np.asarray(visits).sum(axis=1) == 0)


@dataclass
class ChangeMonitor:
    """One-sided Bernoulli CUSUM: has the success rate fallen below RS_p?

    Each trial adds the log-likelihood ratio of its outcome under a dropped rate
    ``p1 = rs_p - drop`` against ``p0 = rs_p``; the statistic never goes below 0, and a
    change is declared when it reaches ``threshold``. With RS_p = 0.9, drop 0.2 and
    threshold 10, a fall to 60 % is declared after about 35 trials on average (95 % within
    61), and an unchanged world raises within 1,000 trials in 0.1-0.4 % of runs; a
    threshold of 5 halves the delay but raised in 35-40 % of unchanged runs
    (``docs/adaptation-measurements.md``).
    """

    rs_p: float
    drop: float = 0.2
    threshold: float = 10.0
    statistic: float = 0.0
    trials: int = 0
    alarm_at: int | None = None
    history: list[float] = field(default_factory=list)

    def __post_init__(self) -> None:
        p0 = min(max(self.rs_p, 1e-3), 1 - 1e-3)
        p1 = min(max(p0 - self.drop, 1e-3), p0 - 1e-6)
        self._win = math.log(p1 / p0)  # < 0: a success is evidence against a change
        self._loss = math.log((1 - p1) / (1 - p0))  # > 0

    def update(self, success: bool) -> bool:
        """Add one trial's outcome; True once a change has been declared."""
        self.trials += 1
        self.statistic = max(0.0, self.statistic + (self._win if success else self._loss))
        self.history.append(self.statistic)
        if self.alarm_at is None and self.statistic >= self.threshold:
            self.alarm_at = self.trials
        return self.alarm_at is not None

    @property
    def changed(self) -> bool:
        return self.alarm_at is not None


def simulate_monitor(
    rate: float, rs_p: float, trials: int, rng: np.random.Generator, **kw: Any
) -> int | None:
    """Trial at which a monitor raises on a Bernoulli(rate) stream, or None (for studies)."""
    mon = ChangeMonitor(rs_p, **kw)
    for ok in rng.random(trials) < rate:
        if mon.update(bool(ok)):
            return mon.alarm_at
    return None
