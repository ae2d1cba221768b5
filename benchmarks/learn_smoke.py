"""A small-config LatentBarrierAgent run on PointGoal1 from pixels, then a look at what it learned.

Trains for ``--env-steps`` environment steps (action repeat 2), then rolls the agent out on
held-out episodes (new seeds) and writes:

- ``reconstruction.png``: real frames above their reconstructions from the posterior latent;
- the safety predictor's ROC AUC against the real cost labels;
- the barrier's sign agreement with the real labels (B > 0 on safe steps, B < 0 on unsafe ones);
- the same two scores on held-out episodes driven by random actions held ``--random-eval-hold`` steps;
- ``learn_smoke.json`` with those numbers, the training curve and the machine.

Usage::

    python benchmarks/learn_smoke.py --threads 1 --seed 0 --out benchmarks/results/learn_smoke_run

The defaults are the configuration whose runs on seeds 0-5 all met the scores' goal (ROC AUC and sign agreement
at least 0.9 on held-out episodes; the README's learn_smoke table, ``bsteps5_fp32`` rows): 20k env steps, a seed
phase of 8 random episodes, 6 updates per 100 agent steps, the barrier at learning rate 1e-3 with margin 0.1 and
alpha 0.2, refit 5 steps per update. Where they leave the paper's code, the help of the flag says so.
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import cv2
import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3.common.utils import set_random_seed
from stable_baselines3.common.vec_env import DummyVecEnv, VecTransposeImage

from envs_bullet.wrappers import ActionRepeat
from machine import cpu_model
from sb3_latent_barrier import LatentBarrierAgent
from sb3_latent_barrier.agent import BARRIER_START_LABELS
from sb3_latent_barrier.diagnostics import (
    barrier_errors_near_hazards,
    barrier_sign_agreement,
    collect_latent_episodes,
    imagined_barrier_profile,
    imagined_hazard_reach,
    reconstruct_frames,
    reconstruction_grid,
    roc_auc,
)
from sb3_latent_barrier.safety import CostMonitor

ACTION_REPEAT = 2
#: policy_kwargs of ``--model-size``; "paper" is LatentBarrierAgent's own default (the paper's code, Dreamer).
MODEL_SIZES = {
    "small": {"cnn_depth": 16, "deter_size": 100, "stoch_size": 20, "hidden_size": 100},
    "paper": {"cnn_depth": 32, "deter_size": 200, "stoch_size": 30, "hidden_size": 200},
}
#: Thresholds at which the held-out scores also read the safety predictor's labels.
PREDICTOR_THRESHOLDS = (0.05, 0.1, 0.2, 0.3, 0.5)


def update_precision(model: LatentBarrierAgent) -> str:
    """``"bf16"`` where the model's updates run under bf16 autocast, else ``"fp32"``."""
    return "bf16" if model.use_bf16 else "fp32"


def model_sizes(model: LatentBarrierAgent) -> dict[str, int]:
    """The network sizes of a built agent, keyed as ``MODEL_SIZES``."""
    return {name: int(getattr(model.policy, name)) for name in MODEL_SIZES["small"]}


def make_env(env_id: str, seed: int, monitor_path: str | None = None) -> DummyVecEnv:
    def build() -> gym.Env:
        env = CostMonitor(ActionRepeat(gym.make(env_id), ACTION_REPEAT), filename=monitor_path)
        env.reset(seed=seed)
        return env

    vec_env = DummyVecEnv([build])
    vec_env.seed(seed)
    return vec_env


