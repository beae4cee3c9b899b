"""Other worlds for E3 and E4: how P1 fails in them, and whether they can be learned at all.

Table 2's targets ask one policy to keep >= 80 % on every world, but in our E3 and E4
a policy learned from scratch for 20,000 trials keeps only 38.5 % and 42.5 % (the
multi-module baseline, docs/REPRODUCTION.md), and P1 fails there by time-outs, not by
the collisions the method relearns from. This study asks whether other layouts, each one
local change of E2 as the built-in worlds are, would do better on both counts:

(a) every policy given (P1s: learning recordings of E1) applied greedily on each
    candidate's first ``--trials`` evaluation starts: success rate and how the rest
    ended (collisions, time-outs, exits from the field), summed over the policies;
(b) with ``--learn-seeds``, each candidate learned from scratch as ``navlearn train
    --until 0.9`` does (default LearnConfig, at most ``--learn-trials`` trials,
    ``--learn-eval-trials`` evaluation starts every 500 trials): the trials it took and
    its best and last greedy rate.

The built-in worlds are taken as shipped; every other layout keeps E2's field, start strip,
radii and time limit (``candidate_world``).
Reproduce (from the repository root, with the P1s of a table2 sweep; about 12 minutes
on a shared 2-core machine):

    python tools/world_study.py runs/table2-5seeds-fd45874/table2/seed_*/01_learn_E1.mcap \\
        --learn-seeds 0 1
"""

from __future__ import annotations

import argparse
import json
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict
from pathlib import Path
from typing import Any

from navlearn.learn.learner import LearnConfig, evaluate, train
from navlearn.learn.runs import load_policy
from navlearn.sim.noise import resolve_noise
from navlearn.sim.world import BUILTIN_WORLDS, EARLIER_WORLDS, World, load_world, world_from_dict

BUILT_IN = (*BUILTIN_WORLDS[1:], *EARLIER_WORLDS)  # as shipped (navlearn/worlds)
E2_OBSTACLES = [(o.x, o.y) for o in load_world("E2-near").obstacles]  # the layouts' E2

