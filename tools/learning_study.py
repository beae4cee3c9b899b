"""Which learning choices of SPEC 3 hold up in E1: curriculum, hold, epsilon schedule (issue 3).

For each configuration of :class:`navlearn.learn.learner.LearnConfig` below, over seeds, train
in E1 with a fixed budget (default 10,000 trials; the run does NOT stop at the first
90 %, so the whole curve is seen), evaluating the greedy policy every 250 trials on 200
fixed evaluation starts (SPEC 3 says 500; 200 keeps the study affordable, standard error
about 2 points at 90 %). Recorded per run: trials to the first evaluation >= 90 %, trials
to a lasting 90 % (the first evaluation after which every later evaluation, up to the
budget, stays >= 90 %; right-censored by the budget), the final evaluation, the minimum
after the first 90 %, the number of later dips below 90 %, and wall time. Also: the success
rate of uniformly random actions from the evaluation starts (500 trials), with and
without holding actions.

| name | settings (all other fields: LearnConfig's defaults) |
|---|---|
| eps_end_0.02 | epsilon_end=0.02: the default when the study was run (curriculum 3000 trials, hold, epsilon 0.3 -> 0.02 over 4000 trials) |
| no_curriculum | epsilon_end=0.02, curriculum_trials=0 |
| no_hold | epsilon_end=0.02, hold=False |
| constant_epsilon | epsilon_decay_trials=0, epsilon_start=0.1 |
| slow_decay | epsilon_end=0.02, epsilon_decay_trials=10000 |
| default | epsilon_end=0.0 (the default since commit d8b4508, from this study) |

Runs go to a pool of ``--processes`` workers (default 2, one per core). Each run's result
is cached as JSON under ``--cache``, so a study can be run in parts and the last call
prints the table over everything cached for the chosen configs and seeds.

Reproduce (from the repository root):

    python tools/learning_study.py --configs eps_end_0.02 default \
        --seeds 0 1 2 3 4 --curves
    python tools/learning_study.py --configs no_curriculum no_hold \
        constant_epsilon slow_decay --seeds 0 1 2 --random-trials 0
    python tools/learning_study.py ... --json     # the same, machine-readable
"""

from __future__ import annotations

import argparse
import hashlib
import json
import multiprocessing as mp
import os
import platform
import statistics
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from navlearn.learn.learner import EVAL_SEED, LearnConfig, make_env, train
from navlearn.sim.world import load_world
from navlearn.state.quantizer import default_spec

# Every configuration is spelled out against LearnConfig's fields, not its defaults, so
# that a later change of a default does not silently change a row. The study was run at
# commit 698c480, whose default had epsilon_end=0.02 ("eps_end_0.02" below, then called
# "default"); its result changed the default to epsilon_end=0.0 (commit d8b4508), which is
# the "default" row here and was run as a probe under the name "epsilon_end_0".
OLD_DEFAULT = {"epsilon_end": 0.02}
CONFIGS: dict[str, dict[str, Any]] = {
    "eps_end_0.02": {**OLD_DEFAULT},
    "no_curriculum": {**OLD_DEFAULT, "curriculum_trials": 0},
    "no_hold": {**OLD_DEFAULT, "hold": False},
    "constant_epsilon": {"epsilon_decay_trials": 0, "epsilon_start": 0.1},
    "slow_decay": {**OLD_DEFAULT, "epsilon_decay_trials": 10_000},
    "default": {"epsilon_end": 0.0},
}
GOAL = 0.9


def first_at(curve: list[dict[str, Any]], goal: float) -> int | None:
    """Trials at the first evaluation >= goal."""
    return next((c["trials"] for c in curve if c["success_rate"] >= goal), None)


def lasting_at(curve: list[dict[str, Any]], goal: float) -> int | None:
    """Trials at the first evaluation from which every later one stays >= goal."""
    at = None
    for c in reversed(curve):
        if c["success_rate"] < goal:
            break
        at = c["trials"]
    return at


def final_stretch(curve: list[dict[str, Any]], goal: float) -> int:
    """How many evaluations at the end of the curve are all >= goal (0: the last is below)."""
    n = 0
    for c in reversed(curve):
        if c["success_rate"] < goal:
            break
        n += 1
    return n


def resolved(name: str, every: int, n_eval: int) -> LearnConfig:
    """The full configuration of a row."""
    return replace(LearnConfig(eval_every=every, eval_trials=n_eval), **CONFIGS[name])


