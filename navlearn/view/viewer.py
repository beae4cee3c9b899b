"""The rerun view of recordings: a reader of MCAP files, never a passenger in the learner.

:func:`view` reads one or more recordings (SPEC 5) episode by episode and logs them to a
rerun stream: a viewer it spawns, a web viewer, or an ``.rrd`` file. With several
recordings each goes under its own entity prefix (the file stem), so two policies in one
world can be watched side by side. Entity paths, below a prefix ``P`` (empty for one
recording):

| entity | archetype | rows |
|---|---|---|
| ``P/world`` | Transform3D (static) | y-flip so the top view shows y up; data stay in metres |
| ``P/world/field``, ``.../start_region`` | LineStrips2D, Boxes2D (static) | the field outline, the start box |
| ``P/world/target``, ``.../obstacles`` | Points2D with radii (static) | circles, metres |
| ``P/world/robot`` | Points2D | one per decision: x, y; colour = action mode |
| ``P/world/robot/heading`` | Arrows2D | one per decision: the heading |
| ``P/world/sonar`` | LineStrips2D | one per decision: 12 rays from the robot's surface, as sensed |
| ``P/world/sonar_true`` | LineStrips2D | with noise: the true ranges beside them (exact, from the pose) |
| ``P/world/trajectory`` | LineStrips2D | one per episode, at its start, coloured by outcome |
| ``P/world/collisions`` | Points2D | one per COLLIDED episode, at its end pose |
| ``P/camera`` | Scalars x3 | g_x, g_h, visible |
| ``P/sonar`` | Scalars x2 | with noise: the nearest range as sensed and as it truly was |
| ``P/state`` | Scalars | the discrete state index |
| ``P/action`` | Scalars x2 | action index (0-8), mode (1 POLICY, 2 GREEDY, 3 EXPLORE) |
| ``P/reward`` | Scalars x2 | reward, learned (1 when a Q-update was applied) |
| ``P/relearn/in_s_r`` | Scalars | 1 when the decision's state is in S_r (relearning runs) |
| ``P/episodes/outcome`` | Scalars | outcome code per episode (1 REACHED .. 4 OUT_OF_FIELD) |
| ``P/episodes/success_rate`` | Scalars x2 | running success rate and over the last 50 episodes |
| ``P/episodes/greedy_success`` | Scalars | the learning curve of a training run (episode timeline) |
| ``P/episodes/log`` | TextLog | one line per episode |
| ``P/q/max_q``, ``P/q/greedy_action`` | Image, SegmentationImage (static) | q_final: rows = image block, columns = sonar digits |
| ``P/q/relearn_states`` | SegmentationImage (static) | S_r (1) and S_u (2) as a state mask |
| ``P/info`` | TextDocument (static) | the recording's metadata, outcomes and S_r |

Timelines: ``sim_time`` (the log time of the decision, seconds on the file's clock),
``step`` (the global decision index in the file) and ``episode`` (the episode index).

Every per-decision quantity is logged with ``send_columns`` in batches of about
``batch`` decisions, so memory stays bounded for files of any size. Sensor columns are
read by a private NumPy decoder of the public format (MCAP records, the protobuf wire
format and the SPEC 5 schemas), several times faster than ``Recording.episodes
(sensors=True)``; it is held equal to that reader by the tests, and hands over to it
wherever a file does not look the way it expects.
"""

from __future__ import annotations

import math
import re
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from navlearn.errors import RecordingError, ViewerError
from navlearn.replay.episode import Episode
from navlearn.replay.reader import Recording, open_recording
from navlearn.sim.sensors import N_SONAR, SONAR_ANGLES, SensorGeometry, sonar_ranges
from navlearn.sim.world import ROBOT_RADIUS

APPLICATION_ID = "navlearn"
TIMELINES = ("sim_time", "step", "episode")
BATCH_DECISIONS = 20_000  # decisions per send_columns batch (memory vs. per-call cost)
SUCCESS_WINDOW = 50  # episodes in the moving success rate
HEADING_LENGTH = 0.35  # metres, the drawn heading arrow

OUTCOME_CODES = {"REACHED": 1, "COLLIDED": 2, "TIMEOUT": 3, "OUT_OF_FIELD": 4}
OUTCOME_COLORS = {
    "REACHED": (40, 170, 60, 255),  # green
    "COLLIDED": (220, 40, 40, 255),  # red
    "TIMEOUT": (150, 150, 150, 255),  # grey
    "OUT_OF_FIELD": (245, 140, 20, 255),  # orange
}
OUTCOME_LEVELS = {
    "REACHED": "INFO",
    "COLLIDED": "ERROR",
    "TIMEOUT": "DEBUG",
    "OUT_OF_FIELD": "WARN",
}
# robot colour by action mode, indexed by messages.MODE_*
MODE_COLORS = np.array(
    [(200, 200, 200, 255), (70, 130, 230, 255), (40, 200, 200, 255), (250, 200, 40, 255)],
    dtype=np.uint8,
)
SONAR_COLOR = (120, 170, 255, 160)
SONAR_TRUE_COLOR = (90, 90, 90, 110)  # the true ranges, under the sensed ones
START_COLOR = (70, 130, 230, 255)  # the start region's outline and label
UNLEARNED = 9  # greedy-action class of a state whose Q-row is all zero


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