# the other layouts: name -> (target, obstacles, what changes from E2)
LAYOUTS: dict[str, tuple[tuple[float, float], list[tuple[float, float]], str]] = {
    "target-left": ((2.4, 5.3), E2_OBSTACLES, "target 0.6 m left, nothing added"),
    "target-right": ((3.6, 5.3), E2_OBSTACLES, "target 0.6 m right, nothing added"),
    "E3-unguarded": ((2.3, 5.2), E2_OBSTACLES, "E3's target, without its guard"),
    "E3-wall-left": ((2.3, 5.2), [*E2_OBSTACLES, (1.5, 4.2)], "E3's target, obstacle beside it"),
    "E3-flank": ((2.3, 5.2), [*E2_OBSTACLES, (1.7, 4.0)], "E3's target, obstacle left of the way"),
    "E4-wall-right": ((3.8, 5.2), [*E2_OBSTACLES, (4.5, 4.2)], "E4's target, obstacle beside it"),
    "E4-walls": ((3.8, 5.2), [*E2_OBSTACLES, (2.0, 3.8), (4.5, 4.2)], "E4's target, both sides"),
    "flank-left": ((3.0, 5.3), [*E2_OBSTACLES, (2.2, 4.0)], "E2 plus one obstacle on the left"),
    "flank-both": ((3.0, 5.3), [*E2_OBSTACLES, (2.2, 4.0), (3.8, 4.0)], "E2 plus both flanks"),
    "second-closer": ((3.0, 5.3), [(3.0, 3.0), (3.0, 4.6)], "E2's guard 0.3 m nearer the target"),
    # issue 7's calibration under noise: how far the target moves sets how hard it is
    **{
        f"left-{d}": ((3.0 - d, 5.3), E2_OBSTACLES, f"target {d} m left, nothing added")
        for d in (0.3, 0.45, 0.6, 0.8)
    },
    **{
        f"right-{d}": ((3.0 + d, 5.3), E2_OBSTACLES, f"target {d} m right, nothing added")
        for d in (0.3, 0.45, 0.6)
    },
    **{
        f"right-{d}-wall": (
            (3.0 + d, 5.3),
            [*E2_OBSTACLES, (3.0 + d + 0.8, 4.6)],
            f"target {d} m right, an obstacle beside it",
        )
        for d in (0.3, 0.45, 0.6)
    },
    **{
        f"left-0.6-guard-{g}": (
            (2.4, 5.3),
            [*E2_OBSTACLES, (2.4 - g, 4.4)],
            f"target 0.6 m left, a new obstacle {g} m left of its way in",
        )
        for g in (0.5, 0.7, 0.9)
    },
    **{
        f"right-{d}-two": (
            (3.0 + d, 5.3),
            [*E2_OBSTACLES, (3.0 + d + 0.8, 4.6), (1.8, 4.0)],
            f"target {d} m right, two more obstacles",
        )
        for d in (0.15, 0.3)
    },
    "right-0.15": ((3.15, 5.3), E2_OBSTACLES, "target 0.15 m right, nothing added"),
    **{
        f"split-{g}": (
            (3.0, 5.3),
            [(3.0 - g, 3.0), (3.0 + g, 3.0), (3.0, 4.3)],
            f"E2's first obstacle split in two, {g} m either side",
        )
        for g in (0.7, 0.8, 0.9)
    },
    "split-open": ((3.0, 5.3), [(2.4, 3.0), (3.6, 3.0)], "E1's obstacle split in two, no guard"),
    "split-guard-4.0": (
        (3.0, 5.3),
        [(2.4, 3.0), (3.6, 3.0), (3.0, 4.0)],
        "E5 with its guard 0.3 m further from the target",
    ),
    "split-guard-left": (
        (3.0, 5.3),
        [(2.4, 3.0), (3.6, 3.0), (2.6, 4.3)],
        "E5 with its guard 0.4 m to the left",
    ),
    **{
        f"left-{d}-flank": (
            (3.0 - d, 5.3),
            [*E2_OBSTACLES, (3.0 - d - 0.8, 4.6)],
            f"target {d} m left, an obstacle beside it",
        )
        for d in (0.3, 0.45)
    },
    "right-0.15-wall": (
        (3.15, 5.3),
        [*E2_OBSTACLES, (3.95, 4.6)],
        "target 0.15 m right, an obstacle beside it",
    ),
}
# the second calibration (P1s with the contact fix, fa1a5ed): E2's guard moved, and the
# E3 / E4 changes on top of each such E2 ("gx<dx>y<dy>": the guard dx m right, dy m up of
# E2's (3.0, 4.3))
_GUARDS = {"gx0y-0.3": (3.0, 4.0), "gx0.3y0": (3.3, 4.3), "gx-0.3y0": (2.7, 4.3),
           "gx0.4y-0.3": (3.4, 4.0), "gx-0.4y-0.3": (2.6, 4.0), "gx0.2y0": (3.2, 4.3)}  # fmt: skip
for _g, _xy in _GUARDS.items():
    _obs = [(3.0, 3.0), _xy]
    LAYOUTS[f"E2-{_g}"] = ((3.0, 5.3), _obs, f"E2 with its guard at {_xy}")
    for _d in (0.45, 0.6):
        LAYOUTS[f"E3-{_g}-left-{_d}"] = ((3.0 - _d, 5.3), _obs, f"E2-{_g}, target {_d} m left")
        LAYOUTS[f"E4-{_g}-right-{_d}-wall"] = (
            (3.0 + _d, 5.3),
            [*_obs, (3.0 + _d + 0.8, 4.6)],
            f"E2-{_g}, target {_d} m right, an obstacle beside it",
        )
