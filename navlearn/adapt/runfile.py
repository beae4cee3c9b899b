"""Run files and presets: a run's whole settings as TOML (``--config``, ``--print-config``,
``--preset``).

A run file has a ``kind`` (``adapt``, ``relearn`` or ``table2``), a ``[run]`` table (what
to run: worlds, seed, noise...) and one table per section of the method's settings
(:class:`~navlearn.adapt.sequence.AdaptConfig`): the paper's loop (``[learn]``,
``[monitor]``, ``[evaluation]``, ``[relearn]``) and each extension that is on. A preset
is a run file without ``kind`` or ``[run]``, shipped in ``navlearn/adapt/presets/``; a
file with ``preset = "NAME"`` gives only what it changes from that preset. Every run
folder keeps its resolved file (``run.toml``) and every recording its text (metadata
record ``navlearn.run``), and the file runs the same run again.
"""

from __future__ import annotations

import dataclasses
import difflib
import tomllib
from dataclasses import dataclass
from functools import cache
from importlib import resources
from pathlib import Path
from typing import Any

from navlearn.adapt.config import AdaptConfig, RelearnConfig
from navlearn.settings import (
    Section,
    SettingError,
    all_sections,
    from_tables,
    setting,
    tables_toml,
    to_tables,
)
from navlearn.sim.noise import DEFAULT, OFF, NoiseSpec
from navlearn.tomlfile import parse_toml, read_toml

KINDS = ("adapt", "relearn", "table2")
RUN_FILE = "run.toml"  # a run folder's resolved settings
TOP_KEYS = ("kind", "preset", "about", "needs")


class RunFileError(ValueError):
    """A run file or setting that cannot be used: ``FILE: KEY: what is allowed``."""


@dataclass(frozen=True)
class AdaptRun(Section):
    """What ``adapt`` runs: its worlds, seed and noise."""

    name = "run"
    worlds: tuple[str, ...] = setting(
        ("E1", "E2", "E3", "E4", "E5"), nonempty=True, flag="--worlds"
    )
    """the sequence of worlds: built-in names or world files"""
    seed: int = setting(0, min=0, max=2**63 - 1, flag="--seed")
    """the run seed: every random draw comes from it"""
    noise: str | None = setting(None, flag="--noise")
    """the robot's noise: off, default or a TOML file with a [noise] table (not set: the
    first world's own)"""


@dataclass(frozen=True)
class RelearnRun(Section):
    """What ``relearn`` runs: its seed, noise, world and RS_p."""

    name = "run"
    seed: int = setting(0, min=0, max=2**63 - 1, flag="--seed")
    """the run seed"""
    noise: str | None = setting(None, flag="--noise")
    """the robot's noise: off, default or a TOML file (not set: that of the recording)"""
    world: str | None = setting(None, flag="--world")
    """relearn in this world (not set: the recording's)"""
    rs_prev: float | None = setting(None, min=0.0, max=1.0, flag="--rs-prev")
    """RS_p, when the recording's lineage does not hold it"""


@dataclass(frozen=True)
class Table2Run(Section):
    """What ``experiment table2`` runs: its worlds, seeds and noise."""

    name = "run"
    worlds: tuple[str, ...] = setting(
        ("E1", "E2", "E3", "E4", "E5"), nonempty=True, flag="--worlds"
    )
    """the sequence of worlds"""
    seeds: int = setting(5, min=1, max=100_000, flag="--seeds")
    """seeds 0..N-1, one adapt run each"""
    noise: str = setting("default", flag="--noise")
    """the robot's noise: off, default or a TOML file"""


RUNS: dict[str, type[Section]] = {"adapt": AdaptRun, "relearn": RelearnRun, "table2": Table2Run}


def method_of(kind: str) -> type[Section]:
    """The settings a kind of run takes: relearn those of one relearning."""
    return RelearnConfig if kind == "relearn" else AdaptConfig


