"""The commands that run the simulator: ``train`` (learn in a world), ``run`` (apply a fixed
policy) and ``demo`` (the whole loop on the built-in worlds)."""

from __future__ import annotations

import json
import sys
from collections.abc import Callable
from typing import Any, TypeVar

import click

from navlearn.adapt.relearn_summary import RelearningSummary
from navlearn.cli.app import COUNT0, UserError, emit, interrupt_code
from navlearn.cli.options import (
    Recorded,
    budget_option,
    default_of,
    noise_option,
    noise_spec,
    output_option,
    rate_option,
    recorded_options,
    seed_option,
    shown,
)
from navlearn.cli.progress import PhaseBars, ProgressBar
from navlearn.experiments import demo  # demo.run_demo looked up at each run: tests stub it
from navlearn.experiments.demo_output import check_demo_output
from navlearn.jsonvalues import jsonable
from navlearn.learn.learner import APPLY_TRIALS, TRAIN_TRIALS, LearnConfig
from navlearn.learn.runs import graceful_stop, rate_text, record_application, record_training
from navlearn.learn.summaries import ApplicationSummary, TrainingSummary
from navlearn.sim.noise import NoiseSpec
from navlearn.state.quantizer import SpecError, auto_spec

S = TypeVar("S", TrainingSummary, ApplicationSummary)  # what _recorded_run's phase gives


def noise_label(noise: dict[str, float], note: str | None = None) -> str:
    """A run's noise for a line of output, with the mismatch note where there is one."""
    label = NoiseSpec.from_dict(noise).label
    return f"{label} ({note})" if note else label


def stopped_note(summary: TrainingSummary | ApplicationSummary | RelearningSummary) -> None:
    """A run stopped early: the line saying what its recording holds."""
    if summary.interrupted:
        click.echo(
            f"navlearn: stopped early; {summary.output} holds the {summary.episodes} "
            "complete episodes and the Q-table reached so far",
            err=True,
        )


def _features_spec(features: str | None, init: str | None) -> Any:
    """--features as a quantiser spec (None: the paper's, or that of --init)."""
    if features is None:
        return None
    if init:
        raise UserError("--features and --init: a run from a policy learns in its space")
    try:
        return auto_spec([f.strip() for f in features.split(",") if f.strip()])
    except SpecError as e:
        raise UserError(f"--features: {e}") from None


def _recorded_run(
    label: str, trials: int, run: Recorded, record: Callable[..., S], *args: Any, **kw: Any
) -> tuple[S, Any]:
    """``record(*args, output, ...)`` (record_training, record_application) under a
    progress bar and the stop handling: (its summary, the stop flag)."""
    bar = ProgressBar(trials, label, run.quiet)
    try:
        with graceful_stop() as flag:
            s = record(
                *args, run.output, seed=run.seed, trials=trials, force=run.force,
                progress=bar, should_stop=flag, writer=run.writer, **kw,
            )  # fmt: skip
    finally:
        bar.close()
    stopped_note(s)
    return s, flag


@click.command("train")
@click.option(
    "--world", "-w", default="E1", show_default=True, help="Built-in world or world file."
)
@budget_option("--trials", TRAIN_TRIALS, "Trial budget.")
@rate_option(
    "--until",
    "Stop at the first evaluation with this greedy success rate.",
)
@shown(
    "--min-trials",
    COUNT0,
    default_of(record_training, "min_trials"),
    "With --until: do not stop before this many trials (a lucky early evaluation "
    "is not a converged policy).",
)
@click.option(
    "--init",
    "init",
    type=click.Path(),
    default=None,
    help="Start from this policy (recording or .npy Q-table) instead of Q = 0.",
)
@budget_option("--eval-every", LearnConfig.eval_every, "Trials between greedy evaluations.")
@budget_option("--eval-trials", LearnConfig.eval_trials, "Trials per evaluation.")
@click.option(
    "--features",
    default=None,
    help="Learn in another state space: these features, comma-separated (e.g. "
    "g_h,theta_min,d_diff), binned as `navlearn experiment features` bins them, under "
    "3060 states [default: the paper's g_x,g_h,theta_min,d_min].",
)
@recorded_options("the world's own: its [noise] table, else default")
def train_cmd(
    world: str,
    trials: int,
    until: float | None,
    min_trials: int,
    init: str | None,
    eval_every: int,
    eval_trials: int,
    features: str | None,
    run: Recorded,
) -> None:
    """Learn in a world by Q-learning, recording every episode to MCAP."""
    config = run.learn_config(eval_every=eval_every, eval_trials=eval_trials)
    spec = _features_spec(features, init)
    s, flag = _recorded_run(
        f"train {world}", trials, run, record_training, world,
        until=until, min_trials=min_trials, config=config, spec=spec, init=init,
    )  # fmt: skip
    emit(
        s.to_dict(),
        run.as_json,
        [
            f"trained in {s.world}: {s.trials} trials, {s.decisions} decisions, "
            f"{s.wall_time:.1f} s",
            f"  noise                 {noise_label(s.noise)}",
            f"  greedy success rate   {rate_text(s.greedy_success_rate)} "
            f"({config.eval_trials} evaluation trials)",
            f"  training episodes     {rate_text(s.success_rate)} reached",
            f"  wrote                 {s.output}",
        ],
    )
    if s.interrupted:
        sys.exit(interrupt_code(flag))


