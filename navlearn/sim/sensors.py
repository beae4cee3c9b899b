"""The robot's senses: a ring of 12 sonars and a forward camera (docs/design.md, paper 3.1).

Both are pure functions of the robot pose and the world's circles, solved exactly rather
than sampled: a test holds the sonar against a brute-force fan of pymunk segment queries.

Geometry (ours): every sensor sits at the robot centre; a sonar reading is the distance
from the robot's surface (centre distance minus the robot radius) to the nearest object
surface inside the sensor's cone, clipped to [0, 3] m. The field has no walls, so an
empty cone reads the maximum range. The sonar sees every object, target included; the
camera sees only the target (it "cannot detect obstacles", paper 3.1), but obstacles
occlude it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from navlearn.sim.world import ROBOT_RADIUS, World

N_SONAR = 12
SONAR_SPACING = 2.0 * math.pi / N_SONAR  # radians between neighbouring sensors
SONAR_HALF_CONE = math.radians(15.0)  # radians, half of the ~30 degree cone
SONAR_MAX_RANGE = 3.0  # metres (300 cm)
SONAR_ANGLES = np.arange(N_SONAR) * SONAR_SPACING  # radians, counter-clockwise from the heading

CAMERA_HALF_FOV = math.radians(30.0)  # radians, half of the 60 degree horizontal view
CAMERA_FOCAL = 1.0 / math.tan(CAMERA_HALF_FOV)  # normalised: the image spans g_x in [-1, 1]
CAMERA_HALF_HEIGHT = 0.75  # normalised image half-height (4:3 image)
TARGET_HEIGHT = 0.6  # metres, the target's physical height


@dataclass(frozen=True)
class SensorGeometry:
    """The world's circles, prepared once per world for fast sensing."""

    target: tuple[float, float, float]  # x, y, radius, metres
    obstacles: tuple[tuple[float, float, float], ...]
    circles: tuple[tuple[float, float, float], ...] = field(init=False, repr=False)
    """Target then obstacles, as (x, y, radius): made once, read at every sensing"""
    centres: np.ndarray = field(init=False, repr=False)
    """The centres as a (2, 1, n) array, x then y, metres: the batched sensors broadcast
    it over robots (:mod:`navlearn.sim.batch_sensors`)"""
    radii: np.ndarray = field(init=False, repr=False)
    """The radii as an (n,) array, metres, in the order of ``circles``"""

    def __post_init__(self) -> None:
        circles = (self.target, *self.obstacles)
        object.__setattr__(self, "circles", circles)
        xyr = np.array(circles, dtype=np.float64).reshape(-1, 3)
        object.__setattr__(self, "centres", np.ascontiguousarray(xyr[:, :2].T)[:, None, :])
        object.__setattr__(self, "radii", xyr[:, 2].copy())

    @classmethod
    def of(cls, world: World) -> SensorGeometry:
        """The geometry of ``world``'s target and obstacles."""
        return cls(
            (world.target.x, world.target.y, world.target.radius),
            tuple((o.x, o.y, o.radius) for o in world.obstacles),
        )


def sonar_ranges(
    geom: SensorGeometry,
    x: float,
    y: float,
    heading: float,
    noise: list[float] | None = None,
) -> list[float]:
    """The 12 sonar ranges (metres) of a robot at (x, y) facing ``heading`` (rad).

    ``noise`` (12 offsets, metres; ``inf`` for a missed echo, :mod:`navlearn.sim.noise`) is
    added to every reading that has an echo before the clip to 0..3 m; a reading without
    an echo stays at the maximum range, and a robot inside an object reads 0 everywhere.

    Exact: the nearest point of a disc inside a cone is the disc's nearest point when its
    bearing lies inside the cone, and otherwise lies on the cone edge nearest that bearing.
    Only the sensors whose cone can reach a disc are visited; plain ``math`` on a few
    circles is about 5x faster here than NumPy on (12, n) arrays.
    """
    reach_max = SONAR_MAX_RANGE + ROBOT_RADIUS  # centre distance of a maximum reading
    near = [reach_max] * N_SONAR  # nearest surface per sensor, from the robot centre
    sp = SONAR_SPACING
    for cx, cy, r in geom.circles:
        dx, dy = cx - x, cy - y
        d = math.hypot(dx, dy)
        if d - r >= reach_max:
            continue
        if d <= r:  # the robot's centre inside an object: every cone touches it
            return [0.0] * N_SONAR
        bearing = math.atan2(dy, dx) - heading
        reach = math.asin(r / d) + SONAR_HALF_CONE
        for j in range(math.ceil((bearing - reach) / sp), math.floor((bearing + reach) / sp) + 1):
            edge = abs(bearing - j * sp) - SONAR_HALF_CONE  # nearer cone edge to the bearing
            if edge <= 0.0:
                dist = d - r
            else:
                s = d * math.sin(edge)
                disc = r * r - s * s
                if disc < 0.0:
                    continue
                dist = d * math.cos(edge) - math.sqrt(disc)
            i = j % N_SONAR
            if dist < near[i]:
                near[i] = dist
    # a sensor no disc reached reads the maximum: reach_max - ROBOT_RADIUS is not below
    # it, so it takes no noise, and the clip gives SONAR_MAX_RANGE
    top, rr = SONAR_MAX_RANGE, ROBOT_RADIUS
    out = [top] * N_SONAR
    for i, v in enumerate(near):
        if v < reach_max:
            v -= rr
            if noise is not None and v < top:  # an echo: the noise applies
                v += noise[i]
            out[i] = 0.0 if v < 0.0 else (top if v > top else v)
    return out


