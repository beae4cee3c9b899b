"""S_r from other failures when the paper's give none (``[fallback]``).

the method (docs/method.md) makes S_r from the states before P's collisions; where P fails a world only by
looping, it never collides and S_r would be empty. This rule makes S_r from the states
before those other failures (time-outs by default) instead. It acts where S_r is made
(:func:`navlearn.adapt.relearn.relearn_inputs`), before the loop starts.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass

from navlearn.adapt.monitor import collision_states
from navlearn.codes import FAILURES
from navlearn.settings import Section, setting


@dataclass(frozen=True)
class Fallback(Section):
    """S_r from other failures where those of relearn.s_r_from give none."""

    name = "fallback"
    on: tuple[str, ...] = setting(
        ("TIMEOUT",), choices=FAILURES, upper=True, nonempty=True, flag="--fallback-on"
    )
    """the failures whose last k states make S_r then"""


def failure_states(
    episodes: Sequence[object], k: int, outcomes: tuple[str, ...], fallback: Fallback | None
) -> tuple[Counter[int], tuple[str, ...]]:
    """S_r with counts from ``outcomes``, or from the fallback's where those give none;
    and the outcomes it was made from."""
    s_r = collision_states(episodes, k, outcomes)
    if not s_r and fallback is not None:
        return collision_states(episodes, k, fallback.on), fallback.on
    return s_r, outcomes
