"""The method's settings on the command line: ``--preset``, ``--config``, ``--set``,
``--print-config``, and one option per setting, made from the settings' dataclasses.

A command decorated with :func:`settings_options` gets the resolved run as ``run_file``
(a :class:`~navlearn.adapt.runfile.RunFile`). Each setting's option (``--beta``,
``--relearn-trials``...) is hidden from ``--help`` unless the command shows it; every
one is in ``--print-config``, and each extension also has ``--no-SECTION`` (and
``--SECTION`` where no setting's option has that name) to turn it off or on.
"""

from __future__ import annotations

import difflib
import functools
import tomllib
from collections.abc import Callable
from typing import Any

import click

from navlearn.adapt.runfile import RUNS, RunFileError, method_of, preset_names, resolve
from navlearn.cli.app import UserError
from navlearn.settings import Rule, Section, SettingError, all_sections, check_value

_PREFIX = "setting__"

SETTINGS_EPILOG = (
    "Every setting has its own option too, hidden here: navlearn {kind} --print-config lists "
    "them all with their help, and --set SECTION.KEY=VALUE or --no-SECTION changes one. "
    "--batch off (the scalar simulator) and --writer inline|process change how it runs, "
    "not what it records."
)


def _sections(kind: str) -> list[tuple[type[Section], bool]]:
    """(section, optional) of a kind's run file, [run] first (not the bare container)."""
    out: list[tuple[type[Section], bool]] = [(RUNS[kind], False)]
    optional = {
        sub.name for _, cls in all_sections(method_of(kind)) for _, sub, o in cls.nested() if o
    }
    for name, cls in all_sections(method_of(kind)):
        if kind == "relearn" or name != "adapt":
            out.append((cls, name in optional))
    return out


def _click_type(tp: Any) -> Any:
    text = str(tp)
    if "bool" in text:
        return None
    if "int" in text:
        return click.INT
    if "float" in text:
        return click.FLOAT
    return click.STRING


def _options(kind: str, shown: tuple[str, ...]) -> tuple[list[click.Option], dict[str, Any]]:
    """The options of every setting of ``kind``'s run file; {dest: (section, key, type,
    rule, flag) or (section, None, on)}."""
    opts: list[click.Option] = []
    dests: dict[str, Any] = {}
    for cls, optional in _sections(kind):
        flags = set()
        for key, tp, rule, help_ in cls.keys():
            flag = cls.option(key)
            flags.add(flag)
            dest = f"{_PREFIX}{cls.name}__{key}"
            dests[dest] = (cls.name, key, tp, rule, flag)
            hidden = flag not in shown
            help_ = help_[:1].upper() + help_[1:] + "."
            if _click_type(tp) is None:
                no = "--no-" + flag[2:]
                opts.append(
                    click.Option([f"{flag}/{no}", dest], default=None, help=help_, hidden=hidden)
                )
            else:
                opts.append(click.Option([flag, dest], type=_click_type(tp), default=None,
                                         help=help_, hidden=hidden))  # fmt: skip
        if optional:
            on = "--" + cls.name.replace("_", "-")
            dest = f"{_PREFIX}{cls.name}"
            dests[dest] = (cls.name, None, None, None, on)
            what = f"Turn [{cls.name}] on or off: {cls.about()}"
            if on in flags:  # a setting's option turns it on
                opt = click.Option([f"--no-{on[2:]}", dest], is_flag=True, flag_value=False,
                                   default=None, hidden=True, help=what)  # fmt: skip
            else:
                opt = click.Option(
                    [f"{on}/--no-{on[2:]}", dest], default=None, hidden=True, help=what
                )
            opts.append(opt)
    return opts, dests


