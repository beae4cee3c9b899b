"""What a recording holds, as one summary: its channels, episodes, outcomes, success rate,
phase, world, noise, state space and lineage (``navlearn inspect`` prints it)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from navlearn.codes import ENDINGS
from navlearn.learn.runs import recorded_noise
from navlearn.replay.reader import open_recording


def recording_summary(path: str | Path) -> dict[str, Any]:
    """The summary of the recording at ``path``, read in one scan."""
    rec = open_recording(path)
    noise = recorded_noise(rec.metadata)
    scan = rec.scan()
    n = scan["episodes"]
    outcomes = {k: scan["outcomes"].get(k, 0) for k in ENDINGS}
    summary = {
        "file": str(rec.path),
        "phase": rec.phase,
        "world": rec.world,
        "seed": rec.metadata.get("seed"),
        "episodes": n,
        "decisions": scan["decisions"],
        "success_rate": outcomes["REACHED"] / n if n else 0.0,
        "outcomes": outcomes,
        "channels": scan["channels"],
        "attachments": rec.attachment_names,
        "truncated": rec.truncated,
        "damaged_chunks": scan["damaged_chunks"],
        "parent": rec.metadata.get("parent"),
        "lineage": rec.metadata.get("lineage", []),
        "quantizer": rec.spec().label,
        "states": rec.spec().n_states,
        "noise": None if noise is None else noise.to_dict(),
        "result": rec.result,
        "repack": rec.repack or None,
    }
    for k in ("rs_p", "rs_c", "rs_d", "beta", "memory"):
        if k in rec.metadata:
            summary[k] = rec.metadata[k]
    return summary