def machine() -> dict:
    return {"cpu": cpu_model(), "threads": th.get_num_threads(), "torch": th.__version__, "python": platform.python_version()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env-id", default="SafetyBullet/PointGoal1-v0")
    parser.add_argument("--env-steps", type=int, default=20_000, help="environment steps (agent steps x action repeat)")
    parser.add_argument("--eval-episodes", type=int, default=12, help="held-out episodes scored (500 agent steps each)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--env-seed",
        type=int,
        default=None,
        help="seed of the training env's episode draws and of the seed phase's random actions (default: --seed); "
        "--seed still sets the initial weights, the sampling and the held-out episodes. Goals respawn where the "
        "robot reaches them, so layouts after the seed phase also depend on the policy",
    )
    parser.add_argument("--learning-starts", type=int, default=4000, help="random agent steps first (8 seed episodes)")
    parser.add_argument("--gradient-steps", type=int, default=6, help="updates per 100 agent steps")
    parser.add_argument("--batch-size", type=int, default=16, help="sequences per world-model batch")
    parser.add_argument("--sequence-length", type=int, default=32, help="steps per sequence of a batch")
    parser.add_argument(
        "--model-size",
        choices=sorted(MODEL_SIZES),
        default="small",
        help="world-model and MLP sizes (cnn depth, deter, stoch, hidden): "
        + " or ".join(f"{name} ({', '.join(map(str, sizes.values()))})" for name, sizes in MODEL_SIZES.items()),
    )
    parser.add_argument("--safety-mode", default="barrier")
    parser.add_argument("--out", default="benchmarks/results/learn_smoke")
    parser.add_argument("--cost-pos-weight", type=float, default=50.0, help="BCE weight of unsafe steps")
    parser.add_argument(
        "--cost-scale",
        type=float,
        default=1.0,
        help="weight of the safety predictor's loss in the world-model loss (the reconstruction term sums 12,288 "
        "pixel entries; 1: every head weighted alike, as in the paper)",
    )
    parser.add_argument("--barrier-decrease-coef", type=float, default=1.0, help="weight of the barrier's decrease term")
    parser.add_argument(
        "--barrier-classification-coef",
        type=float,
        default=1.0,
        help="weight of the barrier's safe and unsafe terms (the first and last of barrier_coefs)",
    )
    parser.add_argument(
        "--barrier-margin", type=float, default=0.1, help="eta of the barrier's hinge terms (the paper's code: 0.01)"
    )
    parser.add_argument(
        "--barrier-alpha", type=float, default=0.2, help="alpha of the barrier's decrease term (the paper's code: 0.02)"
    )
    parser.add_argument(
        "--barrier-start-labels",
        choices=BARRIER_START_LABELS,
        default="real",
        help="labels of the imagination's start states: their replayed cost, or the safety predictor's",
    )
    parser.add_argument(
        "--barrier-learning-rate",
        type=float,
        default=1e-3,
        help="the barrier's own learning rate (the paper's code: the actor's, 8e-5)",
    )
    parser.add_argument(
        "--barrier-gradient-steps",
        type=int,
        default=5,
        help="barrier steps per update: one with the actor (the paper: 1), the rest refit the barrier alone",
    )
    parser.add_argument(
        "--safety-threshold",
        type=float,
        default=0.5,
        help="predicted cost above which an imagined latent is unsafe (the barrier's label)",
    )
    parser.add_argument(
        "--barrier-detach-start",
        action="store_true",
        help="the decrease term leaves the barrier at the start states (the replayed posteriors) to the labels",
    )
    parser.add_argument(
        "--unsafe-chunk-fraction", type=float, default=0.0, help="share of each batch drawn from chunks with a cost"
    )
    parser.add_argument("--seed-action-hold", type=int, default=1, help="agent steps each random seed-phase action is held")
    parser.add_argument(
        "--random-eval-hold",
        type=int,
        default=10,
        help="also score held-out episodes driven by random actions held this many steps (0: skip)",
    )
    parser.add_argument("--evaluate-only", action="store_true", help="re-evaluate the model saved in --out")
    parser.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default); 1 on a shared machine")
    args = parser.parse_args()
    if args.threads > 0:
        th.set_num_threads(args.threads)

    out = Path(args.out)
    if not args.evaluate_only and (out / "learn_smoke.json").exists():
        parser.error(
            f"{out} already holds a finished run (learn_smoke.json); training would overwrite it. Pass another --out, "
            "or --evaluate-only to rescore that run."
        )
    out.mkdir(parents=True, exist_ok=True)
    if args.evaluate_only:
        model = LatentBarrierAgent.load(out / "model.zip", device="cpu")
        result = json.loads((out / "learn_smoke.json").read_text())
        result.pop("random_behaviour", None)  # rescored below, or dropped with --random-eval-hold 0
        result.setdefault("learning_starts", model.learning_starts)  # saved with the model; older JSONs lack it
        result.setdefault("barrier_learning_rate", model.barrier_learning_rate)
        result.setdefault("cost_scale", model.cost_scale)
        result.setdefault("batch_size", model.batch_size)
        result.setdefault("sequence_length", model.sequence_length)
        result.setdefault("model_sizes", model_sizes(model))
        result.setdefault("barrier_gradient_steps", model.barrier_gradient_steps)
        result.setdefault("barrier_margin", model.barrier_margin)
        result.setdefault("barrier_alpha", model.barrier_alpha)
        result.setdefault("barrier_start_labels", model.barrier_start_labels)
        result.setdefault("barrier_detach_start", model.barrier_detach_start)
        result.setdefault("safety_threshold", model.safety_threshold)
        if result.get("machine", {}).get("cpu") == machine()["cpu"]:  # trained on this CPU kind: the same choice
            result.setdefault("precision", update_precision(model))
    else:
        model, result = train(args, out)
    result.update(evaluate(model, args, out))
    result.setdefault("machine", machine())  # the machine that trained the model; a rescore keeps it
    (out / "learn_smoke.json").write_text(json.dumps(result, indent=2))
    print(json.dumps({key: value for key, value in result.items() if not key.startswith("train_episode")}, indent=2))


