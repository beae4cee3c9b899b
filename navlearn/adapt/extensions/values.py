"""Values learned where the robot goes (``[values_everywhere]``; the method as amended (docs/method.md)).

The first reading of step 5 of the method (docs/method.md) updates Q only from transitions that start in S_r or
S_u, so a relearned state bootstraps from what its neighbours were worth in earlier
worlds. With this rule every transition updates Q (outside S_r and S_u only Q(s, P(s)),
as P's action is taken there), so those values become what P's actions are worth in
this world. The policy still changes only in S_r and S_u: the recording adds
``q_policy.npy`` (the learned Q there, P's own elsewhere), which is handed on, and
``policy_states.npy`` (the rows of it that were learned).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from navlearn.adapt.extension import Extension
from navlearn.settings import Section

if TYPE_CHECKING:
    from navlearn.adapt.loop import Relearning


@dataclass(frozen=True)
class ValuesEverywhere(Section):
    """Q-updates wherever the robot goes; the policy changes in S_r and S_u only."""

    name = "values_everywhere"


class ValuesEverywhereRule(Extension):
    def __init__(self, config: ValuesEverywhere) -> None:
        self.config = config

    def prepare(self, loop: Relearning) -> None:
        loop.update_outside = True
        loop.hands_on = "q_policy.npy"
        loop.recorded["values"] = "all"

    def attachments(self, loop: Relearning, keep_best: bool) -> dict[str, np.ndarray]:
        rows = sorted(loop.learnable)
        assert loop.best is not None
        handed = loop.best.states if keep_best else rows
        return {
            "q_policy.npy": loop.handed_q(rows),
            # the rows of the policy handed on that were learned (rebuild makes it from
            # the replayed Q and q_initial.npy)
            "policy_states.npy": np.array(handed, dtype=np.int64),
        }
