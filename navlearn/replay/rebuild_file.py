"""Rebuilding a Q-table from recordings into a ``.npy`` file: the output's checks, the
summary of a faithful or an offline rebuild, and the error of a rebuilt Q that differs
from the recorded one (``navlearn rebuild``)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from navlearn.errors import RecordingError
from navlearn.replay.rebuild import rebuild_faithful, rebuild_offline
from navlearn.state.quantizer import QuantizerSpec
from navlearn.validate import input_files, output_path


def npy_output(output: str, force: bool, inputs: Sequence[str | None]) -> Path:
    """The path ``np.save`` really writes (it adds .npy to a name without it), checked to
    be none of the inputs and, without ``force``, no existing file."""
    out = Path(output if output.endswith(".npy") else output + ".npy")
    return output_path(out, force, input_files(*inputs))


WHICH = ("final", "policy")  # the Q at the end of the last recording, or the one it hands on


def faithful_to_file(recordings: Sequence[str], out: Path, which: str = "final") -> dict[str, Any]:
    """Replay the recordings' learning (``rebuild_faithful``), save at ``out`` the last
    recording's final Q (``which="final"``) or the policy a relearning hands on
    (``"policy"``, which may be an earlier Q: q_best, q_policy ...) and return the summary,
    with each file's check against its q_final.npy (and ``wrote``: which table it is)."""
    if which not in WHICH:
        raise ValueError(f"which must be one of {', '.join(WHICH)}, not {which!r}")
    r = rebuild_faithful(list(recordings))
    last = recordings[-1]
    if which == "final":
        q, wrote = r.q, "q_final.npy"
    elif r.policy is None:
        raise RecordingError(
            f"{last}: hands on no policy but its final Q (not a relearning, or one cut off "
            "before its result): use --which final"
        )
    elif r.q_policy is None:
        raise RecordingError(
            f"{last}: its result does not say after which episode {r.policy} was taken: "
            "it cannot be rebuilt"
        )
    else:
        q, wrote = r.q_policy, r.policy
    np.save(out, q, allow_pickle=False)
    return {
        "output": str(out),
        "mode": "faithful",
        "which": which,
        "wrote": wrote,
        "hands_on": r.policy,
        "decisions": r.decisions,
        "updates": r.updates,
        "episodes": r.episodes,
        "matches": r.matches,
        "files": r.files,
        "truncated": r.truncated,
    }


def differs(summary: dict[str, Any]) -> RecordingError | None:
    """The error of a faithful rebuild whose Q differs from a recording's q_final.npy (or,
    when it wrote the handed-on policy, from that attachment)."""
    bad = [f for f in summary["files"] if f["matches"] is False]
    if bad:
        return RecordingError(
            f"{bad[0]['file']}: rebuilt Q differs from q_final.npy, first at "
            f"{bad[0].get('first_divergence')}"
        )
    last = summary["files"][-1] if summary["files"] else {}
    if summary.get("which") == "policy" and last.get("policy_matches") is False:
        return RecordingError(f"{last['file']}: rebuilt policy differs from {summary['wrote']}")
    return None


def offline_to_file(
    recordings: Sequence[str],
    out: Path,
    *,
    alpha: float | None,
    gamma: float | None,
    tol: float,
    spec_path: str | None,
    evaluate_world: str | None,
) -> dict[str, Any]:
    """Batch off-policy Q-learning over the recordings (``rebuild_offline``), its Q saved
    at ``out``; the summary without the Q."""
    spec = QuantizerSpec.from_json(Path(spec_path).read_text()) if spec_path else None
    r = rebuild_offline(
        list(recordings), alpha=alpha, gamma=gamma, tol=tol, spec=spec,
        evaluate_world=evaluate_world,
    )  # fmt: skip
    np.save(out, r["q"], allow_pickle=False)
    summary = {k: v for k, v in r.items() if k != "q"}
    summary["output"] = str(out)
    return summary
