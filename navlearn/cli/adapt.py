"""The adaptation's commands: ``relearn`` (one relearning from a recording), ``adapt`` (the
whole algorithm over a sequence of worlds) and ``table`` (Table 2 again from a run
folder's recordings)."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

import click

from navlearn.adapt.relearn import NothingToRelearn, RelearnConfig, relearn, relearn_config
from navlearn.adapt.relearn_summary import RelearningSummary
from navlearn.adapt.sequence import adapt, table_from_recordings, table_markdown
from navlearn.cli.app import emit, interrupt_code
from navlearn.cli.options import (
    adapt_budgets,
    adapt_config,
    batch_option,
    beta_option,
    budget_option,
    cycle_options,
    force_option,
    json_option,
    noise_option,
    noise_spec,
    output_option,
    quiet_option,
    rate_option,
    s_r_options,
    seed_option,
    sequence_option,
    world_list,
    writer_option,
)
from navlearn.cli.progress import PhaseBars, ProgressBar
from navlearn.cli.simulate import noise_label, stopped_note
from navlearn.learn.learner import LearnConfig
from navlearn.learn.runs import graceful_stop, rate_text
from navlearn.sim.world import load_world


def _relearn_lines(s: RelearningSummary, beta: float) -> list[str]:
    """What a relearning did: its rates, S_r and S_u, trials and the policy handed on."""
    return [
        f"relearned in {s.world} from {s.source}",
        f"  noise {noise_label(s.noise, s.noise_note)}",
        f"  RS_p {s.rs_p:.1%}  RS_c {s.rs_c:.1%}  RS_d {s.rs_d:.1%} (beta {beta})",
        f"  |S_r| {s.s_r_initial} -> {s.s_r}   |S_u| {s.s_u}",
        f"  trials {s.trials}, final greedy success rate {rate_text(s.final_success_rate)}"
        + ("" if s.reached_rs_d else "  (RS_d not reached within the budget)"),
        *(
            [
                f"  policy handed on: the Q after {s.policy_trials} trials "
                f"({rate_text(s.policy_success_rate)}, its best evaluation)"
            ]
            if s.policy != "q_final.npy"
            else []
        ),
        f"  wrote {s.output}",
    ]


@click.command("relearn")
@click.argument("recording", type=click.Path())
@output_option(
    "The relearning recording to write (.mcap) [default: beside RECORDING, named "
    "after it: p1_e2.mcap -> p1_e2_relearned.mcap].",
    default=None,
)
@beta_option("Adaptability rate: RS_d = RS_c + beta (RS_p - RS_c).")
@budget_option("--k", RelearnConfig.k, "Decisions before a collision whose states join S_r.")
@budget_option("--max-trials", RelearnConfig.max_trials)
@click.option("--world", default=None, help="Relearn in this world (default: the recording's).")
@rate_option("--rs-prev", "RS_p, when the lineage does not hold it.")
@click.option(
    "--s-u/--no-s-u",
    "use_s_u",
    default=RelearnConfig.use_s_u,
    show_default=True,
    help="Also learn in S_u, the never-experienced states (the paper's rule; off by "
    "default, docs/design.md).",
)
@force_option
@seed_option()
@json_option
@quiet_option
@noise_option("that of RECORDING")
@batch_option
@s_r_options
@writer_option
def relearn_cmd(
    recording: str,
    output: str | None,
    beta: float,
    k: int,
    max_trials: int,
    world: str | None,
    rs_prev: float | None,
    use_s_u: bool,
    force: bool,
    seed: int,
    as_json: bool,
    quiet: bool,
    noise: str | None,
    batch: str,
    s_r: dict[str, Any],
    writer: str,
) -> None:
    """The adaptation step: relearn P around its collisions, from a recording of P in a world."""
    if output is None:
        src = Path(recording)
        output = str(src.with_name(f"{src.stem}_relearned.mcap"))
    s_r["s_r_from"] = s_r.pop("relearn_on")  # RelearnConfig's name for it
    config = RelearnConfig(beta=beta, k=k, max_trials=max_trials, use_s_u=use_s_u, **s_r)
    bar = ProgressBar(max_trials, "relearn", quiet)
    try:
        with graceful_stop() as flag:
            s = relearn(
                recording,
                output,
                config,
                world=world,
                rs_prev=rs_prev,
                seed=seed,
                force=force,
                progress=bar,
                should_stop=flag,
                writer=writer,
                noise=noise_spec(noise),
                learn=relearn_config(LearnConfig(batch=batch == "on")),
            )
    except NothingToRelearn as exc:
        bar.close()
        emit({"nothing_to_relearn": True, "reason": str(exc)}, as_json, [f"navlearn: {exc}"])
        return
    finally:
        bar.close()
    stopped_note(s)
    emit(s.to_dict(), as_json, _relearn_lines(s, beta))
    if s.interrupted:
        sys.exit(interrupt_code(flag))


@click.command("adapt")
@sequence_option("The sequence of worlds, comma-separated.")
@output_option("The run folder (resumed if it exists).", folder=True)
@seed_option()
@beta_option()
@adapt_budgets("--learn-trials", "--relearn-trials", "--eval-trials")
@s_r_options
@cycle_options
@click.option("--json", "as_json", is_flag=True, help="Print Table 2 as JSON.")
@click.option("--quiet", "-q", is_flag=True, help="No progress messages.")
@noise_option("the first world's own: its [noise] table, else default")
@batch_option
@writer_option
def adapt_cmd(
    worlds: str,
    output: str,
    seed: int,
    beta: float,
    budgets: dict[str, int],
    s_r: dict[str, Any],
    cycle: dict[str, Any],
    as_json: bool,
    quiet: bool,
    noise: str | None,
    batch: str,
    writer: str,
) -> None:
    """The whole algorithm over a sequence of worlds; writes Table 2 into the run folder."""
    names = world_list(worlds)
    for w in names:
        load_world(w)  # unknown worlds fail before any work
    cfg = adapt_config(beta=beta, **budgets, **s_r, **cycle)
    bars = PhaseBars(quiet)
    try:
        with graceful_stop() as flag:
            table = adapt(
                names,
                output,
                seed=seed,
                config=cfg,
                learn_config=LearnConfig(
                    eval_trials=cfg.eval_trials, noise=noise_spec(noise), batch=batch == "on"
                ),
                log=None if quiet else bars.echo,
                should_stop=flag,
                writer=writer,
                progress=bars.progress,
            )
    finally:
        bars.close()
    if flag.requested:
        click.echo(f"navlearn: stopped; run the same command again to resume {output}", err=True)
    emit(table, as_json, [table_markdown(table), f"wrote {output}/table2.md and table2.json"])
    if flag.requested:
        sys.exit(interrupt_code(flag))


@click.command("table")
@click.argument("run_dir", type=click.Path())
@click.option("--json", "as_json", is_flag=True, help="Print Table 2 as JSON.")
def table_cmd(run_dir: str, as_json: bool) -> None:
    """Rebuild Table 2 from the recordings of an adapt run folder alone."""
    t = table_from_recordings(run_dir)
    emit(t, as_json, [table_markdown(t).rstrip()])
