"""The ``navlearn`` group: its commands (loaded lazily), its option types and how every
command ends.

Every command ends in one of three ways (docs/design.md, "Hostile input"), and
:class:`Main` enforces it for all of them: success; a one-line ``navlearn: error: WHAT:
WHY`` on stderr with a non-zero exit code; or, on SIGINT/SIGTERM, exit 130/143 with a
line saying what was kept. Never a traceback (``NAVLEARN_TRACEBACK=1`` shows one for an
unexpected error), and a closed stdout pipe ends quietly.

The commands live in modules by job (simulate, recordings, view, adapt, experiments,
worlds) that import the library at their top; :class:`Main` imports a command's module
only when that command runs or shows its ``--help`` (click's "Lazily Loading
Subcommands"), so ``navlearn --help`` loads none of them: it lists the summaries in
:data:`COMMANDS`.
"""

from __future__ import annotations

import importlib
import json
import math
import os
import signal
import sys
from pathlib import Path
from typing import Any

import click
from click.exceptions import NoSuchCommand

from navlearn.cli import quiet_stop
from navlearn.errors import EXPECTED
from navlearn.jsonvalues import jsonable
from navlearn.validate import printable

# name -> (module:attribute of the command, the first paragraph of its help, which
# ``navlearn --help`` lists without importing the module; a test holds them equal)
COMMANDS: dict[str, tuple[str, str]] = {
    "adapt": (
        "navlearn.cli.adapt:adapt_cmd",
        "The whole algorithm over a sequence of worlds; writes Table 2 into the run folder.",
    ),
    "dataset": (
        "navlearn.cli.dataset:dataset_cmd",
        "Recordings of one world as a Minari dataset, for offline RL (minari, d3rlpy).",
    ),
    "demo": (
        "navlearn.cli.simulate:demo_cmd",
        "The whole loop on the built-in worlds: learn, apply, relearn, view, plot.",
    ),
    "evaluate": (
        "navlearn.cli.memory:evaluate_cmd",
        "A policy's success rate in each recorded world, estimated from its recordings.",
    ),
    "experiment": (
        "navlearn.cli.experiments:experiment_group",
        "The paper's experiments (section 5) as resumable sweeps over seeds.",
    ),
    "export": (
        "navlearn.cli.recordings:export_cmd",
        "Decisions (and episodes) of recordings as Parquet, for pandas, polars or DuckDB.",
    ),
    "inspect": (
        "navlearn.cli.recordings:inspect_cmd",
        "Channels, episodes, outcomes, success rate, phase, world, noise and lineage of a "
        "recording.",
    ),
    "plot": (
        "navlearn.cli.view:plot_group",
        "Figures from recordings and tables, as PNG (matplotlib).",
    ),
    "presets": (
        "navlearn.cli.adapt:presets_cmd",
        "The named settings (--preset NAME): what each is and what it needs.",
    ),
    "rebuild": (
        "navlearn.cli.recordings:rebuild_cmd",
        "Rebuild the Q-table from recordings alone (faithful replay, or --offline batch).",
    ),
    "relearn": (
        "navlearn.cli.adapt:relearn_cmd",
        "The adaptation step: relearn P around its collisions, from a recording of P in a world.",
    ),
    "repack": (
        "navlearn.cli.recordings:repack_cmd",
        "Rewrite a recording with message indexes (or --compact, without); a cut-off file "
        "becomes a complete one holding its complete episodes (salvaged).",
    ),
    "run": (
        "navlearn.cli.simulate:run_cmd",
        "Apply a fixed policy (greedy, no learning), recording every episode.",
    ),
    "states": (
        "navlearn.cli.recordings:states_cmd",
        "The collision-adjacent states S_r (with counts) and the never-experienced states S_u.",
    ),
    "table": (
        "navlearn.cli.adapt:table_cmd",
        "Rebuild Table 2 from the recordings of an adapt run folder alone.",
    ),
    "train": (
        "navlearn.cli.simulate:train_cmd",
        "Learn in a world by Q-learning, recording every episode to MCAP.",
    ),
    "view": (
        "navlearn.cli.view:view_cmd",
        "Show recordings in the rerun viewer (several side by side), or save them as .rrd.",
    ),
    "worlds": (
        "navlearn.cli.worlds:worlds",
        "List the built-in worlds, or describe WORLD (a built-in name or a world file).",
    ),
}


def printable_text(text: str) -> str:
    """``text`` with the control characters of every line escaped (names and paths from
    files), its line breaks kept."""
    return "\n".join(printable(line) for line in text.split("\n"))


