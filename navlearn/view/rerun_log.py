"""The per-decision and per-episode columns of a recording, sent to a rerun stream.

:func:`log_recording` reads a recording episode by episode and sends its columns with
``send_columns`` in batches of about ``batch`` decisions, so memory stays bounded for
files of any size; the static parts come from :mod:`navlearn.view.scene`. Timelines:
``sim_time`` (the log time of the decision, seconds on the file's clock), ``step`` (the
global decision index in the file) and ``episode`` (the episode index).

Sensor columns are read by the batch decoder of the public format
(:mod:`navlearn.replay.columns`: MCAP records, the protobuf wire format and the recording contract
schemas), several times faster than ``Recording.episodes(sensors=True)``; it is held
equal to that reader by the tests, and hands over to it wherever a file does not look
the way it expects. Line strips are built as one Arrow array of rerun's public
``LineStrip2D.arrow_type()``, not strip by strip.

Every column is built once per batch and sent in chunks (:func:`send_chunked`): at most
``CHUNK_ROWS`` rows, and for line strips at most about ``CHUNK_POINTS`` points. rerun's
own tools check a line-strip cell by decoding every point of the chunk it sits in, so
``rerun rrd verify`` on one chunk of n sonar rows took time in n squared (7.9 s on 25
episodes, 115 s on 100); chunks of bounded points keep it linear in the file.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from navlearn.errors import RecordingError
from navlearn.replay.reader import Episode, Recording, open_recording
from navlearn.sim.batch_sensors import sonar_ranges_batch
from navlearn.sim.sensors import N_SONAR, SensorGeometry
from navlearn.sim.world import World
from navlearn.validate import file_part
from navlearn.view.drawing import (
    SUCCESS_WINDOW,
    heading_vectors,
    pack_colors,
    running_success,
    sonar_rays,
)
from navlearn.view.scene import (
    MODE_COLORS,
    OUTCOME_CODES,
    OUTCOME_COLORS,
    OUTCOME_LEVELS,
    attachment,
    entity_path,
    info_text,
    log_q,
    log_series_styles,
    log_world,
)


@dataclass
class RecordingStats:
    """What was logged of one recording."""

    path: str
    prefix: str
    episodes: int = 0
    decisions: int = 0  # decisions read
    rows: int = 0  # decisions logged (after the stride)
    fast: bool = True  # whether the batch sensor decoder (replay_columns) served every episode
    truncated: bool = False
    damaged: int = 0  # decision chunks that failed their check: their sensor rows are not shown
    # the first episodes, shown as trajectories and outcomes only (no per-decision rows):
    # how many, and their decisions (0 with --all, --episodes, or a file within the budget)
    summarised: int = 0
    summarised_decisions: int = 0

    def left_out(self) -> str | None:
        """What the view left out of this recording, in a sentence (None: nothing)."""
        if not self.summarised:
            return None
        last = self.episodes - self.summarised
        return (
            f"episodes 0-{self.summarised - 1} ({self.summarised_decisions:,} decisions) as "
            f"trajectories and outcomes only; the last {last} in full detail (--all for every "
            "decision)"
        )


# rerun's own chunk size in rows (its chunk store's default for time-sorted data)
CHUNK_ROWS = 4096
# points per chunk of a line-strip entity: rerun's verifier decodes every point of a chunk
# for each of its rows, so a row costs in proportion to its chunk's points; and each
# chunk costs the view 150-300 us in rerun-sdk: 2,048 (85 sonar rows) weighs the two
CHUNK_POINTS = 2048


class _Arrow:
    """A ready Arrow array as a component batch (rerun's ``ComponentBatchLike``)."""

    def __init__(self, array: Any) -> None:
        self.array = array

    def as_arrow_array(self) -> Any:
        return self.array


class _TimeSlice:
    """Rows ``a:b`` of a time column (rerun's ``TimeColumnLike``)."""

    def __init__(self, column: Any, a: int, b: int) -> None:
        self.name = column.timeline_name()
        self.array = column.as_arrow_array().slice(a, b - a)

    def timeline_name(self) -> str:
        return str(self.name)

    def as_arrow_array(self) -> Any:
        return self.array


def chunk_cuts(n: int, points: np.ndarray | None = None) -> np.ndarray:
    """Row boundaries (0 ... n) of chunks of at most ``CHUNK_ROWS`` rows and, when the
    rows' ``points`` are given, of about ``CHUNK_POINTS`` points at most (a chunk closes
    at the first row that starts past a multiple of it; a longer row is a chunk alone)."""
    if n == 0:
        return np.zeros(1, np.int64)
    key = np.arange(n) // CHUNK_ROWS
    cuts = np.flatnonzero(np.diff(key)) + 1
    if points is not None:
        start = np.concatenate([[0], np.cumsum(points)[:-1]])
        cuts = np.union1d(cuts, np.flatnonzero(np.diff(start // CHUNK_POINTS)) + 1)
    return np.concatenate([[0], cuts, [n]]).astype(np.int64)


def send_chunked(
    rr: Any,
    stream: Any,
    path: str,
    indexes: list,
    columns: Any,
    points: np.ndarray | None = None,
) -> None:
    """``send_columns`` of ``columns`` over ``indexes``, cut into chunks by
    :func:`chunk_cuts`: zero-copy slices of the Arrow arrays built once (rerun writes
    only a slice's own values: the file is the size it would be unsliced)."""
    cols = [(c.component_descriptor(), c.as_arrow_array()) for c in columns]
    n = len(cols[0][1])
    cuts = chunk_cuts(n, points)
    for a, b in zip(cuts[:-1].tolist(), cuts[1:].tolist(), strict=True):
        part = []
        for desc, full in cols:
            offs = full.offsets.slice(a, b - a + 1).to_numpy()
            values = full.values.slice(int(offs[0]), int(offs[-1] - offs[0]))
            part.append(rr.ComponentColumn(desc, _Arrow(values), offsets=offs - offs[0]))
        stream.send_columns(
            path, indexes=[_TimeSlice(t, a, b) for t in indexes], columns=part, strict=True
        )


def _times(rr: Any, t_ns: np.ndarray, step: np.ndarray, episode: np.ndarray) -> list:
    return [
        rr.TimeColumn("sim_time", duration=np.asarray(t_ns, np.int64).astype("timedelta64[ns]")),
        rr.TimeColumn("step", sequence=np.asarray(step, np.int64)),
        rr.TimeColumn("episode", sequence=np.asarray(episode, np.int64)),
    ]


def _t(e: Episode) -> np.ndarray:
    """The decision times of an episode read with its sensors."""
    assert e.t is not None, "episode read without sensors"
    return e.t


def _pose(e: Episode) -> np.ndarray:
    """The poses of an episode read with its sensors."""
    assert e.pose is not None, "episode read without sensors"
    return e.pose


def _strips(rr: Any, points: np.ndarray, lengths: np.ndarray) -> Any:
    """A LineStrip2D arrow array: ``points`` (k, 2) float32 cut into strips of ``lengths``."""
    import pyarrow as pa  # lazy: heavy, and needed only once rerun is

    dtype = rr.components.LineStrip2D.arrow_type()
    flat = pa.array(np.ascontiguousarray(points, np.float32).reshape(-1))
    values = pa.FixedSizeListArray.from_arrays(flat, type=dtype.value_type)
    offsets = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int32)
    return pa.ListArray.from_arrays(pa.array(offsets), values, type=dtype)


def _sonar_column(rr: Any, pose: np.ndarray, ranges: np.ndarray) -> Any:
    """The 12 rays of each decision, from ``pose`` (n, 3) to ``ranges`` (n, 12) metres, as
    a LineStrips2D column of one row per decision."""
    n = len(pose)
    rays = sonar_rays(pose, ranges).reshape(-1, 2)
    strips = _strips(rr, rays, np.full(n * N_SONAR, 2))
    return rr.LineStrips2D.columns(strips=strips).partition(np.full(n, N_SONAR))


def _concat(eps: list[Episode], name: str) -> np.ndarray:
    return np.concatenate([getattr(e, name) for e in eps])


class _RecordingLogger:
    """Logs one recording's episodes under its prefix, a batch of episodes at a time."""

    def __init__(
        self, rr: Any, stream: Any, prefix: str, rec: Recording, stride: int, world: World
    ) -> None:
        self.rr, self.stream, self.prefix, self.rec, self.stride = rr, stream, prefix, rec, stride
        # with noise, the true ranges are drawn beside the sensed ones (from the true pose)
        self.geom = SensorGeometry.of(world) if world.noise.enabled else None
        sr = attachment(rec, "relearn_states.npy")
        self.sr = None if sr is None else np.asarray(sr, np.int64).ravel()
        self.in_sr = None
        if self.sr is not None:
            self.in_sr = np.zeros(max(rec.spec().n_states, int(self.sr.max(initial=-1)) + 1), bool)
            self.in_sr[self.sr] = True
        self.queue: list[Episode] = []
        self.g0: list[int] = []  # global index of each queued episode's first decision
        self.detail: list[bool] = []  # whether each queued episode gets its decisions' rows
        self.queued = 0  # decisions queued
        self.rows = 0  # decisions logged
        self.reached = 0
        self.seen = 0
        self.window: list[bool] = []
        self.counts: dict[str, int] = {}

    def add(self, ep: Episode, g0: int, detail: bool = True) -> None:
        """Queue one episode whose first decision has global index ``g0``; without
        ``detail``, only its per-episode rows (trajectory, outcome, log) are sent."""
        self.queue.append(ep)
        self.g0.append(g0)
        self.detail.append(detail)
        self.queued += ep.steps
        self.counts[ep.outcome] = self.counts.get(ep.outcome, 0) + 1

    def flush(self) -> None:
        """Send the queued episodes' columns."""
        if self.queue:
            g0 = np.array(self.g0, np.int64)
            full = np.flatnonzero(self.detail)
            if full.size:
                self._send_decisions([self.queue[i] for i in full], g0[full])
            self._send_episodes(self.queue, g0)
        self.queue, self.g0, self.detail, self.queued = [], [], [], 0

    def _send(
        self, path: str, indexes: list, columns: Any, points: np.ndarray | None = None
    ) -> None:
        send_chunked(self.rr, self.stream, path, indexes, columns, points)

    def _send_decisions(self, eps: list[Episode], g0: np.ndarray) -> None:
        rr, send, p = self.rr, self._send, self.prefix
        steps = np.array([e.steps for e in eps], np.int64)
        # global decision index and episode index of every decision
        step = np.repeat(g0 - np.concatenate([[0], np.cumsum(steps)[:-1]]), steps)
        step += np.arange(len(step))
        episode = np.repeat(np.array([e.index for e in eps], np.int64), steps)
        keep = slice(None) if self.stride == 1 else np.flatnonzero(step % self.stride == 0)
        step, episode = step[keep], episode[keep]
        n = len(step)
        self.rows += n
        if n == 0:
            return
        t_ns = np.round(_concat(eps, "t")[keep] * 1e9).astype(np.int64)
        idx = _times(rr, t_ns, step, episode)
        pose = _concat(eps, "pose")[keep]
        xy = pose[:, :2].astype(np.float32)
        mode = _concat(eps, "modes")[keep]
        colors = pack_colors(MODE_COLORS[np.clip(mode, 0, 3)])
        send(
            entity_path(p, "world/robot"),
            indexes=idx,
            columns=rr.Points2D.columns(positions=xy, colors=colors),
        )
        send(
            entity_path(p, "world/robot/heading"),
            indexes=idx,
            columns=rr.Arrows2D.columns(origins=xy, vectors=heading_vectors(pose)),
        )
        sensed = _concat(eps, "sonar")[keep]
        rays = np.full(n, 2 * N_SONAR)  # points per row of the sonar strips
        send(
            entity_path(p, "world/sonar"),
            indexes=idx,
            columns=_sonar_column(rr, pose, sensed),
            points=rays,
        )
        if self.geom is not None:
            # a damaged chunk's rows have no pose (NaN): nothing to draw there either
            true = np.full_like(sensed, np.nan)
            ok = np.isfinite(pose).all(axis=1)
            true[ok] = sonar_ranges_batch(self.geom, *pose[ok].astype(np.float64, copy=False).T)
            send(
                entity_path(p, "world/sonar_true"),
                indexes=idx,
                columns=_sonar_column(rr, pose, true),
                points=rays,
            )
            send(
                entity_path(p, "sonar"),
                indexes=idx,
                columns=rr.Scalars.columns(
                    scalars=np.stack([sensed.min(axis=1), true.min(axis=1)], axis=1)
                ),
            )
        cam = _concat(eps, "camera")[keep]
        state = _concat(eps, "states")[keep]
        series = {
            "camera": np.stack([cam[:, 1], cam[:, 2], cam[:, 0]], axis=1),
            "state": state.astype(np.float64),
            "action": np.stack([_concat(eps, "actions")[keep], mode], axis=1).astype(np.float64),
            "reward": np.stack(
                [_concat(eps, "rewards")[keep], _concat(eps, "learned")[keep]], axis=1
            ).astype(np.float64),
        }
        if self.in_sr is not None:
            series["relearn/in_s_r"] = self.in_sr[np.clip(state, 0, len(self.in_sr) - 1)].astype(
                np.float64
            )
        for name, values in series.items():
            send(
                entity_path(p, name),
                indexes=idx,
                columns=rr.Scalars.columns(scalars=values),
            )

    def _send_episodes(self, eps: list[Episode], g0: np.ndarray) -> None:
        rr, send, p = self.rr, self._send, self.prefix
        index = np.array([e.index for e in eps], np.int64)
        outcome = [e.outcome for e in eps]
        steps = np.array([e.steps for e in eps], np.int64)
        t1 = np.array([e.end_time_ns for e in eps], np.int64)
        t0 = np.array(
            [int(round(_t(e)[0] * 1e9)) if e.steps else e.end_time_ns for e in eps],
            np.int64,
        )
        g1 = g0 + np.maximum(steps - 1, 0)
        reached = np.array([o == "REACHED" for o in outcome])
        cum, win = running_success(reached, (self.reached, self.seen), self.window)
        self.reached += int(reached.sum())
        self.seen += len(reached)
        self.window = (self.window + reached.tolist())[-SUCCESS_WINDOW:]
        at_end = _times(rr, t1, g1, index)
        send(
            entity_path(p, "episodes/outcome"),
            indexes=at_end,
            columns=rr.Scalars.columns(
                scalars=np.array([OUTCOME_CODES.get(o, 0) for o in outcome], np.float64)
            ),
        )
        send(
            entity_path(p, "episodes/success_rate"),
            indexes=at_end,
            columns=rr.Scalars.columns(scalars=np.stack([cum, win], axis=1)),
        )
        text = [
            f"episode {e.index}: {e.outcome} after {e.steps} decisions ({e.duration:.1f} s)"
            for e in eps
        ]
        send(
            entity_path(p, "episodes/log"),
            indexes=at_end,
            columns=rr.TextLog.columns(
                text=text, level=[OUTCOME_LEVELS.get(o, "INFO") for o in outcome]
            ),
        )
        # the trajectories, each at the start of its episode, coloured by outcome:
        # every stride-th pose and the end pose
        trajs = [np.vstack([_pose(e)[:: self.stride, :2], [e.end_pose[:2]]]) for e in eps]
        colors = pack_colors(
            np.array([OUTCOME_COLORS.get(o, (255, 255, 255, 255)) for o in outcome])
        )
        lengths = np.array([len(t) for t in trajs])
        send(
            entity_path(p, "world/trajectory"),
            indexes=_times(rr, t0, g0, index),
            columns=rr.LineStrips2D.columns(
                strips=_strips(rr, np.vstack(trajs), lengths), colors=colors
            ),
            points=lengths,
        )
        hit = np.flatnonzero([o == "COLLIDED" for o in outcome])
        if hit.size:
            ends = np.array([eps[i].end_pose[:2] for i in hit], np.float32)
            send(
                entity_path(p, "world/collisions"),
                indexes=_times(rr, t1[hit], g1[hit], index[hit]),
                columns=rr.Points2D.columns(positions=ends),
            )

    def finish(self, stats: RecordingStats) -> None:
        """The static pictures and the summary, once every episode is logged."""
        rr, p = self.rr, self.prefix
        log_q(rr, self.stream, p, self.rec, self.sr)
        curve = self.rec.result.get("curve") or []
        pts = [(int(c["trials"]), float(c["success_rate"])) for c in curve if "trials" in c]
        if pts:
            self.stream.log(
                entity_path(p, "episodes/greedy_success"),
                rr.SeriesLines(names=["greedy success (evaluation)"]),
                static=True,
            )
            self.stream.send_columns(
                entity_path(p, "episodes/greedy_success"),
                indexes=[rr.TimeColumn("episode", sequence=[max(t - 1, 0) for t, _ in pts])],
                columns=rr.Scalars.columns(scalars=[r for _, r in pts]),
                strict=True,
            )
        self.judged(curve)
        self.stream.log(
            entity_path(p, "info"),
            rr.TextDocument(
                info_text(
                    self.rec,
                    self.sr,
                    (stats.episodes, stats.decisions, stats.rows),
                    self.counts,
                    stats.left_out(),
                ),
                media_type="text/markdown",
            ),
            static=True,
        )

    def judged(self, curve: list[dict[str, Any]]) -> None:
        """A judged relearning: its candidates' estimated rate in each judge's world
        against the simulated rate of the policy it handed on there (Table 2's
        evaluation in the same folder, when there is one)."""
        rr, p = self.rr, self.prefix
        judges = self.rec.result.get("judges") or []
        pts = [c for c in curve if isinstance(c.get("judges"), list)]
        if not judges or not pts:
            return
        simulated = simulated_rates(self.rec)
        steps = [max(int(c["trials"]) - 1, 0) for c in pts]
        for j, judge in enumerate(judges):
            name = str(judge.get("world"))
            path = entity_path(p, f"judges/{file_part(name)}")
            rates = [float(c["judges"][j]) for c in pts if len(c["judges"]) > j]
            self.stream.log(f"{path}/estimated", rr.SeriesLines(names=[f"{name}: estimated"]),
                            static=True)  # fmt: skip
            self.stream.send_columns(
                f"{path}/estimated",
                indexes=[rr.TimeColumn("episode", sequence=steps[: len(rates)])],
                columns=rr.Scalars.columns(scalars=rates),
                strict=True,
            )
            true = simulated.get(name.removesuffix(" (memory)"))
            if true is not None:
                self.stream.log(f"{path}/simulated",
                                rr.SeriesLines(names=[f"{name}: simulated (handed on)"]),
                                static=True)  # fmt: skip
                self.stream.send_columns(
                    f"{path}/simulated",
                    indexes=[rr.TimeColumn("episode", sequence=[steps[0], steps[-1]])],
                    columns=rr.Scalars.columns(scalars=[true, true]),
                    strict=True,
                )


def simulated_rates(rec: Any) -> dict[str, float]:
    """The success rate in each world of the policy ``rec`` handed on, from the Table 2
    evaluations beside it (``eval_*.mcap`` whose ``policy_file`` is this file)."""
    out: dict[str, float] = {}
    for path in sorted(Path(rec.path).parent.glob("eval_*.mcap")):
        try:
            ev = open_recording(path)
            if ev.metadata.get("policy_file") != Path(rec.path).name:
                continue
            scan = ev.scan()
        except RecordingError:
            continue
        if scan["episodes"]:
            out.setdefault(ev.world, scan["outcomes"].get("REACHED", 0) / scan["episodes"])
    return out


def detail_start(steps: list[int], stride: int, detail: int) -> int:
    """The position of the first of the last episodes whose decisions, one in ``stride``,
    fit in ``detail`` rows (len(steps): none fits; 0: all do)."""
    rows = np.ceil(np.asarray(steps, np.float64) / stride)
    from_end = np.cumsum(rows[::-1])  # rows of the last 1, 2, ... episodes
    fits = int(np.searchsorted(from_end, detail, side="right"))
    return len(steps) - fits


def log_recording(
    rr: Any,
    stream: Any,
    prefix: str,
    rec: Recording,
    world: World,
    episodes: slice | None,
    stride: int,
    batch: int,
    fast: bool,
    detail: int | None = None,
) -> RecordingStats:
    """Log one recording, whose world is ``world``, under ``prefix``; what was logged.

    ``detail`` (None: no bound) bounds the per-decision rows: the last episodes whose
    rows (after the stride) fit in it are logged in full, the ones before as trajectories
    and outcomes only. A selection (``episodes``) is logged in full."""
    stats = RecordingStats(str(rec.path), prefix)
    log_world(rr, stream, prefix, world)
    log = _RecordingLogger(rr, stream, prefix, rec, stride, world)
    log_series_styles(rr, stream, prefix, log.sr is not None)
    start = (episodes.start or 0) if episodes is not None else 0
    stop = episodes.stop if episodes is not None else None
    g = sum(ep.steps for ep in rec.episodes(stop=start)) if start else 0
    first_full = 0  # the position of the first episode logged in full
    if detail is not None and episodes is None:
        first_full = detail_start([ep.steps for ep in rec.episodes()], stride, detail)
    for k, ep in enumerate(rec.episodes(sensors=True, start=start, stop=stop, fast=fast)):
        full = start + k >= first_full
        log.add(ep, g, full)
        g += ep.steps
        stats.episodes += 1
        stats.decisions += ep.steps
        if not full:
            stats.summarised += 1
            stats.summarised_decisions += ep.steps
        if log.queued >= batch:
            log.flush()
    log.flush()
    stats.rows = log.rows
    stats.truncated = rec.truncated
    stats.damaged = rec.damaged
    stats.fast = fast and rec.fast_sensors
    log.finish(stats)
    return stats
