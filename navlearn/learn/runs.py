"""Recorded run phases: learning (``train``) and application (``run``) in one world.

Each function opens one recording (docs/recording.md: one file = one phase in one world), runs the
learner with the :class:`navlearn.record.recorder.Recorder` wrapped around its environment,
and closes the file with the final Q-table, visit counts and the result, also when the
run was stopped early (a signal handler's ``should_stop``).
"""

from __future__ import annotations

import signal
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from navlearn import __version__
from navlearn.codes import N_ACTIONS, Outcome
from navlearn.errors import PolicyError, RecordingError
from navlearn.learn.learner import (
    APPLY_TRIALS,
    TRAIN_TRIALS,
    LearnConfig,
    Progress,
    apply_policy,
    make_env,
    train,
)
from navlearn.learn.qlearning import greedy_policy, new_q, new_visits
from navlearn.learn.summaries import ApplicationSummary, TrainingSummary
from navlearn.record.recorder import Recorder, sha256_file
from navlearn.replay.reader import open_recording
from navlearn.replay.rebuild import rebuild_faithful
from navlearn.sim.noise import OFF, NoiseSpec
from navlearn.sim.world import World, load_world
from navlearn.state.quantizer import QuantizerSpec, default_spec
from navlearn.validate import input_files, load_npy_file, output_path, q_table


@dataclass
class Policy:
    """A policy P and where it came from: Q, visits, the spec, lineage."""

    q: np.ndarray
    visits: np.ndarray
    spec: QuantizerSpec
    source: Path
    sha256: str
    metadata: dict[str, Any]  # the source recording's metadata ({} for a .npy)
    result: dict[str, Any]  # the source recording's result ({} for a .npy or a cut-off file)

    @property
    def success_rate(self) -> float | None:
        """The rate P reached where it was made (RS_p for the next world), if known."""
        for key in ("policy_success_rate", "final_success_rate", "greedy_success_rate"):
            if self.result.get(key) is not None:
                return float(self.result[key])
        return None

    @property
    def actions(self) -> np.ndarray:
        return greedy_policy(self.q)


def recorded_noise(metadata: dict[str, Any]) -> NoiseSpec | None:
    """The noise a recording was made with (None for no recording: a .npy policy); a
    recording from before noise existed had none."""
    if not metadata:
        return None
    data = metadata.get("noise")
    return OFF if data is None else NoiseSpec.from_dict(data)


def noise_note(used: dict[str, Any], policy: Policy) -> str | None:
    """A line saying that a run's noise differs from that of the recording its policy
    comes from (allowed: a mismatch given on purpose), or None."""
    theirs = recorded_noise(policy.metadata)
    ours = NoiseSpec.from_dict(used)
    if theirs is None or theirs == ours:
        return None
    return f"{policy.source.name} was recorded with noise {theirs.label}"


def rate_text(rate: float | None) -> str:
    """A success rate as a percentage; "n/a" where there is none (no evaluation yet)."""
    return "n/a" if rate is None else f"{rate:.1%}"


def load_policy(path: str | Path) -> Policy:
    """A policy from a recording (its ``q_final.npy``, or the ``q_best.npy`` its result
    names as its policy, or rebuilt if the file was cut off) or from a ``.npy`` Q-table
    of shape (states, 9)."""
    p = Path(path)
    if not p.exists():
        raise PolicyError(f"{p}: no such policy file")
    if p.is_dir():
        raise PolicyError(f"{p}: a folder, not a policy file")
    if p.suffix == ".npy":
        q = load_npy_file(p, str(p), PolicyError)
        if q.ndim == 2 and q.shape[1] == N_ACTIONS and q.shape[0] != default_spec().n_states:
            raise PolicyError(
                f"{p}: {q.shape[0]} states, but the default state space has "
                f"{default_spec().n_states}"
            )
        spec = default_spec()
        q = q_table(q, spec.n_states, str(p), PolicyError)
        return Policy(q.astype(np.float64), new_visits(q.shape[0]), spec, p, sha256_file(p), {}, {})
    try:
        rec = open_recording(p)
    except RecordingError as exc:
        raise PolicyError(f"unusable policy: {exc}") from None
    spec = rec.spec()
    # a relearning may hand on an earlier, better evaluated Q (navlearn.adapt.relearn)
    q_rec: np.ndarray | None = rec.attachment(rec.policy_name)
    visits: np.ndarray | None = rec.attachment("visits_final.npy")
    if q_rec is None:  # cut off before it was closed: rebuild from what it holds
        rb = rebuild_faithful([p])
        q, visits = rb.q, rb.visits
    else:
        q = q_rec
    if visits is None:
        visits = new_visits(spec.n_states)
    if q.shape != (spec.n_states, N_ACTIONS):
        raise PolicyError(
            f"{p}: q_final.npy has shape {q.shape}, expected ({spec.n_states}, {N_ACTIONS})"
        )
    return Policy(q, visits, spec, p, sha256_file(p), rec.metadata, rec.result)


