"""The codes navlearn shares between its layers: how a trial ended (:class:`Outcome`), how
an action was chosen (:class:`Mode`) and how many actions there are (:data:`N_ACTIONS`).

One home for each, standard library only, so the simulator, the recording's protobuf
enums, the replay, the viewer and the command line all read the same numbers and names.
A code's value is what a recording stores (``Episode.outcome``, ``Action.mode``); the
protobuf enums' value names are built from these (:data:`OUTCOME_VALUE_NAMES`,
:data:`MODE_VALUE_NAMES`), value 0 being proto3's "unspecified".
"""

from __future__ import annotations

from enum import IntEnum

N_ACTIONS = 9  # each wheel forward, stop or backward (paper 3.1; sim.robot.ACTIONS)


class Outcome(IntEnum):
    """How a trial ended (NONE while it runs)."""

    NONE = 0
    REACHED = 1
    COLLIDED = 2
    TIMEOUT = 3
    OUT_OF_FIELD = 4


class Mode(IntEnum):
    """How an action was chosen: the policy's, the greedy one, or an explored one."""

    UNSPECIFIED = 0
    POLICY = 1
    GREEDY = 2
    EXPLORE = 3


# how a finished trial can have ended, in code order: REACHED, COLLIDED, TIMEOUT, OUT_OF_FIELD
ENDINGS: tuple[str, ...] = tuple(o.name for o in Outcome if o != Outcome.NONE)
# the endings that are failures (the command line's --fail choices)
FAILURES: tuple[str, ...] = tuple(o for o in ENDINGS if o != Outcome.REACHED.name)

# the protobuf enums' value names by code (navlearn.proto: Episode.Outcome, Action.Mode)
OUTCOME_VALUE_NAMES: tuple[str, ...] = ("OUTCOME_UNSPECIFIED", *ENDINGS)
MODE_VALUE_NAMES: tuple[str, ...] = ("MODE_UNSPECIFIED", *(x.name for x in Mode if x))
