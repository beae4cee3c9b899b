"""The robot: Power Wheeled Steering on a pymunk body, and the outcomes of a trial.

Nine actions, each wheel forward, stop or backward (paper 3.1). Motion over one sensing
period follows the exact differential-drive arc: pymunk moves the body along the arc's
chord at the arc's angular rate, so the pose at the end of every period is exact.
Contacts with the target or an obstacle come from pymunk's collision callbacks (the
robot's shape is a sensor shape: contact is reported, never resolved).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import pymunk

from navlearn.codes import N_ACTIONS, Outcome
from navlearn.sim.world import ROBOT_RADIUS, World

try:  # the hot path calls Chipmunk directly: pymunk's properties cost ~10 % of a step
    from pymunk._chipmunk import lib as _cp  # pymunk 7's cffi binding (private)
except ImportError:  # another pymunk: the public properties, the same numbers
    _cp = None

TREAD = 0.4  # metres between the wheels (docs/design.md)
WHEEL_SPEED = 0.3  # metres per second at "forward" (docs/design.md)
LEVELS = (1, 0, -1)  # forward, stop, backward
# action index = 3 * left + right, over LEVELS: 0 = both forward, 4 = stop, 8 = both back
ACTIONS: tuple[tuple[int, int], ...] = tuple((lw, rw) for lw in LEVELS for rw in LEVELS)
ACTION_NAMES = tuple(f"L{'+0-'[LEVELS.index(lw)]}R{'+0-'[LEVELS.index(rw)]}" for lw, rw in ACTIONS)

if len(ACTIONS) != N_ACTIONS:  # navlearn.codes' count is the one the rest of navlearn reads
    raise ImportError(f"{len(ACTIONS)} actions, but navlearn.codes.N_ACTIONS is {N_ACTIONS}")

_ROBOT, _TARGET, _OBSTACLE = 1, 2, 3  # pymunk collision types


class Robot:
    """A PWS robot in one world, moved by pymunk."""

    def __init__(self, world: World) -> None:
        self.world = world
        self.space = pymunk.Space()
        self.body = pymunk.Body(1.0, float("inf"))  # kinematic in effect: velocity is set
        self.shape = shape = pymunk.Circle(self.body, ROBOT_RADIUS)
        shape.sensor = True
        shape.collision_type = _ROBOT
        self.space.add(self.body, shape)
        for c, kind in [(world.target, _TARGET)] + [(o, _OBSTACLE) for o in world.obstacles]:
            s = pymunk.Circle(self.space.static_body, c.radius, (c.x, c.y))
            s.collision_type = kind
            self.space.add(s)
        self._touched_target = False
        self._touched_obstacle = False
        self.space.on_collision(_ROBOT, _TARGET, begin=self._on_target)
        self.space.on_collision(_ROBOT, _OBSTACLE, begin=self._on_obstacle)
        # what Body.position / .angle / .velocity and Space.step call, without their
        # Python layers (Vec2d objects, setattr hooks, step's add/remove bookkeeping,
        # which our callbacks never need); tests/test_env.py holds both paths equal
        fast = _cp is not None and hasattr(self.body, "_body") and hasattr(self.space, "_space")
        self._cb = self.body._body if fast else None
        self._cs = self.space._space if fast else None

    def _on_target(self, arbiter: pymunk.Arbiter, space: pymunk.Space, data: Any) -> None:
        self._touched_target = True

    def _on_obstacle(self, arbiter: pymunk.Arbiter, space: pymunk.Space, data: Any) -> None:
        self._touched_obstacle = True

    def place(self, x: float, y: float, heading: float) -> None:
        """Put the robot at (x m, y m) facing ``heading`` (rad), at rest."""
        self.body.position = (x, y)
        self.body.angle = heading
        self.body.velocity = (0.0, 0.0)
        self.body.angular_velocity = 0.0
        # forget the last episode's contacts: pymunk calls ``begin`` only for a contact
        # that is new, so a start whose first step touches what the last episode ended
        # touching went unreported (a curriculum start near the target after a REACHED);
        # removing the shape drops its cached arbiters, and an episode depends on nothing
        # before its reset
        self.space.remove(self.shape)
        self.space.add(self.shape)
        self.space.reindex_shapes_for_body(self.body)
        self._touched_target = self._touched_obstacle = False

    @property
    def pose(self) -> tuple[float, float, float]:
        """(x m, y m, heading rad)."""
        cb = self._cb
        if cb is not None:
            p = _cp.cpBodyGetPosition(cb)
            return p.x, p.y, _cp.cpBodyGetAngle(cb)
        p = self.body.position
        return p.x, p.y, self.body.angle

    def step(self, action: int, dt: float, slip: Sequence[float] | None = None) -> Outcome:
        """Drive with ``action`` for ``dt`` seconds; the contact outcome (NONE if none).

        ``slip``: the (left, right) factors the wheels' speeds are multiplied by over this
        period (wheel noise, :mod:`navlearn.sim.noise`); None drives them exactly.
        """
        lw, rw = ACTIONS[action]
        v_l, v_r = lw * WHEEL_SPEED, rw * WHEEL_SPEED
        if slip is not None:
            v_l *= slip[0]
            v_r *= slip[1]
        v = 0.5 * (v_l + v_r)  # m/s forward
        w = (v_r - v_l) / TREAD  # rad/s counter-clockwise
        cb = self._cb
        heading = self.body.angle if cb is None else _cp.cpBodyGetAngle(cb)
        if abs(w) > 1e-12:
            # chord of the arc, in the robot frame, divided by dt
            fx = v / w * math.sin(w * dt) / dt
            fy = v / w * (1.0 - math.cos(w * dt)) / dt
        else:
            fx, fy = v, 0.0
        c, s = math.cos(heading), math.sin(heading)
        if cb is None:
            self.body.velocity = (c * fx - s * fy, s * fx + c * fy)
            self.body.angular_velocity = w
            self.space.step(dt)
            x, y = self.body.position
        else:
            _cp.cpBodySetVelocity(cb, (c * fx - s * fy, s * fx + c * fy))
            _cp.cpBodySetAngularVelocity(cb, w)
            space = self.space
            space._locked = True  # as Space.step: a callback may not add or remove
            try:
                _cp.cpSpaceStep(self._cs, dt)
            finally:
                space._locked = False
            p = _cp.cpBodyGetPosition(cb)
            x, y = p.x, p.y
        if self._touched_target:  # touching the target is success, even grazing an obstacle
            return Outcome.REACHED
        if self._touched_obstacle:
            return Outcome.COLLIDED
        if not (0.0 <= x <= self.world.width and 0.0 <= y <= self.world.height):
            return Outcome.OUT_OF_FIELD
        return Outcome.NONE
