"""The empirical model of a world over the discrete states, and the two estimators that
use the recorded decisions directly (:class:`TransitionModel`, :func:`weighted_is`).

``TransitionModel``: counts of (s, a) -> (s', end) over every recorded decision, with
the recorded start states; :meth:`TransitionModel.rollouts` estimates a policy's
success by rollouts in it, a state-action never recorded ending the rollout as a failure
(pessimism) and counted. It is the naive estimator of docs/memory.md: the states alias
many places, so a path stitched from other episodes' transitions is not the policy's.

``weighted_is``: per-episode weighted importance sampling of the recorded episodes (the
reward is 1 at the end of a success only, so per-decision and per-episode weights
agree): each decision's behaviour probability from its recorded mode, P's (POLICY, 1),
epsilon-greedy's greedy (GREEDY, 1 - eps + eps / 9) or explored (EXPLORE, eps / 9), with
epsilon from the recording's schedule at the episode's trial.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from navlearn.codes import N_ACTIONS, Mode, Outcome
from navlearn.errors import RecordingError

# what a decision led to: on (0), or one of the episode's ends
ON, REACHED, COLLIDED, OUT, TIMEOUT = 0, 1, 2, 3, 4
_ENDS = {
    Outcome.REACHED.name: REACHED,
    Outcome.COLLIDED.name: COLLIDED,
    Outcome.OUT_OF_FIELD.name: OUT,
    Outcome.TIMEOUT.name: TIMEOUT,
}


@dataclass(frozen=True)
class Rollouts:
    success_rate: float
    unseen: float
    """the fraction of rollouts that met a state-action never recorded (counted failed)"""
    rollouts: int


@dataclass
class TransitionModel:
    """Counts of (s, a) -> (s', end) from recorded decisions, and the recorded starts."""

    n_states: int
    keys: np.ndarray
    """(m,) int64, sorted: (s * 9 + a) * (n_states * 5) + s' * 5 + end"""
    counts: np.ndarray
    """(m,) int64, how often each key was recorded"""
    starts: np.ndarray
    """(n_states,) int64: episodes that started in each state"""
    max_steps: int
    """decisions a rollout lasts at most (the longest recorded episode's)"""

    @classmethod
    def from_decisions(
        cls, n_states: int, decisions: list[tuple[np.ndarray, np.ndarray, np.ndarray, int]],
        start_states: list[int],
    ) -> TransitionModel:  # fmt: skip
        """From episodes as (states, actions, next_states, end) and the start states of
        those from the start region."""
        keys: list[np.ndarray] = []
        longest = 1
        for states, actions, nxt, end in decisions:
            e = np.zeros(states.size, np.int64)
            e[-1] = end
            keys.append((states * N_ACTIONS + actions) * (n_states * 5) + nxt * 5 + e)
            longest = max(longest, int(states.size))
        allk = np.concatenate(keys) if keys else np.empty(0, np.int64)
        uniq, counts = np.unique(allk, return_counts=True)
        starts = np.bincount(np.asarray(start_states, np.int64), minlength=n_states)
        return cls(n_states, uniq, counts.astype(np.int64), starts, longest)

    def save(self, path: Path) -> None:
        np.savez(path, n_states=self.n_states, keys=self.keys, counts=self.counts,
                 starts=self.starts, max_steps=self.max_steps)  # fmt: skip

    @classmethod
    def load(cls, path: Path) -> TransitionModel:
        """A saved model, checked: shapes, types and ranges (hostile input)."""
        try:
            with np.load(path, allow_pickle=False) as z:
                got = {k: z[k] for k in ("n_states", "keys", "counts", "starts", "max_steps")}
        except (OSError, ValueError, KeyError) as exc:
            raise RecordingError(f"{path}: not a navlearn model ({exc})") from None
        scalars = (got["n_states"], got["max_steps"])
        if not all(v.shape == () and v.dtype.kind in "iu" for v in scalars):
            raise RecordingError(f"{path}: a model whose n_states and max_steps are not integers")
        n = int(got["n_states"])
        keys, counts, starts = got["keys"], got["counts"], got["starts"]
        ok = (
            0 < n <= 1_000_000 and keys.dtype == np.int64 and counts.dtype == np.int64
            and starts.dtype.kind in "iu"
            and keys.shape == counts.shape and keys.ndim == 1 and starts.shape == (n,)
            and (keys.size == 0 or (keys.min() >= 0 and keys.max() < n * N_ACTIONS * n * 5))
            and bool(np.all(counts > 0)) and bool(np.all(starts >= 0))
            and bool(np.all(np.diff(keys) > 0)) and 0 < int(got["max_steps"]) <= 10_000_000
        )  # fmt: skip
        if not ok:
            raise RecordingError(f"{path}: a model whose arrays do not fit together")
        return cls(n, keys, counts, starts.astype(np.int64), int(got["max_steps"]))

    @property
    def decisions(self) -> int:
        return int(self.counts.sum())

    def seen(self) -> int:
        """Distinct state-actions recorded."""
        return int(np.unique(self.keys // (self.n_states * 5)).size)

    def rollouts(self, actions: np.ndarray, n: int, rng: np.random.Generator) -> Rollouts:
        """The policy's success rate by ``n`` rollouts from the recorded starts."""
        if self.starts.sum() == 0:
            raise RecordingError("the model holds no episode from the start region")
        width = self.n_states * 5
        sa = self.keys // width
        row_lo = np.searchsorted(sa, np.arange(self.n_states * N_ACTIONS), "left")
        row_hi = np.searchsorted(sa, np.arange(self.n_states * N_ACTIONS), "right")
        cum = np.cumsum(self.counts)
        before = np.concatenate(([0], cum))
        p = self.starts / self.starts.sum()
        s = rng.choice(self.n_states, size=n, p=p)
        act = np.asarray(actions, np.int64)
        reached = np.zeros(n, bool)
        unseen = np.zeros(n, bool)
        alive = np.arange(n)
        for _ in range(self.max_steps):
            if alive.size == 0:
                break
            row = s[alive] * N_ACTIONS + act[s[alive]]
            lo, hi = row_lo[row], row_hi[row]
            missing = hi == lo
            unseen[alive[missing]] = True
            alive, lo, hi = alive[~missing], lo[~missing], hi[~missing]
            u = before[lo] + rng.random(alive.size) * (before[hi] - before[lo])
            pick = np.searchsorted(cum, u, "right")
            rest = self.keys[pick] % width
            end = rest % 5
            s[alive] = rest // 5
            reached[alive[end == REACHED]] = True
            alive = alive[(end == ON) | (end == TIMEOUT)]
        return Rollouts(float(reached.mean()), float(unseen.mean()), n)


@dataclass(frozen=True)
class Importance:
    success_rate: float | None
    """None when no recorded episode acts as the policy throughout"""
    effective: float
    """the effective sample size, (sum w)^2 / sum w^2"""
    matching: int
    """recorded episodes whose every action is the policy's"""
    episodes: int


def behaviour_log_prob(modes: np.ndarray, epsilon: float) -> np.ndarray:
    """log pi_b(a | s) of each recorded decision from its mode (module docstring)."""
    greedy = max(1e-300, 1.0 - epsilon + epsilon / N_ACTIONS)
    explored = max(1e-300, epsilon / N_ACTIONS)
    out = np.zeros(modes.size)
    out[modes == int(Mode.GREEDY)] = np.log(greedy)
    out[modes == int(Mode.EXPLORE)] = np.log(explored)
    return out


def weighted_is(
    actions: np.ndarray, episodes: list[tuple[np.ndarray, np.ndarray, float, bool]]
) -> Importance:
    """Weighted importance sampling over ``episodes`` as (states, actions, log pi_b of
    each decision summed, reached) of a deterministic policy ``actions``."""
    act = np.asarray(actions, np.int64)
    logw, wins = [], []
    for states, acts, logb, reached in episodes:
        if np.array_equal(act[states], acts):
            logw.append(-logb)
            wins.append(reached)
    if not logw:
        return Importance(None, 0.0, 0, len(episodes))
    lw = np.array(logw)
    w = np.exp(lw - lw.max())
    rate = float(np.sum(w * np.array(wins, float)) / w.sum())
    return Importance(rate, float(w.sum() ** 2 / np.sum(w * w)), len(logw), len(episodes))
