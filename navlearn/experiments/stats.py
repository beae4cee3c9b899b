"""Statistics over seeds and how the experiments' reports write them: :func:`stats` of a
column of per-seed values, and the Markdown text of percentages, ``mean ± std`` cells,
ranges and seed lists that every ``<experiment>.md`` uses.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np


def stats(values: Iterable[float | None]) -> dict[str, Any]:
    """Mean, sample standard deviation (ddof 1; None below 2 values), min, max and n of the
    values that are not None."""
    xs = [float(v) for v in values if v is not None]
    if not xs:
        return {"n": 0, "mean": None, "std": None, "min": None, "max": None}
    a = np.array(xs)
    return {
        "n": len(xs),
        "mean": float(a.mean()),
        "std": float(a.std(ddof=1)) if len(xs) > 1 else None,
        "min": float(a.min()),
        "max": float(a.max()),
    }


def pct(x: float | None, digits: int = 1) -> str:
    """A fraction in percent (``-`` for None)."""
    return "-" if x is None else f"{100 * x:.{digits}f}"


def pm(s: dict[str, Any], scale: float = 100.0, digits: int = 1) -> str:
    """``mean ± std`` of a stats dict (percent by default)."""
    if s["mean"] is None:
        return "-"
    m = f"{scale * s['mean']:.{digits}f}"
    return m if s["std"] is None else f"{m} ± {scale * s['std']:.{digits}f}"


def pm_pct(s: dict[str, Any]) -> str:
    """A ratio's ``mean ± std %``, or ``-``."""
    return "-" if s["mean"] is None else f"{pm(s, 100, 0)} %"


def span(s: dict[str, Any], scale: float = 100.0, digits: int = 1) -> str:
    """``min–max`` of a stats dict (percent by default), or ``-``."""
    if s["min"] is None:
        return "-"
    return f"{scale * s['min']:.{digits}f}–{scale * s['max']:.{digits}f}"


def seeds_text(seeds: Sequence[int]) -> str:
    """The seeds in words: ``3 seeds (0..2)``, or ``seeds 4, 7``."""
    s = list(seeds)
    if s == list(range(len(s))):
        return f"{len(s)} seed{'s' if len(s) != 1 else ''} (0..{len(s) - 1})"
    return f"seeds {', '.join(map(str, s))}"


def report_head(title: str, seeds: Sequence[int], intro: str, command: str = "") -> list[str]:
    """The first lines of a Markdown report: its title, the seeds and what it shows (the
    ``intro`` that follows :func:`seeds_text`), the command."""
    out = [f"# {title}", "", seeds_text(seeds) + intro, ""]
    if command:
        out += [f"Command: `{command}`", ""]
    return out


def row(*cells: object) -> str:
    """A Markdown table row: ``| a | b |``."""
    return "| " + " | ".join(map(str, cells)) + " |"


def table(header: str, align: str, rows: Iterable[Sequence[object]]) -> list[str]:
    """A Markdown table's lines: the ``header`` row (its column names between `` | ``),
    the alignment row (``align``: ``l`` or ``r`` a column) and ``rows``, each a sequence of
    cells."""
    rule = "|" + "".join("---:|" if a == "r" else "---|" for a in align)
    return [f"| {header} |", rule, *(row(*cells) for cells in rows)]


def text(lines: Iterable[str]) -> str:
    """A report's lines as its text, ending with a newline."""
    return "\n".join(lines) + "\n"


def setting_of(config: dict[str, Any], key: str) -> Any:
    """A setting of a stored config (``"relearn.trials"``: its [relearn] table's trials),
    or None where it has none."""
    section, _, name = key.partition(".")
    table = config.get(section)
    return table.get(name) if isinstance(table, dict) else None
