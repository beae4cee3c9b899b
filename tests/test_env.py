"""The Gymnasium environment ``navlearn/Navigation-v0``."""

from __future__ import annotations

import math
import warnings
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces
from gymnasium.utils.env_checker import check_env

import navlearn
from navlearn.codes import Outcome
from navlearn.sim.env import NavigationEnv
from navlearn.sim.robot import ACTIONS, TREAD, WHEEL_SPEED
from navlearn.sim.sensors import SensorGeometry, camera, sonar
from navlearn.sim.world import OBJECT_RADIUS, ROBOT_RADIUS, load_world
from navlearn.state.quantizer import auto_spec

# SPEC 1: robot radius 0.2 m, tread 0.4 m, wheel speed 0.3 m/s, objects of radius 0.2 m,
# sensing every 0.2 s, time limit 60 s
SPEC_WHEEL_SPEED, SPEC_TREAD, SPEC_DT = 0.3, 0.4, 0.2
TOUCH = 0.2 + 0.2  # centre distance at which robot and object touch
STEP = SPEC_WHEEL_SPEED * SPEC_DT  # metres per step driving straight


def test_constants_are_spec_1() -> None:
    assert (WHEEL_SPEED, TREAD, ROBOT_RADIUS, OBJECT_RADIUS) == (0.3, 0.4, 0.2, 0.2)
    env = NavigationEnv()
    assert env.dt == SPEC_DT and env.world.time_limit == 60.0


def _make(**kwargs: Any) -> NavigationEnv:
    """The env as gym.make gives it; the exact-geometry tests ask for noise="off"."""
    env = gym.make(navlearn.ENV_ID, **kwargs)
    assert isinstance(env.unwrapped, NavigationEnv)
    return env.unwrapped


def test_make_after_import() -> None:
    env = gym.make("navlearn/Navigation-v0", world="E2")
    assert env.unwrapped.world.name == "E2"
    assert env.unwrapped.world.obstacles == load_world("E2").obstacles
    obs, info = env.reset(seed=1)
    assert env.observation_space.contains(obs)
    assert env.action_space == spaces.Discrete(9)
    obs, reward, terminated, truncated, info = env.step(0)
    assert env.observation_space.contains(obs)
    assert set(info) >= {"state", "outcome", "t", "reading"}
    assert info["t"] == pytest.approx(0.2)
    env.close()


def test_world_from_a_file(tmp_path: Path) -> None:
    text = (Path(navlearn.__file__).parent / "worlds" / "E3.toml").read_text()
    text = text.replace('name = "E3"', 'name = "mine"').replace(
        "time_limit = 60.0", "time_limit = 2.0"
    )
    path = tmp_path / "mine.toml"
    path.write_text(text)
    env = _make(world=str(path))
    assert env.world.name == "mine"
    assert env.world.source == str(path)
    assert len(env.world.obstacles) == len(load_world("E3").obstacles)
    assert env.max_steps == 10  # 2 s at 0.2 s a step
    assert NavigationEnv(world=path).world.name == "mine"


@pytest.mark.parametrize("observation", ["raw", "state"])
def test_check_env(observation: str) -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # any checker warning fails the test
        check_env(_make(world="E4", observation=observation))
        check_env(_make(world="E4", observation=observation, render_mode="rgb_array"))


def test_observation_spaces() -> None:
    env = _make(observation="state")
    assert env.observation_space == spaces.Discrete(3060)
    spec = auto_spec(["g_h", "d_mean", "theta_diff"], max_states=500)
    env2 = _make(observation="state", quantizer=spec)
    assert env2.observation_space == spaces.Discrete(spec.n_states)
    assert spec.n_states != 3060
    rng = np.random.default_rng(0)
    obs, _ = env2.reset(seed=0)
    for _ in range(50):
        assert isinstance(obs, int) and 0 <= obs < spec.n_states
        obs, _, term, trunc, info = env2.step(int(rng.integers(9)))
        assert obs == info["state"]
        if term or trunc:
            obs, _ = env2.reset()
    raw = _make(observation="raw")
    assert isinstance(raw.observation_space, spaces.Dict)
    assert raw.observation_space["sonar"].shape == (12,)
    assert raw.observation_space["camera"].shape == (4,)
    with pytest.raises(ValueError, match="observation"):
        NavigationEnv(observation="pixels")


def test_raw_observation_is_the_reading() -> None:
    env = _make(world="E1", noise="off")
    obs, info = env.reset(options={"pose": (2.5, 1.5, 1.2)})
    r = info["reading"]
    geom = SensorGeometry.of(env.world)
    np.testing.assert_array_equal(obs["sonar"], sonar(geom, 2.5, 1.5, 1.2).astype(np.float32))
    vis, g_x, g_h, side = camera(geom, 2.5, 1.5, 1.2)
    np.testing.assert_array_equal(obs["camera"], np.array([vis, g_x, g_h, side], np.float32))
    assert (r.visible, r.g_x, r.g_h, r.side) == (vis, g_x, g_h, side)
    assert r.state == env.quantizer.index(r.sonar, vis, g_x, g_h, side) == info["state"]


