"""Rebuilding Q-tables from recordings alone (the docs/recording.md invariant).

Faithful: from ``q_initial.npy``, replay every recorded ``learned`` transition in log
order through :func:`navlearn.learn.qlearning.td_update`, the function learning itself calls;
the result equals ``q_final.npy``. Several recordings of one lineage replay in order.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from navlearn.codes import N_ACTIONS
from navlearn.errors import RecordingError
from navlearn.learn.learner import evaluate
from navlearn.learn.qlearning import greedy_policy, td_update, to_array, to_rows
from navlearn.replay.reader import Recording, open_recording
from navlearn.sim.noise import episode_noise
from navlearn.sim.sensors import SensorGeometry, sense
from navlearn.sim.world import load_world, world_from_dict
from navlearn.state.quantizer import Quantizer

REHEARSAL_SCHEDULE = "rehearsal_schedule.npy"  # (judge, trial) per rehearsal episode


def rehearsal_streams(rec: Recording) -> tuple[list[tuple[int, int]], list[Iterator[Any]]]:
    """A rehearsed relearning's schedule and its rehearsal recordings' episodes
    (``navlearn.adapt.extensions.rehearse``); ([], []) for any other recording. Checked: the
    recordings are files beside ``rec`` named in its metadata, and the schedule is
    (judge, trial) pairs in trial order whose counts are the recordings' episodes."""
    names = rec.metadata.get("rehearsal_files")
    if not names:
        return [], []
    if not isinstance(names, list) or not all(
        isinstance(n, str) and n and Path(n).name == n and not n.startswith(".") for n in names
    ):
        raise RecordingError(f"{rec.path}: rehearsal_files must be file names beside it")
    sched = rec.attachment(REHEARSAL_SCHEDULE)
    if sched is None:
        raise RecordingError(
            f"{rec.path}: a rehearsed relearning without {REHEARSAL_SCHEDULE} (cut off?): "
            "its rehearsal episodes cannot be replayed in order"
        )
    if sched.ndim != 2 or sched.shape[1] != 2 or not np.issubdtype(sched.dtype, np.integer):
        raise RecordingError(f"{rec.path}: {REHEARSAL_SCHEDULE} is not (n, 2) integers")
    pairs = [(int(j), int(t)) for j, t in sched.tolist()]
    if any(not 0 <= j < len(names) or t < 0 for j, t in pairs) or any(
        b[1] < a[1] for a, b in zip(pairs, pairs[1:], strict=False)
    ):
        raise RecordingError(f"{rec.path}: {REHEARSAL_SCHEDULE} names no judge or is out of order")
    recs = [open_recording(rec.path.parent / n) for n in names]
    return pairs, [iter(r.episodes()) for r in recs]


def _scheduled(
    rec: Recording, schedule: list[tuple[int, int]], streams: list[Iterator[Any]], at: int
) -> Any:
    """The rehearsal episode ``schedule[at]`` names, from its recording's stream."""
    ep = next(streams[schedule[at][0]], None)
    if ep is None:
        raise RecordingError(
            f"{rec.path}: its schedule names more rehearsal episodes than "
            f"{rec.metadata['rehearsal_files'][schedule[at][0]]} holds"
        )
    return ep


@dataclass
class RebuildResult:
    """The rebuilt Q-table and visit counts, and how they compare with the recording.

    ``policy``: the attachment the last recording hands on when it is a relearning with a
    result (None otherwise); ``q_policy``: that table rebuilt (``q`` when it is
    q_final.npy; None when the result does not say after which episode it was taken).
    """

    q: np.ndarray
    visits: np.ndarray
    policy: str | None = None
    q_policy: np.ndarray | None = None
    decisions: int = 0
    updates: int = 0
    episodes: int = 0
    files: list[dict[str, Any]] = field(default_factory=list)  # per file: checked, max error
    truncated: bool = False

    @property
    def matches(self) -> bool | None:
        """True when every file's q_final was checked and matched; None if none could be."""
        checked = [f["matches"] for f in self.files if f["matches"] is not None]
        return all(checked) if checked else None


