"""The options several commands share, and :func:`bundle`, which hands a group of them to a
command as one argument.

Every default a library config holds is read from it (``LearnConfig``, ``RelearnConfig``,
``AdaptConfig``, the budgets of ``navlearn.learn.learner``), so the help shows the
library's own values and there is one place where each is written.
"""

from __future__ import annotations

import inspect
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import click
from click.core import ParameterSource

from navlearn.adapt.presets import PRESETS
from navlearn.adapt.rehearse import BY
from navlearn.adapt.relearn import RelearnConfig
from navlearn.adapt.sequence import AdaptConfig
from navlearn.cli.app import COUNT, SEED, Finite, UserError
from navlearn.codes import FAILURES
from navlearn.learn.learner import LearnConfig
from navlearn.sim.noise import NoiseError, NoiseSpec, resolve_noise
from navlearn.sim.world import BUILTIN_WORLDS

WORLDS = ",".join(BUILTIN_WORLDS)  # the default sequence of worlds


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


def outcomes(_ctx: Any, _param: Any, value: str) -> tuple[str, ...]:
    """A comma-separated list of failures (collided, timeout, out_of_field), checked."""
    names = tuple(dict.fromkeys(v.strip().upper() for v in value.split(",") if v.strip()))
    bad = [n for n in names if n not in FAILURES]
    if bad or not names:
        what = ", ".join(b.lower() for b in bad) or repr(value)
        raise click.BadParameter(f"{what}: choose from {', '.join(f.lower() for f in FAILURES)}")
    return names


def sequence_option(help: str) -> Callable:
    """--worlds: a sequence of worlds, comma-separated (read with :func:`world_list`)."""
    return click.option("--worlds", default=WORLDS, show_default=True, help=help)


def file_option(name: str, dest: str, help: str, **kw: Any) -> Callable:
    """An optional file to read or write, none by default."""
    return click.option(name, dest, type=click.Path(dir_okay=False, **kw), default=None, help=help)


def world_list(worlds: str) -> list[str]:
    """--worlds: the names, comma-separated."""
    names = [w.strip() for w in worlds.split(",") if w.strip()]
    if not names:
        raise UserError("--worlds needs at least one world")
    return names


def adapt_config(**kw: Any) -> AdaptConfig:
    """An AdaptConfig of the given options (None: the config's default), with
    --consolidate's check said in the options' names. ``preset`` (a name of
    ``adapt.presets.PRESETS``) sets the options the command line left at their
    defaults."""
    preset = kw.pop("preset", None)
    if preset is not None:
        ctx = click.get_current_context(silent=True)
        for name, value in PRESETS[preset].items():
            source = ctx.get_parameter_source(name) if ctx is not None else None
            if source in (None, ParameterSource.DEFAULT, ParameterSource.DEFAULT_MAP):
                kw[name] = value
    if kw.get("consolidate") and (kw.get("judge_drop") is None or kw.get("values") != "all"):
        raise UserError("--consolidate needs --judge-drop and --values all")
    if kw.get("rehearse") and kw.get("judge_drop") is None:
        raise UserError("--rehearse needs --judge-drop (the earlier worlds it rehearses)")
    return AdaptConfig(**{k: v for k, v in kw.items() if v is not None})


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


def adapt_budgets(*names: str) -> Callable:
    """Budget options whose defaults are AdaptConfig's fields of the same names; as
    ``budgets``, a dict of those names."""
    fields = [name[2:].replace("-", "_") for name in names]
    options = [
        budget_option(n, getattr(AdaptConfig, f)) for n, f in zip(names, fields, strict=True)
    ]
    return bundle("budgets", dict, *options)


def beta_option(help: str | None = None) -> Callable:
    """--beta, the adaptability rate of eq. (2)."""
    return shown("--beta", Finite(0, 1), RelearnConfig.beta, help)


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


def values_option(default: str) -> Callable:
    """--values: where relearning updates Q (relearning.relearn's ``values``)."""
    return shown(
        "--values",
        click.Choice(["s_r", "all"]),
        default,
        "Where relearning updates Q: s_r (SPEC 4: only in S_r and S_u) or all (also "
        "Q(s, P(s)) elsewhere, so relearned states bootstrap from what P's actions are "
        "worth in this world; the policy still changes only in S_r and S_u, and "
        "q_policy.npy is handed on; docs/REPRODUCTION.md).",
    )


