"""A relearning ends once RS_d holds in several evaluations in a row (``[confirm]``).

One evaluation on 500 starts is about +-2 points, so a candidate may reach RS_d by
chance; the method as amended (docs/method.md) asks for two in a row.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

from navlearn.adapt.extension import Extension
from navlearn.settings import Section, setting

if TYPE_CHECKING:
    from navlearn.adapt.loop import Relearning


@dataclass(frozen=True)
class Confirm(Section):
    """RS_d must hold in several evaluations in a row."""

    name = "confirm"
    evaluations: int = setting(2, min=1, max=100, flag="--confirm")
    """evaluations in a row at or above RS_d that end a relearning"""


class ConfirmRule(Extension):
    def __init__(self, config: Confirm) -> None:
        self.config = config

    def prepare(self, loop: Relearning) -> None:
        loop.confirmations = self.config.evaluations
        loop.recorded["confirm"] = self.config.evaluations
