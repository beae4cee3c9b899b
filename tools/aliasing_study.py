"""Where P1 fails in E2, does E1 need the same states? (issue 6: why relearning trades E1 away)

For each seed folder of a ``navlearn experiment table2`` sweep, read from its recordings:

- E1's path: the states of P1's successful greedy episodes in E1, taken from the
  learning recording (``01_learn_E1.mcap``: episodes in which no action was explored,
  i.e. after epsilon reached 0) -- what the robot itself experienced, not the
  evaluation starts;
- S_r of P1's application in E2 (``02_apply_P1_E2.mcap``, k = 3), from collisions only
  (SPEC 4) and from every failure (``--relearn-on collided,timeout,out_of_field``);
- how many S_r states lie on E1's path, and what share of the failures' last k
  decisions were taken there.

With ``--relearn`` it also relearns each seed's application with S_r from every failure
minus E1's path (``relearning.relearn(protect=...)``; ``--protect-share X``: minus the
states more than X of E1's successful episodes pass through; ``--no-protect``: all of it), at
most ``--max-trials``, and reports the policy handed on in E2, the lowest evaluation on
the way, and what that P2 keeps in E1 (500 evaluation starts each).

Reproduce (from the repository root; the counts take seconds, ``--relearn`` about
5 minutes on a shared 2-core machine):

    python tools/aliasing_study.py runs/table2-5seeds-fd45874/table2 --relearn
    python tools/aliasing_study.py runs/table2-5seeds-fd45874/table2 --relearn --no-protect
    python tools/aliasing_study.py runs/table2-5seeds-fd45874/table2 --relearn --protect-share 0.05
"""

from __future__ import annotations

import argparse
import json
import tempfile
from collections import Counter
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

from navlearn.adapt.monitor import collision_states
from navlearn.adapt.relearn import NothingToRelearn, RelearnConfig, relearn
from navlearn.codes import FAILURES, Mode
from navlearn.learn.learner import evaluate
from navlearn.learn.runs import load_policy
from navlearn.replay.reader import open_recording
from navlearn.sim.world import load_world

EVERY_FAILURE = FAILURES


def greedy_success_share(path: Path) -> dict[int, float]:
    """Each state's share of the successful episodes in which no action was explored
    (the states of E1's path, with how many of those episodes pass through them)."""
    counts: Counter[int] = Counter()
    n = 0
    for ep in open_recording(path).episodes():
        if ep.reached and not (ep.modes == Mode.EXPLORE).any():
            n += 1
            counts.update({int(s) for s in ep.states})
    return {s: c / n for s, c in counts.items()}


def tail_share(episodes: list[Any], outcomes: tuple[str, ...], states: set[int], k: int) -> float:
    """The share of the last ``k`` decisions of the ``outcomes`` episodes taken in ``states``."""
    tails = [int(s) for e in episodes if e.outcome in outcomes for s in e.states[-k:]]
    return sum(s in states for s in tails) / len(tails) if tails else float("nan")


