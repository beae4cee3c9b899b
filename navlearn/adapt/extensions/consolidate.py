"""Consolidation: a relearned policy that reaches RS_d in its world but breaks an earlier
world gives P's action back to a few of its relearned states (``relearn``'s
``RelearnConfig.consolidate``; not the paper's method, docs/REPRODUCTION.md).

The earlier worlds are the judges, each with the floor its rate must keep:
:func:`judged_rank` orders candidates by the floors kept, then this world's rate;
:func:`consolidate_policy` searches for the states to give back by evaluating.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from navlearn.learn.learner import LearnConfig, evaluation_visits
from navlearn.sim.world import World

# consolidation (``relearn(consolidate=True)``): states given back P's action at a time,
# batched evaluations (one world each) per attempt at most, and attempts per relearning
# before its budget runs out (one more when it does)
CONSOLIDATE_BLOCK = 3
CONSOLIDATE_EVALUATIONS = 240
CONSOLIDATE_ATTEMPTS = 3


def floors_kept(judge_rates: Sequence[float], floors: Sequence[float]) -> bool:
    """Whether every judge's world keeps its floor."""
    return all(r >= f for r, f in zip(judge_rates, floors, strict=True))


def judged_rank(rate: float, judge_rates: Sequence[float], floors: Sequence[float]) -> tuple:
    """What "better" means in a judged relearning: the floors kept, then this world's rate
    (or, with a floor missed, the smaller sum of shortfalls); without floors, the rate."""
    if floors_kept(judge_rates, floors):
        return (1, rate)
    return (0, -sum(max(0.0, f - r) for r, f in zip(judge_rates, floors, strict=True)))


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
        return judged_rank(self.rate, self.judges, floors)


def consolidate_policy(
    policy: Sequence[int],
    candidate: Sequence[int],
    world: World,
    judges: Sequence[tuple[World, float]],
    rs_d: float,
    spec: Any,
    config: LearnConfig,
    *,
    block: int = CONSOLIDATE_BLOCK,
    evaluations: int = CONSOLIDATE_EVALUATIONS,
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
    starts). Returns the last policy given back to (None if none was). Not the paper's
    method (docs/REPRODUCTION.md).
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
            r, _, f = evaluation_visits(actions, jw, spec, config)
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
