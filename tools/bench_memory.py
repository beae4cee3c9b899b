"""Offline evaluation against the simulator (issue 30's target: mean absolute error at
most 3 points): every estimator of :mod:`navlearn.memory` on (policy, world) pairs of
``adapt`` run folders, each against the policy's episodes in the world's simulator.

The pairs: every P_i of a folder's Table 2 on every world, and every relearning's
candidates (``q_final.npy``, ``q_best.npy``, ``q_policy.npy``) on the worlds met before
it. A world's memory is the folder's recordings made in it (learning, applications,
relearnings; never an evaluation or a rehearsal). The truth is the simulator on
``--truth-trials`` evaluation starts; the estimates use ``--trials`` starts of their
own seed. Prints the rows and the summary (docs/memory.md); ``--json FILE`` keeps both.

    python tools/bench_memory.py RUN_DIR [RUN_DIR ...] --json memory.json
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from itertools import combinations
from pathlib import Path

import numpy as np

from navlearn.adapt.relearn import relearn_config
from navlearn.learn.learner import LearnConfig, evaluate
from navlearn.learn.qlearning import greedy_policy
from navlearn.learn.runs import load_policy
from navlearn.memory import ESTIMATORS, group_by_world, remember
from navlearn.replay.reader import open_recording
from navlearn.sim.world import load_world


def folder_pairs(
    run: Path,
) -> tuple[dict[str, list[Path]], list[tuple[str, np.ndarray, list[str]]]]:
    """(each world's memory files in order, [(label, actions, worlds)])."""
    files = group_by_world([run])  # the folder's memory: neither evaluations nor rehearsals
    order = list(files)
    pairs = []
    table = json.loads((run / "table2.json").read_text())
    for label in table["policies"]:
        ev = open_recording(run / f"eval_{label}_{order[0]}.mcap")
        pol = load_policy(run / ev.metadata["policy_file"])
        pairs.append((label, pol.actions, list(order)))
    for p in (f for fs in files.values() for f in fs):
        rec = open_recording(p)
        if rec.phase != "relearning":
            continue
        before = order[: order.index(rec.world)]
        for name in ("q_final.npy", "q_best.npy", "q_policy.npy"):
            q = rec.attachment(name)
            if q is not None and before:
                pairs.append((f"{p.stem}:{name}", greedy_policy(q), before))
    return files, pairs


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("runs", nargs="+", type=Path, help="adapt run folders")
    ap.add_argument("--trials", type=int, default=1000, help="starts of each estimate")
    ap.add_argument("--truth-trials", type=int, default=2000, help="starts of the simulator's")
    ap.add_argument("--json", type=Path, help="write the rows and the summary here")
    args = ap.parse_args(argv)
    rows = []
    build_s = []
    for run in args.runs:
        files, pairs = folder_pairs(run)
        memories = {}
        for w, fs in files.items():
            t0 = time.perf_counter()
            memories[w] = remember(w, fs)
            build_s.append(time.perf_counter() - t0)
            print(f"{run.name} {w}: {len(fs)} files, map {memories[w].world_map.summary()}"
                  f" in {build_s[-1]:.1f} s", flush=True)  # fmt: skip
        truth_cfg = relearn_config(LearnConfig(), args.truth_trials)
        for label, actions, worlds in pairs:
            for w in worlds:
                t0 = time.perf_counter()
                est = memories[w].evaluate(actions, args.trials, seed=1)
                t_est = time.perf_counter() - t0
                true = evaluate(actions, load_world(w), None, truth_cfg).success_rate
                row = {"run": str(run), "policy": label, "world": w, "truth": true,
                       **est.as_dict(), "seconds": round(t_est, 3)}  # fmt: skip
                rows.append(row)
                print(f"  {label:<40} {w}: truth {100 * true:5.1f}  map {100 * est.map:5.1f}"
                      f"  model {100 * est.model.success_rate:5.1f} (unseen {est.model.unseen:.2f})"
                      f"  IS {_pct(est.importance.success_rate)} ({est.importance.matching} eps)",
                      flush=True)  # fmt: skip
    summary = summarize(rows)
    summary["memory_build_seconds_median"] = float(np.median(build_s)) if build_s else None
    print(json.dumps(summary, indent=1))
    if args.json:
        args.json.write_text(json.dumps({"summary": summary, "rows": rows}, indent=1))
    return 0


def _pct(v: float | None) -> str:
    return "  -  " if v is None else f"{100 * v:5.1f}"


def summarize(rows: list[dict]) -> dict:
    """Mean absolute error, bias, worst pairs and ranking agreement per estimator."""
    out: dict = {"pairs": len(rows)}
    for name in ESTIMATORS:
        got = [r for r in rows if r[name] is not None]
        err = np.array([100 * (r[name] - r["truth"]) for r in got])
        agree = total = 0
        groups: dict[tuple, list[dict]] = {}
        for r in got:
            groups.setdefault((r["run"], r["world"]), []).append(r)
        for group in groups.values():
            for a, b in combinations(group, 2):
                if abs(a["truth"] - b["truth"]) < 0.02:  # within the truth's own noise
                    continue
                total += 1
                agree += (a[name] - b[name]) * (a["truth"] - b["truth"]) > 0
        worst = sorted(got, key=lambda r: -abs(r[name] - r["truth"]))[:3]
        out[name] = {
            "pairs": len(got),
            "mae": round(float(np.abs(err).mean()), 2) if len(err) else None,
            "bias": round(float(err.mean()), 2) if len(err) else None,
            "within_3": int(np.sum(np.abs(err) <= 3)),
            "ranked_as_simulator": f"{agree}/{total}",
            "worst": [
                (r["policy"], r["world"], round(100 * r["truth"], 1), round(100 * r[name], 1))
                for r in worst
            ],  # fmt: skip
        }
    return out


if __name__ == "__main__":
    sys.exit(main())
