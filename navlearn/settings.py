"""Settings as frozen dataclasses: one field is one run-file key, one command-line option
and one recorded value, checked by one rule.

A :class:`Section` is a frozen dataclass whose fields are made with :func:`setting`; its
``name`` is its table in a run file (``[relearn]``), the docstring under each field is
its help text, and the field's :class:`Rule` (range, choices, items) is checked in one
place, :func:`check_value`, whether the value came from Python, a run file or the command
line. A field whose type is another section (or that section or ``None``) nests it: in a
run file every section is a top-level table, and an optional section is on when its table
is there (the method's extensions are such sections).

A leaf module: it knows no section of navlearn's, only how sections are made, read,
checked and written.
"""

from __future__ import annotations

import ast
import dataclasses
import inspect
import json
import math
import textwrap
import types
import typing
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any, ClassVar, TypeVar


class SettingError(ValueError):
    """A setting that is unknown, of the wrong type or out of range: ``KEY: what is
    allowed`` (the reader puts the file before it)."""


@dataclass(frozen=True)
class Rule:
    """What a setting's value may be, beyond its type."""

    min: float | None = None
    max: float | None = None
    choices: tuple[str, ...] = ()
    """for a string, or for each item of a tuple of strings"""
    upper: bool = False
    """strings are kept in upper case (outcome names: ``timeout`` -> ``TIMEOUT``)"""
    nonempty: bool = False
    """a tuple needs at least one item"""
    flag: str | None = None
    """its command-line option (default: ``--SECTION-KEY``)"""


def setting(default: Any, **rule: Any) -> Any:
    """A section's field: its default and its :class:`Rule`."""
    return field(default=default, metadata={"rule": Rule(**rule)})


_DOCS: dict[type, dict[str, str]] = {}
_HINTS: dict[type, dict[str, Any]] = {}


def field_docs(cls: type) -> dict[str, str]:
    """The docstring under each field of a dataclass (its help text), joined on one line."""
    if cls in _DOCS:
        return _DOCS[cls]
    docs: dict[str, str] = _DOCS.setdefault(cls, {})
    for klass in reversed(cls.__mro__):
        try:
            tree = ast.parse(textwrap.dedent(inspect.getsource(klass)))
        except (OSError, TypeError):
            continue
        body = tree.body[0].body if tree.body and isinstance(tree.body[0], ast.ClassDef) else []
        for node, after in zip(body, [*body[1:], None], strict=True):
            if (
                isinstance(node, ast.AnnAssign)
                and isinstance(node.target, ast.Name)
                and isinstance(after, ast.Expr)
                and isinstance(after.value, ast.Constant)
                and isinstance(after.value.value, str)
            ):
                docs[node.target.id] = " ".join(after.value.value.split()).replace("``", "`")
    return docs


def _hints(cls: type) -> dict[str, Any]:
    if cls not in _HINTS:
        _HINTS[cls] = typing.get_type_hints(cls)
    return _HINTS[cls]


def _optional_of(tp: Any) -> tuple[Any, bool]:
    """(the type, whether None is allowed) of ``X | None``."""
    if isinstance(tp, types.UnionType) or typing.get_origin(tp) is typing.Union:
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        return (args[0] if len(args) == 1 else tp), True
    return tp, False


def section_type(tp: Any) -> type[Section] | None:
    """The section a field's type nests (``X`` or ``X | None``), or None."""
    inner, _ = _optional_of(tp)
    return inner if isinstance(inner, type) and issubclass(inner, Section) else None


