"""How well can one policy of this state space do on every world at once?

Table 2's target asks one policy to keep at least 80 % on each of E1..E5. This learns one
Q-table on all of them together, the world changing every trial in turn (plain
Q-learning, the learning phase's settings, each world's own curriculum), and evaluates
it on every world (500 starts) every ``--eval-every`` trials: an upper bound, not the
paper's method, on what a sequence of relearnings could end with.

    python tools/joint_study.py --seeds 0 1 --trials 30000 -o runs/joint_study.jsonl

One JSON line per evaluation is appended to ``OUTPUT`` as it is made.
"""

from __future__ import annotations

import argparse
import json
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace
from typing import Any

import numpy as np

from navlearn.codes import N_ACTIONS
from navlearn.learn.learner import (
    Agent,
    LearnConfig,
    curriculum_pose,
    evaluate,
    make_env,
    run_episode,
)
from navlearn.learn.qlearning import greedy_action
from navlearn.sim.noise import resolve_noise
from navlearn.sim.world import load_world
from navlearn.state.quantizer import default_spec


def one(job: tuple[int, list[str], int, int, str, str]) -> list[dict[str, Any]]:
    seed, names, trials, every, noise, out = job
    worlds = [load_world(n) for n in names]
    spec = default_spec()
    # the epsilon and curriculum schedules stretched over the worlds' turns
    base = LearnConfig(noise=resolve_noise(noise))
    config = replace(
        base,
        epsilon_decay_trials=base.epsilon_decay_trials * len(worlds),
        curriculum_trials=base.curriculum_trials * len(worlds),
    )
    seq = np.random.SeedSequence(seed)
    start_rng, explore_rng, seed_rng = (np.random.default_rng(s) for s in seq.spawn(3))
    q = [[0.0] * N_ACTIONS for _ in range(spec.n_states)]
    visits = [[0] * N_ACTIONS for _ in range(spec.n_states)]
    agent = Agent(q, visits, config, explore_rng)
    envs = [make_env(w, spec, config) for w in worlds]
    rows = []
    t0 = time.perf_counter()
    for trial in range(trials):
        k = trial % len(worlds)
        agent.epsilon = config.epsilon(trial)
        pose = curriculum_pose(worlds[k], config.curriculum(trial), start_rng)
        run_episode(envs[k], agent, pose, int(seed_rng.integers(2**63)))
        if (trial + 1) % every == 0 or trial + 1 == trials:
            pol = [greedy_action(r) for r in q]
            rates = {w.name: evaluate(pol, w, spec, config).success_rate for w in worlds}
            row = {
                "seed": seed,
                "trials": trial + 1,
                "rates": rates,
                "min": min(rates.values()),
                "mean": sum(rates.values()) / len(rates),
                "wall_time": time.perf_counter() - t0,
            }
            rows.append(row)
            with open(out, "a") as f:
                f.write(json.dumps(row) + "\n")
            print(json.dumps(row), flush=True)
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0])
    ap.add_argument("--worlds", default="E1,E2,E3,E4,E5")
    ap.add_argument("--trials", type=int, default=30000)
    ap.add_argument("--eval-every", type=int, default=2500)
    ap.add_argument("--noise", default="default")
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("-o", "--output", default="recordings/joint_study.jsonl")
    a = ap.parse_args()
    names = a.worlds.split(",")
    jobs = [(s, names, a.trials, a.eval_every, a.noise, a.output) for s in a.seeds]
    with ProcessPoolExecutor(a.workers) as pool:
        list(pool.map(one, jobs))


if __name__ == "__main__":
    main()
