"""Table 2 of the paper (section 5): the adaptation algorithm over E1..E5, once a seed.

One job a seed, ``DIR/table2/seed_S``, runs ``navlearn.adapt.sequence.adapt`` over the
worlds; the aggregate, in the experiment folder, is ``table2.json``, ``table2.md`` (every
cell's mean ± std over seeds beside the paper's, the spread, whether each relearning
reached its RS_d) and ``table2.png`` (the mean table as a heat map).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any, Unpack

from navlearn.adapt.config import AdaptConfig
from navlearn.adapt.sequence import adapt
from navlearn.experiments.defaults import WORLDS, adapt_configs
from navlearn.experiments.runner import SweepOptions, run_sweep, seed_jobs
from navlearn.experiments.stats import pct, pm, report_head, setting_of, span, stats, table, text
from navlearn.learn.learner import LearnConfig
from navlearn.sim.world import load_world
from navlearn.view.plots import plot_table2

# paper Table 2 (success rates as fractions; |S_r| of the relearned policies)
PAPER_TABLE2: dict[str, Any] = {
    "policies": ["P1", "P2", "P3", "P4", "P5"],
    "worlds": list(WORLDS),
    "success": [
        [0.909, 0.610, 0.482, 0.473, 0.615],
        [0.924, 0.908, 0.452, 0.502, 0.695],
        [0.882, 0.888, 0.933, 0.827, 0.689],
        [0.822, 0.870, 0.932, 0.875, 0.674],
        [0.894, 0.899, 0.898, 0.764, 0.847],
    ],
    "s_r": [None, 61, 75, 44, 69],
}


def table2_job(
    out_dir: Path,
    *,
    seed: int,
    worlds: list[str],
    config: AdaptConfig,
    learn_config: LearnConfig,
    should_stop: Callable[[], bool] | None = None,
) -> dict[str, Any]:
    """One seed of Table 2: the adaptation algorithm over ``worlds`` (navlearn.adapt.sequence)."""
    return adapt(
        worlds,
        out_dir,
        seed=seed,
        config=config,
        learn_config=learn_config,
        should_stop=should_stop,
    )


# what each adaptation step of ``adapt`` reports, kept per seed
_STEP_KEYS = (
    "change_detected",
    "rs_p",
    "rs_c",
    "rs_d",
    "final",
    "trials",
    "s_r_initial",
    "s_r",
    "reached_rs_d",
)


def _in_sequence(names: list[str], sequence: list[str] | None) -> list[str]:
    """World ``names`` in the order of the ``sequence`` that was run (built-in names or
    world files): per-seed tables made before that order was kept had them sorted by
    name, which misplaced world files. ``names`` as they are if a file cannot be read."""
    try:
        order = list(dict.fromkeys(load_world(w).name for w in sequence or []))
    except (ValueError, OSError):
        return names
    return [w for w in order if w in names] + [w for w in names if w not in order]


def aggregate_table2(tables: list[dict[str, Any]], params: dict[str, Any]) -> dict[str, Any]:
    """Mean, std, min and max over seeds of every cell of Table 2, of |S_r|, and RS_d reached."""
    tables = sorted(tables, key=lambda t: t["seed"])
    policies = max((t["policies"] for t in tables), key=len)
    worlds = _in_sequence(max((t["worlds"] for t in tables), key=len), params.get("worlds"))

    def cell(t: dict[str, Any], p: str, w: str) -> float | None:
        if p not in t["policies"] or w not in t["worlds"]:
            return None
        return t["success"][t["policies"].index(p)][t["worlds"].index(w)]

    def step(t: dict[str, Any], i: int) -> dict[str, Any] | None:  # the step that made P_i
        return t["steps"][i - 1] if 0 < i <= len(t["steps"]) else None

    success = [[stats(cell(t, p, w) for t in tables) for w in worlds] for p in policies]
    s_r, adaptation = [], []
    for i, p in enumerate(policies):
        steps = [step(t, i) for t in tables]
        # |S_r| of the seeds that relearned (0 would only say "no relearning")
        s_r.append(
            None if i == 0 else stats(s["s_r"] if s and s.get("relearn") else None for s in steps)
        )
        if i == 0:
            continue
        per_seed = [
            {
                "seed": t["seed"],
                "relearned": bool(s and s.get("relearn")),
                **{k: (s or {}).get(k) for k in _STEP_KEYS},
            }
            for t, s in zip(tables, steps, strict=True)
        ]
        relearned = [x for x in per_seed if x["relearned"]]
        adaptation.append(
            {
                "policy": p,
                "world": worlds[i] if i < len(worlds) else None,
                "seeds": per_seed,
                "changes_detected": sum(bool(x["change_detected"]) for x in per_seed),
                "relearned": len(relearned),
                "reached_rs_d": sum(bool(x["reached_rs_d"]) for x in relearned),
                "rs_c": stats(x["rs_c"] for x in per_seed),
                "rs_d": stats(x["rs_d"] for x in relearned),
                "final": stats(x["final"] for x in relearned),
                "trials": stats(x["trials"] for x in relearned),
            }
        )
    return {
        "experiment": "table2",
        "seeds": [t["seed"] for t in tables],
        "params": {k: v for k, v in params.items() if k != "seed"},
        "policies": policies,
        "worlds": worlds,
        "success": success,
        "s_r": s_r,
        "mean": {
            "policies": policies,
            "worlds": worlds,
            "success": [[c["mean"] for c in row] for row in success],
        },
        "adaptation": adaptation,
        "per_seed": {
            str(t["seed"]): {
                "success": [[cell(t, p, w) for w in worlds] for p in policies],
                "s_r": t["s_r"],
            }
            for t in tables
        },
        "paper": PAPER_TABLE2,
    }


def _paper_cell(p: str, w: str) -> float | None:
    P = PAPER_TABLE2
    if p in P["policies"] and w in P["worlds"]:
        return P["success"][P["policies"].index(p)][P["worlds"].index(w)]
    return None


def table2_markdown(agg: dict[str, Any], command: str = "") -> str:
    """Table 2 beside the paper's: mean ± std over seeds / paper, in percent."""
    pol, wor = agg["policies"], agg["worlds"]
    cfg = agg["params"].get("config", {})
    out = report_head(
        "Table 2: success rate of each policy P_i on every world [%]",
        agg["seeds"],
        ". Each cell: our mean ± sample std over seeds, then the "
        "paper's value after the slash. Parentheses: a world P_i has not seen yet (j > i). "
        "Success rates on the fixed evaluation starts "
        f"({setting_of(cfg, 'evaluation.trials') or '?'} trials per cell).",
        command,
    )
    out += [
        f"Budgets: learning in {wor[0]} until {pct(setting_of(cfg, 'learn.rs'), 0)} % or "
        f"{setting_of(cfg, 'learn.trials')} trials; application under the monitor "
        f"{setting_of(cfg, 'monitor.min_apply')}..{setting_of(cfg, 'monitor.apply_trials')} "
        f"trials; relearning until RS_d (beta {setting_of(cfg, 'relearn.beta')}) or "
        f"{setting_of(cfg, 'relearn.trials')} trials.",
        "",
    ]
    header, align = "policy | # of s in S_r | " + " | ".join(wor), "lr" + "r" * len(wor)
    means = []
    for i, p in enumerate(pol):
        sr = agg["s_r"][i]
        psr = PAPER_TABLE2["s_r"][i] if i < len(PAPER_TABLE2["s_r"]) else None
        sr_txt = "-" if sr is None else f"{pm(sr, 1, 0)} / {psr if psr is not None else '-'}"
        cells = []
        for j, w in enumerate(wor):
            txt = f"{pm(agg['success'][i][j])} / {pct(_paper_cell(p, w))}"
            cells.append(f"({txt})" if j > i else txt)
        means.append([p, sr_txt, *cells])
    out += table(header, align, means)
    out += ["", "Spread over seeds, min–max [%]:", ""]
    spread = (
        [p, "-" if sr is None else span(sr, 1, 0), *(span(c) for c in cells)]
        for p, sr, cells in zip(pol, agg["s_r"], agg["success"], strict=True)
    )
    out += table(header, align, spread)
    n = len(agg["seeds"])
    out += [
        "",
        "Did each relearning reach its RS_d? (RS_d = RS_c + beta (RS_p - RS_c); per seed in "
        "`table2.json` under `adaptation`)",
        "",
    ]
    out += table(
        "policy | world | change detected | relearned | reached RS_d | RS_c [%] | RS_d [%] "
        "| final [%] | relearning trials",
        "llrrrrrrr",
        ([a["policy"], a["world"], f"{a['changes_detected']}/{n}", f"{a['relearned']}/{n}",
          f"{a['reached_rs_d']}/{a['relearned']}", pm(a["rs_c"]), pm(a["rs_d"]), pm(a["final"]),
          pm(a["trials"], 1, 0)] for a in agg["adaptation"]),
    )  # fmt: skip
    return text(out)


