"""Plain JSON values from navlearn's own: one converter for the files and the ``--json``
output.

A leaf module (NumPy and the standard library only): the experiment runner stores
parameters and results with it, and the command line prints its summaries with it. It
also owns the rule by which a typed record (a phase summary) leaves out its optional
fields: :func:`optional` declares one, :func:`present_fields` gives the record's dict.
"""

from __future__ import annotations

from dataclasses import Field, field, fields, is_dataclass
from pathlib import Path
from typing import Any

import numpy as np

# the metadata key of an optional field: True (absent when None) or the name of the field
# whose absence it shares
_ABSENT = "navlearn.absent"


def optional(with_field: str | None = None) -> Any:
    """A dataclass field (default None) that :func:`present_fields` leaves out when it is
    None, or, with ``with_field``, exactly when the field of that name is left out (so that
    it may be None while that one is set: the alarm's trial of a monitor that did not
    fire)."""
    return field(default=None, metadata={_ABSENT: with_field or True})


def _absent(f: Field[Any], values: dict[str, Any], left_out: set[str]) -> bool:
    rule = f.metadata.get(_ABSENT)
    if rule is None:
        return False
    return rule in left_out if isinstance(rule, str) else values[f.name] is None


def present_fields(record: Any) -> dict[str, Any]:
    """A dataclass instance's fields by name in their order, without the :func:`optional`
    ones that are absent; the values as they are (not copied, not converted)."""
    values = {f.name: getattr(record, f.name) for f in fields(record)}
    left_out: set[str] = set()
    for f in fields(record):
        if _absent(f, values, left_out):
            left_out.add(f.name)
    return {k: v for k, v in values.items() if k not in left_out}


def jsonable(x: Any) -> Any:
    """Plain JSON values for configs, parameters and summaries: dataclasses become dicts
    (without their absent :func:`optional` fields), dict keys strings, tuples lists, paths strings, NumPy scalars and arrays Python
    numbers and lists. Anything else is returned as it is (``json.dumps`` then rejects it,
    or its ``default=`` hook converts it)."""
    if is_dataclass(x) and not isinstance(x, type):
        return jsonable(present_fields(x))
    if isinstance(x, dict):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [jsonable(v) for v in x]
    if isinstance(x, Path):
        return str(x)
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    return x
