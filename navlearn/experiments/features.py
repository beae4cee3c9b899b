"""Figure 4 of the paper: the state-space selection sweep, every image x range x
direction feature space learned in one world.

One job a space and seed, ``DIR/features/<space>/seed_S``: learning in E1 for a fixed
number of trials with that space (``auto_spec``), its final greedy success rate and its
curve. The aggregate is ``features.json``, ``features.md`` (the spaces ranked, and the
direction, range and image features compared; the paper's finding on theta_min) and
``features.png``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any, Unpack

import numpy as np

from navlearn.experiments.defaults import with_sweep_noise
from navlearn.experiments.runner import Job, SweepOptions, run_sweep
from navlearn.experiments.stats import pct, pm, report_head, span, stats, table, text
from navlearn.learn.learner import LearnConfig, train
from navlearn.learn.runs import record_training
from navlearn.sim.world import load_world
from navlearn.state.quantizer import auto_spec
from navlearn.view.plots import plot_features

# Figure 4's spaces: image feature set x range feature x direction feature (None: no feature)
IMAGE_SETS: tuple[tuple[str, ...], ...] = (("g_x",), ("g_h",), ("g_x", "g_h"))
RANGE_FEATURES: tuple[str | None, ...] = ("d_min", "d_max", "d_mean", "d_diff", None)
DIRECTION_FEATURES: tuple[str | None, ...] = (
    "theta_min",
    "theta_max",
    "theta_mean",
    "theta_diff",
    None,
)


def feature_spaces(
    images: Iterable[tuple[str, ...]] = IMAGE_SETS,
    ranges: Iterable[str | None] = RANGE_FEATURES,
    directions: Iterable[str | None] = DIRECTION_FEATURES,
) -> list[dict[str, Any]]:
    """Figure 4's spaces: every image set x range feature x direction feature (75 in all)."""
    return [
        {"image": list(img), "direction": d, "range": r}
        for img in images
        for r in ranges
        for d in directions
    ]


def space_features(space: dict[str, Any]) -> list[str]:
    """The features of a space, in the default spec's order: image, direction, range."""
    return [*space["image"], *(f for f in (space["direction"], space["range"]) if f)]


def space_name(space: dict[str, Any]) -> str:
    """A folder-safe name: ``g_x+g_h__theta_min__d_none``."""
    return "__".join(
        ["+".join(space["image"]), space["direction"] or "theta_none", space["range"] or "d_none"]
    )


def features_job(
    out_dir: Path,
    *,
    seed: int,
    space: dict[str, Any],
    world: str,
    trials: int,
    max_states: int,
    learn_config: LearnConfig,
    record: bool = True,
    should_stop: Callable[[], bool] | None = None,
) -> dict[str, Any]:
    """Learn in ``world`` for ``trials`` trials with one state space (``auto_spec``); the
    final greedy success rate on the evaluation starts, and the curve."""
    spec = auto_spec(space_features(space), max_states=max_states)
    w = load_world(world)
    # recorded or not, the same learning
    run: dict[str, Any] = {"spec": spec, "config": learn_config, "seed": seed, "trials": trials}
    if record:
        path = out_dir / f"learn_{w.name}.mcap"
        res = record_training(w, path, force=True, should_stop=should_stop, **run)
        curve, done, final = res.curve, res.trials, res.greedy_success_rate
    else:
        tr = train(w, should_stop=should_stop, **run)
        curve, done = tr.curve, tr.trials
        final = None if math.isnan(tr.greedy_success_rate) else tr.greedy_success_rate
    tail = [c["success_rate"] for c in curve[-3:]]
    return {
        "seed": seed,
        "space": space,
        "name": space_name(space),
        "states": spec.n_states,
        "bins": {f.feature: f.bins for f in spec.features},
        "trials": done,
        "final": final,
        "tail_mean": float(np.mean(tail)) if tail else None,
        "curve": curve,
    }


