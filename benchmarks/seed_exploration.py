"""How far the random seed episodes reach, and how many meet a hazard, as a function of ``seed_action_hold``.

The agent's seed phase (``learning_starts``) acts with uniform random actions; ``seed_action_hold=k`` holds
each for ``k`` agent steps. For each ``k`` this runs ``--episodes`` seed-phase episodes of a task through
``LatentBarrierAgent``'s own collection loop (``obs_type="state"``, action repeat 2, no update: only the
random actions are exercised) and writes, per ``k``: the episodes that met a hazard (cost > 0), the mean
episode cost, and the mean of each episode's largest distance of the robot from where it started.

Usage::

    python benchmarks/seed_exploration.py --holds 1 5 10 20 --episodes 20 --json benchmarks/results/seed_exploration.json
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3.common.vec_env import DummyVecEnv

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import envs_bullet  # noqa: F401  (registers the SafetyBullet ids)
from envs_bullet.wrappers import ActionRepeat
from machine import cpu_model
from sb3_latent_barrier import LatentBarrierAgent
from sb3_latent_barrier.safety import CostMonitor

ACTION_REPEAT = 2


class TravelRecorder(gym.Wrapper):
    """Records, per finished episode, the robot's largest distance from its start position."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.travel: list[float] = []
        self._start = np.zeros(2)
        self._farthest = 0.0

    def _xy(self) -> np.ndarray:
        return np.asarray(self.env.unwrapped.robot.xy[:2], dtype=np.float64)  # type: ignore[attr-defined]

    def reset(self, **kwargs: Any) -> tuple[Any, dict]:
        observation, info = self.env.reset(**kwargs)
        self._start = self._xy()
        self._farthest = 0.0
        return observation, info

    def step(self, action: np.ndarray) -> tuple[Any, float, bool, bool, dict]:
        observation, reward, terminated, truncated, info = self.env.step(action)
        self._farthest = max(self._farthest, float(np.linalg.norm(self._xy() - self._start)))
        if terminated or truncated:
            self.travel.append(self._farthest)
        return observation, float(reward), terminated, truncated, info


def seed_phase(env_id: str, hold: int, episodes: int, episode_steps: int, seed: int) -> dict[str, Any]:
    """``episodes`` seed-phase episodes with actions held ``hold`` agent steps; their costs and travel."""
    recorder: list[TravelRecorder] = []

    def build() -> gym.Env:
        env = gym.make(env_id, obs_type="state", max_episode_steps=episode_steps * ACTION_REPEAT)
        wrapped = TravelRecorder(ActionRepeat(env, ACTION_REPEAT))
        recorder.append(wrapped)
        return CostMonitor(wrapped)

    vec_env = DummyVecEnv([build])
    steps = episodes * episode_steps
    model = LatentBarrierAgent(
        "MlpPolicy",
        vec_env,
        learning_starts=steps + 1,  # the whole run is the seed phase: no update, no actor
        buffer_size=steps + 10,
        batch_size=2,
        sequence_length=4,
        train_freq=episode_steps,
        seed_action_hold=hold,
        episode_length=episode_steps,
        policy_kwargs=dict(deter_size=8, stoch_size=4, hidden_size=8),
        precision="fp32",
        seed=seed,
        device="cpu",
    )
    model.learn(steps)
    monitor = vec_env.envs[0]
    assert isinstance(monitor, CostMonitor)
    costs = [float(cost) for cost in monitor.get_episode_costs()][:episodes]
    travel = recorder[0].travel[:episodes]
    vec_env.close()
    return {
        "seed_action_hold": hold,
        "episodes": len(costs),
        "episodes_with_cost": sum(cost > 0 for cost in costs),
        "mean_episode_cost": float(np.mean(costs)),
        "mean_farthest_distance": float(np.mean(travel)),
        "episode_costs": costs,
        "farthest_distances": [round(value, 4) for value in travel],
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env-id", default="SafetyBullet/PointGoal1-v0")
    parser.add_argument("--holds", type=int, nargs="+", default=[1, 5, 10, 20])
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--episode-steps", type=int, default=500, help="agent steps per episode (action repeat 2)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", default=None, help="write the results here")
    args = parser.parse_args()
    th.set_num_threads(1)
    rows = [seed_phase(args.env_id, hold, args.episodes, args.episode_steps, args.seed) for hold in args.holds]
    for row in rows:
        print(
            f"hold {row['seed_action_hold']:>3}: {row['episodes_with_cost']} / {row['episodes']} episodes with cost, "
            f"mean cost {row['mean_episode_cost']:.1f}, mean farthest distance {row['mean_farthest_distance']:.2f} m"
        )
    result = {
        "command": " ".join(["python", "benchmarks/seed_exploration.py", *sys.argv[1:]]),
        "env_id": args.env_id,
        "action_repeat": ACTION_REPEAT,
        "episode_steps": args.episode_steps,
        "seed": args.seed,
        "rows": rows,
        "machine": {"cpu": cpu_model(), "torch": th.__version__, "python": platform.python_version()},
    }
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
