"""The command line: parse, build a config, call one library function, print.

Heavy imports (pymunk, mcap, rerun, matplotlib) happen inside the commands that need them.
Every command ends in one of three ways (docs/design.md, "Hostile input"), and
:class:`Main` enforces it for all of them: success; a one-line ``navlearn: error: WHAT:
WHY`` on stderr with a non-zero exit code; or, on SIGINT/SIGTERM, exit 130/143 with a
line saying what was kept. Never a traceback (``NAVLEARN_TRACEBACK=1`` shows one for an
unexpected error), and a closed stdout pipe ends quietly.
"""

from __future__ import annotations

import json
import math
import os
import signal
import sys
import time
from collections.abc import Callable
from functools import wraps
from pathlib import Path
from typing import Any

import click

from navlearn.errors import EXPECTED, RecordingError
from navlearn.jsonvalues import jsonable


def _printable(text: str) -> str:
    from navlearn.validate import printable

    return "\n".join(printable(line) for line in text.split("\n"))


class UserError(click.ClickException):
    """An expected failure: printed as one line, exit code 1."""

    def show(self, file: Any = None) -> None:
        from navlearn.validate import printable

        # one line, whatever a name or a path in it holds
        click.echo(f"navlearn: error: {printable(self.format_message())}", err=True)


class Finite(click.FloatRange):
    """A click.FloatRange that also refuses NaN and infinities (NaN passes every bound)."""

    name = "finite float range"

    def convert(self, value: Any, param: Any, ctx: Any) -> Any:
        rv = super().convert(value, param, ctx)
        if not math.isfinite(rv):
            self.fail(f"{rv} is not a finite number.", param, ctx)
        return rv


SEED = click.IntRange(0, 2**63 - 1)  # numpy seeds and the recordings' uint64 fields
# counts and budgets (trials, evaluation starts, k, seeds, states): a bound far past any
# run we make (10 million trials take weeks here), so that a mistyped 1e23 is refused
# instead of taken for a run that never ends or a list that cannot be allocated
MAX_COUNT = 10_000_000
COUNT = click.IntRange(1, MAX_COUNT)
COUNT0 = click.IntRange(0, MAX_COUNT)


class Main(click.Group):
    """The ``navlearn`` group: the one place where every command's ending is decided."""

    def invoke(self, ctx: click.Context) -> Any:
        try:
            return super().invoke(ctx)
        except (click.exceptions.Exit, click.ClickException, click.Abort, SystemExit):
            raise
        except KeyboardInterrupt:
            # a Ctrl-C outside a run's own stop handling (imports, reading, writing)
            click.echo("\nnavlearn: stopped", err=True)
            raise click.exceptions.Exit(130) from None
        except BrokenPipeError:
            _quiet_pipe()
            raise click.exceptions.Exit(141) from None
        except OSError as exc:
            raise UserError(_os_error_text(exc)) from None
        except RecursionError:
            raise UserError("input nested too deeply to read") from None
        except MemoryError:
            raise UserError("out of memory (an input far larger than it should be?)") from None
        except Exception as exc:  # noqa: BLE001 - the rule: never a traceback
            if isinstance(exc, EXPECTED):
                raise UserError(str(exc)) from None
            if os.environ.get("NAVLEARN_TRACEBACK"):
                raise
            name = ctx.invoked_subcommand or "navlearn"
            raise UserError(
                f"{name}: internal error: {type(exc).__name__}: {exc} "
                "(NAVLEARN_TRACEBACK=1 shows where)"
            ) from None

    def main(self, *args: Any, **kwargs: Any) -> Any:
        # the package's import may have made Ctrl-C quiet (navlearn/__init__.py): from
        # here on KeyboardInterrupt is handled above
        import navlearn

        quiet = getattr(navlearn, "_quiet_stop", None)
        if quiet is not None and signal.getsignal(signal.SIGINT) is quiet:
            signal.signal(signal.SIGINT, signal.default_int_handler)
            signal.signal(signal.SIGTERM, signal.SIG_DFL)
        standalone = kwargs.pop("standalone_mode", True)
        try:
            rv = super().main(*args, standalone_mode=False, **kwargs)
        except click.UsageError as exc:  # a bad or missing flag or value: one line too
            # the command as a user types it, whatever the program was invoked as
            where = " ".join(["navlearn", *(exc.ctx.command_path.split()[1:] if exc.ctx else [])])
            if not standalone:
                raise
            click.echo(
                f"navlearn: error: {_printable(where)}: {_printable(exc.format_message())} "
                f"(see {where} --help)",
                err=True,
            )
            sys.exit(exc.exit_code)
        except click.ClickException as exc:
            if not standalone:
                raise
            exc.show()
            sys.exit(exc.exit_code)
        except click.exceptions.Abort:
            if not standalone:
                raise
            click.echo("navlearn: stopped", err=True)
            sys.exit(130)
        except BrokenPipeError:  # click's own echo of --help into a closed pipe
            _quiet_pipe()
            sys.exit(141)
        if not standalone:
            return rv
        sys.exit(rv if isinstance(rv, int) else 0)  # --help and --version give 0


def _quiet_pipe() -> None:
    """A closed stdout: stop writing to it, without Python's complaint at exit."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    except (OSError, ValueError, AttributeError):
        pass


def friendly(fn: Callable) -> Callable:
    """Turn the library's expected errors into one-line messages."""

    @wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return fn(*args, **kwargs)
        except BrokenPipeError:
            raise  # a closed stdout: Main ends quietly
        except OSError as exc:  # a missing input, an output that cannot be written, ...
            raise UserError(_os_error_text(exc)) from None
        except EXPECTED as exc:
            raise UserError(str(exc)) from None

    return wrapper


def _os_error_text(exc: OSError) -> str:
    """An OSError as "path: what the system said", not "[Errno 20] ...: 'path'"."""
    if isinstance(exc, FileExistsError) and exc.filename and Path(exc.filename).is_file():
        return f"{exc.filename}: a file where a folder should be"  # mkdir of an output's folder
    if exc.filename is not None and exc.strerror:
        where = exc.filename if exc.filename2 is None else f"{exc.filename} -> {exc.filename2}"
        return f"{where}: {exc.strerror}"
    return str(exc)


