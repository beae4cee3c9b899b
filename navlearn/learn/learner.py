"""The learner: Q-learning in a world, greedy evaluation, and plain application of P.

One loop, :func:`run_episode`, serves every phase; what differs is the :class:`Agent`'s
rule for choosing actions and applying updates:

| phase | action in a learnable state | elsewhere | Q-updates |
|---|---|---|---|
| learning | epsilon-greedy (EXPLORE / GREEDY) | - | every decision |
| application | - | P (POLICY) | none |
| relearning | epsilon-greedy | P (POLICY) | only from states in S_r or S_u |

What docs/learning.md found to matter on this task is configurable here: the start curriculum
("learning from easy missions"), holding an action until the state changes, and a
decaying epsilon. ``docs/learning.md`` has the measurements behind the defaults.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import asdict, dataclass, field
from itertools import count, islice
from typing import Any

import numpy as np

from navlearn.codes import Mode, Outcome
from navlearn.learn.loop import Pose, TrialCounts, free_start, run_trials
from navlearn.learn.qlearning import (
    epsilon_greedy,
    greedy_action,
    new_q,
    new_visits,
    td_update,
    to_array,
    to_rows,
)
from navlearn.sim.batch import simulate
from navlearn.sim.env import DEFAULT_DT, NavigationEnv
from navlearn.sim.noise import NoiseSpec
from navlearn.sim.world import World, load_world
from navlearn.sim.wrappers import HoldAction
from navlearn.state.quantizer import QuantizerSpec, default_spec

EVAL_SEED = 20240601  # the fixed seed of the evaluation starts (docs/learning.md)
TRAIN_TRIALS = 20_000  # the trial budget of learning in a world (docs/learning.md)
APPLY_TRIALS = 500  # trials a fixed policy is applied for (an evaluation's worth, docs/learning.md)
# the modes as plain ints for the per-decision path, which would otherwise pay an enum
# member's lookup (and a slow np.array of members) at every decision
_POLICY, _GREEDY, _EXPLORE = int(Mode.POLICY), int(Mode.GREEDY), int(Mode.EXPLORE)


@dataclass(frozen=True)
class LearnConfig:
    """Everything that shapes learning; stored whole in every recording."""

    alpha: float = 0.25
    """learning rate (paper: 0.25)"""
    gamma: float = 0.9
    """discount per decision (paper: 0.9)"""
    epsilon_start: float = 0.3
    """exploration probability at the first trial"""
    epsilon_end: float = 0.0
    """exploration probability after ``epsilon_decay_trials`` (0: learning ends greedy, which
    keeps the greedy success rate steady; docs/learning.md says why)"""
    epsilon_decay_trials: int = 4_000
    """trials over which epsilon falls linearly (0: constant epsilon_start)"""
    curriculum_trials: int = 3_000
    """trials over which the start moves from near the target back to the start region (0: off)"""
    curriculum_start: float = 0.1
    """fraction of the start region's distance from the target at the first trial"""
    hold: bool = True
    """hold each action until the discrete state changes"""
    max_hold: float = 3.0
    """seconds an action may be held at most"""
    dt: float = DEFAULT_DT
    """seconds per sensing period"""
    eval_every: int = 500
    """trials between greedy evaluations"""
    eval_trials: int = APPLY_TRIALS
    """trials per greedy evaluation (docs/learning.md: 500)"""
    eval_seed: int = EVAL_SEED
    """seed of the fixed evaluation starts"""
    noise: NoiseSpec | None = None
    """the robot's noise (navlearn.sim.noise); None: the world's own"""
    batch: bool = True
    """evaluate and apply fixed policies with the batched simulator (navlearn.sim.batch), whose
    episodes are those of the scalar env (tests/test_batch.py); False: the scalar env, one
    episode at a time. It says how results are computed, not what they are, so it is left
    out of ``to_dict`` (a recording does not depend on it)"""

    def epsilon(self, trial: int) -> float:
        if self.epsilon_decay_trials <= 0:
            return self.epsilon_start
        f = min(1.0, trial / self.epsilon_decay_trials)
        return self.epsilon_start + (self.epsilon_end - self.epsilon_start) * f

    def curriculum(self, trial: int) -> float:
        """How far back toward the start region trial ``trial`` starts (1 = the region itself)."""
        if self.curriculum_trials <= 0:
            return 1.0
        f = min(1.0, trial / self.curriculum_trials)
        return self.curriculum_start + (1.0 - self.curriculum_start) * f

    def to_dict(self) -> dict[str, Any]:
        """The settings that make a result (all but ``batch``), as plain data."""
        d = asdict(self)
        del d["batch"]
        return d