@dataclass(frozen=True)
class RunFile:
    """A resolved run: its kind, what it runs, its settings, and the preset it came from."""

    kind: str
    run: Any
    """an AdaptRun, RelearnRun or Table2Run"""
    config: Any
    """an AdaptConfig (adapt, table2) or a RelearnConfig (relearn)"""
    preset: str | None = None

    def tables(self) -> dict[str, dict[str, Any]]:
        """The run file's tables, [run] first."""
        return {"run": to_tables(self.run)["run"], **_method_tables(self.config)}

    def toml(self) -> str:
        """The resolved run file's text."""
        what = f"# a navlearn {_command(self.kind)} run file: every setting, with its help"
        head = [what, f'kind = "{self.kind}"']
        docs = dict(all_sections(method_of(self.kind)))
        docs["run"] = RUNS[self.kind]
        return "\n".join(head) + "\n\n" + tables_toml(self.tables(), docs)


def _method_tables(config: Section) -> dict[str, dict[str, Any]]:
    """A config's tables, without the tables of sections that have no keys of their own
    and are always there (``[adapt]``)."""
    return {name: t for name, t in to_tables(config).items() if t or name not in _BARE_CONTAINERS}


_BARE_CONTAINERS = {"adapt"}


# -- presets ---------------------------------------------------------------------------


@cache
def _preset_text(name: str) -> str:
    try:
        return resources.files("navlearn.adapt.presets").joinpath(f"{name}.toml").read_text()
    except FileNotFoundError:
        raise RunFileError(_unknown_preset(name)) from None


def preset_names() -> list[str]:
    """The shipped presets, ``paper`` first."""
    names = sorted(
        p.name[:-5] for p in resources.files("navlearn.adapt.presets").iterdir()
        if p.name.endswith(".toml")
    )  # fmt: skip
    return sorted(names, key=lambda n: (n != "paper", n != "paper-strict", n))


def _unknown_preset(name: str) -> str:
    close = difflib.get_close_matches(name, preset_names(), n=1)
    hint = f"; did you mean {close[0]}?" if close else ""
    return f"{name!r}: no such preset (navlearn presets lists {', '.join(preset_names())}){hint}"


def preset_info(name: str) -> dict[str, str]:
    """A preset's ``about`` and ``needs`` lines."""
    data = tomllib.loads(_preset_text(name))
    return {"about": str(data.get("about", "")), "needs": str(data.get("needs", ""))}


def preset(name: str) -> AdaptConfig:
    """The settings of a shipped preset."""
    data = parse_toml(_preset_text(name), f"preset {name}", RunFileError)
    return _config(data, f"preset {name}", "adapt", None)


# -- reading and resolving -------------------------------------------------------------


def _config(data: dict[str, Any], where: str, kind: str, base: Any) -> Any:
    """The method's settings of parsed run-file ``data`` (over ``base``), checked."""
    tables = {k: v for k, v in data.items() if k not in TOP_KEYS and k != "run"}
    method = method_of(kind)
    known = {name for name, _ in all_sections(method)} - _BARE_CONTAINERS
    for key, value in tables.items():
        if key not in known and not (kind == "relearn" and key in _ADAPT_ONLY):
            close = difflib.get_close_matches(key, sorted(known), n=1)
            hint = f" (did you mean [{close[0]}]?)" if close else ""
            raise RunFileError(f"{where}: [{key}]: unknown table{hint}; a {kind} run takes "
                               + ", ".join(f"[{k}]" for k in ["run", *sorted(known)]))  # fmt: skip
        if not isinstance(value, dict) and value is not None:
            raise RunFileError(f"{where}: {key}: a table ([{key}]), not a value")
    if kind == "relearn":
        for key in _ADAPT_ONLY & tables.keys():
            if key == "judges":
                raise RunFileError(
                    f"{where}: [judges]: relearn has no earlier worlds to judge in; "
                    "run it with navlearn adapt or experiment table2"
                )
        tables = {k: v for k, v in tables.items() if k not in _ADAPT_ONLY}
    try:
        config = from_tables(method, tables, base)
    except SettingError as exc:
        raise RunFileError(f"{where}: {exc}") from None
    except TypeError as exc:  # a table where a value was wanted, or the like
        raise RunFileError(f"{where}: {exc}") from None
    if kind == "relearn":
        _no_judges(config, where)
    return config