def replay_episode(
    ep: Any,
    q_rows: list[list[float]],
    visits: list[list[int]],
    alpha: float,
    gamma: float,
    touched: dict[tuple[int, int], tuple[int, int]] | None = None,
    last_touch: dict[tuple[int, int], tuple[int, int]] | None = None,
) -> int:
    """Replay one recorded episode's decisions into ``q_rows`` and ``visits`` (in place):
    every ``learned`` transition through ``td_update``; the number of updates. ``touched``
    and ``last_touch`` note each (s, a)'s first and last update as (episode, step)."""
    s_l = ep.states.tolist()
    a_l = ep.actions.tolist()
    r_l = ep.rewards.tolist()
    n_l = ep.next_states.tolist()
    learned = ep.learned.tolist()
    last = ep.steps - 1
    term = ep.terminated
    upd = 0
    for i in range(ep.steps):
        s, a = s_l[i], a_l[i]
        visits[s][a] += 1
        if learned[i]:
            td_update(q_rows, s, a, r_l[i], n_l[i], term and i == last, alpha, gamma)
            upd += 1
            if touched is not None and (s, a) not in touched:
                touched[(s, a)] = (ep.index, i)
            if last_touch is not None:
                last_touch[(s, a)] = (ep.index, i)
    return upd


def rebuild_faithful(paths: Sequence[str | Path], tolerance: float = 1e-12) -> RebuildResult:
    """Replay the learned transitions of ``paths`` (one lineage, in order).

    ``q`` is the Q-table at the end of the last recording. A relearning recording that
    handed on an earlier Q (its result's ``policy``) is checked against that too
    (``policy_matches``), and the next recording goes on from it.
    """
    if not paths:
        raise RecordingError("no recording given")
    q_rows: list[list[float]] | None = None
    visits: list[list[int]] | None = None
    out = RebuildResult(np.zeros(0), np.zeros(0))
    for n_path, path in enumerate(paths, start=1):
        rec = open_recording(path)
        cfg = rec.metadata.get("config") or {}
        alpha = float(rec.metadata.get("alpha", cfg.get("alpha", 0.25)))
        gamma = float(rec.metadata.get("gamma", cfg.get("gamma", 0.9)))
        q0 = rec.attachment("q_initial.npy")
        if q0 is None:
            raise RecordingError(f"{rec.path}: no q_initial.npy attachment: cannot rebuild")
        v0 = rec.attachment("visits_initial.npy")
        if q_rows is None:
            q_rows = to_rows(q0)
            visits = np.asarray(v0 if v0 is not None else np.zeros(q0.shape, np.int64)).tolist()
        elif (
            q0.shape != (len(q_rows), N_ACTIONS)
            or np.max(np.abs(q0 - to_array(q_rows))) > tolerance
        ):
            raise RecordingError(
                f"{rec.path}: its q_initial.npy is not the Q-table the previous recording ended with "
                "(recordings must be one lineage, in order)"
            )
        assert visits is not None
        touched: dict[tuple[int, int], tuple[int, int]] = {}  # (s, a) -> first (episode, step)
        last_touch: dict[tuple[int, int], tuple[int, int]] = {}  # (s, a) -> last (episode, step)
        upd = 0
        # a relearning that hands on an earlier Q: the lineage goes on from the Q after
        # its first policy_episodes episodes
        handed_on = rec.policy_name != "q_final.npy"
        policy_at = int(rec.result.get("policy_episodes", -1)) if handed_on else -1
        # policy_episodes 0: P itself was handed on (q_initial.npy)
        snapshot = [row[:] for row in q_rows] if policy_at == 0 else None
        schedule, rehearsed = rehearsal_streams(rec)
        at = 0  # the next rehearsal episode of the schedule
        for n_ep, ep in enumerate(rec.episodes(), start=1):
            while at < len(schedule) and schedule[at][1] == n_ep - 1:  # before this trial
                r_ep = _scheduled(rec, schedule, rehearsed, at)
                upd += replay_episode(r_ep, q_rows, visits, alpha, gamma)
                out.decisions += r_ep.steps
                at += 1
            upd += replay_episode(ep, q_rows, visits, alpha, gamma, touched, last_touch)
            out.decisions += ep.steps
            out.episodes += 1
            if n_ep == policy_at:
                snapshot = [row[:] for row in q_rows]
        if at < len(schedule) or any(next(it, None) is not None for it in rehearsed):
            raise RecordingError(f"{rec.path}: its rehearsal recordings and schedule disagree")
        out.updates += upd
        out.truncated |= rec.truncated
        qf = rec.attachment("q_final.npy")
        info: dict[str, Any] = {"file": str(rec.path), "updates": upd, "truncated": rec.truncated}
        if qf is None:
            info.update(matches=None, max_error=None)
        else:
            err = np.abs(qf - to_array(q_rows))
            info.update(matches=bool(err.max() <= tolerance), max_error=float(err.max()))
            if not info["matches"]:
                # Only the end tables are known, so the divergence lies between the first
                # update of any wrong entry and the earliest last update of one.
                bad = {tuple(map(int, x)) for x in np.argwhere(err > tolerance)}
                firsts = [touched[k] for k in bad if k in touched]
                lasts = [last_touch[k] for k in bad if k in last_touch]
                info["first_divergence"] = (
                    {"episode": min(firsts)[0], "step": min(firsts)[1],
                     "at_latest": {"episode": min(lasts)[0], "step": min(lasts)[1]}}
                    if firsts else "an entry never updated"
                )  # fmt: skip
        if (
            snapshot is not None
            and rec.metadata.get("values") == "all"
            and rec.policy_name not in ("q_final.npy", "q_initial.npy")
        ):
            snapshot = _values_all_policy(rec, q0, snapshot)
        if n_path == len(paths) and rec.phase == "relearning" and rec.result:
            out.policy = rec.policy_name
            if handed_on and snapshot is not None:
                out.q_policy = to_array(snapshot)
        if handed_on:
            qp = rec.attachment(rec.policy_name)
            if snapshot is None or qp is None:
                info["policy_matches"] = None
            else:
                info["policy_matches"] = bool(np.abs(qp - to_array(snapshot)).max() <= tolerance)
                if n_path < len(paths):
                    q_rows = snapshot  # what the next recording of the lineage started from
        out.files.append(info)
    assert q_rows is not None  # set by the first recording of the lineage
    out.q = to_array(q_rows)
    if out.policy == "q_final.npy":
        out.q_policy = out.q
    out.visits = np.array(visits, dtype=np.int64)
    return out