class UserError(click.ClickException):
    """An expected failure: printed as one line, exit code 1."""

    def show(self, file: Any = None) -> None:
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
    """The ``navlearn`` group: the one place where every command's ending is decided (the
    library's expected errors and OSErrors become one line here, for every command), and
    where a command's module is imported, on demand (``lazy``: name -> (module:attribute,
    summary))."""

    def __init__(
        self, *args: Any, lazy: dict[str, tuple[str, str]] | None = None, **kwargs: Any
    ) -> None:
        super().__init__(*args, **kwargs)
        self.lazy = dict(lazy or {})

    def list_commands(self, ctx: click.Context) -> list[str]:
        return sorted({*super().list_commands(ctx), *self.lazy})

    def get_command(self, ctx: click.Context, cmd_name: str) -> click.Command | None:
        if cmd_name in self.lazy and cmd_name not in self.commands:
            module, attribute = self.lazy[cmd_name][0].split(":")
            self.add_command(getattr(importlib.import_module(module), attribute), cmd_name)
        return super().get_command(ctx, cmd_name)

    def resolve_command(
        self, ctx: click.Context, args: list[str]
    ) -> tuple[str | None, click.Command | None, list[str]]:
        try:
            return super().resolve_command(ctx, args)
        except NoSuchCommand as exc:  # click suggests from the loaded commands: all of them
            raise NoSuchCommand(
                exc.command_name, possibilities=self.list_commands(ctx), ctx=ctx
            ) from None

    def format_commands(self, ctx: click.Context, formatter: click.HelpFormatter) -> None:
        # the summaries, so that listing the commands imports none of their modules
        names = self.list_commands(ctx)
        limit = formatter.width - 6 - max(map(len, names))
        rows = [
            (n, click.Command(n, help=self.lazy[n][1]).get_short_help_str(limit))
            if n in self.lazy and n not in self.commands
            else (n, self.commands[n].get_short_help_str(limit))
            for n in names
        ]
        with formatter.section("Commands"):
            formatter.write_dl(rows)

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
        # the command's start made Ctrl-C quiet while it imported (navlearn.cli.__main__):
        # from here on KeyboardInterrupt is handled above
        if signal.getsignal(signal.SIGINT) is quiet_stop:
            signal.signal(signal.SIGINT, signal.default_int_handler)
            signal.signal(signal.SIGTERM, signal.SIG_DFL)
        standalone = kwargs.pop("standalone_mode", True)
        try:
            # click types main() by overloads on standalone_mode, which *args cannot match
            rv = super().main(*args, standalone_mode=False, **kwargs)  # type: ignore[call-overload]
        except click.UsageError as exc:  # a bad or missing flag or value: one line too
            # the command as a user types it, whatever the program was invoked as
            where = " ".join(["navlearn", *(exc.ctx.command_path.split()[1:] if exc.ctx else [])])
            if not standalone:
                raise
            # "navlearn: error: navlearn train: ..." names the command; the group itself
            # (an unknown command) is already named by the prefix
            command = "" if where == "navlearn" else f"{printable_text(where)}: "
            click.echo(
                f"navlearn: error: {command}"
                f"{printable_text(exc.format_message())} (see {where} --help)",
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


def _os_error_text(exc: OSError) -> str:
    """An OSError as "path: what the system said", not "[Errno 20] ...: 'path'"."""
    if isinstance(exc, FileExistsError) and exc.filename and Path(exc.filename).is_file():
        return f"{exc.filename}: a file where a folder should be"  # mkdir of an output's folder
    if exc.filename is not None and exc.strerror:
        where = exc.filename if exc.filename2 is None else f"{exc.filename} -> {exc.filename2}"
        return f"{where}: {exc.strerror}"
    return str(exc)


def emit(summary: Any, as_json: bool, lines: list[str]) -> None:
    """A command's result: one JSON object, or its lines with control characters escaped."""
    if as_json:
        click.echo(json.dumps(jsonable(summary), default=str))
    else:
        for line in lines:  # names and paths from files: control characters escaped
            click.echo(printable_text(line))


def interrupt_code(flag: Any) -> int:
    """128 + the signal that stopped the run (130 for Ctrl-C, 143 for SIGTERM)."""
    return 128 + (getattr(flag, "signal", None) or 2)


@click.group(cls=Main, lazy=COMMANDS, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(package_name="navlearn")
def main() -> None:
    """navlearn: learn, record, replay and adapt robot navigation policies (Minato & Asada)."""
