"""The transfer experiment of the paper (section 5): trials to a rate R in E2, learning
from scratch (case 1) against P1 + relearning (case 2; paper: 5400 against 1900 trials).

One job a seed, ``DIR/transfer/seed_S``: the method (``adapt`` over E1, E2; its RS_d is
R), then learning in E2 from Q = 0 until the same R. The aggregate is
``transfer.json``, ``transfer.md`` (trials of both cases, their ratio, mean and spread)
and ``transfer.png`` (both learning curves of every seed).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any, Unpack

import numpy as np

from navlearn.adapt.config import AdaptConfig
from navlearn.adapt.sequence import adapt, world_slug
from navlearn.experiments.defaults import adapt_configs
from navlearn.experiments.runner import SweepOptions, run_sweep, seed_jobs
from navlearn.experiments.stats import pct, pm, pm_pct, report_head, setting_of, stats, table, text
from navlearn.learn.learner import LearnConfig
from navlearn.learn.runs import record_training
from navlearn.replay.reader import open_recording
from navlearn.sim.world import load_world
from navlearn.view.plots import plot_learning_curves

# paper section 5: trials to converge in E2
PAPER_TRANSFER = {"scratch": 5400, "method": 1900, "ratio": 1900 / 5400}


def transfer_job(
    out_dir: Path,
    *,
    seed: int,
    config: AdaptConfig,
    learn_config: LearnConfig,
    scratch_trials: int,
    eval_every: int,
    worlds: list[str],
    should_stop: Callable[[], bool] | None = None,
) -> dict[str, Any]:
    """One seed: case 2 (the method: P1 from E1, applied in E2, relearned until RS_d) and
    case 1 (learning in E2 from scratch until the same rate R = RS_d); ``worlds`` is the
    pair (E1, E2)."""
    stop = should_stop or (lambda: False)
    method = out_dir / "method"
    first, second = worlds
    table = adapt(
        [first, second],
        method,
        seed=seed,
        config=config,
        learn_config=learn_config,
        should_stop=should_stop,
    )
    if stop():
        return {}
    step = table["steps"][0]
    apply_res = open_recording(method / step["apply"]).result
    p1_on_e2 = table["success"][0][1]  # on the evaluation starts
    relearned = bool(step.get("relearn"))
    base = {
        "seed": seed,
        "rs_p": step.get("rs_p"),
        "rs_c": step["rs_c"],
        "rs_d": step.get("rs_d"),
        "relearned": relearned,
        "worlds": table["worlds"],
        "p1_success": table["success"][0],  # on both worlds' evaluation starts
        "p2_success": table["success"][1],
        "p1_trials": open_recording(method / f"01_learn_{world_slug(first)}.mcap").result["trials"],
        "apply_trials": apply_res["trials"],
    }
    if not relearned:  # no RS_d, so no R: P1 carried over unchanged, case 1 is not run
        why = "no collision, so S_r is empty" if step.get("change_detected") else "no change"
        return {
            **base,
            "target": None,
            "not_relearned": why,
            "scratch": None,
            "method": None,
            "ratio": None,
            "ratio_with_application": None,
        }
    rel = open_recording(method / step["relearn"]).result
    target = step["rs_d"]
    case2 = {
        "trials": step["trials"] if step["reached_rs_d"] else None,
        "trials_run": step["trials"],
        "reached": bool(step["reached_rs_d"]),
        "s_r": step["s_r"],
        "apply_trials": apply_res["trials"],
        "eval_every": rel["curve"][0]["trials"] if rel["curve"] else None,  # the relearning batch
        "curve": [{"trials": 0, "success_rate": p1_on_e2}]
        + [{"trials": c["trials"], "success_rate": c["success_rate"]} for c in rel["curve"]],
    }
    lcfg = replace(learn_config, eval_every=eval_every)
    scratch = record_training(
        second,
        out_dir / f"scratch_{load_world(second).name}.mcap",
        seed=seed,
        trials=scratch_trials,
        until=target,
        config=lcfg,
        force=True,
        should_stop=should_stop,
    )
    if stop() or scratch.interrupted:
        return {}
    rate = scratch.greedy_success_rate
    case1 = {
        "trials": scratch.trials if rate is not None and rate >= target else None,
        "trials_run": scratch.trials,
        "reached": bool(rate is not None and rate >= target),
        "budget": scratch_trials,
        "curve": scratch.curve,
    }
    ratio, ratio_app = transfer_ratios(case1, case2)
    return {
        **base,
        "target": target,
        "not_relearned": None,
        "scratch": case1,
        "method": case2,
        "ratio": ratio,
        "ratio_with_application": ratio_app,
    }


def transfer_ratios(
    scratch: dict[str, Any], method: dict[str, Any]
) -> tuple[float | None, float | None]:
    """Case 2's trials over case 1's, without and with case 2's application trials (None
    unless both cases reached R)."""
    if not scratch["trials"] or method["trials"] is None:
        return None, None
    return (
        method["trials"] / scratch["trials"],
        (method["trials"] + method["apply_trials"]) / scratch["trials"],
    )


def aggregate_transfer(results: list[dict[str, Any]], params: dict[str, Any]) -> dict[str, Any]:
    """Trials of both cases, their ratio per seed, mean and spread. Seeds whose P1 was not
    relearned (no RS_d, so no R) count in no trial figure."""
    rs = sorted(results, key=lambda r: r["seed"])
    ran = [r for r in rs if r["method"] is not None]
    paired = [r for r in ran if r["ratio"] is not None]  # both cases reached R

    def col(case: str, extra: str | None = None) -> list[float | None]:
        return [
            None
            if r[case]["trials"] is None
            else r[case]["trials"] + (r[case][extra] if extra else 0)
            for r in ran
        ]

    m1 = np.mean([r["scratch"]["trials"] for r in paired]) if paired else None
    m2 = np.mean([r["method"]["trials"] for r in paired]) if paired else None
    return {
        "experiment": "transfer",
        "seeds": [r["seed"] for r in rs],
        "params": {k: v for k, v in params.items() if k != "seed"},
        "relearned": len(ran),
        "not_relearned": {str(r["seed"]): r["not_relearned"] for r in rs if r["method"] is None},
        "target": stats(r["target"] for r in rs),
        "scratch_trials": stats(col("scratch")),
        "method_trials": stats(col("method")),
        "method_trials_with_application": stats(col("method", "apply_trials")),
        "scratch_reached": sum(r["scratch"]["reached"] for r in ran),
        "method_reached": sum(r["method"]["reached"] for r in ran),
        "ratio": stats(r["ratio"] for r in rs),
        "ratio_with_application": stats(r["ratio_with_application"] for r in rs),
        # over the seeds where both cases reached R
        "ratio_of_means": None if m1 is None or m2 is None else float(m2 / m1),
        "per_seed": rs,
        "paper": PAPER_TRANSFER,
    }


def _batch(agg: dict[str, Any]) -> str:
    sizes = {r["method"].get("eval_every") for r in agg["per_seed"] if r["method"]}
    return "/".join(str(x) for x in sorted(sizes, key=str)) or "?"


def transfer_markdown(agg: dict[str, Any], command: str = "") -> str:
    """Both cases' trials to R per seed, and their ratio beside the paper's."""
    prm = agg["params"]
    out = report_head(
        "Transfer: trials to a rate R in E2, from scratch (case 1) vs. P1 + relearning (case 2)",
        agg["seeds"],
        ". R is the RS_d the method computes in E2 (RS_c + beta "
        "(RS_p - RS_c)); case 1 learns in E2 from Q = 0 until its greedy rate first reaches "
        f"the same R (evaluated every {prm.get('eval_every')} trials, budget "
        f"{prm.get('scratch_trials')}); case 2 counts the relearning trials (evaluated after "
        f"every relearning batch of {_batch(agg)} trials); P1's own learning in E1 is not "
        "counted. Rates on the fixed evaluation starts.",
        command,
    )
    cfg = prm.get("config", {})
    out += [
        f"Budgets: P1 in E1 until {pct(setting_of(cfg, 'learn.rs'), 0)} % or "
        f"{setting_of(cfg, 'learn.trials')} trials; relearning at most "
        f"{setting_of(cfg, 'relearn.trials')} trials.",
        "",
    ]
    out += table(
        "seed | RS_p [%] | RS_c [%] | R [%] | case 1: trials to R | case 2: relearning "
        "trials | + application trials | ratio case 2 / case 1",
        "r" * 8,
        map(_seed_row, agg["per_seed"]),
    )
    n = agg["relearned"]
    rom = agg["ratio_of_means"]
    out += [
        "",
        "| | ours | paper |",
        "|---|---:|---:|",
        f"| case 1, trials (mean ± std, seeds that reached R: {agg['scratch_reached']}/{n}) | "
        f"{pm(agg['scratch_trials'], 1, 0)} | {PAPER_TRANSFER['scratch']} |",
        f"| case 2, trials (seeds that reached RS_d: {agg['method_reached']}/{n}) | "
        f"{pm(agg['method_trials'], 1, 0)} | {PAPER_TRANSFER['method']} |",
        f"| ratio case 2 / case 1, mean ± std over seeds | {pm_pct(agg['ratio'])} | "
        f"{100 * PAPER_TRANSFER['ratio']:.0f} % |",
        f"| ratio of the mean trials (seeds where both reached R) | "
        f"{'-' if rom is None else f'{100 * rom:.0f} %'} | "
        f"{100 * PAPER_TRANSFER['ratio']:.0f} % |",
        f"| ratio counting case 2's application trials too | "
        f"{pm_pct(agg['ratio_with_application'])} | - |",
    ]
    return text(out)


def _seed_row(r: dict[str, Any]) -> list[Any]:
    """One seed's row of the transfer table."""
    c1, c2 = r["scratch"], r["method"]
    rates = [r["seed"], pct(r["rs_p"]), pct(r["rs_c"])]
    if c2 is None:
        why = f"P1 not relearned ({r['not_relearned']})"
        return [*rates, "-", "not run", why, r["apply_trials"], "-"]
    t1 = str(c1["trials"]) if c1["reached"] else f"> {c1['trials_run']} (not reached)"
    t2 = str(c2["trials"]) if c2["reached"] else f"> {c2['trials_run']} (not reached)"
    ratio = "-" if r["ratio"] is None else f"{100 * r['ratio']:.0f} %"
    return [*rates, pct(r["target"]), t1, t2, c2["apply_trials"], ratio]


