"""The figures docs/REPRODUCTION.md quotes for rehearsal (issue 14), over ``adapt``
folders: P5 on every world (mean and sd), the first relearnings that reached RS_d,
every relearning's, and |S_r| per relearned world.

    navlearn adapt --seed S --noise default --values all --confirm 2 --cycles 3 \\
        --reference rs --fallback-on timeout --widen-on collided,timeout --judge-drop 0.05 \\
        --consolidate --rehearse 1 --rehearse-by shortfall -o runs/reh1s-sS   # S = 0..4
    python tools/rehearsal_study.py --summarise runs/reh1s-s0 ... runs/reh1s-s4

This tool first measured rehearsal by patching it, unrecorded, into ``adapt`` (git
b20030c); ``--rehearse`` draws from the same generators and gives the same figures, so
the patches are gone and the runs are the option's.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from pathlib import Path

from navlearn.errors import RecordingError
from navlearn.replay.reader import open_recording


def summarise(dirs: list[Path]) -> str:
    """The figures docs/REPRODUCTION.md quotes, over ``adapt`` output folders."""
    finals, first, every, s_r = [], [0, 0], [0, 0], {}
    lines = []
    for d in dirs:
        t = json.loads((d / "table2.json").read_text())
        p5 = t["success"][-1]
        finals.append(p5)
        seen: set[str] = set()
        for rel in sorted(d.glob("*_relearn_*.mcap")):
            if ".rehearsal" in rel.name:  # a relearning's rehearsal recording, not one
                continue
            r = open_recording(rel).result or {}
            w = r.get("world")
            reached = bool(r.get("reached_rs_d"))
            every[0] += reached
            every[1] += 1
            if w not in seen:
                seen.add(w)
                first[0] += reached
                first[1] += 1
        for step in t["steps"]:
            if step.get("relearn"):  # a world that was relearned
                s_r.setdefault(step["world"], []).append(step["s_r"])
        lines.append(f"seed {t['seed']}: P5 " + " / ".join(f"{100 * v:.1f}" for v in p5))
    cols = list(zip(*finals, strict=True))
    lines.append(
        "mean ± sd: "
        + " / ".join(
            f"{100 * statistics.mean(c):.1f} ± {100 * statistics.stdev(c) if len(c) > 1 else 0:.1f}"
            for c in cols
        )
        + f"; mean {100 * statistics.mean(v for c in cols for v in c):.1f}"
    )
    lines.append(
        f"first relearnings reaching RS_d: {first[0]} of {first[1]}; all: {every[0]} of {every[1]}"
    )
    lines.append(
        "|S_r| per world: "
        + ", ".join(
            f"{w} {statistics.mean(v):.0f} ± {statistics.stdev(v) if len(v) > 1 else 0:.0f} ({len(v)})"
            for w, v in sorted(s_r.items())
        )
    )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--summarise", type=Path, nargs="+", metavar="DIR", required=True,
                    help="adapt folders")  # fmt: skip
    args = ap.parse_args(argv)
    for d in args.summarise:
        if not (d / "table2.json").is_file():
            ap.error(f"{d}: no table2.json (not a finished adapt folder)")
    try:
        print(summarise(args.summarise))
    except (ValueError, KeyError, TypeError, IndexError, RecordingError) as exc:
        ap.error(f"not a folder of adapt's: {exc}")  # a forged or foreign table2.json
    return 0


if __name__ == "__main__":
    sys.exit(main())
