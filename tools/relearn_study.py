"""Relearning from several policies in one world: does each P reach its RS_d?

For each policy (a learning recording), apply it in WORLD for 300 trials (recorded),
then ``navlearn relearn`` that recording with the defaults (at most ``--max-trials``),
and print the application's outcomes, the greedy curve of the relearning (every 100
trials, 500 evaluation starts) and whether RS_d was reached.

    python tools/relearn_study.py --world E2 p1_seed0.mcap p1_seed1.mcap -o runs/relearn_study

Policies come from e.g. ``navlearn train --world E1 --until 0.9 --seed S -o p1_seedS.mcap``.
"""

from __future__ import annotations

import argparse
import json
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

from navlearn.adapt.relearn import RelearnConfig, relearn
from navlearn.learn.runs import record_application


def one(policy: str, world: str, out: str, max_trials: int) -> dict:
    """Apply ``policy`` in ``world``, relearn, and summarise."""
    d = Path(out)
    d.mkdir(parents=True, exist_ok=True)
    stem = Path(policy).stem
    app = record_application(world, policy, d / f"apply_{stem}.mcap", trials=300, force=True)
    rel = relearn(
        d / f"apply_{stem}.mcap",
        d / f"relearn_{stem}.mcap",
        RelearnConfig(max_trials=max_trials),
        force=True,
    )
    return {
        "policy": policy,
        "rs_c": app.success_rate,
        "apply_outcomes": app.outcomes,
        "rs_d": rel.rs_d,
        "curve": [round(c["success_rate"], 3) for c in rel.curve],
        "relearn_outcomes": rel.outcomes,
        "s_r": rel.s_r,
        "reached_rs_d": rel.reached_rs_d,
        "trials": rel.trials,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("policies", nargs="+")
    ap.add_argument("--world", default="E2")
    ap.add_argument("--max-trials", type=int, default=2000)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("-o", "--output", default="recordings/relearn_study")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()
    with ProcessPoolExecutor(a.workers) as pool:
        rows = list(pool.map(one, a.policies, [a.world] * len(a.policies),
                             [a.output] * len(a.policies), [a.max_trials] * len(a.policies)))  # fmt: skip
    if a.json:
        print(json.dumps(rows))
        return
    for r in rows:
        print(f"{r['policy']}: RS_c {r['rs_c']:.1%} {r['apply_outcomes']} -> RS_d {r['rs_d']:.1%}; "
              f"|S_r| {r['s_r']}; curve {r['curve']}; reached {r['reached_rs_d']} "
              f"in {r['trials']} trials; relearning outcomes {r['relearn_outcomes']}")  # fmt: skip


if __name__ == "__main__":
    main()