def _values_all_policy(
    rec: Recording, q0: np.ndarray, snapshot: list[list[float]]
) -> list[list[float]]:
    """The policy relearn --values all hands on: its learned rows (``snapshot``) of the
    states policy_states.npy names, and P's own rows (q_initial.npy) everywhere else."""
    states = rec.attachment("policy_states.npy")
    if states is None:
        raise RecordingError(f"{rec.path}: a --values all relearning without policy_states.npy")
    states = _states(states, len(snapshot), rec.path)
    comp = np.array(q0, dtype=np.float64, copy=True)
    comp[states] = to_array(snapshot)[states]
    return to_rows(comp)


def _states(a: np.ndarray, n: int, where: Any) -> np.ndarray:
    """A recording's list of states, checked: 1-D integers in 0..n-1."""
    if a.ndim != 1 or not np.issubdtype(a.dtype, np.integer):
        raise RecordingError(f"{where}: policy_states.npy is not a 1-D integer array")
    if len(a) and (a.min() < 0 or a.max() >= n):
        raise RecordingError(f"{where}: policy_states.npy names a state outside 0..{n - 1}")
    return a.astype(np.int64)


def _transitions(paths: Sequence[str | Path], spec: Any = None) -> tuple[list[tuple], Any, dict]:
    """All recorded decisions as (s, a, r, s', terminal), states re-quantised under ``spec``."""
    out: list[tuple] = []
    first_meta: dict = {}
    base_spec = None
    for path in paths:
        rec = open_recording(path)
        if not first_meta:
            first_meta = rec.metadata
            base_spec = rec.spec()
        if spec is None:
            for ep in rec.episodes():
                term = ep.terminals.tolist()
                out.extend(
                    zip(ep.states.tolist(), ep.actions.tolist(), ep.rewards.tolist(),
                        ep.next_states.tolist(), term, strict=True)
                )  # fmt: skip
            continue
        qz = Quantizer(spec)
        wd = rec.world_data()
        if not wd:
            raise RecordingError(f"{rec.path}: no world in its metadata: cannot re-quantise")
        world = world_from_dict(wd, str(rec.path))
        geom = SensorGeometry.of(world)
        noise = world.noise  # as it was recorded (the run's noise, navlearn.learn.runs)
        for ep in rec.episodes(sensors=True):
            if ep.steps == 0:
                continue
            cam, sonar = ep.camera, ep.sonar
            assert cam is not None and sonar is not None  # read with its sensors
            states = [
                qz.index(sonar[i].tolist(), bool(cam[i, 0]), cam[i, 1], cam[i, 2], int(cam[i, 3]))
                for i in range(ep.steps)
            ]
            # the final reading is not on the sensor topics: it is a function of the final
            # pose and of the noise of the episode's last period, which its seed gives
            rows = episode_noise(noise, ep.seed, ep.ticks) if noise.enabled else (None, None)
            states.append(qz.index(*sense(geom, *ep.end_pose, *rows)))
            term = ep.terminals.tolist()
            acts, rews = ep.actions.tolist(), ep.rewards.tolist()
            out.extend(
                (states[i], acts[i], rews[i], states[i + 1], term[i]) for i in range(ep.steps)
            )
    return out, (spec or base_spec), first_meta