def make_env(world: World, spec: QuantizerSpec, config: LearnConfig) -> Any:
    """The environment stack a learner acts on: state observations, held actions."""
    env = NavigationEnv(
        world, observation="state", quantizer=spec, dt=config.dt, noise=config.noise
    )
    return HoldAction(env, config.max_hold) if config.hold else env


@dataclass
class Agent:
    """Chooses actions and applies updates; the three phases are three settings of it."""

    q: list[list[float]]
    visits: list[list[int]]
    config: LearnConfig
    rng: np.random.Generator
    policy: list[int] | None = None  # the fixed P, for POLICY actions
    learnable: set[int] = field(default_factory=set)  # with a policy: S_r | S_u
    epsilon: float = 0.0
    updates: int = 0
    # with a policy: also update Q(s, P(s)) outside ``learnable`` (P's action stays)
    update_outside: bool = False

    def act(self, s: int) -> tuple[int, int, bool]:
        """(action, mode, learned) in state ``s``."""
        if self.policy is not None and s not in self.learnable:
            return self.policy[s], _POLICY, self.update_outside
        a, explored = epsilon_greedy(self.q[s], self.epsilon, self.rng)
        return a, (_EXPLORE if explored else _GREEDY), True


@dataclass
class EpisodeResult:
    outcome: Outcome
    decisions: int
    states: list[int] = field(default_factory=list)  # the state of each decision


def run_episode(
    env: Any,
    agent: Agent,
    pose: tuple[float, float, float],
    seed: int = 0,
    recorder: Any = None,
) -> EpisodeResult:
    """One trial from ``pose``: act, record (when a recorder wraps ``env``), update."""
    s, _ = env.reset(seed=seed, options={"pose": pose})
    cfg = agent.config
    alpha, gamma = cfg.alpha, cfg.gamma
    q, visits, act = agent.q, agent.visits, agent.act
    note = recorder.note if recorder is not None else None
    states: list[int] = []  # the state of each decision
    # an interrupted episode leaves no trace in Q or N: its decisions are not recorded either
    undo: list[tuple[int, int, float]] = []  # (s, a, Q(s, a) before the update)
    taken: list[tuple[int, int]] = []
    committed = recorder.episodes_written if recorder is not None else -1
    n = 0
    pending: tuple[int, int, bool] | None = None  # the decision whose step is running
    try:
        while True:
            a, mode, learned = act(s)
            states.append(s)
            if note is not None:
                note(mode, learned)
            pending = (s, a, learned)
            s2, r, terminated, truncated, info = env.step(a)
            pending = None
            if learned:
                undo.append((s, a, q[s][a]))
                td_update(q, s, a, r, s2, terminated, alpha, gamma)
            visits[s][a] += 1
            taken.append((s, a))
            n += 1
            if terminated or truncated:
                agent.updates += len(undo)
                return EpisodeResult(info["outcome"], n, states)
            s = s2
    except BaseException:
        if recorder is not None and recorder.episodes_written > committed:
            # the recorder already holds this episode (the interrupt came while it was
            # being written): keep it, with the update of its last decision, which the
            # interrupt came before
            if pending is not None:
                ps, pa, plearned = pending
                r, s2, terminated = recorder.last_step
                if plearned:
                    td_update(q, ps, pa, r, s2, terminated, alpha, gamma)
                    undo.append((ps, pa, 0.0))
                visits[ps][pa] += 1
            agent.updates += len(undo)
            raise
        for s_, a_, old in reversed(undo):
            q[s_][a_] = old
        for s_, a_ in taken:
            visits[s_][a_] -= 1
        raise


def evaluation_seeds(seed: int, n: int) -> list[int]:
    """The episode seeds of the ``n`` evaluation starts of ``seed`` (their noise, docs/learning.md).

    Two policies evaluated on the same starts meet the same noise too. The first ``k``
    of ``n`` seeds are those of ``evaluation_seeds(seed, k)``.
    """
    words = np.random.SeedSequence([seed, 1]).generate_state(n, np.uint64)
    return [int(w >> np.uint64(1)) for w in words]  # below 2**63, as a recording stores