@click.command("run")
@click.option("--world", "-w", required=True, help="Built-in world or world file.")
@click.option(
    "--policy",
    "-p",
    required=True,
    type=click.Path(),
    help="A recording (its q_final.npy) or a .npy Q-table.",
)
@budget_option("--trials", APPLY_TRIALS)
@recorded_options("that of the policy's recording; for a .npy, the world's own")
def run_cmd(world: str, policy: str, trials: int, run: Recorded) -> None:
    """Apply a fixed policy (greedy, no learning), recording every episode."""
    s, flag = _recorded_run(
        f"run {world}", trials, run, record_application, world, policy,
        config=run.learn_config(),
    )  # fmt: skip
    emit(
        s.to_dict(),
        run.as_json,
        [
            f"applied {s.policy} in {s.world}: {s.trials} trials, "
            f"success rate {rate_text(s.success_rate)}",
            f"  noise     {noise_label(s.noise, s.noise_note)}",
            "  outcomes  " + ", ".join(f"{k} {v}" for k, v in s.outcomes.items()),
            f"  wrote     {s.output}",
        ],
    )
    if s.interrupted:
        sys.exit(interrupt_code(flag))


@click.command("demo")
@output_option("Folder for the demo's files.", folder=True, default="recordings", show_default=True)
@seed_option()
@click.option("--quiet", "-q", is_flag=True, help="No progress bars.")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object at the end.")
@click.option("--force", is_flag=True, help="Overwrite the files of an earlier demo.")
@click.option(
    "--preset",
    default="paper",
    show_default=True,
    metavar="NAME",
    help="The relearning's settings, as navlearn relearn --preset (navlearn presets).",
)
@noise_option("E1's own: default")
def demo_cmd(
    output: str,
    seed: int,
    quiet: bool,
    as_json: bool,
    force: bool,
    preset: str,
    noise: str | None,
) -> None:
    """The whole loop on the built-in worlds: learn, apply, relearn, view, plot."""
    check_demo_output(output, force)
    bars = PhaseBars(quiet)
    try:
        with graceful_stop() as flag:
            r = demo.run_demo(
                output,
                seed=seed,
                say=lambda msg: bars.echo(msg, err=as_json),
                should_stop=flag,
                progress=bars.progress,
                noise=noise_spec(noise),
                preset_name=preset,
            )
    finally:
        bars.close()
    if as_json:
        click.echo(json.dumps(jsonable(r), default=str))
    if r["interrupted"]:
        kept = ", ".join(r["files"])
        click.echo(f"navlearn: demo stopped early; kept the complete episodes in {kept}", err=True)
        sys.exit(interrupt_code(flag))
    if as_json:
        return
    click.echo(f"done in {r['wall_time']:.0f} s. Wrote:")
    for f in r["files"]:
        click.echo(f"  {f}")
    rrds = [f for f in r["files"] if f.endswith(".rrd")]
    click.echo("Open the runs with:  rerun " + "  (or)  rerun ".join(rrds))
    click.echo("Look inside a recording with:  navlearn inspect " + r["files"][1])