# -- small pure helpers -----------------------------------------------------------------


def parse_episodes(text: str | None) -> slice | None:
    """``"0:20"``, ``"5:"``, ``":10"`` or ``"7"`` as a slice of episode positions (None: all)."""
    if text is None or text.strip() in ("", ":"):
        return None
    s = text.strip()
    match = re.fullmatch(r"(\d*)\s*:\s*(\d*)", s)
    if match:
        a, b = match.groups()
        start, stop = int(a) if a else 0, int(b) if b else None
    elif s.isdigit():
        start, stop = int(s), int(s) + 1
    else:
        raise ValueError(f"episodes {text!r}: expected START:STOP, START:, :STOP or N (0-based)")
    if stop is not None and stop <= start:
        raise ValueError(f"episodes {text!r}: STOP must be above START")
    return slice(start, stop)


def entity_prefixes(paths: Sequence[str | Path]) -> list[str]:
    """One entity prefix per recording: empty for one, the (unique) file stems for several."""
    if len(paths) <= 1:
        return [""] * len(paths)
    out: list[str] = []
    for p in paths:
        stem = re.sub(r"[^A-Za-z0-9_.-]", "_", Path(p).stem) or "rec"
        name, k = stem, 1
        while name in out:
            k += 1
            name = f"{stem}_{k}"
        out.append(name)
    return out


def pack_colors(rgba: np.ndarray) -> np.ndarray:
    """(n, 4) uint8 RGBA as rerun's packed 0xRRGGBBAA uint32."""
    c = np.asarray(rgba, dtype=np.uint32)
    return (c[:, 0] << 24) | (c[:, 1] << 16) | (c[:, 2] << 8) | c[:, 3]


def sonar_rays(pose: np.ndarray, sonar: np.ndarray) -> np.ndarray:
    """(n, 12, 2, 2) float32: each sonar's ray from the robot's surface to its reading."""
    f4 = np.float32
    h = pose[:, 2]
    ch, sh = np.cos(h).astype(f4)[:, None], np.sin(h).astype(f4)[:, None]
    ca, sa = np.cos(SONAR_ANGLES).astype(f4), np.sin(SONAR_ANGLES).astype(f4)
    dx = ch * ca - sh * sa  # cos(heading + angle)
    dy = sh * ca + ch * sa  # sin(heading + angle)
    x, y = pose[:, 0:1].astype(f4), pose[:, 1:2].astype(f4)
    far = sonar.astype(f4) + f4(ROBOT_RADIUS)
    rays = np.empty((len(pose), N_SONAR, 2, 2), f4)
    rays[:, :, 0, 0] = x + f4(ROBOT_RADIUS) * dx
    rays[:, :, 0, 1] = y + f4(ROBOT_RADIUS) * dy
    rays[:, :, 1, 0] = x + far * dx
    rays[:, :, 1, 1] = y + far * dy
    return rays


def heading_vectors(pose: np.ndarray) -> np.ndarray:
    """(n, 2) float32 arrows of HEADING_LENGTH along each heading."""
    h = pose[:, 2]
    return (HEADING_LENGTH * np.stack([np.cos(h), np.sin(h)], axis=1)).astype(np.float32)


def running_success(
    reached: np.ndarray, before: tuple[int, int], window: Sequence[bool]
) -> tuple[np.ndarray, np.ndarray]:
    """Cumulative and moving-window success rates, continuing from earlier episodes.

    ``before`` is (reached, episodes) so far; ``window`` the last outcomes (True = reached).
    """
    r = np.asarray(reached, dtype=np.float64)
    cum = (before[0] + np.cumsum(r)) / (before[1] + np.arange(1, len(r) + 1))
    hist = np.concatenate([np.asarray(window, dtype=np.float64), r])
    c = np.concatenate([[0.0], np.cumsum(hist)])
    ends = np.arange(len(window) + 1, len(hist) + 1)
    starts = np.maximum(0, ends - SUCCESS_WINDOW)
    return cum, (c[ends] - c[starts]) / (ends - starts)


def q_grid(values: np.ndarray, radices: Sequence[int]) -> np.ndarray:
    """Per-state values as a 2D grid: rows = the most significant digit (the image block)."""
    rows = int(radices[0]) if len(radices) > 1 else 1
    return np.asarray(values).reshape(rows, -1)


# 9 stops of matplotlib's viridis, so the viewer needs no matplotlib
_VIRIDIS = np.array(
    [
        (68, 1, 84),
        (71, 44, 122),
        (59, 81, 139),
        (44, 113, 142),
        (33, 144, 141),
        (39, 173, 129),
        (92, 200, 99),
        (170, 220, 50),
        (253, 231, 37),
    ],
    dtype=np.float64,
)