def run_metadata(
    phase: str,
    world: World,
    seed: int,
    config: LearnConfig,
    spec: QuantizerSpec,
    parent: Policy | None = None,
    **extra: Any,
) -> dict[str, Any]:
    """The ``navlearn`` metadata record of a recording (docs/recording.md)."""
    noise = world.noise if config.noise is None else config.noise
    meta: dict[str, Any] = {
        "version": __version__,
        "phase": phase,
        "world": world.name,
        "world_data": world.with_noise(noise).to_dict(),
        "noise": noise.to_dict(),
        "seed": seed,
        "alpha": config.alpha,
        "gamma": config.gamma,
        "epsilon": {
            "start": config.epsilon_start,
            "end": config.epsilon_end,
            "decay_trials": config.epsilon_decay_trials,
        },
        "quantizer": spec.to_dict(),
        "config": config.to_dict(),
        "beta": extra.pop("beta", None),  # the adaptability rate; relearning only
    }
    if parent is not None:
        meta["parent"] = parent.source.name
        meta["parent_sha256"] = parent.sha256
        lineage = list(parent.metadata.get("lineage", []))
        if parent.metadata:
            lineage.append(
                {
                    "file": parent.source.name,
                    "sha256": parent.sha256,
                    "phase": parent.metadata.get("phase"),
                    "world": parent.metadata.get("world"),
                    **{
                        k: parent.metadata[k]
                        for k in ("rs_p", "rs_c", "rs_d")
                        if k in parent.metadata
                    },
                }
            )
        meta["lineage"] = lineage
    meta.update({k: v for k, v in extra.items() if v is not None})
    return meta


class StopFlag:
    """Set by SIGINT or SIGTERM; the run loops stop after the trial in progress."""

    def __init__(self) -> None:
        self.requested = False
        self.signal: int | None = None

    def __call__(self) -> bool:
        return self.requested


@contextmanager
def graceful_stop() -> Iterator[StopFlag]:
    """Turn the first SIGINT/SIGTERM into a request to stop (after the trial in progress);
    a second one, of either kind, raises KeyboardInterrupt where the run is."""
    flag = StopFlag()

    def handler(signum: int, frame: Any) -> None:
        if flag.requested:
            # the second SIGINT or SIGTERM: end the episode in progress now (the loops
            # roll it back and close the file with the complete episodes)
            raise KeyboardInterrupt
        flag.requested = True
        flag.signal = signum

    old = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield flag
    finally:
        for s, h in old.items():
            signal.signal(s, h)


def initial_attachments(q0: np.ndarray, v0: np.ndarray, **extra: np.ndarray) -> dict[str, Any]:
    """The attachments a recording starts with: the Q-table and visit counts it starts
    from (and ``extra``, e.g. S_u), so that a file cut off at any point still has them."""
    return {"q_initial.npy": q0, "visits_initial.npy": v0, **extra}


def check_output(out: str | Path, force: bool, inputs: tuple[Any, ...] = ()) -> Path:
    """The output path, refusing to overwrite an existing recording without ``force``
    and, even with it, any of ``inputs`` (policies, world files: same path or inode)."""
    return output_path(out, force, input_files(*(i for i in inputs if isinstance(i, str | Path))))


