"""Apply and relearn a world again while P still falls short (``[cycles]``; the method (docs/method.md) as
amended, the paper's step 6 "go to 3").

After a relearning, the new P is applied in the same world again under the change
monitor, against the same RS_p, and relearned again while it still falls short, up to
``max`` relearnings of a world. Each cycle's recordings carry ``_again<n>`` in their
names. This rule acts in the sequence of worlds (:mod:`navlearn.adapt.sequence`), not in
one relearning.
"""

from __future__ import annotations

from dataclasses import dataclass

from navlearn.settings import Section, setting


@dataclass(frozen=True)
class Cycles(Section):
    """Apply and relearn a world again while P falls short of RS_p."""

    name = "cycles"
    max: int = setting(3, min=1, max=100, flag="--cycles")
    """apply-and-relearn cycles per world at most"""


def cycles_of(config: Cycles | None) -> int:
    """How many times a world may be relearned (once without the rule)."""
    return 1 if config is None else config.max


def again_suffix(cycle: int) -> str:
    """The part of a cycle's file names that says which it is (none for the first)."""
    return "" if cycle == 0 else f"_again{cycle}"