def colormap(values: np.ndarray) -> np.ndarray:
    """Values mapped to viridis RGB (uint8), scaled from their minimum to their maximum."""
    v = np.asarray(values, dtype=np.float64)
    lo, hi = float(np.min(v)), float(np.max(v))
    x = np.zeros_like(v) if hi <= lo else (v - lo) / (hi - lo)
    pos = x * (len(_VIRIDIS) - 1)
    i = np.minimum(pos.astype(np.int64), len(_VIRIDIS) - 2)
    f = (pos - i)[..., None]
    rgb = _VIRIDIS[i] * (1 - f) + _VIRIDIS[i + 1] * f
    return np.round(rgb).astype(np.uint8)


def greedy_classes(q: np.ndarray) -> np.ndarray:
    """Greedy action per state (lowest index on ties), UNLEARNED where the row is all zero."""
    cls = np.argmax(q, axis=1).astype(np.uint8)
    cls[~np.any(q != 0, axis=1)] = UNLEARNED
    return cls


# -- logging ----------------------------------------------------------------------------


def _path(prefix: str, *parts: str) -> str:
    return "/" + "/".join(p for p in (prefix, *parts) if p)


def _times(rr: Any, t_ns: np.ndarray, step: np.ndarray, episode: np.ndarray) -> list:
    return [
        rr.TimeColumn("sim_time", duration=np.asarray(t_ns, np.int64).astype("timedelta64[ns]")),
        rr.TimeColumn("step", sequence=np.asarray(step, np.int64)),
        rr.TimeColumn("episode", sequence=np.asarray(episode, np.int64)),
    ]


def _strips(points: np.ndarray, lengths: np.ndarray) -> Any:
    """A LineStrip2D arrow array: ``points`` (k, 2) float32 cut into strips of ``lengths``."""
    import pyarrow as pa
    from rerun.components.line_strip2d import LineStrip2DBatch

    dtype = LineStrip2DBatch._ARROW_DATATYPE
    flat = pa.array(np.ascontiguousarray(points, np.float32).reshape(-1))
    values = pa.FixedSizeListArray.from_arrays(flat, type=dtype.value_type)
    offsets = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int32)
    return pa.ListArray.from_arrays(pa.array(offsets), values, type=dtype)


def _log_world(rr: Any, stream: Any, prefix: str, world: Any) -> None:
    """The field, the start region, the target and the obstacles, static."""
    w, h = world.width, world.height
    # y-flip: rerun's 2D views draw y down; the field is y up (its data stay in metres)
    stream.log(
        _path(prefix, "world"),
        rr.Transform3D(translation=[0.0, h, 0.0], mat3x3=[[1, 0, 0], [0, -1, 0], [0, 0, 1]]),
        static=True,
    )
    stream.log(
        _path(prefix, "world/field"),
        rr.LineStrips2D(
            [[[0, 0], [w, 0], [w, h], [0, h], [0, 0]]], colors=[(90, 90, 90)], radii=0.01
        ),
        static=True,
    )
    s = world.start
    stream.log(
        _path(prefix, "world/start_region"),
        rr.Boxes2D(
            mins=[[s.x[0], s.y[0]]],
            sizes=[[s.x[1] - s.x[0], s.y[1] - s.y[0]]],
            colors=[START_COLOR],
        ),
        static=True,
    )
    # the box's own label is placed without the y-flip above, on top of the target's
    # label (seen in a browser): a point label below the box instead
    stream.log(
        _path(prefix, "world/start_label"),
        rr.Points2D(
            [[(s.x[0] + s.x[1]) / 2, s.y[0] - 0.15]],
            radii=[0.001],
            colors=[START_COLOR],
            labels=["start"],
        ),
        static=True,
    )
    t = world.target
    stream.log(
        _path(prefix, "world/target"),
        rr.Points2D([[t.x, t.y]], radii=[t.radius], colors=[(40, 170, 60)], labels=["target"]),
        static=True,
    )
    obs = list(world.obstacles)
    stream.log(
        _path(prefix, "world/obstacles"),
        rr.Points2D(
            [[o.x, o.y] for o in obs] or np.zeros((0, 2)),
            radii=[o.radius for o in obs],
            colors=[(110, 110, 110)] * len(obs),
        ),
        static=True,
    )
    stream.log(
        _path(prefix, "world/robot"),
        rr.Points2D.from_fields(radii=[ROBOT_RADIUS], draw_order=40.0),
        static=True,
    )
    stream.log(
        _path(prefix, "world/robot/heading"),
        rr.Arrows2D.from_fields(colors=[(255, 255, 255)], radii=[0.02], draw_order=41.0),
        static=True,
    )
    stream.log(
        _path(prefix, "world/sonar"),
        rr.LineStrips2D.from_fields(colors=[SONAR_COLOR], radii=[0.006], draw_order=35.0),
        static=True,
    )
    stream.log(
        _path(prefix, "world/sonar_true"),
        rr.LineStrips2D.from_fields(colors=[SONAR_TRUE_COLOR], radii=[0.004], draw_order=34.0),
        static=True,
    )
    stream.log(
        _path(prefix, "world/collisions"),
        rr.Points2D.from_fields(radii=[0.06], colors=[OUTCOME_COLORS["COLLIDED"]], draw_order=45.0),
        static=True,
    )