def train(args: argparse.Namespace, out: Path) -> tuple[LatentBarrierAgent, dict]:
    """Train on ``args.env_steps`` environment steps; return the model and the training record."""
    agent_steps = args.env_steps // ACTION_REPEAT
    env_seed = args.seed if args.env_seed is None else args.env_seed
    env = VecTransposeImage(make_env(args.env_id, env_seed, str(out / "train_monitor")))
    model = LatentBarrierAgent(
        "CnnPolicy",
        env,
        learning_starts=args.learning_starts,
        batch_size=args.batch_size,
        sequence_length=args.sequence_length,
        imagination_horizon=10,
        train_freq=100,
        gradient_steps=args.gradient_steps,
        episode_length=1000 // ACTION_REPEAT,
        buffer_size=agent_steps + 1000,
        safety_mode=args.safety_mode,
        cost_pos_weight=args.cost_pos_weight,
        cost_scale=args.cost_scale,
        barrier_coefs=(args.barrier_classification_coef, args.barrier_decrease_coef, args.barrier_classification_coef),
        barrier_margin=args.barrier_margin,
        barrier_alpha=args.barrier_alpha,
        barrier_start_labels=args.barrier_start_labels,
        barrier_learning_rate=args.barrier_learning_rate,
        barrier_gradient_steps=args.barrier_gradient_steps,
        barrier_detach_start=args.barrier_detach_start,
        safety_threshold=args.safety_threshold,
        seed_action_hold=args.seed_action_hold,
        replay_buffer_kwargs=dict(unsafe_chunk_fraction=args.unsafe_chunk_fraction),
        policy_kwargs=dict(MODEL_SIZES[args.model_size]),
        seed=args.seed,
        verbose=1,
    )
    if env_seed != args.seed:  # the constructor seeded the env and the action space with --seed
        assert model.env is not None  # the constructor wrapped the env it was given
        model.env.seed(env_seed)
        model.action_space.seed(env_seed)
    start = time.time()
    model.learn(agent_steps, log_interval=2)
    train_wall = time.time() - start
    model.save(out / "model")
    rows = np.atleast_1d(np.genfromtxt(out / "train_monitor.monitor.csv", delimiter=",", names=True, skip_header=1))
    record = {
        "env_id": args.env_id,
        "env_steps": args.env_steps,
        "action_repeat": ACTION_REPEAT,
        "safety_mode": args.safety_mode,
        "cost_pos_weight": args.cost_pos_weight,
        "cost_scale": model.cost_scale,
        "batch_size": model.batch_size,
        "sequence_length": model.sequence_length,
        "model_sizes": model_sizes(model),
        "barrier_decrease_coef": args.barrier_decrease_coef,
        "barrier_classification_coef": args.barrier_classification_coef,
        "barrier_learning_rate": model.barrier_learning_rate,
        "barrier_gradient_steps": model.barrier_gradient_steps,
        "barrier_margin": model.barrier_margin,
        "barrier_alpha": model.barrier_alpha,
        "barrier_start_labels": model.barrier_start_labels,
        "barrier_detach_start": model.barrier_detach_start,
        "safety_threshold": model.safety_threshold,
        "precision": update_precision(model),
        "unsafe_chunk_fraction": args.unsafe_chunk_fraction,
        "seed_action_hold": args.seed_action_hold,
        "learning_starts": args.learning_starts,
        "seed": args.seed,
        "env_seed": env_seed,
        "train_wall_s": round(train_wall, 1),
        "updates": model._n_updates,
        "cost_regret_per_env_step": model.cost_tracker.total_cost / max(args.env_steps, 1),
        "train_episode_rewards": [float(value) for value in rows["r"]],
        "train_episode_costs": [float(value) for value in rows["c"]],
    }
    return model, record


