"""Rebuild and view timed with whichever navlearn is first on ``PYTHONPATH``, for
``tools/bench_against.py`` across issue 15's move into subpackages (docs/benchmarks.md).

``tools/bench_rebuild.py`` and ``tools/bench_view.py`` import the modules by their paths
of today, so they cannot time a tree from before the move; this script finds
``rebuild_faithful`` and ``view`` under either layout and times only the job itself:

    python tools/bench_against.py --rev a8c7d37 --repeats 5 --key decisions_per_s -- \\
        tools/bench_move.py rebuild REC.mcap
    python tools/bench_against.py --rev a8c7d37 --repeats 3 --key decisions_per_s -- \\
        tools/bench_move.py view REC.mcap

It prints one JSON object: the job, its wall time and decisions per second.
"""

from __future__ import annotations

import argparse
import importlib
import json
import sys
import tempfile
import time
from pathlib import Path
from typing import Any


def _name(*candidates: str) -> Any:
    """The first of ``module:attribute`` candidates that imports."""
    for c in candidates:
        module, attr = c.split(":")
        try:
            return getattr(importlib.import_module(module), attr)
        except ModuleNotFoundError:
            continue
    raise SystemExit(f"none of {candidates} imports")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("job", choices=("rebuild", "view"))
    ap.add_argument("recording", type=Path)
    args = ap.parse_args(argv)
    if args.job == "rebuild":
        rebuild = _name(
            "navlearn.replay.rebuild:rebuild_faithful", "navlearn.rebuild:rebuild_faithful"
        )
        t0 = time.perf_counter()
        res = rebuild([args.recording])
        seconds = time.perf_counter() - t0
        decisions = int(res.files[0]["decisions"]) if "decisions" in res.files[0] else None
        if not res.files[0].get("matches"):
            raise SystemExit("the rebuild did not match q_final.npy")
    else:
        view = _name("navlearn.view.viewer:view", "navlearn.viewer:view")
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            out = view([args.recording], save=Path(tmp) / "out.rrd", spawn=False)
            seconds = time.perf_counter() - t0
        decisions = int(out["decisions"]) if isinstance(out, dict) and "decisions" in out else None
    if decisions is None:  # the recording's own count
        reader = _name("navlearn.replay.reader:open_recording", "navlearn.replay:open_recording")
        decisions = sum(e.steps for e in reader(args.recording).episodes())
    print(json.dumps({"job": args.job, "seconds": seconds, "decisions": decisions,
                      "decisions_per_s": decisions / seconds}))  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