def one(args: tuple[Path, bool, int, bool, float]) -> dict[str, Any]:
    folder, do_relearn, max_trials, protect, share = args
    shares = greedy_success_share(folder / "01_learn_E1.mcap")
    path = set(shares)
    kept = {s for s, x in shares.items() if x > share}
    app = folder / "02_apply_P1_E2.mcap"
    episodes = list(open_recording(app).episodes())
    row: dict[str, Any] = {"seed": folder.name, "e1_path": len(path), "protected": len(kept)}
    for name, outcomes in (("collided", ("COLLIDED",)), ("every", EVERY_FAILURE)):
        s_r = set(collision_states(episodes, 3, outcomes))
        row[name] = {
            "s_r": len(s_r),
            "on_e1_path": len(s_r & path),
            "tail_share_on_e1_path": tail_share(episodes, outcomes, path, 3),
        }
    row["rs_c"] = sum(e.reached for e in episodes) / len(episodes)
    if do_relearn:
        with tempfile.TemporaryDirectory() as tmp:
            try:
                r = relearn(
                    app,
                    Path(tmp) / "relearn.mcap",
                    RelearnConfig(max_trials=max_trials, s_r_from=EVERY_FAILURE),
                    protect=kept if protect else (),
                )
            except NothingToRelearn:
                row["relearn"] = None
            else:
                p2 = load_policy(Path(tmp) / "relearn.mcap")
                # the Q the relearning ended with (often not the one handed on): how it fails
                q_end = open_recording(Path(tmp) / "relearn.mcap").attachment("q_final.npy")
                end = evaluate(q_end.argmax(axis=1), load_world("E2"), p2.spec).outcomes
                row["relearn"] = {
                    "s_r_initial": r.s_r_initial, "s_r": r.s_r, "rs_d": r.rs_d,
                    "e2": r.policy_success_rate, "reached_rs_d": r.reached_rs_d,
                    "trials": r.trials, "e1": evaluate(p2.actions, load_world("E1"), p2.spec).success_rate,
                    "e2_lowest": min(c["success_rate"] for c in r.curve),
                    "final_q_in_e2": end,
                }  # fmt: skip
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("sweep", type=Path, help="a table2 sweep's table2/ folder (seed_S/ inside)")
    ap.add_argument("--relearn", action="store_true")
    ap.add_argument("--max-trials", type=int, default=2000)
    ap.add_argument(
        "--protect-share",
        type=float,
        default=0.0,
        metavar="X",
        help="protect only the states more than X of E1's successes pass through",
    )
    ap.add_argument("--no-protect", action="store_true",
                    help="relearn S_r from every failure without leaving E1's path out")  # fmt: skip
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()
    folders = sorted(p for p in a.sweep.glob("seed_*") if (p / "02_apply_P1_E2.mcap").exists())
    if not folders:
        ap.error(f"{a.sweep}: no seed_*/02_apply_P1_E2.mcap inside")
    with ProcessPoolExecutor(a.workers) as pool:
        rows = list(
            pool.map(
                one,
                [(f, a.relearn, a.max_trials, not a.no_protect, a.protect_share) for f in folders],
            )
        )
    if a.json:
        print(json.dumps(rows))
        return
    print("| seed | E1 path | RS_c [%] | S_r collisions (on E1 path) | share of tails | "
          "S_r every failure (on E1 path) | share of tails |")  # fmt: skip
    print("|---|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        c, e = r["collided"], r["every"]
        print(f"| {r['seed']} | {r['e1_path']} | {100 * r['rs_c']:.1f} | {c['s_r']} ({c['on_e1_path']}) | "
              f"{100 * c['tail_share_on_e1_path']:.0f} % | {e['s_r']} ({e['on_e1_path']}) | "
              f"{100 * e['tail_share_on_e1_path']:.0f} % |")  # fmt: skip
    if a.relearn:
        what = "S_r, every failure" if a.no_protect else "S_r off E1's path"
        print(f"\n| seed | {what} (initial -> final) | RS_d [%] | E2 handed on [%] | "
              "lowest E2 evaluation [%] | reached | trials | P2 in E1 [%] | "
              "the last Q in E2: reached / collided / timed out / left |")  # fmt: skip
        print("|---|---:|---:|---:|---:|---|---:|---:|---|")
        for r in rows:
            x = r["relearn"]
            if x is None:
                print(f"| {r['seed']} | 0 (nothing to relearn) | | | | | | | |")
                continue
            end = " / ".join(
                str(x["final_q_in_e2"][k])
                for k in ("REACHED", "COLLIDED", "TIMEOUT", "OUT_OF_FIELD")
            )
            print(f"| {r['seed']} | {x['s_r_initial']} -> {x['s_r']} | {100 * x['rs_d']:.1f} | "
                  f"{100 * x['e2']:.1f} | {100 * x['e2_lowest']:.1f} | {x['reached_rs_d']} | {x['trials']} | "
                  f"{100 * x['e1']:.1f} | {end} |")  # fmt: skip


if __name__ == "__main__":
    main()
