"""The hooks an extension of the relearning loop may fill in (:class:`Extension`).

The paper's loop (:class:`navlearn.adapt.loop.Relearning`) calls every hook of every
extension it was given, in the order of :data:`navlearn.adapt.extensions.ORDER`. Each
hook has a no-op default, so an extension overrides only what its rule changes. To add a
rule: a module in :mod:`navlearn.adapt.extensions` with its settings (a
:class:`~navlearn.settings.Section`) and an ``Extension`` subclass; the extension named
``explore_again`` is a short example of both.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import numpy as np

    from navlearn.adapt.loop import Evaluation, Relearning
    from navlearn.learn.loop import TrialCounts


class Extension:
    """A rule beyond the paper's loop. Hooks, in the order the loop calls them:

    1. :meth:`prepare` before the recording opens: set the loop's switches and what the
       recording's metadata says of the rule;
    2. :meth:`start` once it is open;
    3. per trial, :meth:`epsilon` and :meth:`before_trial`;
    4. per evaluation, :meth:`judge` (rates in other worlds) and :meth:`evaluated`;
    5. :meth:`budget_spent` when the trials are over, then :meth:`summary` and
       :meth:`attachments` for the result; :meth:`abort` after an error instead.
    """

    def prepare(self, loop: Relearning) -> None:
        """Before the recording opens (``loop.recorded`` is its metadata)."""

    def start(self, loop: Relearning) -> None:
        """Once the recording is open, before the first evaluation."""

    def epsilon(self, loop: Relearning, trial: int) -> float | None:
        """The exploration rate of ``trial`` (None: the schedule's)."""
        return None

    def before_trial(self, loop: Relearning, trial: int) -> None:
        """Before each relearning trial."""

    def judge(self, loop: Relearning, actions: list[int]) -> list[float] | None:
        """The candidate's rates in other worlds (None: it is not judged there)."""
        return None

    def evaluated(self, loop: Relearning, ev: Evaluation) -> bool:
        """After each evaluation (the best kept already); True ends the relearning."""
        return False

    def round_started(self, loop: Relearning) -> None:
        """Another extension began a new round of the relearning (exploring again)."""

    def budget_spent(self, loop: Relearning, ran: TrialCounts) -> None:
        """The trials are over (budget, signal or end of episodes)."""

    def summary(self, loop: Relearning, keep_best: bool) -> dict[str, Any]:
        """Fields of the relearning's summary this rule adds."""
        return {}

    def attachments(self, loop: Relearning, keep_best: bool) -> dict[str, np.ndarray]:
        """Attachments of the relearning's recording this rule adds."""
        return {}

    def abort(self, loop: Relearning) -> None:
        """The relearning stopped on an error: close what the rule opened."""
