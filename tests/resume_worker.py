"""
A training run for the resume tests, run as a subprocess::

    python tests/resume_worker.py RUN_DIR --total 200 [--episode-steps 25]
        [--kill collection:K | update:K | save-model:K | save-buffer:K]

It trains :class:`~sb3_latent_barrier.LatentBarrierAgent` on SafetyBullet/PointGoal1-v0 (state observations,
episodes of ``--episode-steps``, tiny networks) with checkpoints every 50 steps, resuming from the newest complete
checkpoint in RUN_DIR when there is one. ``--kill`` makes the process SIGKILL itself at the K-th env step,
optimizer step, model save or replay-buffer save (the last two midway through writing the file). A run that
reaches ``--total`` writes ``final.npz`` (the replay buffer's arrays, the counters and the weights).
"""

from __future__ import annotations

import argparse
import os
import pathlib
import signal
import sys
from typing import Any

import gymnasium as gym
import numpy as np
import stable_baselines3.common.base_class as base_class
import stable_baselines3.common.off_policy_algorithm as off_policy_algorithm
import torch as th
from stable_baselines3.common.callbacks import CheckpointCallback
from stable_baselines3.common.logger import configure

from sb3_latent_barrier import LatentBarrierAgent
from sb3_latent_barrier.resume import latest_checkpoint, load_checkpoint

SAVE_FREQ = 50
CONFIG: dict[str, Any] = dict(
    buffer_size=1000,
    learning_starts=30,
    batch_size=4,
    sequence_length=8,
    imagination_horizon=4,
    train_freq=10,
    gradient_steps=1,
    policy_kwargs=dict(deter_size=16, stoch_size=4, hidden_size=16),
    precision="fp32",
)


def die() -> None:
    os.kill(os.getpid(), signal.SIGKILL)


class Countdown:
    """Calls :func:`die` on the ``at``-th call."""

    def __init__(self, at: int) -> None:
        self.calls = 0
        self.at = at

    def tick(self) -> None:
        self.calls += 1
        if self.calls == self.at:
            die()


class KillAtStep(gym.Wrapper):
    def __init__(self, env: gym.Env, countdown: Countdown) -> None:
        super().__init__(env)
        self.countdown = countdown

    def step(self, action: Any) -> Any:
        result = self.env.step(action)
        self.countdown.tick()
        return result


def install_kill(kind: str, countdown: Countdown) -> None:
    if kind == "update":
        optimize = LatentBarrierAgent._optimize

        def optimize_then_maybe_die(self: LatentBarrierAgent, *args: Any, **kwargs: Any) -> Any:
            countdown.tick()  # before the optimizer step: killed between the world model's and the actor's
            return optimize(self, *args, **kwargs)

        LatentBarrierAgent._optimize = optimize_then_maybe_die  # type: ignore[method-assign]
    elif kind == "save-model":
        save_to_zip_file = base_class.save_to_zip_file

        def save_model_then_maybe_die(save_path: Any, *args: Any, **kwargs: Any) -> None:
            save_to_zip_file(save_path, *args, **kwargs)
            countdown.tick()  # the temporary file is written but not yet renamed

        base_class.save_to_zip_file = save_model_then_maybe_die  # type: ignore[assignment]
    elif kind == "save-buffer":
        save_to_pkl = off_policy_algorithm.save_to_pkl

        def save_buffer_then_maybe_die(path: Any, obj: Any, verbose: int = 0) -> None:
            if countdown.calls + 1 == countdown.at:
                pathlib.Path(path).write_bytes(b"half a buffer")
            countdown.tick()
            save_to_pkl(path, obj, verbose)

        off_policy_algorithm.save_to_pkl = save_buffer_then_maybe_die  # type: ignore[assignment]
    elif kind != "collection":
        raise SystemExit(f"unknown kill point {kind!r}")


def make_env(countdown: Countdown | None, episode_steps: int) -> gym.Env:
    env = gym.make("SafetyBullet/PointGoal1-v0", obs_type="state", max_episode_steps=episode_steps)
    return KillAtStep(env, countdown) if countdown is not None else env


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("run_dir", type=pathlib.Path)
    parser.add_argument("--total", type=int, default=200)
    parser.add_argument("--episode-steps", type=int, default=25)
    parser.add_argument("--kill", default=None, help="collection:K | update:K | save-model:K | save-buffer:K")
    args = parser.parse_args()
    th.set_num_threads(1)
    kind, countdown = None, None
    if args.kill:
        kind, at = args.kill.split(":")
        countdown = Countdown(int(at))
        install_kill(kind, countdown)
    env = make_env(countdown if kind == "collection" else None, args.episode_steps)
    checkpoints = args.run_dir / "checkpoints"
    checkpoint = latest_checkpoint(checkpoints)
    if checkpoint is None:
        model = LatentBarrierAgent("MlpPolicy", env, seed=0, episode_length=args.episode_steps, **CONFIG)
        reset_num_timesteps = True
    else:
        model = load_checkpoint(LatentBarrierAgent, checkpoint, env=env)
        reset_num_timesteps = False
    started_at = model.num_timesteps
    model.set_logger(configure(str(args.run_dir / f"log_from_{started_at}"), ["csv"]))
    callback = CheckpointCallback(save_freq=SAVE_FREQ, save_path=str(checkpoints), save_replay_buffer=True)
    model.learn(args.total - model.num_timesteps, callback=callback, log_interval=1, reset_num_timesteps=reset_num_timesteps)
    buffer = model.replay_buffer
    arrays: dict[str, np.ndarray] = {}
    for name, value in buffer.__dict__.items():
        if isinstance(value, np.ndarray):
            arrays[f"buffer_{name}"] = value
        elif isinstance(value, dict):
            arrays.update({f"buffer_{name}_{key}": item for key, item in value.items() if isinstance(item, np.ndarray)})
    weights = {f"weight_{name}": value.detach().cpu().numpy() for name, value in model.policy.state_dict().items()}
    np.savez(
        args.run_dir / "final.npz",
        num_timesteps=model.num_timesteps,
        n_updates=model._n_updates,
        episode_num=model._episode_num,
        started_at=started_at,
        **arrays,
        **weights,
    )
    sys.exit(0)


if __name__ == "__main__":
    main()