def simulate_batch(
    world: World,
    policy: list[int] | np.ndarray,
    starts: list[tuple[float, float, float]],
    seeds: list[int],
    spec: QuantizerSpec,
    config: LearnConfig,
    collect: str = "outcomes",
) -> Any:
    """The episodes of a fixed policy from ``starts`` on :func:`make_env`'s stack, all at
    once (:func:`navlearn.sim.batch.simulate`)."""
    return simulate(
        world,
        policy,
        starts,
        seeds,
        spec=spec,
        dt=config.dt,
        hold=config.hold,
        max_hold=config.max_hold,
        noise=config.noise,
        collect=collect,
    )


def evaluation_starts(
    world: World, config: LearnConfig, trials: int | None = None, seed: int | None = None
) -> tuple[list[tuple[float, float, float]], list[int]]:
    """The evaluation's start poses and episode seeds in ``world`` (``config``'s number of
    trials and seed unless given): the same for every policy evaluated there."""
    n = config.eval_trials if trials is None else trials
    eval_seed = config.eval_seed if seed is None else seed
    return world.sample_starts(eval_seed, n), evaluation_seeds(eval_seed, n)


def evaluation_visits(
    policy: Iterable[int] | np.ndarray,
    world: World,
    spec: QuantizerSpec,
    config: LearnConfig,
) -> tuple[float, np.ndarray, np.ndarray]:
    """:func:`evaluate`'s success rate, with, for every state, the number of evaluation
    episodes that passed through it and reached the target, and that failed (the batched
    simulator, which gives the scalar env's episodes)."""
    starts, seeds = evaluation_starts(world, config)
    res = simulate_batch(world, [int(a) for a in policy], starts, seeds, spec, config, "decisions")
    n_states = spec.n_states
    episode = np.repeat(np.arange(len(res)), np.diff(res.offsets))
    # each (episode, state) pair once: an episode counts once for a state it passed through
    pairs = np.unique(episode * n_states + np.asarray(res.states, np.int64))
    ep, state = np.divmod(pairs, n_states)
    ok = res.outcomes[ep] == int(Outcome.REACHED)
    passed = np.bincount(state[ok], minlength=n_states)
    failed = np.bincount(state[~ok], minlength=n_states)
    rate = float(np.mean(res.outcomes == int(Outcome.REACHED))) if len(res) else 0.0
    return rate, passed, failed


@dataclass(frozen=True)
class Evaluation:
    """A fixed policy's episodes from the evaluation starts."""

    success_rate: float
    trials: int
    outcomes: dict[str, int]
    """trials of each outcome, by name"""


def evaluate(
    policy: Iterable[int] | np.ndarray,
    world: World,
    spec: QuantizerSpec | None = None,
    config: LearnConfig | None = None,
    trials: int | None = None,
    seed: int | None = None,
) -> Evaluation:
    """Success rate of a fixed policy over the evaluation starts (greedy, no learning).

    All starts at once with the batched simulator unless ``config.batch`` is False.
    """
    config = config or LearnConfig()
    spec = spec or default_spec()
    starts, seeds = evaluation_starts(world, config, trials, seed)
    n = len(starts)
    p = [int(a) for a in policy]
    counts = {o.name: 0 for o in Outcome if o != Outcome.NONE}
    if config.batch:
        res = simulate_batch(world, p, starts, seeds, spec, config)
        for o, k in enumerate(np.bincount(res.outcomes, minlength=len(Outcome))):
            if o != Outcome.NONE:
                counts[Outcome(o).name] += int(k)
        return Evaluation(counts["REACHED"] / n if n else 0.0, n, counts)
    env = make_env(world, spec, config)
    for pose, episode_seed in zip(starts, seeds, strict=True):
        s, _ = env.reset(seed=episode_seed, options={"pose": pose})
        while True:
            s, _, terminated, truncated, info = env.step(p[s])
            if terminated or truncated:
                counts[info["outcome"].name] += 1
                break
    return Evaluation(counts["REACHED"] / n if n else 0.0, n, counts)


APPLY_CHUNK = 500  # episodes simulated at once by a batched application


