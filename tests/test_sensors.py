"""The sonar ring against a brute-force fan of pymunk rays, and the camera's geometry."""

from __future__ import annotations

import math

import numpy as np
import pymunk
import pytest

from navlearn.sim.sensors import (
    CAMERA_HALF_FOV,
    N_SONAR,
    SONAR_ANGLES,
    SONAR_HALF_CONE,
    SONAR_MAX_RANGE,
    TARGET_HEIGHT,
    SensorGeometry,
    camera,
    sonar,
)
from navlearn.sim.world import BUILTIN_WORLDS, ROBOT_RADIUS, Circle, StartRegion, World, load_world

# The reference is built from SPEC 1, not from the module's constants: 12 sonars every
# 30 degrees counter-clockwise from the heading, each a 30-degree cone, range 0-3 m.
SPEC_AXES = [math.radians(30.0 * i) for i in range(12)]
SPEC_HALF_CONE = math.radians(15.0)
SPEC_MAX_RANGE = 3.0
N_RAYS = 601  # rays per 30-degree cone, both cone edges included
RAY_SPACING = 2.0 * SPEC_HALF_CONE / (N_RAYS - 1)  # radians between neighbouring rays
RAY_LENGTH = SPEC_MAX_RANGE + ROBOT_RADIUS  # metres from the robot centre
# The fan can only miss the nearest point by less than half a ray spacing of arc, at most
# RAY_LENGTH * RAY_SPACING / 2 (~1.4 mm); the full spacing leaves margin (~2.8 mm).
TOLERANCE = RAY_LENGTH * RAY_SPACING
# In fact the error is second order: the nearest point lies either at the object's bearing,
# where range is stationary in the ray angle, or on a cone edge, which the fan samples
# exactly. For a ray delta off the bearing the range grows by about
# d (d - r) delta^2 / (2 r) < 4 * 4 * (RAY_SPACING / 2)^2 / (2 * 0.1) ~ 16 micrometres for
# the smallest radius (0.1 m) and farthest centre (~4 m) tested.
SECOND_ORDER_TOLERANCE = 4.0 * 4.0 * (RAY_SPACING / 2) ** 2 / (2 * 0.1)
POSES_PER_WORLD = 40


def _space_of(world: World) -> pymunk.Space:
    space = pymunk.Space()
    for c in (world.target, *world.obstacles):
        space.add(pymunk.Circle(space.static_body, c.radius, (c.x, c.y)))
    return space


def reference_sonar(
    space: pymunk.Space, x: float, y: float, heading: float
) -> tuple[np.ndarray, np.ndarray]:
    """Brute force: per sensor, the nearest hit over a fan of pymunk segment queries.

    Returns the 12 readings (metres, clipped like the real sonar) and, per sensor, whether
    the nearest hit came from one of the two cone-edge rays.
    """
    everything = pymunk.ShapeFilter()
    offsets = np.linspace(-SPEC_HALF_CONE, SPEC_HALF_CONE, N_RAYS)
    readings = np.empty(len(SPEC_AXES))
    at_edge = np.zeros(len(SPEC_AXES), dtype=bool)
    for i, axis in enumerate(SPEC_AXES):
        best, best_k = math.inf, -1
        for k, phi in enumerate((heading + axis + offsets).tolist()):
            end = (x + RAY_LENGTH * math.cos(phi), y + RAY_LENGTH * math.sin(phi))
            hit = space.segment_query_first((x, y), end, 0.0, everything)
            if hit is not None and hit.alpha * RAY_LENGTH < best:
                best, best_k = hit.alpha * RAY_LENGTH, k
        readings[i] = min(max(best - ROBOT_RADIUS, 0.0), SPEC_MAX_RANGE)
        at_edge[i] = best_k in (0, N_RAYS - 1)
    return readings, at_edge


