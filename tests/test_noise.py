"""Noise as data (SPEC 1b, issue 7): the spec, where it is given, and that it is exact.

The reference for "exact" is the env itself: an episode's recorded seed, start pose and
actions, replayed through a fresh env, give its recorded readings bit for bit.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from navlearn.cli.app import main
from navlearn.learn.learner import LearnConfig, evaluate, evaluation_seeds, make_env
from navlearn.learn.runs import record_application, record_training
from navlearn.replay.reader import open_recording
from navlearn.sim.env import NavigationEnv
from navlearn.sim.noise import (
    BLOCK,
    DEFAULT,
    OFF,
    NoiseError,
    NoiseSpec,
    draw_block,
    episode_noise,
    load_noise,
    resolve_noise,
)
from navlearn.sim.sensors import SensorGeometry, sense
from navlearn.sim.world import WorldError, load_world, world_from_dict

# -- the spec -------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "data, key",
    [
        ({"wheel": -0.1}, "noise.wheel"),
        ({"sonar": float("nan")}, "noise.sonar"),
        ({"sonar": float("inf")}, "noise.sonar"),
        ({"sonar_miss": 1.5}, "noise.sonar_miss"),
        ({"camera_miss": -0.01}, "noise.camera_miss"),
        ({"camera_gx": "0.1"}, "noise.camera_gx"),
        ({"camera_gh": True}, "noise.camera_gh"),
        ({"slip": 0.1}, "noise.slip"),
    ],
)
def test_bad_values_are_refused_naming_the_key(data: dict, key: str) -> None:
    with pytest.raises(NoiseError, match=rf"^{key}: "):
        NoiseSpec.from_dict(data)


def test_a_world_file_carries_its_noise(tmp_path: Path) -> None:
    assert load_world("E1").noise == DEFAULT  # the built-in worlds have no [noise] table
    text = Path(__file__).parents[1].joinpath("navlearn/worlds/E1.toml").read_text()
    path = tmp_path / "quiet.toml"
    path.write_text(text + "\n[noise]\nwheel = 0.05\nsonar_miss = 0.5\n")
    w = load_world(path)
    assert w.noise == NoiseSpec(wheel=0.05, sonar_miss=0.5)  # keys left out are 0
    assert load_noise(path) == w.noise  # the same table read as a noise file
    path.write_text(text + "\n[noise]\nsonar_miss = 2\n")
    with pytest.raises(WorldError, match=r"quiet\.toml: noise\.sonar_miss: .*probability"):
        load_world(path)


def test_a_noise_file_is_read_as_a_world_file_is(tmp_path: Path) -> None:
    """Bounded and checked: a huge, binary, deep or table-less file is one error naming it."""
    huge = tmp_path / "huge.toml"
    huge.write_text("[noise]\n" + "# pad\n" * 200_000)
    with pytest.raises(NoiseError, match=r"huge\.toml: over 1048576 bytes; not a noise file"):
        load_noise(huge)
    deep = tmp_path / "deep.toml"
    deep.write_text("x = " + "[" * 5000 + "]" * 5000 + "\n")
    with pytest.raises(NoiseError, match=r"deep\.toml: syntax"):
        load_noise(deep)
    binary = tmp_path / "bin.toml"
    binary.write_bytes(b"\xff\xfe[noise]")
    with pytest.raises(NoiseError, match=r"bin\.toml: cannot read"):
        load_noise(binary)
    with pytest.raises(NoiseError, match=r"a folder, not a noise file"):
        load_noise(tmp_path)
    empty = tmp_path / "empty.toml"
    empty.write_text("wheel = 0.1\n")
    with pytest.raises(NoiseError, match=r"empty\.toml: has no \[noise\] table"):
        load_noise(empty)


def test_resolve_noise() -> None:
    assert resolve_noise("off") == OFF and not OFF.enabled
    assert resolve_noise("default") == DEFAULT and DEFAULT.enabled
    assert resolve_noise(None) is None
    assert resolve_noise({"wheel": 0.2}) == NoiseSpec(wheel=0.2)
    with pytest.raises(NoiseError, match="not 'off', 'default' or a noise file"):
        resolve_noise("loud")


def test_a_stored_world_without_noise_was_recorded_without_it() -> None:
    d = load_world("E2").to_dict()
    assert NoiseSpec.from_dict(d.pop("noise")) == DEFAULT
    assert world_from_dict(d).noise == OFF  # a recording from before noise existed


# -- the draws ------------------------------------------------------------------------------


def test_off_draws_nothing_and_is_exact() -> None:
    env = NavigationEnv("E2", noise="off")
    env.reset(seed=5, options={"pose": (2.0, 1.0, 1.4)})
    state = env.np_random.bit_generator.state
    geom = SensorGeometry.of(env.world)
    for a in [0, 0, 2, 0, 6, 0, 0, 1]:
        _, _, term, trunc, info = env.step(a)
        r = info["reading"]
        assert (r.sonar, r.visible, r.g_x, r.g_h, r.side) == sense(geom, *r.pose)
        if term or trunc:
            break
    assert env.np_random.bit_generator.state == state  # no draw at all


def test_noise_changes_what_is_sensed_not_where_the_robot_is() -> None:
    noisy = NavigationEnv("E2", noise=NoiseSpec(sonar=0.05, camera_gx=0.05))
    exact = NavigationEnv("E2", noise="off")
    pose = (2.0, 1.0, 1.4)
    for env in (noisy, exact):
        env.reset(seed=5, options={"pose": pose})
    geom = SensorGeometry.of(exact.world)
    differs = 0
    for a in [0, 0, 2, 0, 6, 0, 0, 1, 0, 0]:
        rn, re = (env.step(a)[4]["reading"] for env in (noisy, exact))
        assert rn.pose == re.pose  # sensor noise does not move the robot
        truth = sense(geom, *rn.pose)[0]
        echoes = [i for i, v in enumerate(truth) if v < 3.0]
        differs += sum(rn.sonar[i] != truth[i] for i in echoes)
        assert all(rn.sonar[i] == 3.0 for i, v in enumerate(truth) if v == 3.0)  # no echo
        assert all(0.0 <= v <= 3.0 for v in rn.sonar)
    assert differs > 0


def test_wheel_noise_moves_the_robot_off_the_exact_arc() -> None:
    slip = NavigationEnv("E1", noise=NoiseSpec(wheel=0.1))
    exact = NavigationEnv("E1", noise="off")
    for env in (slip, exact):
        env.reset(seed=1, options={"pose": (3.0, 1.0, math.pi / 2)})
    for _ in range(5):
        ps, pe = (env.step(0)[4]["reading"].pose for env in (slip, exact))
    assert ps != pe and math.dist(ps[:2], pe[:2]) < 0.3  # slipped, but about as far
    stop = NavigationEnv("E1", noise=NoiseSpec(wheel=0.5))
    stop.reset(seed=1, options={"pose": (3.0, 1.0, 1.0)})
    for _ in range(5):  # a stopped wheel does not slip
        assert stop.step(4)[4]["reading"].pose == (3.0, 1.0, 1.0)


def test_missed_echoes_and_frames_come_at_their_rate() -> None:
    spec = NoiseSpec(sonar_miss=0.3, camera_miss=0.2)
    block = draw_block(spec, np.random.default_rng(0), 4000)
    sonar = np.array(block.sonar)
    assert set(np.unique(sonar)) == {0.0, np.inf}  # no Gaussian part in this spec
    assert np.isinf(sonar).mean() == pytest.approx(0.3, abs=0.01)
    assert np.array(block.camera)[:, 2].mean() == pytest.approx(0.2, abs=0.02)
    wheel = np.array(draw_block(NoiseSpec(wheel=0.1), np.random.default_rng(0), 4000).wheel)
    assert wheel.mean() == pytest.approx(1.0, abs=0.01)
    assert wheel.std() == pytest.approx(0.1, abs=0.005)


def test_episode_noise_is_the_envs_in_every_block() -> None:
    """The noise of any period, from the seed alone, is what the env used: standing still
    for two blocks and a half, the readings are the exact ones plus that noise."""
    spec = NoiseSpec(sonar=0.03, sonar_miss=0.05, camera_gx=0.05, camera_gh=0.02)
    env = NavigationEnv("E1", noise=spec)
    pose = (2.6, 2.2, 1.2)  # the obstacle ahead, the target in view beyond it? either way
    env.reset(seed=77, options={"pose": pose})
    geom = SensorGeometry.of(env.world)
    for k in range(1, int(2.5 * BLOCK)):
        r = env.step(4)[4]["reading"]  # standing still: the pose never changes
        assert (r.sonar, r.visible, r.g_x, r.g_h, r.side) == sense(
            geom, *pose, *episode_noise(spec, 77, k)
        ), f"period {k}"


# -- recordings reproduce -------------------------------------------------------------------


@pytest.fixture(scope="module")
def noisy_run(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("noise") / "learn.mcap"
    record_training("E2", out, seed=3, trials=12, config=LearnConfig(eval_every=10**6))
    return out


def test_an_episodes_seed_pose_and_actions_reproduce_its_readings(noisy_run: Path) -> None:
    rec = open_recording(noisy_run)
    assert NoiseSpec.from_dict(rec.metadata["noise"]) == DEFAULT
    world = world_from_dict(rec.world_data())
    assert world.noise == DEFAULT
    env = make_env(world, rec.spec(), LearnConfig())
    episodes = list(rec.episodes(sensors=True))
    assert len(episodes) == 12
    for ep in episodes:
        s, _ = env.reset(seed=ep.seed, options={"pose": ep.start_pose})
        for i in range(ep.steps):
            r = env.unwrapped.reading
            assert s == ep.states[i], (ep.index, i)
            # the file stores float32 ranges and camera features (docs/recording.md)
            sonar = np.asarray(r.sonar, np.float32)
            assert np.array_equal(sonar, ep.sonar[i].astype(np.float32)), (ep.index, i)
            cam = np.asarray([float(r.visible), r.g_x, r.g_h, float(r.side)], np.float32)
            assert np.array_equal(cam, ep.camera[i].astype(np.float32)), (ep.index, i)
            assert np.array_equal(np.asarray(r.pose[:2]), ep.pose[i, :2]), (ep.index, i)
            s, _, term, trunc, info = env.step(int(ep.actions[i]))
            assert s == ep.next_states[i]
        assert (term, trunc) == (ep.terminated, ep.truncated)
        assert info["outcome"].name == ep.outcome


def test_evaluation_meets_the_same_noise_whatever_the_order() -> None:
    """The evaluation starts carry their own seeds: the first k of n are those of k, and
    an evaluation gives the same outcomes whether or not its env ran episodes before."""
    assert evaluation_seeds(3, 5)[:2] == evaluation_seeds(3, 2)
    assert len(set(evaluation_seeds(3, 100))) == 100
    policy = np.zeros(3060, np.int64)  # always forward
    w = load_world("E2")
    a = evaluate(policy, w, trials=30)
    b = evaluate(policy, w, trials=30)
    assert a == b
    # the same starts run backwards through one env: each episode meets its own noise
    env = make_env(w, None, LearnConfig())
    counts = dict.fromkeys(a.outcomes, 0)
    starts, seeds = (
        w.sample_starts(LearnConfig().eval_seed, 30),
        evaluation_seeds(LearnConfig().eval_seed, 30),
    )
    for pose, seed in reversed(list(zip(starts, seeds, strict=True))):
        s, _ = env.reset(seed=seed, options={"pose": pose})
        while True:
            s, _, term, trunc, info = env.step(int(policy[s]))
            if term or trunc:
                counts[info["outcome"].name] += 1
                break
    assert counts == a.outcomes


def test_run_defaults_to_the_policys_noise_and_shows_a_mismatch(noisy_run, tmp_path) -> None:
    same = record_application("E2", noisy_run, tmp_path / "a.mcap", trials=3)
    assert NoiseSpec.from_dict(same.noise) == DEFAULT and same.noise_note is None
    r = CliRunner().invoke(
        main, ["run", "-w", "E2", "-p", str(noisy_run), "--trials", "3", "--noise", "off",
               "-o", str(tmp_path / "b.mcap"), "--json", "-q"],
    )  # fmt: skip
    assert r.exit_code == 0, r.output
    j = json.loads(r.stdout)
    assert NoiseSpec.from_dict(j["noise"]) == OFF
    assert j["noise_note"] == "learn.mcap was recorded with noise " + DEFAULT.label
    meta = open_recording(tmp_path / "b.mcap").metadata
    assert meta["noise"] == OFF.to_dict() and meta["world_data"]["noise"] == OFF.to_dict()
    shown = CliRunner().invoke(main, ["inspect", str(tmp_path / "b.mcap")])
    assert "  noise        off" in shown.output


def test_bad_noise_option_is_one_line(tmp_path: Path) -> None:
    bad = tmp_path / "n.toml"
    bad.write_text("[noise]\nwheel = -1\n")
    r = CliRunner().invoke(main, ["train", "--noise", str(bad), "-o", str(tmp_path / "x.mcap")])
    assert r.exit_code == 2
    assert r.stderr.strip().splitlines() == [
        f"navlearn: error: navlearn train: Invalid value for '--noise': {bad}: noise.wheel: "
        "must be finite and >= 0, got -1 (see navlearn train --help)"
    ]
    assert not (tmp_path / "x.mcap").exists()
