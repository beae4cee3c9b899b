"""A map of a world from what the robot sensed there: its recordings' sonar, camera and
poses, never the world the harness stored beside them (:func:`map_world`).

The objects are discs of the robots' trash cans. Every sonar echo says a disc's nearest
surface lies ``range`` ahead inside the sensor's 30-degree cone, so the centre lies on an
arc ``range + robot radius + disc radius`` away across the cone; the arcs of all echoes
are voted into a 2 cm grid (a Hough transform for circles) and the discs are its peaks.
The target is the peak the camera's bearings point at. The other peaks become obstacles
one at a time while each makes the sonar readings the map predicts at the recorded poses
agree with the recorded ones more often; then every disc's centre and radius are fitted
to those readings by Gauss-Newton with the sensors' exact model. The field's far edges
lie between the last poses inside it and the first outside (episodes that left it), the
start region is the box of the recorded starts and the time limit the longest episode's.

The map is a :class:`~navlearn.sim.world.World`, so everything that runs in a world
runs in it: evaluations, rehearsal, consolidation (the ``recorded`` preset).
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from navlearn.errors import RecordingError
from navlearn.settings import toml_value
from navlearn.sim.batch_sensors import sonar_ranges_batch
from navlearn.sim.noise import NoiseSpec
from navlearn.sim.sensors import (
    CAMERA_HALF_FOV,
    SONAR_ANGLES,
    SONAR_HALF_CONE,
    SONAR_MAX_RANGE,
    SensorGeometry,
)
from navlearn.sim.world import OBJECT_RADIUS, ROBOT_RADIUS, Circle, StartRegion, World

CELL = 0.02  # metres, the vote grid
ARC_POINTS = 9  # votes per echo across its cone
AGREE = 0.1  # metres: a predicted reading within this of the recorded one agrees
MIN_GAIN = 0.002  # an obstacle joins the map if it makes this many more readings agree
FIT_DECISIONS = 30_000  # recorded poses the selection and the fit compare readings at
MIN_SEPARATION = 0.3  # metres between two discs' centres at least (they do not overlap)


@dataclass
class Sensed:
    """What a robot sensed in one world, as arrays (decisions subsampled, episodes whole)."""

    pose: np.ndarray  # (n, 3) x, y, heading: the pose of each decision kept
    sonar: np.ndarray  # (n, 12) metres
    camera: np.ndarray  # (n, 4) visible, g_x, g_h, side
    outcomes: list[str]  # per episode
    starts: np.ndarray  # (e, 3) every episode's start pose
    region: np.ndarray  # (e,) bool: the episode started in the start region (no curriculum)
    ends: np.ndarray  # (e, 3) every episode's end pose
    durations: np.ndarray  # (e,) seconds
    decisions: int  # decisions read in all


@dataclass(frozen=True)
class WorldMap:
    """A world mapped from recordings, and how well it explains them."""

    world: World
    echoes: int
    """sonar echoes voted"""
    agreement: float
    """the fraction of the recorded sonar readings the map predicts within 0.1 m"""
    decisions: int
    episodes: int

    def summary(self) -> dict[str, object]:
        w = self.world
        return {
            "world": w.name,
            "target": [round(w.target.x, 4), round(w.target.y, 4), round(w.target.radius, 4)],
            "obstacles": [[round(o.x, 4), round(o.y, 4), round(o.radius, 4)] for o in w.obstacles],
            "field": [round(w.width, 3), round(w.height, 3)],
            "agreement": round(self.agreement, 4),
            "echoes": self.echoes,
            "decisions": self.decisions,
            "episodes": self.episodes,
        }


def map_world(sensed: Sensed, name: str, noise: NoiseSpec | None = None) -> WorldMap:
    """The world whose sensors would have read what ``sensed`` holds (module docstring)."""
    if len(sensed.pose) == 0 or not sensed.outcomes:
        raise RecordingError(f"{name}: no decision recorded to map the world from")
    peaks = _peaks(_votes(sensed.pose, sensed.sonar))
    if not peaks:
        raise RecordingError(f"{name}: no sonar echo recorded: nothing to map")
    rng = np.random.default_rng(0)
    keep = rng.choice(len(sensed.pose), size=min(len(sensed.pose), FIT_DECISIONS), replace=False)
    pose, sonar = sensed.pose[keep], sensed.sonar[keep]
    target = peaks.pop(_target_of(peaks, sensed.pose, sensed.camera))
    discs = [(target[0], target[1], OBJECT_RADIUS)]
    agree = _agreement(discs, pose, sonar)
    while peaks:  # greedy: the obstacle that makes the most readings agree, while one does
        tried = [_agreement([*discs, (x, y, OBJECT_RADIUS)], pose, sonar) for x, y in peaks]
        best = int(np.argmax(tried))
        if tried[best] < agree + MIN_GAIN:
            break
        agree = tried[best]
        x, y = peaks.pop(best)
        discs.append((x, y, OBJECT_RADIUS))
    discs = _fit(discs, pose, sonar)
    agree = _agreement(discs, pose, sonar)
    width, height = _field(sensed)
    # the start region's episodes (every episode, if a learning cut off in its curriculum
    # holds no other)
    starts = sensed.starts[sensed.region] if sensed.region.any() else sensed.starts
    heading = np.degrees(starts[:, 2])
    limit = float(np.max(sensed.durations))
    world = World(
        name=name,
        width=width,
        height=height,
        target=Circle(*discs[0]),
        obstacles=tuple(Circle(*d) for d in discs[1:]),
        start=StartRegion(
            (float(starts[:, 0].min()), float(starts[:, 0].max())),
            (float(starts[:, 1].min()), float(starts[:, 1].max())),
            (float(heading.min()), float(heading.max())),
        ),
        time_limit=round(limit, 1),
        description="mapped from recordings (navlearn.memory)",
        noise=noise if noise is not None else World.noise,
    )
    echoes = int(np.count_nonzero(sensed.sonar < SONAR_MAX_RANGE))
    return WorldMap(world, echoes, agree, sensed.decisions, len(sensed.outcomes))


def _votes(pose: np.ndarray, sonar: np.ndarray) -> tuple[np.ndarray, float, float]:
    """The vote grid of the disc centres the echoes allow, and its origin (x, y)."""
    robot, sensor = np.nonzero(sonar < SONAR_MAX_RANGE - 1e-9)
    reach = sonar[robot, sensor] + ROBOT_RADIUS + OBJECT_RADIUS
    across = np.linspace(-SONAR_HALF_CONE, SONAR_HALF_CONE, ARC_POINTS)
    angle = (pose[robot, 2] + SONAR_ANGLES[sensor])[:, None] + across[None, :]
    cx = pose[robot, 0][:, None] + reach[:, None] * np.cos(angle)
    cy = pose[robot, 1][:, None] + reach[:, None] * np.sin(angle)
    margin = SONAR_MAX_RANGE + ROBOT_RADIUS + OBJECT_RADIUS
    x0, y0 = float(pose[:, 0].min()) - margin, float(pose[:, 1].min()) - margin
    nx = int((float(pose[:, 0].max()) + margin - x0) / CELL) + 1
    ny = int((float(pose[:, 1].max()) + margin - y0) / CELL) + 1
    ix = np.floor((cx - x0) / CELL).astype(np.int64).ravel()
    iy = np.floor((cy - y0) / CELL).astype(np.int64).ravel()
    grid = np.bincount(ix * ny + iy, minlength=nx * ny).reshape(nx, ny).astype(np.float64)
    return grid, x0, y0


def _peaks(
    votes: tuple[np.ndarray, float, float], share: float = 0.03
) -> list[tuple[float, float]]:
    """Disc centres: the grid's local maxima (5 x 5 box sums) of at least ``share`` of the
    highest, apart by MIN_SEPARATION, each at its 5 x 5 neighbourhood's centroid."""
    grid, x0, y0 = votes
    if not grid.any():
        return []
    pad = np.pad(grid, 2)
    box = np.zeros_like(grid)
    for dx in range(-2, 3):
        for dy in range(-2, 3):
            box += pad[2 + dx : pad.shape[0] - 2 + dx, 2 + dy : pad.shape[1] - 2 + dy]
    order = np.argsort(-box, axis=None, kind="stable")
    top = box.flat[order[0]]
    found: list[tuple[float, float]] = []
    for flat in order[:20_000]:
        if box.flat[flat] < share * top:
            break
        i, j = np.unravel_index(flat, box.shape)
        lo_i, lo_j = max(0, i - 2), max(0, j - 2)
        w = grid[lo_i : i + 3, lo_j : j + 3]
        ii, jj = np.mgrid[lo_i : lo_i + w.shape[0], lo_j : lo_j + w.shape[1]]
        x = x0 + (float((ii * w).sum() / w.sum()) + 0.5) * CELL
        y = y0 + (float((jj * w).sum() / w.sum()) + 0.5) * CELL
        if all(math.hypot(x - px, y - py) > MIN_SEPARATION for px, py in found):
            found.append((x, y))
    return found