def sonar(geom: SensorGeometry, x: float, y: float, heading: float) -> np.ndarray:
    """:func:`sonar_ranges` as a float64 array."""
    return np.array(sonar_ranges(geom, x, y, heading))


def camera(
    geom: SensorGeometry, x: float, y: float, heading: float
) -> tuple[bool, float, float, int]:
    """The target as the camera sees it: (visible, g_x, g_h, side).

    g_x is the target centre's horizontal image position, -1 (left edge) .. 1 (right edge);
    g_h its image height as a fraction of the image height (pinhole model, clipped to 1).
    ``side`` is the side the target lies on, +1 left, -1 right (0 dead ahead): when the
    target is hidden, the side it was lost to. g_x and g_h are 0 when hidden.
    """
    tx, ty, _ = geom.target
    dx, dy = tx - x, ty - y
    rel = math.atan2(dy, dx) - heading
    rel = (rel + math.pi) % (2 * math.pi) - math.pi  # radians, + is to the left
    side = 1 if rel > 0 else (-1 if rel < 0 else 0)
    if abs(rel) > CAMERA_HALF_FOV:
        return False, 0.0, 0.0, side
    for ox, oy, orad in geom.obstacles:
        if _segment_hits_circle(x, y, tx, ty, ox, oy, orad):
            return False, 0.0, 0.0, side
    depth = math.hypot(dx, dy) * math.cos(rel)
    g_x = -math.tan(rel) / math.tan(CAMERA_HALF_FOV)  # image x grows to the right
    g_h = min(1.0, CAMERA_FOCAL * TARGET_HEIGHT / (2.0 * CAMERA_HALF_HEIGHT * depth))
    return True, g_x, g_h, side


def sense(
    geom: SensorGeometry,
    x: float,
    y: float,
    heading: float,
    sonar_noise: list[float] | None = None,
    camera_noise: list[float] | None = None,
) -> tuple[tuple[float, ...], bool, float, float, int]:
    """What the robot senses at a pose: (12 ranges, visible, g_x, g_h, side).

    ``sonar_noise`` and ``camera_noise`` are a period's rows of a
    :class:`navlearn.sim.noise.NoiseBlock` (None: exact). A camera that misses the target
    reports it hidden, on the side it lies; a seen target's g_x and g_h get the offsets,
    clipped to their ranges.
    """
    ranges = tuple(sonar_ranges(geom, x, y, heading, sonar_noise))
    vis, g_x, g_h, side = camera(geom, x, y, heading)
    if vis and camera_noise is not None:
        dx, dh, missed = camera_noise
        if missed:
            return ranges, False, 0.0, 0.0, side
        g_x = min(1.0, max(-1.0, g_x + dx))
        g_h = min(1.0, max(0.0, g_h + dh))
    return ranges, vis, g_x, g_h, side


def _segment_hits_circle(
    x0: float, y0: float, x1: float, y1: float, cx: float, cy: float, r: float
) -> bool:
    """Whether the segment (x0, y0)-(x1, y1) passes within ``r`` of (cx, cy)."""
    vx, vy = x1 - x0, y1 - y0
    length2 = vx * vx + vy * vy
    t = 0.0 if length2 == 0.0 else max(0.0, min(1.0, ((cx - x0) * vx + (cy - y0) * vy) / length2))
    px, py = x0 + t * vx - cx, y0 + t * vy - cy
    return px * px + py * py < r * r
