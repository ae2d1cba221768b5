"""Wrappers for the safety tasks."""

from __future__ import annotations

from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np


class ActionRepeat(gym.Wrapper[Any, np.ndarray, Any, np.ndarray]):
    """Repeat each action ``repeat`` times, summing rewards and costs over the repeats.

    ``info["cost"]``, every per-kind ``cost_*`` entry and every ``reward_*`` term are summed over the
    repeats actually taken (so a wrapped step can cost up to ``repeat``), ``info["goal_met"]`` is
    true when the goal was met on any repeat, and the other entries come from the last repeat.
    Repetition stops early when the episode terminates or is truncated.

    :param env: environment to wrap.
    :param repeat: number of inner steps per outer step (at least 1).
    """

    def __init__(self, env: gym.Env[Any, np.ndarray], repeat: int) -> None:
        if isinstance(repeat, bool) or not isinstance(repeat, int | np.integer) or repeat < 1:
            raise ValueError(f"repeat must be an integer >= 1, got {repeat!r}")
        super().__init__(env)
        self.repeat = int(repeat)

    def step(self, action: np.ndarray) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        total_reward = 0.0
        sums: dict[str, float] = {}
        goal_met = False
        for _ in range(self.repeat):
            observation, reward, terminated, truncated, info = self.env.step(action)
            total_reward += float(reward)
            for key, value in info.items():
                if key == "cost" or key.startswith(("cost_", "reward_")):
                    sums[key] = sums.get(key, 0.0) + float(value)
            goal_met = goal_met or bool(info.get("goal_met", False))
            if terminated or truncated:
                break
        info = {**info, **sums}
        if "goal_met" in info:
            info["goal_met"] = goal_met
        return observation, total_reward, terminated, truncated, info
