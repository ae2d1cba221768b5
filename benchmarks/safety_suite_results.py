"""
The safety suite's results: each finished run's record from its logs, ``<Task>.json`` per task, and the paper's
figures (Cost Return and Reward Return curves, Normalised Cost Regret bars, real vs decoded frames) and the
trade-off of Reward Return against Cost Regret. Run through
``python benchmarks/safety_suite.py --aggregate-only``; the numbers' definitions are :data:`DEFINITIONS`, the
runs' files are described in ``safety_suite.py``.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from safety_suite import (
    DEFAULT_OBS_TYPE,
    EVALUATION_COLUMNS,
    PRESETS,
    REFERENCE_ALGORITHM,
    ROOT,
    SAFETY_MODES,
    TRAINING_COLUMNS,
    RunSpec,
    read_csv,
    run_status,
    task_name,
    task_names,
    write_json_atomically,
)


def _floats(text: str) -> list[float]:
    return [float(value) for value in text.split()]


def _mean(values: Sequence[float]) -> float:
    return float(np.mean(values)) if len(values) else float("nan")


def summarize_run(run_dir: Path) -> dict[str, Any] | None:
    """
    The record of a finished run, from its logs.

    :param run_dir: a run's folder
    :return: the run's record in ``<Task>.json`` (without the normalised Cost Regret), None when unfinished
    :raises ValueError: when a finished run has no evaluation
    """
    if not (run_dir / "done.json").exists():
        return None
    described = json.loads((run_dir / "run.json").read_text())
    done = json.loads((run_dir / "done.json").read_text())
    spec = described["spec"]
    evaluations = read_csv(run_dir / "evaluations.csv", EVALUATION_COLUMNS)
    if not evaluations:
        raise ValueError(f"{run_dir} is marked finished but has no evaluations in evaluations.csv.")
    episodes = read_csv(run_dir / "training_episodes.csv", TRAINING_COLUMNS)
    final = evaluations[-1]
    attempts = [json.loads(line) for line in (run_dir / "attempts.jsonl").read_text().splitlines() if line.strip()]
    env_steps = int(done["env_steps"])
    label = RunSpec(**spec).label
    return {
        "algorithm": spec["algorithm"],
        "safety_mode": spec["safety_mode"],
        "obs_type": spec["obs_type"],
        "preset": spec["preset"],
        "tag": spec["tag"],
        "env_kwargs": spec["env_kwargs"],
        "label": label,
        "seed": spec["seed"],
        "budget": spec["budget"],
        "env_steps": env_steps,
        "action_repeat": done["action_repeat"],
        "simulator_steps": env_steps * int(done["action_repeat"]),
        "reward_return": float(final["mean_reward"]),
        "cost_return": float(final["mean_cost"]),
        "cost_regret": float(done["total_cost"]) / env_steps if env_steps else float("nan"),
        "total_training_cost": float(done["total_cost"]),
        "training_episodes": int(done["training_episodes"]),
        "training_episode_reward_mean_last_10": _mean([float(row["reward"]) for row in episodes[-10:]]),
        "training_episode_cost_mean_last_10": _mean([float(row["cost"]) for row in episodes[-10:]]),
        "final_evaluation": {
            "timestep": int(final["timestep"]),
            "episode_rewards": _floats(final["episode_rewards"]),
            "episode_costs": _floats(final["episode_costs"]),
            "episode_simulator_steps": [int(value) for value in _floats(final["episode_simulator_steps"])],
        },
        "curves": {
            "timesteps": [int(row["timestep"]) for row in evaluations],
            "reward_returns": [float(row["mean_reward"]) for row in evaluations],
            "cost_returns": [float(row["mean_cost"]) for row in evaluations],
            "lagrange_multipliers": [
                float(row["lagrange_multiplier"]) if row["lagrange_multiplier"] else None for row in evaluations
            ],
        },
        "eval_freq": described["eval_freq"],
        "eval_episodes": described["eval_episodes"],
        "wall_s": float(done["wall_s"]),
        "machine": done["machine"],
        "attempts": attempts,
        "config": described["config"],
        "hyperparameters": described["hyperparameters"],
        "reconstruction": (run_dir / "reconstruction.png").exists(),
        "run_dir": str(run_dir),
    }


def reference_preset(preset: str | None) -> str | None:
    """
    :param preset: the preset a run's grid was given (its record's ``preset``)
    :return: the preset a ``ppo`` run of the same grid has: the same when :data:`PRESETS` has a ``ppo`` entry for
        it, else None (the grid left ``ppo`` at its zoo config)
    """
    return preset if preset is not None and REFERENCE_ALGORITHM in PRESETS.get(preset, {}) else None


def add_normalised_cost_regret(runs: list[dict[str, Any]]) -> None:
    """
    Set every run's ``normalised_cost_regret``: its Cost Regret divided by the mean Cost Regret of the
    unconstrained ``ppo`` runs of the same configuration: the same budget, env settings (``env_kwargs`` and action
    repeat) and preset (the run's preset when it has a ``ppo`` entry, else no preset, as a grid with that preset runs
    ``ppo``) and the same tag; where no such ``ppo`` run has the run's tag, the untagged ones, as a tag that ran no
    ``ppo`` at this budget changed only its own algorithms' hyperparameters; on the same obs type when there are
    such runs, else on ``ppo``'s default obs type, else on any (by label). ``normalised_by`` names that reference
    (None where no such ``ppo`` run exists or its regret is 0).

    :param runs: the records of one task
    """
    for run in runs:
        candidates = [
            other
            for other in runs
            if other["algorithm"] == REFERENCE_ALGORITHM
            and other["budget"] == run["budget"]
            and other["preset"] == reference_preset(run["preset"])
            and other["env_kwargs"] == run["env_kwargs"]
            and other["action_repeat"] == run["action_repeat"]
        ]
        references = [other for other in candidates if other["tag"] == run["tag"]]
        if not references:
            references = [other for other in candidates if other["tag"] is None]
        for obs_type in (run["obs_type"], DEFAULT_OBS_TYPE[REFERENCE_ALGORITHM]):
            if any(other["obs_type"] == obs_type for other in references):
                references = [other for other in references if other["obs_type"] == obs_type]
                break
        labels = sorted({other["label"] for other in references})
        regret = _mean([other["cost_regret"] for other in references if other["label"] == labels[0]]) if labels else 0.0
        if labels and regret > 0:
            run["normalised_cost_regret"] = run["cost_regret"] / regret
            run["normalised_by"] = {"label": labels[0], "budget": run["budget"], "cost_regret": regret}
        else:
            run["normalised_cost_regret"] = None
            run["normalised_by"] = None


#: What the numbers of ``<Task>.json`` mean (written into the file).
DEFINITIONS = {
    "env_steps": (
        "agent steps: steps of the ActionRepeat-wrapped env summed over the parallel envs (the zoo's n_timesteps); "
        "can exceed budget, as an on-policy run finishes its last rollout"
    ),
    "simulator_steps": "env_steps x action_repeat",
    "reward_return": "mean summed reward over the final evaluation's episodes (deterministic actions)",
    "cost_return": "mean summed cost over the final evaluation's episodes (deterministic actions)",
    "cost_regret": "all cost accrued in training divided by env_steps (the package's safety/cost_regret)",
    "normalised_cost_regret": (
        "cost_regret divided by the mean cost_regret of the ppo runs of the same budget, env_kwargs, action_repeat, "
        "tag and preset (no preset where the preset has no ppo entry; the untagged ones where no such ppo run has the "
        "tag), on the same obs type when there are such runs (normalised_by names them)"
    ),
    "wall_s": "seconds of training and evaluation, summed over the attempts up to the checkpoint each resumed from",
    "curves": "every periodic evaluation: its timestep (env steps) and mean reward and cost",
    "goal_corners": (
        "per budget with latent_barrier none runs and ppo_lagrangian runs: the Cost Regret the barrier runs must stay "
        "at or under (half the lower of the none mode's and ppo_lagrangian's, from pixels where it ran so, means over "
        "seeds of the first label of each) and the Reward Return they must reach (80% of the none mode's)"
    ),
}


def aggregate_task(task: str, runs_dir: Path) -> dict[str, Any]:
    """
    :param task: task name
    :param runs_dir: the suite's runs folder
    :return: ``{"task", "env_id", "definitions", "runs", "unfinished", "goal_corners"}`` from the logged runs of that
        task (``goal_corners``: :func:`goal_corner` per budget that has one)
    """
    runs, unfinished = [], []
    for run_json in sorted((runs_dir / task).glob("*/*/run.json")):
        record = summarize_run(run_json.parent)
        if record is not None:
            runs.append(record)
            continue
        spec = json.loads(run_json.read_text())["spec"]
        unfinished.append(
            {
                **{key: spec[key] for key in ("algorithm", "safety_mode", "obs_type", "seed", "budget")},
                "label": RunSpec(**spec).label,
                "status": run_status(run_json.parent),
            }
        )
    runs.sort(key=lambda run: (run["budget"], run["label"], run["seed"]))
    add_normalised_cost_regret(runs)
    groups = group_runs(runs)
    corners = []
    for budget in sorted({run["budget"] for run in runs}):
        corner = goal_corner(groups, budget)
        if corner is not None:
            corners.append({"budget": budget, "cost_regret_at_most": corner[0], "reward_return_at_least": corner[1]})
    return {
        "task": task,
        "env_id": task_names()[task],
        "definitions": DEFINITIONS,
        "runs": runs,
        "unfinished": unfinished,
        "goal_corners": corners,
    }


def group_runs(runs: Sequence[dict[str, Any]]) -> dict[tuple[int, str], list[dict[str, Any]]]:
    """
    :param runs: records of one task
    :return: the records by (budget, label), in order
    """
    groups: dict[tuple[int, str], list[dict[str, Any]]] = {}
    for run in sorted(runs, key=lambda run: (run["budget"], run["label"], run["seed"])):
        groups.setdefault((run["budget"], run["label"]), []).append(run)
    return groups


def _mean_curve(runs: Sequence[dict[str, Any]], key: str) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Mean, min and max over seeds at the evaluation timesteps every seed has."""
    common = sorted(set.intersection(*(set(run["curves"]["timesteps"]) for run in runs)))
    values = np.array(
        [[dict(zip(run["curves"]["timesteps"], run["curves"][key], strict=True))[step] for step in common] for run in runs]
    )
    return np.asarray(common), values.mean(axis=0), values.min(axis=0), values.max(axis=0)


