"""The adaptation's commands: ``relearn`` (one relearning from a recording), ``adapt`` (the
whole algorithm over a sequence of worlds) and ``table`` (Table 2 again from a run
folder's recordings)."""

from __future__ import annotations

import sys
from pathlib import Path

import click

from navlearn.adapt.relearn import NothingToRelearn, relearn, relearn_config
from navlearn.adapt.relearn_summary import RelearningSummary
from navlearn.adapt.runfile import RunFile, RunFileError, preset_info, preset_names
from navlearn.adapt.sequence import adapt, table_from_recordings, table_markdown
from navlearn.cli.app import UserError, emit, interrupt_code
from navlearn.cli.options import (
    batch_hidden,
    force_option,
    json_option,
    output_option,
    quiet_option,
    writer_hidden,
)
from navlearn.cli.progress import PhaseBars, ProgressBar
from navlearn.cli.settings import SETTINGS_EPILOG, settings_options
from navlearn.cli.simulate import noise_label, stopped_note
from navlearn.learn.learner import LearnConfig
from navlearn.learn.runs import graceful_stop, rate_text
from navlearn.sim.noise import NoiseError, NoiseSpec, resolve_noise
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


def _noise(value: str | None) -> NoiseSpec | None:
    """A run file's noise (checked where it is read: a bad file is one line)."""
    try:
        return resolve_noise(value)
    except NoiseError as exc:
        raise UserError(f"noise: {exc}") from None


RECORDING_HELP = (
    "The relearning recording to write (.mcap) [default: beside RECORDING, named after it: "
    "p1_e2.mcap -> p1_e2_relearned.mcap]."
)


@click.command("relearn", epilog=SETTINGS_EPILOG.format(kind="relearn"))
@click.argument("recording", type=click.Path(), required=False)
@output_option(RECORDING_HELP, default=None)
@settings_options("relearn", shown=("--seed", "--noise"))
@force_option
@json_option
@quiet_option
@batch_hidden
@writer_hidden
def relearn_cmd(
    recording: str | None,
    output: str | None,
    run_file: RunFile,
    force: bool,
    as_json: bool,
    quiet: bool,
    batch: str,
    writer: str,
) -> None:
    """The adaptation step: relearn P around its collisions, from a recording of P in a world."""
    if recording is None:
        raise UserError("missing RECORDING: the recording of P applied in a world to relearn")
    if output is None:
        src = Path(recording)
        output = str(src.with_name(f"{src.stem}_relearned.mcap"))
    run, config = run_file.run, run_file.config
    bar = ProgressBar(config.trials, "relearn", quiet)
    try:
        with graceful_stop() as flag:
            s = relearn(
                recording, output, config, world=run.world, rs_prev=run.rs_prev, seed=run.seed,
                force=force, progress=bar, should_stop=flag, writer=writer,
                noise=_noise(run.noise), learn=relearn_config(LearnConfig(batch=batch == "on")),
            )  # fmt: skip
    except NothingToRelearn as exc:
        bar.close()
        emit({"nothing_to_relearn": True, "reason": str(exc)}, as_json, [f"navlearn: {exc}"])
        return
    finally:
        bar.close()
    stopped_note(s)
    emit(s.to_dict(), as_json, _relearn_lines(s, config.beta))
    if s.interrupted:
        sys.exit(interrupt_code(flag))


@click.command("adapt", epilog=SETTINGS_EPILOG.format(kind="adapt"))
@output_option("The run folder (resumed if it exists).", folder=True, required=False)
@settings_options("adapt", shown=("--worlds", "--seed", "--noise"))
@click.option("--json", "as_json", is_flag=True, help="Print Table 2 as JSON.")
@click.option("--quiet", "-q", is_flag=True, help="No progress messages.")
@batch_hidden
@writer_hidden
def adapt_cmd(
    output: str | None,
    run_file: RunFile,
    as_json: bool,
    quiet: bool,
    batch: str,
    writer: str,
) -> None:
    """The whole algorithm over a sequence of worlds; writes Table 2 into the run folder."""
    if not output:
        raise UserError("missing -o/--output: the run folder to write (or resume)")
    run, cfg = run_file.run, run_file.config
    names = list(run.worlds)
    for w in names:
        load_world(w)  # unknown worlds fail before any work
    noise = _noise(run.noise)
    bars = PhaseBars(quiet)
    try:
        with graceful_stop() as flag:
            table = adapt(
                names, output, seed=run.seed, config=cfg,
                learn_config=LearnConfig(
                    eval_trials=cfg.evaluation.trials, noise=noise, batch=batch == "on"
                ),
                log=None if quiet else bars.echo, should_stop=flag, writer=writer,
                progress=bars.progress, run_file=run_file,
            )  # fmt: skip
    except RunFileError as exc:
        raise UserError(str(exc)) from None
    finally:
        bars.close()
    if flag.requested:
        click.echo(f"navlearn: stopped; run the same command again to resume {output}", err=True)
        sys.exit(interrupt_code(flag))
    emit(table, as_json, [table_markdown(table), f"wrote {output}/table2.md and table2.json"])


@click.command("presets")
@json_option
def presets_cmd(as_json: bool) -> None:
    """The named settings (--preset NAME): what each is and what it needs."""
    rows = {name: preset_info(name) for name in preset_names()}
    lines = []
    for name, info in rows.items():
        default = " (the default)" if name == "paper" else ""
        lines += [f"{name}{default}: {info['about']}", f"  needs {info['needs']}"]
    lines.append("navlearn adapt --preset NAME --print-config shows every setting of one")
    emit(rows, as_json, lines)


@click.command("table")
@click.argument("run_dir", type=click.Path())
@click.option("--json", "as_json", is_flag=True, help="Print Table 2 as JSON.")
def table_cmd(run_dir: str, as_json: bool) -> None:
    """Rebuild Table 2 from the recordings of an adapt run folder alone."""
    t = table_from_recordings(run_dir)
    emit(t, as_json, [table_markdown(t).rstrip()])
