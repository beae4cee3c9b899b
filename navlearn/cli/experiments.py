"""``navlearn experiment``: the paper's experiments (section 5) as resumable sweeps over
seeds (issue 6): ``table2``, ``transfer``, ``features`` and ``baselines``, each a call of
one ``navlearn.experiments.<experiment>.run_*``."""

from __future__ import annotations

import json
import shlex
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import click
from click.core import ParameterSource

from navlearn.adapt.runfile import RunFile, RunFileError, claim_folder
from navlearn.cli.app import UserError
from navlearn.cli.options import (
    batch_hidden,
    batch_option,
    budget_option,
    bundle,
    default_of,
    noise_option,
    noise_spec,
    output_option,
)
from navlearn.cli.settings import SETTINGS_EPILOG, settings_options
from navlearn.experiments.baselines import run_baselines
from navlearn.experiments.features import (
    DIRECTION_FEATURES,
    IMAGE_SETS,
    RANGE_FEATURES,
    feature_spaces,
    run_features,
)
from navlearn.experiments.runner import ExperimentError, ExperimentIncomplete
from navlearn.experiments.table2 import run_table2
from navlearn.experiments.transfer import run_transfer
from navlearn.jsonvalues import jsonable
from navlearn.learn.learner import TRAIN_TRIALS, LearnConfig
from navlearn.sim.noise import DEFAULT
from navlearn.sim.world import load_world


@click.group("experiment")
def experiment_group() -> None:
    """The paper's experiments (section 5) as resumable sweeps over seeds.

    Every job (one seed x one configuration) writes its own folder under -o and a
    result.json when it finishes; running the same command again skips finished jobs.
    Jobs run in local processes (--workers) or as Ray tasks on a cluster (--ray).
    """


@dataclass(frozen=True)
class Sweep:
    """The options every sweep takes: its folder, seeds, where its jobs run, its
    evaluations, its printing, its noise and its simulator."""

    output: str
    seeds: int
    workers: int | None
    ray_address: str | None
    eval_trials: int
    as_json: bool
    quiet: bool
    noise: str | None
    batch: str

    def learn_config(self, **kw: Any) -> LearnConfig:
        """The learner's settings of a sweep: its evaluation, its noise (default: default)
        and which simulator evaluates."""
        return LearnConfig(
            eval_trials=self.eval_trials, noise=noise_spec(self.noise) or DEFAULT,
            batch=self.batch == "on", **kw,
        )  # fmt: skip

    def run(
        self, name: str, run: Callable[..., dict], check_worlds: tuple[str, ...] = (), **kw: Any
    ) -> None:
        """Call ``run`` (one ``navlearn.experiments.<experiment>.run_*``) on this sweep; print its
        report; stopped: exit 130."""
        for w in check_worlds or kw.get("worlds", ()):
            load_world(w)  # unknown worlds fail before any work
        log = None if self.quiet else (lambda msg: click.echo(msg, err=True))
        try:
            agg = run(
                self.output, range(self.seeds), log=log or (lambda _m: None),
                command=_command_line(), workers=self.workers, ray_address=self.ray_address,
                **kw,
            )  # fmt: skip
        except ExperimentIncomplete as exc:
            click.echo(f"navlearn: {exc}", err=True)
            sys.exit(130 if exc.report.stopped else 1)
        except ExperimentError as exc:
            raise UserError(str(exc)) from None
        out = Path(self.output)
        if self.as_json:
            click.echo(json.dumps(jsonable(agg), default=str))
            return
        click.echo((out / f"{name}.md").read_text().rstrip())
        made = ", ".join(p.name for p in sorted(out.glob(f"{name}.*")))
        click.echo(f"wrote {made} in {out}")


