"""The batched simulator and the exact sonar held to their references on every built-in
world: whole episodes against the scalar env (noise off and on), and each sonar reading
against a fan of pymunk rays. Slow as a whole (a second or more a world); the helpers are
the fast modules' (``test_batch``, ``test_sensors``)."""

from __future__ import annotations

import numpy as np
import pytest
from test_batch import FULL, NOISES, rule_policy, scalar_episodes
from test_sensors import (
    POSES_PER_WORLD,
    SECOND_ORDER_TOLERANCE,
    TOLERANCE,
    _random_poses,
    _space_of,
    reference_sonar,
)

from navlearn.codes import Outcome
from navlearn.learn.learner import EVAL_SEED, LearnConfig, evaluation_seeds
from navlearn.sim import batch
from navlearn.sim.sensors import N_SONAR, SONAR_MAX_RANGE, SensorGeometry, sonar
from navlearn.sim.world import BUILTIN_WORLDS, World, load_world
from navlearn.state.quantizer import default_spec

pytestmark = pytest.mark.slow  # an integration module: the fast subset leaves it out


def _cases() -> list:
    cases = []
    for world in BUILTIN_WORLDS:
        for noise in NOISES:
            n = 500 if FULL or (world, noise) == ("E1", "default") else 25
            cases.append(pytest.param(world, noise, n, id=f"{world}-{noise}-{n}"))
    return cases


@pytest.mark.parametrize("world_name,noise,n", _cases())
def test_outcomes_and_decisions_equal_the_scalar_env(world_name, noise, n) -> None:
    world = load_world(world_name)
    spec = default_spec()
    config = LearnConfig(noise=NOISES[noise])
    policy = rule_policy(spec)
    starts = world.sample_starts(EVAL_SEED, n)
    seeds = evaluation_seeds(EVAL_SEED, n)
    res = batch.simulate(world, policy, starts, seeds, spec=spec, noise=config.noise)
    want = scalar_episodes(world, policy, starts, seeds, spec, config)
    for i, (outcome, decisions, _) in enumerate(want):
        assert (res.outcomes[i], res.decisions[i]) == (outcome, decisions), f"start {i}"
    if n == 500 and noise == "default":  # a test that can tell the outcomes apart
        assert {Outcome.REACHED, Outcome.COLLIDED, Outcome.TIMEOUT} <= set(res.outcomes.tolist())


@pytest.mark.parametrize("world_name", [*BUILTIN_WORLDS, "crowded"])
def test_sonar_matches_pymunk_ray_fan(world_name: str, crowded_world: World) -> None:
    world = crowded_world if world_name == "crowded" else load_world(world_name)
    geom = SensorGeometry.of(world)
    space = _space_of(world)
    rng = np.random.default_rng(20240611 + len(world.obstacles))
    errors, readings, edges = [], [], []
    for x, y, h in _random_poses(world, rng, POSES_PER_WORLD):
        exact = sonar(geom, x, y, h)
        assert exact.shape == (N_SONAR,) and exact.dtype == np.float64
        ref, at_edge = reference_sonar(space, x, y, h)
        # the fan samples the cone, so it can never see nearer than the exact cone minimum
        assert np.all(ref >= exact - 1e-9), f"sonar reads farther than a ray at {(x, y, h)}"
        err = np.abs(ref - exact)
        assert err.max() < TOLERANCE, (
            f"pose {(x, y, h)}: sensor {int(err.argmax())} exact {exact[err.argmax()]:.5f} "
            f"vs rays {ref[err.argmax()]:.5f}"
        )
        errors.append(err)
        readings.append(exact)
        edges.append(at_edge & (exact < SONAR_MAX_RANGE))
    errors_a, readings_a = np.concatenate(errors), np.concatenate(readings)
    assert TOLERANCE < 0.005 and errors_a.max() < 0.005
    assert errors_a.max() < SECOND_ORDER_TOLERANCE
    # not vacuous: many readings see something, some very near, some nearest points lie on
    # a cone edge (the object's bearing outside the cone) and some inside the cone
    assert np.mean(readings_a < SONAR_MAX_RANGE) > 0.15
    assert readings_a.min() < 0.1
    n_edge = int(np.concatenate(edges).sum())
    assert 0 < n_edge < np.sum(readings_a < SONAR_MAX_RANGE)
