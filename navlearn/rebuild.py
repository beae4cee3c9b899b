"""Rebuilding Q-tables from recordings alone (SPEC 5 invariant, issue 4).

Faithful: from ``q_initial.npy``, replay every recorded ``learned`` transition in log
order through :func:`navlearn.qlearning.td_update`, the function learning itself calls;
the result equals ``q_final.npy``. Several recordings of one lineage replay in order.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from navlearn.errors import RecordingError
from navlearn.qlearning import td_update, to_array, to_rows
from navlearn.replay import open_recording


@dataclass
class RebuildResult:
    """The rebuilt Q-table and visit counts, and how they compare with the recording."""

    q: np.ndarray
    visits: np.ndarray
    decisions: int = 0
    updates: int = 0
    episodes: int = 0
    files: list[dict[str, Any]] = field(default_factory=list)  # per file: checked, max error
    truncated: bool = False

    @property
    def matches(self) -> bool | None:
        """True when every file's q_final was checked and matched; None if none could be."""
        checked = [f["matches"] for f in self.files if f["matches"] is not None]
        return all(checked) if checked else None


def rebuild_faithful(paths: Sequence[str | Path], tolerance: float = 1e-12) -> RebuildResult:
    """Replay the learned transitions of ``paths`` (one lineage, in order)."""
    if not paths:
        raise RecordingError("no recording given")
    q_rows: list[list[float]] | None = None
    visits: list[list[int]] | None = None
    out = RebuildResult(np.zeros(0), np.zeros(0))
    for path in paths:
        rec = open_recording(path)
        cfg = rec.metadata.get("config") or {}
        alpha = float(rec.metadata.get("alpha", cfg.get("alpha", 0.25)))
        gamma = float(rec.metadata.get("gamma", cfg.get("gamma", 0.9)))
        q0 = rec.attachment("q_initial.npy")
        if q0 is None:
            raise RecordingError(f"{rec.path}: no q_initial.npy attachment: cannot rebuild")
        v0 = rec.attachment("visits_initial.npy")
        if q_rows is None:
            q_rows = to_rows(q0)
            visits = np.asarray(v0 if v0 is not None else np.zeros(q0.shape, np.int64)).tolist()
        elif q0.shape != (len(q_rows), 9) or np.max(np.abs(q0 - to_array(q_rows))) > tolerance:
            raise RecordingError(
                f"{rec.path}: its q_initial.npy is not the Q-table the previous recording ended with "
                "(recordings must be one lineage, in order)"
            )
        assert visits is not None
        touched: dict[tuple[int, int], tuple[int, int]] = {}  # (s, a) -> first (episode, step)
        upd = 0
        for ep in rec.episodes():
            s_l = ep.states.tolist()
            a_l = ep.actions.tolist()
            r_l = ep.rewards.tolist()
            n_l = ep.next_states.tolist()
            learned = ep.learned.tolist()
            last = ep.steps - 1
            term = ep.terminated
            for i in range(ep.steps):
                s, a = s_l[i], a_l[i]
                visits[s][a] += 1
                if learned[i]:
                    td_update(q_rows, s, a, r_l[i], n_l[i], term and i == last, alpha, gamma)
                    upd += 1
                    if (s, a) not in touched:
                        touched[(s, a)] = (ep.index, i)
            out.decisions += ep.steps
            out.episodes += 1
        out.updates += upd
        out.truncated |= rec.truncated
        qf = rec.attachment("q_final.npy")
        info: dict[str, Any] = {"file": str(rec.path), "updates": upd, "truncated": rec.truncated}
        if qf is None:
            info.update(matches=None, max_error=None)
        else:
            err = np.abs(qf - to_array(q_rows))
            info.update(matches=bool(err.max() <= tolerance), max_error=float(err.max()))
            if not info["matches"]:
                bad = {tuple(map(int, x)) for x in np.argwhere(err > tolerance)}
                first = min((touched[k] for k in bad if k in touched), default=None)
                info["first_divergence"] = (
                    {"episode": first[0], "step": first[1]} if first else "an entry never updated"
                )
        out.files.append(info)
    out.q = to_array(q_rows)
    out.visits = np.array(visits, dtype=np.int64)
    return out