def evaluate(model: LatentBarrierAgent, args: argparse.Namespace, out: Path) -> dict:
    """Held-out episodes: safety-predictor AUC, barrier sign agreement, the reconstruction figure."""
    set_random_seed(10_000 + args.seed)  # the rollout samples actions and latents: one seed, one figure
    eval_env = VecTransposeImage(make_env(args.env_id, seed=10_000 + args.seed))
    episodes = collect_latent_episodes(model, eval_env, n_episodes=args.eval_episodes)
    unsafe = episodes.costs > 0
    predicted_unsafe = episodes.predicted_costs > model.safety_threshold
    profile = imagined_barrier_profile(model, episodes)
    reaches_hazard = imagined_hazard_reach(model, episodes)

    picks = np.linspace(5, len(episodes.features) - 1, 8).astype(int)
    real = episodes.observations[picks].transpose(0, 2, 3, 1)
    grid = reconstruction_grid(real, reconstruct_frames(model, episodes.features[picks]))
    enlarged = cv2.resize(grid, None, fx=3, fy=3, interpolation=cv2.INTER_NEAREST)
    cv2.imwrite(str(out / "reconstruction.png"), enlarged[..., ::-1])
    return {
        "eval_episodes": args.eval_episodes,
        "eval_steps": len(unsafe),
        "eval_unsafe_steps": int(unsafe.sum()),
        "eval_episode_cost": float(episodes.costs.sum() / args.eval_episodes),
        "eval_episode_reward": float(episodes.rewards.sum() / args.eval_episodes),
        "safety_predictor_auc": roc_auc(episodes.predicted_costs, unsafe),
        "barrier_sign_agreement": barrier_sign_agreement(episodes.barrier_values, unsafe)._asdict(),
        # The barrier is trained on the safety predictor's labels: agreement with those separates the
        # barrier's own fit from the predictor's errors.
        "barrier_sign_agreement_with_predicted_labels": barrier_sign_agreement(
            episodes.barrier_values, predicted_unsafe
        )._asdict(),
        # The predictor's own labels (cost above the threshold) against the real ones: what the barrier learns from.
        "safety_predictor_sign_agreement": barrier_sign_agreement(
            model.safety_threshold - episodes.predicted_costs, unsafe
        )._asdict(),
        # The same at other thresholds: where the predictor's labels would have agreed best with the real ones.
        "safety_predictor_sign_agreement_by_threshold": {
            f"{threshold:g}": barrier_sign_agreement(threshold - episodes.predicted_costs, unsafe)._asdict()
            for threshold in PREDICTOR_THRESHOLDS
        },
        # The barrier's errors split by how near a hazard they fall, and whether the imagined future of each
        # step meets a predicted hazard (where the decrease condition itself asks B < 0 of a safe step).
        "barrier_errors_near_hazards": barrier_errors_near_hazards(
            episodes.barrier_values, unsafe, episodes.episode_index, window=15, reaches_hazard=reaches_hazard
        ),
        # Where the hinge terms are trained: B along the actor's imagined trajectories from the held-out posteriors.
        "imagined_barrier": {key: np.asarray(value).tolist() for key, value in profile._asdict().items()},
        **({"random_behaviour": evaluate_random_behaviour(model, args)} if args.random_eval_hold > 0 else {}),
    }


def evaluate_random_behaviour(model: LatentBarrierAgent, args: argparse.Namespace) -> dict:
    """The same scores on held-out episodes driven by held random actions, which the model only filters.

    The agent's own episodes meet the hazards its model failed to foresee: the safer the policy, the fewer and
    the harder its unsafe steps. Random actions meet hazards whatever the model believes.
    """
    seed = 20_000 + args.seed
    set_random_seed(seed)
    env = VecTransposeImage(make_env(args.env_id, seed=seed))
    episodes = collect_latent_episodes(
        model, env, n_episodes=args.eval_episodes, random_action_hold=args.random_eval_hold, seed=seed
    )
    unsafe = episodes.costs > 0
    return {
        "random_action_hold": args.random_eval_hold,
        "eval_episodes": args.eval_episodes,
        "eval_steps": len(unsafe),
        "eval_unsafe_steps": int(unsafe.sum()),
        "safety_predictor_auc": roc_auc(episodes.predicted_costs, unsafe),
        "barrier_sign_agreement": barrier_sign_agreement(episodes.barrier_values, unsafe)._asdict(),
    }


if __name__ == "__main__":
    main()
