"""Tabular Q-learning (paper section 2, docs/learning.md): the update rule, action selection, policies.

The update rule exists once, in :func:`td_update`. Online learning, relearning and the
offline rebuild all call it, so a rebuilt Q-table equals the online one bit for bit.
Q is handled as a list of rows (``list[list[float]]``) in the hot loops, because scalar
access to Python floats is several times faster than to NumPy elements; the arithmetic
is IEEE double either way, and :func:`to_array` / :func:`to_rows` convert at the edges.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from navlearn.codes import N_ACTIONS

Rows = list[list[float]]


def td_update(
    q: Rows | np.ndarray,
    s: int,
    a: int,
    r: float,
    s2: int,
    terminal: bool,
    alpha: float,
    gamma: float,
) -> None:
    """``Q(s,a) <- (1 - alpha) Q(s,a) + alpha (r + gamma max_a' Q(s',a'))``, in place.

    No bootstrap from a terminal state (target reached, collision, out of field); a
    time-out is a truncation and does bootstrap.
    """
    row = q[s]
    target = r if terminal else r + gamma * max(q[s2])
    row[a] = (1.0 - alpha) * row[a] + alpha * target


def greedy_action(row: Sequence[float]) -> int:
    """argmax with ties to the lowest action index, so that P is a function of Q alone."""
    best = 0
    best_v = row[0]
    for i in range(1, len(row)):
        if row[i] > best_v:
            best, best_v = i, row[i]
    return best


def greedy_policy(q: np.ndarray) -> np.ndarray:
    """P(s) = argmax_a Q(s, a), lowest index on ties, for every state (int64 array)."""
    return np.argmax(np.asarray(q), axis=1)


def epsilon_greedy(
    row: Sequence[float], epsilon: float, rng: np.random.Generator
) -> tuple[int, bool]:
    """(action, explored): a random action with probability epsilon, else greedy.

    The greedy choice breaks ties at random, so an all-zero row (Q = 0) is a random walk.
    """
    if rng.random() < epsilon:
        return int(rng.integers(N_ACTIONS)), True
    m = max(row)
    ties = [i for i, v in enumerate(row) if v == m]
    if len(ties) == 1:
        return ties[0], False
    return ties[int(rng.integers(len(ties)))], False


def new_q(n_states: int, value: float = 0.0) -> np.ndarray:
    """A Q-table of ``n_states`` x 9 actions, every entry ``value`` (the paper: 0)."""
    return np.full((n_states, N_ACTIONS), value, dtype=np.float64)


def new_visits(n_states: int) -> np.ndarray:
    """Visit counts N(s, a), all zero."""
    return np.zeros((n_states, N_ACTIONS), dtype=np.int64)


def to_rows(q: np.ndarray) -> Rows:
    """A Q-table as a list of rows of Python floats, for the hot loops."""
    return np.asarray(q, dtype=np.float64).tolist()


def to_array(q: Rows | np.ndarray) -> np.ndarray:
    """A Q-table as a float64 array."""
    return np.array(q, dtype=np.float64)
