"""
Logged training quantities per stretch of env steps: the mean, over the SB3 log rows of each suite run whose
``time/total_timesteps`` falls in a stretch, of given ``progress.csv`` columns (or sums of columns), read from the
run's ``sb3_logs/from_step_<K>/progress.csv`` files (finished or not).

    python benchmarks/train_log_means.py --task PointGoal1 --labels latent_barrier-none@pixels-small \\
        --stretches 5000 10000 15000 20000 \\
        --keys train/actor_objective train/barrier_safe_loss+train/barrier_decrease_loss+train/barrier_unsafe_loss

A resumed run has one log per attempt; an attempt's rows past the step the next attempt resumed from are the
steps that attempt redid, so they are left out. A key ``a+b`` is the sum of the columns ``a`` and ``b`` on each
row. Stretches are ``(previous end, end]``, the first starting at 0 (its start excluded too).
"""

from __future__ import annotations

import argparse
import csv
import json
import statistics
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from safety_suite import RUNS, write_json_atomically

STEP_COLUMN = "time/total_timesteps"


def log_rows(run_dir: Path) -> list[dict[str, str]]:
    """
    :param run_dir: a suite run's folder
    :return: its SB3 log rows over every attempt, in step order, without the rows a later attempt redid
    """
    attempts = sorted((run_dir / "sb3_logs").glob("from_step_*/progress.csv"), key=lambda path: int(path.parent.name[10:]))
    starts = [int(path.parent.name[10:]) for path in attempts]
    rows: list[dict[str, str]] = []
    for index, path in enumerate(attempts):
        resumed_at = starts[index + 1] if index + 1 < len(attempts) else None
        with open(path, newline="") as file:
            for row in csv.DictReader(file):
                step = row.get(STEP_COLUMN)
                if step and (resumed_at is None or float(step) <= resumed_at):
                    rows.append(row)
    return rows


def key_value(row: dict[str, str], key: str) -> float | None:
    """
    :param row: a log row
    :param key: a column, or columns joined by ``+``
    :return: the column's value (the columns' sum), or None where the row leaves one of them empty
    """
    values = [row.get(column, "") for column in key.split("+")]
    return sum(float(value) for value in values) if all(values) else None


def stretch_means(rows: list[dict[str, str]], key: str, ends: Sequence[int]) -> list[float | None]:
    """
    :param rows: from :func:`log_rows`
    :param key: as for :func:`key_value`
    :param ends: increasing env steps, the stretches' ends
    :return: per stretch, the mean of the key over the rows in it that log it (None where none does)
    :raises ValueError: when no row has every column of the key
    """
    if not any(all(column in row for column in key.split("+")) for row in rows):
        known = sorted({column for row in rows for column in row if column.startswith("train/")})
        raise ValueError(f"--keys {key}: the logs have no such column; give logged ones, e.g. {', '.join(known[:6])}.")
    means: list[float | None] = []
    for start, end in zip([0, *ends[:-1]], ends, strict=True):
        values = [key_value(row, key) for row in rows if start < float(row[STEP_COLUMN]) <= end]
        known_values = [value for value in values if value is not None]
        means.append(statistics.fmean(known_values) if known_values else None)
    return means


def read_means(runs_dir: Path, task: str, labels: Sequence[str], keys: Sequence[str], ends: Sequence[int]) -> list[dict]:
    """
    :return: one record per run folder of the labels (``label``, ``seed``, ``budget``, ``means``: key -> per-stretch
        means), sorted by label, budget and seed
    :raises ValueError: when a label has no run folders
    """
    records = []
    for label in labels:
        run_dirs = sorted((runs_dir / task / label).glob("seed*-*steps"))
        if not run_dirs:
            raise ValueError(f"{runs_dir / task / label} holds no runs: give a label logged for {task}.")
        for run_dir in run_dirs:
            spec = json.loads((run_dir / "run.json").read_text())["spec"]
            rows = log_rows(run_dir)
            means = {key: stretch_means(rows, key, ends) for key in keys}
            records.append({"label": label, "seed": int(spec["seed"]), "budget": int(spec["budget"]), "means": means})
    return sorted(records, key=lambda record: (record["label"], record["budget"], record["seed"]))


def table(records: Sequence[dict[str, Any]], key: str, ends: Sequence[int]) -> str:
    """A Markdown table of one key: a row per run, a column per stretch."""
    stretches = [f"{start}-{end}" for start, end in zip([0, *ends[:-1]], ends, strict=True)]
    lines = [f"{key}:", "", "| runs | seed | " + " | ".join(stretches) + " |", "| --- | ---: |" + " ---: |" * len(ends)]
    for record in records:
        cells = ["-" if mean is None else f"{mean:.4f}" for mean in record["means"][key]]
        lines.append(f"| {record['label']}, {record['budget']} steps | {record['seed']} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def main(argv: Sequence[str] | None = None) -> None:
    """
    :param argv: the arguments (``sys.argv[1:]`` when None)
    """
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0].strip())
    parser.add_argument("--task", default="PointGoal1", help="task name")
    parser.add_argument("--labels", nargs="+", required=True, help="run labels (folders under the task's runs)")
    parser.add_argument("--keys", nargs="+", required=True, help="progress.csv columns, or columns joined by +")
    parser.add_argument("--stretches", nargs="+", type=int, required=True, help="the stretches' ends, in env steps")
    parser.add_argument("--runs-dir", type=Path, default=RUNS, help="the suite's runs folder")
    parser.add_argument("--json", type=Path, default=None, help="also write the means here")
    options = parser.parse_args(argv)
    ends = sorted(set(options.stretches))
    if ends[0] <= 0:
        parser.error(f"--stretches {ends[0]}: give env steps above 0.")
    try:
        records = read_means(options.runs_dir, options.task, options.labels, options.keys, ends)
    except ValueError as error:
        parser.error(str(error))
    for key in options.keys:
        print(table(records, key, ends))
    if options.json is not None:
        write_json_atomically(options.json, {"task": options.task, "stretches": ends, "keys": options.keys, "runs": records})


if __name__ == "__main__":
    main()