def _run(env: gym.Env, seed: int, actions: np.ndarray) -> tuple[list[Any], int]:
    """Observations of every step (resetting at episode ends) and the number of resets."""
    obs, _ = env.reset(seed=seed)
    trace, resets = [obs], 0
    for a in actions:
        obs, reward, term, trunc, info = env.step(int(a))
        trace.append((obs, reward, term, trunc, int(info["outcome"])))
        if term or trunc:
            obs, _ = env.reset()
            trace.append(obs)
            resets += 1
    return trace, resets


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)
    if isinstance(a, tuple):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b, strict=True))
    return a == b


@pytest.mark.parametrize("observation", ["raw", "state"])
def test_seeded_determinism(observation: str) -> None:
    # forward-heavy random actions end episodes quickly, so the trace spans several resets
    rng = np.random.default_rng(1234)
    actions = rng.choice(9, size=800, p=[0.5] + [0.5 / 8] * 8)
    runs = [
        _run(gym.make(navlearn.ENV_ID, world="E4", observation=observation), 99, actions)
        for _ in range(2)
    ]
    (a, resets_a), (b, resets_b) = runs
    assert resets_a == resets_b >= 3
    assert len(a) == len(b)
    for step, (x, y) in enumerate(zip(a, b, strict=True)):
        assert _same(x, y), f"observation {step} differs: {x} vs {y}"
    other, _ = _run(gym.make(navlearn.ENV_ID, world="E4", observation=observation), 100, actions)
    assert not all(_same(x, y) for x, y in zip(a, other, strict=False))


def test_reset_with_a_pose() -> None:
    env = _make(world="E1")
    pose = (2.25, 1.75, -2.5)
    _, info = env.reset(seed=3, options={"pose": pose})
    assert env.robot.pose == pose
    assert info["reading"].pose == pose
    assert info["t"] == 0.0 and info["outcome"] == Outcome.NONE
    # headings are normalised to (-pi, pi]
    env.reset(options={"pose": (2.25, 1.75, 1.0 + 4 * math.pi)})
    assert env.robot.pose[2] == pytest.approx(1.0, abs=1e-12)
    w = env.world  # target (3, 5.3), obstacle (3, 3)
    for bad in [(3.0, 3.1, 0.0), (3.0, 3.0 - TOUCH + 0.01, 0.0), (3.0, 5.0, 0.0), (-0.5, 1.0, 0.0)]:
        with pytest.raises(ValueError, match="start pose"):
            env.reset(options={"pose": bad})
    assert w.pose_is_free(3.0, 3.0 - TOUCH - 0.01)
    env.reset(options={"pose": (3.0, 3.0 - TOUCH - 0.01, 0.0)})


def test_random_starts_are_in_the_start_region() -> None:
    env = _make(world="E5")
    s = env.world.start
    for k in range(50):
        env.reset(seed=k)
        x, y, h = env.robot.pose
        assert s.x[0] <= x <= s.x[1] and s.y[0] <= y <= s.y[1]
        assert math.radians(s.heading[0]) - 1e-12 <= h <= math.radians(s.heading[1]) + 1e-12


Pose = tuple[float, float, float]


def _drive(
    env: NavigationEnv, pose: Pose, action: int, limit: int = 400
) -> list[tuple[Pose, tuple[Any, ...]]]:
    """Step ``action`` from ``pose`` until the episode ends; every step's (pose, result)."""
    env.reset(options={"pose": pose})
    steps = []
    for _ in range(limit):
        result = env.step(action)
        steps.append((env.robot.pose, result))
        if result[2] or result[3]:
            return steps
    raise AssertionError(f"no episode end within {limit} steps")


def test_reaching_the_target() -> None:
    env = _make(world="E1", noise="off")  # target (3, 5.3)
    start_y = 4.01
    steps = _drive(env, (3.0, start_y, math.pi / 2), action=0)
    expected = math.ceil((5.3 - TOUCH - start_y) / STEP)
    assert len(steps) == expected
    (x, y, _), (_, reward, terminated, truncated, info) = steps[-1]
    assert terminated and not truncated
    assert info["outcome"] == Outcome.REACHED and reward == 1.0
    assert math.hypot(x - 3.0, y - 5.3) < TOUCH  # touching on the last step...
    px, py, _ = steps[-2][0]
    assert math.hypot(px - 3.0, py - 5.3) > TOUCH  # ...and not one step before
    assert all(r[1] == 0.0 and r[4]["outcome"] == Outcome.NONE for _, r in steps[:-1])


