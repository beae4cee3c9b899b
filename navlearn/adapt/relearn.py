"""The adaptation step from a recording: ``navlearn relearn`` (paper section 4, steps 4-6 of the method (docs/method.md)).

From a recording of policy P applied in a world: RS_c from its episodes, RS_p from its
lineage, RS_d by equation (2), S_r from its failures, S_u from its visit counts
(:func:`relearn_inputs`). Then the paper's loop (:class:`~navlearn.adapt.loop.Relearning`)
with the extensions the config turns on (:func:`extensions`), recorded whole (phase
``relearning``), lineage included (:func:`relearn`).
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from navlearn.adapt.config import RelearnConfig
from navlearn.adapt.extension import Extension
from navlearn.adapt.extensions.confirm import ConfirmRule
from navlearn.adapt.extensions.consolidate import ConsolidateRule
from navlearn.adapt.extensions.explore_again import ExploreAgainRule
from navlearn.adapt.extensions.fallback import failure_states
from navlearn.adapt.extensions.judges import JudgesRule
from navlearn.adapt.extensions.rehearse import RehearseRule
from navlearn.adapt.extensions.values import ValuesEverywhereRule
from navlearn.adapt.extensions.widen import WidenRule
from navlearn.adapt.loop import Relearning
from navlearn.adapt.monitor import desired_rate, unexperienced_states
from navlearn.adapt.relearn_summary import RelearningSummary
from navlearn.adapt.runfile import RelearnRun, RunFile, noise_name, preset
from navlearn.errors import RecordingError
from navlearn.learn.learner import LearnConfig, Progress, make_env
from navlearn.learn.qlearning import to_array
from navlearn.learn.runs import (
    Policy,
    check_output,
    initial_attachments,
    load_policy,
    noise_note,
    run_metadata,
)
from navlearn.record.recorder import Recorder, recording_run
from navlearn.replay.reader import Recording, open_recording
from navlearn.settings import SettingError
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
    path: str | Path, config: RelearnConfig | None = None, rs_prev: float | None = None
) -> RelearnInputs:
    """RS_p, RS_c, RS_d, S_r and S_u from an application recording alone (S_r by the
    config's ``s_r_from``, and its fallback where those give none)."""
    cfg = config or RelearnConfig()
    rec = open_recording(path)
    if rec.phase != "application":
        raise RecordingError(
            f"{rec.path}: a {rec.phase or 'unknown'}-phase recording; relearn needs a recording "
            "of a fixed policy applied in a world (navlearn run)"
        )
    episodes = list(rec.episodes())
    if not episodes:
        raise RecordingError(f"{rec.path}: holds no complete episode")
    rs_c = sum(e.reached for e in episodes) / len(episodes)
    rs_p = rs_prev if rs_prev is not None else rec.metadata.get("rs_p")
    if rs_p is None:
        raise RecordingError(f"{rec.path}: RS_p is not in its lineage; pass --rs-prev")
    s_r, outcomes = failure_states(episodes, cfg.k, cfg.s_r_from, cfg.fallback)
    # S_u: states never experienced in any world so far, the application included
    visits = rec.visits(episodes)  # cut off: the initial visits plus what the episodes show
    return RelearnInputs(
        recording=rec, episodes=len(episodes), rs_p=float(rs_p), rs_c=rs_c,
        rs_d=desired_rate(float(rs_p), rs_c, cfg.beta), s_r=s_r, s_r_from=tuple(outcomes),
        s_u=unexperienced_states(visits), visits=visits, truncated=rec.truncated,
    )  # fmt: skip


def extensions(
    cfg: RelearnConfig,
    judged: list[tuple[World, float]],
    *,
    out: Path,
    parent: Policy,
    force: bool,
    inputs: tuple[Any, ...],
) -> list[Extension]:
    """The rules the config turns on, in the order the loop calls them (the order their
    metadata is recorded in, too)."""
    for what in cfg.judged_rules() if not judged else []:
        raise SettingError(f"{what}: needs judges, the earlier worlds ([judges], adapt only)")
    rules: list[Extension | None] = [
        None if cfg.values_everywhere is None else ValuesEverywhereRule(cfg.values_everywhere),
        None if cfg.confirm is None else ConfirmRule(cfg.confirm),
        None if cfg.widen is None else WidenRule(cfg.widen),
        JudgesRule(judged) if judged else None,
        None if cfg.consolidate is None else ConsolidateRule(cfg.consolidate, judged),
        None if cfg.explore_again is None else ExploreAgainRule(cfg.explore_again),
        None
        if cfg.rehearse is None
        else RehearseRule(cfg.rehearse, judged, out, parent, force, inputs),
    ]
    return [r for r in rules if r is not None]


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
    memory: Sequence[dict[str, Any]] = (),
    judge_seed: int | None = None,
    noise: NoiseSpec | None = None,
    force: bool = False,
    progress: Progress | None = None,
    should_stop: Callable[[], bool] | None = None,
    writer: str = "inline",
) -> RelearningSummary:
    """Relearn P around its failures until RS_d or the trial budget; recorded to ``out``
    (``writer``: where the recording is encoded and written, ``Recorder``).

    ``config``: the method's settings (default: the ``paper`` preset's); ``learn``:
    exploration, sensing and evaluation (:func:`relearn_config`'s by default); ``noise``:
    the robot's noise while relearning (None: that of the recording, or ``learn.noise``).
    ``protect``: states never relearned, neither in S_r nor by its widening. ``judges``:
    (world, floor) pairs, earlier worlds whose rates the relearned policy must keep
    (:mod:`navlearn.adapt.extensions.judges`; empty: judged in its own world only).
    ``memory``: what each judge's world was mapped from, when the judges are maps of
    the earlier worlds (:mod:`navlearn.adapt.extensions.memory`), recorded as metadata;
    ``judge_seed``: the seed of the evaluation starts in the judges' worlds (None: the
    evaluation's own).
    """
    cfg = config or preset("paper").relearn
    out = check_output(out, force, (source, world))
    protected = {int(s) for s in protect}
    inp = relearn_inputs(source, cfg, rs_prev)
    rec = inp.recording
    pol = load_policy(source)
    w = _world_of(rec, world)
    learning = learn or relearn_config()
    if noise is not None:
        learning = replace(learning, noise=noise)
    judged = _judged(judges)
    loop = _loop(cfg, inp, pol, w, learning, judged, protected, seed, out=out, force=force,
                 inputs=(source, world))  # fmt: skip
    if judge_seed is not None:
        loop.judging = replace(learning, eval_seed=judge_seed)
    if memory:
        loop.recorded["memory"] = list(memory)
    meta = run_metadata("relearning", w, seed, learning, pol.spec, pol, **loop.recorded)
    # S_u at the start travels with the file from the first byte on
    s_u_file = {"unexperienced_states.npy": np.array(sorted(loop.s_u), np.int64)}
    where = world.name if isinstance(world, World) else world
    run = RelearnRun(seed=seed, noise=noise_name(noise), world=where, rs_prev=rs_prev)
    with recording_run("relearn", RunFile("relearn", run, cfg).toml()):
        recorder = Recorder(
            make_env(w, pol.spec, learning), out, metadata=meta,
            attachments=initial_attachments(pol.q, inp.visits, **s_u_file), force=force,
            writer=writer,
        )  # fmt: skip
        ran, interrupted = loop.run(recorder, should_stop, progress)
    summary = _summary(loop, inp, pol, cfg, meta, out, ran.outcomes, interrupted)
    recorder.finish(attachments=_attachments(loop), result=summary.result())
    return summary


