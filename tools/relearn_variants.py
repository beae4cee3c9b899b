"""Relearning variants on the same applications: which change lets relearning reach RS_d?

For each application recording (a P applied in a world, e.g. the ``02_apply_P1_E2.mcap``
of every seed of a Table 2 sweep) and each variant, relearn with that variant and
evaluate the policy it hands on in the recording's world and in the earlier worlds
(``--keep``, default E1), so that what a variant gains in the new world is set beside
what it costs in the old one.

    python tools/relearn_variants.py runs/table2/table2/seed_*/02_apply_P1_E2.mcap \
        --variants base,k6,radius1,eps-long -o runs/relearn_variants --workers 2

One JSON line per (recording, variant) is appended to ``OUTPUT/results.jsonl`` as it
finishes; a second run skips the pairs already there, so a stopped study resumes.
"""

from __future__ import annotations

import argparse
import json
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace
from pathlib import Path
from typing import Any

from navlearn.adapt.relearn import RelearnConfig, relearn, relearn_config
from navlearn.learn.learner import LearnConfig, evaluate
from navlearn.learn.runs import load_policy
from navlearn.sim.world import load_world

# name -> (keyword arguments of relearn, changes to the relearning's LearnConfig)
VARIANTS: dict[str, tuple[dict[str, Any], dict[str, Any]]] = {
    "base": ({}, {}),
    "k6": ({"k": 6}, {}),
    "k10": ({"k": 10}, {}),
    "radius1": ({"radius": 1}, {}),
    "eps-long": ({}, {"epsilon_decay_trials": 5000, "epsilon_end": 0.05}),
    "eps-high": ({}, {"epsilon_start": 0.5, "epsilon_decay_trials": 3000}),
    "alpha-low": ({}, {"alpha": 0.1}),
    "s-u": ({"use_s_u": True}, {}),
    "values-all": ({"values": "all"}, {}),
    "values-all-confirm2": ({"values": "all", "confirm": 2}, {}),
    "values-all-s-u": ({"values": "all", "use_s_u": True}, {}),
    "values-all-eps-long": ({"values": "all"}, {"epsilon_decay_trials": 5000, "epsilon_end": 0.05}),
    "values-all-eps-high": (
        {"values": "all"},
        {"epsilon_start": 0.5, "epsilon_decay_trials": 3000},
    ),
    "values-all-k1": ({"values": "all", "k": 1}, {}),
    "values-all-failures": ({"values": "all", "s_r_from": ("COLLIDED", "TIMEOUT")}, {}),
    "values-all-widen-timeout": ({"values": "all", "widen_on": ("COLLIDED", "TIMEOUT")}, {}),
    "widen-timeout": ({"widen_on": ("COLLIDED", "TIMEOUT")}, {}),
    "widen-timeout-k6": ({"widen_on": ("COLLIDED", "TIMEOUT"), "k": 6}, {}),
    "k6-eps-long": ({"k": 6}, {"epsilon_decay_trials": 5000, "epsilon_end": 0.05}),
    "radius1-eps-long": ({"radius": 1}, {"epsilon_decay_trials": 5000, "epsilon_end": 0.05}),
    # the relearning of Table 2's best sweep (values all, confirm 2, fallback time-outs)
    "B": ({"values": "all", "confirm": 2, "fallback_on": ("TIMEOUT",)}, {}),
    "B-failures": ({"values": "all", "confirm": 2, "s_r_from": ("COLLIDED", "TIMEOUT")}, {}),
    "B-widen-timeout": (
        {
            "values": "all",
            "confirm": 2,
            "fallback_on": ("TIMEOUT",),
            "widen_on": ("COLLIDED", "TIMEOUT"),
        },
        {},
    ),
    "B-k6": ({"values": "all", "confirm": 2, "fallback_on": ("TIMEOUT",), "k": 6}, {}),
    "B-eps-long": (
        {"values": "all", "confirm": 2, "fallback_on": ("TIMEOUT",)},
        {"epsilon_decay_trials": 5000, "epsilon_end": 0.05},
    ),
}


def one(job: tuple[str, str, str, int, tuple[str, ...], int]) -> dict[str, Any]:
    """Relearn ``source`` with ``variant``; evaluate the handed-on policy."""
    source, variant, out_dir, max_trials, keep, eval_trials = job
    kwargs, changes = VARIANTS[variant]
    config = replace(relearn_config(LearnConfig(), eval_trials), **changes)
    out = Path(out_dir) / f"{Path(source).parent.name}_{Path(source).stem}_{variant}.mcap"
    t0 = time.perf_counter()
    method = RelearnConfig(max_trials=max_trials, **kwargs)
    summary = relearn(source, out, method, learn=config, force=True)
    pol = load_policy(out)
    kept = {w: evaluate(pol.actions, load_world(w), pol.spec, config).success_rate for w in keep}
    return {
        "source": source,
        "variant": variant,
        "rs_c": summary.rs_c,
        "rs_d": summary.rs_d,
        "initial": summary.initial_success_rate,
        "handed_on": summary.policy_success_rate,
        "reached_rs_d": summary.reached_rs_d,
        "trials": summary.trials,
        "s_r": [summary.s_r_initial, summary.s_r],
        "curve": [round(c["success_rate"], 3) for c in summary.curve],
        "kept": kept,
        "wall_time": time.perf_counter() - t0,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("applications", nargs="+", help="application recordings (navlearn run)")
    ap.add_argument("--variants", default="base", help=f"comma-separated of {', '.join(VARIANTS)}")
    ap.add_argument("--max-trials", type=int, default=5000)
    ap.add_argument("--eval-trials", type=int, default=500)
    ap.add_argument("--keep", default="E1", help="earlier worlds to evaluate on, comma-separated")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("-o", "--output", default="recordings/relearn_variants")
    a = ap.parse_args()
    variants = a.variants.split(",")
    unknown = [v for v in variants if v not in VARIANTS]
    if unknown:
        ap.error(f"unknown variant(s) {', '.join(unknown)}")
    out = Path(a.output)
    out.mkdir(parents=True, exist_ok=True)
    log = out / "results.jsonl"
    done = set()
    if log.exists():
        for line in log.read_text().splitlines():
            r = json.loads(line)
            done.add((r["source"], r["variant"]))
    keep = tuple(a.keep.split(",")) if a.keep else ()
    jobs = [
        (s, v, str(out), a.max_trials, keep, a.eval_trials)
        for v in variants
        for s in a.applications
        if (s, v) not in done
    ]
    with ProcessPoolExecutor(a.workers) as pool, log.open("a") as f:
        for r in pool.map(one, jobs):
            f.write(json.dumps(r) + "\n")
            f.flush()
            print(
                f"{r['variant']:>18} {Path(r['source']).parent.name}: RS_c {r['rs_c']:.1%} "
                f"RS_d {r['rs_d']:.1%} -> {r['handed_on']:.1%} reached {r['reached_rs_d']} "
                f"in {r['trials']} |S_r| {r['s_r']} kept {r['kept']} ({r['wall_time']:.0f} s)",
                flush=True,
            )


if __name__ == "__main__":
    main()