def aggregate_features(results: list[dict[str, Any]], params: dict[str, Any]) -> dict[str, Any]:
    """Rank the spaces by their mean final rate; theta_min spaces against the others."""
    by_space: dict[str, list[dict[str, Any]]] = {}
    for r in sorted(results, key=lambda r: (r["name"], r["seed"])):
        by_space.setdefault(r["name"], []).append(r)
    spaces = []
    for name, rs in by_space.items():
        sp = rs[0]["space"]
        spaces.append(
            {
                "name": name,
                "image": sp["image"],
                "direction": sp["direction"],
                "range": sp["range"],
                "states": rs[0]["states"],
                "bins": rs[0]["bins"],
                "final": stats(r["final"] for r in rs),
                "tail_mean": stats(r["tail_mean"] for r in rs),
                "per_seed": {str(r["seed"]): r["final"] for r in rs},
            }
        )

    def mean(s: dict[str, Any]) -> float:
        return s["final"]["mean"] if s["final"]["mean"] is not None else -1.0

    spaces.sort(key=lambda s: (-mean(s), s["name"]))
    for s in spaces:  # tied spaces share a rank (1, 2, 2, 4): no order among equals
        s["rank"] = 1 + sum(mean(o) > mean(s) for o in spaces)

    def group(key: str, value: Any) -> dict[str, Any]:
        members = [s for s in spaces if s[key] == value]
        return {
            "spaces": len(members),
            "mean": stats(s["final"]["mean"] for s in members)["mean"],
            "best_rank": min((s["rank"] for s in members), default=None),
            "median_rank": float(np.median([s["rank"] for s in members])) if members else None,
        }

    dirs = sorted({s["direction"] for s in spaces}, key=lambda d: DIRECTION_FEATURES.index(d))
    rngs = sorted({s["range"] for s in spaces}, key=lambda d: RANGE_FEATURES.index(d))
    imgs = sorted({tuple(s["image"]) for s in spaces}, key=lambda i: IMAGE_SETS.index(i))
    by_dir = {str(d or "theta_none"): group("direction", d) for d in dirs}
    by_rng = {str(r or "d_none"): group("range", r) for r in rngs}
    by_img = {"+".join(i): group("image", list(i)) for i in imgs}
    tm = [s["final"]["mean"] for s in spaces if s["direction"] == "theta_min"]
    other = [s["final"]["mean"] for s in spaces if s["direction"] != "theta_min"]
    n_tm = len(tm)

    def gmean(d: str) -> float:
        return by_dir[d]["mean"] if by_dir[d]["mean"] is not None else -1.0

    best_dirs = [d for d in by_dir if gmean(d) == max(map(gmean, by_dir))]  # ties: all
    top = [s for s in spaces if s["rank"] == 1]
    return {
        "experiment": "features",
        "seeds": sorted({r["seed"] for r in results}),
        "params": {k: v for k, v in params.items() if k not in ("seed", "space")},
        "spaces": spaces,
        "by_direction": by_dir,
        "by_range": by_rng,
        "by_image": by_img,
        "theta_min": {
            "mean": float(np.mean(tm)) if tm else None,
            "others_mean": float(np.mean(other)) if other else None,
            "best_direction_features": best_dirs,
            "theta_min_best_direction": best_dirs == ["theta_min"],
            # every space tied for rank 1 holds theta_min
            "top_space_has_theta_min": bool(top)
            and all(s["direction"] == "theta_min" for s in top),
            # of the spaces ranked within the top n (n = the number of theta_min spaces)
            "in_top_n": sum(s["direction"] == "theta_min" and s["rank"] <= n_tm for s in spaces),
            "n": n_tm,
        },
    }


def _space_label(s: dict[str, Any]) -> str:
    return "{" + ", ".join(s["image"]) + "}"