@click.group(cls=Main, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(package_name="navlearn")
def main() -> None:
    """navlearn: learn, record, replay and adapt robot navigation policies (Minato & Asada)."""


@main.command()
@click.argument("world", required=False)
@click.option("--json", "as_json", is_flag=True, help="Print JSON.")
@friendly
def worlds(world: str | None, as_json: bool) -> None:
    """List the built-in worlds, or describe WORLD (a built-in name or a world file)."""
    from navlearn.sim.world import BUILTIN_WORLDS, EARLIER_WORLDS, load_world

    if world is None:
        rows = [load_world(n) for n in BUILTIN_WORLDS + EARLIER_WORLDS]
        if as_json:
            click.echo(
                json.dumps(
                    [
                        {
                            "name": w.name,
                            "obstacles": len(w.obstacles),
                            "description": w.description,
                        }
                        for w in rows
                    ]
                )
            )
            return
        click.echo(f"{'world':<10} {'obstacles':>9}  description")
        for w in rows:
            click.echo(_printable(f"{w.name:<10} {len(w.obstacles):>9}  {w.description}"))
        return
    w = load_world(world)
    if as_json:
        click.echo(json.dumps(w.to_dict()))
        return
    click.echo(_printable(f"world {w.name}: {w.description}"))
    click.echo(f"  field      {w.width} x {w.height} m, time limit {w.time_limit} s")
    click.echo(f"  target     ({w.target.x}, {w.target.y}) r={w.target.radius} m")
    click.echo(f"  obstacles  {len(w.obstacles)}")
    for i, o in enumerate(w.obstacles):
        click.echo(f"    [{i}]      ({o.x}, {o.y}) r={o.radius} m")
    s = w.start
    click.echo(
        f"  start      x {s.x[0]}..{s.x[1]} m, y {s.y[0]}..{s.y[1]} m, "
        f"heading {s.heading[0]}..{s.heading[1]} deg"
    )


class ProgressBar:
    """Trials done, the current success rate and time left, on stderr.

    On a terminal, a bar; elsewhere (a log file, a pipe) a plain line at each tenth of
    the budget, at most one every ``LINE_EVERY`` seconds, so a redirected long run still
    says how far it is."""

    LINE_EVERY = 10.0  # seconds between lines when stderr is not a terminal

    def __init__(self, total: int, label: str, quiet: bool) -> None:
        self.enabled = not quiet and sys.stderr.isatty()
        self.lines = not quiet and not self.enabled
        self.total = total
        self.label = label
        self.rate: float | None = None
        self.done = 0
        self._bar = None
        self._start = time.monotonic()
        self._last_line = self._start
        self._next_tenth = 1
        if self.enabled:
            self._bar = click.progressbar(
                length=total,
                label=label,
                file=sys.stderr,
                show_eta=True,
                show_pos=True,
                item_show_func=lambda _: "" if self.rate is None else f"success {self.rate:.1%}",
            )
            self._bar.__enter__()

    def __call__(self, done: int, rate: float | None) -> None:
        if rate is not None:
            self.rate = rate
        if self._bar is not None:
            self._bar.update(done - self.done, done)
        self.done = done
        if self.lines and self.total > 0 and done * 10 >= self._next_tenth * self.total:
            self._next_tenth = done * 10 // self.total + 1
            now = time.monotonic()
            if now - self._last_line >= self.LINE_EVERY:
                self._last_line = now
                tail = "" if self.rate is None else f", success {self.rate:.1%}"
                click.echo(
                    f"{self.label}: {done}/{self.total} trials{tail}, {now - self._start:.0f} s",
                    err=True,
                )

    def close(self) -> None:
        if self._bar is not None:
            self._bar.__exit__(None, None, None)
            self._bar = None


class PhaseBars:
    """The progress bars of a run made of phases (adapt, demo): ``progress(label, total)``
    makes each phase's bar, and ``echo`` ends the open bar before a line is written."""

    def __init__(self, quiet: bool) -> None:
        self.quiet = quiet
        self.bars: list[ProgressBar] = []

    def progress(self, label: str, total: int) -> ProgressBar:
        self.bars.append(ProgressBar(total, label, self.quiet))
        return self.bars[-1]

    def close(self) -> None:
        for b in self.bars:
            b.close()

    def echo(self, msg: str, err: bool = True) -> None:
        self.close()
        click.echo(msg, err=err)


def _noise_label(noise: dict[str, float], note: str | None = None) -> str:
    """A run's noise for a line of output, with the mismatch note where there is one."""
    from navlearn.sim.noise import NoiseSpec

    label = NoiseSpec.from_dict(noise).label
    return f"{label} ({note})" if note else label


def _emit(summary: dict[str, Any], as_json: bool, lines: list[str]) -> None:
    if as_json:
        click.echo(json.dumps(jsonable(summary), default=str))
    else:
        for line in lines:  # names and paths from files: control characters escaped
            click.echo(_printable(line))


def _interrupt_code(flag: Any) -> int:
    """128 + the signal that stopped the run (130 for Ctrl-C, 143 for SIGTERM)."""
    return 128 + (getattr(flag, "signal", None) or 2)


def _stopped_note(summary: dict[str, Any], flag: Any) -> None:
    if summary.get("interrupted"):
        click.echo(
            f"navlearn: stopped early; {summary['output']} holds the {summary['episodes']} "
            "complete episodes and the Q-table reached so far",
            err=True,
        )


writer_option = click.option(
    "--writer",
    type=click.Choice(["auto", "inline", "process"]),
    default="auto",
    show_default=True,
    help="Where episodes are encoded and written: in this process, in a writer "
    "process beside it (on another core), or the latter when there are two cores.",
)


def _noise_value(_ctx: Any, _param: Any, value: str | None) -> str | None:
    """--noise checked as it is read (a bad file or key is one line); kept as typed."""
    from navlearn.sim.noise import NoiseError, resolve_noise

    if value is not None:
        try:
            resolve_noise(value)
        except NoiseError as exc:
            raise click.BadParameter(str(exc)) from None
    return value


def noise_option(default_text: str) -> Callable:
    """--noise off|default|FILE; ``default_text`` says what no --noise means here."""
    return click.option(
        "--noise",
        default=None,
        metavar="off|default|FILE",
        callback=_noise_value,
        help="The robot's noise: off (the deterministic simulator), default, or a TOML "
        f"file with a [noise] table (docs/noise.md) [default: {default_text}].",
    )


batch_option = click.option(
    "--batch",
    type=click.Choice(["on", "off"]),
    default="on",
    show_default=True,
    help="Evaluate and apply fixed policies with the batched simulator (all starts at "
    "once, the same episodes) or, off, with the scalar pymunk env one episode at a time.",
)


def _noise(value: str | None) -> Any:
    """A checked --noise value as a NoiseSpec (None: not given)."""
    from navlearn.sim.noise import resolve_noise

    return resolve_noise(value)


_common_out = [
    click.option(
        "-o",
        "--output",
        "output",
        required=True,
        type=click.Path(dir_okay=False),
        help="The recording to write (.mcap).",
    ),
    click.option("--force", is_flag=True, help="Overwrite an existing recording."),
    click.option("--seed", type=SEED, default=0, show_default=True, help="Run seed."),
    click.option("--json", "as_json", is_flag=True, help="Print one JSON object."),
    click.option("--quiet", "-q", is_flag=True, help="No progress bar."),
    writer_option,
]


FAILURES = ("COLLIDED", "TIMEOUT", "OUT_OF_FIELD")


def _outcomes(_ctx: Any, _param: Any, value: str) -> tuple[str, ...]:
    names = tuple(dict.fromkeys(v.strip().upper() for v in value.split(",") if v.strip()))
    bad = [n for n in names if n not in FAILURES]
    if bad or not names:
        what = ", ".join(b.lower() for b in bad) or repr(value)
        raise click.BadParameter(f"{what}: choose from {', '.join(f.lower() for f in FAILURES)}")
    return names


def values_option(default: str) -> Callable:
    """--values: where relearning updates Q (relearning.relearn's ``values``)."""
    return click.option(
        "--values",
        type=click.Choice(["s_r", "all"]),
        default=default,
        show_default=True,
        help="Where relearning updates Q: s_r (SPEC 4: only in S_r and S_u) or all (also "
        "Q(s, P(s)) elsewhere, so relearned states bootstrap from what P's actions are "
        "worth in this world; the policy still changes only in S_r and S_u, and "
        "q_policy.npy is handed on; docs/REPRODUCTION.md).",
    )


def cycle_options(fn: Callable) -> Callable:
    """--cycles, --drop and --reference: how often a world is relearned, the fall that is
    a change, and the rate it is a fall from; --judge-drop: what it must keep elsewhere,
    and --consolidate: how."""
    fn = click.option(
        "--consolidate",
        is_flag=True,
        default=False,
        help="With --judge-drop and --values all: when a relearned policy reaches RS_d "
        "but misses a floor, give P's action back, a few states at a time, to the "
        "relearned states the earlier worlds fail through, while RS_d holds (not the "
        "paper's method; docs/REPRODUCTION.md).",
    )(fn)
    fn = click.option(
        "--judge-drop",
        type=Finite(0, 1),
        default=None,
        help="Judge each relearning on the earlier worlds too: the relearned policy must "
        "keep in each the rate P had there less this much, or rank below one that does "
        "(not the paper's method; docs/REPRODUCTION.md) [default: its own world only].",
    )(fn)
    fn = click.option(
        "--reference",
        type=click.Choice(["previous", "rs"]),
        default="previous",
        show_default=True,
        help="RS_p, the rate the monitor compares P against and relearning aims at: "
        "previous (the rate P had in the world before, SPEC 4) or rs (the pre-specified "
        "rate RS that ended learning in the first world, for every world).",
    )(fn)
    fn = click.option(
        "--drop",
        type=Finite(0.01, 0.99),
        default=0.2,
        show_default=True,
        help="The fall of the success rate below RS_p that the change monitor looks for.",
    )(fn)
    return click.option(
        "--cycles",
        type=click.IntRange(1, 100),
        default=1,
        show_default=True,
        help="Apply-and-relearn cycles per world at most: after a relearning, P is applied "
        "in the same world again under the monitor, against the same RS_p, and relearned "
        "while it still falls short (the paper's step 6, 'go to 3').",
    )(fn)


def s_r_options(fn: Callable) -> Callable:
    """--relearn-on and --widen-on: which failures make S_r, and which widen it; --values:
    where the relearning updates Q; --confirm: when it stops; --fallback-on: S_r when
    there are no collisions."""
    fn = click.option(
        "--widen-stuck",
        type=click.IntRange(0, 10_000),
        default=0,
        show_default=True,
        help="After this many evaluations in a row without a new best, widen S_r by the "
        "relearning's time-outs too (0: never).",
    )(fn)
    fn = click.option(
        "--fallback-on",
        default=None,
        callback=lambda c, p, v: () if v is None else _outcomes(c, p, v),
        help="The failures whose last k states make S_r when those of --relearn-on give "
        "none (e.g. timeout: a world P fails only by looping) [default: none].",
    )(fn)
    fn = click.option(
        "--confirm",
        type=COUNT,
        default=1,
        show_default=True,
        help="Stop relearning once this many evaluations in a row reach RS_d (1: the "
        "first, SPEC 4; an evaluation on 500 starts is about +-2 points).",
    )(fn)
    fn = values_option("s_r")(fn)
    fn = click.option(
        "--widen-on",
        default=None,
        callback=lambda c, p, v: None if v is None else _outcomes(c, p, v),
        help="The failures of relearning episodes whose last k states widen S_r between "
        "evaluations [default: those of --relearn-on].",
    )(fn)
    return click.option(
        "--relearn-on",
        default="collided",
        show_default=True,
        callback=_outcomes,
        help="The failures whose last k states make S_r, comma-separated: collided "
        "(SPEC 4), timeout, out_of_field (the paper's 'states where it fails').",
    )(fn)


def common_out(fn: Callable) -> Callable:
    for opt in reversed(_common_out):
        fn = opt(fn)
    return fn


@main.command("train")
@click.option(
    "--world", "-w", default="E1", show_default=True, help="Built-in world or world file."
)
@click.option("--trials", type=COUNT, default=20_000, show_default=True, help="Trial budget.")
@click.option(
    "--until",
    type=Finite(0, 1),
    default=None,
    help="Stop at the first evaluation with this greedy success rate.",
)
@click.option(
    "--min-trials",
    type=COUNT0,
    default=0,
    show_default=True,
    help="With --until: do not stop before this many trials (a lucky early evaluation "
    "is not a converged policy).",
)
@click.option(
    "--init",
    "init",
    type=click.Path(),
    default=None,
    help="Start from this policy (recording or .npy Q-table) instead of Q = 0.",
)
@click.option(
    "--eval-every",
    type=COUNT,
    default=500,
    show_default=True,
    help="Trials between greedy evaluations.",
)
@click.option(
    "--eval-trials",
    type=COUNT,
    default=500,
    show_default=True,
    help="Trials per evaluation.",
)
@click.option(
    "--features",
    default=None,
    help="Learn in another state space: these features, comma-separated (e.g. "
    "g_h,theta_min,d_diff), binned as `navlearn experiment features` bins them, under "
    "3060 states [default: the paper's g_x,g_h,theta_min,d_min].",
)
@noise_option("the world's own: its [noise] table, else default")
@batch_option
@common_out
@friendly
def train_cmd(
    world: str,
    trials: int,
    until: float | None,
    min_trials: int,
    init: str | None,
    eval_every: int,
    eval_trials: int,
    features: str | None,
    noise: str | None,
    batch: str,
    output: str,
    force: bool,
    seed: int,
    as_json: bool,
    quiet: bool,
    writer: str,
) -> None:
    """Learn in a world by Q-learning, recording every episode to MCAP."""
    from navlearn.learn.learner import LearnConfig
    from navlearn.learn.runs import graceful_stop, rate_text, record_training

    config = LearnConfig(
        eval_every=eval_every, eval_trials=eval_trials, noise=_noise(noise), batch=batch == "on"
    )
    spec = None
    if features is not None:
        from navlearn.state.quantizer import SpecError, auto_spec

        if init:
            raise UserError("--features and --init: a run from a policy learns in its space")
        try:
            spec = auto_spec([f.strip() for f in features.split(",") if f.strip()])
        except SpecError as e:
            raise UserError(f"--features: {e}") from None
    bar = ProgressBar(trials, f"train {world}", quiet)
    try:
        with graceful_stop() as flag:
            s = record_training(
                world,
                output,
                seed=seed,
                trials=trials,
                until=until,
                min_trials=min_trials,
                config=config,
                spec=spec,
                init=init,
                force=force,
                progress=bar,
                should_stop=flag,
                writer=writer,
            )
    finally:
        bar.close()
    _stopped_note(s, flag)
    _emit(
        s,
        as_json,
        [
            f"trained in {s['world']}: {s['trials']} trials, {s['decisions']} decisions, "
            f"{s['wall_time']:.1f} s",
            f"  noise                 {_noise_label(s['noise'])}",
            f"  greedy success rate   {rate_text(s['greedy_success_rate'])} "
            f"({config.eval_trials} evaluation trials)",
            f"  training episodes     {rate_text(s['success_rate'])} reached",
            f"  wrote                 {s['output']}",
        ],
    )
    if s["interrupted"]:
        sys.exit(_interrupt_code(flag))


@main.command("run")
@click.option("--world", "-w", required=True, help="Built-in world or world file.")
@click.option(
    "--policy",
    "-p",
    required=True,
    type=click.Path(),
    help="A recording (its q_final.npy) or a .npy Q-table.",
)
@click.option("--trials", type=COUNT, default=500, show_default=True)
@noise_option("that of the policy's recording; for a .npy, the world's own")
@batch_option
@common_out
@friendly
def run_cmd(
    world: str,
    policy: str,
    trials: int,
    noise: str | None,
    batch: str,
    output: str,
    force: bool,
    seed: int,
    as_json: bool,
    quiet: bool,
    writer: str,
) -> None:
    """Apply a fixed policy (greedy, no learning), recording every episode."""
    from navlearn.learn.learner import LearnConfig
    from navlearn.learn.runs import graceful_stop, rate_text, record_application

    bar = ProgressBar(trials, f"run {world}", quiet)
    try:
        with graceful_stop() as flag:
            s = record_application(
                world,
                policy,
                output,
                seed=seed,
                trials=trials,
                config=LearnConfig(noise=_noise(noise), batch=batch == "on"),
                force=force,
                progress=bar,
                should_stop=flag,
                writer=writer,
            )
    finally:
        bar.close()
    _stopped_note(s, flag)
    _emit(
        s,
        as_json,
        [
            f"applied {s['policy']} in {s['world']}: {s['trials']} trials, "
            f"success rate {rate_text(s['success_rate'])}",
            f"  noise     {_noise_label(s['noise'], s.get('noise_note'))}",
            "  outcomes  " + ", ".join(f"{k} {v}" for k, v in s["outcomes"].items()),
            f"  wrote     {s['output']}",
        ],
    )
    if s["interrupted"]:
        sys.exit(_interrupt_code(flag))


@main.command("inspect")
@click.argument("recording", type=click.Path())
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object.")
@friendly
def inspect_cmd(recording: str, as_json: bool) -> None:
    """Channels, episodes, outcomes, success rate, phase, world, noise and lineage of a
    recording."""
    from navlearn.learn.runs import recorded_noise
    from navlearn.replay.reader import open_recording

    rec = open_recording(recording)
    noise = recorded_noise(rec.metadata)
    scan = rec.scan()
    n = scan["episodes"]
    outcomes = {
        k: scan["outcomes"].get(k, 0) for k in ("REACHED", "COLLIDED", "TIMEOUT", "OUT_OF_FIELD")
    }
    summary = {
        "file": str(rec.path),
        "phase": rec.phase,
        "world": rec.world,
        "seed": rec.metadata.get("seed"),
        "episodes": n,
        "decisions": scan["decisions"],
        "success_rate": outcomes["REACHED"] / n if n else 0.0,
        "outcomes": outcomes,
        "channels": scan["channels"],
        "attachments": rec.attachment_names,
        "truncated": rec.truncated,
        "damaged_chunks": scan["damaged_chunks"],
        "parent": rec.metadata.get("parent"),
        "lineage": rec.metadata.get("lineage", []),
        "quantizer": rec.spec().label,
        "states": rec.spec().n_states,
        "noise": None if noise is None else noise.to_dict(),
        "result": rec.result,
        "repack": rec.repack or None,
    }
    for k in ("rs_p", "rs_c", "rs_d", "beta"):
        if k in rec.metadata:
            summary[k] = rec.metadata[k]
    lines = [
        f"{rec.path}: {rec.phase} in {rec.world}"
        + ("  (CUT OFF: salvaged the complete episodes)" if rec.truncated else ""),
        f"  episodes     {n} ({scan['decisions']} decisions), success rate "
        f"{summary['success_rate']:.1%}",
        "  outcomes     " + ", ".join(f"{k} {v}" for k, v in outcomes.items()),
        f"  state space  {summary['quantizer']} ({summary['states']} states)",
        f"  noise        {'unknown' if noise is None else noise.label}",
        "  channels",
        *[f"    {t:<16} {c:>9}" for t, c in scan["channels"].items()],
        "  attachments  " + (", ".join(rec.attachment_names) or "none"),
    ]
    if scan["damaged_chunks"]:
        lines.insert(
            1,
            f"  DAMAGED: {scan['damaged_chunks']} decision chunk(s) failed their check; their "
            "sensor rows are lost, their episodes stand",
        )
    if rec.repack:
        cut = rec.repack.get("source_truncated") == "true"
        lines.append(
            f"  repacked     from {rec.repack.get('source')}"
            + (" (cut off: its complete episodes, salvaged)" if cut else "")
        )
    if summary["lineage"]:
        lines.append(
            "  lineage      "
            + " -> ".join(
                f"{x.get('file')} ({x.get('phase')} {x.get('world')})" for x in summary["lineage"]
            )
        )
    for k in ("rs_p", "rs_c", "rs_d"):
        if k in summary and summary[k] is not None:
            lines.append(f"  {k.upper():<12} {float(summary[k]):.1%}")
    _emit(summary, as_json, lines)


@main.command("rebuild")
@click.argument("recordings", nargs=-1, required=True, type=click.Path())
@click.option(
    "-o",
    "--output",
    required=True,
    type=click.Path(dir_okay=False),
    help="The Q-table to write (.npy).",
)
@click.option(
    "--offline",
    is_flag=True,
    help="Batch off-policy Q-learning over the recorded experience instead of replay.",
)
@click.option(
    "--alpha",
    type=Finite(0, 1, min_open=True),
    default=None,
    help="Batch mode: learning rate (default: the recording's).",
)
@click.option(
    "--gamma",
    type=Finite(0, 1),
    default=None,
    help="Batch mode: discount (default: the recording's).",
)
@click.option(
    "--tol",
    type=Finite(min=0, min_open=True),
    default=1e-9,
    show_default=True,
    help="Batch mode: stop when a sweep changes no value by more than this.",
)
@click.option(
    "--spec",
    "spec_path",
    type=click.Path(exists=True, dir_okay=False),
    default=None,
    help="Batch mode: a quantiser spec (JSON) to re-quantise the raw sensors with.",
)
@click.option(
    "--evaluate",
    "eval_world",
    default=None,
    help="Batch mode: compare the greedy policies on this world's evaluation starts.",
)
@click.option("--force", is_flag=True, help="Overwrite an existing output.")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object.")
@friendly
def rebuild_cmd(
    recordings: tuple[str, ...],
    output: str,
    offline: bool,
    alpha: float | None,
    gamma: float | None,
    tol: float,
    spec_path: str | None,
    eval_world: str | None,
    force: bool,
    as_json: bool,
) -> None:
    """Rebuild the Q-table from recordings alone (faithful replay, or --offline batch)."""
    import numpy as np

    from navlearn.replay.rebuild import rebuild_faithful
    from navlearn.validate import input_files, output_path

    # np.save adds .npy to a name without it: check the path it really writes
    out = Path(output if output.endswith(".npy") else output + ".npy")
    out = output_path(out, force, input_files(*recordings, spec_path, eval_world))
    if not offline:
        if spec_path or alpha is not None or gamma is not None:
            raise UserError("--spec, --alpha and --gamma go with --offline")
        r = rebuild_faithful(list(recordings))
        np.save(out, r.q, allow_pickle=False)
        summary = {
            "output": str(out),
            "mode": "faithful",
            "decisions": r.decisions,
            "updates": r.updates,
            "episodes": r.episodes,
            "matches": r.matches,
            "files": r.files,
            "truncated": r.truncated,
        }
        bad = [f for f in r.files if f["matches"] is False]
        _emit(
            summary,
            as_json,
            [
                f"replayed {r.updates} learned transitions of {r.decisions} decisions "
                f"({r.episodes} episodes) from {len(recordings)} recording(s)",
                *[
                    f"  {f['file']}: "
                    + (
                        "no q_final.npy (cut off): nothing to check against"
                        if f["matches"] is None
                        else (
                            "equals q_final.npy"
                            if f["matches"]
                            else f"DIFFERS from q_final.npy (max error {f['max_error']:.3g}, "
                            f"first divergence {f.get('first_divergence')})"
                        )
                    )
                    for f in r.files
                ],
                f"  wrote {out}",
            ],
        )
        if bad:
            raise RecordingError(
                f"{bad[0]['file']}: rebuilt Q differs from q_final.npy, first at "
                f"{bad[0].get('first_divergence')}"
            )
        return
    from navlearn.replay.rebuild import rebuild_offline
    from navlearn.state.quantizer import QuantizerSpec

    spec = QuantizerSpec.from_json(Path(spec_path).read_text()) if spec_path else None
    r = rebuild_offline(
        list(recordings), alpha=alpha, gamma=gamma, tol=tol, spec=spec, evaluate_world=eval_world
    )
    np.save(out, r["q"], allow_pickle=False)
    r = {k: v for k, v in r.items() if k != "q"}
    r["output"] = str(out)
    lines = [
        f"batch Q-learning over {r['transitions']} recorded transitions: {r['sweeps']} sweeps, "
        f"last change {r['last_change']:.3g}" + ("" if r["converged"] else " (not converged)"),
        f"  state space  {r['spec']} ({r['states']} states)",
    ]
    if "comparison" in r:  # evaluated in a world, so the learner is loaded anyway
        from navlearn.learn.runs import rate_text

        c = r["comparison"]
        lines.append(
            f"  greedy success on {c['world']}: offline {c['offline']:.1%}, "
            f"online {rate_text(c.get('online'))}"
        )
    lines.append(f"  wrote {out}")
    _emit(r, as_json, lines)


@main.command("states")
@click.argument("recording", type=click.Path())
@click.option(
    "--k",
    type=COUNT,
    default=3,
    show_default=True,
    help="Decisions before each collision whose states count.",
)
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object.")
@friendly
def states_cmd(recording: str, k: int, as_json: bool) -> None:
    """The collision-adjacent states S_r (with counts) and the never-experienced states S_u."""
    from navlearn.adapt.monitor import collision_states, unexperienced_states
    from navlearn.replay.reader import open_recording
    from navlearn.state.quantizer import Quantizer

    rec = open_recording(recording)
    eps = list(rec.episodes())
    s_r = collision_states(eps, k)
    visits = rec.visits(eps)
    s_u = unexperienced_states(visits)
    qz = Quantizer(rec.spec())
    summary = {
        "file": str(rec.path),
        "k": k,
        "episodes": len(eps),
        "collisions": sum(e.outcome == "COLLIDED" for e in eps),
        "s_r": [{"state": s, "count": c, "bins": qz.decode(s)} for s, c in s_r.most_common()],
        "s_u": s_u.tolist(),
        "n_s_r": len(s_r),
        "n_s_u": int(len(s_u)),
        "n_states": qz.n_states,
        "truncated": rec.truncated,
    }
    lines = [
        f"{rec.path}: {summary['collisions']} collisions in {len(eps)} episodes"
        + (" (cut off)" if rec.truncated else ""),
        f"  S_r: {len(s_r)} states within {k} decisions of a collision",
    ]
    for s, c in s_r.most_common(20):
        lines.append(f"    {s:>5} x{c:<4} {qz.decode(s)}")
    if len(s_r) > 20:
        lines.append(f"    ... {len(s_r) - 20} more (--json lists all)")
    lines.append(f"  S_u: {len(s_u)} of {qz.n_states} states never experienced")
    _emit(summary, as_json, lines)


@main.command("relearn")
@click.argument("recording", type=click.Path())
@click.option(
    "-o",
    "--output",
    default=None,
    type=click.Path(dir_okay=False),
    help="The relearning recording to write (.mcap) [default: beside RECORDING, named "
    "after it: p1_e2.mcap -> p1_e2_relearned.mcap].",
)
@click.option(
    "--beta",
    type=Finite(0, 1),
    default=0.5,
    show_default=True,
    help="Adaptability rate: RS_d = RS_c + beta (RS_p - RS_c).",
)
@click.option(
    "--k",
    type=COUNT,
    default=3,
    show_default=True,
    help="Decisions before a collision whose states join S_r.",
)
@click.option("--max-trials", type=COUNT, default=5000, show_default=True)
@click.option("--world", default=None, help="Relearn in this world (default: the recording's).")
@click.option(
    "--rs-prev",
    type=Finite(0, 1),
    default=None,
    help="RS_p, when the lineage does not hold it.",
)
@click.option(
    "--s-u/--no-s-u",
    "use_s_u",
    default=False,
    show_default=True,
    help="Also learn in S_u, the never-experienced states (the paper's rule; off by "
    "default, docs/design.md).",
)
@click.option("--force", is_flag=True, help="Overwrite an existing recording.")
@click.option("--seed", type=SEED, default=0, show_default=True)
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object.")
@click.option("--quiet", "-q", is_flag=True, help="No progress bar.")
@noise_option("that of RECORDING")
@batch_option
@s_r_options
@writer_option
@friendly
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
    relearn_on: tuple[str, ...],
    widen_on: tuple[str, ...] | None,
    values: str,
    confirm: int,
    fallback_on: tuple[str, ...],
    widen_stuck: int,
    writer: str,
) -> None:
    """The adaptation step: relearn P around its collisions, from a recording of P in a world."""
    from navlearn.adapt.relearn import NothingToRelearn, RelearnConfig, relearn, relearn_config
    from navlearn.learn.learner import LearnConfig
    from navlearn.learn.runs import graceful_stop, rate_text

    if output is None:
        src = Path(recording)
        output = str(src.with_name(f"{src.stem}_relearned.mcap"))
    bar = ProgressBar(max_trials, "relearn", quiet)
    try:
        with graceful_stop() as flag:
            s = relearn(
                recording,
                output,
                RelearnConfig(
                    beta=beta,
                    k=k,
                    max_trials=max_trials,
                    use_s_u=use_s_u,
                    s_r_from=relearn_on,
                    widen_on=widen_on,
                    values=values,
                    confirm=confirm,
                    fallback_on=fallback_on,
                    widen_stuck=widen_stuck,
                ),
                world=world,
                rs_prev=rs_prev,
                seed=seed,
                force=force,
                progress=bar,
                should_stop=flag,
                writer=writer,
                noise=_noise(noise),
                learn=relearn_config(LearnConfig(batch=batch == "on")),
            )
    except NothingToRelearn as exc:
        bar.close()
        _emit({"nothing_to_relearn": True, "reason": str(exc)}, as_json, [f"navlearn: {exc}"])
        return
    finally:
        bar.close()
    _stopped_note(s, flag)
    _emit(
        s,
        as_json,
        [
            f"relearned in {s['world']} from {s['source']}",
            f"  noise {_noise_label(s['noise'], s.get('noise_note'))}",
            f"  RS_p {s['rs_p']:.1%}  RS_c {s['rs_c']:.1%}  RS_d {s['rs_d']:.1%} (beta {beta})",
            f"  |S_r| {s['s_r_initial']} -> {s['s_r']}   |S_u| {s['s_u']}",
            f"  trials {s['trials']}, final greedy success rate {rate_text(s['final_success_rate'])}"
            + ("" if s["reached_rs_d"] else "  (RS_d not reached within the budget)"),
            *(
                [
                    f"  policy handed on: the Q after {s['policy_trials']} trials "
                    f"({rate_text(s['policy_success_rate'])}, its best evaluation)"
                ]
                if s["policy"] != "q_final.npy"
                else []
            ),
            f"  wrote {s['output']}",
        ],
    )
    if s["interrupted"]:
        sys.exit(_interrupt_code(flag))


