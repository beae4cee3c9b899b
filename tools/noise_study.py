"""The sweep that chose navlearn's default noise (docs/noise.md).

For every noise level and seed: learn P1 in E1 as ``navlearn adapt`` does (until a 90 %
greedy success rate, at least the 4,000 trials of the epsilon decay, at most
``--learn-trials``), then apply P1 greedily, under the same noise, on the first
``--trials`` evaluation starts of every world of ``--worlds``. Per level it reports the
trials P1 needed, P1's success rate per world (mean over seeds, and per seed), and how
its failures ended: a greedy policy over aliased states in a deterministic world fails
by looping until the time limit, which gives the method nothing to relearn, where a
noisy one collides (issue 7).

Each P1 is kept as ``OUT/LEVEL/seed_S.npy`` so that ``tools/world_study.py --policies``
can apply the same P1s to candidate layouts. Reproduce (about 15 minutes on 2 cores):

    python tools/noise_study.py -o runs/noise-study --seeds 0 1 2 3 4
"""

from __future__ import annotations

import argparse
import json
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

import numpy as np

from navlearn.learn.learner import LearnConfig, evaluate, train
from navlearn.sim.noise import DEFAULT, OFF, NoiseSpec
from navlearn.sim.world import load_world

# levels within physically plausible ranges (docs/noise.md says why these)
LEVELS: dict[str, NoiseSpec] = {
    "off": OFF,
    "low": NoiseSpec(
        wheel=0.05, sonar=0.01, sonar_miss=0.005, camera_gx=0.01, camera_gh=0.005, camera_miss=0.01
    ),
    "mid": NoiseSpec(
        wheel=0.1, sonar=0.02, sonar_miss=0.01, camera_gx=0.02, camera_gh=0.01, camera_miss=0.02
    ),
    "high": NoiseSpec(
        wheel=0.2, sonar=0.04, sonar_miss=0.02, camera_gx=0.04, camera_gh=0.02, camera_miss=0.05
    ),
    "wheels-only": NoiseSpec(wheel=0.1),
    "senses-only": NoiseSpec(
        sonar=0.02, sonar_miss=0.01, camera_gx=0.02, camera_gh=0.01, camera_miss=0.02
    ),
    "default": DEFAULT,
}


def one(args: tuple[str, int, int, int, list[str], str]) -> dict[str, Any]:
    """Learn P1 at one level and seed, keep it, apply it to every world."""
    level, seed, learn_trials, trials, worlds, out = args
    noise = LEVELS[level]
    config = LearnConfig(noise=noise)
    t0 = time.perf_counter()
    r = train(
        "E1",
        config=config,
        seed=seed,
        trials=learn_trials,
        until=0.9,
        min_trials=config.epsilon_decay_trials,
    )
    path = Path(out) / level / f"seed_{seed}.npy"
    path.parent.mkdir(parents=True, exist_ok=True)
    np.save(path, r.q)
    policy = r.policy
    applied = {
        w: asdict(evaluate(policy, load_world(w), config=replace(config, eval_trials=trials)))
        for w in worlds
    }
    return {
        "level": level,
        "seed": seed,
        "noise": noise.to_dict(),
        "learn_trials": r.trials,
        "e1_greedy": r.greedy_success_rate,
        "first_90": next((c["trials"] for c in r.curve if c["success_rate"] >= 0.9), None),
        "applied": applied,
        "wall_time": time.perf_counter() - t0,
        "policy": str(path),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("-o", "--output", type=Path, required=True, help="folder for P1s and results")
    ap.add_argument("--levels", default="low,mid,high,wheels-only,senses-only")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    ap.add_argument("--learn-trials", type=int, default=20_000)
    ap.add_argument("--trials", type=int, default=500, help="evaluation starts per world")
    ap.add_argument("--worlds", default="E1,E2,E3,E4,E5")
    ap.add_argument("--workers", type=int, default=2)
    a = ap.parse_args()
    levels = a.levels.split(",")
    unknown = [lv for lv in levels if lv not in LEVELS]
    if unknown:
        ap.error(f"unknown level {unknown[0]!r} (known: {', '.join(LEVELS)})")
    worlds = a.worlds.split(",")
    jobs = [
        (lv, s, a.learn_trials, a.trials, worlds, str(a.output)) for lv in levels for s in a.seeds
    ]
    a.output.mkdir(parents=True, exist_ok=True)
    results = []
    with ProcessPoolExecutor(a.workers) as pool:
        for r in pool.map(one, jobs):
            results.append(r)
            rates = " / ".join(f"{100 * v['success_rate']:.1f}" for v in r["applied"].values())
            print(f"{r['level']} seed {r['seed']}: {r['learn_trials']} trials; {rates} %"
                  f" ({r['wall_time']:.0f} s)", flush=True)  # fmt: skip
            (a.output / "noise_study.json").write_text(json.dumps(results, indent=1))
    print(report(results, worlds))


def report(results: list[dict[str, Any]], worlds: list[str]) -> str:
    """The Markdown table of docs/noise.md."""
    head = "| level | trials to 90 % in E1 | " + " | ".join(f"P1 in {w} [%]" for w in worlds)
    lines = [head + " | failures: collided / timed out / left |", "|---|---:|" + "---:|" * len(worlds) + "---|"]  # fmt: skip
    for level in dict.fromkeys(r["level"] for r in results):
        rows = [r for r in results if r["level"] == level]
        trials = [r["first_90"] for r in rows]
        cells = []
        for w in worlds:
            v = [100 * r["applied"][w]["success_rate"] for r in rows]
            cells.append(f"{np.mean(v):.1f} ({', '.join(f'{x:.0f}' for x in v)})")
        fails = [
            sum(r["applied"][w]["outcomes"][k] for r in rows for w in worlds[1:])
            for k in ("COLLIDED", "TIMEOUT", "OUT_OF_FIELD")
        ]
        t = ", ".join("-" if x is None else str(x) for x in trials)
        lines.append(
            f"| {level} | {t} | " + " | ".join(cells) + f" | {' / '.join(map(str, fails))} |"
        )
    return "\n".join(lines)


if __name__ == "__main__":
    main()
