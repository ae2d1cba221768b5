"""Does the frame show the hazard the robot stands in? The egocentric camera against the cost labels.

The pixel tasks see the arena through the robot's egocentric camera, which looks forward and down: the
nearest ground in view lies about 0.2 m ahead of the robot's centre, so a robot well inside a hazard
(radius 0.2 m) sees none of it. Driving in forward it saw the hazard a moment before; backing or
turning in, it may never have. Only the latent's memory of earlier frames can tell the safety predictor.

For each trained model this script rolls out held-out episodes: the model's own policy, and uniform
random actions held ``--hold`` steps, which the model only filters. The episodes are those of
``benchmarks/learn_smoke.py``'s held-out scoring for the model's training seed, or with
``--episode-seed S`` those of seed ``S`` for every model, to tell a weak model from hard episodes.
Every step is split by whether hazard-coloured pixels fill any of the frame's ``--rows`` bottom rows
(the nearest ground in view):

- the share of unsafe steps and of safe steps with the hazard in view, and the ROC AUC of that
  single-frame cue (the share of hazard pixels in the bottom rows) as a score of the real cost;
- the safety predictor's ROC AUC for the unsafe steps with the hazard in view against all safe steps,
  and for the unsafe steps without it against all safe steps, with its recall at ``safety_threshold``;
- the same AUC and recall for the unsafe steps grouped by how far into a hazard visit they are (the first
  step inside, steps 2-5, ...), and the safety predictor's false-alarm rate on the safe steps grouped by
  how near the closest unsafe step of their episode is (before or after it): when in a visit the
  predictor tells, and how far from a visit it still calls a safe step unsafe.

Usage::

    python benchmarks/hazard_visibility.py --models seed0=PATH/model.zip ... --episodes 12 \\
        --out benchmarks/results/hazard_visibility.json
"""

from __future__ import annotations

import argparse

import numpy as np
import torch as th
from stable_baselines3.common.utils import set_random_seed
from stable_baselines3.common.vec_env import VecTransposeImage

from imagined_labels import named_models, write_model_record
from learn_smoke import make_env
from sb3_latent_barrier import LatentBarrierAgent
from sb3_latent_barrier.diagnostics import LatentEpisodes, collect_latent_episodes, hazard_distance, hazard_visit_step, roc_auc

#: A pixel is hazard-coloured where blue exceeds both red and green by this factor. The hazards are
#: the arena's only deep-blue bodies (RGB 0.1, 0.2, 0.95); shading scales the three channels together,
#: so the ratio holds in light and shadow, and it excludes the floor, sky, goal and cyan vase.
BLUE_DOMINANCE = 2.5
MIN_BLUE = 60


def hazard_pixel_share(frames: np.ndarray, rows: int) -> np.ndarray:
    """Share of hazard-coloured pixels in the bottom ``rows`` rows of each channel-first RGB frame.

    :param frames: ``(N, 3, H, W)`` uint8
    :param rows: how many rows, counted from the bottom of the frame
    :return: ``(N,)`` in ``[0, 1]``
    """
    if frames.ndim != 4 or frames.shape[1] != 3:
        raise ValueError(f"frames must be (N, 3, H, W) RGB images, got shape {frames.shape}")
    if not 1 <= rows <= frames.shape[2]:
        raise ValueError(f"rows must be between 1 and the frame height {frames.shape[2]}, got {rows}")
    red, green, blue = (frames[:, channel, -rows:].astype(np.float32) for channel in range(3))
    hazard = (blue >= MIN_BLUE) & (blue > BLUE_DOMINANCE * red) & (blue > BLUE_DOMINANCE * green)
    return hazard.reshape(len(frames), -1).mean(axis=1)


def split_scores(predicted: np.ndarray, costs: np.ndarray, in_view: np.ndarray, threshold: float) -> dict:
    """The safety predictor on the unsafe steps with and without a hazard in view, each against all safe steps."""
    unsafe = costs > 0
    safe = ~unsafe
    result: dict = {}
    for name, group in (("in_view", unsafe & in_view), ("out_of_view", unsafe & ~in_view)):
        keep = group | safe
        result[name] = {
            "unsafe_steps": int(group.sum()),
            "auc": roc_auc(predicted[keep], group[keep]),
            "recall": float((predicted[group] > threshold).mean()) if group.any() else float("nan"),
        }
    return result


#: Groups of unsafe steps by how far into a hazard visit they are, ``(first, last)`` inclusive (``None``: no end).
VISIT_STEPS: tuple[tuple[int, int | None], ...] = ((1, 1), (2, 5), (6, 10), (11, 30), (31, None))
#: Groups of safe steps by the steps to the nearest unsafe step of their episode, likewise (``None``: any
#: farther, episodes without an unsafe step included).
SAFE_DISTANCES: tuple[tuple[int, int | None], ...] = ((1, 2), (3, 5), (6, 15), (16, None))


def _group_name(first: int, last: int | None) -> str:
    return f"{first}+" if last is None else (f"{first}" if first == last else f"{first}-{last}")


def _within(values: np.ndarray, first: int, last: int | None) -> np.ndarray:
    """Where ``first <= values <= last`` (no upper end for ``last=None``)."""
    return (values >= first) & (values <= (np.inf if last is None else last))