# --relearn-on and --widen-on: which failures make S_r, and which widen it; --values: where
# the relearning updates Q; --confirm: when it stops; --fallback-on: S_r when there are no
# collisions; as ``s_r``, a dict of AdaptConfig's names
s_r_options = bundle(
    "s_r",
    dict,
    click.option(
        "--relearn-on",
        default=",".join(RelearnConfig.s_r_from).lower(),
        show_default=True,
        callback=outcomes,
        help="The failures whose last k states make S_r, comma-separated: collided "
        "(SPEC 4), timeout, out_of_field (the paper's 'states where it fails').",
    ),
    click.option(
        "--widen-on",
        default=None,
        callback=lambda c, p, v: None if v is None else outcomes(c, p, v),
        help="The failures of relearning episodes whose last k states widen S_r between "
        "evaluations [default: those of --relearn-on].",
    ),
    values_option(RelearnConfig.values),
    budget_option(
        "--confirm",
        RelearnConfig.confirm,
        "Stop relearning once this many evaluations in a row reach RS_d (1: the "
        f"first, SPEC 4; an evaluation on {LearnConfig.eval_trials} starts is about +-2 "
        "points).",
    ),
    click.option(
        "--fallback-on",
        default=None,
        callback=lambda c, p, v: () if v is None else outcomes(c, p, v),
        help="The failures whose last k states make S_r when those of --relearn-on give "
        "none (e.g. timeout: a world P fails only by looping) [default: none].",
    ),
    shown(
        "--widen-stuck",
        click.IntRange(0, 10_000),
        RelearnConfig.widen_stuck,
        "After this many evaluations in a row without a new best, widen S_r by the "
        "relearning's time-outs too (0: never).",
    ),
    shown(
        "--explore-again",
        click.IntRange(0, 10_000),
        RelearnConfig.explore_again,
        "Once epsilon has decayed, after this many evaluations in a row without a new "
        "best, start the relearning's exploration schedule again (0: never).",
    ),
)

# --preset: named settings; --cycles, --drop and --reference: how often a world is
# relearned, the fall that is a change, and the rate it is a fall from; --judge-drop: what
# it must keep elsewhere, and --consolidate and --rehearse: how; as ``cycle``, a dict of
# AdaptConfig's names (and ``preset``, for adapt_config)
cycle_options = bundle(
    "cycle",
    dict,
    click.option(
        "--preset",
        type=click.Choice(list(PRESETS)),
        default=None,
        help="Named settings (navlearn/adapt/presets.py): paper (SPEC 4, the defaults) "
        "or rehearsed (what meets Table 2's targets under noise; not the paper's method, "
        "docs/REPRODUCTION.md). An option given beside it wins.",
    ),
    shown(
        "--cycles",
        click.IntRange(1, 100),
        AdaptConfig.cycles,
        "Apply-and-relearn cycles per world at most: after a relearning, P is applied "
        "in the same world again under the monitor, against the same RS_p, and relearned "
        "while it still falls short (the paper's step 6, 'go to 3').",
    ),
    shown(
        "--drop",
        Finite(0.01, 0.99),
        AdaptConfig.drop,
        "The fall of the success rate below RS_p that the change monitor looks for.",
    ),
    shown(
        "--reference",
        click.Choice(["previous", "rs"]),
        AdaptConfig.reference,
        "RS_p, the rate the monitor compares P against and relearning aims at: "
        "previous (the rate P had in the world before, SPEC 4) or rs (the pre-specified "
        "rate RS that ended learning in the first world, for every world).",
    ),
    rate_option(
        "--judge-drop",
        "Judge each relearning on the earlier worlds too: the relearned policy must "
        "keep in each the rate P had there less this much, or rank below one that does "
        "(not the paper's method; docs/REPRODUCTION.md) [default: its own world only].",
    ),
    click.option(
        "--consolidate",
        is_flag=True,
        default=AdaptConfig.consolidate,
        help="With --judge-drop and --values all: when a relearned policy reaches RS_d "
        "but misses a floor, give P's action back, a few states at a time, to the "
        "relearned states the earlier worlds fail through, while RS_d holds (not the "
        "paper's method; docs/REPRODUCTION.md).",
    ),
    shown(
        "--rehearse",
        click.IntRange(0, 100),
        AdaptConfig.rehearse,
        "With --judge-drop: episodes in the earlier worlds before each relearning "
        "trial, learned by the same agent and recorded beside the relearning, one "
        "recording per world (not the paper's method; docs/REPRODUCTION.md).",
    ),
    shown(
        "--rehearse-by",
        click.Choice(list(BY)),
        AdaptConfig.rehearse_by,
        "Which earlier world a rehearsal episode runs in: drawn by how far each fell "
        "below its floor at the last evaluation (in turn when none did), or in turn.",
    ),
)
