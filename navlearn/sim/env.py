"""The navigation task as a Gymnasium environment: ``navlearn/Navigation-v0``.

## Description
A two-wheeled robot with a ring of 12 sonars and a forward camera must touch the target
without touching an obstacle or leaving the field (Minato & Asada, section 3).

## Action space
``Discrete(9)``: index ``3 * left + right`` over the wheel levels (forward, stop,
backward). 0 drives straight ahead, 4 stops, 8 backs up; see ``navlearn.sim.robot.ACTIONS``.

## Observation space
``observation="raw"`` (default), a ``Dict``:

| key | shape | content | unit |
|---|---|---|---|
| ``sonar`` | (12,) | range of sonar i, at 30 i degrees counter-clockwise from the heading | m, 0..3 |
| ``camera`` | (4,) | visible (0/1), g_x (-1 left .. 1 right), g_h (image height fraction), side (+1 left, -1 right) | - |

``observation="state"``: the discrete state, ``Discrete(n)``, of the quantiser spec
(``quantizer=``; the paper's 3060 states by default).

Both are what the robot *senses*: with noise (``noise=``, below) the sonar ranges and the
camera features carry it, and the state is quantised from them. ``info["reading"].pose``
is the true pose.

## Noise
``noise=`` takes ``"off"``, ``"default"``, a noise file, a dict or a
:class:`navlearn.sim.noise.NoiseSpec`; None (the default) keeps the world's own (a world file's
``[noise]`` table, else ``navlearn.sim.noise.DEFAULT``). Every draw comes from
``self.np_random``: its first draw after ``reset`` seeds the episode's noise generator,
which draws the noise in blocks of sensing periods (:func:`navlearn.sim.noise.draw_block`),
so ``reset(seed=s)`` and the same actions give the same readings, and
:func:`navlearn.sim.noise.episode_noise` gives any period's noise from the seed alone.

## Rewards
1 on touching the target, else 0.

## Episode end
Terminated on touching the target (REACHED), an obstacle (COLLIDED) or leaving the field
(OUT_OF_FIELD); truncated at the world's time limit (TIMEOUT, 60 s by default). One step
is one sensing period (``dt``, 0.2 s by default).

## Info
``state`` (discrete state), ``outcome`` (a ``navlearn.codes.Outcome``), ``t`` (seconds
since reset) and ``reading`` (the full :class:`Reading` of the step).

## Reset options
``{"pose": (x, y, heading)}`` (metres, radians) places the start; otherwise it is drawn
from the world's start region with ``self.np_random``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from navlearn.codes import N_ACTIONS, Outcome
from navlearn.sim.noise import BLOCK, NoiseBlock, NoiseSpec, draw_block, resolve_noise
from navlearn.sim.robot import Robot
from navlearn.sim.sensors import N_SONAR, SONAR_MAX_RANGE, SensorGeometry, sense
from navlearn.sim.world import World, load_world
from navlearn.state.quantizer import Quantizer, QuantizerSpec, default_spec

DEFAULT_DT = 0.2  # seconds per sensing period (docs/design.md)


@dataclass(frozen=True, slots=True)
class Reading:
    """Everything sensed at one instant."""

    t: float  # seconds since reset
    pose: tuple[float, float, float]  # x m, y m, heading rad
    sonar: tuple[float, ...]  # 12 ranges, metres
    visible: bool
    g_x: float
    g_h: float
    side: int  # +1 target to the left, -1 to the right
    state: int  # discrete state under the env's quantiser


class NavigationEnv(gym.Env):
    """Minato & Asada's navigation task; see the module docstring for the manual."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 5}

    def __init__(
        self,
        world: str | Path | World = "E1",
        observation: str = "raw",
        quantizer: QuantizerSpec | None = None,
        dt: float = DEFAULT_DT,
        render_mode: str | None = None,
        noise: str | Path | NoiseSpec | dict[str, Any] | None = None,
    ) -> None:
        if observation not in ("raw", "state"):
            raise ValueError(f"observation must be 'raw' or 'state', got {observation!r}")
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        w = world if isinstance(world, World) else load_world(world)
        self.world = w.with_noise(resolve_noise(noise))
        self.noise: NoiseSpec = self.world.noise
        self._noisy = self.noise.enabled
        self._block: NoiseBlock | None = None  # the noise of the current block of periods
        self._block_start = 0  # the sensing period of the block's first row
        self._noise_rng: np.random.Generator | None = None  # the episode's noise generator
        self.observation_mode = observation
        self.spec_q = quantizer or default_spec()
        self.quantizer = Quantizer(self.spec_q)
        self.dt = dt  # seconds between sensing
        self.render_mode = render_mode
        self.max_steps = int(round(self.world.time_limit / dt))
        self.robot = Robot(self.world)
        self._geom = SensorGeometry.of(self.world)
        self.action_space = spaces.Discrete(N_ACTIONS)
        if observation == "state":
            self.observation_space = spaces.Discrete(self.quantizer.n_states)
        else:
            self.observation_space = spaces.Dict(
                {
                    "sonar": spaces.Box(0.0, SONAR_MAX_RANGE, (N_SONAR,), np.float32),
                    "camera": spaces.Box(
                        np.array([0, -1, 0, -1], np.float32),
                        np.array([1, 1, 1, 1], np.float32),
                        dtype=np.float32,
                    ),
                }
            )
        self._steps = 0
        self.reading: Reading | None = None

    def _noise_row(self, k: int) -> tuple[NoiseBlock, int]:
        """The current block of noise and the row of sensing period ``k`` in it, drawing
        the next block when ``k`` is past this one."""
        block, rng = self._block, self._noise_rng
        if block is None or rng is None:  # reset draws the episode's first block
            raise RuntimeError("call reset() before sense() or step()")
        row = k - self._block_start
        if row >= BLOCK:
            self._block = block = draw_block(self.noise, rng)
            self._block_start = k
            row = 0
        return block, row

    def sense(self) -> Reading:
        """Read the sonar ring and the camera at the robot's current pose (as sensed)."""
        x, y, h = self.robot.pose
        if self._noisy:
            block, row = self._noise_row(self._steps)
            reading = sense(self._geom, x, y, h, block.sonar[row], block.camera[row])
        else:
            reading = sense(self._geom, x, y, h)
        ranges, vis, g_x, g_h, side = reading
        state = self.quantizer.index(ranges, vis, g_x, g_h, side)
        return Reading(self._steps * self.dt, (x, y, h), ranges, vis, g_x, g_h, side, state)

    def _observe(self, r: Reading) -> Any:
        if self.observation_mode == "state":
            return r.state
        return {
            "sonar": np.asarray(r.sonar, dtype=np.float32),
            "camera": np.array([float(r.visible), r.g_x, r.g_h, float(r.side)], np.float32),
        }

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        super().reset(seed=seed)
        # the episode's noise comes from a generator of its own, seeded by the first draw
        # after the reset, so that it does not depend on how the start pose was drawn
        noise_seed = int(self.np_random.integers(2**63)) if self._noisy else 0
        pose = (options or {}).get("pose")
        if pose is None:
            pose = self._draw_start()
        x, y, h = (float(v) for v in pose)
        if not self.world.pose_is_free(x, y):
            raise ValueError(f"start pose ({x:.3f}, {y:.3f}) touches an object or leaves the field")
        self.robot.place(x, y, math.remainder(h, 2 * math.pi))
        self._steps = 0
        if self._noisy:  # the episode's noise (navlearn.sim.noise.episode_noise draws the same)
            self._noise_rng = np.random.default_rng(noise_seed)
            self._block = draw_block(self.noise, self._noise_rng)
            self._block_start = 0
        self.reading = r = self.sense()
        return self._observe(r), {"state": r.state, "outcome": Outcome.NONE, "t": 0.0, "reading": r}

    def _draw_start(self) -> tuple[float, float, float]:
        """A start pose from the world's start region, drawn again while it touches an
        object, 1000 draws at most (reset refuses the last if it still does)."""
        pose = self.world.sample_start(self.np_random)
        for _ in range(999):
            if self.world.pose_is_free(pose[0], pose[1]):
                break
            pose = self.world.sample_start(self.np_random)
        return pose

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict[str, Any]]:
        if self.reading is None:
            raise RuntimeError("call reset() before step()")
        if self._noisy:
            block, row = self._noise_row(self._steps)
            outcome = self.robot.step(int(action), self.dt, block.wheel[row])
        else:
            outcome = self.robot.step(int(action), self.dt)
        self._steps += 1
        self.reading = r = self.sense()
        terminated = outcome != Outcome.NONE
        truncated = not terminated and self._steps >= self.max_steps
        if truncated:
            outcome = Outcome.TIMEOUT
        reward = 1.0 if outcome == Outcome.REACHED else 0.0
        info = {"state": r.state, "outcome": outcome, "t": r.t, "reading": r}
        return self._observe(r), reward, terminated, truncated, info

    def render(self) -> np.ndarray | None:
        if self.render_mode != "rgb_array":
            return None
        return top_view(self.world, self.robot.pose)


def top_view(world: World, pose: tuple[float, float, float], px: int = 240) -> np.ndarray:
    """A top-view RGB picture of the world with the robot (y up), ``px`` pixels wide."""
    scale = px / world.width
    h_px = int(round(world.height * scale))
    img = np.full((h_px, px, 3), 245, np.uint8)
    yy, xx = np.mgrid[0:h_px, 0:px]
    wx = (xx + 0.5) / scale
    wy = (h_px - yy - 0.5) / scale

    def disc(cx: float, cy: float, r: float, color: tuple[int, int, int]) -> None:
        img[(wx - cx) ** 2 + (wy - cy) ** 2 <= r * r] = color

    for o in world.obstacles:
        disc(o.x, o.y, o.radius, (120, 120, 120))
    disc(world.target.x, world.target.y, world.target.radius, (20, 20, 20))
    x, y, h = pose
    disc(x, y, 0.2, (40, 110, 220))
    disc(x + 0.14 * math.cos(h), y + 0.14 * math.sin(h), 0.05, (250, 250, 250))
    return img
