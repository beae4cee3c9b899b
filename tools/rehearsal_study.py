"""Does rehearsing the earlier worlds during a relearning end the conflicts that
``--consolidate`` cannot resolve? (issue 14's next change; docs/REPRODUCTION.md)

The study that measured rehearsal before it became ``--rehearse N --rehearse-by`` of
``adapt`` and ``experiment table2`` (which record the rehearsal episodes, so that
``rebuild`` replays them; the option draws from the same generators and gives the same
figures). It runs a navlearn command in this process with two patches. Every
relearning's trials are the method's, in the new world and recorded; with ``--rehearse
R``, each of them is preceded by R episodes in the relearning's judge worlds (the earlier
worlds of the sequence, round-robin), learned by the same agent (the same restricted
update: only S_r's greedy actions change) and not recorded; ``--by shortfall`` picks the
judge world in proportion to how far it fell below its floor at the last evaluation.
So the relearning learns actions for S_r that serve every world it has met, instead of
choosing them in the new world and giving some back afterwards (``--consolidate``).

What it keeps of the paper: S_r (collision-adjacent states), the monitor, RS_d, the
restricted Q-learning. What it changes: the relearning has experience of the earlier
worlds, as a simulated robot (or one with recorded episodes to replay) can have and the
paper's robot did not. Because the rehearsal episodes are not recorded, ``navlearn
rebuild`` does not reproduce these relearnings' Q: a study's outputs, not recordings to
keep.

    python tools/rehearsal_study.py --rehearse 1 -- experiment table2 --seeds 1 \\
        --values all --confirm 2 --cycles 3 --reference rs --fallback-on timeout \\
        --widen-on collided,timeout --judge-drop 0.05 -o runs/rehearse1
    python tools/rehearsal_study.py --rehearse 1 -- adapt --seed 4 --noise default \\
        --values all --confirm 2 --cycles 3 --reference rs --fallback-on timeout \\
        --widen-on collided,timeout --judge-drop 0.05 -o runs/rehearse1-seed4

Everything after ``--`` is a ``navlearn`` command line, run in this process (an
``experiment`` gets ``--workers 1``: the patches live in this process).
``--summarise DIR ...`` prints, over ``adapt`` folders, P5 on every world (mean and sd),
the first relearnings that reached RS_d, every relearning's, and |S_r| per world.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import numpy as np

from navlearn.adapt import relearn as relearn_module
from navlearn.adapt import sequence as sequence_module
from navlearn.learn.learner import make_env
from navlearn.learn.loop import free_start
from navlearn.sim.world import load_world

_real_relearn = relearn_module.relearn
_real_run_episode = relearn_module.run_episode
_real_evaluate = relearn_module.evaluate
_state: dict[str, Any] = {
    "rehearse": 0, "by": "turns", "envs": [], "turn": 0, "rng": None, "episodes": 0,
    "floors": {}, "rates": {},
}  # fmt: skip


def _evaluate(policy: Any, world: Any, *a: Any, **kw: Any) -> Any:
    """relearn's evaluate(), remembering each world's last rate (for ``--by shortfall``)."""
    res = _real_evaluate(policy, world, *a, **kw)
    _state["rates"][world.name] = res.success_rate
    return res


def _relearn(source: Any, out: Any, config: Any = None, **kw: Any) -> Any:
    """relearn() with its judge worlds' envs made ready for the rehearsal episodes."""
    judges = kw.get("judges") or ()
    learn = kw.get("learn") or relearn_module.relearn_config()
    spec = relearn_module.load_policy(source).spec
    worlds = [load_world(w) if isinstance(w, str | Path) else w for w, _ in judges]
    envs = [(w, make_env(w, spec, learn)) for w in worlds]
    _state.update(
        envs=envs, turn=0, episodes=0, rng=np.random.default_rng(int(kw.get("seed") or 0) + 7),
        floors={w.name: float(f) for w, (_, f) in zip(worlds, judges, strict=True)}, rates={},
    )  # fmt: skip
    try:
        res = _real_relearn(source, out, config, **kw)
    finally:
        for _, env in envs:
            env.close()
        _state["envs"] = []
    print(f"  [rehearsal: {_state['episodes']} episodes in {len(envs)} judge worlds]", flush=True)
    return res


def _next_world(envs: list[tuple[Any, Any]]) -> int:
    """Round-robin (``--by turns``), or in proportion to each judge world's shortfall
    below its floor at the last evaluation (``--by shortfall``; round-robin when none
    falls short)."""
    floors, rates = _state["floors"], _state["rates"]
    short = [max(floors[w.name] - rates.get(w.name, floors[w.name]), 0.0) for w, _ in envs]
    if _state["by"] == "shortfall" and sum(short) > 0:
        return int(_state["rng"].choice(len(envs), p=np.array(short) / sum(short)))
    _state["turn"] += 1
    return (_state["turn"] - 1) % len(envs)


def _run_episode(env: Any, agent: Any, pose: Any, seed: int = 0, recorder: Any = None) -> Any:
    """The relearning's episode, after ``--rehearse`` episodes in the judge worlds."""
    envs = _state["envs"]
    if envs and _state["rehearse"]:
        rng = _state["rng"]
        for _ in range(_state["rehearse"]):
            w, jenv = envs[_next_world(envs)]
            _real_run_episode(jenv, agent, free_start(w, rng), int(rng.integers(2**63)), None)
            _state["episodes"] += 1
    return _real_run_episode(env, agent, pose, seed, recorder)


def summarise(dirs: list[Path]) -> str:
    """The figures docs/REPRODUCTION.md quotes, over ``adapt`` output folders."""
    import json
    import statistics

    from navlearn.replay.reader import open_recording

    finals, first, every, s_r = [], [0, 0], [0, 0], {}
    lines = []
    for d in dirs:
        t = json.loads((d / "table2.json").read_text())
        p5 = t["success"][-1]
        finals.append(p5)
        seen: set[str] = set()
        for rel in sorted(d.glob("*_relearn_*.mcap")):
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
    argv = sys.argv[1:] if argv is None else argv
    own, rest = (
        (argv[: argv.index("--")], argv[argv.index("--") + 1 :]) if "--" in argv else (argv, [])
    )
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rehearse", type=int, default=1, help="judge-world episodes per trial")
    ap.add_argument(
        "--by", choices=("turns", "shortfall"), default="turns", help="which judge world next"
    )
    ap.add_argument("--summarise", type=Path, nargs="+", metavar="DIR", help="adapt folders")
    args = ap.parse_args(own)
    if args.summarise:
        print(summarise(args.summarise))
        return 0
    if args.rehearse < 0:
        ap.error("--rehearse must not be negative")
    _state["rehearse"], _state["by"] = args.rehearse, args.by
    relearn_module.run_episode = _run_episode
    relearn_module.evaluate = _evaluate
    sequence_module.relearn = _relearn
    from navlearn.cli.app import main as cli

    if not rest:
        ap.error("give the navlearn command line after --")
    sys.argv = ["navlearn", *rest, *(["--workers", "1"] if rest[0] == "experiment" else [])]
    cli()
    return 0


if __name__ == "__main__":
    sys.exit(main())