def check_value(tp: Any, rule: Rule, value: Any, key: str) -> Any:
    """``value`` as a setting of type ``tp`` (an int as a float where a float is wanted, a
    list as a tuple), or :class:`SettingError` saying what is allowed."""
    inner, optional = _optional_of(tp)
    if value is None:
        if optional:
            return None
        raise SettingError(f"{key}: needs a value")
    if inner is bool:
        if not isinstance(value, bool):
            raise SettingError(f"{key}: true or false, not {_show(value)}")
        return value
    if inner is int or inner is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise SettingError(f"{key}: {_range_text(inner, rule)}, not {_show(value)}")
        if inner is int and not isinstance(value, int):
            if not (math.isfinite(value) and value == int(value)):
                raise SettingError(f"{key}: {_range_text(inner, rule)}, not {_show(value)}")
            value = int(value)
        if not math.isfinite(value) or (
            (rule.min is not None and value < rule.min)
            or (rule.max is not None and value > rule.max)
        ):
            raise SettingError(f"{key}: {_range_text(inner, rule)}, not {_show(value)}")
        return float(value) if inner is float else value
    if inner is str:
        return _string(value, rule, key)
    if typing.get_origin(inner) is tuple:
        if isinstance(value, str | bytes) or not isinstance(value, list | tuple):
            raise SettingError(
                f"{key}: a list of {_choices_text(rule) or 'strings'}, not {_show(value)}"
            )
        items = tuple(_string(v, rule, key) for v in value)
        if rule.choices:  # a set of names: each once, in the order given
            items = tuple(dict.fromkeys(items))
        if rule.nonempty and not items:
            raise SettingError(f"{key}: at least one of {_choices_text(rule)}")
        return items
    raise TypeError(f"{key}: no rule for settings of type {inner!r}")


def _string(value: Any, rule: Rule, key: str) -> str:
    if not isinstance(value, str):
        raise SettingError(f"{key}: {_choices_text(rule) or 'a string'}, not {_show(value)}")
    v = value.strip().upper() if rule.upper else value
    if rule.choices and v not in rule.choices:
        raise SettingError(f"{key}: one of {_choices_text(rule)}, not {_show(value)}")
    return v


def _choices_text(rule: Rule) -> str:
    shown = [c.lower() if rule.upper else c for c in rule.choices]
    return ", ".join(shown)


def _range_text(tp: type, rule: Rule) -> str:
    kind = "an integer" if tp is int else "a number"
    if rule.min is not None and rule.max is not None:
        return f"{kind} from {rule.min:g} to {rule.max:g}"
    if rule.min is not None:
        return f"{kind} of at least {rule.min:g}"
    return kind


def _show(value: Any) -> str:
    text = json.dumps(value) if isinstance(value, str | list | tuple) else repr(value)
    return text if len(text) <= 40 else text[:37] + "..."


class Section:
    """A frozen dataclass of settings (a table of a run file). Subclasses set ``name`` and
    are ``@dataclass(frozen=True)``; every field is checked as it is made."""

    name: ClassVar[str]

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):  # type: ignore[arg-type]
            value = getattr(self, f.name)
            if section_type(_hints(type(self))[f.name]) is not None:
                continue
            rule = f.metadata.get("rule", Rule())
            key = f"{self.name}.{f.name}"
            checked = check_value(_hints(type(self))[f.name], rule, value, key)
            if checked is not value:
                object.__setattr__(self, f.name, checked)
        self.check()

    def check(self) -> None:
        """Rules between this section's fields (and those it nests): a SettingError."""

    @classmethod
    def option(cls, key: str) -> str:
        """The command-line option of setting ``key``."""
        f = {f.name: f for f in dataclasses.fields(cls)}[key]  # type: ignore[arg-type]
        rule = f.metadata.get("rule", Rule())
        return rule.flag or f"--{cls.name}-{key}".replace("_", "-")

    @classmethod
    def keys(cls) -> list[tuple[str, Any, Rule, str]]:
        """(key, type, rule, help) of this section's own settings (not nested ones)."""
        hints, docs = _hints(cls), field_docs(cls)
        return [
            (f.name, hints[f.name], f.metadata.get("rule", Rule()), docs.get(f.name, ""))
            for f in dataclasses.fields(cls)  # type: ignore[arg-type]
            if section_type(hints[f.name]) is None
        ]

    @classmethod
    def nested(cls) -> list[tuple[str, type[Section], bool]]:
        """(field, section, optional) of the sections this one nests."""
        out = []
        for f in dataclasses.fields(cls):  # type: ignore[arg-type]
            tp = _hints(cls)[f.name]
            sub = section_type(tp)
            if sub is not None:
                out.append((f.name, sub, _optional_of(tp)[1]))
        return out

    @classmethod
    def about(cls) -> str:
        """The first line of the section's docstring."""
        return (inspect.getdoc(cls) or "").split("\n\n")[0].replace("\n", " ").replace("``", "`")


