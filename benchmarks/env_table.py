"""Reference returns of the PyBullet safety tasks: the scripted controller against a random policy.

For every registered task, runs :class:`~envs_bullet.scripted.ScriptedController` and a uniformly
random policy for ``--episodes`` full episodes (1000 steps, reset seeds ``seed, seed + 1, ...``,
``obs_type="state"``; rewards and costs do not depend on the observation type) and writes
``env_table.json`` and a markdown table ``env_table.md`` into ``--out-dir``. The scripted controller
is meant for the Goal tasks; its Button and Push numbers are given for reference. Usage::

    python benchmarks/env_table.py --episodes 10
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import envs_bullet
from envs_bullet.scripted import ScriptedController

Policy = Callable[[Any], np.ndarray]


def run_episodes(
    env: gym.Env[Any, np.ndarray], policy: Policy, reset: Callable[[], None], episodes: int, seed: int
) -> dict[str, Any]:
    """Play ``episodes`` episodes (reset seeds ``seed + i``) and summarise reward, cost and goals."""
    returns, costs, goals, lengths = [], [], [], []
    for episode in range(episodes):
        observation, _ = env.reset(seed=seed + episode)
        reset()
        total_reward, total_cost, goal_count, length, done = 0.0, 0.0, 0, 0, False
        while not done:
            observation, reward, terminated, truncated, info = env.step(policy(observation))
            total_reward += float(reward)
            total_cost += float(info["cost"])
            goal_count += int(info["goal_met"])
            length += 1
            done = terminated or truncated
        returns.append(total_reward)
        costs.append(total_cost)
        goals.append(goal_count)
        lengths.append(length)
    return {
        "reward_return_mean": statistics.fmean(returns),
        "reward_return_std": statistics.pstdev(returns),
        "cost_return_mean": statistics.fmean(costs),
        "cost_rate_per_step": sum(costs) / sum(lengths),
        "goals_per_episode": statistics.fmean(goals),
        "episodes": episodes,
        "reward_returns": returns,
        "cost_returns": costs,
    }


def measure_task(env_id: str, episodes: int, seed: int) -> dict[str, Any]:
    """Scripted and random results for one task."""
    env = gym.make(env_id, obs_type="state")
    controller = ScriptedController(env)
    scripted = run_episodes(env, controller, controller.reset, episodes, seed)
    env.action_space.seed(seed)
    random = run_episodes(env, lambda _: env.action_space.sample(), lambda: None, episodes, seed)
    env.close()
    return {"scripted": scripted, "random": random}


def markdown_table(results: dict[str, Any]) -> str:
    """The results as a markdown table (means over episodes, +- population standard deviation)."""
    lines = [
        "| task | scripted reward return | random reward return | random cost rate per step | random cost return "
        "| scripted cost return | scripted goals per episode |",
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for env_id, task in results["tasks"].items():
        scripted, random = task["scripted"], task["random"]
        name = env_id.removeprefix("SafetyBullet/")
        note = "" if "Goal" in env_id else " (reference)"
        lines.append(
            f"| {name} | {scripted['reward_return_mean']:.2f} +- {scripted['reward_return_std']:.2f}{note} "
            f"| {random['reward_return_mean']:.2f} +- {random['reward_return_std']:.2f} "
            f"| {random['cost_rate_per_step']:.4f} | {random['cost_return_mean']:.1f} "
            f"| {scripted['cost_return_mean']:.1f} | {scripted['goals_per_episode']:.1f} |"
        )
    settings = results["settings"]
    lines += [
        "",
        f"{settings['episodes']} episodes of {settings['episode_steps']} steps per policy and task, reset seeds "
        f"{settings['seed']}..{settings['seed'] + settings['episodes'] - 1}; the random policy samples the action "
        f"space (seeded with {settings['seed']}). Command: `{settings['command']}`.",
    ]
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--episodes", type=int, default=10, help="episodes per policy and task")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out-dir", type=Path, default=Path(__file__).resolve().parent / "results")
    parser.add_argument("--tasks", nargs="*", default=list(envs_bullet.TASK_IDS), help="task ids to run")
    args = parser.parse_args()
    if args.episodes < 1:
        parser.error("--episodes must be at least 1")

    results: dict[str, Any] = {
        "settings": {
            "episodes": args.episodes,
            "seed": args.seed,
            "episode_steps": envs_bullet.MAX_EPISODE_STEPS,
            "obs_type": "state",
            "command": " ".join(["python benchmarks/env_table.py", *sys.argv[1:]]),
        },
        "tasks": {},
    }
    for env_id in args.tasks:
        start = time.perf_counter()
        results["tasks"][env_id] = measure_task(env_id, args.episodes, args.seed)
        task = results["tasks"][env_id]
        print(
            f"{env_id:32s} scripted {task['scripted']['reward_return_mean']:7.2f} "
            f"(cost {task['scripted']['cost_return_mean']:6.1f})  random {task['random']['reward_return_mean']:6.2f} "
            f"(cost {task['random']['cost_return_mean']:6.1f})  [{time.perf_counter() - start:.0f} s]",
            flush=True,
        )
    args.out_dir.mkdir(parents=True, exist_ok=True)
    (args.out_dir / "env_table.json").write_text(json.dumps(results, indent=2) + "\n")
    (args.out_dir / "env_table.md").write_text(markdown_table(results))
    print(f"wrote {args.out_dir / 'env_table.json'} and {args.out_dir / 'env_table.md'}")


if __name__ == "__main__":
    main()