def run_table2(
    out_dir: str | Path,
    seeds: Iterable[int],
    *,
    worlds: Sequence[str] = WORLDS,
    config: AdaptConfig | None = None,
    learn_config: LearnConfig | None = None,
    **how: Unpack[SweepOptions],
) -> dict[str, Any]:
    """Table 2 over seeds: per seed ``adapt(worlds, DIR/table2/seed_S, seed=S)``; then
    ``DIR/table2.json``, ``table2.md`` and ``table2.png``. The aggregate. ``how``: where
    the jobs run (:class:`~navlearn.experiments.runner.SweepOptions`)."""
    config, learn_config = adapt_configs(config, learn_config)
    seeds = list(seeds)
    params = {"worlds": list(worlds), "config": config, "learn_config": learn_config}
    jobs = seed_jobs("table2", table2_job, seeds, params)

    def describe(t: dict[str, Any]) -> str:
        last = t["success"][-1] if t["success"] else []
        return (
            f"{t['policies'][-1]} on "
            + "/".join(t["worlds"])
            + ": "
            + "/".join(pct(v, 0) for v in last)
            + " %"
        )

    sweep = run_sweep("table2", jobs, out_dir, describe, **how)
    agg = aggregate_table2(sweep.results, sweep.params)
    sweep.publish("table2", agg, table2_markdown)
    heat = {
        **agg["mean"],
        "s_r": [None if x is None or x["mean"] is None else round(x["mean"]) for x in agg["s_r"]],
        "title": f"Table 2, mean of {len(seeds)} seed(s) [%]",
    }
    plot_table2(heat, sweep.root / "table2.png")
    return agg