def features_markdown(agg: dict[str, Any], command: str = "") -> str:
    """The spaces ranked by their final rate, and each direction, range and image feature
    over the spaces that hold it."""
    prm = agg["params"]
    tm = agg["theta_min"]
    out = report_head(
        "Figure 4: success rate of each state space",
        agg["seeds"],
        f"; every space learned in {prm.get('world')} for "
        f"{prm.get('trials')} trials with the same learner settings, quantised with "
        f"`auto_spec(features, max_states={prm.get('max_states')})`; final greedy success "
        f"rate on the fixed evaluation starts "
        f"({prm.get('learn_config', {}).get('eval_trials')} trials), mean ± sample std over "
        'seeds; "last 3" is the mean of the last three evaluations '
        f"(every {prm.get('learn_config', {}).get('eval_every')} trials), which wobbles less.",
        command,
    )
    if tm["mean"] is not None:
        out += [
            f"**Finding.** Spaces with theta_min: mean {pct(tm['mean'])} % against "
            f"{pct(tm['others_mean'])} % for the others; the best direction feature on average "
            f"is {' = '.join(tm['best_direction_features'])}; {tm['in_top_n']} of the "
            f"{tm['n']} theta_min spaces rank within the top {tm['n']}; "
            f"the top-ranked space{'' if tm['top_space_has_theta_min'] else ' does not'} "
            f"hold{'s' if tm['top_space_has_theta_min'] else ''} theta_min. Paper: "
            '"feature vectors including theta_min show high success rates regardless of the '
            'range features".',
            "",
        ]
    out += table(
        "direction feature | spaces | mean final [%] | best rank | median rank",
        "lrrrr",
        (
            [d, g["spaces"], pct(g["mean"]), g["best_rank"], g["median_rank"]]
            for d, g in agg["by_direction"].items()
        ),
    )
    for key, what in (("by_range", "range feature"), ("by_image", "image features")):
        out.append("")
        out += table(
            f"{what} | spaces | mean final [%] | best rank",
            "lrrr",
            ([d, g["spaces"], pct(g["mean"]), g["best_rank"]] for d, g in agg[key].items()),
        )
    out.append("")
    out += table(
        "rank | image | direction | range | states | final [%] | min–max | last 3 [%]",
        "rlllrrrr",
        (
            [s["rank"], _space_label(s), s["direction"] or "theta_none", s["range"] or "d_none",
             s["states"], pm(s["final"]), span(s["final"]), pm(s["tail_mean"])]
            for s in agg["spaces"]
        ),
    )  # fmt: skip
    return text(out)


def run_features(
    out_dir: str | Path,
    seeds: Iterable[int],
    *,
    spaces: Sequence[dict[str, Any]] | None = None,
    world: str = "E1",
    trials: int = 5000,
    max_states: int = 3060,
    learn_config: LearnConfig | None = None,
    record: bool = True,
    **how: Unpack[SweepOptions],
) -> dict[str, Any]:
    """Figure 4 over seeds: ``DIR/features/<space>/seed_S`` for every space (default all
    75), then ``features.json``, ``features.md`` and ``features.png``. ``record``: record
    the learning runs; ``how``: where the jobs run
    (:class:`~navlearn.experiments.runner.SweepOptions`)."""
    learn_config = with_sweep_noise(learn_config or LearnConfig())
    spaces = list(spaces) if spaces is not None else feature_spaces()
    for sp in spaces:
        auto_spec(space_features(sp), max_states=max_states)  # a bad space fails before any work
    seeds = list(seeds)
    jobs = [
        Job(
            f"features/{space_name(sp)}/seed_{s}",
            features_job,
            {
                "seed": s,
                "space": sp,
                "world": world,
                "trials": trials,
                "max_states": max_states,
                "learn_config": learn_config,
            },
            {"record": record},
        )
        for sp in spaces
        for s in seeds
    ]

    def describe(r: dict[str, Any]) -> str:
        return f"{r['states']} states, final {pct(r['final'])} %"

    sweep = run_sweep("features", jobs, out_dir, describe, **how)
    agg = aggregate_features(sweep.results, sweep.params)
    sweep.publish("features", agg, features_markdown)
    plot_features(agg, sweep.root / "features.png")
    return agg
