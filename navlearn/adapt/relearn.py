"""The adaptation step from a recording: ``navlearn relearn`` (paper section 4, SPEC 4 steps 4-6).

From a recording of policy P applied in a world: RS_c from its episodes, RS_p from its
lineage, RS_d by equation (2), S_r from its collisions, S_u from its visit counts. Then
relearn in the simulator: Q-learning's action selection only in S_r and S_u, P's action
elsewhere, Q-updates only from transitions that start in S_r or S_u; evaluate; while the
rate is below RS_d, widen S_r with the states around the new collisions and go on. The
whole relearning is recorded (phase ``relearning``), lineage included.
"""

from __future__ import annotations

import time
from collections import Counter
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, replace
from itertools import count
from pathlib import Path
from typing import Any

import numpy as np

from navlearn.adapt.consolidate import (
    CONSOLIDATE_ATTEMPTS,
    consolidate_policy,
    floors_kept,
    judged_rank,
)
from navlearn.adapt.explore import ExplorationRounds
from navlearn.adapt.monitor import (
    K,
    collision_states,
    desired_rate,
    state_neighbours,
    unexperienced_states,
)
from navlearn.adapt.rehearse import BY, Rehearsal, rehearsal_paths
from navlearn.adapt.relearn_summary import RelearningSummary
from navlearn.errors import RecordingError
from navlearn.learn.learner import (
    Agent,
    EpisodeResult,
    LearnConfig,
    Progress,
    evaluate,
    make_env,
    run_episode,
)
from navlearn.learn.loop import TrialCounts, free_start, run_trials
from navlearn.learn.qlearning import greedy_action, to_array, to_rows
from navlearn.learn.runs import (
    check_output,
    initial_attachments,
    load_policy,
    noise_note,
    run_metadata,
)
from navlearn.record.recorder import Recorder
from navlearn.replay.reader import Recording, open_recording
from navlearn.replay.rebuild import REHEARSAL_SCHEDULE
from navlearn.sim.noise import NoiseSpec
from navlearn.sim.world import World, load_world, world_from_dict

# exploration inside S_r and S_u while relearning (ours; docs/design.md)
RELEARN_CONFIG = LearnConfig(
    epsilon_start=0.3, epsilon_end=0.0, epsilon_decay_trials=1000, curriculum_trials=0
)


def relearn_config(base: LearnConfig | None = None, eval_trials: int | None = None) -> LearnConfig:
    """RELEARN_CONFIG's exploration with ``base``'s sensing, holding and evaluation."""
    b = base or LearnConfig()
    return replace(
        RELEARN_CONFIG,
        hold=b.hold,
        max_hold=b.max_hold,
        dt=b.dt,
        eval_seed=b.eval_seed,
        eval_trials=eval_trials if eval_trials is not None else b.eval_trials,
        noise=b.noise,
        batch=b.batch,
    )


