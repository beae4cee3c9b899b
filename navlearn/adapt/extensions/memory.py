"""Memory (``[memory]``, with ``[judges]``): judge, rehearse and consolidate in maps of
the earlier worlds made from their recordings, not in their simulators.

The oracle's rules (``[judges]``, ``[rehearse]``, ``[consolidate]``) need the worlds the
robot has left. With ``[memory]`` each earlier world is the map its recordings make
(:mod:`navlearn.memory`): the obstacles and the target where the sonar echoes and the
camera's bearings put them. A relearned candidate is judged by its episodes in each map
(an offline evaluation), rehearsal runs model episodes there (Dyna-style: the map is the
model) and consolidation gives P's action back where a map's episodes fail. While the
robot adapts in E_k it runs E_k's simulator only and reads only the recordings it made in
E_1..E_k: never an evaluation of Table 2 and never the world a file stores.
"""

from __future__ import annotations

from dataclasses import dataclass

from navlearn.memory import MEMORY_EVAL_SEED
from navlearn.settings import Section, setting


@dataclass(frozen=True)
class Memory(Section):
    """Judge and rehearse in maps made from the recordings of the earlier worlds."""

    name = "memory"
    seed: int = setting(MEMORY_EVAL_SEED, min=0, max=2**32 - 1)
    """seed of the evaluation starts in the maps (not Table 2's, so that judging shares
    no start and no noise with the harness's measurement)"""
