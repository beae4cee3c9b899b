"""The batched simulator against the scalar env, which stays the reference (SPEC 1).

First its pure parts against the scalar functions they vectorise (``math.hypot``, the
senses, the noise blocks, the quantiser), then whole episodes: the same outcome and the
same number of decisions from every evaluation start of every built-in world, with
noise off and with the default noise, the sensed values at every step, and recordings
that are the scalar path's byte for byte.

The default run holds all 500 evaluation starts of E1 under the default noise and 25
starts of every other (world, noise) pair; ``NAVLEARN_BATCH_FULL=1`` holds all 500 starts
of every built-in world with noise off and on (some minutes).
"""

from __future__ import annotations

import math
import os
import sys
import types
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from navlearn.adapt.monitor import ChangeMonitor
from navlearn.codes import Outcome
from navlearn.learn import learner
from navlearn.learn.learner import (
    EVAL_SEED,
    LearnConfig,
    apply_policy,
    evaluate,
    evaluation_seeds,
    evaluation_starts,
    evaluation_visits,
    make_env,
)
from navlearn.learn.runs import record_application
from navlearn.record.recorder import episode_rows
from navlearn.sim import batch, batch_noise, batch_sensors
from navlearn.sim.batch_sensors import py_hypot
from navlearn.sim.env import NavigationEnv
from navlearn.sim.noise import BLOCK, DEFAULT, OFF, NoiseSpec, draw_block, episode_generator
from navlearn.sim.sensors import SensorGeometry, sense
from navlearn.sim.world import load_world
from navlearn.state.quantizer import Quantizer, auto_spec, default_spec

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tools"))
from bench_env import steering_policy  # noqa: E402

FULL = os.environ.get("NAVLEARN_BATCH_FULL") == "1"
NOISES = {"off": OFF, "default": DEFAULT}


def rule_policy(spec=None, mix: float = 0.1, seed: int = 5) -> np.ndarray:
    """Steer to the target and turn from a near obstacle ahead, with a fraction ``mix``
    of the states given a random action: it reaches, collides and times out (the policy
    tools/bench_env.py times, so the benchmark runs what is tested here)."""
    return steering_policy(seed, mix, spec)


def scalar_episodes(world, policy, starts, seeds, spec, config) -> list[tuple[int, int, list]]:
    """(outcome, decisions, readings) of each start on the scalar env (learner.make_env)."""
    env = make_env(world, spec, config)
    out = []
    for pose, seed in zip(starts, seeds, strict=True):
        s, info = env.reset(seed=seed, options={"pose": pose})
        readings = [info["reading"]]
        while True:
            s, _, terminated, truncated, info = env.step(int(policy[s]))
            readings.append(info["reading"])
            if terminated or truncated:
                break
        out.append((int(info["outcome"]), len(readings) - 1, readings))
    return out


# -- 1. the pure parts ---------------------------------------------------------------------
def test_py_hypot_is_math_hypot_bit_for_bit() -> None:
    rng = np.random.default_rng(0)
    for scale in (1e-3, 1.0, 6.0, 100.0):
        x = rng.uniform(-scale, scale, 200_000)
        y = rng.uniform(-scale, scale, 200_000)
        want = np.array([math.hypot(a, b) for a, b in zip(x.tolist(), y.tolist(), strict=True)])
        assert np.array_equal(py_hypot(x, y), want)
    # NumPy's own hypot is not math.hypot: the reason py_hypot exists
    assert not np.array_equal(np.hypot(x, y), want)
    assert py_hypot(np.array([0.0, 0.0, 3.0]), np.array([0.0, 2.0, 4.0])).tolist() == [
        0.0,
        2.0,
        5.0,
    ]