def _random_poses(
    world: World, rng: np.random.Generator, n: int
) -> list[tuple[float, float, float]]:
    """Free poses: half anywhere on the field, half just clear of a random object."""
    circles = (world.target, *world.obstacles)
    poses: list[tuple[float, float, float]] = []
    while len(poses) < n:
        if len(poses) % 2 == 0:
            x, y = (float(v) for v in rng.uniform((0.0, 0.0), (world.width, world.height)))
        else:
            c = circles[int(rng.integers(len(circles)))]
            gap = float(rng.uniform(0.001, 0.5))
            a = float(rng.uniform(-math.pi, math.pi))
            x = c.x + (c.radius + ROBOT_RADIUS + gap) * math.cos(a)
            y = c.y + (c.radius + ROBOT_RADIUS + gap) * math.sin(a)
        if world.pose_is_free(x, y):
            poses.append((x, y, float(rng.uniform(-math.pi, math.pi))))
    return poses


@pytest.mark.parametrize("world_name", [*BUILTIN_WORLDS, "crowded"])
def test_geometry_arrays_are_the_worlds_circles(world_name: str, crowded_world: World) -> None:
    """The arrays the batched sensors read: target first, then the obstacles in order."""
    world = crowded_world if world_name == "crowded" else load_world(world_name)
    geom = SensorGeometry.of(world)
    circles = [world.target, *world.obstacles]
    assert geom.circles == tuple((c.x, c.y, c.radius) for c in circles)
    assert geom.centres.shape == (2, 1, len(circles))
    assert geom.centres[0, 0].tolist() == [c.x for c in circles]
    assert geom.centres[1, 0].tolist() == [c.y for c in circles]
    assert geom.radii.tolist() == [c.radius for c in circles]


def test_sonar_constants_are_spec_1() -> None:
    assert N_SONAR == 12
    assert SONAR_HALF_CONE == pytest.approx(SPEC_HALF_CONE)
    assert SONAR_MAX_RANGE == SPEC_MAX_RANGE
    np.testing.assert_allclose(SONAR_ANGLES, SPEC_AXES)


def test_sonar_directions_and_clipping() -> None:
    """Sensor i looks 30*i degrees counter-clockwise from the heading; empty cones read 3 m."""
    world = World(
        "one",
        20.0,
        20.0,
        Circle(10.0, 12.0, 0.2),  # 2 m north of the robot
        (),
        StartRegion((0.0, 20.0), (0.0, 20.0), (0.0, 360.0)),
    )
    geom = SensorGeometry.of(world)
    for k in range(N_SONAR):
        # face so that the target, due north, lies on the axis of sensor k
        heading = math.pi / 2 - k * math.radians(30.0)
        r = sonar(geom, 10.0, 10.0, heading)
        assert r[k] == pytest.approx(2.0 - 0.2 - ROBOT_RADIUS, abs=1e-12)
        others = np.delete(r, k)
        assert np.all(others == SONAR_MAX_RANGE), f"sensor {k}: {r}"
    far = World("far", 20.0, 20.0, Circle(10.0, 15.0, 0.2), (), world.start)
    assert np.all(sonar(SensorGeometry.of(far), 10.0, 10.0, 0.0) == SONAR_MAX_RANGE)


# --- camera -------------------------------------------------------------------------


def _camera_world(
    target: tuple[float, float], obstacles: tuple[tuple[float, float], ...] = ()
) -> SensorGeometry:
    return SensorGeometry.of(
        World(
            "cam",
            20.0,
            20.0,
            Circle(*target, 0.2),
            tuple(Circle(ox, oy, 0.2) for ox, oy in obstacles),
            StartRegion((0.0, 20.0), (0.0, 20.0), (0.0, 360.0)),
        )
    )


def _target_at(
    bearing_deg: float, dist: float, x: float = 10.0, y: float = 10.0, h: float = 0.3
) -> tuple[tuple[float, float], tuple[float, float, float]]:
    """A target ``dist`` m from (x, y) at ``bearing_deg`` counter-clockwise of heading h."""
    a = h + math.radians(bearing_deg)
    return (x + dist * math.cos(a), y + dist * math.sin(a)), (x, y, h)