def _apply_batched(
    world: World,
    agent: Agent,
    spec: QuantizerSpec,
    starts: Iterator[tuple[Pose, int]],
    recorder: Any,
) -> Iterator[EpisodeResult]:
    """:func:`apply_policy`'s trials, :data:`APPLY_CHUNK` at a time with the batched
    simulator, each handed on in start order as :func:`run_episode` would have finished
    it (its visits counted, the recorder given its records)."""
    visits = agent.visits
    collect = "readings" if recorder is not None else "decisions"
    while chunk := list(islice(starts, APPLY_CHUNK)):
        poses, seeds = [p for p, _ in chunk], [s for _, s in chunk]
        res = simulate_batch(world, agent.policy or [], poses, seeds, spec, agent.config, collect)
        for i, episode_seed in enumerate(seeds):
            states, actions = res.episode_states(i).tolist(), res.episode_actions(i).tolist()
            for s, a in zip(states, actions, strict=True):
                visits[s][a] += 1
            if recorder is not None:
                recorder.write_episode(episode_seed, *res.episode_rows(i), res.outcome(i))
            yield EpisodeResult(res.outcome(i), len(states), states)


def curriculum_pose(
    world: World, frac: float, rng: np.random.Generator
) -> tuple[float, float, float]:
    """A start pose ``frac`` of the way from the target back to a start-region draw.

    Where obstacles fill that band around the target (an obstacle guarding it), the
    start moves further back until a free pose is found, at worst to the region itself.
    """
    f = frac
    while True:
        for _ in range(200):
            x, y, h = world.sample_start(rng)
            tx, ty = world.target.x, world.target.y
            px, py = tx + f * (x - tx), ty + f * (y - ty)
            if world.pose_is_free(px, py):
                return px, py, h
        if f >= 1.0:
            raise RuntimeError(f"world {world.name}: no free start pose in its start region")
        f = min(1.0, f + 0.05)


@dataclass(frozen=True)
class TrainResult:
    q: np.ndarray
    visits: np.ndarray
    trials: int
    greedy_success_rate: float
    curve: list[dict[str, Any]]  # [{"trials": t, "success_rate": r}, ...]
    outcomes: dict[str, int]  # of the training episodes
    wall_time: float
    decisions: int
    updates: int
    interrupted: bool = False

    @property
    def policy(self) -> np.ndarray:
        return np.argmax(self.q, axis=1)


@dataclass(frozen=True)
class Application:
    """What :func:`apply_policy` ran."""

    trials: int
    success_rate: float
    """of the trials run"""
    outcomes: dict[str, int]
    visits: np.ndarray
    """N(s, a) at the end: the initial counts plus the application's"""
    wall_time: float
    decisions: int
    interrupted: bool


Progress = Callable[[int, float | None], None]


def train(
    world: World | str,
    *,
    spec: QuantizerSpec | None = None,
    config: LearnConfig | None = None,
    seed: int = 0,
    trials: int = TRAIN_TRIALS,
    until: float | None = None,
    min_trials: int = 0,
    q_init: np.ndarray | None = None,
    visits_init: np.ndarray | None = None,
    env: Any = None,
    progress: Progress | None = None,
    should_stop: Callable[[], bool] | None = None,
) -> TrainResult:
    """Q-learning in ``world`` for at most ``trials`` trials, evaluating every K trials.

    With ``until`` it stops at the first evaluation whose success rate reaches it, once
    at least ``min_trials`` trials were run.
    ``env``: the environment stack to act on (default :func:`make_env`'s), e.g. a
    :class:`navlearn.record.recorder.Recorder` around it, which then records every trial.
    ``should_stop`` is asked before every trial (a signal handler sets it); it, or a
    KeyboardInterrupt, ends the run early with what was learned in the complete trials
    (``interrupted``).
    """
    world = load_world(world) if isinstance(world, str) else world
    spec = spec or default_spec()
    config = config or LearnConfig()
    # one seeding block: every random draw of the run comes from these generators
    seq = np.random.SeedSequence(seed)
    start_rng, explore_rng, seed_rng = (np.random.default_rng(s) for s in seq.spawn(3))
    q = to_rows(q_init) if q_init is not None else to_rows(new_q(spec.n_states))
    visits = np.asarray(visits_init if visits_init is not None else new_visits(spec.n_states))
    agent = Agent(q, visits.tolist(), config, explore_rng)
    env = env if env is not None else make_env(world, spec, config)
    recorder = env if hasattr(env, "episodes_written") else None
    curve: list[dict[str, Any]] = []
    t0 = time.perf_counter()
    rate = math.nan

    def episodes() -> Iterator[EpisodeResult]:
        for trial in count():
            agent.epsilon = config.epsilon(trial)
            pose = curriculum_pose(world, config.curriculum(trial), start_rng)
            yield run_episode(env, agent, pose, int(seed_rng.integers(2**63)), recorder)

    def evaluated(ran: TrialCounts, _batch: list[EpisodeResult]) -> bool:
        nonlocal rate
        done = ran.trials
        greedy = [greedy_action(row) for row in q]
        rate = evaluate(greedy, world, spec, config, config.eval_trials).success_rate
        curve.append({"trials": done, "success_rate": rate})
        if progress:
            progress(done, rate)
        return until is not None and rate >= until and done >= min_trials

    def tick(ran: TrialCounts, _res: EpisodeResult) -> bool:
        done = ran.trials
        if progress and done % 50 == 0 and done % config.eval_every and done != trials:
            progress(done, None)
        return False

    ran = run_trials(
        episodes(), trials, should_stop=should_stop, on_episode=tick,
        every=config.eval_every, on_batch=evaluated,
    )  # fmt: skip
    return TrainResult(
        to_array(q),
        np.array(agent.visits, dtype=np.int64),
        ran.trials,
        rate,
        curve,
        ran.outcomes,
        time.perf_counter() - t0,
        ran.decisions,
        agent.updates,
        ran.interrupted,
    )


