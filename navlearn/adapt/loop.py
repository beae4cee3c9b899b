"""The paper's relearning loop (steps 5-6 of the method (docs/method.md)) as an object: :class:`Relearning`.

Relearn in S_r and S_u (Q-learning's action selection there, P's action elsewhere),
evaluate every ``batch`` trials, keep the best candidate, stop once RS_d holds, and else
widen S_r by the states before the batch's new failures. Every rule beyond that is an
:class:`~navlearn.adapt.extension.Extension` whose hooks this loop calls;
:func:`navlearn.adapt.relearn.relearn` builds the loop from a recording and records it.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from itertools import count
from typing import Any

import numpy as np

from navlearn.adapt.extension import Extension
from navlearn.adapt.monitor import collision_states, state_neighbours
from navlearn.learn.learner import (
    Agent,
    EpisodeResult,
    LearnConfig,
    Progress,
    evaluate,
    run_episode,
)
from navlearn.learn.loop import TrialCounts, free_start, run_trials
from navlearn.learn.qlearning import greedy_action, greedy_policy, to_array, to_rows
from navlearn.record.recorder import Recorder
from navlearn.sim.world import World
from navlearn.state.quantizer import QuantizerSpec


def judged_rank(rate: float, judge_rates: list[float], floors: list[float]) -> tuple:
    """What "better" means: the floors of other worlds kept (all, when there are none),
    then this world's rate; with a floor missed, the smaller sum of shortfalls."""
    if floors_kept(judge_rates, floors):
        return (1, rate)
    return (0, -sum(max(0.0, f - r) for r, f in zip(judge_rates, floors, strict=True)))


def floors_kept(judge_rates: list[float], floors: list[float]) -> bool:
    """Whether every other world keeps its floor."""
    return all(r >= f for r, f in zip(judge_rates, floors, strict=True))


@dataclass
class Candidate:
    """An evaluated policy: P to begin with, then the best relearned one so far."""

    rate: float
    judges: list[float]
    rank: tuple
    trials: int = 0
    episodes: int = 0
    q: np.ndarray | None = None
    """the Q handed on (None: P's own, ``q_initial.npy``)"""
    states: list[int] = field(default_factory=list)
    """the states whose learned rows ``q`` has"""

    @property
    def name(self) -> str:
        return "q_initial.npy" if self.q is None else "q_best.npy"


@dataclass(frozen=True)
class Evaluation:
    """One evaluation of the loop's candidate."""

    trials: int
    rate: float
    judges: list[float]
    improved: bool
    """it ranks above the best so far (and is the best now)"""