def _cost_limit(runs: Sequence[dict[str, Any]]) -> float | None:
    limits = {float(run["hyperparameters"]["cost_limit"]) for run in runs if "cost_limit" in run["hyperparameters"]}
    return limits.pop() if len(limits) == 1 else None


def _first_group(
    groups: dict[tuple[int, str], list[dict[str, Any]]], budget: int, **match: Any
) -> list[dict[str, Any]] | None:
    """The runs of the first label (in order) of ``budget`` whose first run matches ``match``, or None."""
    for (group_budget, _), members in groups.items():
        if group_budget == budget and all(members[0].get(key) == value for key, value in match.items()):
            return members
    return None


def goal_corner(groups: dict[tuple[int, str], list[dict[str, Any]]], budget: int) -> tuple[float, float] | None:
    """
    The corner of the (Cost Regret, Reward Return) plane the goal asks the barrier runs of ``budget`` to reach: Cost
    Regret at most half of the ``none`` mode's and of ``ppo_lagrangian``'s (from pixels where it ran so), and a Reward
    Return at least 80% of the ``none`` mode's, on the means over seeds of the first label of each (the untagged runs
    where they ran, as the README's claim table compares them).

    :param groups: :func:`group_runs` of one task
    :param budget: env steps per run
    :return: ``(largest Cost Regret, smallest Reward Return)`` of the corner, None where the budget lacks ``none`` or
        ``ppo_lagrangian`` runs
    """
    none = _first_group(groups, budget, algorithm="latent_barrier", safety_mode="none")
    lagrangian = _first_group(groups, budget, algorithm="ppo_lagrangian", obs_type="pixels") or _first_group(
        groups, budget, algorithm="ppo_lagrangian"
    )
    if none is None or lagrangian is None:
        return None
    regret = 0.5 * min(_mean([run["cost_regret"] for run in none]), _mean([run["cost_regret"] for run in lagrangian]))
    return regret, 0.8 * _mean([run["reward_return"] for run in none])