def _no_judges(config: RelearnConfig, where: str) -> None:
    """One relearning has no earlier worlds: the rules that work in them are refused."""
    for name in config.judged_rules():
        raise RunFileError(
            f"{where}: [{name}]: needs [judges], the earlier worlds, which one "
            "relearning has not: run it with navlearn adapt or experiment table2"
        )


# the tables of an adapt run that one relearning does not take
_ADAPT_ONLY = {"learn", "monitor", "evaluation", "cycles", "judges"}


def read_run_file(path: str | Path, kind: str) -> RunFile:
    """A run file of ``kind`` (``--config``), checked whole: one line naming the file,
    the key and what is allowed."""
    p = Path(path)
    data = read_toml(p, RunFileError, "run file")
    where = str(p)
    for key, value in data.items():
        if key in TOP_KEYS and not isinstance(value, str):
            raise RunFileError(f"{where}: {key}: a string, not {type(value).__name__}")
    got = data.get("kind", kind)
    if got not in KINDS:
        raise RunFileError(f"{where}: kind: one of {', '.join(KINDS)}, not {got!r}")
    if got != kind and not (got in ("adapt", "table2") and kind in ("adapt", "table2")):
        raise RunFileError(f"{where}: {_a(got)} run file; navlearn {_command(kind)} takes "
                           f"{_a(kind)} run file (navlearn {_command(kind)} --print-config)")  # fmt: skip
    name = data.get("preset")
    try:
        base = _base(name, kind)
    except RunFileError as exc:
        raise RunFileError(f"{where}: preset: {exc}") from None
    config = _config(data, where, kind, base)
    run = _run_section(data.get("run", {}), kind, where)
    return RunFile(kind, run, config, name)


def _a(kind: str) -> str:
    return f"an {kind}" if kind[0] in "aeiou" else f"a {kind}"


def _command(kind: str) -> str:
    return "experiment table2" if kind == "table2" else kind


def _base(name: str | None, kind: str) -> Any:
    if name is None:
        return None
    cfg = preset(name)
    if kind != "relearn":
        return cfg
    _no_judges(cfg.relearn, f"preset {name}")
    return cfg.relearn


def _run_section(table: Any, kind: str, where: str, base: Any = None) -> Any:
    """The ``[run]`` table of a ``kind`` run (only the keys that kind takes)."""
    cls = RUNS[kind]
    if not isinstance(table, dict):
        raise RunFileError(f"{where}: run: a table ([run]), not a value")
    known = {k for k, *_ in cls.keys()}
    if kind in ("adapt", "table2"):  # one file serves both: the other's keys are let be
        other = RUNS["table2" if kind == "adapt" else "adapt"]
        table = {
            k: v for k, v in table.items() if k in known or k not in {k2 for k2, *_ in other.keys()}
        }
    try:
        return from_tables(cls, {"run": table}, base)
    except SettingError as exc:
        raise RunFileError(f"{where}: {exc}") from None


