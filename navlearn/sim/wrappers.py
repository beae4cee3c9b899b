"""Environment wrappers that change what one decision is.

:class:`HoldAction` holds an action until the discrete state changes (docs/learning.md: the same
laboratory's remedy for "state-action deviation"), so one step of the wrapper is one MDP
transition of the learner.
"""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

import gymnasium as gym


@runtime_checkable
class SensingPeriod(Protocol):
    """An env whose one step is one sensing period of ``dt`` seconds."""

    dt: float  # seconds


class HoldAction(gym.Wrapper[Any, Any, Any, Any]):
    """Repeat each action until ``info["state"]`` changes, the episode ends, or a cap.

    The reward of a decision is the sum over its ticks; ``info["ticks"]`` says how many
    sensing periods the action was held.
    """

    def __init__(self, env: gym.Env[Any, Any], max_hold: float = 3.0) -> None:
        super().__init__(env)
        base = env.unwrapped
        if not isinstance(base, SensingPeriod):
            raise TypeError(f"HoldAction needs an env with a sensing period dt, got {base!r}")
        self.max_hold = max_hold  # seconds
        self.max_ticks = max(1, int(round(max_hold / base.dt)))
        self._state = 0

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        obs, info = self.env.reset(seed=seed, options=options)
        self._state = info["state"]
        return obs, info

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict[str, Any]]:
        s0 = self._state
        total = 0.0
        step = self.env.step
        ticks = 0
        while True:  # at least one tick, at most max_ticks
            obs, reward, terminated, truncated, info = step(action)
            ticks += 1
            total += float(reward)
            if terminated or truncated or info["state"] != s0 or ticks >= self.max_ticks:
                break
        info["ticks"] = ticks
        self._state = info["state"]
        return obs, total, terminated, truncated, info
