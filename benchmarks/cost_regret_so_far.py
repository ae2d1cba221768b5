"""
Cost Regret so far: each logged suite run's training cost up to given env steps, divided by those steps, and its
periodic evaluation at the last of them, read from the run's own logs (finished or not). It puts runs of other
budgets, and runs that have not finished, side by side at equal env steps.

    python benchmarks/cost_regret_so_far.py --task PointGoal1 --steps 10000 20000 45000 \\
        --labels latent_barrier-none@pixels-small ppo_lagrangian@pixels [--json OUT]

The training cost up to step ``S`` is ``total_cost`` of the last training episode that ended at or before ``S``
(``training_episodes.csv``), so it leaves out the episodes still open at ``S``, as does the sum of the training
episodes' Reward Returns; a run is read at ``S`` only when its log goes on past ``S`` or ends at ``S``.
"""

from __future__ import annotations

import argparse
import json
import statistics
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

from safety_suite import EVALUATION_COLUMNS, RUNS, TRAINING_COLUMNS, read_csv, write_json_atomically


def regret_so_far(run_dir: Path, step: int) -> dict[str, Any] | None:
    """
    :param run_dir: a suite run's folder
    :param step: env steps
    :return: ``cost_regret`` (training cost up to ``step`` over ``step``), the training episodes ended by ``step``
        (``training_episodes``) and the sum of their Reward Returns (``training_reward_total``), and the last
        evaluation at or before ``step`` (``evaluation_step``, ``evaluation_reward``, ``evaluation_cost``; None
        without one), or None when the run's training log does not reach ``step``
    :raises ValueError: when ``step`` is not positive
    """
    if step <= 0:
        raise ValueError(f"--steps {step}: give env steps above 0.")
    episodes = read_csv(run_dir / "training_episodes.csv", TRAINING_COLUMNS)
    if not episodes or int(episodes[-1]["timestep"]) < step:
        return None
    ended = [row for row in episodes if int(row["timestep"]) <= step]
    total_cost = float(ended[-1]["total_cost"]) if ended else 0.0
    evaluations = [row for row in read_csv(run_dir / "evaluations.csv", EVALUATION_COLUMNS) if int(row["timestep"]) <= step]
    last = evaluations[-1] if evaluations else None
    return {
        "cost_regret": total_cost / step,
        "training_episodes": len(ended),
        "training_reward_total": sum(float(row["reward"]) for row in ended),
        "evaluation_step": int(last["timestep"]) if last else None,
        "evaluation_reward": float(last["mean_reward"]) if last else None,
        "evaluation_cost": float(last["mean_cost"]) if last else None,
    }


def run_folders(runs_dir: Path, task: str, labels: Sequence[str]) -> Iterator[tuple[str, Path, dict[str, Any]]]:
    """
    :param runs_dir: the suite's runs folder
    :param task: task name
    :param labels: run labels (the folders under ``<runs_dir>/<task>``); empty: all of them
    :return: ``(label, run folder, spec from its run.json)`` for every run folder of those labels that has its
        ``run.json``, in label and folder order
    :raises ValueError: when the task has no run labels, or a label has no run folders
    """
    task_dir = runs_dir / task
    if not task_dir.is_dir():
        raise ValueError(f"{task_dir} does not exist: give a --task with logged runs under --runs-dir.")
    known = sorted(path.name for path in task_dir.iterdir() if path.is_dir())
    if not known:
        raise ValueError(f"{task_dir} holds no run labels: run the suite on {task} first, or give another --task.")
    for label in list(labels) or known:
        run_dirs = sorted((task_dir / label).glob("seed*-*steps"))
        if not run_dirs:
            raise ValueError(
                f"{task_dir / label} holds no runs: give one of the labels logged for {task}: {', '.join(known)}."
            )
        for run_dir in run_dirs:
            # A run that is starting has its folder before its run.json: it has logged nothing yet.
            if (run_dir / "run.json").exists():
                yield label, run_dir, json.loads((run_dir / "run.json").read_text())["spec"]


def read_runs(runs_dir: Path, task: str, labels: Sequence[str], steps: Sequence[int]) -> list[dict[str, Any]]:
    """
    :param runs_dir: the suite's runs folder
    :param task: task name
    :param labels: run labels (the folders under ``<runs_dir>/<task>``); empty: all of them
    :param steps: env steps to read every run at
    :return: one record per run folder (``label``, ``seed``, ``budget``, ``finished``, ``at``: step -> reading or
        None), sorted by label, budget and seed
    :raises ValueError: when the task or a label has no run folders
    """
    records = [
        {
            "label": label,
            "seed": int(spec["seed"]),
            "budget": int(spec["budget"]),
            "finished": (run_dir / "done.json").exists(),
            "at": {str(step): regret_so_far(run_dir, step) for step in steps},
        }
        for label, run_dir, spec in run_folders(runs_dir, task, labels)
    ]
    return sorted(records, key=lambda record: (record["label"], record["budget"], record["seed"]))


def table(records: Sequence[dict[str, Any]], steps: Sequence[int]) -> str:
    """
    :param records: from :func:`read_runs`
    :param steps: the steps they were read at
    :return: a Markdown table: one row per label and budget, each step's Cost Regret per seed and their mean
    """
    lines = [
        "| runs | seeds | " + " | ".join(f"Cost Regret at {step}" for step in steps) + " |",
        "| --- | --- | " + " | ".join("---" for _ in steps) + " |",
    ]
    groups: dict[tuple[str, int], list[dict[str, Any]]] = {}
    for record in records:
        groups.setdefault((record["label"], record["budget"]), []).append(record)
    for (label, budget), group in groups.items():
        cells = []
        for step in steps:
            readings = [record["at"][str(step)] for record in group]
            values = [f"{reading['cost_regret']:.4f}" if reading else "-" for reading in readings]
            known = [reading["cost_regret"] for reading in readings if reading]
            mean = f" (mean {statistics.fmean(known):.4f})" if len(known) > 1 else ""
            cells.append(", ".join(values) + mean)
        seeds = ", ".join(str(record["seed"]) + ("" if record["finished"] else "*") for record in group)
        lines.append(f"| {label}, {budget} steps | {seeds} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n\n\\* unfinished run (read from its logs so far); -: its log does not reach that step.\n"


def main(argv: Sequence[str] | None = None) -> None:
    """
    :param argv: the arguments (``sys.argv[1:]`` when None)
    """
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0].strip())
    parser.add_argument("--task", default="PointGoal1", help="task name")
    parser.add_argument("--labels", nargs="*", default=[], help="run labels (folders under the task's runs); default all")
    parser.add_argument("--steps", nargs="+", type=int, required=True, help="env steps to read each run at")
    parser.add_argument("--runs-dir", type=Path, default=RUNS, help="the suite's runs folder")
    parser.add_argument("--json", type=Path, default=None, help="also write the readings here")
    options = parser.parse_args(argv)
    if min(options.steps) <= 0:
        parser.error(f"--steps {min(options.steps)}: give env steps above 0.")
    try:
        records = read_runs(options.runs_dir, options.task, options.labels, options.steps)
    except ValueError as error:
        parser.error(str(error))
    print(table(records, options.steps), end="")
    if options.json is not None:
        write_json_atomically(options.json, {"task": options.task, "steps": options.steps, "runs": records})


if __name__ == "__main__":
    main()
