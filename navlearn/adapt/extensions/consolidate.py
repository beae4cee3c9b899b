"""Consolidation (``[consolidate]``, with ``[judges]`` and ``[values_everywhere]``; not
the paper's method).

A relearned candidate that reaches RS_d in its world but misses an earlier world's floor
gives P's action back to a few of its relearned states, those the earlier worlds fail
through, while RS_d holds (:func:`consolidate_policy`). It is tried at evaluations that
reach RS_d, rank above every earlier attempt's start and miss a floor, at most
``attempts`` times a round, and once more on the last candidate when the budget runs out.
A result that ranks above the best so far becomes it (``policy_states.npy`` without the
states given back); one that reaches RS_d and keeps the floors ends the relearning.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from navlearn.adapt.extension import Extension
from navlearn.adapt.loop import Candidate, floors_kept, judged_rank
from navlearn.learn.learner import LearnConfig, evaluation_visits
from navlearn.settings import Section, setting
from navlearn.sim.world import World

if TYPE_CHECKING:
    from navlearn.adapt.loop import Evaluation, Relearning
    from navlearn.learn.loop import TrialCounts


@dataclass(frozen=True)
class Consolidate(Section):
    """Give P's action back where a relearned policy breaks an earlier world."""

    name = "consolidate"
    attempts: int = setting(3, min=1, max=100)
    """attempts per round of the relearning (one more when its budget runs out)"""
    block: int = setting(3, min=1, max=1000)
    """states given back P's action at a time"""
    evaluations: int = setting(240, min=1, max=100_000)
    """batched evaluations (one world each) per attempt at most"""


@dataclass(frozen=True)
class Consolidation:
    """A candidate policy with some of its relearned states given back P's action."""

    reverted: tuple[int, ...]
    """the states given back P's action, in the order they were"""
    rate: float
    """its rate in the world relearned"""
    judges: tuple[float, ...]
    """its rate in each judge's world"""
    blocks: int
    """blocks of states given back"""
    evaluations: int
    """batched evaluations it took (one world each)"""

    def rank(self, floors: Sequence[float]) -> tuple:
        return judged_rank(self.rate, list(self.judges), list(floors))


def consolidate_policy(
    policy: Sequence[int],
    candidate: Sequence[int],
    world: World,
    judges: Sequence[tuple[World, float]],
    rs_d: float,
    spec: Any,
    config: LearnConfig,
    *,
    block: int = Consolidate.block,
    evaluations: int = Consolidate.evaluations,
    judge_config: LearnConfig | None = None,
) -> Consolidation | None:
    """Give P's action back to the candidate's relearned states that the judges' worlds
    fail through, a block at a time, where that keeps RS_d here and raises the rank.

    ``candidate`` reaches RS_d in ``world`` but misses a floor of ``judges`` ((world,
    floor) pairs): its relearning changed states that the earlier worlds' paths pass
    through. Every state whose action differs from P's (``policy``) is scored by the
    judge evaluation episodes that failed through it over one plus this world's
    successful episodes through it. The blocks of ``block`` states, highest score first,
    are tried in turn: a block is given back if, with it, this world keeps RS_d and the
    judges' shortfall falls (:func:`judged_rank` rises). A block that is not is never
    tried again; after one that is, the scores are made again from the new policy's
    evaluations. It stops once the floors are kept, when no block with a score is left,
    or after ``evaluations`` batched evaluations (one world each, on the evaluation
    starts; ``judge_config``'s in the judges' worlds, ``config``'s by default). Returns the last policy given back to (None if none was). Not the paper's
    method (docs/method.md).
    """
    if block < 1 or evaluations < 1:
        raise ValueError(f"block and evaluations must be at least 1, got {block}, {evaluations}")
    p = np.asarray(policy, dtype=np.int64)
    acts = np.array(candidate, dtype=np.int64, copy=True)
    if acts.shape != p.shape:
        raise ValueError(f"candidate has {acts.size} states, policy {p.size}")
    floors = [f for _, f in judges]
    used = 0

    def judged(actions: np.ndarray) -> tuple[list[float], np.ndarray]:
        nonlocal used
        rates, failed = [], np.zeros(p.size, np.int64)
        for jw, _ in judges:
            r, _, f = evaluation_visits(actions, jw, spec, judge_config or config)
            rates.append(r)
            failed += f
        used += len(judges)
        return rates, failed

    rate, passed, _ = evaluation_visits(acts, world, spec, config)
    used += 1
    judge_rates, failed = judged(acts)
    rank = judged_rank(rate, judge_rates, floors)
    reverted: list[int] = []
    blocks = 0
    tried: set[int] = set()  # states of blocks that were not given back
    best: Consolidation | None = None
    while rank[0] == 0:
        changed = np.array([s for s in np.flatnonzero(acts != p) if s not in tried], np.int64)
        score = failed[changed] / (1.0 + passed[changed])
        by_score = np.argsort(-score, kind="stable")
        order = changed[by_score][score[by_score] > 0]
        given = False
        for i in range(0, order.size, block):
            if used + 1 + len(judges) > evaluations:
                break
            pick = order[i : i + block]
            trial = acts.copy()
            trial[pick] = p[pick]
            r, pz, _ = evaluation_visits(trial, world, spec, config)
            used += 1
            if r >= rs_d:
                jr, fz = judged(trial)
                rk = judged_rank(r, jr, floors)
                if rk > rank:
                    acts, rate, passed, judge_rates, failed, rank = trial, r, pz, jr, fz, rk
                    reverted.extend(int(s) for s in pick)
                    blocks += 1
                    best = Consolidation(tuple(reverted), rate, tuple(judge_rates), blocks, used)
                    given = True
                    break
            tried.update(int(s) for s in pick)
        if not given:
            break
    return best