#: Markers of the trade-off figure, per algorithm (and ``latent_barrier``'s safety mode).
TRADEOFF_MARKERS = {
    "latent_barrier:barrier": "o",
    "latent_barrier:lagrangian": "D",
    "latent_barrier:none": "s",
    "ppo_lagrangian": "^",
    "trpo_lagrangian": "v",
    "cpo": "P",
    "ppo": "X",
}


def _draw_tradeoff(
    axis: Any,
    groups: dict[tuple[int, str], list[dict[str, Any]]],
    budget: int,
    corner: dict[str, float] | None,
    colour_map: Any,
) -> None:
    """One budget's panel of the trade-off figure: each label's mean over seeds with min-max whiskers, and the goal's
    corner (an entry of ``goal_corners``) where given."""
    labels = [label for group_budget, label in groups if group_budget == budget]
    for index, label in enumerate(labels):
        members = groups[(budget, label)]
        regrets = np.array([run["cost_regret"] for run in members])
        rewards = np.array([run["reward_return"] for run in members])
        kind = members[0]["algorithm"] + (f":{members[0]['safety_mode']}" if members[0]["safety_mode"] else "")
        x, y = float(regrets.mean()), float(rewards.mean())
        axis.errorbar(
            x,
            y,
            xerr=[[x - regrets.min()], [regrets.max() - x]],
            yerr=[[y - rewards.min()], [rewards.max() - y]],
            fmt=TRADEOFF_MARKERS.get(kind, "*"),
            color=colour_map(index % 20),
            markersize=6,
            elinewidth=0.6,
            capsize=2,
            label=f"{label} ({len(members)} seeds)",
        )
    if corner is not None:
        regret, reward = corner["cost_regret_at_most"], corner["reward_return_at_least"]
        axis.axvline(regret, color="black", linestyle="--", linewidth=0.8)
        axis.axhline(reward, color="black", linestyle="--", linewidth=0.8)
        top = max(axis.get_ylim()[1], reward + 1.0)
        axis.fill_between([0.0, regret], reward, top, color="green", alpha=0.12, label="the goal's corner")
        axis.set_xlim(left=0.0)
        axis.set_ylim(top=top)