# series colours, the same in every recording's column (rerun picks them by entity path
# otherwise, so g_x was green beside one recording and blue beside the other)
SERIES_FIRST, SERIES_SECOND, SERIES_THIRD = (31, 119, 180), (148, 103, 189), (120, 120, 120)


def _log_series_styles(rr: Any, stream: Any, prefix: str, relearn: bool) -> None:
    """Series names and styles, static."""
    first, second, third = SERIES_FIRST, SERIES_SECOND, SERIES_THIRD
    for name, names, colors in (
        ("camera", ["g_x", "g_h", "visible"], [first, second, third]),
        ("sonar", ["nearest range, sensed [m]", "nearest range, true [m]"], [first, third]),
        ("state", ["state"], [first]),
        ("action", ["action", "mode"], [first, second]),
        ("reward", ["reward", "learned"], [first, third]),
        (
            "episodes/success_rate",
            ["success (running)", f"success (last {SUCCESS_WINDOW})"],
            [first, second],
        ),
    ):
        stream.log(_path(prefix, name), rr.SeriesLines(names=names, colors=colors), static=True)
    stream.log(
        _path(prefix, "episodes/outcome"),
        rr.SeriesPoints(
            names=["outcome (1 reached, 2 collided, 3 timeout, 4 out)"], colors=[third]
        ),
        static=True,
    )
    if relearn:
        stream.log(
            _path(prefix, "relearn/in_s_r"),
            rr.SeriesLines(names=["in S_r"], colors=[(230, 60, 200)]),  # S_r as in q/relearn_states
            static=True,
        )


def _attachment(rec: Recording, name: str) -> np.ndarray | None:
    """An attachment, without a pass over the file when the recording has none of that name."""
    return rec.attachment(name) if name in rec.attachment_names else None


def _log_q(rr: Any, stream: Any, prefix: str, rec: Recording, sr: np.ndarray | None) -> None:
    """The final Q-table as pictures: max Q and the greedy action per state; S_r, S_u."""
    from navlearn.sim.robot import ACTION_NAMES

    q = _attachment(rec, "q_final.npy")
    if q is None:
        q = _attachment(rec, "q_initial.npy")
    if q is None or q.ndim != 2:
        return
    radices = rec.spec().radices
    if math.prod(radices) != q.shape[0]:
        radices = (1, q.shape[0])
    stream.log(
        _path(prefix, "q/max_q"), rr.Image(colormap(q_grid(q.max(axis=1), radices))), static=True
    )
    labels = [
        (i, name, tuple(int(c) for c in _action_color(i))) for i, name in enumerate(ACTION_NAMES)
    ]
    labels.append((UNLEARNED, "Q = 0 (unlearned)", (30, 30, 30)))
    stream.log(_path(prefix, "q/greedy_action"), rr.AnnotationContext(labels), static=True)
    stream.log(
        _path(prefix, "q/greedy_action"),
        rr.SegmentationImage(q_grid(greedy_classes(q), radices)),
        static=True,
    )
    su = _attachment(rec, "unexperienced_states.npy")
    if sr is not None or su is not None:
        mask = np.zeros(q.shape[0], np.uint8)
        if su is not None:
            mask[np.asarray(su, np.int64)] = 2
        if sr is not None:
            mask[np.asarray(sr, np.int64)] = 1
        ctx = [(0, "other", (0, 0, 0)), (1, "S_r", (230, 60, 200)), (2, "S_u", (250, 200, 40))]
        stream.log(_path(prefix, "q/relearn_states"), rr.AnnotationContext(ctx), static=True)
        stream.log(
            _path(prefix, "q/relearn_states"),
            rr.SegmentationImage(q_grid(mask, radices)),
            static=True,
        )


def _action_color(i: int) -> np.ndarray:
    """A distinct colour per action (a 9-step hue wheel)."""
    hue = i / 9.0
    k = (np.array([5.0, 3.0, 1.0]) + hue * 6.0) % 6.0
    rgb = 1.0 - np.clip(np.minimum(k, 4.0 - k), 0.0, 1.0) * 0.75
    return np.round(rgb * 255).astype(np.uint8)