def _value(tp: Any, rule: Rule, raw: Any, flag: str) -> Any:
    """A typed option's value as the setting takes it (a list from commas), checked."""
    if isinstance(raw, str) and "tuple" in str(tp):
        raw = [v.strip() for v in raw.split(",") if v.strip()]
    try:
        return check_value(tp, rule, raw, flag)
    except SettingError as exc:  # a bad value of an option: a usage error, as click's own
        raise click.UsageError(str(exc)) from None


def _set_pairs(pairs: tuple[str, ...], kind: str) -> dict[str, Any]:
    """``--set section.key=value`` (a TOML value, or a bare word as a string; ``section=on``
    or ``=off`` for an extension)."""
    keys = {
        (cls.name, k): (tp, rule) for cls, _ in _sections(kind) for k, tp, rule, _ in cls.keys()
    }
    optional = {cls.name for cls, o in _sections(kind) if o}
    out: dict[str, Any] = {}
    for pair in pairs:
        name, eq, text = pair.partition("=")
        section, _, key = name.strip().partition(".")
        where = f"--set {name.strip()}"
        if not eq:
            raise UserError(
                f"--set {pair}: SECTION.KEY=VALUE (navlearn {kind} --print-config lists them)"
            )
        if not key and section in optional:
            if text.strip() not in ("on", "off"):
                raise UserError(f"{where}: on or off, not {text.strip()!r}")
            out[section] = {} if text.strip() == "on" else None
            continue
        if (section, key) not in keys:
            names = [f"{s}.{k}" for s, k in keys]
            close = difflib.get_close_matches(name.strip(), names, n=1)
            hint = f"; did you mean {close[0]}?" if close else ""
            raise UserError(f"{where}: no such setting{hint} (navlearn {kind} --print-config)")
        try:
            value = tomllib.loads(f"v = {text}")["v"]
        except tomllib.TOMLDecodeError:
            value = text.strip()
        tp, rule = keys[(section, key)]
        out[f"{section}.{key}"] = _value(tp, rule, value, where)
    return out


def settings_options(kind: str, shown: tuple[str, ...] = ()) -> Callable:
    """Add a kind's settings options to a command, which gets ``run_file``. ``shown``: the
    setting options its ``--help`` lists."""
    opts, dests = _options(kind, shown)
    common = [
        click.Option(["--preset"], metavar="NAME", default=None,
                     help="Named settings: " + ", ".join(preset_names()) + " (navlearn presets) [default: paper]."),
        click.Option(["--config", "config_file"], metavar="FILE", default=None,
                     help="A run file (TOML) with the settings: one that --print-config printed, or "
                     "one that says preset = NAME and what it changes."),
        click.Option(["--set", "set_pairs"], metavar="SECTION.KEY=VALUE", multiple=True,
                     help="Change one setting (repeatable), e.g. --set relearn.beta=0.3."),
        click.Option(["--print-config"], is_flag=True,
                     help="Print the resolved run file (every setting, with its help) and exit."),
    ]  # fmt: skip

    def decorate(fn: Callable) -> Callable:
        @functools.wraps(fn)
        def command(*args: Any, **kw: Any) -> Any:
            overrides: dict[str, Any] = {}
            for dest, (section, key, tp, rule, flag) in dests.items():
                raw = kw.pop(dest)
                if raw is None:
                    continue
                if key is None:
                    overrides[section] = {} if raw else None
                else:
                    overrides[f"{section}.{key}"] = _value(tp, rule, raw, flag)
            overrides.update(_set_pairs(kw.pop("set_pairs"), kind))
            name, file = kw.pop("preset"), kw.pop("config_file")
            try:
                rf = resolve(kind, preset_name=name, config_file=file, overrides=overrides)
            except RunFileError as exc:
                raise UserError(str(exc)) from None
            if kw.pop("print_config"):
                click.echo(rf.toml(), nl=False)
                return None
            return fn(*args, run_file=rf, **kw)

        params = getattr(fn, "__click_params__", [])
        command.__click_params__ = [*params, *reversed(opts), *reversed(common)]  # type: ignore[attr-defined]
        return command

    return decorate