def all_sections(cls: type[Section]) -> Iterator[tuple[str, type[Section]]]:
    """(table name, section) of ``cls`` and every section under it, depth first."""
    yield cls.name, cls
    for _, sub, _ in cls.nested():
        yield from all_sections(sub)


def to_tables(obj: Section) -> dict[str, dict[str, Any]]:
    """A section and those it nests as run-file tables (an optional section that is off
    has no table)."""
    tables: dict[str, dict[str, Any]] = {
        type(obj).name: {k: getattr(obj, k) for k, *_ in obj.keys()}
    }
    for fname, _, _ in obj.nested():
        sub = getattr(obj, fname)
        if sub is not None:
            tables.update(to_tables(sub))
    return tables


T = TypeVar("T", bound="Section")


def from_tables(cls: type[T], tables: dict[str, Any], base: T | None = None) -> T:
    """A ``cls`` from run-file tables, each key over ``base``'s value (or the default); a
    nested optional section is on where its table is, else as in ``base``. Tables not of
    ``cls``'s sections are left for the caller to refuse."""
    own = tables.get(cls.name, {})
    if not isinstance(own, dict):
        raise SettingError(f"{cls.name}: a table ([{cls.name}]), not {_show(own)}")
    known = {k for k, *_ in cls.keys()}
    for key in own:
        if key not in known:
            raise SettingError(f"{cls.name}.{key}: unknown setting; {_known(cls)}")
    kw: dict[str, Any] = {k: own[k] for k in own}
    for fname, sub, optional in cls.nested():
        was = getattr(base, fname) if base is not None else None
        if sub.name in tables and tables[sub.name] is None:
            if not optional:
                raise SettingError(f"{sub.name}: part of the method's loop, it cannot be off")
            kw[fname] = None
        elif sub.name in tables or not optional or was is not None:
            # a section's own table, or a table of one it nests, may change it
            kw[fname] = from_tables(sub, tables, was)
    if base is not None:
        return dataclasses.replace(base, **kw)  # type: ignore[type-var]
    return cls(**kw)


def _known(cls: type[Section]) -> str:
    return f"[{cls.name}] takes " + ", ".join(k for k, *_ in cls.keys())


def toml_value(value: Any) -> str:
    """A setting's value in TOML (JSON's strings and numbers are TOML's)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, tuple | list):
        return "[" + ", ".join(toml_value(v) for v in value) + "]"
    if isinstance(value, float):
        return repr(value)
    return json.dumps(value)


def tables_toml(tables: dict[str, dict[str, Any]], docs: dict[str, type[Section]]) -> str:
    """Run-file tables as TOML text, each table and key with its help as a comment."""
    out: list[str] = []
    for name, table in tables.items():
        sec = docs.get(name)
        if sec is not None:
            out.append(f"# {sec.about()}")
        out.append(f"[{name}]")
        helps = {k: h for k, _, _, h in sec.keys()} if sec is not None else {}
        for key, value in table.items():
            if helps.get(key):
                out.extend(f"# {line}" for line in textwrap.wrap(helps[key], 86))
            if value is not None:
                out.append(f"{key} = {toml_value(value)}")
            else:
                out.append(f"# {key} = (not set)")
        out.append("")
    return "\n".join(out)
