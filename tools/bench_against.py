"""Run a benchmark tool against this tree and an earlier commit, in one run (issue 16).

Both trees run the same tool script (this tree's), as child processes with the tree
first on ``PYTHONPATH``, alternating repeat by repeat so that a loaded machine slows
both alike; the median of each tree's repeats is reported, and the change in percent.
The earlier commit is extracted with ``git archive`` into a temporary folder.

    python tools/bench_against.py --rev 9fa029f --repeats 5 -- \
        tools/bench_env.py --steps 100000 --repeats 1 --json
    python tools/bench_against.py --rev 9fa029f --repeats 5 --key decisions_per_s -- \
        tools/bench_rebuild.py --input REC.mcap --repeats 1 --profile-top 0 --json

``--own-tools``: each tree runs its own copy of the tool script instead (for a change
that moved the modules the tool imports, as issue 15's subpackages did); the tool's
path is then relative to the tree.

``--key`` names the JSON field to compare (dotted for nested keys; the default
compares every number at the top level of the tool's JSON whose name ends in ``_per_s``
or ``ratio_to_cartpole``, in the tool's JSON, nested ones named by their path).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tarfile
import tempfile
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent


def extract(rev: str, into: Path) -> Path:
    """The tree of ``rev`` under ``into``."""
    archive = subprocess.run(
        ["git", "-C", str(ROOT), "archive", "--format=tar", rev],
        check=True,
        capture_output=True,
    ).stdout
    import io

    with tarfile.open(fileobj=io.BytesIO(archive)) as tar:
        tar.extractall(into, filter="data")
    return into


def run_tool(tree: Path, tool: list[str], own: bool = False) -> dict[str, Any]:
    env = {**os.environ, "PYTHONPATH": str(tree), "RERUN_ANALYTICS": "0"}
    script = str(tree / tool[0]) if own else tool[0]
    out = subprocess.run(
        [sys.executable, script, *tool[1:]],
        check=True,
        capture_output=True,
        text=True,
        env=env,
        cwd=ROOT,
    ).stdout
    return json.loads(out[out.index("{") :])


def rates(result: Any, key: str | None, prefix: str = "") -> dict[str, float]:
    """The numbers to compare: ``key``, or every ``*_per_s`` number found."""
    if key is not None:
        v: Any = result
        for part in key.split("."):
            v = v[part]
        return {key: float(v)}
    found: dict[str, float] = {}
    if isinstance(result, dict):
        for k, v in result.items():
            name = f"{prefix}{k}"
            if (
                isinstance(v, int | float)
                and not isinstance(v, bool)
                and k.endswith(("_per_s", "ratio_to_cartpole"))
            ):
                found[name] = float(v)
            elif isinstance(v, dict | list):
                found.update(rates(v, None, name + "."))
    elif isinstance(result, list):
        for i, v in enumerate(result):
            label = v.get("name", v.get("env", i)) if isinstance(v, dict) else i
            found.update(rates(v, None, f"{prefix}{label}."))
    return found


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--rev", required=True, help="the earlier commit")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--key", default=None, help="the JSON field to compare")
    parser.add_argument("--own-tools", action="store_true", help="each tree runs its own tool")
    parser.add_argument("tool", nargs=argparse.REMAINDER, help="-- TOOL.py ARGS")
    args = parser.parse_args(argv)
    tool = args.tool[1:] if args.tool[:1] == ["--"] else args.tool
    if not tool:
        parser.error("give the tool to run after --")
    with tempfile.TemporaryDirectory() as tmp:
        trees = {"before": extract(args.rev, Path(tmp) / "before"), "after": ROOT}
        got: dict[str, list[dict[str, float]]] = {k: [] for k in trees}
        for i in range(args.repeats):
            order = list(trees) if i % 2 == 0 else list(reversed(trees))
            for name in order:
                got[name].append(rates(run_tool(trees[name], tool, args.own_tools), args.key))
    names = sorted(set(got["before"][0]) & set(got["after"][0]))
    report = {"rev": args.rev, "tool": tool, "repeats": args.repeats, "rates": {}}
    for n in names:
        b = statistics.median(r[n] for r in got["before"])
        a = statistics.median(r[n] for r in got["after"])
        report["rates"][n] = {
            "before": b,
            "after": a,
            "change_pct": 100.0 * (a - b) / b,
            "before_all": [r[n] for r in got["before"]],
            "after_all": [r[n] for r in got["after"]],
        }
        print(f"{n}: before {b:,.4g}, after {a:,.4g}, {100.0 * (a - b) / b:+.1f} %")
    print(json.dumps(report))
    return 0


if __name__ == "__main__":
    sys.exit(main())
