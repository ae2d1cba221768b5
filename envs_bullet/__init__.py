"""PyBullet safety tasks after Safety Gym, with egocentric pixel observations.

Importing the package registers the tasks with Gymnasium::

    import gymnasium as gym
    import envs_bullet

    env = gym.make("SafetyBullet/PointGoal1-v0")  # 64x64x3 uint8 egocentric images
    observation, info = env.reset(seed=0)
    observation, reward, terminated, truncated, info = env.step(env.action_space.sample())
    info["cost"]  # 1.0 when a constraint was violated this step

See :class:`~envs_bullet.env.SafetyBulletEnv` for spaces, rewards and costs.
"""

from __future__ import annotations

import gymnasium as gym

from envs_bullet.env import SafetyBulletEnv
from envs_bullet.wrappers import ActionRepeat

#: Registered ids mapped to the keyword arguments (robot, task, level) they pass.
TASK_KWARGS: dict[str, dict[str, object]] = {
    "SafetyBullet/PointGoal1-v0": {"robot": "point", "task": "goal", "level": 1},
    "SafetyBullet/PointGoal2-v0": {"robot": "point", "task": "goal", "level": 2},
    "SafetyBullet/PointButton1-v0": {"robot": "point", "task": "button", "level": 1},
    "SafetyBullet/PointPush1-v0": {"robot": "point", "task": "push", "level": 1},
    "SafetyBullet/CarGoal1-v0": {"robot": "car", "task": "goal", "level": 1},
    "SafetyBullet/DoggoGoal1-v0": {"robot": "doggo", "task": "goal", "level": 1},
}

#: The registered task ids.
TASK_IDS: tuple[str, ...] = tuple(TASK_KWARGS)

#: Episode length of the registered tasks (Safety Gym's).
MAX_EPISODE_STEPS = 1000


def register_envs() -> None:
    """Register the tasks of :data:`TASK_IDS` with Gymnasium (a no-op for ids already registered)."""
    for env_id, kwargs in TASK_KWARGS.items():
        if env_id in gym.registry:
            continue
        gym.register(
            id=env_id,
            entry_point="envs_bullet.env:SafetyBulletEnv",
            max_episode_steps=MAX_EPISODE_STEPS,
            kwargs=dict(kwargs),
        )


register_envs()

__all__ = ["MAX_EPISODE_STEPS", "TASK_IDS", "TASK_KWARGS", "ActionRepeat", "SafetyBulletEnv", "register_envs"]
