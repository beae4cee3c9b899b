"""A recorded episode: the :class:`Episode` record, the ``/episode`` message's decoding
and the checks of its columns, shared by every reader of :mod:`navlearn.replay`.

An episode's decision columns travel in its ``/episode`` message (docs/recording.md); its sensor
columns, when a reader decodes them, come from the decision chunk before it. A leaf of
the package: it imports NumPy, the schemas and the errors.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from navlearn.codes import N_ACTIONS, Outcome
from navlearn.errors import RecordingError
from navlearn.record import messages as m

SENSOR_TOPICS = frozenset((m.TOPIC_SONAR, m.TOPIC_POSE, m.TOPIC_CAMERA))


@dataclass
class Episode:
    """One recorded trial: its summary and its decisions as columns."""

    index: int
    world: str
    seed: int
    # the recorded code's name, Outcome(code).name: REACHED, COLLIDED, TIMEOUT or OUT_OF_FIELD
    # (a name, as JSON, Parquet and the viewer show it; unchecked, messages.OUTCOMES'
    # OUTCOME_UNSPECIFIED for code 0 and "?" for a code navlearn does not know)
    outcome: str
    steps: int  # decisions
    ticks: int  # sensing periods
    duration: float  # seconds
    start_pose: tuple[float, float, float]
    end_pose: tuple[float, float, float]
    states: np.ndarray  # (steps,) int64, the state each decision was taken in
    actions: np.ndarray  # (steps,) int64
    modes: np.ndarray  # (steps,) int64, codes.Mode values
    learned: np.ndarray  # (steps,) bool
    rewards: np.ndarray  # (steps,) float64
    next_states: np.ndarray  # (steps,) int64
    terminated: bool
    truncated: bool
    end_time_ns: int = 0
    # with sensors=True: per-decision sensor columns at the start of each decision
    t: np.ndarray | None = None  # (steps,) seconds on the file's clock
    pose: np.ndarray | None = None  # (steps, 3) x m, y m, heading rad
    sonar: np.ndarray | None = None  # (steps, 12) metres
    camera: np.ndarray | None = None  # (steps, 4) visible, g_x, g_h, side
    # True when some of its sensor rows were in a damaged chunk (those rows are NaN)
    sensors_lost: bool = False

    @property
    def reached(self) -> bool:
        return self.outcome == Outcome.REACHED.name

    @property
    def terminals(self) -> np.ndarray:
        """(steps,) bool: which decisions ended in a terminal state (no bootstrap)."""
        out = np.zeros(self.steps, dtype=bool)
        if self.steps and self.terminated:
            out[-1] = True
        return out


class Source(Protocol):
    """What the column readers use of an opened recording
    (:class:`navlearn.replay.reader.Recording` is one)."""

    path: Path
    library: str  # the Header's library: which program wrote the file
    truncated: bool
    damaged: int
    fast_sensors: bool

    @property
    def layout_known(self) -> bool: ...

    def spec(self) -> Any: ...

    def episodes(
        self, sensors: bool = False, start: int = 0, stop: int | None = None, fast: bool = True
    ) -> Any: ...


def check_columns(eps: list[Episode], n_states: int, where: Any) -> None:
    """States of the space, actions 0..8 and finite rewards in every episode of ``eps``
    (:class:`RecordingError` naming the first bad one, ``where(i)``).

    One reduction a column over the whole batch, as uint64 so that a negative value is a
    huge one: per episode, three small reductions cost a rebuild 4-8 % (docs/design.md)."""
    if not eps:
        return
    s = np.concatenate([e.states for e in eps]).view(U64_VIEW)
    a = np.concatenate([e.actions for e in eps]).view(U64_VIEW)
    r = np.concatenate([e.rewards for e in eps])
    if s.size and (
        np.maximum.reduce(s) >= n_states
        or np.maximum.reduce(a) >= N_ACTIONS
        or not math.isfinite(np.add.reduce(r))
    ):
        for i, e in enumerate(eps):
            if e.steps and (
                e.states.view(U64_VIEW).max() >= n_states
                or e.actions.view(U64_VIEW).max() >= N_ACTIONS
                or not np.isfinite(e.rewards).all()
            ):
                raise RecordingError(f"{where(i)}: a state, action or reward out of range")


CHECK_BATCH = 64  # episodes checked at once by check_columns


def decode_episode(data: bytes, t: int, n_states: int, where: Any) -> Episode:
    """An /episode message's bytes as an :class:`Episode` (:class:`RecordingError` naming
    the record): navlearn's protobuf, an outcome, columns of ``steps`` values and a final
    state of the space; :func:`check_columns` checks its columns' values."""
    try:
        e = m.Episode.FromString(data)
    except Exception as exc:  # noqa: BLE001 - protobuf's DecodeError and friends
        raise RecordingError(f"{_where(where)}: not a navlearn Episode message ({exc})") from None
    return episode_from_message(e, t, n_states, where)