@pytest.mark.parametrize("path", ["numpy reversed", "math each"])
def test_libm_functions_are_maths_bit_for_bit(monkeypatch, path) -> None:
    """atan2, asin and tan of the batched sensors are math's, on both of _libm's paths
    (NumPy's SVML loops, used on AVX-512 CPUs, differ in the last bit)."""
    if path == "math each":
        monkeypatch.setattr(batch_sensors, "_reversed_is_libm", lambda: False)
    else:
        assert batch_sensors._reversed_is_libm()  # else NumPy changed: the fallback runs
    rng = np.random.default_rng(5)
    a, b = rng.uniform(-5.0, 5.0, (2, 3, 40_000))  # 2-d, as the sonar's (N, M) pairs
    u = rng.uniform(-1.0, 1.0, 60_000)
    for f, args in ((math.atan2, (a, b)), (math.asin, (u,)), (math.tan, (a,))):
        want = np.array(list(map(f, *(x.ravel().tolist() for x in args)))).reshape(args[0].shape)
        got = batch_sensors._libm(f, *args)
        assert got.shape == want.shape and np.array_equal(got, want), f.__name__
    edges = np.array([0.0, -0.0, 1.0, -1.0])  # signed zeros and the domain's ends
    assert np.array_equal(batch_sensors._libm(math.asin, edges), [math.asin(v) for v in edges])
    assert np.signbit(batch_sensors._libm(math.atan2, np.array([-0.0]), np.array([1.0])))[0]


@pytest.mark.parametrize("noisy", [False, True])
def test_senses_equal_the_scalar_sensors(crowded_world, builtin_worlds, noisy) -> None:
    rng = np.random.default_rng(3)
    spec = NoiseSpec(sonar=0.05, sonar_miss=0.2, camera_gx=0.1, camera_gh=0.1, camera_miss=0.2)
    for world in [crowded_world, *builtin_worlds.values()]:
        geom = SensorGeometry.of(world)
        n = 400
        x = rng.uniform(-0.5, world.width + 0.5, n)
        y = rng.uniform(-0.5, world.height + 0.5, n)
        h = rng.uniform(-40.0, 40.0, n)  # pymunk's angle is not wrapped
        block = draw_block(spec, rng, n) if noisy else None
        sn = np.array(block.sonar) if noisy else None
        cn = np.array(block.camera) if noisy else None
        got = batch_sensors.sense_batch(geom, x, y, h, sn, cn)
        for i in range(n):
            ranges, vis, g_x, g_h, side = sense(
                geom,
                x[i],
                y[i],
                h[i],
                block.sonar[i] if noisy else None,
                block.camera[i] if noisy else None,
            )
            where = f"{world.name} pose {i}"
            assert got.ranges[i].tolist() == list(ranges), where
            assert (bool(got.visible[i]), got.g_x[i], got.g_h[i], int(got.side[i])) == (
                vis,
                g_x,
                g_h,
                side,
            ), where


@pytest.mark.parametrize("keep", [0, 1, 5])
def test_noise_rows_are_the_env_blocks(keep: int) -> None:
    # blocks 0..keep-1 kept in the stream, the later ones drawn from copies of its
    # generators: the same rows as the env's blocks either way, and twice over
    seeds = [3, 2**62 + 17, 99]
    noise = batch_noise.NoiseStream(DEFAULT, seeds, keep)
    for _ in range(2):  # a second simulation of the same seeds reads what the first kept
        ids = np.arange(len(seeds))
        rngs = [episode_generator(s) for s in seeds]
        private: dict = {}
        for b in range(3):
            if b == 2:
                ids = ids[[0, 2]]  # episode 1 ended in block 1
            wheel, sonar, camera = noise.block(b, ids, private)
            blocks = [draw_block(DEFAULT, r) for r in rngs]
            for row in (0, 17, BLOCK - 1):
                assert wheel[row, ids].tolist() == [blocks[i].wheel[row] for i in ids]
                assert sonar[row, ids].tolist() == [blocks[i].sonar[row] for i in ids]
                assert camera[row, ids].tolist() == [blocks[i].camera[row] for i in ids]
    assert len(noise.blocks) == min(keep, 3)


