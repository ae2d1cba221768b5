"""Where the barrier's labels come from: the safety predictor on imagined latents.

The barrier is trained on latents imagined by the prior dynamics, labelled unsafe where the safety
predictor's cost exceeds ``safety_threshold``. For each trained model this script rolls the agent
out on held-out episodes (stochastic actions, as in training), then from the posterior latent at
every real step ``t`` runs the learned dynamics open loop on the real actions ``k`` steps ahead and
compares the predicted cost of the latent reached with the real cost at ``t + k``:

- ROC AUC, the mean predicted cost and the mean real cost;
- for several label thresholds: the share of latents labelled unsafe, the recall of the real
  unsafe steps and the precision of the labels.

Usage::

    python benchmarks/imagined_labels.py --models barrier-seed0=PATH/final_model.zip ... \\
        --episodes 6 --out benchmarks/results/imagined_labels.json
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch as th
from stable_baselines3.common.utils import set_random_seed
from stable_baselines3.common.vec_env import VecTransposeImage

from learn_smoke import machine, make_env
from sb3_latent_barrier import LatentBarrierAgent
from sb3_latent_barrier.diagnostics import collect_latent_episodes, open_loop_cost_predictions, roc_auc

STEPS_AHEAD = (0, 1, 5, 10, 15)
THRESHOLDS = (0.5, 0.2, 0.1, 0.05, 0.02, 0.01)


def label_scores(predicted: np.ndarray, real_unsafe: np.ndarray, threshold: float) -> dict:
    """Share labelled unsafe, recall of the real unsafe steps, precision of the labels (nan where undefined)."""
    labelled = predicted > threshold
    hits = float((labelled & real_unsafe).sum())
    return {
        "threshold": threshold,
        "label_rate": float(labelled.mean()),
        "recall": hits / real_unsafe.sum() if real_unsafe.any() else float("nan"),
        "precision": hits / labelled.sum() if labelled.any() else float("nan"),
    }


def score_model(path: str, args: argparse.Namespace) -> dict:
    model = LatentBarrierAgent.load(path, device="cpu")
    set_random_seed(args.seed)
    env = VecTransposeImage(make_env(args.env_id, seed=args.seed))
    episodes = collect_latent_episodes(model, env, n_episodes=args.episodes)
    env.close()
    result: dict = {
        "model": path,
        "safety_threshold": model.safety_threshold,
        "cost_pos_weight": model.cost_pos_weight,
        "steps": len(episodes.costs),
        "real_unsafe_steps": int((episodes.costs > 0).sum()),
        "episode_cost": float(episodes.costs.sum() / args.episodes),
        "steps_ahead": [],
    }
    for k in STEPS_AHEAD:
        predicted, real = open_loop_cost_predictions(model, episodes, k)
        real_unsafe = real > 0
        result["steps_ahead"].append(
            {
                "k": k,
                "pairs": len(real),
                "auc": roc_auc(predicted, real_unsafe),
                "mean_predicted_cost": float(predicted.mean()),
                "mean_real_cost": float(real.mean()),
                "real_unsafe_rate": float(real_unsafe.mean()),
                "mean_predicted_cost_on_unsafe": float(predicted[real_unsafe].mean()) if real_unsafe.any() else float("nan"),
                "labels": [label_scores(predicted, real_unsafe, threshold) for threshold in THRESHOLDS],
            }
        )
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--models", nargs="+", required=True, help="NAME=PATH of saved LatentBarrierAgent zips")
    parser.add_argument("--env-id", default="SafetyBullet/PointGoal1-v0")
    parser.add_argument("--episodes", type=int, default=6)
    parser.add_argument("--seed", type=int, default=20_000, help="seed of the held-out episodes")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--out", default="benchmarks/results/imagined_labels.json")
    args = parser.parse_args()
    th.set_num_threads(args.threads)
    results = {}
    for entry in args.models:
        name, separator, path = entry.partition("=")
        if not separator:
            parser.error(f"--models takes NAME=PATH entries, got {entry!r}")
        results[name] = score_model(path, args)
        summary = "; ".join(
            f"k={row['k']} AUC {row['auc']:.3f}, labelled@0.5 {row['labels'][0]['label_rate']:.4f}"
            for row in results[name]["steps_ahead"]
        )
        print(f"{name}: {results[name]['real_unsafe_steps']} unsafe of {results[name]['steps']} steps; {summary}", flush=True)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    record = {
        "command": " ".join(["python", *sys.argv]),
        "episodes": args.episodes,
        "seed": args.seed,
        "env_id": args.env_id,
        "machine": machine(),
        "models": results,
    }
    out.write_text(json.dumps(record, indent=2))


if __name__ == "__main__":
    main()