def _target_of(peaks: list[tuple[float, float]], pose: np.ndarray, camera: np.ndarray) -> int:
    """The peak where the camera's bearings to the target meet (the camera sees only
    the target): the rays' least-squares crossing, the rays farthest from it left out
    twice; the peak nearest to it (appended if none lies within a disc's radius)."""
    seen = camera[:, 0] > 0.5
    if not seen.any():
        raise RecordingError("the camera never saw the target: the map has no target")
    p = pose[seen, :2]
    angle = pose[seen, 2] + np.arctan(-camera[seen, 1] * math.tan(CAMERA_HALF_FOV))
    d = np.stack((np.cos(angle), np.sin(angle)), axis=1)
    keep = np.ones(len(p), bool)
    point = p.mean(axis=0)
    for _ in range(3):
        dd, pp = d[keep], p[keep]
        proj = np.eye(2)[None] - dd[:, :, None] * dd[:, None, :]  # (n, 2, 2)
        point = np.linalg.solve(proj.sum(0), np.einsum("nij,nj->i", proj, pp))
        off = point[None] - p
        miss = np.abs(off[:, 0] * d[:, 1] - off[:, 1] * d[:, 0])  # distance of point to ray
        keep = miss <= np.quantile(miss, 0.8)
    near = [math.hypot(x - point[0], y - point[1]) for x, y in peaks]
    best = int(np.argmin(near)) if near else -1
    if best < 0 or near[best] > OBJECT_RADIUS:
        peaks.append((float(point[0]), float(point[1])))
        return len(peaks) - 1
    return best


