"""Table 2 on held-out starts: every P_i of a ``table2`` sweep evaluated again on starts
that no learning, relearning or stopping rule has seen.

Every rate inside a run (learning's stop at RS, a relearning's evaluations, its best
candidate, consolidation) and Table 2's cells use the same fixed evaluation starts
(``LearnConfig.eval_seed``), so a policy chosen among candidates by its rate there is
chosen partly for those starts. This tool measures how much: it loads each P_i from the
sweep's ``eval_P<i>_<world>.mcap`` and evaluates it, greedy, on the starts of other
evaluation seeds (500 each by default), in the noise it was evaluated in.

    python tools/heldout.py runs/t2-R02                    # seeds 1, 2, 3: 1,500 starts
    python tools/heldout.py runs/t2-R02 --eval-seeds 7,8 --json

Prints, per policy and world, the mean over the sweep's seeds on the fixed starts (as
``table2.md``) and on the held-out ones, and per seed P_last's rates.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from pathlib import Path
from typing import Any

from navlearn.adapt.relearn import relearn_config
from navlearn.errors import RecordingError
from navlearn.learn.learner import LearnConfig, evaluate
from navlearn.learn.runs import load_policy, recorded_noise
from navlearn.sim.world import load_world


def held_out(run: Path, eval_seeds: list[int], trials: int = 500) -> dict[str, Any]:
    """Each seed's P_i on every world: the sweep's rate and the held-out mean."""
    table = json.loads((run / "table2.json").read_text())
    worlds: list[str] = table["worlds"]
    policies: list[str] = table["policies"]
    seeds: list[int] = table["seeds"]
    per_seed: dict[int, list[list[tuple[float, float]]]] = {}
    for seed in seeds:
        job = run / "table2" / f"seed_{seed}"
        fixed = json.loads((job / "result.json").read_text())["result"]["success"]
        rows = []
        for i, name in enumerate(policies):
            pol = load_policy(job / f"eval_{name}_{worlds[0]}.mcap")
            config = relearn_config(LearnConfig(noise=recorded_noise(pol.metadata)), trials)
            row = []
            for j, w in enumerate(worlds):
                world = load_world(w)
                rates = [
                    evaluate(pol.actions, world, pol.spec, config, seed=s).success_rate
                    for s in eval_seeds
                ]
                row.append((float(fixed[i][j]), statistics.mean(rates)))
            rows.append(row)
        per_seed[seed] = rows
        print(f"seed {seed} done", file=sys.stderr, flush=True)
    mean = [
        [
            tuple(statistics.mean(per_seed[s][i][j][k] for s in seeds) for k in (0, 1))
            for j in range(len(worlds))
        ]
        for i in range(len(policies))
    ]
    return {"worlds": worlds, "policies": policies, "seeds": seeds, "eval_seeds": eval_seeds,
            "trials": trials, "mean": mean, "per_seed": per_seed}  # fmt: skip


def report(r: dict[str, Any]) -> str:
    """Markdown: per policy, fixed / held-out means; per seed, the last policy's."""
    pct = "{:.1f}".format
    head = "| policy | starts | " + " | ".join(r["worlds"]) + " | mean |"
    lines = [head, "|---|---|" + "---:|" * (len(r["worlds"]) + 1)]
    for name, row in zip(r["policies"], r["mean"], strict=True):
        for k, what in ((0, "fixed"), (1, "held-out")):
            vals = [100 * cell[k] for cell in row]
            cells = " | ".join(pct(v) for v in vals)
            lines.append(f"| {name} | {what} | {cells} | {pct(statistics.mean(vals))} |")
    last = r["policies"][-1]
    lines.append("")
    for seed, rows in r["per_seed"].items():
        cells = " / ".join(f"{100 * a:.1f} -> {100 * b:.1f}" for a, b in rows[-1])
        lines.append(f"- seed {seed}, {last} fixed -> held-out: {cells}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run", type=Path, help="a `navlearn experiment table2` output folder")
    ap.add_argument("--eval-seeds", default="1,2,3", help="held-out evaluation seeds")
    ap.add_argument("--trials", type=int, default=500, help="starts per evaluation seed")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    a = ap.parse_args(argv)
    try:
        seeds = [int(s) for s in a.eval_seeds.split(",")]
    except ValueError:
        ap.error(f"--eval-seeds: comma-separated integers, not {a.eval_seeds!r}")
    if not 1 <= a.trials <= 100_000 or any(s < 0 for s in seeds):
        ap.error("--trials must be 1..100000 and --eval-seeds not negative")
    if LearnConfig.eval_seed in seeds:
        ap.error(f"--eval-seeds: {LearnConfig.eval_seed} is the sweep's own, not held out")
    if not (a.run / "table2.json").is_file():
        ap.error(f"{a.run}: no table2.json (not a table2 sweep folder)")
    try:
        r = held_out(a.run, seeds, a.trials)
    except KeyError as e:
        print(f"error: {a.run}: no {e} where its results should have it", file=sys.stderr)
        return 1
    except (RecordingError, OSError, TypeError, ValueError) as e:
        print(f"error: {a.run}: {e}", file=sys.stderr)
        return 1
    print(json.dumps(r) if a.json else report(r))
    return 0


if __name__ == "__main__":
    sys.exit(main())