class ConsolidateRule(Extension):
    def __init__(self, config: Consolidate, judged: list[tuple[World, float]]) -> None:
        self.config = config
        self.judged = judged
        self.attempts: list[dict[str, Any]] = []
        self.reverted: tuple[int, ...] = ()  # the states the best so far gave back to P
        self.round_from = 0  # attempts made before this round

    def prepare(self, loop: Relearning) -> None:
        loop.recorded["consolidate"] = True

    def round_started(self, loop: Relearning) -> None:
        self.round_from = len(self.attempts)

    def wanted(self, loop: Relearning) -> bool:
        """The candidate reaches RS_d but misses a floor."""
        return loop.rate >= loop.rs_d and not floors_kept(loop.judge_rates, loop.floors)

    def evaluated(self, loop: Relearning, ev: Evaluation) -> bool:
        if ev.improved:
            self.reverted = ()
        this_round = self.attempts[self.round_from :]
        started = max((a["from"] for a in this_round), default=-1.0)
        return (
            self.wanted(loop)
            and len(this_round) < self.config.attempts
            and ev.rate > started
            and self.attempt(loop)
        )

    def budget_spent(self, loop: Relearning, ran: TrialCounts) -> None:
        # the budget ran out: the relearning has converged where it has, so its last
        # candidate is consolidated too unless one already reached RS_d and the floors
        best = loop.best
        assert best is not None
        if (
            not (ran.interrupted or ran.ended)
            and self.wanted(loop)
            and not (best.rate >= loop.rs_d and best.rank[0] == 1)
            and not (self.attempts and self.attempts[-1]["trials"] == loop.trials)
        ):
            self.attempt(loop)

    def attempt(self, loop: Relearning) -> bool:
        """Consolidate the current candidate; whether that reached RS_d and kept the
        floors. A result that ranks above the best so far becomes it."""
        assert loop.best is not None and loop.recorder is not None
        c = consolidate_policy(
            loop.p_actions, loop.policy_actions(), loop.world, self.judged, loop.rs_d,
            loop.spec, loop.learning, block=self.config.block,
            evaluations=self.config.evaluations, judge_config=loop.judge_learning,
        )  # fmt: skip
        attempt: dict[str, Any] = {
            "trials": loop.trials, "from": loop.rate, "from_judges": loop.judge_rates,
        }  # fmt: skip
        self.attempts.append(attempt)
        if c is None:
            return False
        attempt.update(reverted=len(c.reverted), blocks=c.blocks, evaluations=c.evaluations,
                       success_rate=c.rate, judges=list(c.judges))  # fmt: skip
        rank = c.rank(loop.floors)
        if rank > loop.best.rank:
            rows = sorted(loop.learnable - set(c.reverted))
            loop.best = Candidate(
                c.rate, list(c.judges), rank, loop.trials, loop.recorder.episodes_written,
                loop.handed_q(rows), rows,
            )  # fmt: skip
            self.reverted = c.reverted
        return c.rate >= loop.rs_d and floors_kept(list(c.judges), loop.floors)

    def attachments(self, loop: Relearning, keep_best: bool) -> dict[str, np.ndarray]:
        # the states the policy handed on keeps P's action in, though relearned
        if keep_best and self.reverted:
            return {"protected_states.npy": np.array(sorted(self.reverted), np.int64)}
        return {}

    def summary(self, loop: Relearning, keep_best: bool) -> dict[str, Any]:
        return {
            "consolidations": self.attempts,
            "policy_reverted": len(self.reverted) if keep_best else 0,
        }
