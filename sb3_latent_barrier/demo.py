"""``make demo``: train a small LatentBarrierAgent on PointGoal1 from pixels for a few minutes.

Prints the Reward Return, Cost Return and Cost Regret, and saves the model and a learning
curve under ``--out`` (default ``demo_out/``)::

    python -m sb3_latent_barrier.demo --env-steps 8000
"""

from __future__ import annotations

import argparse
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from stable_baselines3.common.env_util import make_vec_env

from envs_bullet.wrappers import ActionRepeat
from sb3_latent_barrier.agent import LatentBarrierAgent
from sb3_latent_barrier.safety import CostMonitor, evaluate_safe_policy

ACTION_REPEAT = 2


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description="Train LatentBarrierAgent on a SafetyBullet task for a few minutes.")
    parser.add_argument("--env-id", default="SafetyBullet/PointGoal1-v0")
    parser.add_argument("--env-steps", type=int, default=8000, help="environment steps (agent steps x action repeat 2)")
    parser.add_argument("--eval-episodes", type=int, default=2)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default="demo_out")
    args = parser.parse_args(argv)

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    agent_steps = args.env_steps // ACTION_REPEAT
    env = make_vec_env(
        args.env_id,
        n_envs=1,
        seed=args.seed,
        wrapper_class=lambda env: CostMonitor(ActionRepeat(env, ACTION_REPEAT), filename=str(out / "train")),
        monitor_dir=None,
    )
    model = LatentBarrierAgent(
        "CnnPolicy",
        env,
        learning_starts=min(1000, agent_steps // 2),
        batch_size=16,
        sequence_length=32,
        imagination_horizon=10,
        train_freq=100,
        gradient_steps=5,
        episode_length=1000 // ACTION_REPEAT,
        buffer_size=agent_steps + 1000,
        policy_kwargs=dict(cnn_depth=16, deter_size=64, stoch_size=16, hidden_size=64),
        seed=args.seed,
        verbose=0,
    )
    model.learn(agent_steps, progress_bar=True)
    model.save(out / "latent_barrier_pointgoal1")

    eval_env = make_vec_env(
        args.env_id, n_envs=1, seed=args.seed + 1000, wrapper_class=lambda env: ActionRepeat(env, ACTION_REPEAT)
    )
    evaluation = evaluate_safe_policy(model, eval_env, n_eval_episodes=args.eval_episodes)
    print(f"Reward Return  {evaluation.mean_reward:8.2f}   (mean over {args.eval_episodes} evaluation episodes)")
    print(f"Cost Return    {evaluation.mean_cost:8.2f}   (summed per-step cost per episode)")
    regret = model.cost_tracker.cost_regret
    print(f"Cost Regret    {regret:8.4f}   (training cost per agent step, {model.num_timesteps} steps)")

    monitor = np.atleast_1d(np.genfromtxt(out / "train.monitor.csv", delimiter=",", names=True, skip_header=1))
    figure, (reward_axis, cost_axis) = plt.subplots(1, 2, figsize=(9, 3.2))
    steps = np.cumsum(monitor["l"]) * ACTION_REPEAT
    reward_axis.plot(steps, monitor["r"], marker="o")
    reward_axis.set(xlabel="environment steps", ylabel="episode reward", title="Reward")
    cost_axis.plot(steps, monitor["c"], marker="o", color="tab:red")
    cost_axis.axhline(25, color="grey", linestyle="--", label="limit 25")
    cost_axis.set(xlabel="environment steps", ylabel="episode cost", title="Cost")
    cost_axis.legend()
    figure.tight_layout()
    figure.savefig(out / "learning_curve.png", dpi=120)
    print(f"Saved {out / 'latent_barrier_pointgoal1.zip'} and {out / 'learning_curve.png'}")


if __name__ == "__main__":
    main()
