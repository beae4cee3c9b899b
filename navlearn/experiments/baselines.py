"""The baselines the method is compared with: naive transfer (plain Q-learning from the
previous policy in each new world) and one policy per world (multi-module).

One job a seed, ``DIR/baselines/seed_S``, learns both baselines over the worlds and
evaluates every policy on every world. The aggregate is ``baselines.json`` and
``baselines.md``: what each approach keeps of earlier worlds, and its memory. A table2
folder and a baselines folder may be one: the report then sets the method's final
policy (Table 2's last row, the same seeds) beside them.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any, Unpack

from navlearn.adapt.config import AdaptConfig
from navlearn.adapt.relearn import RELEARN_CONFIG
from navlearn.adapt.sequence import record_evaluation
from navlearn.experiments.defaults import WORLDS, adapt_configs
from navlearn.experiments.runner import (
    RESULT,
    JobInterrupted,
    SweepOptions,
    read_result,
    run_sweep,
    seed_jobs,
)
from navlearn.experiments.stats import pct, pm, report_head, setting_of, stats, table, text
from navlearn.learn.learner import LearnConfig, evaluate
from navlearn.learn.runs import load_policy, record_training
from navlearn.sim.world import load_world


def baselines_job(
    out_dir: Path,
    *,
    seed: int,
    worlds: list[str],
    config: AdaptConfig,
    learn_config: LearnConfig,
    naive_config: LearnConfig,
    record: bool = True,
    should_stop: Callable[[], bool] | None = None,
) -> dict[str, Any]:
    """One seed of both baselines over ``worlds``, each policy evaluated on every world.

    Naive transfer: N1 is learned in the first world (as ``adapt`` learns P1, so with the
    same seed N1 is P1), then N_i is unrestricted Q-learning from N_{i-1} in world i until
    RS or the relearning budget.
    One policy per world: M_w learned from scratch in world w until RS or the learning
    budget (M of the first world is N1).
    """
    stop = should_stop or (lambda: False)
    loaded = [load_world(w) for w in worlds]
    names = [w.name for w in loaded]

    def learn(i: int, label: str, file: str, **kw: Any) -> dict[str, Any]:
        res = record_training(loaded[i], out_dir / file, force=True, should_stop=should_stop, **kw)
        if stop() or res.interrupted:
            raise JobInterrupted(file)
        return {
            "label": label,
            "world": names[i],
            "file": file,
            "trials": res.trials,
            "rate": res.greedy_success_rate,
        }

    # learning from scratch exactly as adapt learns P1 (the same floor under RS's stop)
    floor = config.learn.min_trials
    errors: dict[str, str] = {}  # policies that could not be made (reported, not retried)
    scratch = {
        "trials": config.learn.trials,
        "until": config.learn.rs,
        "config": learn_config,
        "min_trials": learn_config.epsilon_decay_trials if floor is None else floor,
    }
    naive = [learn(0, "N1", f"learn_{names[0]}.mcap", seed=seed, **scratch)]
    modules = [{**naive[0], "label": f"M_{names[0]}"}]
    for i in range(1, len(worlds)):
        naive.append(
            learn(
                i,
                f"N{i + 1}",
                f"naive_N{i + 1}_{names[i]}.mcap",
                seed=seed + 101 + i,
                trials=config.relearn.trials,
                until=config.learn.rs,
                config=naive_config,
                init=out_dir / naive[-1]["file"],
            )
        )
        label = f"M_{names[i]}"
        try:
            modules.append(learn(i, label, f"module_{names[i]}.mcap", seed=seed, **scratch))
        except RuntimeError as exc:  # a world the learner cannot even start in: kept, reported
            errors[label] = f"{type(exc).__name__}: {exc}"
            modules.append(
                {
                    "label": label,
                    "world": names[i],
                    "file": None,
                    "trials": None,
                    "rate": None,
                    "error": errors[label],
                }
            )
    rates: dict[tuple[str, int], float] = {}  # N1 and M of the first world are one file

    def success(p: dict[str, Any], j: int) -> float | None:
        if p["file"] is None:
            return None
        if (p["file"], j) not in rates:
            if record:
                r = record_evaluation(
                    loaded[j],
                    out_dir / p["file"],
                    out_dir / f"eval_{p['label']}_{names[j]}.mcap",
                    p["label"],
                    config.evaluation.trials,
                    learn_config,
                )
                rates[(p["file"], j)] = r.success_rate
            else:
                pol = load_policy(out_dir / p["file"])
                ev = evaluate(
                    pol.actions, loaded[j], pol.spec, learn_config, config.evaluation.trials
                )
                rates[(p["file"], j)] = ev.success_rate
            if stop():
                raise JobInterrupted(p["file"])
        return rates[(p["file"], j)]

    for p in naive + modules:
        p["success"] = [success(p, j) for j in range(len(worlds))]
    return {
        "seed": seed,
        "worlds": names,
        "naive": naive,
        "modules": modules,
        "q_table_bytes": int(load_policy(out_dir / naive[0]["file"]).q.nbytes),
        "errors": errors,
    }


def _total(values: Iterable[int | None]) -> int | None:
    """The sum, or None when a part is missing."""
    vs = list(values)
    known = [v for v in vs if v is not None]
    return None if len(known) < len(vs) else sum(known)


def _last_row_cell(table: dict[str, Any], world: str, j: int) -> float | None:
    """The last policy's rate on ``world`` in a Table 2 (by name; by position if the
    table does not name it)."""
    names = table["worlds"]
    return table["success"][-1][names.index(world) if world in names else j]


def aggregate_baselines(
    results: list[dict[str, Any]],
    params: dict[str, Any],
    method: list[dict[str, Any]] | None = None,
) -> dict[str, Any]:
    """Success of each final policy on every world, and memory, for the method (from the
    table2 results of the same seeds, when given) and both baselines."""
    rs = sorted(results, key=lambda r: r["seed"])
    worlds = rs[0]["worlds"]
    n = len(worlds)

    def matrix(group: str) -> list[list[dict[str, Any]]]:
        return [[stats(r[group][i]["success"][j] for r in rs) for j in range(n)] for i in range(n)]

    q = rs[0]["q_table_bytes"]
    systems: dict[str, dict[str, Any]] = {}
    if method:
        ms = sorted(method, key=lambda t: t["seed"])
        systems["method"] = {
            "final": [stats(_last_row_cell(t, worlds[j], j) for t in ms) for j in range(n)],
            "tables": 1,
            "q_bytes": q,
            "trials": None,
            "note": "P_n of the table2 experiment, same seeds",
        }
    systems["naive"] = {
        "final": [stats(r["naive"][-1]["success"][j] for r in rs) for j in range(n)],
        "tables": 1,
        "q_bytes": q,
        "trials": stats(_total(p["trials"] for p in r["naive"]) for r in rs),
        "note": f"N{n}: Q-learning from the previous policy in each new world",
    }
    systems["multi-module"] = {
        "final": [stats(r["modules"][j]["success"][j] for r in rs) for j in range(n)],
        "tables": n,
        "q_bytes": n * q,
        "trials": stats(_total(p["trials"] for p in r["modules"]) for r in rs),
        "note": "the module of each world on its own world (the world is assumed known)",
    }
    return {
        "experiment": "baselines",
        "seeds": [r["seed"] for r in rs],
        "params": {k: v for k, v in params.items() if k != "seed"},
        "worlds": worlds,
        "naive": {
            "policies": [p["label"] for p in rs[0]["naive"]],
            "success": matrix("naive"),
            "trials": [stats(r["naive"][i]["trials"] for r in rs) for i in range(n)],
            "rate": [stats(r["naive"][i]["rate"] for r in rs) for i in range(n)],
        },
        "modules": {
            "policies": [p["label"] for p in rs[0]["modules"]],
            "success": matrix("modules"),
            "trials": [stats(r["modules"][i]["trials"] for r in rs) for i in range(n)],
            "rate": [stats(r["modules"][i]["rate"] for r in rs) for i in range(n)],
        },
        "systems": systems,
        "method_included": bool(method),
        "errors": {str(r["seed"]): r["errors"] for r in rs if r.get("errors")},
        "per_seed": rs,
    }


def baselines_markdown(agg: dict[str, Any], command: str = "") -> str:
    """Each approach's final policy on every world, with its memory; then every policy of
    both baselines on every world."""
    wor = agg["worlds"]
    prm = agg["params"]
    cfg = prm.get("config", {})
    out = report_head(
        "Baselines: what each approach keeps of earlier worlds, and its memory",
        agg["seeds"],
        "; success rates [%] on the fixed evaluation starts "
        f"({setting_of(cfg, 'evaluation.trials')} trials per cell), mean ± sample std over seeds.",
        command,
    )
    out += [
        f"Budgets: learning from scratch until {pct(setting_of(cfg, 'learn.rs'), 0)} % or "
        f"{setting_of(cfg, 'learn.trials')} trials; naive transfer until {pct(setting_of(cfg, 'learn.rs'), 0)} % or "
        f"{setting_of(cfg, 'relearn.trials')} trials per world, with the relearning's exploration "
        "(no start curriculum, epsilon "
        f"{prm.get('naive_config', {}).get('epsilon_start')} -> "
        f"{prm.get('naive_config', {}).get('epsilon_end')}) but no restriction to S_r and S_u.",
        "",
        "## The final policy of each approach on every world",
        "",
    ]
    out += table(
        "approach | Q-tables kept | memory [bytes] | learning trials | " + " | ".join(wor),
        "lrrr" + "r" * len(wor),
        (
            [name, s["tables"], f"{s['q_bytes']:,}",
             "see table2" if s["trials"] is None else pm(s["trials"], 1, 0),
             *(pm(c) for c in s["final"])]
            for name, s in agg["systems"].items()
        ),
    )  # fmt: skip
    out.append("")
    for name, s in agg["systems"].items():
        out.append(f"- {name}: {s['note']}.")
    for seed, errs in agg.get("errors", {}).items():
        for label, msg in errs.items():
            out.append(
                f"- **{label} could not be learned** (seed {seed}): {msg}. To redo it, "
                f"delete baselines/seed_{seed} and run this command again."
            )
    if not agg["method_included"]:
        out += [
            "",
            "The method's row is missing: run `navlearn experiment table2` with the same -o "
            "and --seeds, then this command again.",
        ]
    for key, title in (("naive", "Naive transfer"), ("modules", "One policy per world")):
        g = agg[key]
        out += ["", f"## {title}: every policy on every world", ""]
        rows = []
        for i, p in enumerate(g["policies"]):
            cells = [pm(g["success"][i][j]) for j in range(len(wor))]
            if key == "naive":
                cells = [f"({c})" if j > i else c for j, c in enumerate(cells)]
            rows.append([p, wor[i], pm(g["trials"][i], 1, 0), *cells])
        out += table(
            "policy | learned in | trials | " + " | ".join(wor), "llr" + "r" * len(wor), rows
        )
    return text(out)


def run_baselines(
    out_dir: str | Path,
    seeds: Iterable[int],
    *,
    worlds: Sequence[str] = WORLDS,
    config: AdaptConfig | None = None,
    learn_config: LearnConfig | None = None,
    naive_config: LearnConfig | None = None,
    record: bool = True,
    **how: Unpack[SweepOptions],
) -> dict[str, Any]:
    """Both baselines over seeds (``DIR/baselines/seed_S``); ``baselines.json`` and ``.md``,
    with the method's final policy beside them when ``DIR/table2`` holds the same seeds.
    ``record``: record the evaluations; ``how``: where the jobs run
    (:class:`~navlearn.experiments.runner.SweepOptions`)."""
    config, learn_config = adapt_configs(config, learn_config)
    # the relearning's exploration and evaluation cadence, without its restriction
    naive_config = naive_config or replace(
        RELEARN_CONFIG, eval_every=250, eval_trials=config.evaluation.trials
    )
    seeds = list(seeds)
    params = {
        "worlds": list(worlds),
        "config": config,
        "learn_config": learn_config,
        "naive_config": naive_config,
    }
    jobs = seed_jobs("baselines", baselines_job, seeds, params, {"record": record})

    def describe(r: dict[str, Any]) -> str:
        last = r["naive"][-1]["success"]
        own = [m["success"][j] for j, m in enumerate(r["modules"])]
        return (
            "naive "
            + "/".join(pct(v, 0) for v in last)
            + " %, modules "
            + "/".join(pct(v, 0) for v in own)
            + " %"
        )

    sweep = run_sweep("baselines", jobs, out_dir, describe, **how)
    method: list[dict[str, Any]] = []
    for s in seeds:
        rec = read_result(sweep.root / "table2" / f"seed_{s}" / RESULT)
        if rec is None or rec["params"].get("worlds") != list(worlds):
            method = []
            break
        method.append(rec["result"])
    agg = aggregate_baselines(sweep.results, sweep.params, method)
    sweep.publish("baselines", agg, baselines_markdown)
    return agg