def _world_of(rec: Recording, world: str | World | None) -> World:
    """The world to relearn in: ``world``, else the recording's own."""
    if world is None:
        wd = rec.world_data()
        return world_from_dict(wd, str(rec.path)) if wd else load_world(rec.world)
    return load_world(world) if isinstance(world, str | Path) else world


def _judged(judges: Sequence[tuple[str | World, float]]) -> list[tuple[World, float]]:
    judged = [
        (load_world(jw) if isinstance(jw, str | Path) else jw, float(floor)) for jw, floor in judges
    ]
    for jw, floor in judged:
        if not 0.0 <= floor <= 1.0:
            raise ValueError(f"judge {jw.name}: floor must be in 0..1, got {floor}")
    return judged


def _loop(
    cfg: RelearnConfig,
    inp: RelearnInputs,
    pol: Policy,
    w: World,
    learning: LearnConfig,
    judged: list[tuple[World, float]],
    protected: set[int],
    seed: int,
    **rule_kw: Any,
) -> Relearning:
    """The paper's loop over this relearning's S_r and S_u, with its extensions."""
    rules = extensions(cfg, judged, parent=pol, **rule_kw)
    s_u = {int(s) for s in inp.s_u} - protected if cfg.use_s_u else set()
    # the keys every relearning records, in the order recordings have them; the
    # extensions' prepare hooks set their own
    recorded: dict[str, Any] = {
        "beta": cfg.beta, "k": cfg.k, "rs_p": inp.rs_p, "rs_c": inp.rs_c, "rs_d": inp.rs_d,
        "max_trials": cfg.trials, "s_r_initial": None, "s_u": len(s_u),
        "widen_on": list(cfg.s_r_from), "radius": cfg.radius, "use_s_u": cfg.use_s_u,
        "s_u_available": len(inp.s_u), "protected": len(protected), "values": "s_r",
        "confirm": 1, "s_r_from": list(inp.s_r_from), "widen_stuck": 0,
    }  # fmt: skip
    loop = Relearning(
        world=w, spec=pol.spec, learning=learning, q0=pol.q, visits0=inp.visits, s_r=set(),
        s_u=s_u, rs_d=inp.rs_d, k=cfg.k, max_trials=cfg.trials, batch=cfg.batch,
        radius=cfg.radius, protected=protected, extensions=rules, seed=seed,
        recorded=recorded, widen_on=cfg.s_r_from,
    )  # fmt: skip
    loop.s_r.update(loop.around(set(inp.s_r)) - protected)
    if not loop.s_r:
        what = "collision" if inp.s_r_from == ("COLLIDED",) else "/".join(inp.s_r_from).lower()
        why = f"no {what} in {inp.episodes} episodes"
        if inp.s_r:
            why = f"every state around its {what}s is protected"
        raise NothingToRelearn(f"{inp.recording.path}: {why}: nothing to relearn")
    loop.learnable.update(loop.s_r)
    recorded["s_r_initial"] = len(loop.s_r)
    return loop