workers_option = click.option(
    "--workers",
    type=click.IntRange(1, 1024),  # processes on this machine
    default=None,
    help="Local worker processes [default: the CPUs this process may use; 1 runs in this process].",
)
ray_option = click.option(
    "--ray",
    "ray_address",
    default=None,
    metavar="ADDRESS",
    help="Run the jobs as Ray tasks on this cluster ('auto', 'ray://host:10001', or "
    "'local' to start one here); needs navlearn[ray] and a folder the nodes share.",
)
sweep_options = bundle(
    "sweep",
    Sweep,
    output_option("The experiment folder (resumed if it exists).", folder=True),
    budget_option("--seeds", 5, "Seeds 0..N-1."),
    workers_option,
    ray_option,
    budget_option(
        "--eval-trials",
        LearnConfig.eval_trials,
        "Trials of every greedy evaluation (on the fixed evaluation starts).",
    ),
    click.option("--json", "as_json", is_flag=True, help="Print the aggregate as JSON."),
    click.option("--quiet", "-q", is_flag=True, help="No line per finished job."),
    noise_option("default"),
    batch_option,
)


def _command_line() -> str:
    """The command as typed, without the options left at their defaults (for the reports)."""
    ctx = click.get_current_context()
    names, c = [], ctx
    while c.parent is not None:  # the subcommands' names, whatever the program is called
        names.append(c.info_name or "")
        c = c.parent
    parts = ["navlearn", *reversed(names)]
    for p in ctx.command.params:
        if ctx.get_parameter_source(p.name) is not ParameterSource.COMMANDLINE:
            continue
        v = ctx.params[p.name]
        opt = max(p.opts, key=len)
        if getattr(p, "is_flag", False):
            parts.append(opt)
        else:
            for x in v if getattr(p, "multiple", False) else [v]:
                # a value a callback made a tuple (--relearn-on) goes back as typed: a,b
                parts += [opt, ",".join(map(str, x)).lower() if isinstance(x, tuple) else str(x)]
    return shlex.join(parts)


# the options of a sweep of the method, whose seeds, noise and evaluations are its run file's
method_sweep_options = bundle(
    "how",
    dict,
    output_option("The experiment folder (resumed if it exists).", folder=True, required=False),
    workers_option,
    ray_option,
    click.option("--json", "as_json", is_flag=True, help="Print the aggregate as JSON."),
    click.option("--quiet", "-q", is_flag=True, help="No line per finished job."),
    batch_hidden,
)


def method_sweep(how: dict[str, Any], run_file: RunFile) -> Sweep:
    """The sweep of a method's run file: its seeds, noise and evaluations."""
    if not how["output"]:
        raise UserError("missing -o/--output: the experiment folder to write (or resume)")
    return Sweep(
        seeds=run_file.run.seeds, eval_trials=run_file.config.evaluation.trials,
        noise=run_file.run.noise, **how,
    )  # fmt: skip


@experiment_group.command("table2", epilog=SETTINGS_EPILOG.format(kind="experiment table2"))
@method_sweep_options
@settings_options("table2", shown=("--seeds", "--worlds"))
def experiment_table2(how: dict[str, Any], run_file: RunFile) -> None:
    """Table 2: adapt over the worlds for every seed; mean and spread of every cell."""
    sweep = method_sweep(how, run_file)
    try:
        claim_folder(Path(sweep.output), run_file)
    except RunFileError as exc:
        raise UserError(str(exc)) from None
    sweep.run(
        "table2", run_table2, worlds=list(run_file.run.worlds), config=run_file.config,
        learn_config=sweep.learn_config(),
    )  # fmt: skip


