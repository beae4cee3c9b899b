"""Environment steps per second: navlearn's NavigationEnv against Gymnasium's CartPole-v1,
and fixed-policy evaluation: the scalar env against the batched simulator (navlearn.sim.batch).

Every env step is a full environment step with a random action: pymunk motion and
contacts, the 12 sonars, the camera, the quantiser and the Gymnasium bookkeeping.
Episodes are reset as they end (resets are counted inside the timed loop).

An evaluation runs a fixed greedy policy (a steering rule over the paper's 3060 states,
as tests/test_batch.py uses) from the first N evaluation starts under the default noise,
as ``learner.evaluate`` does: the scalar path over 500 starts, the batched one at N = 1,
50 and 500. Its steps are the sensing periods simulated (every robot's), so steps/s
compares the two paths at any N.

All candidates are timed in the same process, interleaved repeat by repeat, pinned to
one CPU core where the OS allows it, and the median over repeats is reported.

    python tools/bench_env.py --steps 200000 --repeats 5
    python tools/bench_env.py --json             # machine-readable results
    python tools/bench_env.py --steps 0 --eval-repeats 5   # evaluations only
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np

import navlearn
from navlearn.codes import N_ACTIONS
from navlearn.sim.env import NavigationEnv

TARGET_STEPS_PER_S = 20_000
TARGET_RATIO = 0.15
TARGET_BATCH_SPEEDUP = 10.0  # issue 18: 500 starts batched against the scalar path
BATCH_SIZES = (1, 50, 500)
SCALAR_TRIALS = 500


def _candidates(world: str) -> dict[str, Callable[[], gym.Env]]:
    # noise "default" is what a user gets; "off" is the deterministic simulator, and the
    # ratio of the two is what the noise costs (issue 7's target: at most 15 %)
    return {
        "navlearn gym.make(observation='state')": lambda: gym.make(
            navlearn.ENV_ID, world=world, observation="state"
        ),
        "navlearn gym.make(observation='state', noise='off')": lambda: gym.make(
            navlearn.ENV_ID, world=world, observation="state", noise="off"
        ),
        "navlearn NavigationEnv(observation='state')": lambda: NavigationEnv(
            world=world, observation="state"
        ),
        "navlearn NavigationEnv(observation='state', noise='off')": lambda: NavigationEnv(
            world=world, observation="state", noise="off"
        ),
        "navlearn NavigationEnv(observation='raw')": lambda: NavigationEnv(
            world=world, observation="raw"
        ),
        "CartPole-v1 gym.make": lambda: gym.make("CartPole-v1"),
    }


def time_env(env: gym.Env, steps: int, seed: int) -> tuple[float, int]:
    """Seconds for ``steps`` random-action steps (resetting at episode ends), and episodes."""
    n_actions = int(env.action_space.n)
    actions = np.random.default_rng(seed).integers(n_actions, size=steps).tolist()
    env.reset(seed=seed)
    episodes = 0
    step = env.step
    reset = env.reset
    t0 = time.perf_counter()
    for a in actions:
        _, _, terminated, truncated, _ = step(a)
        if terminated or truncated:
            reset()
            episodes += 1
    return time.perf_counter() - t0, episodes


def steering_policy(seed: int = 5, mix: float = 0.1, spec: Any = None) -> np.ndarray:
    """A fixed policy over ``spec``'s states (default: the paper's): steer to the target,
    turn from a near obstacle ahead, a random action in a fraction ``mix`` of the states
    (it reaches, collides and times out, as a learned policy in a changed world does;
    tests/test_batch.py holds the batched simulator to the env with it)."""
    from navlearn.state.quantizer import Quantizer, default_spec

    q = Quantizer(spec or default_spec())
    pol = np.zeros(q.n_states, np.int64)
    for s in range(q.n_states):
        b = q.decode(s)
        target, g_x, g_h = b.get("target"), b.get("g_x", 1), b.get("g_h", 0)
        theta, d_min = b.get("theta_min", 0), b.get("d_min", 14)
        if target == "lost-left":
            pol[s] = 6
        elif target == "lost-right":
            pol[s] = 2
        elif d_min <= 2 and theta in (0, 1, 11) and g_h < 3:
            pol[s] = 6 if theta == 11 else 2
        else:
            pol[s] = (3, 0, 1)[g_x]
    rng = np.random.default_rng(seed)
    return np.where(rng.random(q.n_states) < mix, rng.integers(0, N_ACTIONS, q.n_states), pol)


def _evaluations(world: str) -> tuple[dict[str, tuple[int, Callable[[], Any]]], dict[int, int]]:
    """name -> (starts, run), and the sensing periods the first N starts simulate."""
    from navlearn.learn.learner import (
        EVAL_SEED,
        LearnConfig,
        evaluate,
        evaluation_seeds,
        simulate_batch,
    )
    from navlearn.sim.noise import DEFAULT
    from navlearn.sim.world import load_world
    from navlearn.state.quantizer import default_spec

    w = load_world(world)
    policy = steering_policy().tolist()
    on, off = LearnConfig(noise=DEFAULT), LearnConfig(noise=DEFAULT, batch=False)
    runs: dict[str, tuple[int, Callable[[], Any]]] = {
        f"scalar evaluate, {SCALAR_TRIALS} starts": (
            SCALAR_TRIALS,
            lambda: evaluate(policy, w, config=off, trials=SCALAR_TRIALS),
        )
    }
    for n in BATCH_SIZES:
        runs[f"batched evaluate, N = {n}"] = (
            n,
            lambda n=n: evaluate(policy, w, config=on, trials=n),
        )
    n_max = max(SCALAR_TRIALS, *BATCH_SIZES)
    res = simulate_batch(
        w,
        policy,
        w.sample_starts(EVAL_SEED, n_max),
        evaluation_seeds(EVAL_SEED, n_max),
        default_spec(),
        on,
        collect="decisions",
    )
    ticks = np.concatenate([[0], np.cumsum(res.ticks)])  # periods, summed over decisions
    steps = {n: int(ticks[res.offsets[n]]) for n in {SCALAR_TRIALS, *BATCH_SIZES}}
    return runs, steps


def run_evaluations(repeats: int, world: str) -> dict[str, Any]:
    """The scalar path and the batched one at each N, interleaved repeat by repeat."""
    runs, steps = _evaluations(world)
    for _, run in runs.values():  # warm up: imports, caches
        run()
    seconds: dict[str, list[float]] = {name: [] for name in runs}
    for _ in range(repeats):
        for name, (_, run) in runs.items():
            t0 = time.perf_counter()
            run()
            seconds[name].append(time.perf_counter() - t0)
    scalar = next(iter(runs))
    ref = steps[SCALAR_TRIALS] / statistics.median(seconds[scalar])
    rows = []
    for name, (n, _) in runs.items():
        med = statistics.median(seconds[name])
        rows.append(
            {
                "evaluation": name,
                "starts": n,
                "steps": steps[n],
                "median_s": med,
                "min_s": min(seconds[name]),
                "max_s": max(seconds[name]),
                "steps_per_s": steps[n] / med,
                "speedup": steps[n] / med / ref,
                "seconds": seconds[name],
            }
        )
    return {"repeats": repeats, "world": world, "noise": "default", "rows": rows}


def pin_to_one_core() -> str:
    """Pin this process to one CPU (the lowest it may use); what was done, for the report."""
    if not hasattr(os, "sched_setaffinity"):
        return "not pinned (no sched_setaffinity)"
    cpu = min(os.sched_getaffinity(0))
    os.sched_setaffinity(0, {cpu})
    return f"pinned to CPU {cpu}"


def run(steps: int, repeats: int, world: str, seed: int) -> dict[str, Any]:
    makers = _candidates(world)
    envs = {name: make() for name, make in makers.items()}
    for env in envs.values():  # warm up: imports, caches, first episodes
        time_env(env, min(steps, 2000), seed)
    rates: dict[str, list[float]] = {name: [] for name in envs}
    episodes: dict[str, int] = {}
    for r in range(repeats):  # interleave so drifts in machine speed hit every candidate
        for name, env in envs.items():
            seconds, eps = time_env(env, steps, seed + r)
            rates[name].append(steps / seconds)
            episodes[name] = eps
    ref = statistics.median(rates["CartPole-v1 gym.make"])
    rows = []
    for name, rs in rates.items():
        med = statistics.median(rs)
        rows.append(
            {
                "env": name,
                "median_steps_per_s": med,
                "min_steps_per_s": min(rs),
                "max_steps_per_s": max(rs),
                "ratio_to_cartpole": med / ref,
                "episodes_last_repeat": episodes[name],
                "steps_per_s": rs,
            }
        )
    return {"steps": steps, "repeats": repeats, "world": world, "seed": seed, "rows": rows}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=200_000, help="steps per repeat")
    parser.add_argument("--repeats", type=int, default=5, help="timed repeats per environment")
    parser.add_argument("--world", default="E1", help="navlearn world (default E1)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--eval-repeats", type=int, default=3, help="timed repeats per evaluation (0: none)"
    )
    parser.add_argument("--no-pin", action="store_true", help="do not pin to one CPU core")
    parser.add_argument("--json", action="store_true", help="print the results as JSON")
    args = parser.parse_args(argv)
    if args.steps < 0 or args.repeats <= 0 or args.eval_repeats < 0:
        parser.error("--steps, --repeats and --eval-repeats must not be negative")
    pinned = "not pinned (--no-pin)" if args.no_pin else pin_to_one_core()
    # CartPole is always timed: the reference of the env rows
    result = run(max(args.steps, 2000), args.repeats, args.world, args.seed)
    if args.eval_repeats:
        result["evaluations"] = run_evaluations(args.eval_repeats, args.world)
    result["machine"] = {
        "python": sys.version.split()[0],
        "numpy": np.__version__,
        "gymnasium": gym.__version__,
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "cpu": pinned,
    }
    if args.json:
        print(json.dumps(result, indent=2))
        return 0
    print(
        f"{args.steps} random-action steps x {args.repeats} repeats, world {args.world}, "
        f"{pinned}, python {result['machine']['python']}"
    )
    print(f"{'environment':<46} {'median steps/s':>15} {'min..max':>19} {'x CartPole':>10}")
    for row in result["rows"]:
        spread = f"{row['min_steps_per_s']:,.0f}..{row['max_steps_per_s']:,.0f}"
        print(
            f"{row['env']:<46} {row['median_steps_per_s']:>15,.0f} {spread:>19} "
            f"{row['ratio_to_cartpole']:>10.3f}"
        )
    made = result["rows"][0]
    ok = (
        made["median_steps_per_s"] >= TARGET_STEPS_PER_S
        and made["ratio_to_cartpole"] >= TARGET_RATIO
    )
    print(
        f"target (gym.make, state): >= {TARGET_STEPS_PER_S:,} steps/s and >= "
        f"{TARGET_RATIO} x CartPole: {'met' if ok else 'MISSED'}"
    )
    ev = result.get("evaluations")
    if ev:
        print(
            f"\nfixed-policy evaluation, world {ev['world']}, noise {ev['noise']}, "
            f"{ev['repeats']} repeats"
        )
        print(
            f"{'evaluation':<32} {'steps':>8} {'median s':>9} {'min..max s':>13} "
            f"{'steps/s':>10} {'x scalar':>8}"
        )
        for row in ev["rows"]:
            spread = f"{row['min_s']:.3f}..{row['max_s']:.3f}"
            print(
                f"{row['evaluation']:<32} {row['steps']:>8,} {row['median_s']:>9.3f} "
                f"{spread:>13} {row['steps_per_s']:>10,.0f} {row['speedup']:>8.1f}"
            )
        speedup = ev["rows"][-1]["speedup"]
        print(
            f"target (500 starts, batched vs scalar): >= {TARGET_BATCH_SPEEDUP:g}x: "
            f"{speedup:.1f}x, {'met' if speedup >= TARGET_BATCH_SPEEDUP else 'MISSED'}"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