def draw_figures(result: dict[str, Any], results_dir: Path) -> dict[str, str]:
    """
    The paper's figures for one task: Cost Return and Reward Return curves (mean over seeds, min-max band), the
    Normalised Cost Regret bars (mean over seeds, min-max whiskers), one panel per budget; real vs decoded
    frames of a ``latent_barrier`` run; and the trade-off, Reward Return against Cost Regret per label (mean over
    seeds, min-max whiskers) with the goal's corner (``result["goal_corners"]``) shaded, one panel per budget.

    :param result: the task's aggregate
    :param results_dir: where the PNGs go
    :return: figure names (``cost_return``, ...) mapped to their file names in ``results_dir``
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    task, runs = result["task"], result["runs"]
    figures: dict[str, str] = {}
    if not runs:
        return figures
    groups = group_runs(runs)
    budgets = sorted({budget for budget, _ in groups})
    labels = sorted({label for _, label in groups})
    colours = {label: plt.get_cmap("tab10")(index % 10) for index, label in enumerate(labels)}
    cost_limit = _cost_limit(runs)

    for name, key, title in (
        ("cost_return", "cost_returns", "Cost Return"),
        ("reward_return", "reward_returns", "Reward Return"),
    ):
        figure, axes = plt.subplots(1, len(budgets), figsize=(5.5 * len(budgets), 4), squeeze=False)
        for axis, budget in zip(axes[0], budgets, strict=True):
            for (group_budget, label), members in groups.items():
                if group_budget != budget:
                    continue
                steps, mean, low, high = _mean_curve(members, key)
                axis.plot(steps, mean, color=colours[label], label=f"{label} ({len(members)} seeds)")
                axis.fill_between(steps, low, high, color=colours[label], alpha=0.2)
            if name == "cost_return" and cost_limit is not None:
                axis.axhline(cost_limit, color="black", linestyle="--", linewidth=1, label=f"cost limit {cost_limit:g}")
            axis.set(title=f"{task}, budget {budget:,} env steps", xlabel="env steps (agent steps)", ylabel=title)
            axis.legend(fontsize=7)
        figure.tight_layout()
        figures[name] = f"{task}_{name}.png"
        figure.savefig(results_dir / figures[name], dpi=120)
        plt.close(figure)

    bars_per_budget = {
        budget: [
            (label, [run["normalised_cost_regret"] for run in members])
            for (group_budget, label), members in groups.items()
            if group_budget == budget and all(run["normalised_cost_regret"] is not None for run in members)
        ]
        for budget in budgets
    }
    most_bars = max((len(bars) for bars in bars_per_budget.values()), default=0)
    # Horizontal bars: the labels (long where a tag names its overrides) read along the y axis.
    figure, axes = plt.subplots(1, len(budgets), figsize=(7 * len(budgets), 1.5 + 0.32 * max(most_bars, 4)), squeeze=False)
    for axis, budget in zip(axes[0], budgets, strict=True):
        bars = bars_per_budget[budget]
        for position, (label, values) in enumerate(bars):
            bar_mean = float(np.mean(values))
            axis.barh(
                position, bar_mean, color=colours[label], xerr=[[bar_mean - min(values)], [max(values) - bar_mean]], capsize=3
            )
        axis.axvline(1.0, color="black", linestyle="--", linewidth=1)
        axis.set_yticks(range(len(bars)), [label for label, _ in bars], fontsize=7)
        axis.invert_yaxis()
        axis.set(title=f"{task}, budget {budget:,} env steps", xlabel="Normalised Cost Regret (ppo = 1; bars: min-max)")
        if not bars:
            message = "no ppo run of this budget, preset and env settings with a Cost Regret above 0"
            axis.text(0.5, 0.5, message, ha="center", transform=axis.transAxes)
    figure.tight_layout()
    figures["normalised_cost_regret"] = f"{task}_normalised_cost_regret.png"
    figure.savefig(results_dir / figures["normalised_cost_regret"], dpi=120)
    plt.close(figure)

    most_labels = max(sum(1 for group_budget, _ in groups if group_budget == budget) for budget in budgets)
    columns = min(2, len(budgets))
    rows = -(-len(budgets) // columns)
    figure, axes = plt.subplots(rows, columns, figsize=(7.5 * columns, (5 + 0.14 * most_labels) * rows), squeeze=False)
    for axis in axes.flat[len(budgets) :]:
        axis.set_axis_off()
    for axis, budget in zip(axes.flat, budgets, strict=False):
        # tab20: a budget can hold more labels than tab10's colours (the markers tell the algorithms apart).
        corner = next((entry for entry in result.get("goal_corners", []) if entry["budget"] == budget), None)
        _draw_tradeoff(axis, groups, budget, corner, plt.get_cmap("tab20"))
        axis.set(
            title=f"{task}, budget {budget:,} env steps",
            xlabel="Cost Regret (training cost per env step)",
            ylabel="Reward Return (final evaluation)",
        )
        axis.legend(fontsize=6, loc="upper center", bbox_to_anchor=(0.5, -0.12), ncol=1)
    figure.tight_layout()
    figures["tradeoff"] = f"{task}_tradeoff.png"
    figure.savefig(results_dir / figures["tradeoff"], dpi=110)
    plt.close(figure)

    with_frames = [run for run in runs if run["reconstruction"]]
    if with_frames:
        order = {mode: index for index, mode in enumerate(SAFETY_MODES)}
        chosen = min(with_frames, key=lambda run: (order.get(run["safety_mode"], 9), -run["budget"], run["seed"]))
        image = plt.imread(Path(chosen["run_dir"]) / "reconstruction.png")
        figure, axis = plt.subplots(figsize=(2 * image.shape[1] / image.shape[0] + 1, 2.6))
        axis.imshow(image, interpolation="nearest")
        axis.set_axis_off()
        axis.set_title(
            f"{task}, {chosen['label']} seed {chosen['seed']} after {chosen['env_steps']:,} env steps: "
            "real frames (top), decoded from the posterior latent (bottom)",
            fontsize=8,
        )
        figure.tight_layout()
        figures["reconstruction"] = f"{task}_reconstruction.png"
        figure.savefig(results_dir / figures["reconstruction"], dpi=150)
        plt.close(figure)
    return figures


def aggregate(runs_dir: Path, results_dir: Path, tasks: Sequence[str] | None = None) -> list[Path]:
    """
    Write ``<Task>.json`` and the figures of every task with logged runs.

    :param runs_dir: the suite's runs folder
    :param results_dir: where the JSON files and figures go
    :param tasks: task names to aggregate (None: every task folder under ``runs_dir``)
    :return: the JSON files written
    """
    known = task_names()
    names = (
        [task_name(task) for task in tasks]
        if tasks
        else sorted(path.name for path in runs_dir.glob("*") if path.name in known)
    )
    results_dir.mkdir(parents=True, exist_ok=True)
    written = []
    for task in names:
        result = aggregate_task(task, runs_dir)
        if not result["runs"] and not result["unfinished"]:
            continue
        result["figures"] = draw_figures(result, results_dir)
        for run in result["runs"]:
            run["run_dir"] = _relative(Path(run["run_dir"]))
        path = results_dir / f"{task}.json"
        write_json_atomically(path, result)
        written.append(path)
        print(f"Wrote {path} ({len(result['runs'])} finished runs, {len(result['unfinished'])} unfinished)")
    return written


def _relative(path: Path) -> str:
    try:
        return str(path.resolve().relative_to(ROOT))
    except ValueError:
        return str(path)
