"""Run one relearning of an ``adapt`` (or ``experiment table2``) folder again, with its
own inputs and changed settings: what would this relearning have done with
``--explore-again 10``?

The relearning recording names everything it started from: its source application
(``parent``, in the same folder), its seed and its judges (the first ``navlearn``
metadata record); the folder's ``result.json`` (a table2 job's) has the run's
``AdaptConfig`` and ``LearnConfig``. With no ``--set`` the run repeats the recorded one
to the last digit (the same curve and Q: relearning is deterministic in its seed).

    python tools/relearn_again.py runs/t2-R02/table2/seed_2/10_relearn_E5.mcap \\
        --set explore_again=10 -o runs/again/ea10.mcap

Prints one JSON object: the settings changed, whether RS_d was reached, the rate handed
on, its judges, the trials, the exploration restarts and the last evaluations. With
``--held-out 1,2,3`` the candidate at the end (``q_policy.npy``) is also evaluated on
those evaluation seeds' starts (is a rate at the end the evaluation's luck?).
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
from dataclasses import fields, replace
from pathlib import Path
from typing import Any

from navlearn.adapt.relearn import RelearnConfig, relearn, relearn_config
from navlearn.adapt.sequence import AdaptConfig
from navlearn.errors import RecordingError
from navlearn.learn.learner import LearnConfig, evaluate
from navlearn.learn.qlearning import greedy_policy
from navlearn.replay.reader import open_recording
from navlearn.sim.noise import NoiseSpec
from navlearn.sim.world import load_world


def _configs(job: Path) -> tuple[AdaptConfig, LearnConfig]:
    """The run's AdaptConfig and LearnConfig, from its ``result.json``."""
    params = json.loads((job / "result.json").read_text())["params"]
    a_names = {f.name for f in fields(AdaptConfig)}
    cfg = AdaptConfig(
        **{k: tuple(v) if isinstance(v, list) else v for k, v in params["config"].items()
           if k in a_names}
    )  # fmt: skip
    lc = dict(params["learn_config"])
    lc["noise"] = NoiseSpec.from_dict(lc["noise"]) if lc.get("noise") else None
    l_names = {f.name for f in fields(LearnConfig)}
    return cfg, LearnConfig(**{k: v for k, v in lc.items() if k in l_names})


def _setting(text: str) -> tuple[str, Any]:
    """``name=value`` of a RelearnConfig field, the value as JSON (else a string)."""
    name, sep, value = text.partition("=")
    known = {f.name for f in fields(RelearnConfig)}
    if not sep or name not in known:
        raise argparse.ArgumentTypeError(f"{text!r}: not NAME=VALUE of {', '.join(sorted(known))}")
    try:
        v = json.loads(value)
    except json.JSONDecodeError:
        v = value
    v = tuple(v) if isinstance(v, list) else v
    default = getattr(RelearnConfig, name)
    want = (int, float) if isinstance(default, float) else type(default)
    if default is not None and (
        not isinstance(v, want)
        or isinstance(v, bool) != isinstance(default, bool)
        or (isinstance(v, float) and not math.isfinite(v))
    ):
        raise argparse.ArgumentTypeError(f"{text!r}: {name} must be like {default!r}")
    return name, v


def again(original: Path, out: Path, changes: dict[str, Any], held_out: list[int]) -> dict:
    """Relearn as ``original`` did, with ``changes``; a summary of the result."""
    meta = open_recording(original).metadata  # its inputs, checked as every reader does
    job = original.parent
    cfg, lcfg = _configs(job)
    learn = relearn_config(lcfg, cfg.eval_trials)
    res = relearn(
        job / meta["parent"], out, replace(cfg.relearning(), **changes),
        judges=[(w, float(f)) for w, f in meta.get("judges", [])], seed=int(meta["seed"]),
        learn=learn, force=True, writer="inline",
    )  # fmt: skip
    summary: dict[str, Any] = {
        "changes": changes, "reached_rs_d": res.reached_rs_d, "rs_d": res.rs_d,
        "policy_success_rate": res.policy_success_rate, "judges": res.judges,
        "trials": res.trials, "explore_restarts": res.explore_restarts,
        "last": [(p["trials"], p["success_rate"]) for p in res.curve[-5:]],
    }  # fmt: skip
    if held_out:
        rec = open_recording(out)
        q = rec.attachment("q_policy.npy")
        if q is None:
            raise RecordingError(f"{out}: no q_policy.npy (relearning with values='s_r')")
        actions = greedy_policy(q)
        worlds = [res.world] + [j["world"] for j in res.judges or []]
        summary["held_out"] = {
            w: statistics.mean(
                evaluate(actions, load_world(w), rec.spec(), learn, seed=s).success_rate
                for s in held_out
            )
            for w in worlds
        }
        summary["end_fixed"] = res.final_success_rate
    return summary


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("relearning", type=Path, help="a relearning recording of an adapt folder")
    ap.add_argument("-o", "--output", type=Path, required=True, help="the new recording")
    ap.add_argument("--set", type=_setting, action="append", default=[], metavar="NAME=VALUE",
                    help="a RelearnConfig setting to change (repeatable)")  # fmt: skip
    ap.add_argument("--held-out", default="", help="evaluation seeds for the end candidate")
    a = ap.parse_args(argv)
    if a.output.resolve() == a.relearning.resolve() or a.output.parent.resolve() == (
        a.relearning.parent.resolve()
    ):
        ap.error("--output must lie outside the run folder (no output overwrites an input)")
    try:
        seeds = [int(s) for s in a.held_out.split(",") if s.strip()]
    except ValueError:
        ap.error(f"--held-out: comma-separated integers, not {a.held_out!r}")
    if not (a.relearning.parent / "result.json").is_file():
        ap.error(f"{a.relearning.parent}: no result.json (not a table2 job folder)")
    a.output.parent.mkdir(parents=True, exist_ok=True)
    try:
        print(json.dumps(again(a.relearning, a.output, dict(a.set), seeds)))
    except KeyError as e:
        print(f"error: {a.relearning}: no {e} where its results should have it", file=sys.stderr)
        return 1
    except (RecordingError, OSError, TypeError, ValueError) as e:
        print(f"error: {a.relearning}: {e}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