def one_run(task: tuple[str, int, int, int, int, str]) -> dict[str, Any]:
    name, seed, trials, every, n_eval, world = task
    config = resolved(name, every, n_eval)
    t0 = time.perf_counter()
    res = train(world, config=config, seed=seed, trials=trials)
    wall = time.perf_counter() - t0
    curve = res.curve
    first = first_at(curve, GOAL)
    after = [c["success_rate"] for c in curve if first is not None and c["trials"] > first]
    return {
        "config": name,
        "changes": CONFIGS[name],
        "learn_config": config.to_dict(),
        "seed": seed,
        "trials": res.trials,
        "eval_every": every,
        "eval_trials": n_eval,
        "first_90": first,
        "lasting_90": lasting_at(curve, GOAL),
        "final_rate": curve[-1]["success_rate"] if curve else None,
        "min_after_first_90": min(after) if after else None,
        "dips_after_first_90": sum(r < GOAL for r in after),
        "mean_last_2000": float(
            np.mean([c["success_rate"] for c in curve if c["trials"] > res.trials - 2000])
        ),
        "wall_seconds": wall,
        "decisions": res.decisions,
        "training_outcomes": res.outcomes,
        "curve": curve,
    }


def random_policy(task: tuple[str, bool, int, str]) -> dict[str, Any]:
    """Uniformly random actions from the evaluation starts (no learning)."""
    _, hold, n, world = task
    w = load_world(world)
    config = LearnConfig(hold=hold)
    env = make_env(w, default_spec(), config)
    rng = np.random.default_rng(12345)
    counts: dict[str, int] = {}
    for pose in w.sample_starts(EVAL_SEED, n):
        env.reset(options={"pose": pose})
        while True:
            _, _, terminated, truncated, info = env.step(int(rng.integers(9)))
            if terminated or truncated:
                counts[info["outcome"].name] = counts.get(info["outcome"].name, 0) + 1
                break
    return {
        "hold": hold,
        "trials": n,
        "success_rate": counts.get("REACHED", 0) / n,
        "outcomes": counts,
    }


def _dispatch(task: tuple) -> dict[str, Any]:
    return random_policy(task) if task[0] == "random" else one_run(task)


def _cache_file(cache: Path, task: tuple) -> Path:
    if task[0] == "random":
        return cache / f"random_hold{int(task[1])}_n{task[2]}_{task[3]}.json"
    name, seed, trials, every, n_eval, world = task
    # the key holds the whole resolved configuration: a changed default is a new run
    cfg = json.dumps(resolved(name, every, n_eval).to_dict(), sort_keys=True)
    key = hashlib.sha256(cfg.encode()).hexdigest()[:10]
    return cache / f"{name}_s{seed}_t{trials}_{world}_{key}.json"


