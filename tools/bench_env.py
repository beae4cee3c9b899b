"""Environment steps per second: navlearn's NavigationEnv against Gymnasium's CartPole-v1.

Every step is a full environment step with a random action: pymunk motion and contacts,
the 12 sonars, the camera, the quantiser and the Gymnasium bookkeeping. Episodes are
reset as they end (resets are counted inside the timed loop). All candidates are timed
in the same process, interleaved repeat by repeat, pinned to one CPU core where the OS
allows it, and the median over repeats is reported.

    python tools/bench_env.py --steps 200000 --repeats 5
    python tools/bench_env.py --json             # machine-readable results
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
from navlearn.env import NavigationEnv

TARGET_STEPS_PER_S = 20_000
TARGET_RATIO = 0.15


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
    parser.add_argument("--no-pin", action="store_true", help="do not pin to one CPU core")
    parser.add_argument("--json", action="store_true", help="print the results as JSON")
    args = parser.parse_args(argv)
    if args.steps <= 0 or args.repeats <= 0:
        parser.error("--steps and --repeats must be positive")
    pinned = "not pinned (--no-pin)" if args.no_pin else pin_to_one_core()
    result = run(args.steps, args.repeats, args.world, args.seed)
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
    return 0


if __name__ == "__main__":
    sys.exit(main())