def _pinhole_g_h(dist: float, bearing_deg: float) -> float:
    """Image height fraction of a TARGET_HEIGHT object: at unit focal distance the image
    spans tan(30 deg) either side horizontally and 0.75 of that vertically (4:3)."""
    depth = dist * math.cos(math.radians(bearing_deg))
    image_height = 2.0 * 0.75 * math.tan(math.radians(30.0))
    return min(1.0, (TARGET_HEIGHT / depth) / image_height)


def test_camera_dead_ahead() -> None:
    geom = _camera_world((10.0, 13.0))
    visible, g_x, g_h, _ = camera(geom, 10.0, 10.0, math.pi / 2)
    assert visible
    assert abs(g_x) < 1e-12
    assert g_h == pytest.approx(_pinhole_g_h(3.0, 0.0), rel=1e-12)


def test_camera_image_x_grows_to_the_right() -> None:
    assert CAMERA_HALF_FOV == pytest.approx(math.radians(30.0))
    for bearing, sign, side in ((29.0, -1.0, 1), (-29.0, 1.0, -1), (10.0, -1.0, 1)):
        target, pose = _target_at(bearing, 2.0)
        visible, g_x, g_h, s = camera(_camera_world(target), *pose)
        assert visible, bearing
        assert s == side
        assert math.copysign(1.0, g_x) == sign, f"bearing {bearing}: g_x {g_x}"
        tan_ratio = math.tan(math.radians(abs(bearing))) / math.tan(math.radians(30.0))
        assert abs(g_x) == pytest.approx(tan_ratio, rel=1e-9)
        assert g_h == pytest.approx(_pinhole_g_h(2.0, bearing), rel=1e-9)
    # image positions are ordered: further right in the world, further right in the image
    xs = [
        camera(_camera_world(t), *p)[1] for t, p in (_target_at(b, 2.0) for b in (20, 5, -5, -20))
    ]
    assert xs == sorted(xs)


@pytest.mark.parametrize(
    ("bearing", "side"), [(31.0, 1), (-31.0, -1), (90.0, 1), (-150.0, -1), (179.0, 1)]
)
def test_camera_hidden_outside_view_reports_side(bearing: float, side: int) -> None:
    target, pose = _target_at(bearing, 2.0)
    assert camera(_camera_world(target), *pose) == (False, 0.0, 0.0, side)


def test_camera_occlusion_by_obstacle() -> None:
    pose = (10.0, 10.0, math.pi / 2)
    # an obstacle straddling the line of sight hides the target, even off-centre
    for ox in (10.0, 10.15, 9.85):
        visible, g_x, g_h, _ = camera(_camera_world((10.0, 14.0), ((ox, 12.0),)), *pose)
        assert (visible, g_x, g_h) == (False, 0.0, 0.0), ox
    # hidden but in view and to the left: side still tells where it is
    target, pose2 = _target_at(20.0, 4.0)
    mid = ((pose2[0] + target[0]) / 2, (pose2[1] + target[1]) / 2)
    assert camera(_camera_world(target, (mid,)), *pose2) == (False, 0.0, 0.0, 1)
    # an obstacle clear of the line of sight, or behind the target, does not
    clear = camera(_camera_world((10.0, 14.0), ((10.25, 12.0), (10.0, 14.5))), *pose)
    assert clear[0] and abs(clear[1]) < 1e-12


def test_camera_g_h_grows_as_target_nears() -> None:
    dists = [4.0, 3.0, 2.0, 1.5, 1.0, 0.8]
    heights = []
    for d in dists:
        visible, _, g_h, _ = camera(_camera_world((10.0, 10.0 + d)), 10.0, 10.0, math.pi / 2)
        assert visible
        assert g_h == pytest.approx(_pinhole_g_h(d, 0.0), rel=1e-12)
        heights.append(g_h)
    assert all(a < b for a, b in zip(heights, heights[1:], strict=False))
    # the target's depth, not its distance, sets the image height (pinhole)
    target, pose = _target_at(25.0, 2.0)
    assert camera(_camera_world(target), *pose)[2] == pytest.approx(_pinhole_g_h(2.0, 25.0))
    # very close, the target fills the image height
    _, _, g_h, _ = camera(_camera_world((10.0, 10.45)), 10.0, 10.0, math.pi / 2)
    assert g_h == 1.0
