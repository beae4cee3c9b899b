"""What is logged once per recording, static: the world, the series' names and colours,
the Q-table's pictures and the info document; and the entity paths and colours that
every part of the view shares.

Entity paths, below a prefix ``P`` (empty for one recording; the file stem with several):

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

:mod:`navlearn.view.rerun_log` sends the per-decision and per-episode columns.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from navlearn.codes import Outcome
from navlearn.replay.reader import Recording
from navlearn.sim.robot import ACTION_NAMES
from navlearn.sim.world import ROBOT_RADIUS, World
from navlearn.state.quantizer import Quantizer
from navlearn.view.drawing import (
    SUCCESS_WINDOW,
    UNLEARNED,
    action_color,
    colormap,
    greedy_classes,
    q_grid,
)

TIMELINES = ("sim_time", "step", "episode")

OUTCOME_CODES = {o.name: int(o) for o in Outcome if o != Outcome.NONE}  # an ending's code, by name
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
# robot colour by action mode, indexed by codes.Mode
MODE_COLORS = np.array(
    [(200, 200, 200, 255), (70, 130, 230, 255), (40, 200, 200, 255), (250, 200, 40, 255)],
    dtype=np.uint8,
)
SONAR_COLOR = (120, 170, 255, 160)
SONAR_TRUE_COLOR = (90, 90, 90, 110)  # the true ranges, under the sensed ones
START_COLOR = (70, 130, 230, 255)  # the start region's outline and label


def entity_path(prefix: str, *parts: str) -> str:
    """The entity path of ``parts`` below ``prefix`` (empty: the root)."""
    return "/" + "/".join(p for p in (prefix, *parts) if p)


def log_world(rr: Any, stream: Any, prefix: str, world: World) -> None:
    """The field, the start region, the target and the obstacles, static."""
    w, h = world.width, world.height
    # y-flip: rerun's 2D views draw y down; the field is y up (its data stay in metres)
    stream.log(
        entity_path(prefix, "world"),
        rr.Transform3D(translation=[0.0, h, 0.0], mat3x3=[[1, 0, 0], [0, -1, 0], [0, 0, 1]]),
        static=True,
    )
    stream.log(
        entity_path(prefix, "world/field"),
        rr.LineStrips2D(
            [[[0, 0], [w, 0], [w, h], [0, h], [0, 0]]], colors=[(90, 90, 90)], radii=0.01
        ),
        static=True,
    )
    s = world.start
    stream.log(
        entity_path(prefix, "world/start_region"),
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
        entity_path(prefix, "world/start_label"),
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
        entity_path(prefix, "world/target"),
        rr.Points2D([[t.x, t.y]], radii=[t.radius], colors=[(40, 170, 60)], labels=["target"]),
        static=True,
    )
    obs = list(world.obstacles)
    stream.log(
        entity_path(prefix, "world/obstacles"),
        rr.Points2D(
            [[o.x, o.y] for o in obs] or np.zeros((0, 2)),
            radii=[o.radius for o in obs],
            colors=[(110, 110, 110)] * len(obs),
        ),
        static=True,
    )
    stream.log(
        entity_path(prefix, "world/robot"),
        rr.Points2D.from_fields(radii=[ROBOT_RADIUS], draw_order=40.0),
        static=True,
    )
    stream.log(
        entity_path(prefix, "world/robot/heading"),
        rr.Arrows2D.from_fields(colors=[(255, 255, 255)], radii=[0.02], draw_order=41.0),
        static=True,
    )
    stream.log(
        entity_path(prefix, "world/sonar"),
        rr.LineStrips2D.from_fields(colors=[SONAR_COLOR], radii=[0.006], draw_order=35.0),
        static=True,
    )
    stream.log(
        entity_path(prefix, "world/sonar_true"),
        rr.LineStrips2D.from_fields(colors=[SONAR_TRUE_COLOR], radii=[0.004], draw_order=34.0),
        static=True,
    )
    stream.log(
        entity_path(prefix, "world/collisions"),
        rr.Points2D.from_fields(radii=[0.06], colors=[OUTCOME_COLORS["COLLIDED"]], draw_order=45.0),
        static=True,
    )


# series colours, the same in every recording's column (rerun picks them by entity path
# otherwise, so g_x was green beside one recording and blue beside the other)
SERIES_FIRST, SERIES_SECOND, SERIES_THIRD = (31, 119, 180), (148, 103, 189), (120, 120, 120)


def log_series_styles(rr: Any, stream: Any, prefix: str, relearn: bool) -> None:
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
        stream.log(
            entity_path(prefix, name), rr.SeriesLines(names=names, colors=colors), static=True
        )
    stream.log(
        entity_path(prefix, "episodes/outcome"),
        rr.SeriesPoints(
            names=["outcome (1 reached, 2 collided, 3 timeout, 4 out)"], colors=[third]
        ),
        static=True,
    )
    if relearn:
        stream.log(
            entity_path(prefix, "relearn/in_s_r"),
            rr.SeriesLines(names=["in S_r"], colors=[(230, 60, 200)]),  # S_r as in q/relearn_states
            static=True,
        )


def attachment(rec: Recording, name: str) -> np.ndarray | None:
    """An attachment, without a pass over the file when the recording has none of that name."""
    return rec.attachment(name) if name in rec.attachment_names else None


def log_q(rr: Any, stream: Any, prefix: str, rec: Recording, sr: np.ndarray | None) -> None:
    """The final Q-table as pictures: max Q and the greedy action per state; S_r, S_u."""
    q = attachment(rec, "q_final.npy")
    if q is None:
        q = attachment(rec, "q_initial.npy")
    if q is None or q.ndim != 2:
        return
    radices = rec.spec().radices
    if math.prod(radices) != q.shape[0]:
        radices = (1, q.shape[0])
    stream.log(
        entity_path(prefix, "q/max_q"),
        rr.Image(colormap(q_grid(q.max(axis=1), radices))),
        static=True,
    )
    labels = [
        (i, name, tuple(int(c) for c in action_color(i))) for i, name in enumerate(ACTION_NAMES)
    ]
    labels.append((UNLEARNED, "Q = 0 (unlearned)", (30, 30, 30)))
    stream.log(entity_path(prefix, "q/greedy_action"), rr.AnnotationContext(labels), static=True)
    stream.log(
        entity_path(prefix, "q/greedy_action"),
        rr.SegmentationImage(q_grid(greedy_classes(q), radices)),
        static=True,
    )
    su = attachment(rec, "unexperienced_states.npy")
    if sr is not None or su is not None:
        mask = np.zeros(q.shape[0], np.uint8)
        if su is not None:
            mask[np.asarray(su, np.int64)] = 2
        if sr is not None:
            mask[np.asarray(sr, np.int64)] = 1
        ctx = [(0, "other", (0, 0, 0)), (1, "S_r", (230, 60, 200)), (2, "S_u", (250, 200, 40))]
        stream.log(entity_path(prefix, "q/relearn_states"), rr.AnnotationContext(ctx), static=True)
        stream.log(
            entity_path(prefix, "q/relearn_states"),
            rr.SegmentationImage(q_grid(mask, radices)),
            static=True,
        )


def info_text(
    rec: Recording,
    sr: np.ndarray | None,
    shown: tuple[int, int, int],
    counts: dict[str, int],
    left_out: str | None = None,
) -> str:
    """A Markdown summary of a recording; ``shown``: the episodes, decisions and rows
    logged; ``left_out``: what the view left out, in a sentence."""
    episodes, decisions, rows = shown
    md = rec.metadata
    n = max(episodes, 1)
    lines = [
        f"# {rec.path.name}",
        "",
        f"- phase **{rec.phase}** in world **{rec.world}**, seed {md.get('seed')}",
        f"- state space {rec.spec().label} ({rec.spec().n_states} states)",
        f"- episodes shown {episodes}, decisions {decisions} "
        f"(logged {rows}), success {counts.get('REACHED', 0) / n:.1%}",
        "- outcomes " + ", ".join(f"{k} {counts.get(k, 0)}" for k in OUTCOME_CODES),
    ]
    if left_out:
        lines.append(f"- left out: {left_out}")
    for k in ("rs_p", "rs_c", "rs_d"):
        if md.get(k) is not None:
            lines.append(f"- {k.upper()} {float(md[k]):.1%}")
    if md.get("parent"):
        lines.append(f"- parent {md['parent']}")
    if rec.truncated:
        lines.append("- **cut off**: the complete episodes before the cut are shown")
    if sr is not None:
        quant = Quantizer(rec.spec())
        lines += ["", f"## S_r: {len(sr)} states", ""]
        for s in np.asarray(sr, np.int64)[:200]:
            bins = ", ".join(f"{k} {v}" for k, v in quant.decode(int(s)).items())
            lines.append(f"- {int(s)}: {bins}")
        if len(sr) > 200:
            lines.append(f"- ... and {len(sr) - 200} more")
    return "\n".join(lines)
