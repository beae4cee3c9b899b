"""What the boundary checks of issue 16 cost a rebuild, in one process (docs/benchmarks.md).

A whole-machine benchmark run against an earlier commit (``tools/bench_against.py``)
swings by tens of percent between repeats on a shared 2-core machine, far more than
the 3 % to be shown. The checks live in the reader (``navlearn.replay.reader``), so this
loads the earlier commit's ``replay.py`` beside this one, in the same process pinned to
one CPU, and times both readers listing every episode of one recording, interleaved
repeat by repeat; then the faithful rebuild with this reader, so the reader's change
can be put against the rebuild's whole time.

    mkdir -p base && git archive REV navlearn/replay/reader.py | tar -x -C base
    python tools/bench_validation.py RECORDING.mcap base/navlearn/replay/reader.py

It prints one JSON object: the two listings' times, their change, and the rebuild's.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import statistics
import sys
import time

import navlearn.replay.reader as new
from navlearn.replay.rebuild import rebuild_faithful


def load(path: str):
    spec = importlib.util.spec_from_file_location("navlearn_replay_before", path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # dataclasses look their module up
    spec.loader.exec_module(mod)
    return mod


def list_episodes(mod, path: str) -> tuple[float, int]:
    t = time.perf_counter()
    n = sum(e.steps for e in mod.open_recording(path).episodes())
    return time.perf_counter() - t, n


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=__doc__.split("\n\n", 1)[1],
    )
    ap.add_argument("recording", help="the recording whose episodes both readers list")
    ap.add_argument("old_reader", help="the earlier commit's reader.py (or replay.py)")
    ap.add_argument(
        "repeats", nargs="?", type=int, default=7, help="interleaved repeats (default 7)"
    )
    args = ap.parse_args(argv)
    if args.repeats < 1:
        ap.error("repeats must be at least 1")
    rec, old_path, repeats = args.recording, args.old_reader, args.repeats
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
    old = load(old_path)
    times = {"before": [], "after": []}
    list_episodes(old, rec), list_episodes(new, rec)  # warm the page cache
    for i in range(repeats):
        for name, mod in (("before", old), ("after", new))[:: 1 if i % 2 == 0 else -1]:
            sec, n = list_episodes(mod, rec)
            times[name].append(sec)
    rb = []
    for _ in range(3):
        t = time.perf_counter()
        r = rebuild_faithful([rec])
        rb.append(time.perf_counter() - t)
    b, a, whole = statistics.median(times["before"]), statistics.median(times["after"]), min(rb)
    out = {
        "decisions": n,
        "episodes_listing_s": {"before": b, "after": a, "all": times},
        "listing_change_pct": 100 * (a - b) / b,
        "rebuild_s": whole,
        "rebuild_decisions_per_s": n / whole,
        "rebuild_change_pct": 100 * (a - b) / (whole - (a - b)),
        "matches": r.matches,
    }
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
