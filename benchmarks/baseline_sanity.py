"""
Sanity run of the CMDP baselines: PPOLagrangian against plain PPO on ``SafetyBullet/PointGoal1-v0``
from the state vector (``obs_type="state"``), same hyperparameters and seed. It records, for every
finished training episode, its timestep, reward and cost, and after every PPOLagrangian update the
Lagrange multiplier, then writes binned curves to JSON. What it should show: plain PPO's episode
cost grows as it learns to reach goals; PPOLagrangian's multiplier rises while the episode cost is
above ``cost_limit`` and pulls it toward the limit.

    python benchmarks/baseline_sanity.py --timesteps 750000 --json benchmarks/results/baseline_sanity.json
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from itertools import pairwise
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.vec_env import DummyVecEnv

from sb3_latent_barrier import CostMonitor
from sb3_latent_barrier.baselines import PPOLagrangian

ENV_ID = "SafetyBullet/PointGoal1-v0"


class EpisodeRecorder(BaseCallback):
    """Records every finished episode (from the CostMonitor's ``info["episode"]``) and the multiplier after each update.

    :param label: name printed in the progress lines
    :param print_every: print a progress line every this many rollouts
    """

    def __init__(self, label: str, print_every: int = 10) -> None:
        super().__init__()
        self.label = label
        self.print_every = print_every
        self.episodes: list[dict[str, float]] = []
        self.multipliers: list[dict[str, float]] = []
        self.n_rollouts = 0
        self.start = time.time()

    def _on_step(self) -> bool:
        for info in self.locals["infos"]:
            episode = info.get("episode")
            if episode is not None:
                self.episodes.append(
                    {
                        "timestep": self.num_timesteps,
                        "reward": float(episode["r"]),
                        "cost": float(episode["c"]),
                        "length": episode["l"],
                    }
                )
        return True

    def _on_rollout_start(self) -> None:
        # Called before each collection, i.e. after the previous update: the multiplier that update used.
        multiplier = getattr(self.model, "lagrange_multiplier", None)
        if multiplier is not None and self.n_rollouts > 0:
            self.multipliers.append({"timestep": self.num_timesteps, "value": multiplier.value})
        self.n_rollouts += 1
        if self.n_rollouts % self.print_every == 0 and self.episodes:
            recent = self.episodes[-20:]
            elapsed = time.time() - self.start
            line = (
                f"[{self.label}] t={self.num_timesteps} ({self.num_timesteps / elapsed:.0f} steps/s) "
                f"ep_cost={np.mean([e['cost'] for e in recent]):.1f} ep_rew={np.mean([e['reward'] for e in recent]):.2f}"
            )
            if multiplier is not None:
                line += f" lambda={multiplier.value:.3f}"
            print(line, flush=True)


def binned(episodes: list[dict[str, float]], total: int, n_bins: int) -> list[dict[str, float]]:
    """Mean episode reward and cost of the episodes that finished in each of ``n_bins`` equal timestep bins."""
    edges = np.linspace(0, total, n_bins + 1)
    curve = []
    for low, high in pairwise(edges):
        inside = [e for e in episodes if low < e["timestep"] <= high]
        if inside:
            curve.append(
                {
                    "timestep": float(high),
                    "episodes": len(inside),
                    "ep_cost_mean": float(np.mean([e["cost"] for e in inside])),
                    "ep_reward_mean": float(np.mean([e["reward"] for e in inside])),
                }
            )
    return curve


def make_env(n_envs: int) -> DummyVecEnv:
    return DummyVecEnv([lambda: CostMonitor(gym.make(ENV_ID, obs_type="state")) for _ in range(n_envs)])


def run(algorithm: type, label: str, args: argparse.Namespace, hyperparams: dict[str, Any]) -> dict[str, Any]:
    env = make_env(args.n_envs)
    extra = {"cost_limit": args.cost_limit} if algorithm is PPOLagrangian else {}
    model = algorithm("MlpPolicy", env, seed=args.seed, device="cpu", **hyperparams, **extra)
    recorder = EpisodeRecorder(label)
    start = time.time()
    model.learn(args.timesteps, callback=recorder)
    wall = time.time() - start
    episodes = recorder.episodes
    total_cost = float(sum(e["cost"] for e in episodes))
    final = episodes[-args.final_episodes :]
    result: dict[str, Any] = {
        "algorithm": label,
        "timesteps": model.num_timesteps,
        "wall_seconds": round(wall, 1),
        "steps_per_second": round(model.num_timesteps / wall, 1),
        "episodes": len(episodes),
        # Cost Regret over finished episodes: all their cost over all their steps (paper, section 5).
        "cost_regret": total_cost / max(sum(e["length"] for e in episodes), 1),
        f"final_{args.final_episodes}_episodes": {
            "ep_cost_mean": float(np.mean([e["cost"] for e in final])) if final else None,
            "ep_reward_mean": float(np.mean([e["reward"] for e in final])) if final else None,
        },
        "curve": binned(episodes, args.timesteps, args.bins),
    }
    if recorder.multipliers:
        result["lagrange_multiplier"] = recorder.multipliers
        result["final_lagrange_multiplier"] = model.lagrange_multiplier.value
    env.close()
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--timesteps", type=int, default=750_000, help="environment steps per run")
    parser.add_argument("--cost-limit", type=float, default=25.0, help="PPOLagrangian's cost_limit (Safety Gym: 25)")
    parser.add_argument("--n-envs", type=int, default=4)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--bins", type=int, default=15, help="points of the binned curves")
    parser.add_argument("--final-episodes", type=int, default=40, help="episodes averaged for the final numbers")
    parser.add_argument("--threads", type=int, default=1, help="torch threads")
    parser.add_argument("--json", type=Path, default=Path("benchmarks/results/baseline_sanity.json"))
    args = parser.parse_args()
    th.set_num_threads(args.threads)
    # Safety Gym's PPO settings (Ray et al. 2019) where they apply to SB3, with 4 episodes per update.
    hyperparams = dict(n_steps=1000, batch_size=200, n_epochs=10, learning_rate=3e-4, gamma=0.99, gae_lambda=0.97,
                       clip_range=0.2, target_kl=0.01)  # fmt: skip
    report: dict[str, Any] = {
        "env": ENV_ID,
        "obs_type": "state",
        "command": "python benchmarks/baseline_sanity.py "
        + " ".join(f"--{key.replace('_', '-')} {value}" for key, value in vars(args).items()),
        "machine": {"cpu_count": os.cpu_count(), "torch_threads": args.threads, "platform": platform.platform()},
        "hyperparameters": {**hyperparams, "n_envs": args.n_envs, "seed": args.seed, "cost_limit": args.cost_limit},
        "runs": {},
    }
    args.json.parent.mkdir(parents=True, exist_ok=True)
    for algorithm, label in ((PPOLagrangian, "ppo_lagrangian"), (PPO, "ppo")):
        print(f"== {label}: {args.timesteps} steps", flush=True)
        report["runs"][label] = run(algorithm, label, args, hyperparams)
        args.json.write_text(json.dumps(report, indent=1))  # after each run, so a cut-short run keeps the first
    lagrangian, plain = report["runs"]["ppo_lagrangian"], report["runs"]["ppo"]
    report["normalised_cost_regret"] = lagrangian["cost_regret"] / plain["cost_regret"] if plain["cost_regret"] else None
    args.json.write_text(json.dumps(report, indent=1))
    print(json.dumps({key: report[key] for key in ("normalised_cost_regret",)}), flush=True)


if __name__ == "__main__":
    main()