def rebuild_offline(
    paths: Sequence[str | Path],
    *,
    alpha: float | None = None,
    gamma: float | None = None,
    tol: float = 1e-9,
    max_sweeps: int = 100_000,
    spec: Any = None,
    evaluate_world: str | None = None,
) -> dict[str, Any]:
    """Batch off-policy Q-learning: sweep the recorded experience from Q = 0 until no value
    changes by more than ``tol`` (or ``max_sweeps``).

    With ``spec``, states are re-quantised from the raw sensor channels, so another state
    space can be tried on old data without simulating again. With ``evaluate_world``, the
    greedy policies of the batch Q and of the recording's online ``q_final`` are compared
    on the same evaluation starts.
    """
    trans, use_spec, meta = _transitions(paths, spec)
    if not trans:
        raise RecordingError("the recordings hold no complete episode")
    a_ = float(alpha if alpha is not None else meta.get("alpha", 0.25))
    g_ = float(gamma if gamma is not None else meta.get("gamma", 0.9))
    n = use_spec.n_states
    arr = np.array(trans, dtype=np.float64)
    s_, a_i = arr[:, 0].astype(np.int64), arr[:, 1].astype(np.int64)
    r_, s2_, term = arr[:, 2], arr[:, 3].astype(np.int64), arr[:, 4].astype(bool)
    sa = s_ * N_ACTIONS + a_i
    counts = np.bincount(sa, minlength=n * N_ACTIONS)
    seen = counts > 0
    q = np.zeros(n * N_ACTIONS)
    sweeps = 0
    change = float("inf")
    # A synchronous sweep applies the update rule with the mean target of each (s, a)
    # over its recorded transitions: batch Q-learning on the empirical model, which
    # contracts by (1 - alpha (1 - gamma)) a sweep and so converges to any tolerance.
    while sweeps < max_sweeps and change > tol:
        v = q.reshape(n, N_ACTIONS).max(axis=1)
        target = r_ + np.where(term, 0.0, g_ * v[s2_])
        mean = np.bincount(sa, weights=target, minlength=n * N_ACTIONS)[seen] / counts[seen]
        new = (1.0 - a_) * q[seen] + a_ * mean
        change = float(np.max(np.abs(new - q[seen])))
        q[seen] = new
        sweeps += 1
    q = q.reshape(n, N_ACTIONS)
    out: dict[str, Any] = {
        "q": q,
        "mode": "offline",
        "transitions": len(trans),
        "sweeps": sweeps,
        "last_change": change,
        "converged": change <= tol,
        "alpha": a_,
        "gamma": g_,
        "spec": use_spec.label,
        "states": n,
    }
    if evaluate_world:
        w = load_world(evaluate_world)
        off = evaluate(greedy_policy(out["q"]), w, use_spec)
        comp: dict[str, Any] = {
            "world": w.name,
            "offline": off.success_rate,
            "trials": off.trials,
        }
        online = open_recording(paths[-1]).attachment("q_final.npy")
        if online is not None and online.shape == (n, N_ACTIONS) and spec is None:
            comp["online"] = evaluate(greedy_policy(online), w, use_spec).success_rate
        out["comparison"] = comp
    return out