def test_evaluation_noise_is_kept_between_simulations(monkeypatch) -> None:
    world = load_world("E3")
    pol = rule_policy()
    starts = world.sample_starts(EVAL_SEED, 40)
    seeds = evaluation_seeds(EVAL_SEED, 40)
    cache = batch_noise._NOISE_CACHE
    cache.clear()
    first = batch.simulate(world, pol, starts, seeds, noise=DEFAULT, collect="decisions")
    assert len(cache) == 1  # kept ...
    again = batch.simulate(world, pol, starts, seeds, noise=DEFAULT, collect="decisions")
    cache.clear()
    fresh = batch.simulate(world, pol, starts, seeds, noise=DEFAULT, collect="decisions")
    for r in (again, fresh):  # ... and read back as drawn
        assert r.outcomes.tolist() == first.outcomes.tolist()
        assert r.states.tolist() == first.states.tolist()
    # other seed sets push the oldest out once the kept blocks would pass the bound
    monkeypatch.setattr(batch_noise, "_NOISE_KEEP_BYTES", 2 * 40 * 5 * batch_noise._BLOCK_BYTES)
    batch.simulate(world, pol, starts, evaluation_seeds(1, 40), noise=DEFAULT)
    assert (DEFAULT, tuple(seeds)) in cache and len(cache) == 2
    batch.simulate(world, pol, starts, evaluation_seeds(2, 40), noise=DEFAULT)
    assert (DEFAULT, tuple(seeds)) not in cache and len(cache) == 2
    # a seed set too large to keep any block of is not kept at all
    monkeypatch.setattr(batch_noise, "_NOISE_KEEP_BYTES", 10 * batch_noise._BLOCK_BYTES)
    cache.clear()
    big = batch.simulate(world, pol, starts, seeds, noise=DEFAULT, collect="decisions")
    assert not cache and big.states.tolist() == first.states.tolist()