@dataclass(eq=False)
class Relearning:
    """steps 5-6 of the method (docs/method.md) in one world, from P (``q0``) and its S_r, S_u and RS_d."""

    world: World
    spec: QuantizerSpec
    learning: LearnConfig
    q0: np.ndarray
    visits0: np.ndarray
    s_r: set[int]
    s_u: set[int]
    rs_d: float
    k: int
    max_trials: int
    batch: int
    """trials between evaluations"""
    radius: int
    protected: set[int]
    extensions: list[Extension]
    seed: int
    recorded: dict[str, Any]
    """the recording's metadata, which ``prepare`` hooks add to"""
    widen_on: tuple[str, ...]
    """the outcomes of the relearning's episodes whose last ``k`` states widen S_r"""
    confirmations: int = 1
    """evaluations in a row at or above RS_d that end the relearning"""
    update_outside: bool = False
    """Q-updates also outside S_r and S_u (only Q(s, P(s)) there)"""
    floors: list[float] = field(default_factory=list)
    """the rates the candidate must keep in the worlds that judge it"""
    hands_on: str = "q_final.npy"
    """the attachment that holds the Q at the end, handed on unless an earlier
    evaluation was better"""
    judging: LearnConfig | None = None
    """the evaluations in the worlds that judge it (None: ``learning``'s)"""
    interrupted: bool = False
    recorder: Recorder | None = None
    trials: int = 0
    rate: float = float("nan")
    judge_rates: list[float] = field(default_factory=list)
    curve: list[dict[str, Any]] = field(default_factory=list)
    widenings: int = 0
    in_a_row: int = 0
    best: Candidate | None = None
    initial_rate: float = float("nan")

    def __post_init__(self) -> None:
        self.p_actions = [int(a) for a in greedy_policy(self.q0)]
        self.q = to_rows(self.q0)
        self.visits = np.asarray(self.visits0).tolist()
        self.learnable = self.s_r | self.s_u
        start, explore, seeds = (
            np.random.default_rng(s) for s in np.random.SeedSequence(self.seed).spawn(3)
        )
        self.start_rng, self.explore_rng, self.seed_rng = start, explore, seeds
        for ext in self.extensions:
            ext.prepare(self)

    # -- the loop --------------------------------------------------------------------

    def run(
        self, recorder: Recorder, should_stop: Callable[[], bool] | None, progress: Progress | None
    ) -> tuple[TrialCounts, bool]:
        """Relearn until RS_d holds or the budget runs out; (the trials, interrupted)."""
        self.recorder, self.progress = recorder, progress
        self.agent = Agent(
            self.q, self.visits, self.learning, self.explore_rng, policy=self.p_actions,
            learnable=self.learnable, update_outside=self.update_outside,
        )  # fmt: skip
        for ext in self.extensions:
            ext.start(self)
        self.t0 = time.perf_counter()
        self.initial_rate, self.judge_rates = self.evaluation()
        self.best = Candidate(
            self.initial_rate, self.judge_rates, self.rank(self.initial_rate, self.judge_rates)
        )
        try:
            ran = run_trials(
                self.episodes(), self.max_trials, should_stop=should_stop, every=self.batch,
                on_batch=self.evaluated,
            )  # fmt: skip
        except BaseException:
            for ext in self.extensions:
                ext.abort(self)
            raise
        self.interrupted = ran.interrupted
        try:
            for ext in self.extensions:
                ext.budget_spent(self, ran)
        except KeyboardInterrupt:
            self.interrupted = True
        return ran, self.interrupted

    def episodes(self) -> Iterator[EpisodeResult]:
        """Step 5: a trial in this world, P's actions outside S_r and S_u."""
        assert self.recorder is not None
        for trial in count():
            self.agent.epsilon = self.epsilon(trial)
            for ext in self.extensions:
                ext.before_trial(self, trial)
            pose = free_start(self.world, self.start_rng)
            seed = int(self.seed_rng.integers(2**63))
            yield run_episode(self.recorder, self.agent, pose, seed, self.recorder)

    def evaluated(self, ran: TrialCounts, batch: list[EpisodeResult]) -> bool:
        """Step 6: evaluate, keep the best; stop at RS_d, else widen S_r. Whether to stop."""
        self.trials = ran.trials
        ev = self.score(*self.evaluation())
        stop = False
        for ext in self.extensions:
            stop = ext.evaluated(self, ev) or stop
        if self.progress:
            self.progress(self.trials, ev.rate)
        reached = ev.rate >= self.rs_d and floors_kept(ev.judges, self.floors)
        self.in_a_row = self.in_a_row + 1 if reached else 0
        if self.in_a_row >= self.confirmations or stop:
            return True
        self.widen(batch)
        return False

    # -- its parts -------------------------------------------------------------------

    def evaluation(self) -> tuple[float, list[float]]:
        """The candidate's rate in this world, and in each world that judges it."""
        actions = self.policy_actions()
        rate = evaluate(actions, self.world, self.spec, self.learning).success_rate
        judged: list[float] = []
        for ext in self.extensions:
            judged += ext.judge(self, actions) or []
        return rate, judged

    def score(self, rate: float, judges: list[float]) -> Evaluation:
        """Record an evaluation on the curve; the candidate becomes the best if it ranks
        above it."""
        assert self.best is not None and self.recorder is not None
        self.rate, self.judge_rates = rate, judges
        point = {"trials": self.trials, "success_rate": rate, "s_r": len(self.s_r)}
        self.curve.append({**point, "judges": judges} if self.floors else point)
        ranked = self.rank(rate, judges)
        improved = ranked > self.best.rank
        if improved:
            rows = sorted(self.learnable)
            self.best = Candidate(
                rate, judges, ranked, self.trials, self.recorder.episodes_written,
                self.handed_q(rows), rows,
            )  # fmt: skip
        return Evaluation(self.trials, rate, judges, improved)

    def rank(self, rate: float, judges: list[float]) -> tuple:
        return judged_rank(rate, judges, self.floors)

    def widen(self, batch: list[EpisodeResult]) -> None:
        """Add the states before the batch's failures to S_r (in place: they are the
        agent's learnable states)."""
        new = self.around(set(collision_states(batch, self.k, self.widen_on)))
        new -= self.s_r | self.protected
        if new:
            self.s_r.update(new)
            self.learnable.update(new)
            self.widenings += 1

    def around(self, states: set[int]) -> set[int]:
        """``states`` and those within ``radius`` quantisation steps."""
        return state_neighbours(states, self.spec, self.radius) if self.radius else set(states)

    def epsilon(self, trial: int) -> float:
        for ext in self.extensions:
            eps = ext.epsilon(self, trial)
            if eps is not None:
                return eps
        return self.learning.epsilon(trial)

    def policy_actions(self) -> list[int]:
        """The candidate: greedy in S_r and S_u, P's action elsewhere."""
        return [
            greedy_action(self.q[s]) if s in self.learnable else a
            for s, a in enumerate(self.p_actions)
        ]

    def handed_q(self, rows: list[int]) -> np.ndarray:
        """The Q a candidate hands on: the learned Q in ``rows``, P's elsewhere."""
        out = np.array(self.q0, dtype=np.float64, copy=True)
        if rows:
            out[rows] = to_array(self.q)[rows]
        return out

    @property
    def judge_learning(self) -> LearnConfig:
        """The config of the evaluations in the judges' worlds."""
        return self.learning if self.judging is None else self.judging

    def wall_time(self) -> float:
        """Seconds since the first evaluation began."""
        return time.perf_counter() - self.t0

    def start_round(self) -> None:
        """A new round of the relearning begins (its exploration starts again)."""
        for ext in self.extensions:
            ext.round_started(self)

    def keeps_best(self) -> bool:
        """The last evaluation fell below the best (or none ran): hand on the best."""
        assert self.best is not None
        last = self.rate
        return not (last == last and self.rank(last, self.judge_rates) >= self.best.rank)