# E4 on the lower guard (3.0, 4.0): the target right, with or without an obstacle beside it
_LOW = [(3.0, 3.0), (3.0, 4.0)]
for _d in (0.45, 0.6, 0.8):
    LAYOUTS[f"E4-gx0y-0.3-right-{_d}"] = (
        (3.0 + _d, 5.3),
        _LOW,
        f"E2-gx0y-0.3, target {_d} m right",
    )
    LAYOUTS[f"E4-gx0y-0.3-right-{_d}-wall-far"] = (
        (3.0 + _d, 5.3),
        [*_LOW, (3.0 + _d + 1.0, 4.4)],
        f"E2-gx0y-0.3, target {_d} m right, an obstacle 1 m beside its way in",
    )
LAYOUTS["E4-gx0y-0.3-wall-right"] = (
    (3.8, 5.2),
    [*_LOW, (4.5, 4.2)],
    "E2-gx0y-0.3, E4-wall-right's target and obstacle",
)
# E5 again (this session): E5 as calibrated fails mostly by time-outs in front of its
# 0.4 m gap, which relearning around the failures cannot mend (docs/REPRODUCTION.md);
# the paper's E5 has |S_r| = 69, so P4 collided there. E1's obstacle split at other
# widths ("split-open-<g>": the halves g m either side of x = 3), or split unevenly
for _g in (0.4, 0.5, 0.7, 0.8, 0.9):
    LAYOUTS[f"split-open-{_g}"] = (
        (3.0, 5.3),
        [(3.0 - _g, 3.0), (3.0 + _g, 3.0)],
        f"E1's obstacle split in two, {_g} m either side, no guard",
    )
for _dx in (-0.3, 0.3):
    LAYOUTS[f"split-open-shift{_dx}"] = (
        (3.0, 5.3),
        [(2.4 + _dx, 3.0), (3.6 + _dx, 3.0)],
        f"split-open moved {_dx} m in x",
    )
LAYOUTS["split-open-staggered"] = (
    (3.0, 5.3),
    [(2.4, 3.0), (3.6, 3.5)],
    "split-open with its right half 0.5 m nearer the target",
)
LAYOUTS["split-open-staggered-left"] = (
    (3.0, 5.3),
    [(2.4, 3.5), (3.6, 3.0)],
    "split-open with its left half 0.5 m nearer the target",
)
CANDIDATES = (*BUILT_IN, *LAYOUTS)


def candidate_world(name: str) -> World:
    """A candidate as a world: a built-in world as it is; a layout with E2's field,
    starts, radii and time limit."""
    if name in BUILT_IN:
        return load_world(name)
    (tx, ty), obstacles, description = LAYOUTS[name]
    d = load_world("E2").to_dict()
    r = d["target"]["radius"]
    d.update(name=name, description=description)
    d["target"] = {"x": tx, "y": ty, "radius": r}
    d["obstacles"] = [{"x": x, "y": y, "radius": r} for x, y in obstacles]
    return world_from_dict(d, f"tools/world_study.py:{name}")


def world_toml(w: World) -> str:
    """A world file (the built-in worlds' format) for ``w``: ``navlearn ... --worlds FILE``."""
    lines = [f'name = "{w.name}"', f'description = "{w.description}"',
             f"time_limit = {w.time_limit!r}", "", "[field]",
             f"width = {w.width!r}", f"height = {w.height!r}", "", "[target]",
             f"x = {w.target.x!r}", f"y = {w.target.y!r}", f"radius = {w.target.radius!r}", "",
             "[start]", f"x = {list(w.start.x)!r}", f"y = {list(w.start.y)!r}",
             f"heading = {list(w.start.heading)!r}"]  # fmt: skip
    for o in w.obstacles:
        lines += ["", "[[obstacles]]", f"x = {o.x!r}", f"y = {o.y!r}", f"radius = {o.radius!r}"]
    return "\n".join(lines) + "\n"


