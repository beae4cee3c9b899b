"""Named settings of ``adapt`` and ``experiment table2`` (``--preset``): each is a set of
:class:`~navlearn.adapt.sequence.AdaptConfig` values, and an option given on the command
line beside a preset wins over it.

- ``paper``: none, SPEC 4's reading of the paper (every option at its default).
- ``rehearsed``: the reading that meets Table 2's targets under the default noise
  (docs/REPRODUCTION.md, "A relearning that stalls, and `--explore-again`": over 10
  seeds every relearning reaches its RS_d): relearning updates Q everywhere it goes, is
  judged on the earlier worlds (floors 5 points under P's rates there), rehearses them
  by shortfall, consolidates, explores again when it stalls, and a world is applied and
  relearned up to three times against RS. Not the
  paper's method: what each part keeps and changes is in docs/REPRODUCTION.md.
"""

from __future__ import annotations

from typing import Any

PRESETS: dict[str, dict[str, Any]] = {
    "paper": {},
    "rehearsed": {
        "values": "all",
        "confirm": 2,
        "cycles": 3,
        "reference": "rs",
        "fallback_on": ("TIMEOUT",),
        "widen_on": ("COLLIDED", "TIMEOUT"),
        "judge_drop": 0.05,
        "consolidate": True,
        "rehearse": 1,
        "rehearse_by": "shortfall",
        "explore_again": 10,
    },
}