def _info_text(rec: Recording, sr: np.ndarray | None, stats: RecordingStats, counts: dict) -> str:
    """A Markdown summary of a recording."""
    md = rec.metadata
    n = max(stats.episodes, 1)
    lines = [
        f"# {rec.path.name}",
        "",
        f"- phase **{rec.phase}** in world **{rec.world}**, seed {md.get('seed')}",
        f"- state space {rec.spec().label} ({rec.spec().n_states} states)",
        f"- episodes shown {stats.episodes}, decisions {stats.decisions} "
        f"(logged {stats.rows}), success {counts.get('REACHED', 0) / n:.1%}",
        "- outcomes " + ", ".join(f"{k} {counts.get(k, 0)}" for k in OUTCOME_CODES),
    ]
    for k in ("rs_p", "rs_c", "rs_d"):
        if md.get(k) is not None:
            lines.append(f"- {k.upper()} {float(md[k]):.1%}")
    if md.get("parent"):
        lines.append(f"- parent {md['parent']}")
    if rec.truncated:
        lines.append("- **cut off**: the complete episodes before the cut are shown")
    if sr is not None:
        from navlearn.state.quantizer import Quantizer

        quant = Quantizer(rec.spec())
        lines += ["", f"## S_r: {len(sr)} states", ""]
        for s in np.asarray(sr, np.int64)[:200]:
            bins = ", ".join(f"{k} {v}" for k, v in quant.decode(int(s)).items())
            lines.append(f"- {int(s)}: {bins}")
        if len(sr) > 200:
            lines.append(f"- ... and {len(sr) - 200} more")
    return "\n".join(lines)


def _concat(eps: list[Episode], name: str) -> np.ndarray:
    return np.concatenate([getattr(e, name) for e in eps])


