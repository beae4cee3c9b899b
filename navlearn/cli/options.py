"""The options several commands share, and :func:`bundle`, which hands a group of them to a
command as one argument.

Every default a library config holds is read from it (``LearnConfig``, the budgets of
``navlearn.learn.learner``), so the help shows the library's own values and there is one
place where each is written; the method's settings are :mod:`navlearn.cli.settings`'.
"""

from __future__ import annotations

import inspect
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import click

from navlearn.cli.app import COUNT, SEED, Finite
from navlearn.learn.learner import LearnConfig
from navlearn.sim.noise import NoiseError, NoiseSpec, resolve_noise


def default_of(fn: Callable, name: str) -> Any:
    """The default of parameter ``name`` of library function ``fn``."""
    return inspect.signature(fn).parameters[name].default


def shown(name: str, type: Any, default: Any, help: str | None = None, **kw: Any) -> Callable:
    """An option whose default --help shows."""
    return click.option(name, type=type, default=default, show_default=True, help=help, **kw)


def bundle(name: str, build: Callable[..., Any], *options: Callable) -> Callable:
    """Add ``options`` to a command, whose values reach it as one argument,
    ``name=build(**values)``."""
    names = []
    for option in options:

        def probe() -> None: ...

        option(probe)
        names.append(probe.__click_params__[0].name)  # type: ignore[attr-defined]

    def decorate(fn: Callable) -> Callable:
        def command(*args: Any, **kwargs: Any) -> Any:
            kwargs[name] = build(**{n: kwargs.pop(n) for n in names})
            return fn(*args, **kwargs)

        command.__doc__, command.__name__ = fn.__doc__, fn.__name__
        command.__click_params__ = getattr(fn, "__click_params__", [])  # type: ignore[attr-defined]
        for option in reversed(options):
            command = option(command)
        return command

    return decorate


def file_option(name: str, dest: str, help: str, **kw: Any) -> Callable:
    """An optional file to read or write, none by default."""
    return click.option(name, dest, type=click.Path(dir_okay=False, **kw), default=None, help=help)


def _noise_value(_ctx: Any, _param: Any, value: str | None) -> str | None:
    """--noise checked as it is read (a bad file or key is one line); kept as typed."""
    if value is not None:
        try:
            resolve_noise(value)
        except NoiseError as exc:
            raise click.BadParameter(str(exc)) from None
    return value


def noise_spec(value: str | None) -> NoiseSpec | None:
    """A checked --noise value as a NoiseSpec (None: not given)."""
    return resolve_noise(value)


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


writer_option = shown(
    "--writer",
    click.Choice(["auto", "inline", "process"]),
    "auto",
    "Where episodes are encoded and written: in this process, in a writer "
    "process beside it (on another core), or the latter when there are two cores.",
)
batch_option = shown(
    "--batch",
    click.Choice(["on", "off"]),
    "on",
    "Evaluate and apply fixed policies with the batched simulator (all starts at "
    "once, the same episodes) or, off, with the scalar pymunk env one episode at a time.",
)
# how a method's run runs (the same recordings either way), hidden from its short --help
batch_hidden = shown(
    "--batch", click.Choice(["on", "off"]), "on", "The batched simulator for evaluations.",
    hidden=True,
)  # fmt: skip
writer_hidden = shown(
    "--writer", click.Choice(["auto", "inline", "process"]), "auto",
    "Where episodes are encoded and written.", hidden=True,
)  # fmt: skip
json_option = click.option("--json", "as_json", is_flag=True, help="Print one JSON object.")
quiet_option = click.option("--quiet", "-q", is_flag=True, help="No progress bar.")
force_option = click.option("--force", is_flag=True, help="Overwrite an existing recording.")


def budget_option(name: str, default: int, help: str | None = None) -> Callable:
    """A trial budget (or count) from 1, its default shown."""
    return shown(name, COUNT, default, help)


def rate_option(name: str, help: str, dest: str | None = None) -> Callable:
    """A success rate (or fall of one) from 0 to 1, none by default."""
    return click.option(name, *filter(None, [dest]), type=Finite(0, 1), default=None, help=help)


def output_option(help: str, folder: bool = False, **kw: Any) -> Callable:
    """-o/--output: the file (or, ``folder``, the folder) to write, required unless ``kw``
    gives a default."""
    kw.setdefault("required", "default" not in kw)
    path = click.Path(file_okay=False) if folder else click.Path(dir_okay=False)
    return click.option("-o", "--output", "output", type=path, help=help, **kw)


def seed_option(help: str | None = None) -> Callable:
    """--seed, from 0."""
    return click.option("--seed", type=SEED, default=0, show_default=True, help=help)


@dataclass(frozen=True)
class Recorded:
    """The options of a recorded run (train, run): its noise, simulator, output, seed,
    printing and writer."""

    noise: str | None
    batch: str
    output: str
    force: bool
    seed: int
    as_json: bool
    quiet: bool
    writer: str

    def learn_config(self, **kw: Any) -> LearnConfig:
        """The learner's settings with this run's noise and simulator."""
        return LearnConfig(noise=noise_spec(self.noise), batch=self.batch == "on", **kw)


def recorded_options(noise_default: str) -> Callable:
    """--noise, --batch, -o, --force, --seed, --json, --quiet and --writer, as ``run``."""
    return bundle(
        "run",
        Recorded,
        noise_option(noise_default),
        batch_option,
        output_option("The recording to write (.mcap)."),
        force_option,
        seed_option("Run seed."),
        json_option,
        quiet_option,
        writer_option,
    )