def _summary(
    loop: Relearning,
    inp: RelearnInputs,
    pol: Policy,
    cfg: RelearnConfig,
    meta: dict[str, Any],
    out: Path,
    outcomes: dict[str, int],
    interrupted: bool,
) -> RelearningSummary:
    """What the relearning did and the policy it hands on (the best evaluated one when
    the last evaluation fell below it; P itself if nothing beat it)."""
    best = loop.best
    assert best is not None and loop.recorder is not None
    keep = loop.keeps_best()
    episodes = loop.recorder.episodes_written
    added: dict[str, Any] = {"stuck_at": None}
    for ext in loop.extensions:
        added.update(ext.summary(loop, keep))
    policy_rate = best.rate if keep else loop.rate
    return RelearningSummary(
        output=str(out), world=loop.world.name, noise=meta["noise"],
        noise_note=noise_note(meta["noise"], pol), source=str(inp.recording.path),
        rs_p=inp.rs_p, rs_c=inp.rs_c, rs_d=inp.rs_d, beta=cfg.beta, k=cfg.k,
        s_r_initial=meta["s_r_initial"], s_r=len(loop.s_r), s_u=len(loop.s_u),
        trials=loop.trials, episodes=episodes,
        success_rate=outcomes["REACHED"] / loop.trials if loop.trials else 0.0,
        final_success_rate=None if loop.rate != loop.rate else loop.rate,
        reached_rs_d=bool(policy_rate >= inp.rs_d), initial_success_rate=loop.initial_rate,
        policy=best.name if keep else loop.hands_on, values=meta["values"],
        policy_success_rate=policy_rate, policy_trials=best.trials if keep else loop.trials,
        policy_episodes=best.episodes if keep else episodes, widenings=loop.widenings,
        curve=loop.curve, outcomes=outcomes, wall_time=loop.wall_time(),
        interrupted=interrupted, source_truncated=inp.truncated, **added,
    )  # fmt: skip


# the order a relearning's final attachments are written in (a recording's bytes)
_FILE_ORDER = ("q_final.npy", "visits_final.npy", "relearn_states.npy", "q_policy.npy",
               "policy_states.npy", "q_best.npy")  # fmt: skip


def _attachments(loop: Relearning) -> dict[str, np.ndarray]:
    """The relearning's final attachments: Q, visits and S_r at the end, the best
    evaluated Q when it is handed on, and what the extensions add."""
    assert loop.best is not None
    keep = loop.keeps_best()
    files = {
        "q_final.npy": to_array(loop.q),
        "visits_final.npy": np.array(loop.visits, dtype=np.int64),
        "relearn_states.npy": np.array(sorted(loop.s_r), dtype=np.int64),
    }
    if keep and loop.best.q is not None:
        files["q_best.npy"] = loop.best.q
    for ext in loop.extensions:
        files.update(ext.attachments(loop, keep))
    rank = {name: i for i, name in enumerate(_FILE_ORDER)}
    return dict(sorted(files.items(), key=lambda kv: rank.get(kv[0], len(rank))))