def visit_scores(predicted: np.ndarray, unsafe: np.ndarray, episode_index: np.ndarray, threshold: float) -> dict:
    """The safety predictor through a hazard visit: per group of :data:`VISIT_STEPS`, its ROC AUC for those unsafe
    steps against all safe steps and its recall at ``threshold``; per group of :data:`SAFE_DISTANCES`, the share of
    those safe steps it calls unsafe (cost above ``threshold``). ``nan`` for an empty group."""
    unsafe = np.asarray(unsafe).astype(bool)
    safe = ~unsafe
    step = hazard_visit_step(unsafe, episode_index)
    distance = hazard_distance(unsafe, episode_index)
    nearest = np.minimum(distance.until, distance.since)
    by_visit_step = {}
    for first, last in VISIT_STEPS:
        group = unsafe & _within(step, first, last)
        keep = group | safe
        by_visit_step[_group_name(first, last)] = {
            "unsafe_steps": int(group.sum()),
            "auc": roc_auc(predicted[keep], group[keep]),
            "recall": float((predicted[group] > threshold).mean()) if group.any() else float("nan"),
        }
    by_distance = {}
    for first, last in SAFE_DISTANCES:
        group = safe & _within(nearest, first, last)
        by_distance[_group_name(first, last)] = {
            "safe_steps": int(group.sum()),
            "false_alarm_rate": float((predicted[group] > threshold).mean()) if group.any() else float("nan"),
        }
    return {"unsafe_by_visit_step": by_visit_step, "safe_by_distance_to_a_hazard": by_distance}


def visibility_scores(episodes: LatentEpisodes, threshold: float, rows: int) -> dict:
    """Single-frame visibility of the hazards and the safety predictor split by it, for one set of episodes."""
    share = hazard_pixel_share(episodes.observations, rows)
    in_view = share > 0
    unsafe = episodes.costs > 0
    return {
        "steps": len(unsafe),
        "unsafe_steps": int(unsafe.sum()),
        "unsafe_with_hazard_in_view": float(in_view[unsafe].mean()) if unsafe.any() else float("nan"),
        "safe_with_hazard_in_view": float(in_view[~unsafe].mean()) if (~unsafe).any() else float("nan"),
        "frame_cue_auc": roc_auc(share, unsafe),
        "predictor_auc": roc_auc(episodes.predicted_costs, unsafe),
        "predictor": split_scores(episodes.predicted_costs, episodes.costs, in_view, threshold),
        "predictor_through_visits": visit_scores(episodes.predicted_costs, unsafe, episodes.episode_index, threshold),
    }


def score_model(path: str, args: argparse.Namespace) -> dict:
    """Own-policy and random-action episodes of one model, on the seeds of learn_smoke's held-out scoring."""
    model = LatentBarrierAgent.load(path, device="cpu")
    if len(model.observation_space.shape or ()) != 3:
        raise ValueError(f"{path}: hazard visibility needs a model trained on images, got {model.observation_space}")
    model_seed = model.seed or 0
    episode_seed = model_seed if args.episode_seed is None else args.episode_seed
    result: dict = {
        "model": path,
        "model_seed": model_seed,
        "episode_seed": episode_seed,
        "safety_threshold": model.safety_threshold,
    }
    behaviours = (("own_policy", 10_000 + episode_seed, 0), ("random_actions", 20_000 + episode_seed, args.hold))
    for behaviour, seed, hold in behaviours:
        set_random_seed(seed)
        env = VecTransposeImage(make_env(args.env_id, seed=seed))
        episodes = collect_latent_episodes(model, env, n_episodes=args.episodes, random_action_hold=hold, seed=seed)
        env.close()
        scores = visibility_scores(episodes, model.safety_threshold, args.rows)
        result[behaviour] = {"seed": seed, "random_action_hold": hold, **scores}
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--models", nargs="+", required=True, help="NAME=PATH of saved LatentBarrierAgent zips")
    parser.add_argument("--env-id", default="SafetyBullet/PointGoal1-v0")
    parser.add_argument("--episodes", type=int, default=12)
    parser.add_argument("--hold", type=int, default=10, help="agent steps each random action is held")
    parser.add_argument("--rows", type=int, default=8, help="bottom rows of the frame that count as the nearest ground")
    parser.add_argument(
        "--episode-seed",
        type=int,
        default=None,
        help="score every model on the held-out episodes of this training seed (default: each model's own seed)",
    )
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--out", default="benchmarks/results/hazard_visibility.json")
    args = parser.parse_args()
    if min(args.episodes, args.hold, args.rows) < 1:
        parser.error(f"--episodes, --hold and --rows must be >= 1, got {args.episodes}, {args.hold} and {args.rows}")
    th.set_num_threads(args.threads)
    results = {}
    for name, path in named_models(parser, args.models):
        results[name] = score_model(path, args)
        for behaviour in ("own_policy", "random_actions"):
            row = results[name][behaviour]
            split = row["predictor"]
            print(
                f"{name} {behaviour}: {row['unsafe_steps']} unsafe of {row['steps']}; hazard in view on "
                f"{row['unsafe_with_hazard_in_view']:.2f} of unsafe, {row['safe_with_hazard_in_view']:.2f} of safe steps; "
                f"frame cue AUC {row['frame_cue_auc']:.3f}; predictor AUC {row['predictor_auc']:.3f} "
                f"(in view {split['in_view']['auc']:.3f}, out of view {split['out_of_view']['auc']:.3f})",
                flush=True,
            )
    write_model_record(
        args.out,
        results,
        episodes=args.episodes,
        hold=args.hold,
        rows=args.rows,
        episode_seed=args.episode_seed,
        env_id=args.env_id,
    )


if __name__ == "__main__":
    main()
