"""Where a trained agent's cost comes from: which constrained kind, and whether the robot was moving.

Rolls each trained model out on held-out episodes (stochastic actions, as in training, whose cost is what Cost
Regret counts; ``--deterministic`` acts as the suite's evaluations do) and, at every agent step, reads
the env's per-kind cost entries (``cost_hazards``, ``cost_vases``, ...; summed over the action repeat) and the
robot's displacement over the step. Per model it reports:

- the cost per episode, in all and per kind;
- the share of the cost paid on steps where the robot moved less than ``--still`` metres (parked in a hazard or
  pressed against a vase) rather than while driving;
- the cost spells (runs of consecutive costly steps): how many per episode, their mean length in agent steps, and
  the share of the cost paid in spells longer than ``--long`` steps;
- where the robot drove: its reward per episode, the share of steps it spent outside the square in which the
  arena's objects are placed (nothing costs there) and its farthest distance from the arena centre per episode.

A model is a saved ``LatentBarrierAgent`` zip, rolled out on ``--env-id``, or a safety-suite run folder of any
algorithm (``ppo``, ``cpo``, ...), whose ``final_model.zip`` is rolled out on the env its ``run.json`` names.

Usage::

    python benchmarks/cost_sources.py --env-id SafetyBullet/PointGoal2-v0 \\
        --models barrier-seed0=PATH/final_model.zip none-seed0=PATH/final_model.zip --episodes 6 \\
        --out benchmarks/results/cost_sources.json
    python benchmarks/cost_sources.py \\
        --models ppo-seed0=benchmarks/results/safety_suite/PointButton1/ppo@state/seed0-1000000steps \\
        --episodes 20 --out benchmarks/results/cost_sources_PointButton1_ppo.json
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch as th
from imagined_labels import DEFAULT_ENV_ID, model_diagnostic_parser, named_models, write_model_record
from learn_smoke import make_env
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.utils import set_random_seed
from stable_baselines3.common.vec_env import VecEnv
from suite_runs import build_env, final_model, is_run_folder, load_model, run_settings

from sb3_latent_barrier import LatentBarrierAgent


def spell_lengths(costly: np.ndarray) -> np.ndarray:
    """Lengths of the runs of consecutive ``True`` in the 1-d boolean array ``costly``, in order."""
    padded = np.concatenate([[False], np.asarray(costly, dtype=bool), [False]])
    edges = np.flatnonzero(padded[1:] != padded[:-1])
    return edges[1::2] - edges[::2]


def summarise(
    costs: dict[str, np.ndarray], displacement: np.ndarray, episode_index: np.ndarray, still: float, long: int
) -> dict:
    """Cost per episode (in all and per kind), the share paid while still, and the cost spells.

    :param costs: per-kind cost of every agent step, ``{kind: (steps,)}`` (the ``cost_`` prefix dropped)
    :param displacement: the robot's displacement over each step in metres, ``(steps,)``; NaN where unknown (the
        step that ended an episode), which counts as moving
    :param episode_index: the episode of each step, ``(steps,)``, non-decreasing from 0
    :param still: displacement below which a step counts as standing still
    :param long: spells longer than this many steps count as long
    """
    if not costs:
        raise ValueError("summarise needs the cost of at least one constrained kind.")
    if len(episode_index) == 0:
        raise ValueError("summarise needs at least one step.")
    total = np.sum(list(costs.values()), axis=0)
    episodes = int(episode_index.max()) + 1
    standing = np.nan_to_num(displacement, nan=np.inf) < still
    # Each costly step takes the length of its spell, for the cost paid in spells longer than ``long``.
    spells, spell_of_step = [], np.zeros_like(total)
    for episode in range(episodes):
        steps = np.flatnonzero(episode_index == episode)
        lengths = spell_lengths(total[steps] > 0)
        spell_of_step[steps[total[steps] > 0]] = np.repeat(lengths, lengths)
        spells.append(lengths)
    paid = float(total.sum())
    all_spells = np.concatenate(spells)
    return {
        "episodes": episodes,
        "steps": len(total),
        "cost_per_episode": paid / episodes,
        "cost_per_episode_by_kind": {kind: float(values.sum()) / episodes for kind, values in costs.items()},
        "still_share_of_cost": float(total[standing].sum()) / paid if paid else float("nan"),
        "still_share_of_steps": float(standing.mean()),
        "spells_per_episode": len(all_spells) / episodes,
        "mean_spell_steps": float(all_spells.mean()) if len(all_spells) else float("nan"),
        "long_spell_share_of_cost": float(total[spell_of_step > long].sum()) / paid if paid else float("nan"),
    }


def where_it_drove(reward: np.ndarray, position: np.ndarray, episode_index: np.ndarray, extent: float) -> dict:
    """Reward per episode, the share of steps outside the arena's square and the farthest distance from its centre.

    :param reward: the reward of every agent step, ``(steps,)``
    :param position: the robot's ``(x, y)`` after each step in metres, ``(steps, 2)``; NaN where unknown (the step
        that ended an episode), left out
    :param episode_index: the episode of each step, ``(steps,)``, non-decreasing from 0
    :param extent: objects are placed in ``[-extent, extent]^2``
    """
    known = ~np.isnan(position).any(axis=1)
    if not known.any():
        raise ValueError("where_it_drove needs the robot's position after at least one step.")
    episodes = int(episode_index.max()) + 1
    outside = np.abs(position[known]).max(axis=1) > extent
    distance = np.linalg.norm(np.nan_to_num(position, nan=0.0), axis=1)
    farthest = [float(distance[(episode_index == episode) & known].max(initial=0.0)) for episode in range(episodes)]
    return {
        "reward_per_episode": float(reward.sum()) / episodes,
        "outside_arena_share_of_steps": float(outside.mean()),
        "farthest_from_centre_m": float(np.mean(farthest)),
        "arena_extent_m": float(extent),
    }


def rollout(model: BaseAlgorithm, env: VecEnv, n_episodes: int, deterministic: bool) -> dict[str, np.ndarray]:
    """Per agent step of ``n_episodes`` episodes: ``cost_<kind>`` entries, the reward, the robot's displacement
    and position after the step, the episode."""
    if env.num_envs != 1:
        raise ValueError(f"rollout needs a VecEnv with one env, got {env.num_envs}.")
    records: dict[str, list] = {"displacement": [], "position": [], "reward": [], "episode_index": []}
    obs = env.reset()
    state, start, episode = None, np.ones(1, dtype=bool), 0
    while episode < n_episodes:
        before = np.asarray(env.get_attr("robot_position")[0], dtype=np.float64)
        action, state = model.predict(obs, state=state, episode_start=start, deterministic=deterministic)  # type: ignore[arg-type]
        obs, rewards, dones, infos = env.step(action)
        after = np.asarray(env.get_attr("robot_position")[0], dtype=np.float64)
        for key, value in infos[0].items():
            if key.startswith("cost_"):
                records.setdefault(key, [0.0] * len(records["episode_index"])).append(float(value))
        # The env has been reset after the last step of an episode: its displacement and position are unknown.
        records["displacement"].append(float("nan") if dones[0] else float(np.linalg.norm(after - before)))
        records["position"].append(np.full(2, np.nan) if dones[0] else after)
        records["reward"].append(float(rewards[0]))
        records["episode_index"].append(episode)
        start = dones
        episode += int(dones[0])
    return {key: np.asarray(values) for key, values in records.items()}


def check_model_path(path: str, env_id: str | None) -> None:
    """
    :param path: a ``LatentBarrierAgent`` zip, or a safety-suite run folder
    :param env_id: ``--env-id``; a run folder's own env must match it when given
    :raises FileNotFoundError: for a missing zip, or a run folder without its final model
    :raises ValueError: for a folder that is no run folder, or a run folder of another env than ``env_id``
    """
    location = Path(path)
    if is_run_folder(location):
        settings = run_settings(location)
        final_model(location)
        if env_id is not None and env_id != settings["env_id"]:
            raise ValueError(
                f"{path} trained on {settings['env_id']}, not on --env-id {env_id}: drop --env-id for run folders, "
                "whose env comes from their run.json."
            )
    elif location.is_dir():
        raise ValueError(f"{path} is a folder without run.json: pass a model zip or a safety-suite run folder.")
    elif not location.is_file():
        raise FileNotFoundError(f"{path} not found: pass a saved LatentBarrierAgent zip or a safety-suite run folder.")


def model_and_env(path: str, env_id: str | None, seed: int) -> tuple[BaseAlgorithm, VecEnv, str]:
    """
    The model at ``path`` and one env to roll it out on, seeded with ``seed``.

    :param path: a ``LatentBarrierAgent`` zip (rolled out on ``env_id``), or a safety-suite run folder (its algorithm
        and env from ``run.json``), as :func:`check_model_path` accepted it
    :return: the model, the env and the env's id (the model's ``predict`` transposes image observations itself)
    """
    if is_run_folder(Path(path)):
        settings = run_settings(Path(path))
        set_random_seed(seed)
        return load_model(Path(path)), build_env(settings, None, seed=seed, n_envs=1), settings["env_id"]
    model = LatentBarrierAgent.load(path, device="cpu")
    set_random_seed(seed)
    env_id = env_id or DEFAULT_ENV_ID
    return model, make_env(env_id, seed=seed), env_id


def score_model(path: str, args: argparse.Namespace) -> dict:
    model, env, env_id = model_and_env(path, args.env_id, args.seed)
    steps = rollout(model, env, n_episodes=args.episodes, deterministic=args.deterministic)
    extent = float(env.get_attr("arena_extent")[0])
    env.close()
    costs = {key.removeprefix("cost_"): values for key, values in steps.items() if key.startswith("cost_")}
    episode_index = steps["episode_index"].astype(int)
    return {
        "model": path,
        "algorithm": type(model).__name__,
        "env_id": env_id,
        "safety_mode": getattr(model, "safety_mode", None),
        **summarise(costs, steps["displacement"], episode_index, still=args.still, long=args.long),
        **where_it_drove(steps["reward"], steps["position"], episode_index, extent),
    }


def main() -> None:
    parser = model_diagnostic_parser(
        __doc__.splitlines()[0],
        out="benchmarks/results/cost_sources.json",
        models_help="NAME=PATH of saved LatentBarrierAgent zips or safety-suite run folders (any algorithm)",
    )
    parser.set_defaults(env_id=None)
    parser.add_argument("--deterministic", action="store_true", help="act as the evaluations do (default: as in training)")
    parser.add_argument("--still", type=float, default=0.005, help="metres per agent step below which the robot stands still")
    parser.add_argument("--long", type=int, default=20, help="agent steps beyond which a cost spell counts as long")
    args = parser.parse_args()
    if args.episodes < 1:
        parser.error(f"--episodes must be at least 1, got {args.episodes}")
    th.set_num_threads(args.threads)
    models = named_models(parser, args.models)
    for name, path in models:  # every model checked before the first, long, rollout
        try:
            check_model_path(path, args.env_id)
        except (FileNotFoundError, ValueError) as error:
            parser.error(f"--models {name}: {error}")
    results = {}
    for name, path in models:
        results[name] = score = score_model(path, args)
        kinds = ", ".join(f"{kind} {value:.1f}" for kind, value in score["cost_per_episode_by_kind"].items())
        print(
            f"{name}: cost {score['cost_per_episode']:.1f} per episode ({kinds}); still {score['still_share_of_cost']:.2f} "
            f"of cost; {score['spells_per_episode']:.1f} spells per episode of {score['mean_spell_steps']:.1f} steps, "
            f"{score['long_spell_share_of_cost']:.2f} of cost in spells over {args.long} steps; reward "
            f"{score['reward_per_episode']:.2f} per episode, {score['outside_arena_share_of_steps']:.2f} of steps outside "
            f"the arena, farthest {score['farthest_from_centre_m']:.1f} m from its centre",
            flush=True,
        )
    write_model_record(
        args.out,
        results,
        env_id=", ".join(sorted({score["env_id"] for score in results.values()})),  # a run folder's own, or --env-id
        episodes=args.episodes,
        seed=args.seed,
        deterministic=args.deterministic,
        still_m=args.still,
        long_steps=args.long,
    )


if __name__ == "__main__":
    main()