def resolve(
    kind: str,
    *,
    preset_name: str | None = None,
    config_file: str | Path | None = None,
    overrides: dict[str, Any] | None = None,
    where: str = "command line",
) -> RunFile:
    """A run's settings: a preset (``paper`` unless another or a file is given) or a run
    file, then ``overrides`` (``{"section.key": value}``; ``{"section": None}`` turns an
    extension off, ``{"section": {}}`` on)."""
    if preset_name is not None and config_file is not None:
        raise RunFileError("--preset and --config: give one (a run file may say preset = NAME)")
    if config_file is not None:
        rf = read_run_file(config_file, kind)
    else:
        name = preset_name or "paper"
        rf = RunFile(kind, RUNS[kind](), _base(name, kind), name)
    if not overrides:
        return rf
    tables: dict[str, Any] = {}
    for key, value in overrides.items():
        section, _, field = key.partition(".")
        if not field:
            tables[section] = value
        else:
            t = tables.setdefault(section, {})
            if t is None:
                t = tables[section] = {}
            t[field] = value
    run = _run_section(tables.pop("run", {}), kind, where, rf.run)
    try:
        config = _config(tables, where, kind, rf.config)
    except RunFileError as exc:
        raise RunFileError(_whose(str(exc), tables, rf, config_file)) from None
    return dataclasses.replace(rf, run=run, config=config)


def _whose(message: str, given: dict[str, Any], rf: RunFile, file: str | Path | None) -> str:
    """A message about a rule the user did not give (``consolidate: needs ...``) says
    where it came from and how to turn it off."""
    rule = message.split(": ")[1] if message.count(": ") >= 2 else ""
    if not rule.isidentifier() or rule in given:
        return message
    origin = f"the run file {file}" if file is not None else f"the preset {rf.preset}"
    return f"{message} ([{rule}] is {origin}'s: --no-{rule.replace('_', '-')} turns it off)"


def differences(a: dict[str, dict[str, Any]], b: dict[str, dict[str, Any]]) -> list[str]:
    """The settings in which two run files' tables differ, ``section.key`` (a table only
    one has: ``[section]``), in file order."""
    out = []
    for name in dict.fromkeys([*a, *b]):
        ta, tb = a.get(name), b.get(name)
        if ta is None or tb is None:
            out.append(f"[{name}]")
            continue
        for key in dict.fromkeys([*ta, *tb]):
            if _plain(ta.get(key)) != _plain(tb.get(key)):
                out.append(f"{name}.{key}")
    return out


def _plain(v: Any) -> Any:
    return list(v) if isinstance(v, tuple) else v


def parse_tables(text: str, where: str) -> dict[str, Any]:
    """A run file's text (a recording's or a folder's) as parsed TOML."""
    return parse_toml(text, where, RunFileError)


def noise_name(noise: NoiseSpec | None) -> str | None:
    """A noise as a run file's ``[run] noise`` names it (None: the world's own)."""
    if noise is None:
        return None
    if noise == OFF:
        return "off"
    if noise == DEFAULT:
        return "default"
    return "custom"  # given in Python: no file names it, so the run file cannot


def claim_folder(out: Path, run_file: RunFile) -> None:
    """Make ``out`` a run folder of ``run_file``'s, or check that it is one: a folder
    made with other settings, or by something else, is refused in one line."""
    if out.exists() and not out.is_dir():
        raise RunFileError(f"{out}: not a folder")
    mine = out / RUN_FILE
    if mine.exists():
        if not mine.is_file():
            raise RunFileError(f"{mine}: not a regular file")
        data = parse_tables(
            mine.read_text(encoding="utf-8", errors="replace")[:1_000_000], str(mine)
        )
        theirs = {k: v for k, v in data.items() if isinstance(v, dict)}
        if data.get("kind") != run_file.kind:
            raise RunFileError(f"{out}: a run folder of navlearn {_command(str(data.get('kind')))}; "
                               "give another -o to start anew")  # fmt: skip
        diff = differences(theirs, run_file.tables())
        if diff:
            raise RunFileError(
                f"{out}: made with other settings ({diff[0]} differs, {mine}); resume it with "
                f"--config {mine}, or give another -o to start anew"
            )
        return
    # a folder without one (made before run files) is taken as it is, as it was before
    out.mkdir(parents=True, exist_ok=True)
    mine.write_text(run_file.toml())