@pytest.mark.parametrize(
    "spec",
    [
        default_spec(),
        auto_spec(["g_h", "theta_min", "d_diff"]),
        auto_spec(["g_x", "theta_mean", "d_mean"]),
        auto_spec(["theta_max", "theta_diff", "d_max"]),
        auto_spec(["g_x", "g_h"]),
    ],
    ids=lambda s: s.label,
)
def test_quantizer_equals_the_scalar_index(spec) -> None:
    rng = np.random.default_rng(4)
    n = 3000
    ranges = rng.choice([0.0, 0.4, 1.0, 2.2, 3.0], (n, 12))  # ties in min and max
    ranges[: n // 2] = rng.uniform(0.0, 3.0, (n // 2, 12))
    s = batch_sensors.Senses(
        ranges,
        rng.random(n) < 0.7,
        rng.uniform(-1, 1, n),
        rng.uniform(0, 1, n),
        rng.choice([-1, 0, 1], n),
    )
    s.g_x[~s.visible] = 0.0
    q = Quantizer(spec)
    want = [
        q.index(ranges[i].tolist(), bool(s.visible[i]), s.g_x[i], s.g_h[i], int(s.side[i]))
        for i in range(n)
    ]
    assert batch.quantize_batch(q, s).tolist() == want


# -- 2. whole episodes against the scalar env ---------------------------------------------
@pytest.mark.parametrize("noise", ["off", "default"])
@pytest.mark.parametrize("hold", [True, False])
def test_sensed_values_at_every_step(noise, hold) -> None:
    # with hold=False every step is a decision, so the readings are those of every step
    world = load_world("E2")
    spec = default_spec()
    config = LearnConfig(noise=NOISES[noise], hold=hold)
    policy = rule_policy(spec)
    starts = world.sample_starts(EVAL_SEED, 8)
    seeds = evaluation_seeds(EVAL_SEED, 8)
    res = batch.simulate(
        world, policy, starts, seeds, spec=spec, noise=config.noise, hold=hold, collect="readings"
    )

    for i, (outcome, decisions, readings) in enumerate(
        scalar_episodes(world, policy, starts, seeds, spec, config)
    ):
        assert res.outcomes[i] == outcome
        r, _ = episode_rows(readings, [(0, 0, 0, 0, 0.0)] * decisions)
        got, d = res.episode_rows(i)
        assert got.shape == r.shape, f"episode {i}"
        for step in range(len(r)):
            assert np.allclose(got[step], r[step], rtol=0, atol=1e-9), f"episode {i} step {step}"
        assert np.array_equal(got, r), f"episode {i}: not bit for bit"  # and exactly
        assert np.array_equal(d[:, 0], policy[r[:-1, 3].astype(int)])


def test_a_crowded_world_and_leaving_the_field(crowded_world) -> None:
    # 30 obstacles of mixed radii, starts anywhere, mostly forward: out of the field too
    spec = default_spec()
    rng = np.random.default_rng(8)
    policy = np.where(rng.random(spec.n_states) < 0.7, 0, rng.integers(0, 9, spec.n_states))
    config = LearnConfig(noise=DEFAULT)
    starts = []
    while len(starts) < 60:
        pose = crowded_world.sample_start(rng)
        if crowded_world.pose_is_free(pose[0], pose[1]):
            starts.append(pose)
    seeds = rng.integers(0, 2**63, 60).tolist()
    res = batch.simulate(crowded_world, policy, starts, seeds, spec=spec, noise=DEFAULT)
    want = scalar_episodes(crowded_world, policy, starts, seeds, spec, config)
    assert res.outcomes.tolist() == [o for o, _, _ in want]
    assert res.decisions.tolist() == [d for _, d, _ in want]
    assert {Outcome.COLLIDED, Outcome.OUT_OF_FIELD} <= set(res.outcomes.tolist())


def test_evaluate_is_the_same_either_way() -> None:
    world = load_world("E3")
    policy = rule_policy()
    for noise in (OFF, DEFAULT):
        on = evaluate(policy, world, config=LearnConfig(noise=noise), trials=40)
        off = evaluate(policy, world, config=LearnConfig(noise=noise, batch=False), trials=40)
        assert on == off


def test_evaluation_visits_count_the_scalar_episodes_through_each_state() -> None:
    """Per state, the evaluation episodes that passed through it and reached the target,
    and those that failed, counted here on the scalar env; and evaluate's rate."""
    world, spec = load_world("E3"), default_spec()
    policy = rule_policy()
    config = LearnConfig(noise=DEFAULT, eval_trials=40)
    rate, passed, failed = evaluation_visits(policy, world, spec, config)
    env = make_env(world, spec, config)
    want = {True: np.zeros(spec.n_states, np.int64), False: np.zeros(spec.n_states, np.int64)}
    for pose, seed in zip(*evaluation_starts(world, config), strict=True):
        s, _ = env.reset(seed=seed, options={"pose": pose})
        seen = {s}
        while True:
            s, _, terminated, truncated, info = env.step(int(policy[s]))
            if terminated or truncated:
                break
            seen.add(s)  # the state each decision started in: not the last one reached
        want[info["outcome"] == Outcome.REACHED][sorted(seen)] += 1
    assert np.array_equal(passed, want[True]) and np.array_equal(failed, want[False])
    assert 0 < passed.max() and 0 < failed.max()  # both kinds of episode are there
    assert rate == evaluate(policy, world, spec, config).success_rate


def test_a_bad_start_or_policy_is_refused() -> None:
    world = load_world("E1")
    with pytest.raises(ValueError, match="touches an object"):
        batch.simulate(world, rule_policy(), [(3.0, 3.0, 0.0)], [0])
    with pytest.raises(ValueError, match="shape"):
        batch.simulate(world, [0, 1], [(3.0, 0.7, 1.5)], [0])
    env = NavigationEnv(world)  # the scalar env refuses the same start
    with pytest.raises(ValueError, match="touches an object"):
        env.reset(seed=0, options={"pose": (3.0, 3.0, 0.0)})


# -- 3. recorded as before -----------------------------------------------------------------
def _q_of(policy: np.ndarray) -> np.ndarray:
    q = np.zeros((len(policy), 9))
    q[np.arange(len(policy)), policy] = 1.0
    return q


@pytest.mark.parametrize(
    "kind", ["evaluation", "run", "monitored"], ids=["eval-starts", "random-starts", "monitor"]
)
def test_recordings_are_the_scalar_paths_byte_for_byte(tmp_path, monkeypatch, kind) -> None:
    # the one wall-clock field of a recording is the result's wall_time: make it 0
    monkeypatch.setattr(learner, "time", types.SimpleNamespace(perf_counter=lambda: 0.0))
    policy_file = tmp_path / "rule.npy"
    np.save(policy_file, _q_of(rule_policy()))
    files, summaries = {}, {}
    for mode in ("on", "off"):
        out = tmp_path / f"{kind}_{mode}.mcap"
        summaries[mode] = record_application(
            "E2",
            policy_file,
            out,
            seed=4,
            trials=60,
            config=LearnConfig(noise=DEFAULT, batch=mode == "on"),
            eval_starts=kind == "evaluation",
            monitor=ChangeMonitor(0.95) if kind == "monitored" else None,
            min_trials=10,
        )
        files[mode] = out.read_bytes()
    assert summaries["on"].episodes > 0
    if kind == "monitored":
        assert summaries["on"].change_detected and summaries["on"].trials < 60
    assert summaries["on"] == replace(summaries["off"], output=summaries["on"].output)
    assert files["on"] == files["off"]


def test_apply_policy_counts_the_same_visits() -> None:
    world = load_world("E4")
    policy = rule_policy()
    runs = [
        apply_policy(world, policy, config=LearnConfig(batch=b), trials=30, seed=2, eval_starts=e)
        for e in (True, False)
        for b in (True, False)
    ]
    for on, off in (runs[:2], runs[2:]):
        assert np.array_equal(on.visits, off.visits)
        assert replace(on, visits=None, wall_time=0.0) == replace(off, visits=None, wall_time=0.0)


def test_the_batch_setting_is_not_part_of_a_result() -> None:
    from navlearn.experiments.runner import stored_params

    assert "batch" not in LearnConfig().to_dict()
    on = stored_params({"learn_config": LearnConfig(), "seed": 1})
    off = stored_params({"learn_config": LearnConfig(batch=False), "seed": 1})
    assert on == off and "batch" not in on["learn_config"]


def test_an_episode_does_not_depend_on_the_one_before() -> None:
    # the last episode ends touching the target; the next starts one step from it: the
    # contact is new to this episode and must be reported (pymunk's begin callback fires
    # only for a new contact, and the robot once kept its cached contacts over a reset)
    world = load_world("E1")
    tx, ty = world.target.x, world.target.y
    near = (tx, ty - 0.43, math.pi / 2)  # 3 cm from touching, facing the target
    env = NavigationEnv(world, observation="state", noise="off")
    env.reset(seed=0, options={"pose": near})
    _, reward, terminated, _, info = env.step(0)
    assert terminated and info["outcome"] == Outcome.REACHED
    env.reset(seed=0, options={"pose": (tx + 0.05, ty - 0.43, math.pi / 2)})
    _, _, terminated, _, info = env.step(0)
    assert terminated and info["outcome"] == Outcome.REACHED
    res = batch.simulate(world, np.zeros(3060, np.int64), [near], [0], noise="off")
    assert res.outcomes.tolist() == [Outcome.REACHED] and res.decisions.tolist() == [1]