def record_training(
    world: str | World,
    out: str | Path,
    *,
    seed: int = 0,
    trials: int = TRAIN_TRIALS,
    until: float | None = None,
    min_trials: int = 0,
    config: LearnConfig | None = None,
    spec: QuantizerSpec | None = None,
    init: str | Path | None = None,
    force: bool = False,
    progress: Progress | None = None,
    should_stop: Callable[[], bool] | None = None,
    writer: str = "inline",
) -> TrainingSummary:
    """Learn in a world, recording every episode to ``out``; the run's summary.

    ``writer``: where the recording is encoded and written (``Recorder``).
    """
    w = load_world(world) if isinstance(world, str | Path) else world
    out = check_output(out, force, (world, init))
    config = config or LearnConfig()
    parent = load_policy(init) if init else None
    spec = parent.spec if parent else (spec or default_spec())
    q0 = parent.q if parent else new_q(spec.n_states)
    v0 = parent.visits if parent else new_visits(spec.n_states)
    meta = run_metadata(
        "learning", w, seed, config, spec, parent, trials=trials, until=until, min_trials=min_trials
    )
    rec = Recorder(
        make_env(w, spec, config), out, metadata=meta, attachments=initial_attachments(q0, v0),
        force=force, writer=writer,
    )  # fmt: skip
    res = train(
        w,
        spec=spec,
        config=config,
        seed=seed,
        trials=trials,
        until=until,
        min_trials=min_trials,
        q_init=q0,
        visits_init=v0,
        env=rec,
        progress=progress,
        should_stop=should_stop,
    )
    reached = res.outcomes["REACHED"]
    greedy = None if np.isnan(res.greedy_success_rate) else res.greedy_success_rate
    summary = TrainingSummary(
        output=str(out), world=w.name, noise=meta["noise"], seed=seed,
        trials=res.trials, episodes=rec.episodes_written, decisions=rec.decisions_written,
        success_rate=reached / res.trials if res.trials else 0.0, greedy_success_rate=greedy,
        curve=res.curve, outcomes=res.outcomes, wall_time=res.wall_time,
        interrupted=res.interrupted,
    )  # fmt: skip
    rec.finish(
        attachments={"q_final.npy": res.q, "visits_final.npy": res.visits},
        result=summary.result(),
    )
    return summary


def record_application(
    world: str | World,
    policy: str | Path | Policy,
    out: str | Path,
    *,
    seed: int = 0,
    trials: int = APPLY_TRIALS,
    config: LearnConfig | None = None,
    force: bool = False,
    progress: Progress | None = None,
    should_stop: Callable[[], bool] | None = None,
    monitor: Any = None,
    min_trials: int = 0,
    eval_starts: bool = False,
    extra_meta: dict[str, Any] | None = None,
    writer: str = "inline",
    rs_p: float | None = None,
) -> ApplicationSummary:
    """Apply a fixed policy P (greedy, no learning) in a world, recorded as POLICY actions.

    With a ``monitor`` (:class:`navlearn.adapt.monitor.ChangeMonitor`) the run stops once it
    has declared a change and at least ``min_trials`` trials were run (so that RS_c is
    measured on enough trials). ``eval_starts`` uses the fixed evaluation starts.
    ``rs_p``, recorded for a relearning from this recording, is the rate P is compared
    against (default: P's own; ``adapt --cycles`` gives the rate of the world before).
    """
    on_episode = None
    if monitor is not None:

        def on_episode(res: Any) -> bool:
            return monitor.update(res.outcome == Outcome.REACHED) and monitor.trials >= min_trials

    w = load_world(world) if isinstance(world, str | Path) else world
    src = policy.source if isinstance(policy, Policy) else policy
    out = check_output(out, force, (world, src))
    config = config or LearnConfig()
    pol = policy if isinstance(policy, Policy) else load_policy(policy)
    if config.noise is None and recorded_noise(pol.metadata) is not None:
        # the noise of the recording P comes from, unless asked for another
        config = replace(config, noise=recorded_noise(pol.metadata))
    rs_p = pol.success_rate if rs_p is None else rs_p
    meta = run_metadata(
        "application",
        w,
        seed,
        config,
        pol.spec,
        pol,
        trials=trials,
        rs_p=rs_p,
        **(extra_meta or {}),
    )
    rec = Recorder(
        make_env(w, pol.spec, config), out, metadata=meta,
        attachments=initial_attachments(pol.q, pol.visits), force=force, writer=writer,
    )  # fmt: skip
    res = apply_policy(
        w,
        pol.actions,
        spec=pol.spec,
        config=config,
        seed=seed,
        trials=trials,
        q=pol.q,
        visits_init=pol.visits,
        env=rec,
        progress=progress,
        on_episode=on_episode,
        should_stop=should_stop,
        eval_starts=eval_starts,
    )
    summary = ApplicationSummary(
        output=str(out), world=w.name, noise=meta["noise"], seed=seed, policy=str(pol.source),
        trials=res.trials, episodes=rec.episodes_written, decisions=rec.decisions_written,
        success_rate=res.success_rate, outcomes=res.outcomes, wall_time=res.wall_time,
        interrupted=res.interrupted, noise_note=noise_note(meta["noise"], pol),
        # absent from the summary without a monitor
        change_detected=None if monitor is None else monitor.changed,
        detected_at=None if monitor is None else monitor.alarm_at,
    )  # fmt: skip
    rec.finish(
        attachments={"q_final.npy": pol.q, "visits_final.npy": res.visits},
        result=summary.result(),
    )
    return summary