def _where(where: Any) -> str:
    """A record's name: given as text, or as (path, position) of an /episode message,
    formatted only for an error (it is passed once an episode)."""
    return where if isinstance(where, str) else f"{where[0]}: /episode {where[1]}"


U64_VIEW = np.dtype(np.uint64)


def episode_from_message(e: Any, t: int, n_states: int | None = None, where: Any = "") -> Episode:
    """An Episode from a decoded ``/episode`` message logged at ``t`` (ns); with
    ``n_states``, its columns are checked against the space (:func:`decode_episode`)."""
    states = np.array(e.states, dtype=np.int64)
    actions = np.array(e.actions, dtype=np.int64)
    rewards = np.array(e.rewards, dtype=np.float64)
    n = e.steps
    if n_states is not None:  # the scalar checks; check_columns checks the arrays
        if not 0 < e.outcome < len(m.OUTCOMES):
            raise RecordingError(f"{_where(where)}: outcome {e.outcome} is not one of navlearn's")
        if not (len(states) == len(actions) == len(e.modes) == len(e.learned) == len(rewards) == n):
            raise RecordingError(f"{_where(where)}: decision columns do not hold {n} values each")
        if not 0 <= e.final_state < n_states:
            raise RecordingError(f"{_where(where)}: final state {e.final_state} out of range")
    nxt = np.empty_like(states)
    if len(states):
        nxt[:-1] = states[1:]
        nxt[-1] = e.final_state
    return Episode(
        index=e.index,
        world=e.world,
        seed=e.seed,
        outcome=m.OUTCOMES[e.outcome] if 0 <= e.outcome < len(m.OUTCOMES) else "?",
        steps=n,
        ticks=e.ticks,
        duration=e.duration,
        start_pose=(e.start_x, e.start_y, e.start_heading),
        end_pose=(e.end_x, e.end_y, e.end_heading),
        states=states,
        actions=actions,
        modes=np.array(e.modes, dtype=np.int64),
        learned=np.array(e.learned, dtype=bool),
        rewards=rewards,
        next_states=nxt,
        terminated=e.terminated,
        truncated=e.truncated,
        end_time_ns=t,
    )


def pad_sensors(ep: Episode, lost: bool) -> None:
    """Give every sensor column ``steps`` rows: rows lost with a damaged chunk (or missing
    from a filtered file) become NaN at the front, their times the episode's end."""
    n = ep.steps
    assert ep.t is not None, "padding an episode read without sensors"
    cols = {"pose": 3, "sonar": 12, "camera": 4}
    short = lost or len(ep.t) != n or any(len(getattr(ep, c)) != n for c in cols)
    if not short:
        return
    ep.sensors_lost = True
    end = ep.end_time_ns / 1e9
    t = ep.t[max(len(ep.t) - n, 0) :]
    ep.t = np.concatenate([np.full(n - len(t), end), t])
    for c, w in cols.items():
        a = getattr(ep, c)[max(len(getattr(ep, c)) - n, 0) :]
        setattr(ep, c, np.concatenate([np.full((n - len(a), w), np.nan), a]))
