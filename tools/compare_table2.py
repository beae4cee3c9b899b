"""Presets side by side (issue 30's table): for each ``experiment table2`` folder, the
final policy's rate on each world (mean +- sd over seeds, and the lowest seed-world),
|S_r| per world, P1 reaching RS, every relearning reaching RS_d, relearnings that hand
on the policy they started from, relearning trials and job time.

    python tools/compare_table2.py paper=runs/t2 oracle=runs/t2-oracle recorded=runs/t2-rec

Every figure is read from the folders' recordings and result files: nothing is run.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from navlearn.adapt.sequence import relearning_world
from navlearn.replay.reader import open_recording

RS = 0.9


def seed_figures(seed_dir: Path) -> dict:
    """What one adapt run folder says: P_last's row, |S_r| and the relearnings."""
    table = json.loads((seed_dir / "table2.json").read_text())
    worlds, last = table["worlds"], table["success"][-1]
    learn = sorted(seed_dir.glob("01_learn_*.mcap"))
    p1_file = open_recording(seed_dir / f"eval_P1_{worlds[0]}.mcap").metadata["policy_file"]
    p1_rate = open_recording(seed_dir / p1_file).result.get("greedy_success_rate")
    relearnings = []
    for path in sorted(seed_dir.glob("*_relearn_*.mcap")):
        if ".rehearsal" in path.name:
            continue
        res = open_recording(path).result
        relearnings.append(
            {"world": relearning_world(path),
             "reached": bool(res.get("reached_rs_d")), "trials": int(res.get("trials") or 0),
             "still": res.get("policy") == "q_initial.npy"}
        )  # fmt: skip
    s_r = {st["world"]: st.get("s_r") for st in table.get("steps", [])}
    job = seed_dir / "result.json"
    wall = json.loads(job.read_text()).get("wall_time") if job.exists() else None
    return {"worlds": worlds, "last": last, "p1": p1_rate, "learnings": len(learn),
            "relearnings": relearnings, "s_r": s_r, "wall": wall}  # fmt: skip


def preset_row(folder: Path) -> dict:
    seeds = sorted(folder.glob("table2/seed_*"), key=lambda p: int(p.name.split("_")[1]))
    figs = [seed_figures(s) for s in seeds if (s / "table2.json").exists()]
    if not figs:
        raise SystemExit(f"{folder}: no finished seed (table2/seed_*/table2.json)")
    worlds = figs[0]["worlds"]
    cells = np.array([[np.nan if v is None else 100 * v for v in f["last"]] for f in figs])
    rel = [r for f in figs for r in f["relearnings"]]
    walls = [f["wall"] for f in figs if f["wall"] is not None]
    return {
        "seeds": len(figs),
        "worlds": worlds,
        "mean": np.nanmean(cells, axis=0).round(1).tolist(),
        "sd": np.nanstd(cells, axis=0, ddof=1).round(1).tolist() if len(figs) > 1 else None,
        "lowest": float(np.nanmin(cells)),
        # over the seeds that relearned the world (a world not relearned has no S_r)
        "s_r": {
            w: float(np.mean([f["s_r"][w] for f in figs if f["s_r"].get(w)] or [0]))
            for w in worlds[1:]
        },
        "p1_reached_rs": sum((f["p1"] or 0) >= RS for f in figs),
        "relearnings": len(rel),
        "reached_rs_d": sum(r["reached"] for r in rel),
        "hands_on_start": sum(r["still"] for r in rel),
        # a world whose relearnings (its cycles) ended at RS_d: one of them reached it
        "worlds_relearned": sum(len({r["world"] for r in f["relearnings"]}) for f in figs),
        "worlds_at_rs_d": sum(
            len({r["world"] for r in f["relearnings"] if r["reached"]}) for f in figs
        ),
        "trials": float(np.mean([sum(r["trials"] for r in f["relearnings"]) for f in figs])),
        "job_time_s": float(np.median(walls)) if walls else None,
        "job_times": len(walls),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("folders", nargs="+", help="LABEL=DIR, an experiment table2 folder each")
    ap.add_argument("--json", action="store_true", help="print the rows as JSON")
    args = ap.parse_args(argv)
    rows = {}
    for item in args.folders:
        label, _, d = item.partition("=")
        rows[label] = preset_row(Path(d or label))
    if args.json:
        print(json.dumps(rows, indent=1))
        return 0
    worlds = next(iter(rows.values()))["worlds"]
    print("| preset | seeds | " + " | ".join(worlds) + f" | lowest | mean S_r {'/'.join(worlds[1:])} "
          "| P1 at RS | relearnings at RS_d | worlds at RS_d | hand on P | trials | job time (median) |")  # fmt: skip
    print("|---|---:|" + "---:|" * (len(worlds) + 8))
    for label, r in rows.items():
        sd = r["sd"] or [0.0] * len(worlds)
        cells = " | ".join(f"{m:.1f} ± {s:.1f}" for m, s in zip(r["mean"], sd, strict=True))
        sr = "/".join(f"{v:.0f}" for v in r["s_r"].values())
        wall = "-" if r["job_time_s"] is None else f"{r['job_time_s'] / 60:.1f} min"
        print(f"| {label} | {r['seeds']} | {cells} | {r['lowest']:.1f} | {sr} | "
              f"{r['p1_reached_rs']}/{r['seeds']} | {r['reached_rs_d']}/{r['relearnings']} | "
              f"{r['worlds_at_rs_d']}/{r['worlds_relearned']} | "
              f"{r['hands_on_start']} | {r['trials']:.0f} | {wall} |")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