def apply_policy(
    world: World | str,
    policy: np.ndarray,
    *,
    spec: QuantizerSpec | None = None,
    config: LearnConfig | None = None,
    seed: int = 0,
    trials: int = APPLY_TRIALS,
    q: np.ndarray | None = None,
    visits_init: np.ndarray | None = None,
    env: Any = None,
    progress: Progress | None = None,
    on_episode: Callable[[EpisodeResult], bool] | None = None,
    should_stop: Callable[[], bool] | None = None,
    eval_starts: bool = False,
) -> Application:
    """Apply a fixed policy P for ``trials`` trials from start-region draws (no learning).

    With ``eval_starts`` the starts are the fixed evaluation starts (``config.eval_seed``),
    so the recorded success rate is the evaluation's. ``env`` as for :func:`train` (with
    ``config.batch`` the batched simulator runs the episodes, and a recorder is given them).

    ``on_episode`` sees every finished episode and may stop the run by returning True
    (the change monitor does).
    """
    world = load_world(world) if isinstance(world, str) else world
    spec = spec or default_spec()
    config = config or LearnConfig()
    seq = np.random.SeedSequence(seed)
    start_rng, explore_rng, seed_rng = (np.random.default_rng(s) for s in seq.spawn(3))
    visits = np.asarray(visits_init if visits_init is not None else new_visits(spec.n_states))
    qrows = to_rows(q if q is not None else new_q(spec.n_states))
    agent = Agent(
        qrows,
        visits.tolist(),
        config,
        explore_rng,
        policy=[int(a) for a in policy],
        learnable=set(),
    )
    env = env if env is not None else make_env(world, spec, config)
    recorder = env if hasattr(env, "episodes_written") else None
    t0 = time.perf_counter()
    fixed = world.sample_starts(config.eval_seed, trials) if eval_starts else None
    fixed_seeds = evaluation_seeds(config.eval_seed, trials) if eval_starts else None

    def trial_starts() -> Iterator[tuple[Pose, int]]:
        """(pose, episode seed) of each trial, drawn as they are needed."""
        for i in range(trials):
            episode_seed = int(seed_rng.integers(2**63))
            if fixed is not None and fixed_seeds is not None:  # the evaluation's starts and noise
                yield fixed[i], fixed_seeds[i]
                continue
            yield free_start(world, start_rng), episode_seed

    def episodes() -> Iterator[EpisodeResult]:
        if config.batch:
            yield from _apply_batched(world, agent, spec, trial_starts(), recorder)
            return
        for pose, episode_seed in trial_starts():
            yield run_episode(env, agent, pose, episode_seed, recorder)

    def episode_done(ran: TrialCounts, res: EpisodeResult) -> bool:
        if progress and ran.trials % 20 == 0:
            progress(ran.trials, ran.outcomes["REACHED"] / ran.trials)
        return on_episode is not None and on_episode(res)

    ran = run_trials(episodes(), trials, should_stop=should_stop, on_episode=episode_done)
    done = ran.trials
    if progress and done % 20:  # the count it ended at (a monitor's stop, a Ctrl-C)
        progress(done, ran.outcomes["REACHED"] / done)
    return Application(
        trials=done,
        success_rate=ran.outcomes["REACHED"] / done if done else 0.0,
        outcomes=ran.outcomes,
        visits=np.array(agent.visits, dtype=np.int64),
        wall_time=time.perf_counter() - t0,
        decisions=ran.decisions,
        interrupted=ran.interrupted,
    )
