"""The relearning's summary: what :func:`navlearn.adapt.relearn.relearn` did and the
policy it hands on, as a frozen record (phase ``relearning``; the learning and
application phases' are in :mod:`navlearn.learn.summaries`)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from navlearn.jsonvalues import optional
from navlearn.learn.summaries import PhaseSummary


@dataclass(frozen=True, kw_only=True)
class RelearningSummary(PhaseSummary):
    """A relearning from an application recording (steps 4-6 of the method (docs/method.md))."""

    phase: str = field(init=False, default="relearning")
    noise_note: str | None
    """that the relearning's noise differs from that of the recording P comes from (None:
    it does not)"""
    source: str
    """the application recording relearned from"""
    rs_p: float
    """RS_p: P's rate in the world before"""
    rs_c: float
    """RS_c: P's rate in this world, from the source's episodes"""
    rs_d: float
    """RS_d, eq. (2): RS_c + beta (RS_p - RS_c)"""
    beta: float
    k: int
    s_r_initial: int
    """|S_r| at the start"""
    s_r: int
    """|S_r| at the end, widenings included"""
    s_u: int
    """|S_u| learned in (0 unless ``use_s_u``)"""
    trials: int
    episodes: int
    """complete episodes in the recording"""
    success_rate: float
    """the share of the relearning's own episodes that reached the goal (exploring)"""
    final_success_rate: float | None
    """the last evaluation's rate (None: no evaluation ran)"""
    reached_rs_d: bool
    """the policy handed on reached RS_d"""
    initial_success_rate: float
    """P's own evaluated rate before any relearning"""
    policy: str
    """the attachment that holds the Q handed on (``runs.load_policy``): ``q_final.npy``
    or ``q_policy.npy`` (the Q at the end), ``q_best.npy`` (an earlier, better evaluated
    Q) or ``q_initial.npy`` (P itself: nothing beat it)"""
    values: str
    """where Q-values were updated (``RelearnConfig.values``)"""
    policy_success_rate: float
    """the evaluated rate of the policy handed on"""
    policy_trials: int
    """trials after which the policy handed on was evaluated"""
    policy_episodes: int
    """the recording's episodes up to the policy handed on"""
    widenings: int
    """evaluations after which S_r grew"""
    stuck_at: int | None
    """the trials at which time-outs joined the widening (None: never)"""
    consolidations: list[dict[str, Any]] | None = optional()
    """each consolidation attempt; absent (None) unless ``consolidate`` was on"""
    policy_reverted: int | None = optional(with_field="consolidations")
    """states of the policy handed on given back to P by consolidation; absent with
    ``consolidations``"""
    explore_restarts: list[int] | None = optional()
    """with ``explore_again``: the trials at which the exploration schedule started
    again; absent without"""
    judges: list[dict[str, Any]] | None = optional()
    """the policy handed on in each judge's world: ``{"world", "floor", "success_rate"}``;
    absent (None) without judges"""
    rehearsal: dict[str, Any] | None = optional()
    """with ``rehearse``: episodes per trial, how the world was chosen, the recordings
    and their episode counts (:mod:`navlearn.adapt.rehearse`); absent without"""
    curve: list[dict[str, Any]]
    """the evaluations: ``{"trials", "success_rate", "s_r"}`` (and ``"judges"``) each"""
    outcomes: dict[str, int]
    """the relearning's episodes by outcome name"""
    wall_time: float
    """seconds"""
    interrupted: bool
    """stopped early (a signal); the recording holds the complete episodes"""
    source_truncated: bool
    """the source recording was cut off"""
