"""Environment wrappers that change what one decision is.

:class:`HoldAction` holds an action until the discrete state changes (SPEC 3: the same
laboratory's remedy for "state-action deviation"), so one step of the wrapper is one MDP
transition of the learner.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym


class HoldAction(gym.Wrapper):
    """Repeat each action until ``info["state"]`` changes, the episode ends, or a cap.

    The reward of a decision is the sum over its ticks; ``info["ticks"]`` says how many
    sensing periods the action was held.
    """

    def __init__(self, env: gym.Env, max_hold: float = 3.0) -> None:
        super().__init__(env)
        self.max_hold = max_hold  # seconds
        self.max_ticks = max(1, int(round(max_hold / env.unwrapped.dt)))
        self._state = 0

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        obs, info = self.env.reset(seed=seed, options=options)
        self._state = info["state"]
        return obs, info

    def step(self, action: Any):
        s0 = self._state
        total = 0.0
        step = self.env.step
        for k in range(1, self.max_ticks + 1):  # noqa: B007 - k is the tick count
            obs, reward, terminated, truncated, info = step(action)
            total += reward
            if terminated or truncated or info["state"] != s0:
                break
        info["ticks"] = k
        self._state = info["state"]
        return obs, total, terminated, truncated, info