class _RecordingLogger:
    """Logs one recording's episodes under its prefix, a batch of episodes at a time."""

    def __init__(
        self, rr: Any, stream: Any, prefix: str, rec: Recording, stride: int, world: Any
    ) -> None:
        self.rr, self.stream, self.prefix, self.rec, self.stride = rr, stream, prefix, rec, stride
        # with noise, the true ranges are drawn beside the sensed ones (from the true pose)
        self.geom = SensorGeometry.of(world) if world.noise.enabled else None
        sr = _attachment(rec, "relearn_states.npy")
        self.sr = None if sr is None else np.asarray(sr, np.int64).ravel()
        self.in_sr = None
        if self.sr is not None:
            self.in_sr = np.zeros(max(rec.spec().n_states, int(self.sr.max(initial=-1)) + 1), bool)
            self.in_sr[self.sr] = True
        self.queue: list[Episode] = []
        self.g0: list[int] = []  # global index of each queued episode's first decision
        self.queued = 0  # decisions queued
        self.rows = 0  # decisions logged
        self.reached = 0
        self.seen = 0
        self.window: list[bool] = []
        self.counts: dict[str, int] = {}

    def add(self, ep: Episode, g0: int) -> None:
        """Queue one episode whose first decision has global index ``g0``."""
        self.queue.append(ep)
        self.g0.append(g0)
        self.queued += ep.steps
        self.counts[ep.outcome] = self.counts.get(ep.outcome, 0) + 1

    def flush(self) -> None:
        """Send the queued episodes' columns."""
        if self.queue:
            self._send_decisions(self.queue, np.array(self.g0, np.int64))
            self._send_episodes(self.queue, np.array(self.g0, np.int64))
        self.queue, self.g0, self.queued = [], [], 0

    def _send_decisions(self, eps: list[Episode], g0: np.ndarray) -> None:
        rr, send, p = self.rr, self.stream.send_columns, self.prefix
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
            _path(p, "world/robot"),
            indexes=idx,
            columns=rr.Points2D.columns(positions=xy, colors=colors),
            strict=True,
        )
        send(
            _path(p, "world/robot/heading"),
            indexes=idx,
            columns=rr.Arrows2D.columns(origins=xy, vectors=heading_vectors(pose)),
            strict=True,
        )
        rays = sonar_rays(pose, _concat(eps, "sonar")[keep]).reshape(-1, 2)
        strips = _strips(rays, np.full(n * N_SONAR, 2))
        send(
            _path(p, "world/sonar"),
            indexes=idx,
            columns=rr.LineStrips2D.columns(strips=strips).partition(np.full(n, N_SONAR)),
            strict=True,
        )
        if self.geom is not None:
            sensed = _concat(eps, "sonar")[keep]
            # a damaged chunk's rows have no pose (NaN): nothing to draw there either
            true = np.full_like(sensed, np.nan)
            for i in np.flatnonzero(np.isfinite(pose).all(axis=1)).tolist():
                true[i] = sonar_ranges(self.geom, *pose[i].tolist())
            rays = sonar_rays(pose, true).reshape(-1, 2)
            send(
                _path(p, "world/sonar_true"),
                indexes=idx,
                columns=rr.LineStrips2D.columns(
                    strips=_strips(rays, np.full(n * N_SONAR, 2))
                ).partition(np.full(n, N_SONAR)),
                strict=True,
            )
            send(
                _path(p, "sonar"),
                indexes=idx,
                columns=rr.Scalars.columns(
                    scalars=np.stack([sensed.min(axis=1), true.min(axis=1)], axis=1)
                ),
                strict=True,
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
                _path(p, name), indexes=idx, columns=rr.Scalars.columns(scalars=values), strict=True
            )

    def _send_episodes(self, eps: list[Episode], g0: np.ndarray) -> None:
        rr, send, p = self.rr, self.stream.send_columns, self.prefix
        index = np.array([e.index for e in eps], np.int64)
        outcome = [e.outcome for e in eps]
        steps = np.array([e.steps for e in eps], np.int64)
        t1 = np.array([e.end_time_ns for e in eps], np.int64)
        t0 = np.array(
            [int(round(e.t[0] * 1e9)) if e.steps else e.end_time_ns for e in eps], np.int64
        )
        g1 = g0 + np.maximum(steps - 1, 0)
        reached = np.array([o == "REACHED" for o in outcome])
        cum, win = running_success(reached, (self.reached, self.seen), self.window)
        self.reached += int(reached.sum())
        self.seen += len(reached)
        self.window = (self.window + reached.tolist())[-SUCCESS_WINDOW:]
        at_end = _times(rr, t1, g1, index)
        send(
            _path(p, "episodes/outcome"),
            indexes=at_end,
            columns=rr.Scalars.columns(
                scalars=np.array([OUTCOME_CODES.get(o, 0) for o in outcome], np.float64)
            ),
            strict=True,
        )
        send(
            _path(p, "episodes/success_rate"),
            indexes=at_end,
            columns=rr.Scalars.columns(scalars=np.stack([cum, win], axis=1)),
            strict=True,
        )
        text = [
            f"episode {e.index}: {e.outcome} after {e.steps} decisions ({e.duration:.1f} s)"
            for e in eps
        ]
        send(
            _path(p, "episodes/log"),
            indexes=at_end,
            columns=rr.TextLog.columns(
                text=text, level=[OUTCOME_LEVELS.get(o, "INFO") for o in outcome]
            ),
            strict=True,
        )
        # the trajectories, each at the start of its episode, coloured by outcome:
        # every stride-th pose and the end pose
        trajs = [np.vstack([e.pose[:: self.stride, :2], [e.end_pose[:2]]]) for e in eps]
        colors = pack_colors(
            np.array([OUTCOME_COLORS.get(o, (255, 255, 255, 255)) for o in outcome])
        )
        send(
            _path(p, "world/trajectory"),
            indexes=_times(rr, t0, g0, index),
            columns=rr.LineStrips2D.columns(
                strips=_strips(np.vstack(trajs), [len(t) for t in trajs]), colors=colors
            ),
            strict=True,
        )
        hit = np.flatnonzero([o == "COLLIDED" for o in outcome])
        if hit.size:
            ends = np.array([eps[i].end_pose[:2] for i in hit], np.float32)
            send(
                _path(p, "world/collisions"),
                indexes=_times(rr, t1[hit], g1[hit], index[hit]),
                columns=rr.Points2D.columns(positions=ends),
                strict=True,
            )

    def finish(self, stats: RecordingStats) -> None:
        """The static pictures and the summary, once every episode is logged."""
        rr, p = self.rr, self.prefix
        _log_q(rr, self.stream, p, self.rec, self.sr)
        curve = self.rec.result.get("curve") or []
        pts = [(int(c["trials"]), float(c["success_rate"])) for c in curve if "trials" in c]
        if pts:
            self.stream.log(
                _path(p, "episodes/greedy_success"),
                rr.SeriesLines(names=["greedy success (evaluation)"]),
                static=True,
            )
            self.stream.send_columns(
                _path(p, "episodes/greedy_success"),
                indexes=[rr.TimeColumn("episode", sequence=[max(t - 1, 0) for t, _ in pts])],
                columns=rr.Scalars.columns(scalars=[r for _, r in pts]),
                strict=True,
            )
        self.stream.log(
            _path(p, "info"),
            rr.TextDocument(
                _info_text(self.rec, self.sr, stats, self.counts), media_type="text/markdown"
            ),
            static=True,
        )


def _log_recording(
    rr: Any,
    stream: Any,
    prefix: str,
    rec: Recording,
    episodes: slice | None,
    stride: int,
    batch: int,
    fast: bool,
) -> RecordingStats:
    """Log one recording under ``prefix``; what was logged."""
    from navlearn.sim.world import world_from_dict

    stats = RecordingStats(str(rec.path), prefix)
    world = world_from_dict(rec.world_data() or {}, str(rec.path))
    _log_world(rr, stream, prefix, world)
    log = _RecordingLogger(rr, stream, prefix, rec, stride, world)
    _log_series_styles(rr, stream, prefix, log.sr is not None)
    start = (episodes.start or 0) if episodes is not None else 0
    stop = episodes.stop if episodes is not None else None
    g = sum(ep.steps for ep in rec.episodes(stop=start)) if start else 0
    for ep in rec.episodes(sensors=True, start=start, stop=stop, fast=fast):
        log.add(ep, g)
        g += ep.steps
        stats.episodes += 1
        stats.decisions += ep.steps
        if log.queued >= batch:
            log.flush()
    log.flush()
    stats.rows = log.rows
    stats.truncated = rec.truncated
    stats.fast = fast and rec.fast_sensors
    log.finish(stats)
    return stats


