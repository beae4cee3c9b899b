"""The state sets of a recording (the method (docs/method.md)): S_r, the states within k decisions of a
collision, with their counts, and S_u, the states never experienced
(``navlearn states`` prints them)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from navlearn.adapt.monitor import K, collision_states, unexperienced_states
from navlearn.replay.reader import open_recording
from navlearn.state.quantizer import Quantizer


def state_sets(path: str | Path, k: int = K) -> dict[str, Any]:
    """S_r (most frequent first, each state with its count and bins) and S_u of the
    recording at ``path``."""
    rec = open_recording(path)
    eps = list(rec.episodes())
    s_r = collision_states(eps, k)
    s_u = unexperienced_states(rec.visits(eps))
    qz = Quantizer(rec.spec())
    return {
        "file": str(rec.path),
        "k": k,
        "episodes": len(eps),
        "collisions": sum(e.outcome == "COLLIDED" for e in eps),
        "s_r": [{"state": s, "count": c, "bins": qz.decode(s)} for s, c in s_r.most_common()],
        "s_u": s_u.tolist(),
        "n_s_r": len(s_r),
        "n_s_u": int(len(s_u)),
        "n_states": qz.n_states,
        "truncated": rec.truncated,
    }