def _predict(discs: list[tuple[float, float, float]], pose: np.ndarray) -> np.ndarray:
    geom = SensorGeometry(discs[0], tuple(discs[1:]))
    return sonar_ranges_batch(geom, pose[:, 0], pose[:, 1], pose[:, 2])


def _agreement(
    discs: list[tuple[float, float, float]], pose: np.ndarray, sonar: np.ndarray
) -> float:
    return float(np.mean(np.abs(_predict(discs, pose) - sonar) <= AGREE))


def _fit(
    discs: list[tuple[float, float, float]], pose: np.ndarray, sonar: np.ndarray, rounds: int = 6
) -> list[tuple[float, float, float]]:
    """Every disc's (x, y, radius) by Gauss-Newton on the readings that agree (a numeric
    Jacobian: each parameter moved by 0.1 mm)."""
    params = np.array(discs, dtype=np.float64).ravel()
    h = 1e-4
    for _ in range(rounds):
        here = _predict(_discs(params), pose)
        inlier = np.abs(here - sonar) <= AGREE
        res = (here - sonar)[inlier]
        jac = np.empty((res.size, params.size))
        for k in range(params.size):
            moved = params.copy()
            moved[k] += h
            jac[:, k] = (_predict(_discs(moved), pose)[inlier] - here[inlier]) / h
        step, *_ = np.linalg.lstsq(jac, -res, rcond=None)
        step = np.clip(step, -0.05, 0.05)  # at most 5 cm a round: the votes were close
        params = params + step
        params[2::3] = np.clip(params[2::3], 0.02, 1.0)
        if np.max(np.abs(step)) < 1e-5:
            break
    return _discs(params)


def _discs(params: np.ndarray) -> list[tuple[float, float, float]]:
    return [(float(a), float(b), float(c)) for a, b, c in params.reshape(-1, 3)]


def _field(sensed: Sensed) -> tuple[float, float]:
    """The field's far edges: between the farthest pose inside and the nearest end of an
    episode that left the field beyond it; the farthest pose inside where none left."""
    inside = sensed.pose
    ends = sensed.ends[[o == "OUT_OF_FIELD" for o in sensed.outcomes]]
    edges = []
    for axis in (0, 1):
        last = float(inside[:, axis].max())
        beyond = ends[ends[:, axis] > last, axis] if len(ends) else np.empty(0)
        edges.append((last + float(beyond.min())) / 2 if beyond.size else last)
    return edges[0], edges[1]


def sensed_from(episodes: Iterable, curriculum: int = 0, every: int = 1) -> Sensed:
    """:class:`Sensed` from episodes read with their sensors (every ``every``-th
    decision kept; the starts of episodes before ``curriculum`` left out)."""
    pose, sonar, camera, outcomes, starts, ends, durations = [], [], [], [], [], [], []
    region: list[bool] = []
    decisions = 0
    for e in episodes:
        if e.steps == 0 or e.pose is None or e.sensors_lost:
            continue
        decisions += e.steps
        pose.append(np.array(e.pose[::every]))
        sonar.append(np.array(e.sonar[::every]))
        camera.append(np.array(e.camera[::every]))
        outcomes.append(e.outcome)
        starts.append(e.start_pose)
        region.append(e.index >= curriculum)
        ends.append(e.end_pose)
        durations.append(e.duration)
    if not pose:
        return Sensed(np.empty((0, 3)), np.empty((0, 12)), np.empty((0, 4)), [], np.empty((0, 3)),
                      np.empty(0, bool), np.empty((0, 3)), np.empty(0), 0)  # fmt: skip
    return Sensed(
        np.concatenate(pose), np.concatenate(sonar), np.concatenate(camera), outcomes,
        np.array(starts, dtype=np.float64).reshape(-1, 3), np.array(region, dtype=bool),
        np.array(ends, dtype=np.float64).reshape(-1, 3),
        np.array(durations, dtype=np.float64), decisions,
    )  # fmt: skip


def world_toml(world: World) -> str:
    """A world as a world file (``load_world`` reads it back)."""
    d = world.to_dict()
    lines = [f"name = {toml_value(d['name'])}", f"description = {toml_value(d['description'])}",
             f"time_limit = {toml_value(d['time_limit'])}", ""]  # fmt: skip
    for table in ("field", "target", "start", "noise"):
        lines.append(f"[{table}]")
        lines += [f"{k} = {toml_value(v)}" for k, v in d[table].items()]
        lines.append("")
    for o in d["obstacles"]:
        lines.append("[[obstacles]]")
        lines += [f"{k} = {toml_value(v)}" for k, v in o.items()]
        lines.append("")
    return "\n".join(lines)