@dataclass(frozen=True)
class RelearnConfig:
    """The settings of one relearning (SPEC 4 steps 4-6): the one place their defaults
    are written (``AdaptConfig`` and the command line take theirs from here)."""

    beta: float = 0.5
    """adaptability rate of eq. (2) (paper: 0.5)"""
    k: int = K
    """decisions before a collision whose states join S_r"""
    max_trials: int = 5_000
    """trial budget"""
    batch: int = 100
    """trials between evaluations (and widenings of S_r)"""
    values: str = "s_r"
    """where Q-values are updated. ``"s_r"`` (SPEC 4 step 5): only in S_r and S_u, so Q
    outside them stays P's, and a relearned state bootstraps from what the states around
    it were worth in the earlier worlds. ``"all"``: every transition updates Q (outside
    S_r and S_u only Q(s, P(s)), as P's action is taken there), so those values become
    what P's actions are worth in this world; the policy still changes only in S_r and
    S_u: the Q handed on (``q_policy.npy``) is the learned Q in S_r and S_u and P's own Q
    elsewhere, while ``q_final.npy`` is the Q the updates made (docs/REPRODUCTION.md,
    "Why relearning failed under noise, and `--values all`")"""
    confirm: int = 1
    """stop once this many evaluations in a row reach RS_d (1: the first one, SPEC 4; an
    evaluation on 500 starts is +-2 points, so one may reach RS_d by chance)"""
    s_r_from: tuple[str, ...] = ("COLLIDED",)
    """the outcomes whose last ``k`` states make S_r: collisions, as SPEC 4 reads the
    paper; adding time-outs was measured to make things worse on an early E2
    (docs/design.md) and over Table 2 (docs/REPRODUCTION.md)"""
    widen_on: tuple[str, ...] | None = None
    """the outcomes whose last ``k`` states widen S_r between evaluations (None: those of
    ``s_r_from``)"""
    fallback_on: tuple[str, ...] = ()
    """the outcomes S_r is made from when ``s_r_from``'s give none (e.g. time-outs, where
    P fails a world only by looping and never collides); S_r is still widened by
    ``widen_on``'s"""
    radius: int = 0
    """S_r grows by the states within this many quantisation steps (0: S_r as made)"""
    use_s_u: bool = False
    """also learn in S_u, the never-experienced states (the paper's rule; off by default:
    here S_u is about three quarters of the state space, and learning in it was measured
    to undo P within the first 100 trials, docs/design.md)"""
    widen_stuck: int = 0
    """once this many evaluations in a row have not beaten the best so far (P's own rate
    to begin with), widen S_r by the relearning's time-outs too, for the rest of the
    relearning (0: never). A relearning that is making progress keeps the S_r of
    ``widen_on``; one that is stuck in loops gets the states they pass through
    (docs/REPRODUCTION.md)"""
    explore_again: int = 0
    """once epsilon has fallen to its end, this many evaluations in a row without a new
    best start the exploration schedule again (epsilon back to its start, decaying as
    before), and again after as many more (0: never). A relearning whose greedy policy has
    stopped changing short of RS_d explores once more instead of spending the rest of its
    budget on the same policy. With ``consolidate``, each such round has its own
    ``CONSOLIDATE_ATTEMPTS`` (docs/REPRODUCTION.md)"""
    consolidate: bool = False
    """(with judges and ``values="all"``) at an evaluation that reaches RS_d, higher than
    every earlier one consolidated, but misses a floor (at most ``CONSOLIDATE_ATTEMPTS``
    times, and once more on the last candidate if the budget runs out),
    :func:`consolidate_policy` gives P's action back to relearned states the judges'
    worlds fail through. A result that ranks above the best so far becomes it
    (``policy_states.npy`` without the states given back), and one that reaches RS_d and
    keeps the floors ends the relearning. Not the paper's method either
    (docs/REPRODUCTION.md)"""
    rehearse: int = 0
    """(with judges) episodes in the judges' worlds before each trial, learned by the same
    agent and recorded beside the relearning (:mod:`navlearn.adapt.rehearse`; 0: none).
    Not the paper's method: its robot meets only the world it is in"""
    rehearse_by: str = "shortfall"
    """which judge world a rehearsal episode runs in: ``shortfall``, drawn in proportion
    to how far each fell below its floor at the last evaluation (in turn when none
    did), or ``turns``"""

    def __post_init__(self) -> None:
        if self.values not in ("s_r", "all"):
            raise ValueError(f"values must be 's_r' or 'all', not {self.values!r}")
        if self.confirm < 1:
            raise ValueError(f"confirm must be at least 1, got {self.confirm}")
        if self.max_trials < 1 or self.batch < 1:
            raise ValueError(
                f"max_trials and batch must be at least 1, got {self.max_trials}, {self.batch}"
            )
        if self.widen_stuck < 0:
            raise ValueError(f"widen_stuck must be 0 or more, got {self.widen_stuck}")
        if self.explore_again < 0:
            raise ValueError(f"explore_again must be 0 or more, got {self.explore_again}")
        if self.consolidate and self.values != "all":
            raise ValueError("consolidate needs values='all'")
        if self.rehearse < 0:
            raise ValueError(f"rehearse must be 0 or more, got {self.rehearse}")
        if self.rehearse_by not in BY:
            raise ValueError(
                f"rehearse_by must be one of {', '.join(BY)}, not {self.rehearse_by!r}"
            )