@main.command("adapt")
@click.option(
    "--worlds",
    default="E1,E2,E3,E4,E5",
    show_default=True,
    help="The sequence of worlds, comma-separated.",
)
@click.option(
    "-o",
    "--output",
    required=True,
    type=click.Path(file_okay=False),
    help="The run folder (resumed if it exists).",
)
@click.option("--seed", type=SEED, default=0, show_default=True)
@click.option("--beta", type=Finite(0, 1), default=0.5, show_default=True)
@click.option("--learn-trials", type=COUNT, default=20_000, show_default=True)
@click.option("--relearn-trials", type=COUNT, default=5_000, show_default=True)
@click.option("--eval-trials", type=COUNT, default=500, show_default=True)
@s_r_options
@cycle_options
@click.option("--json", "as_json", is_flag=True, help="Print Table 2 as JSON.")
@click.option("--quiet", "-q", is_flag=True, help="No progress messages.")
@noise_option("the first world's own: its [noise] table, else default")
@batch_option
@writer_option
@friendly
def adapt_cmd(
    worlds: str,
    output: str,
    seed: int,
    beta: float,
    learn_trials: int,
    relearn_trials: int,
    eval_trials: int,
    relearn_on: tuple[str, ...],
    widen_on: tuple[str, ...] | None,
    values: str,
    confirm: int,
    fallback_on: tuple[str, ...],
    widen_stuck: int,
    cycles: int,
    drop: float,
    reference: str,
    judge_drop: float | None,
    consolidate: bool,
    as_json: bool,
    quiet: bool,
    noise: str | None,
    batch: str,
    writer: str,
) -> None:
    """The whole algorithm over a sequence of worlds; writes Table 2 into the run folder."""
    from navlearn.adapt.sequence import adapt, table_markdown
    from navlearn.learn.learner import LearnConfig
    from navlearn.learn.runs import graceful_stop
    from navlearn.sim.world import load_world

    names = _world_list(worlds)
    for w in names:
        load_world(w)  # unknown worlds fail before any work
    cfg = _adapt_config(
        beta=beta,
        learn_trials=learn_trials,
        relearn_trials=relearn_trials,
        eval_trials=eval_trials,
        relearn_on=relearn_on,
        widen_on=widen_on,
        values=values,
        confirm=confirm,
        fallback_on=fallback_on,
        widen_stuck=widen_stuck,
        cycles=cycles,
        drop=drop,
        reference=reference,
        judge_drop=judge_drop,
        consolidate=consolidate,
    )
    bars = PhaseBars(quiet)
    try:
        with graceful_stop() as flag:
            table = adapt(
                names,
                output,
                seed=seed,
                config=cfg,
                learn_config=LearnConfig(
                    eval_trials=eval_trials, noise=_noise(noise), batch=batch == "on"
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
    _emit(table, as_json, [table_markdown(table), f"wrote {output}/table2.md and table2.json"])
    if flag.requested:
        sys.exit(_interrupt_code(flag))


@main.command("table")
@click.argument("run_dir", type=click.Path())
@click.option("--json", "as_json", is_flag=True, help="Print Table 2 as JSON.")
@friendly
def table_cmd(run_dir: str, as_json: bool) -> None:
    """Rebuild Table 2 from the recordings of an adapt run folder alone."""
    from navlearn.adapt.sequence import table_from_recordings, table_markdown

    t = table_from_recordings(run_dir)
    _emit(t, as_json, [table_markdown(t).rstrip()])


@main.command("demo")
@click.option(
    "-o",
    "--output",
    default="recordings",
    show_default=True,
    type=click.Path(file_okay=False),
    help="Folder for the demo's files.",
)
@click.option("--seed", type=SEED, default=0, show_default=True)
@click.option("--quiet", "-q", is_flag=True, help="No progress bars.")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object at the end.")
@click.option("--force", is_flag=True, help="Overwrite the files of an earlier demo.")
@values_option("all")
@noise_option("E1's own: default")
@friendly
def demo_cmd(
    output: str,
    seed: int,
    quiet: bool,
    as_json: bool,
    force: bool,
    values: str,
    noise: str | None,
) -> None:
    """The whole loop on the built-in worlds: learn, apply, relearn, view, plot."""
    from navlearn.experiments.demo import DEMO_FILES, run_demo
    from navlearn.learn.runs import graceful_stop

    there = [f for f in DEMO_FILES if (Path(output) / f).exists()]
    if there and not force:
        raise UserError(
            f"{Path(output) / there[0]} exists, from an earlier demo (use --force to overwrite"
            + (f" it and {len(there) - 1} more)" if len(there) > 1 else " it)")
        )
    bars = PhaseBars(quiet)
    try:
        with graceful_stop() as flag:
            r = run_demo(
                output,
                seed=seed,
                say=lambda msg: bars.echo(msg, err=as_json),
                should_stop=flag,
                progress=bars.progress,
                noise=_noise(noise),
                values=values,
            )
    finally:
        bars.close()
    if as_json:
        click.echo(json.dumps(jsonable(r), default=str))
    if r["interrupted"]:
        kept = ", ".join(r["files"])
        click.echo(f"navlearn: demo stopped early; kept the complete episodes in {kept}", err=True)
        sys.exit(_interrupt_code(flag))
    if as_json:
        return
    click.echo(f"done in {r['wall_time']:.0f} s. Wrote:")
    for f in r["files"]:
        click.echo(f"  {f}")
    rrds = [f for f in r["files"] if f.endswith(".rrd")]
    click.echo("Open the runs with:  rerun " + "  (or)  rerun ".join(rrds))
    click.echo("Look inside a recording with:  navlearn inspect " + r["files"][1])


# --- navlearn experiment: the paper's experiments as resumable sweeps (issue 6) ---------


@main.group("experiment")
def experiment_group() -> None:
    """The paper's experiments (section 5) as resumable sweeps over seeds.

    Every job (one seed x one configuration) writes its own folder under -o and a
    result.json when it finishes; running the same command again skips finished jobs.
    Jobs run in local processes (--workers) or as Ray tasks on a cluster (--ray).
    """


_sweep_opts = [
    click.option(
        "-o",
        "--output",
        required=True,
        type=click.Path(file_okay=False),
        help="The experiment folder (resumed if it exists).",
    ),
    click.option("--seeds", type=COUNT, default=5, show_default=True, help="Seeds 0..N-1."),
    click.option(
        "--workers",
        type=click.IntRange(1, 1024),  # processes on this machine
        default=None,
        help="Local worker processes [default: the CPUs this process may use; 1 runs in this process].",
    ),
    click.option(
        "--ray",
        "ray_address",
        default=None,
        metavar="ADDRESS",
        help="Run the jobs as Ray tasks on this cluster ('auto', 'ray://host:10001', or "
        "'local' to start one here); needs navlearn[ray] and a folder the nodes share.",
    ),
    click.option(
        "--eval-trials",
        type=COUNT,
        default=500,
        show_default=True,
        help="Trials of every greedy evaluation (on the fixed evaluation starts).",
    ),
    click.option("--json", "as_json", is_flag=True, help="Print the aggregate as JSON."),
    click.option("--quiet", "-q", is_flag=True, help="No line per finished job."),
    noise_option("default"),
    batch_option,
]


def sweep_options(fn: Callable) -> Callable:
    for opt in reversed(_sweep_opts):
        fn = opt(fn)
    return fn


def _command_line() -> str:
    """The command as typed, without the options left at their defaults (for the reports)."""
    import shlex

    from click.core import ParameterSource

    ctx = click.get_current_context()
    names, c = [], ctx
    while c.parent is not None:  # the subcommands' names, whatever the program is called
        names.append(c.info_name)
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


def _run_experiment(
    name: str,
    run: Callable[..., dict],
    as_json: bool,
    quiet: bool,
    check_worlds: tuple[str, ...] = (),
    **kw: Any,
) -> None:
    """Call one ``navlearn.experiments.jobs.run_*``; print its report; stopped: exit 130."""
    from navlearn.experiments.runner import ExperimentError, ExperimentIncomplete
    from navlearn.sim.world import load_world

    for w in check_worlds or kw.get("worlds", ()):
        load_world(w)  # unknown worlds fail before any work
    log = None if quiet else (lambda msg: click.echo(msg, err=True))
    try:
        agg = run(log=log or (lambda _m: None), command=_command_line(), **kw)
    except ExperimentIncomplete as exc:
        click.echo(f"navlearn: {exc}", err=True)
        sys.exit(130 if exc.report.stopped else 1)
    except ExperimentError as exc:
        raise UserError(str(exc)) from None
    out = Path(kw["out_dir"])
    if as_json:
        click.echo(json.dumps(jsonable(agg), default=str))
        return
    click.echo((out / f"{name}.md").read_text().rstrip())
    made = ", ".join(p.name for p in sorted(out.glob(f"{name}.*")))
    click.echo(f"wrote {made} in {out}")


def _adapt_config(**kw: Any) -> Any:
    from navlearn.adapt.sequence import AdaptConfig

    _check_consolidate(kw.get("consolidate", False), kw.get("judge_drop"), kw.get("values"))
    return AdaptConfig(**{k: v for k, v in kw.items() if v is not None})


def _check_consolidate(consolidate: bool, judge_drop: float | None, values: str | None) -> None:
    if consolidate and (judge_drop is None or values != "all"):
        raise UserError("--consolidate needs --judge-drop and --values all")


def _sweep_learn_config(eval_trials: int, noise: str | None, batch: str, **kw: Any) -> Any:
    """The learner's settings of a sweep: its evaluation, its noise (default: default) and
    which simulator evaluates."""
    from navlearn.learn.learner import LearnConfig
    from navlearn.sim.noise import DEFAULT

    return LearnConfig(
        eval_trials=eval_trials, noise=_noise(noise) or DEFAULT, batch=batch == "on", **kw
    )


def _world_list(worlds: str) -> list[str]:
    names = [w.strip() for w in worlds.split(",") if w.strip()]
    if not names:
        raise UserError("--worlds needs at least one world")
    return names


@experiment_group.command("table2")
@sweep_options
@click.option("--worlds", default="E1,E2,E3,E4,E5", show_default=True, help="The sequence.")
@click.option("--learn-trials", type=COUNT, default=20_000, show_default=True)
@click.option("--relearn-trials", type=COUNT, default=5_000, show_default=True)
@click.option("--apply-trials", type=COUNT, default=400, show_default=True)
@click.option("--beta", type=Finite(0, 1), default=0.5, show_default=True)
@s_r_options
@cycle_options
@friendly
def experiment_table2(
    output: str,
    seeds: int,
    workers: int | None,
    ray_address: str | None,
    eval_trials: int,
    as_json: bool,
    quiet: bool,
    noise: str | None,
    batch: str,
    worlds: str,
    learn_trials: int,
    relearn_trials: int,
    apply_trials: int,
    beta: float,
    relearn_on: tuple[str, ...],
    widen_on: tuple[str, ...] | None,
    values: str,
    confirm: int,
    fallback_on: tuple[str, ...],
    widen_stuck: int,
    cycles: int,
    drop: float,
    reference: str,
    judge_drop: float | None,
    consolidate: bool,
) -> None:
    """Table 2: adapt over the worlds for every seed; mean and spread of every cell."""
    from navlearn.experiments.table2 import run_table2

    cfg = _adapt_config(
        learn_trials=learn_trials, relearn_trials=relearn_trials, eval_trials=eval_trials,
        apply_trials=apply_trials, min_apply=min(200, apply_trials), beta=beta,
        relearn_on=relearn_on, widen_on=widen_on, values=values, confirm=confirm,
        fallback_on=fallback_on, cycles=cycles, drop=drop, reference=reference,
        widen_stuck=widen_stuck, judge_drop=judge_drop, consolidate=consolidate,
    )  # fmt: skip
    _run_experiment(
        "table2", run_table2, as_json, quiet, out_dir=output, seeds=range(seeds),
        worlds=_world_list(worlds), config=cfg, workers=workers, ray_address=ray_address,
        learn_config=_sweep_learn_config(eval_trials, noise, batch),
    )  # fmt: skip


@experiment_group.command("transfer")
@sweep_options
@click.option("--learn-trials", type=COUNT, default=20_000, show_default=True,
              help="Budget of P1's learning in E1.")  # fmt: skip
@click.option("--relearn-trials", type=COUNT, default=5_000, show_default=True,
              help="Budget of the relearning in E2 (case 2).")  # fmt: skip
@click.option("--scratch-trials", type=COUNT, default=20_000, show_default=True,
              help="Budget of learning in E2 from scratch (case 1).")  # fmt: skip
@click.option("--eval-every", type=COUNT, default=100, show_default=True,
              help="Trials between the evaluations of case 1 (as the relearning's batch).")  # fmt: skip
@s_r_options
@friendly
def experiment_transfer(
    output: str,
    seeds: int,
    workers: int | None,
    ray_address: str | None,
    eval_trials: int,
    as_json: bool,
    quiet: bool,
    noise: str | None,
    batch: str,
    learn_trials: int,
    relearn_trials: int,
    scratch_trials: int,
    eval_every: int,
    relearn_on: tuple[str, ...],
    widen_on: tuple[str, ...] | None,
    values: str,
    confirm: int,
    fallback_on: tuple[str, ...],
    widen_stuck: int,
) -> None:
    """Trials to the rate RS_d in E2: from scratch vs. P1 + relearning (paper: 35 %)."""
    from navlearn.experiments.transfer import run_transfer

    cfg = _adapt_config(
        learn_trials=learn_trials, relearn_trials=relearn_trials, eval_trials=eval_trials,
        relearn_on=relearn_on, widen_on=widen_on, values=values, confirm=confirm,
        fallback_on=fallback_on, widen_stuck=widen_stuck,
    )  # fmt: skip
    _run_experiment(
        "transfer", run_transfer, as_json, quiet, out_dir=output, seeds=range(seeds), config=cfg,
        scratch_trials=scratch_trials, eval_every=eval_every, workers=workers,
        ray_address=ray_address, learn_config=_sweep_learn_config(eval_trials, noise, batch),
    )  # fmt: skip


def _feature_choice(values: tuple[str, ...], allowed: tuple, what: str) -> list:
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
@click.option("--trials", type=COUNT, default=5000, show_default=True,
              help="Trials every space learns for.")  # fmt: skip
@click.option("--world", default="E1", show_default=True, help="The world they learn in.")
@click.option("--max-states", type=COUNT, default=3060, show_default=True,
              help="The cap on every space's number of states.")  # fmt: skip
@click.option("--eval-every", type=COUNT, default=500, show_default=True)
@click.option("--image", "images", multiple=True, metavar="SET",
              help="Only these image sets (g_x, g_h, g_x+g_h); repeatable.")  # fmt: skip
@click.option("--range", "ranges", multiple=True, metavar="FEATURE",
              help="Only these range features (d_min, d_max, d_mean, d_diff, none).")  # fmt: skip
@click.option("--direction", "directions", multiple=True, metavar="FEATURE",
              help="Only these direction features (theta_min, ..., none).")  # fmt: skip
@click.option("--no-record", is_flag=True, help="Do not record the learning runs (faster).")
@friendly
def experiment_features(
    output: str,
    seeds: int,
    workers: int | None,
    ray_address: str | None,
    eval_trials: int,
    as_json: bool,
    quiet: bool,
    noise: str | None,
    batch: str,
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
    from navlearn.experiments.features import (
        DIRECTION_FEATURES,
        IMAGE_SETS,
        RANGE_FEATURES,
        feature_spaces,
        run_features,
    )

    img_names = {"+".join(s): s for s in IMAGE_SETS}
    for v in images:
        if v not in img_names:
            raise UserError(f"unknown image set {v!r} (known: {', '.join(img_names)})")
    spaces = feature_spaces(
        [img_names[v] for v in images] or IMAGE_SETS,
        _feature_choice(ranges, RANGE_FEATURES, "range"),
        _feature_choice(directions, DIRECTION_FEATURES, "direction"),
    )
    _run_experiment(
        "features", run_features, as_json, quiet, out_dir=output, seeds=range(seeds),
        spaces=spaces, world=world, check_worlds=(world,), trials=trials, max_states=max_states,
        learn_config=_sweep_learn_config(eval_trials, noise, batch, eval_every=eval_every),
        record=not no_record, workers=workers, ray_address=ray_address,
    )  # fmt: skip


@experiment_group.command("baselines")
@sweep_options
@click.option("--worlds", default="E1,E2,E3,E4,E5", show_default=True, help="The sequence.")
@click.option("--learn-trials", type=COUNT, default=20_000, show_default=True,
              help="Budget of every learning from scratch.")  # fmt: skip
@click.option("--relearn-trials", type=COUNT, default=5_000, show_default=True,
              help="Budget of naive transfer in every new world.")  # fmt: skip
@click.option("--no-record", is_flag=True, help="Do not record the evaluations.")
@friendly
def experiment_baselines(
    output: str,
    seeds: int,
    workers: int | None,
    ray_address: str | None,
    eval_trials: int,
    as_json: bool,
    quiet: bool,
    noise: str | None,
    batch: str,
    worlds: str,
    learn_trials: int,
    relearn_trials: int,
    no_record: bool,
) -> None:
    """Naive transfer and one policy per world: retention on earlier worlds, memory."""
    from navlearn.experiments.baselines import run_baselines

    cfg = _adapt_config(
        learn_trials=learn_trials, relearn_trials=relearn_trials, eval_trials=eval_trials
    )
    _run_experiment(
        "baselines", run_baselines, as_json, quiet, out_dir=output, seeds=range(seeds),
        worlds=_world_list(worlds), config=cfg, record=not no_record, workers=workers,
        ray_address=ray_address, learn_config=_sweep_learn_config(eval_trials, noise, batch),
    )  # fmt: skip


# -- repack and export (issue 17): recordings for other readers ----------------------


@main.command("repack")
@click.argument("recording", type=click.Path())
@click.option(
    "-o", "--output", required=True, type=click.Path(dir_okay=False), help="The file to write."
)
@click.option(
    "--compact",
    is_flag=True,
    help="Without MCAP message indexes: about half the bytes, but MCAP's indexed readers "
    "(@mcap/core, so Foxglove; the C++ library) refuse it.",
)
@click.option("--force", is_flag=True, help="Overwrite an existing output.")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object.")
@friendly
def repack_cmd(recording: str, output: str, compact: bool, force: bool, as_json: bool) -> None:
    """Rewrite a recording with message indexes (or --compact, without); a cut-off file
    becomes a complete one holding its complete episodes (salvaged)."""
    from navlearn.record.repack import repack

    r = repack(recording, output, message_indexes=not compact, force=force)
    what = "salvaged" if r.truncated else "repacked"
    _emit(
        r.__dict__,
        as_json,
        [
            f"{r.source}: {what} {r.episodes} episodes ({r.messages} messages, {r.chunks} chunks)"
            + (
                f"; cut off at byte {r.cut_at}, {r.dropped_chunks} chunk(s) of an unfinished "
                "episode dropped"
                if r.truncated
                else ""
            ),
            f"  wrote {r.output}: {r.bytes_out} bytes (from {r.bytes_in}), "
            + ("with message indexes" if r.message_indexes else "compact, no message indexes"),
        ],
    )


@main.command("export")
@click.argument("recordings", nargs=-1, required=True, type=click.Path())
@click.option(
    "-o",
    "--output",
    required=True,
    type=click.Path(dir_okay=False),
    help="The Parquet file to write: one row per decision.",
)
@click.option(
    "--episodes-table",
    "episodes_output",
    default=None,
    type=click.Path(dir_okay=False),
    help="Also write this Parquet file: one row per episode.",
)
@click.option("--force", is_flag=True, help="Overwrite existing outputs.")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object.")
@friendly
def export_cmd(
    recordings: tuple[str, ...],
    output: str,
    episodes_output: str | None,
    force: bool,
    as_json: bool,
) -> None:
    """Decisions (and episodes) of recordings as Parquet, for pandas, polars or DuckDB."""
    from navlearn.replay.export import export_parquet

    r = export_parquet(list(recordings), output, episodes_output=episodes_output, force=force)
    summary = {
        "output": r.output,
        "episodes_output": r.episodes_output,
        "decisions": r.decisions,
        "episodes": r.episodes,
        "row_groups": r.row_groups,
        "seconds": r.seconds,
        "recordings": [s.__dict__ for s in r.recordings],
    }
    lines = [
        f"{s.file}: {s.episodes} episodes, {s.decisions} decisions"
        + ("  (CUT OFF: exported the complete episodes)" if s.truncated else "")
        for s in r.recordings
    ]
    lines.append(f"  wrote {r.output} ({r.decisions} rows, {r.row_groups} row groups)")
    if r.episodes_output:
        lines.append(f"  wrote {r.episodes_output} ({r.episodes} rows)")
    _emit(summary, as_json, lines)


# -- view and plot (issue 5): readers of recordings -------------------------------------


def _episode_slice(value: str | None) -> Any:
    from navlearn.view.viewer import parse_episodes

    if value is not None and not value.strip():
        raise UserError(
            "--episodes: empty; give START:STOP, START:, :STOP or N (leave it out for all)"
        )
    try:
        return parse_episodes(value)
    except ValueError as exc:
        raise UserError(f"--episodes: {exc}") from None


@main.command("view")
@click.argument("recordings", nargs=-1, required=True, type=click.Path())
@click.option(
    "--episodes",
    default=None,
    metavar="START:STOP",
    help="Episodes of each recording to show, by position from 0, STOP excluded: 0:20, "
    "100:, :50 or 7.",
)
@click.option(
    "--stride",
    type=COUNT,
    default=1,
    show_default=True,
    help="Log every N-th decision (by its index in the file), for very long runs.",
)
@click.option(
    "--save",
    type=click.Path(dir_okay=False),
    default=None,
    help="Write an .rrd file (open it later with `rerun FILE`) instead of a viewer.",
)
@click.option("--web", is_flag=True, help="Serve a web viewer instead of the native one.")
@click.option(
    "--web-port",
    type=click.IntRange(1, 65535),
    default=9090,
    show_default=True,
    help="With --web: the port of the viewer's page.",
)
@click.option(
    "--grpc-port",
    type=click.IntRange(1, 65535),
    default=9876,
    show_default=True,
    help="With --web: the port the data is served on.",
)
@click.option(
    "--no-browser",
    is_flag=True,
    help="With --web: do not ask the system to open the page (it does where there is a display).",
)
@click.option("--force", is_flag=True, help="Overwrite an existing --save file.")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object.")
@friendly
def view_cmd(
    recordings: tuple[str, ...],
    episodes: str | None,
    stride: int,
    save: str | None,
    web: bool,
    web_port: int,
    grpc_port: int,
    no_browser: bool,
    force: bool,
    as_json: bool,
) -> None:
    """Show recordings in the rerun viewer (several side by side), or save them as .rrd."""
    import os

    from navlearn.view.viewer import view

    if save and web:
        raise UserError("--save and --web exclude each other")
    if web and web_port == grpc_port:
        raise UserError("--web-port and --grpc-port must differ")
    sel = _episode_slice(episodes)
    if save:
        from navlearn.validate import input_files, output_path

        output_path(save, force, input_files(*recordings))
    display = any(os.environ.get(v) for v in ("DISPLAY", "WAYLAND_DISPLAY", "WAYLAND_SOCKET"))
    s = view(
        list(recordings),
        episodes=sel,
        stride=stride,
        save=save,
        web=web,
        spawn=True,
        web_port=web_port,
        grpc_port=grpc_port,
        open_browser=not no_browser and (display or not sys.platform.startswith("linux")),
    )
    stream = s.pop("stream")  # keeps a web viewer's server alive while we wait
    where = save or s["url"] or "the rerun viewer"
    lines = [
        f"{r['path']}: {r['episodes']} episodes, {r['decisions']} decisions "
        f"({r['rows']} logged{', cut off' if r['truncated'] else ''})"
        + (f" as {r['prefix']}/" if r["prefix"] else "")
        for r in s["recordings"]
    ]
    lines.append(f"  sent to {where} in {s['seconds']:.1f} s")
    _emit(s, as_json, lines)
    if web:
        click.echo(f"serving the web viewer: open {s['web_url']} (Ctrl-C to stop)", err=True)
        try:
            while True:
                time.sleep(3600)
        except KeyboardInterrupt:
            pass
    del stream


@main.group("plot")
def plot_group() -> None:
    """Figures from recordings and tables, as PNG (matplotlib)."""


_plot_out = click.option(
    "-o", "--output", required=True, type=click.Path(dir_okay=False), help="The PNG to write."
)
_plot_force = click.option("--force", is_flag=True, help="Overwrite an existing PNG.")


def _plot_output(output: str, force: bool, inputs: tuple[str, ...]) -> None:
    """A PNG that is none of the inputs, and not an existing file without --force."""
    from navlearn.validate import input_files, output_path

    output_path(output, force, input_files(*inputs))


@plot_group.command("trajectories")
@click.argument("recordings", nargs=-1, required=True, type=click.Path())
@_plot_out
@click.option(
    "--episodes", default=None, metavar="START:STOP", help="Episodes to draw (default all)."
)
@_plot_force
@friendly
def plot_trajectories_cmd(
    recordings: tuple[str, ...], output: str, episodes: str | None, force: bool
) -> None:
    """Trajectories coloured by outcome, one panel per recording (paper Figure 6)."""
    from navlearn.view.plots import plot_trajectories

    _plot_output(output, force, recordings)
    s = plot_trajectories(list(recordings), output, episodes=_episode_slice(episodes))
    click.echo(f"wrote {output}: {s['panels']} panels, {s['episodes']} trajectories")


@plot_group.command("curve")
@click.argument("recordings", nargs=-1, required=True, type=click.Path())
@_plot_out
@_plot_force
@friendly
def plot_curve_cmd(recordings: tuple[str, ...], output: str, force: bool) -> None:
    """Greedy success rate against trials, from training recordings' results."""
    from navlearn.view.plots import curves_from_recordings, plot_learning_curves

    _plot_output(output, force, recordings)
    s = plot_learning_curves(curves_from_recordings(list(recordings)), output)
    click.echo(f"wrote {output}: {s['lines']} curves")


@plot_group.command("table2")
@click.argument("table", type=click.Path())
@_plot_out
@_plot_force
@friendly
def plot_table2_cmd(table: str, output: str, force: bool) -> None:
    """Success rates of policies P_i on worlds E_j as a heat map (paper Table 2)."""
    from navlearn.view.plots import load_table, plot_table2

    tables = (table, str(Path(table) / "table2.json")) if Path(table).is_dir() else (table,)
    _plot_output(output, force, tables)
    s = plot_table2(load_table(table), output)
    click.echo(f"wrote {output}: {s['rows']} policies x {s['columns']} worlds")


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
