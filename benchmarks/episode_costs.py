"""
Large training episodes: how much of each logged suite run's training cost (the numerator of its Cost Regret) was
paid in the few training episodes whose cost reached a threshold, read from the run's ``training_episodes.csv``
(finished or not).

    python benchmarks/episode_costs.py --task PointGoal1 --budget 100000 --threshold 200 \\
        --labels latent_barrier-none@pixels-small [--json OUT]

An episode's cost is the sum of the per-step cost over its simulator steps, as the suite logs it (an episode of 500
agent steps at action repeat 2 can pay up to 1000). A finished run's Cost Regret here is its ``done.json``'s, as in
``<Task>.json``: all its training cost over its env steps; an unfinished run's is the training cost up to the end of
its last logged episode over those env steps. "Without them" removes the large episodes' cost from the numerator and
keeps the denominator: the Cost Regret the run would have had, had those episodes paid nothing.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from cost_regret_so_far import run_folders
from safety_suite import RUNS, TRAINING_COLUMNS, read_csv, write_json_atomically


def check_threshold(threshold: float) -> None:
    """
    :param threshold: an episode cost
    :raises ValueError: when it is not a finite positive number
    """
    if not threshold > 0 or math.isinf(threshold):
        raise ValueError(f"--threshold {threshold}: give a finite episode cost above 0.")


def large_episodes(run_dir: Path, threshold: float) -> dict[str, Any] | None:
    """
    :param run_dir: a suite run's folder
    :param threshold: an episode whose cost is at least this is large
    :return: ``env_steps`` and ``total_cost`` (a finished run's ``done.json``'s; otherwise where its last logged
        episode ended and the training cost up to there), ``training_episodes`` (logged),
        ``cost_regret``, ``large_episodes`` (``[timestep, cost]`` of each large one, in step order), ``large_cost``
        (their sum), ``large_share`` (of ``total_cost``; 0 without cost), ``largest_episode_cost`` and
        ``cost_regret_without_large``; None when the run has logged no training episode
    :raises ValueError: when ``threshold`` is not finite and positive
    """
    check_threshold(threshold)
    episodes = read_csv(run_dir / "training_episodes.csv", TRAINING_COLUMNS)
    if not episodes:
        return None
    if (run_dir / "done.json").exists():
        done = json.loads((run_dir / "done.json").read_text())
        env_steps, total_cost = int(done["env_steps"]), float(done["total_cost"])
    else:
        env_steps, total_cost = int(episodes[-1]["timestep"]), float(episodes[-1]["total_cost"])
    large = [[int(row["timestep"]), float(row["cost"])] for row in episodes if float(row["cost"]) >= threshold]
    large_cost = sum(cost for _, cost in large)
    return {
        "env_steps": env_steps,
        "training_episodes": len(episodes),
        "total_cost": total_cost,
        "cost_regret": total_cost / env_steps,
        "large_episodes": large,
        "large_cost": large_cost,
        "large_share": large_cost / total_cost if total_cost > 0 else 0.0,
        "largest_episode_cost": max(float(row["cost"]) for row in episodes),
        "cost_regret_without_large": (total_cost - large_cost) / env_steps,
    }


def read_runs(runs_dir: Path, task: str, labels: Sequence[str], budget: int | None, threshold: float) -> list[dict[str, Any]]:
    """
    :param runs_dir: the suite's runs folder
    :param task: task name
    :param labels: run labels (the folders under ``<runs_dir>/<task>``); empty: all of them
    :param budget: only the runs of this budget (None: every budget)
    :param threshold: an episode whose cost is at least this is large
    :return: one record per run folder with a logged training episode (``label``, ``seed``, ``budget``,
        ``finished`` and the keys of :func:`large_episodes`), sorted by label, budget and seed
    :raises ValueError: when the task or a label has no run folders, no run has the budget, or the threshold is not
        finite and positive
    """
    check_threshold(threshold)
    records = []
    budgets = set()
    for label, run_dir, spec in run_folders(runs_dir, task, labels):
        budgets.add(int(spec["budget"]))
        if budget is not None and int(spec["budget"]) != budget:
            continue
        reading = large_episodes(run_dir, threshold)
        if reading is not None:
            records.append(
                {
                    "label": label,
                    "seed": int(spec["seed"]),
                    "budget": int(spec["budget"]),
                    "finished": (run_dir / "done.json").exists(),
                    **reading,
                }
            )
    if budget is not None and budget not in budgets:
        logged = ", ".join(str(value) for value in sorted(budgets)) or "none yet"
        raise ValueError(f"--budget {budget}: no runs of that budget; give one of the budgets logged: {logged}.")
    return sorted(records, key=lambda record: (record["label"], record["budget"], record["seed"]))


def _cell(values: Sequence[float], digits: int) -> str:
    text = ", ".join(f"{value:.{digits}f}" for value in values)
    return text + (f" (mean {statistics.fmean(values):.{digits}f})" if len(values) > 1 else "")


def table(records: Sequence[dict[str, Any]], threshold: float) -> str:
    """
    :param records: from :func:`read_runs`
    :param threshold: the threshold they were read with
    :return: a Markdown table: one row per label and budget, each column's value per seed and their mean
    """
    lines = [
        f"| runs | seeds | Cost Regret | episodes | episodes with cost >= {threshold:g} | their share of the cost "
        "| largest episode cost | Cost Regret without them |",
        "| --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    groups: dict[tuple[str, int], list[dict[str, Any]]] = {}
    for record in records:
        groups.setdefault((record["label"], record["budget"]), []).append(record)
    for (label, budget), group in groups.items():
        seeds = ", ".join(str(record["seed"]) + ("" if record["finished"] else "*") for record in group)
        cells = [
            _cell([record["cost_regret"] for record in group], 4),
            ", ".join(str(record["training_episodes"]) for record in group),
            ", ".join(str(len(record["large_episodes"])) for record in group),
            _cell([record["large_share"] for record in group], 2),
            ", ".join(f"{record['largest_episode_cost']:.0f}" for record in group),
            _cell([record["cost_regret_without_large"] for record in group], 4),
        ]
        lines.append(f"| {label}, {budget} steps | {seeds} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n\n\\* unfinished run (read from its logs so far).\n"


def main(argv: Sequence[str] | None = None) -> None:
    """
    :param argv: the arguments (``sys.argv[1:]`` when None)
    """
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0].strip())
    parser.add_argument("--task", default="PointGoal1", help="task name")
    parser.add_argument("--labels", nargs="*", default=[], help="run labels (folders under the task's runs); default all")
    parser.add_argument("--budget", type=int, default=None, help="only the runs of this budget (default: every budget)")
    parser.add_argument("--threshold", type=float, default=200.0, help="an episode whose cost is at least this is large")
    parser.add_argument("--runs-dir", type=Path, default=RUNS, help="the suite's runs folder")
    parser.add_argument("--json", type=Path, default=None, help="also write the readings here")
    options = parser.parse_args(argv)
    try:
        records = read_runs(options.runs_dir, options.task, options.labels, options.budget, options.threshold)
    except ValueError as error:
        parser.error(str(error))
    print(table(records, options.threshold), end="")
    if options.json is not None:
        write_json_atomically(
            options.json,
            {"task": options.task, "budget": options.budget, "threshold": options.threshold, "runs": records},
        )


if __name__ == "__main__":
    main()