def run_transfer(
    out_dir: str | Path,
    seeds: Iterable[int],
    *,
    config: AdaptConfig | None = None,
    learn_config: LearnConfig | None = None,
    scratch_trials: int = 20_000,
    eval_every: int = 100,
    worlds: Sequence[str] = ("E1", "E2"),
    **how: Unpack[SweepOptions],
) -> dict[str, Any]:
    """The transfer experiment over seeds: ``DIR/transfer/seed_S``, then ``transfer.json``,
    ``transfer.md`` and ``transfer.png`` (both learning curves of every seed). ``worlds``:
    the first world (where P1 is learned) and the second (paper: E1, E2). ``how``: where
    the jobs run (:class:`~navlearn.experiments.runner.SweepOptions`)."""
    config, learn_config = adapt_configs(config, learn_config)
    seeds = list(seeds)
    params = {
        "config": config,
        "learn_config": learn_config,
        "scratch_trials": scratch_trials,
        "eval_every": eval_every,
        "worlds": list(worlds),
    }
    jobs = seed_jobs("transfer", transfer_job, seeds, params)

    def describe(r: dict[str, Any]) -> str:
        if r["method"] is None:
            return f"P1 not relearned in {r['worlds'][1]} ({r['not_relearned']})"
        t1 = r["scratch"]["trials"] if r["scratch"]["reached"] else f">{r['scratch']['trials_run']}"
        t2 = r["method"]["trials"] if r["method"]["reached"] else f">{r['method']['trials_run']}"
        ratio = "" if r["ratio"] is None else f" ({100 * r['ratio']:.0f} %)"
        return f"R {pct(r['target'])} %: scratch {t1} trials, method {t2}{ratio}"

    sweep = run_sweep("transfer", jobs, out_dir, describe, **how)
    agg = aggregate_transfer(sweep.results, sweep.params)
    sweep.publish("transfer", agg, transfer_markdown)
    curves: dict[str, list[dict[str, Any]]] = {}
    for r in agg["per_seed"]:
        if r["method"] is None:  # not relearned: no case 1, no relearning curve
            continue
        curves[f"case 1: from scratch in {r['worlds'][1]} (seed {r['seed']})"] = r["scratch"][
            "curve"
        ]
        curves[f"case 2: P1 + relearning (seed {r['seed']})"] = r["method"]["curve"]
    if curves:
        plot_learning_curves(curves, sweep.root / "transfer.png", None)
    return agg
