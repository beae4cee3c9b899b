"""Plain JSON values from navlearn's own: one converter for the files and the ``--json``
output.

A leaf module (NumPy and the standard library only): the experiment runner stores
parameters and results with it, and the command line prints its summaries with it.
"""

from __future__ import annotations

from dataclasses import asdict, is_dataclass
from pathlib import Path
from typing import Any

import numpy as np


def jsonable(x: Any) -> Any:
    """Plain JSON values for configs, parameters and summaries: dataclasses become dicts,
    dict keys strings, tuples lists, paths strings, NumPy scalars and arrays Python
    numbers and lists. Anything else is returned as it is (``json.dumps`` then rejects it,
    or its ``default=`` hook converts it)."""
    if is_dataclass(x) and not isinstance(x, type):
        return jsonable(asdict(x))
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