def apply_one(args: tuple[str, str, int, str | None]) -> dict[str, Any]:
    policy, name, trials, noise = args
    p = load_policy(policy)
    config = LearnConfig(noise=resolve_noise(noise))
    r = evaluate(p.actions, candidate_world(name), p.spec, config, trials=trials)
    return {"world": name, "policy": policy, **asdict(r)}


def learn_one(args: tuple[str, int, int, int, str | None]) -> dict[str, Any]:
    name, seed, trials, eval_trials, noise = args
    t0 = time.perf_counter()
    r = train(
        candidate_world(name), seed=seed, trials=trials, until=0.9,
        config=LearnConfig(eval_trials=eval_trials, noise=resolve_noise(noise)),
    )  # fmt: skip
    rates = [c["success_rate"] for c in r.curve]
    return {
        "world": name, "seed": seed, "trials": r.trials, "last": r.greedy_success_rate,
        "best": max(rates, default=0.0), "wall_time": time.perf_counter() - t0,
    }  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("policies", nargs="*", help="P1s: learning recordings (or .npy Q-tables)")
    ap.add_argument("--worlds", default=",".join(CANDIDATES), help="candidates, comma-separated")
    ap.add_argument("--trials", type=int, default=200, help="evaluation starts per policy")
    ap.add_argument("--learn-seeds", type=int, nargs="*", default=[])
    ap.add_argument("--learn-trials", type=int, default=10_000)
    ap.add_argument("--learn-eval-trials", type=int, default=200)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument(
        "--noise", default=None, help="off, default or a file [default: the worlds' own]"
    )
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--write-worlds", type=Path, metavar="DIR",
                    help="write the candidates of --worlds as world files into DIR and stop")  # fmt: skip
    a = ap.parse_args()
    names = a.worlds.split(",")
    unknown = [n for n in names if n not in CANDIDATES]
    if unknown:
        ap.error(f"unknown candidate {unknown[0]!r} (known: {', '.join(CANDIDATES)})")
    if a.write_worlds:
        a.write_worlds.mkdir(parents=True, exist_ok=True)
        for n in names:
            path = a.write_worlds / f"{n}.toml"
            path.write_text(world_toml(candidate_world(n)))
            assert load_world(path).to_dict() == candidate_world(n).to_dict() | {"name": n}
            print(path)
        return
    if not a.policies:
        ap.error("give the policies (P1s) to apply")
    with ProcessPoolExecutor(a.workers) as pool:
        applied = list(
            pool.map(apply_one, [(p, n, a.trials, a.noise) for n in names for p in a.policies])
        )
        learned = list(
            pool.map(
                learn_one,
                [
                    (n, s, a.learn_trials, a.learn_eval_trials, a.noise)
                    for n in names
                    for s in a.learn_seeds
                ],
            )  # fmt: skip
        )
    if a.json:
        print(json.dumps({"applied": applied, "learned": learned}))
        return
    print(f"(a) P1 applied, {a.trials} starts x {len(a.policies)} policies")
    print("| world | P1 mean [%] | per policy [%] | collided / timed out / left the field |")
    print("|---|---:|---|---|")
    for n in names:
        rows = [r for r in applied if r["world"] == n]
        rates = [100 * r["success_rate"] for r in rows]
        fails = [
            sum(r["outcomes"][k] for r in rows) for k in ("COLLIDED", "TIMEOUT", "OUT_OF_FIELD")
        ]
        per = " / ".join(f"{x:.1f}" for x in rates)
        print(f"| {n} | {sum(rates) / len(rates):.1f} | {per} | {' / '.join(map(str, fails))} |")
    if learned:
        print(f"\n(b) learned from scratch, until 90 % or {a.learn_trials} trials")
        print("| world | seed | trials | best [%] | last [%] | wall [s] |")
        print("|---|---:|---:|---:|---:|---:|")
        for r in learned:
            print(f"| {r['world']} | {r['seed']} | {r['trials']} | {100 * r['best']:.1f} | "
                  f"{100 * r['last']:.1f} | {r['wall_time']:.0f} |")  # fmt: skip


if __name__ == "__main__":
    main()