def summarise(rows: list[dict[str, Any]], key: str) -> dict[str, Any]:
    vals = [r[key] for r in rows]
    got = [v for v in vals if v is not None]
    return {
        "n": len(vals),
        "reached": len(got),
        "median": statistics.median(got) if len(got) == len(vals) and got else None,
        "median_of_reached": statistics.median(got) if got else None,
        "min": min(got) if got else None,
        "max": max(got) if got else None,
        "values": vals,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--configs", nargs="*", default=list(CONFIGS), choices=list(CONFIGS))
    parser.add_argument("--seeds", type=int, nargs="*", default=[0, 1, 2, 3, 4])
    parser.add_argument("--trials", type=int, default=10_000, help="trial budget per run")
    parser.add_argument("--eval-every", type=int, default=250)
    parser.add_argument("--eval-trials", type=int, default=200)
    parser.add_argument("--random-trials", type=int, default=500, help="0: skip the random walk")
    parser.add_argument("--world", default="E1")
    parser.add_argument("--processes", type=int, default=2)
    parser.add_argument(
        "--cache", type=Path, default=Path("recordings/learning_study"), help="per-run JSON"
    )
    parser.add_argument("--curves", action="store_true", help="print every run's curve")
    parser.add_argument("--json", action="store_true", help="print the results as JSON")
    args = parser.parse_args(argv)
    args.cache.mkdir(parents=True, exist_ok=True)
    tasks: list[tuple] = [
        (name, seed, args.trials, args.eval_every, args.eval_trials, args.world)
        for name in args.configs
        for seed in args.seeds
    ]
    if args.random_trials:
        tasks += [("random", h, args.random_trials, args.world) for h in (True, False)]
    todo = [t for t in tasks if not _cache_file(args.cache, t).exists()]
    say = (lambda *a: print(*a, file=sys.stderr, flush=True)) if args.json else print
    say(f"{len(tasks)} runs, {len(todo)} to do, {args.processes} processes, cache {args.cache}")
    t0 = time.perf_counter()
    if todo:
        with mp.get_context("spawn").Pool(args.processes) as pool:
            for res, task in zip(pool.imap(_dispatch, todo), todo, strict=True):
                _cache_file(args.cache, task).write_text(json.dumps(res))
                if task[0] == "random":
                    say(f"  random hold={task[1]}: {res['success_rate']:.1%}")
                else:
                    say(
                        f"  {task[0]} seed {task[1]}: first {res['first_90']} lasting "
                        f"{res['lasting_90']} final {res['final_rate']:.1%} "
                        f"({res['wall_seconds']:.0f} s)"
                    )
    elapsed = time.perf_counter() - t0
    results = [json.loads(_cache_file(args.cache, t).read_text()) for t in tasks]
    runs = [r for r in results if "config" in r]
    for r in runs:  # derived from the curve, so cached runs get it too
        r["final_stretch_evals"] = final_stretch(r["curve"], GOAL)
    randoms = [r for r in results if "hold" in r]
    table = []
    for name in args.configs:
        rows = [r for r in runs if r["config"] == name]
        table.append(
            {
                "config": name,
                "changes": CONFIGS[name],
                "seeds": [r["seed"] for r in rows],
                **{
                    k: summarise(rows, k)
                    for k in (
                        "first_90",
                        "lasting_90",
                        "final_rate",
                        "min_after_first_90",
                        "dips_after_first_90",
                        "final_stretch_evals",
                        "mean_last_2000",
                        "wall_seconds",
                    )
                },
            }
        )
    out = {
        "world": args.world,
        "trials": args.trials,
        "eval_every": args.eval_every,
        "eval_trials": args.eval_trials,
        "goal": GOAL,
        "table": table,
        "random": randoms,
        "runs": runs,
        "elapsed_seconds": elapsed,
        "machine": {
            "python": sys.version.split()[0],
            "platform": platform.platform(),
            "cpus": os.cpu_count(),
            "processes": args.processes,
            "note": "2 vCPUs shared with other workers; wall times are indicative only",
        },
    }
    if args.json:
        print(json.dumps(out, indent=2))
        return 0

    def fmt(s: dict[str, Any], pct: bool = False) -> str:
        if not s["reached"]:
            return f"none of {s['n']}"
        f = (lambda v: f"{v:.1%}") if pct else (lambda v: f"{v:,.0f}")
        med = s["median"] if s["median"] is not None else s["median_of_reached"]
        tag = "" if s["reached"] == s["n"] else f" ({s['reached']}/{s['n']})"
        return f"{f(med)} [{f(s['min'])}..{f(s['max'])}]{tag}"

    print(
        f"E1, {args.trials} trials, greedy evaluation every {args.eval_every} on "
        f"{args.eval_trials} starts; median [min..max] over seeds"
    )
    print(
        "lasting 90 %: first evaluation after which all later ones are >= 90 %, up to the "
        "budget; 'stretch' = evaluations in that final run (1 = only the last one)"
    )
    print(
        f"{'config':<17} {'seeds':>5} {'first 90 %':>22} {'lasting 90 %':>26} "
        f"{'stretch':>8} {'final':>22} {'last 2000 mean':>22} {'wall s':>16}"
    )
    for row in table:
        stretch = ",".join(str(v) for v in row["final_stretch_evals"]["values"])
        print(
            f"{row['config']:<17} {len(row['seeds']):>5} {fmt(row['first_90']):>22} "
            f"{fmt(row['lasting_90']):>26} {stretch:>8} {fmt(row['final_rate'], True):>22} "
            f"{fmt(row['mean_last_2000'], True):>22} {fmt(row['wall_seconds']):>16}"
        )
    for r in randoms:
        print(
            f"random actions, hold={r['hold']}: {r['success_rate']:.1%} of {r['trials']} "
            f"({r['outcomes']})"
        )
    if args.curves:
        for r in runs:
            pts = " ".join(f"{c['success_rate'] * 100:.0f}" for c in r["curve"])
            print(f"{r['config']} s{r['seed']}: {pts}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