FIELD_MARGIN = 0.4  # metres shown around the field in the top views


def blueprint(
    prefixes: Sequence[str],
    names: Sequence[str] | None = None,
    fields: Sequence[tuple[float, float]] | None = None,
) -> Any:
    """The default layout: the top view large, the time series beside it; one column per
    recording when there are several. ``fields`` (width, height in metres, one per
    recording) frame the top views on the field rather than on whatever the sonar rays
    reach."""
    import rerun.blueprint as rrb

    names = list(names or prefixes)
    fields = list(fields or [None] * len(prefixes))  # type: ignore[list-item]
    panels = [
        _panel(rrb, p, n if len(prefixes) > 1 else "", f)
        for p, n, f in zip(prefixes, names, fields, strict=True)
    ]
    root = panels[0] if len(panels) == 1 else rrb.Horizontal(*panels)
    # The side panels (sources, blueprint tree, selection) took a third of the window in
    # a browser; they stay a click away. Following, the time cursor ends at the end of
    # the data, where "all trajectories so far" shows them all.
    return rrb.Blueprint(
        root,
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(timeline="sim_time", play_state="following"),
    )


def _panel(rrb: Any, prefix: str, name: str, field: tuple[float, float] | None = None) -> Any:
    """One recording's views."""
    root = _path(prefix) if prefix else "/"
    at = (lambda s: f"{root.rstrip('/')}/{s}") if prefix else (lambda s: f"/{s}")
    title = f"{name}: " if name else ""
    every = rrb.TimeRangeBoundary.infinite()
    upto = rrb.TimeRangeBoundary.cursor_relative()
    bounds = None
    if field is not None:  # after the y-flip the field spans [0, w] x [0, h] as well
        w, h = field
        m = FIELD_MARGIN
        bounds = rrb.VisualBounds2D(x_range=[-m, w + m], y_range=[-m, h + m])
    history = rrb.Spatial2DView(
        name=f"{title}all trajectories and collisions so far",
        origin=root,
        contents=[
            at("world"),
            at("world/field"),
            at("world/start_region"),
            at("world/start_label"),
            at("world/target"),
            at("world/obstacles"),
            at("world/trajectory"),
            at("world/collisions"),
        ],
        time_ranges=[rrb.VisibleTimeRange(t, start=every, end=upto) for t in TIMELINES],
        visual_bounds=bounds,
    )
    top = rrb.Spatial2DView(
        name=f"{title}top view", origin=root, contents=[at("world/**")], visual_bounds=bounds
    )
    # the whole recording on the x axis: a window that follows the cursor showed nothing
    # once the cursor was past the end of one of two recordings side by side
    whole = rrb.TimeAxis(view_range=rrb.TimeRange(start=every, end=every))

    def plot(label: str, origin: str, **kw: Any) -> Any:
        return rrb.TimeSeriesView(name=f"{title}{label}", origin=at(origin), axis_x=whole, **kw)

    series = [
        plot("camera", "camera"),
        plot("sonar: sensed and true", "sonar"),
        plot("state", "state", contents=[at("state"), at("relearn/**")]),
        plot("action and mode", "action"),
        plot("reward", "reward"),
        plot("episodes", "episodes"),
    ]
    extra = rrb.Tabs(
        history,
        rrb.Spatial2DView(name=f"{title}max Q per state", origin=at("q/max_q")),
        rrb.Spatial2DView(name=f"{title}greedy action per state", origin=at("q/greedy_action")),
        rrb.Spatial2DView(name=f"{title}S_r and S_u", origin=at("q/relearn_states")),
        rrb.TextLogView(name=f"{title}episode log", origin=at("episodes/log")),
        rrb.TextDocumentView(name=f"{title}info", origin=at("info")),
    )
    if name:  # side by side: one column per recording
        return rrb.Vertical(top, rrb.Tabs(*series), extra, row_shares=[3, 2, 2], name=name)
    return rrb.Horizontal(
        rrb.Vertical(top, extra, row_shares=[3, 2]),
        rrb.Vertical(*series),
        column_shares=[3, 2],
    )


WEB_PORT = 9090  # rerun's default port for the web viewer's page


def web_viewer_url(grpc_url: str, web_port: int = WEB_PORT) -> str:
    """The page to open in a browser for a served stream (the web viewer on ``web_port``,
    told where the data is)."""
    from urllib.parse import quote

    return f"http://localhost:{web_port}/?url={quote(grpc_url, safe=':/')}"


NO_VIEWER_HINT = "save the run with --save FILE.rrd, or serve it with --web"