def test_colliding_with_an_obstacle() -> None:
    env = _make(world="E1", noise="off")  # obstacle (3, 3)
    start_y = 1.53
    steps = _drive(env, (3.0, start_y, math.pi / 2), action=0)
    assert len(steps) == math.ceil((3.0 - TOUCH - start_y) / STEP)
    (x, y, _), (_, reward, terminated, truncated, info) = steps[-1]
    assert terminated and not truncated
    assert info["outcome"] == Outcome.COLLIDED and reward == 0.0
    assert math.hypot(x - 3.0, y - 3.0) < TOUCH


def test_backing_into_an_obstacle_collides_too() -> None:
    env = _make(world="E1", noise="off")
    steps = _drive(env, (3.0, 1.53, -math.pi / 2), action=8)  # both wheels backward
    assert steps[-1][1][4]["outcome"] == Outcome.COLLIDED


def test_leaving_the_field() -> None:
    env = _make(world="E1", noise="off")
    start_y = 1.03
    steps = _drive(env, (1.0, start_y, -math.pi / 2), action=0)
    assert len(steps) == math.ceil(start_y / STEP)
    (_, y, _), (_, reward, terminated, truncated, info) = steps[-1]
    assert terminated and not truncated
    assert info["outcome"] == Outcome.OUT_OF_FIELD and reward == 0.0
    assert y < 0.0 <= steps[-2][0][1]


def test_standing_still_times_out() -> None:
    env = _make(world="E2", noise="off")
    pose = (2.0, 1.0, 0.7)
    steps = _drive(env, pose, action=4)
    assert len(steps) == round(env.world.time_limit / env.dt) == env.max_steps == 300
    _, (_, reward, terminated, truncated, info) = steps[-1]
    assert truncated and not terminated
    assert info["outcome"] == Outcome.TIMEOUT and reward == 0.0
    assert info["t"] == pytest.approx(env.world.time_limit)
    assert all(p == pose for p, _ in steps)  # action 4 stops both wheels
    assert all(not (r[2] or r[3]) for _, r in steps[:-1])


def test_motion_follows_the_differential_drive_arc() -> None:
    env = _make(world="E1", noise="off")
    dt = env.dt
    for action, (lw, rw) in enumerate(ACTIONS):
        x, y, h = 2.0, 1.5, 0.4
        env.reset(options={"pose": (x, y, h)})
        v = SPEC_WHEEL_SPEED * (lw + rw) / 2
        w = SPEC_WHEEL_SPEED * (rw - lw) / SPEC_TREAD
        for _ in range(5):
            env.step(action)
            if w == 0:
                x, y = x + v * dt * math.cos(h), y + v * dt * math.sin(h)
            else:
                x += v / w * (math.sin(h + w * dt) - math.sin(h))
                y -= v / w * (math.cos(h + w * dt) - math.cos(h))
                h += w * dt
            got = env.robot.pose
            assert got == pytest.approx((x, y, h), abs=1e-9), (action, got, (x, y, h))
    # the action table is left x right over (forward, stop, backward)
    assert ACTIONS[0] == (1, 1) and ACTIONS[4] == (0, 0) and ACTIONS[8] == (-1, -1)
    assert ACTIONS[2] == (1, -1)  # left forward, right back: spin clockwise


def test_step_before_reset_is_refused() -> None:
    with pytest.raises(RuntimeError, match="reset"):
        NavigationEnv().step(0)


def test_rgb_array_render() -> None:
    env = gym.make(navlearn.ENV_ID, world="E4", render_mode="rgb_array")
    env.reset(seed=0)
    img = env.render()
    assert isinstance(img, np.ndarray)
    assert img.ndim == 3 and img.shape[2] == 3 and img.dtype == np.uint8
    w = env.unwrapped.world
    assert img.shape[0] == round(img.shape[1] * w.height / w.width)
    assert len(np.unique(img.reshape(-1, 3), axis=0)) >= 4  # background, target, obstacles, robot
    assert _make(world="E4").render() is None


@pytest.mark.parametrize("world", ["E1", "E2", "E5"])
def test_the_direct_chipmunk_path_equals_pymunks_public_api(world: str) -> None:
    """Robot.step and .pose call Chipmunk directly; with that path switched off (the
    public pymunk properties and Space.step) every pose, reading and outcome is the
    same, bit for bit, over random episodes with the default noise."""

    def run(fast: bool) -> list[tuple]:
        env = NavigationEnv(world, observation="state")
        if not fast:
            env.robot._cb = env.robot._cs = None
        rng = np.random.default_rng(7)
        out = []
        for ep in range(6):
            env.reset(seed=ep)
            for _ in range(400):  # past the time limit: every episode ends
                _, _, term, trunc, info = env.step(int(rng.integers(9)))
                r = info["reading"]
                out.append((r.pose, r.sonar, r.g_x, r.g_h, r.state, info["outcome"]))
                if term or trunc:
                    break
        return out

    fast, slow = run(True), run(False)
    assert NavigationEnv("E1").robot._cb is not None  # the direct path is the one in use
    assert fast == slow
    assert {o for *_, o in fast} - {Outcome.NONE}  # some episodes ended in an outcome