@dataclass(frozen=True)
class RelearnInputs:
    """What a relearning starts from, read from an application recording alone."""

    recording: Recording
    episodes: int
    """complete episodes in the recording"""
    rs_p: float
    rs_c: float
    rs_d: float
    """eq. (2): RS_c + beta (RS_p - RS_c)"""
    s_r: Counter[int]
    """S_r: each state of the last k decisions before a failure, with its count"""
    s_r_from: tuple[str, ...]
    """the outcomes S_r was made from"""
    s_u: np.ndarray
    """S_u: the states never experienced in any world so far"""
    visits: np.ndarray
    truncated: bool
    """the recording was cut off"""


class NothingToRelearn(Exception):
    """The recording holds no episode with an outcome S_r is made from (a collision, by
    default): S_r is empty."""


def relearn_inputs(
    path: str | Path,
    k: int = RelearnConfig.k,
    rs_prev: float | None = None,
    beta: float = RelearnConfig.beta,
    outcomes: tuple[str, ...] = RelearnConfig.s_r_from,
    fallback: tuple[str, ...] = (),
) -> RelearnInputs:
    """RS_p, RS_c, RS_d, S_r and S_u from an application recording alone; S_r from the
    episodes ending in one of ``outcomes``, or in one of ``fallback`` where none of the
    first make any (``s_r_from`` says which)."""
    rec = open_recording(path)
    if rec.phase != "application":
        raise RecordingError(
            f"{rec.path}: a {rec.phase or 'unknown'}-phase recording; relearn needs a recording "
            "of a fixed policy applied in a world (navlearn run)"
        )
    episodes = list(rec.episodes())
    if not episodes:
        raise RecordingError(f"{rec.path}: holds no complete episode")
    reached = sum(e.reached for e in episodes)
    rs_c = reached / len(episodes)
    rs_p = rs_prev if rs_prev is not None else rec.metadata.get("rs_p")
    if rs_p is None:
        raise RecordingError(f"{rec.path}: RS_p is not in its lineage; pass --rs-prev")
    s_r = collision_states(episodes, k, outcomes)
    if not s_r and fallback:
        outcomes = tuple(fallback)
        s_r = collision_states(episodes, k, outcomes)
    # S_u: states never experienced in any world so far, the application included
    # (docs/design.md: counting only the training visits made relearning fail)
    visits = rec.visits(episodes)  # cut off: the initial visits plus what the episodes show
    return RelearnInputs(
        recording=rec,
        episodes=len(episodes),
        rs_p=float(rs_p),
        rs_c=rs_c,
        rs_d=desired_rate(float(rs_p), rs_c, beta),
        s_r=s_r,
        s_r_from=tuple(outcomes),
        s_u=unexperienced_states(visits),
        visits=visits,
        truncated=rec.truncated,
    )