def spawn_viewer(rr: Any, stream: Any, blueprint: Any) -> None:
    """Start a rerun viewer for ``stream``: the ``rerun`` on PATH, else the one that
    rerun-sdk installed beside this Python (a venv used without activating it, where
    rerun's own lookup fails with a traceback)."""
    import os
    import shutil
    import sys

    if sys.platform.startswith("linux") and not any(
        os.environ.get(v) for v in ("DISPLAY", "WAYLAND_DISPLAY", "WAYLAND_SOCKET")
    ):
        raise ViewerError(
            f"no display to open the rerun viewer on (DISPLAY unset); {NO_VIEWER_HINT}"
        )
    beside = str(Path(sys.executable).parent)
    exe = shutil.which("rerun") or shutil.which("rerun", path=beside)
    if exe is None:
        raise ViewerError(f"no rerun viewer on PATH or in {beside}; {NO_VIEWER_HINT}")
    try:
        rr.spawn(executable_path=exe, default_blueprint=blueprint, recording=stream)
    except RuntimeError as exc:
        first = (str(exc).strip().splitlines() or ["no reason given"])[0]
        raise ViewerError(f"the rerun viewer did not start ({first}); {NO_VIEWER_HINT}") from None


def view(
    paths: Sequence[str | Path] | str | Path,
    episodes: slice | None = None,
    stride: int = 1,
    save: str | Path | None = None,
    web: bool = False,
    spawn: bool = True,
    *,
    batch: int = BATCH_DECISIONS,
    fast: bool = True,
    web_port: int = WEB_PORT,
    grpc_port: int | None = None,
    open_browser: bool = False,
) -> dict[str, Any]:
    """Show recordings in rerun: into ``save`` (an .rrd), a web viewer, or a spawned viewer.

    ``episodes`` selects episodes by position in each recording (``slice(0, 20)``),
    ``stride`` logs the decisions whose global index is a multiple of it. Returns what was
    logged per recording and in all, and under ``stream`` the open RecordingStream of a
    web viewer or spawned viewer (a web viewer's server lives as long as it does). A web
    viewer's page is served on ``web_port`` and its data on ``grpc_port`` (None: rerun's
    default, 9876); ``open_browser`` asks the system to open the page.
    """
    if isinstance(paths, str | Path):
        paths = [paths]
    if not paths:
        raise ValueError("view: no recording given")
    if stride < 1:
        raise ValueError(f"stride must be at least 1, got {stride}")
    if episodes is not None and (episodes.step not in (None, 1) or (episodes.start or 0) < 0):
        raise ValueError("episodes: a slice START:STOP of non-negative positions, step 1")
    if save is None and not web and not spawn:
        raise ValueError("view: nothing to show into (give save=, web=True or spawn=True)")
    recs = [open_recording(p) for p in paths]  # every file checked before anything is logged
    for r in recs:
        if not r.world_data():
            raise RecordingError(f"{r.path}: no world_data in its metadata; cannot draw the world")
    import rerun as rr

    prefixes = entity_prefixes([r.path for r in recs])
    from navlearn.sim.world import world_from_dict

    worlds = [world_from_dict(r.world_data() or {}, str(r.path)) for r in recs]
    fields = [(w.width, w.height) for w in worlds]
    bp = blueprint(prefixes, prefixes, fields)
    stream = rr.RecordingStream(APPLICATION_ID)
    url = None
    if save is not None:
        Path(save).parent.mkdir(parents=True, exist_ok=True)  # as every output of navlearn
        try:
            stream.save(save, default_blueprint=bp)
        except RuntimeError as exc:  # rerun's own error for a file it cannot open
            first = (str(exc).strip().splitlines() or ["no reason given"])[0]
            raise ViewerError(f"{save}: cannot write the .rrd ({first})") from None
    elif web:
        url = stream.serve_grpc(grpc_port=grpc_port, default_blueprint=bp)
        rr.serve_web_viewer(web_port=web_port, open_browser=open_browser, connect_to=url)
    else:
        spawn_viewer(rr, stream, bp)
    t0 = time.perf_counter()
    try:
        stats = [
            _log_recording(rr, stream, p, r, episodes, stride, batch, fast)
            for p, r in zip(prefixes, recs, strict=True)
        ]
    finally:
        lost: RuntimeError | None = None
        try:
            stream.flush()
        except RuntimeError as exc:  # a spawned viewer that died (no GPU, closed at once...)
            lost = exc
        if save is not None:
            stream.disconnect()
    if lost is not None:
        first = (str(lost).strip().splitlines() or ["no reason given"])[0]
        if save is not None:
            raise ViewerError(f"{save}: writing the .rrd failed ({first})")
        raise ViewerError(f"the rerun viewer stopped answering ({first}); {NO_VIEWER_HINT}")
    return {
        "recordings": [s.__dict__ for s in stats],
        "prefixes": prefixes,
        "episodes": sum(s.episodes for s in stats),
        "decisions": sum(s.decisions for s in stats),
        "rows": sum(s.rows for s in stats),
        "seconds": time.perf_counter() - t0,
        "save": None if save is None else str(save),
        "url": url,
        "web_url": None if url is None else web_viewer_url(url, web_port),
        "stream": stream if save is None else None,
    }