@experiment_group.command("transfer", epilog=SETTINGS_EPILOG.format(kind="experiment transfer"))
@method_sweep_options
@settings_options("table2", shown=("--seeds", "--learn-trials", "--relearn-trials"))
@budget_option("--scratch-trials", TRAIN_TRIALS, "Budget of learning in E2 from scratch (case 1).")
@budget_option(
    "--eval-every", 100, "Trials between the evaluations of case 1 (as the relearning's batch)."
)
def experiment_transfer(
    how: dict[str, Any], run_file: RunFile, scratch_trials: int, eval_every: int
) -> None:
    """Trials to the rate RS_d in E2: from scratch vs. P1 + relearning (paper: 35 %).
    The pair of worlds is the first two of --worlds (E1, E2)."""
    sweep = method_sweep(how, run_file)
    worlds = list(run_file.run.worlds)
    if len(worlds) < 2:
        raise UserError("--worlds: transfer needs two worlds, the first and the second")
    sweep.run(
        "transfer", run_transfer, config=run_file.config, scratch_trials=scratch_trials,
        eval_every=eval_every, learn_config=sweep.learn_config(), worlds=worlds[:2],
    )  # fmt: skip


def _feature_choice(values: tuple[str, ...], allowed: tuple, what: str) -> list:
    """--range or --direction: the features named (none: no such feature), all if none is."""
    out = []
    for v in values:
        f = None if v == "none" else v
        if f not in allowed:
            names = ", ".join(a or "none" for a in allowed)
            raise UserError(f"unknown {what} feature {v!r} (known: {names})")
        out.append(f)
    return out or list(allowed)


@experiment_group.command("features")
@sweep_options
@budget_option("--trials", default_of(run_features, "trials"), "Trials every space learns for.")
@click.option("--world", default="E1", show_default=True, help="The world they learn in.")
@budget_option(
    "--max-states", default_of(run_features, "max_states"),
    "The cap on every space's number of states.",
)  # fmt: skip
@budget_option("--eval-every", LearnConfig.eval_every)
@click.option("--image", "images", multiple=True, metavar="SET",
              help="Only these image sets (g_x, g_h, g_x+g_h); repeatable.")  # fmt: skip
@click.option("--range", "ranges", multiple=True, metavar="FEATURE",
              help="Only these range features (d_min, d_max, d_mean, d_diff, none).")  # fmt: skip
@click.option("--direction", "directions", multiple=True, metavar="FEATURE",
              help="Only these direction features (theta_min, ..., none).")  # fmt: skip
@click.option("--no-record", is_flag=True, help="Do not record the learning runs (faster).")
def experiment_features(
    sweep: Sweep,
    trials: int,
    world: str,
    max_states: int,
    eval_every: int,
    images: tuple[str, ...],
    ranges: tuple[str, ...],
    directions: tuple[str, ...],
    no_record: bool,
) -> None:
    """Figure 4: every image x range x direction feature space learned in one world."""
    img_names = {"+".join(s): s for s in IMAGE_SETS}
    for v in images:
        if v not in img_names:
            raise UserError(f"unknown image set {v!r} (known: {', '.join(img_names)})")
    spaces = feature_spaces(
        [img_names[v] for v in images] or IMAGE_SETS,
        _feature_choice(ranges, RANGE_FEATURES, "range"),
        _feature_choice(directions, DIRECTION_FEATURES, "direction"),
    )
    sweep.run(
        "features", run_features, spaces=spaces, world=world, check_worlds=(world,),
        trials=trials, max_states=max_states, record=not no_record,
        learn_config=sweep.learn_config(eval_every=eval_every),
    )  # fmt: skip


@experiment_group.command("baselines", epilog=SETTINGS_EPILOG.format(kind="experiment baselines"))
@method_sweep_options
@settings_options("table2", shown=("--seeds", "--worlds", "--learn-trials", "--relearn-trials"))
@click.option("--no-record", is_flag=True, help="Do not record the evaluations.")
def experiment_baselines(how: dict[str, Any], run_file: RunFile, no_record: bool) -> None:
    """Naive transfer and one policy per world: retention on earlier worlds, memory."""
    sweep = method_sweep(how, run_file)
    sweep.run(
        "baselines", run_baselines, worlds=list(run_file.run.worlds), config=run_file.config,
        record=not no_record, learn_config=sweep.learn_config(),
    )  # fmt: skip