def relearn(
    source: str | Path,
    out: str | Path,
    config: RelearnConfig | None = None,
    *,
    learn: LearnConfig | None = None,
    world: str | World | None = None,
    rs_prev: float | None = None,
    seed: int = 0,
    protect: Iterable[int] = (),
    judges: Sequence[tuple[str | World, float]] = (),
    noise: NoiseSpec | None = None,
    force: bool = False,
    progress: Progress | None = None,
    should_stop: Callable[[], bool] | None = None,
    writer: str = "inline",
) -> RelearningSummary:
    """Relearn P around its collisions until RS_d or the trial budget; recorded to ``out``
    (``writer``: where the recording is encoded and written, ``recording.Recorder``).

    ``config``: the method's settings (:class:`RelearnConfig`); ``learn``: exploration,
    sensing and evaluation (:func:`relearn_config`'s by default).

    ``noise``: the robot's noise while relearning (None: that of the recording, as its
    world was recorded, or ``learn.noise`` where the config sets one).

    ``protect``: states that are never relearned, neither in S_r nor by its widening
    (e.g. the states of P's successful paths in an earlier world, so that those paths
    stay as they were; ``tools/aliasing_study.py`` measures what that leaves to relearn).

    ``judges``: (world, floor) pairs, each an earlier world with the success rate the
    relearned policy must keep in it. Every evaluation also evaluates the candidate in
    those worlds (on the same evaluation starts); one that keeps every floor ranks above
    one that does not, and among those that keep them the higher rate in this world
    ranks first (among those that do not, the smaller sum of shortfalls). The relearning
    stops only on evaluations that reach RS_d and keep the floors, and hands on the best
    by that rank. Not the paper's method: its robot is in one world and judges P there
    only (docs/REPRODUCTION.md). Empty (the default): the rank is this world's rate.
    """
    cfg = config or RelearnConfig()
    beta, k, max_trials, batch, radius = cfg.beta, cfg.k, cfg.max_trials, cfg.batch, cfg.radius
    values, confirm, widen_stuck, consolidate = (
        cfg.values,
        cfg.confirm,
        cfg.widen_stuck,
        cfg.consolidate,
    )
    s_r_from, fallback_on, use_s_u = cfg.s_r_from, cfg.fallback_on, cfg.use_s_u
    widen_on = s_r_from if cfg.widen_on is None else cfg.widen_on
    if consolidate and not judges:
        raise ValueError("consolidate needs judges")
    if cfg.rehearse and not judges:
        raise ValueError("rehearse needs judges: the worlds to rehearse")
    out = check_output(out, force, (source, world))
    protected = {int(s) for s in protect}
    inp = relearn_inputs(source, k, rs_prev, beta, s_r_from, fallback_on)
    s_r_from = inp.s_r_from
    rec = inp.recording
    pol = load_policy(source)
    spec = pol.spec

    def around(states: set[int]) -> set[int]:
        return state_neighbours(states, spec, radius) if radius else set(states)

    s_r: set[int] = around(set(inp.s_r)) - protected
    if not s_r:
        what = "collision" if s_r_from == ("COLLIDED",) else "/".join(s_r_from).lower()
        why = f"no {what} in {inp.episodes} episodes"
        if inp.s_r:
            why = f"every state around its {what}s is protected"
        raise NothingToRelearn(f"{rec.path}: {why}: nothing to relearn")
    if world is None:
        wd = rec.world_data()
        w = world_from_dict(wd, str(rec.path)) if wd else load_world(rec.world)
    else:
        w = load_world(world) if isinstance(world, str | Path) else world
    learning = learn or relearn_config()
    if noise is not None:
        learning = replace(learning, noise=noise)
    judged = [
        (load_world(jw) if isinstance(jw, str | Path) else jw, float(floor)) for jw, floor in judges
    ]
    for jw, floor in judged:
        if not 0.0 <= floor <= 1.0:
            raise ValueError(f"judge {jw.name}: floor must be in 0..1, got {floor}")
    s_u = set(int(s) for s in inp.s_u) - protected if use_s_u else set()
    meta = run_metadata(
        "relearning", w, seed, learning, spec, pol,
        beta=beta, k=k, rs_p=inp.rs_p, rs_c=inp.rs_c, rs_d=inp.rs_d,
        max_trials=max_trials, s_r_initial=len(s_r), s_u=len(s_u), widen_on=list(widen_on),
        radius=radius, use_s_u=use_s_u, s_u_available=len(inp.s_u), protected=len(protected),
        values=values, confirm=confirm, s_r_from=list(s_r_from), widen_stuck=widen_stuck,
        # only when set, so that a relearning without judges records what it did before
        **({"judges": [[jw.name, floor] for jw, floor in judged]} if judged else {}),
        **({"consolidate": True} if consolidate else {}),
        **({"explore_again": cfg.explore_again} if cfg.explore_again else {}),
        **({"rehearse": cfg.rehearse, "rehearse_by": cfg.rehearse_by, "rehearsal_files":
            [p.name for p in rehearsal_paths(out, [jw for jw, _ in judged])]}
           if cfg.rehearse else {}),
    )  # fmt: skip
    q0 = pol.q
    v0 = inp.visits
    # S_u at the start travels with the file from the first byte on
    s_u_file = {"unexperienced_states.npy": np.array(sorted(s_u), np.int64)}
    recorder = Recorder(
        make_env(w, spec, learning), out, metadata=meta,
        attachments=initial_attachments(q0, v0, **s_u_file), force=force, writer=writer,
    )  # fmt: skip
    rehearsal = (
        Rehearsal.start(out, judged, cfg.rehearse, cfg.rehearse_by, seed=seed, learning=learning,
                        spec=spec, parent=pol, force=force, inputs=(source, world))
        if cfg.rehearse else None
    )  # fmt: skip
    seq = np.random.SeedSequence(seed)
    start_rng, explore_rng, seed_rng = (np.random.default_rng(s) for s in seq.spawn(3))
    q = to_rows(q0)
    visits = np.asarray(v0).tolist()
    learnable = s_r | s_u
    p_actions = [int(a) for a in pol.actions]
    agent = Agent(
        q, visits, learning, explore_rng, policy=p_actions, learnable=learnable,
        update_outside=values == "all",
    )  # fmt: skip
    t0 = time.perf_counter()
    trials = 0
    rate = float("nan")
    curve: list[dict[str, Any]] = []
    widenings = 0
    consolidations: list[dict[str, Any]] = []
    reverted: tuple[int, ...] = ()  # the states the best so far gave back to P
    in_a_row = 0  # evaluations in a row at or above RS_d
    since_best = 0  # evaluations in a row that did not beat the best so far
    stuck_at: int | None = None  # trials when time-outs joined the widening
    rounds = ExplorationRounds(learning, cfg.explore_again)

    # the best evaluated Q so far, P itself to begin with: the policy handed on (the
    # greedy rate swings by tens of points between batches and often stays below P's;
    # docs/design.md)
    def evaluation() -> tuple[float, list[float]]:
        """The candidate's rate in this world and in each judge's."""
        actions = policy_actions()
        rate = evaluate(actions, w, spec, learning).success_rate
        return rate, [evaluate(actions, jw, spec, learning).success_rate for jw, _ in judged]

    floors = [floor for _, floor in judged]

    def kept(judge_rates: list[float]) -> bool:
        return floors_kept(judge_rates, floors)

    def rank(rate: float, judge_rates: list[float]) -> tuple:
        return judged_rank(rate, judge_rates, floors)

    def policy_actions() -> list[int]:  # greedy in S_r and S_u, P's elsewhere
        if values == "s_r":  # Q outside them is P's: its greedy actions are P's
            return [greedy_action(row) for row in q]
        return [greedy_action(q[s]) if s in learnable else a for s, a in enumerate(p_actions)]

    def policy_q(rows: list[int]) -> np.ndarray:  # the Q handed on: learned in ``rows``
        out = np.array(q0, dtype=np.float64, copy=True)  # (S_r and S_u), P's elsewhere
        if rows:
            out[rows] = to_array(q)[rows]
        return out

    def this_round() -> list[dict[str, Any]]:  # the consolidations since the last restart
        return consolidations[rounds.round_from :]

    def consolidations_from() -> float:  # the highest rate one of them started from
        return max((a["from"] for a in this_round()), default=-1.0)

    def wants_consolidation(rate: float, judge_rates: list[float]) -> bool:
        """The candidate reaches RS_d but misses a floor (and consolidation is on)."""
        return consolidate and rate >= inp.rs_d and not kept(judge_rates)

    def try_consolidation(rate: float, judge_rates: list[float]) -> bool:
        """Consolidate the current candidate; whether that reached RS_d and kept the
        floors. A result that ranks above the best so far becomes it."""
        nonlocal reverted
        c = consolidate_policy(p_actions, policy_actions(), w, judged, inp.rs_d, spec, learning)
        attempt: dict[str, Any] = {"trials": trials, "from": rate, "from_judges": judge_rates}
        consolidations.append(attempt)
        if c is None:
            return False
        attempt.update(reverted=len(c.reverted), blocks=c.blocks, evaluations=c.evaluations,
                       success_rate=c.rate, judges=list(c.judges))  # fmt: skip
        if c.rank(floors) > best["rank"]:
            rows = sorted(learnable - set(c.reverted))
            best.update(
                rate=c.rate, trials=trials, episodes=recorder.episodes_written,
                q=policy_q(rows), name="q_best.npy", states=rows, rank=c.rank(floors),
                judges=list(c.judges),
            )  # fmt: skip
            reverted = c.reverted
        return c.rate >= inp.rs_d and kept(list(c.judges))

    initial_rate, judge_rates = evaluation()
    best: dict[str, Any] = {
        "rate": initial_rate, "trials": 0, "episodes": 0, "q": None, "name": "q_initial.npy",
        "rank": rank(initial_rate, judge_rates), "judges": judge_rates,
    }  # fmt: skip

    def episodes() -> Iterator[EpisodeResult]:
        for trial in count():
            agent.epsilon = rounds.epsilon(trial)
            if rehearsal is not None:
                rehearsal.run(agent, trial, judge_rates)
            pose = free_start(w, start_rng)
            yield run_episode(recorder, agent, pose, int(seed_rng.integers(2**63)), recorder)

    def evaluated(ran: TrialCounts, batch_eps: list[EpisodeResult]) -> bool:
        """Evaluate the candidate, keep the best, consolidate; whether to stop; else widen."""
        nonlocal trials, rate, judge_rates, since_best, stuck_at, widen_on, reverted
        nonlocal in_a_row, widenings
        trials = ran.trials
        rate, judge_rates = evaluation()
        point = {"trials": trials, "success_rate": rate, "s_r": len(s_r)}
        curve.append({**point, "judges": judge_rates} if judged else point)
        ranked = rank(rate, judge_rates)
        improved = ranked > best["rank"]
        since_best = 0 if improved else since_best + 1
        if widen_stuck and stuck_at is None and since_best >= widen_stuck:
            stuck_at = trials
            if "TIMEOUT" not in widen_on:
                widen_on = (*widen_on, "TIMEOUT")
        if improved:
            rows = sorted(learnable)
            best.update(
                rate=rate, trials=trials, episodes=recorder.episodes_written,
                q=to_array(q) if values == "s_r" else policy_q(rows), name="q_best.npy",
                states=rows, rank=ranked, judges=judge_rates,
            )  # fmt: skip
            reverted = ()
        done = (
            wants_consolidation(rate, judge_rates)
            and len(this_round()) < CONSOLIDATE_ATTEMPTS
            and rate > consolidations_from()
            and try_consolidation(rate, judge_rates)
        )
        rounds.evaluated(trials, improved, len(consolidations))
        if progress:
            progress(trials, rate)
        in_a_row = in_a_row + 1 if rate >= inp.rs_d and kept(judge_rates) else 0
        if in_a_row >= confirm or done:
            return True
        # widen S_r with the states around the new collisions (SPEC 4 step 6)
        new = around(set(collision_states(batch_eps, k, widen_on))) - s_r - protected
        if new:  # in place: the agent's learnable states are these
            s_r.update(new)
            learnable.update(new)
            widenings += 1
        return False

    try:
        ran = run_trials(
            episodes(), max_trials, should_stop=should_stop, every=batch, on_batch=evaluated
        )
    except BaseException:
        if rehearsal is not None:
            rehearsal.close()
        raise
    outcomes, interrupted = ran.outcomes, ran.interrupted
    try:
        # the budget ran out: the relearning has converged where it has, so its last
        # candidate is consolidated too unless one already reached RS_d and the floors
        if (
            not (ran.interrupted or ran.ended)
            and wants_consolidation(rate, judge_rates)
            and not (best["rate"] >= inp.rs_d and best["rank"][0] == 1)
            and not (consolidations and consolidations[-1]["trials"] == trials)
        ):
            try_consolidation(rate, judge_rates)
    except KeyboardInterrupt:
        interrupted = True
    q_final = to_array(q)
    # hand on the best evaluated Q (P itself if nothing beat it) when the last evaluation
    # fell below it
    # (also when no evaluation ran: rate is NaN)
    keep_best = not (rate == rate and rank(rate, judge_rates) >= best["rank"])
    policy_rate = best["rate"] if keep_best else rate
    policy_judges = best["judges"] if keep_best else judge_rates
    last = "q_final.npy" if values == "s_r" else "q_policy.npy"
    summary = RelearningSummary(
        output=str(out),
        world=w.name,
        noise=meta["noise"],
        noise_note=noise_note(meta["noise"], pol),
        source=str(rec.path),
        rs_p=inp.rs_p,
        rs_c=inp.rs_c,
        rs_d=inp.rs_d,
        beta=beta,
        k=k,
        s_r_initial=meta["s_r_initial"],
        s_r=len(s_r),
        s_u=len(s_u),
        trials=trials,
        episodes=recorder.episodes_written,
        success_rate=outcomes["REACHED"] / trials if trials else 0.0,
        final_success_rate=None if rate != rate else rate,
        reached_rs_d=bool(policy_rate is not None and policy_rate >= inp.rs_d),
        # the policy this relearning hands on (runs.load_policy): the Q at the end, or the
        # Q after the first policy_episodes episodes when an earlier evaluation was better
        initial_success_rate=initial_rate,
        policy=best["name"] if keep_best else last,
        values=values,
        policy_success_rate=policy_rate,
        policy_trials=best["trials"] if keep_best else trials,
        policy_episodes=best["episodes"] if keep_best else recorder.episodes_written,
        widenings=widenings,
        stuck_at=stuck_at,
        # only when set, so that a relearning without them records what it did before
        consolidations=consolidations if consolidate else None,
        explore_restarts=rounds.restarts if cfg.explore_again else None,
        policy_reverted=(len(reverted) if keep_best else 0) if consolidate else None,
        judges=[
            {"world": jw.name, "floor": floor, "success_rate": r}
            for (jw, floor), r in zip(judged, policy_judges, strict=True)
        ]
        if judged
        else None,
        curve=curve,
        outcomes=outcomes,
        wall_time=time.perf_counter() - t0,
        interrupted=interrupted,
        source_truncated=inp.truncated,
        rehearsal=None if rehearsal is None else rehearsal.finish(interrupted),
    )
    attachments = {
        "q_final.npy": q_final,
        "visits_final.npy": np.array(visits, dtype=np.int64),
        "relearn_states.npy": np.array(sorted(s_r), dtype=np.int64),
    }
    if values == "all":
        rows = sorted(learnable)
        attachments["q_policy.npy"] = policy_q(rows)
        # the states whose learned rows the policy handed on has (rebuild.rebuild_faithful
        # makes it from the replayed Q and q_initial.npy)
        handed = best.get("states", []) if keep_best else rows
        attachments["policy_states.npy"] = np.array(handed, dtype=np.int64)
    if keep_best and best["q"] is not None:
        attachments["q_best.npy"] = best["q"]
    if rehearsal is not None:
        attachments[REHEARSAL_SCHEDULE] = rehearsal.schedule_array()
    recorder.finish(attachments=attachments, result=summary.result())
    return summary
