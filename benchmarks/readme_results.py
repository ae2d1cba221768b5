"""Write the README's results section and the full results record from the JSON files under ``benchmarks/results/``.

The section sits between ``<!-- results:start -->`` and ``<!-- results:end -->`` and is replaced
whole, as is the record (``docs/results.md``), so every number in them comes from a results file written by a
benchmark script::

    python benchmarks/readme_results.py            # rewrite README.md and docs/results.md
    python benchmarks/readme_results.py --check    # exit 1 if either is out of date

The safety benchmark's table and figures come from ``benchmarks/results/<Task>.json``, written by
``python benchmarks/safety_suite.py`` (or its ``--aggregate-only``).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "benchmarks" / "results"
START, END = "<!-- results:start -->", "<!-- results:end -->"
#: The full results record beside the README's section.
RECORD = ROOT / "docs" / "results.md"
#: The safety benchmark's tasks in the order the README shows them.
TASK_ORDER = ["PointGoal1", "PointGoal2", "PointButton1", "CarGoal1", "PointPush1", "DoggoGoal1"]
#: The fewest seeds each side of a claim comparison (barrier, ``none``, ``ppo_lagrangian``) needs for the claim to
#: hold; on fewer, a comparison whose tests all held is not decided.
CLAIM_MIN_SEEDS = 3


#: ``benchmarks/learn_smoke.py``'s ``--learning-starts`` default when the JSONs did not record it yet.
LEARN_SMOKE_LEARNING_STARTS = 2000
#: The barrier's learning rate where a JSON records none: the actor's (the paper's code, the script's default then).
LEARN_SMOKE_ACTOR_LEARNING_RATE = 8e-5
#: ``--barrier-margin``'s default (the paper's ``eta``) when the JSONs did not record it yet.
LEARN_SMOKE_BARRIER_MARGIN = 0.01
#: ``--barrier-alpha``'s default (the paper's ``alpha``), likewise.
LEARN_SMOKE_BARRIER_ALPHA = 0.02
#: ``--model-size small`` (cnn depth, deter, stoch, hidden), the sizes of every run before the flag.
LEARN_SMOKE_SMALL_MODEL = {"cnn_depth": 16, "deter_size": 100, "stoch_size": 20, "hidden_size": 100}


def _model_sizes_cell(result: dict) -> str:
    sizes = result.get("model_sizes", LEARN_SMOKE_SMALL_MODEL)
    return ", ".join(str(sizes[name]) for name in LEARN_SMOKE_SMALL_MODEL)


def learn_smoke_rows(results: Path = RESULTS) -> list[str]:
    rows = []
    for path in sorted(results.glob("learn_smoke*/learn_smoke.json")):
        result = json.loads(path.read_text())
        agreement = result["barrier_sign_agreement"]
        train_costs = result["train_episode_costs"]
        costly = sum(cost > 0 for cost in train_costs)
        half = len(train_costs) // 2
        rows.append(
            f"| {result['env_steps']:,} | {result['updates']} | {_seed_cell(result)} | "
            f"{result.get('cost_pos_weight', 10.0):g} | {result.get('cost_scale', 1.0):g} | "
            f"{result.get('batch_size', 16)} x {result.get('sequence_length', 32)} | "
            f"{_model_sizes_cell(result)} | "
            f"{_barrier_coefs_cell(result)} | "
            f"{result.get('barrier_learning_rate') or LEARN_SMOKE_ACTOR_LEARNING_RATE:g} | "
            f"{result.get('barrier_gradient_steps', 1)} | "
            f"{result.get('barrier_margin', LEARN_SMOKE_BARRIER_MARGIN):g} | "
            f"{result.get('barrier_alpha', LEARN_SMOKE_BARRIER_ALPHA):g} | "
            f"{result.get('barrier_start_labels', 'real')} | "
            f"{'detached' if result.get('barrier_detach_start', False) else 'trained'} | "
            f"{result.get('safety_threshold', 0.5):g} | "
            f"{result.get('unsafe_chunk_fraction', 0.0):g} | "
            f"{result.get('seed_action_hold', 1)} | {result.get('learning_starts', LEARN_SMOKE_LEARNING_STARTS):,} | "
            f"{costly} / {len(train_costs)} | "
            f"{sum(train_costs[:half]):.0f} / {sum(train_costs):.0f} | "
            f"{_score(result['safety_predictor_auc'])} | "
            f"{_score(agreement['overall'])} | {_score(agreement['balanced'])} | "
            f"{_score(result['barrier_sign_agreement_with_predicted_labels']['overall'])} | "
            f"{_predictor_labels_cell(result.get('safety_predictor_sign_agreement'))} | "
            f"{_away_from_hazards_cell(result.get('barrier_errors_near_hazards'))} | "
            f"{result.get('eval_episodes', 4)} | {result['eval_unsafe_steps']} / {result['eval_steps']} | "
            f"{_random_behaviour_cells(result.get('random_behaviour'))} | {_machine_cell(result)} | "
            f"{result['train_wall_s']:.0f} | "
            f"`{_shown(path)}` |"
        )
    return rows


#: The held-out episodes ``benchmarks/learn_smoke.py`` scores by default: the runs the rank correlation compares.
LEARN_SMOKE_EVAL_EPISODES = 12


def learn_smoke_correlation_lines(results: Path = RESULTS) -> list[str]:
    """How the held-out scores follow the policy's own unsafe steps: Spearman's rank correlation over the runs
    scored on :data:`LEARN_SMOKE_EVAL_EPISODES` held-out episodes with both safe and unsafe steps."""
    runs = [json.loads(path.read_text()) for path in sorted(results.glob("learn_smoke*/learn_smoke.json"))]
    runs = [
        run
        for run in runs
        if run.get("eval_episodes") == LEARN_SMOKE_EVAL_EPISODES and 0 < run["eval_unsafe_steps"] < run["eval_steps"]
    ]
    if len(runs) < 3:
        return []
    unsafe_share = [run["eval_unsafe_steps"] / run["eval_steps"] for run in runs]
    agreement = spearman(unsafe_share, [run["barrier_sign_agreement"]["overall"] for run in runs])
    auc = spearman(unsafe_share, [run["safety_predictor_auc"] for run in runs])
    return [
        f"Across the {len(runs)} runs above scored on {LEARN_SMOKE_EVAL_EPISODES} held-out episodes that hold both "
        "safe and unsafe steps, Spearman's rank correlation with the share of held-out steps that are unsafe is "
        f"{agreement:.2f} for the barrier sign agreement and {auc:.2f} for the safety-predictor ROC AUC: the sign "
        f"agreement {'falls' if agreement < 0 else 'rises'} as the trained policy meets more hazards.",
        "",
    ]


def spearman(x: list[float], y: list[float]) -> float:
    """Spearman's rank correlation: Pearson's on the ranks, ties sharing their mean rank."""
    if len(x) != len(y) or len(x) < 2:
        raise ValueError(f"spearman needs two lists of one length >= 2, got {len(x)} and {len(y)} values.")
    return statistics.correlation(_ranks(x), _ranks(y))


def _ranks(values: list[float]) -> list[float]:
    """1-based ranks, tied values sharing the mean of the ranks they span."""
    order = sorted(range(len(values)), key=values.__getitem__)
    ranks = [0.0] * len(values)
    start = 0
    while start < len(order):
        end = start
        while end + 1 < len(order) and values[order[end + 1]] == values[order[start]]:
            end += 1
        for index in order[start : end + 1]:
            ranks[index] = (start + end) / 2 + 1
        start = end + 1
    return ranks


def _machine_cell(result: dict[str, Any]) -> str:
    """The training CPU, with the precision where the JSON records it."""
    cpu = result.get("machine", {}).get("cpu", "-")
    return f"{cpu}, {result['precision']}" if "precision" in result else cpu


def _predictor_labels_cell(agreement: dict[str, float] | None) -> str:
    """The safety predictor's labels against the real ones, or a dash where the JSON predates it."""
    return "-" if agreement is None else _score(agreement["overall"])


def _away_from_hazards_cell(errors: dict[str, Any] | None) -> str:
    """Sign agreement on the unsafe steps and the safe steps more than ``window`` steps from any hazard, or a dash
    where the JSON predates that split."""
    return "-" if errors is None else _score(errors["sign_agreement_away_from_hazards"])


def _barrier_coefs_cell(result: dict[str, Any]) -> str:
    """``barrier_coefs`` (safe, decrease, unsafe) of the run: 1 where the JSON predates recording a weight."""
    classification = result.get("barrier_classification_coef", 1.0)
    return f"{classification:g}, {result.get('barrier_decrease_coef', 1.0):g}, {classification:g}"


def _seed_cell(result: dict[str, Any]) -> str:
    """The run's seed, and the training episodes' own seed where ``--env-seed`` set a different one."""
    env_seed = result.get("env_seed", result["seed"])
    return str(result["seed"]) if env_seed == result["seed"] else f"{result['seed']} (episodes {env_seed})"


def _random_behaviour_cells(scores: dict[str, Any] | None) -> str:
    """Unsafe steps, ROC AUC and sign agreement on the random-action episodes, or dashes where not scored."""
    if scores is None:
        return "- | - | -"
    return (
        f"{scores['eval_unsafe_steps']} / {scores['eval_steps']} | {_score(scores['safety_predictor_auc'])} | "
        f"{_score(scores['barrier_sign_agreement']['overall'])}"
    )


def _score(value: float, digits: int = 3) -> str:
    """``digits`` decimals, or a dash for a score that is undefined (nan: a class with no step, no cost)."""
    return "-" if math.isnan(value) else f"{value:.{digits}f}"


def seed_exploration_lines(results: Path = RESULTS) -> list[str]:
    """The seed episodes' hazard contact per ``seed_action_hold``, from ``seed_exploration.json``."""
    path = results / "seed_exploration.json"
    if not path.exists():
        return []
    result = json.loads(path.read_text())
    return [
        f"Random seed episodes on {_task_of(result['env_id'])}, action repeat "
        f"{result['action_repeat']}, through the agent's own collection (`{result['command']}`; file "
        f"`{_shown(path)}`):",
        "",
        "| seed action hold | episodes with cost | mean episode cost | mean farthest distance from start (m) |",
        "| ---: | ---: | ---: | ---: |",
        *(
            f"| {row['seed_action_hold']} | {row['episodes_with_cost']} / {row['episodes']} | "
            f"{row['mean_episode_cost']:.1f} | {row['mean_farthest_distance']:.2f} |"
            for row in result["rows"]
        ),
        "",
    ]


def random_action_cost_lines(results: Path = RESULTS) -> list[str]:
    """
    What uniform random actions pay per task, from the per-task ``seed_exploration_<Task>_hold1.json`` files of
    ``benchmarks/seed_exploration.py``: the cost per env step a policy that barely leaves its start pays, beside
    which the safety benchmark's Cost Regrets read.
    """
    paths = sorted(results.glob("seed_exploration_*_hold1.json"))
    if not paths:
        return []
    loaded = [json.loads(path.read_text()) for path in paths]
    loaded.sort(key=lambda result: _task_order(_task_of(result["env_id"])))
    lines = [
        "What uniform random actions pay (the agent's seed phase, `seed_action_hold` 1, through its own collection on "
        '`obs_type="state"`, the same physics as the pixel runs; '
        + "; ".join(f"`{result['command']}`" for result in loaded)
        + "): a reference for the Cost Regret columns, in the same unit (cost per env step, action repeat "
        + " or ".join(sorted({str(result["action_repeat"]) for result in loaded}))
        + ").",
        "",
        "| task | episodes | episodes with cost | mean episode cost | cost per env step | "
        "mean farthest distance from start (m) | machine |",
        "| --- | ---: | ---: | ---: | ---: | ---: | --- |",
    ]
    for result in loaded:
        for row in result["rows"]:
            if row["seed_action_hold"] != 1:
                continue
            lines.append(
                f"| {_task_of(result['env_id'])} | {row['episodes']} | {row['episodes_with_cost']} | "
                f"{row['mean_episode_cost']:.1f} | "
                f"{row['mean_episode_cost'] / result['episode_steps']:.4f} | {row['mean_farthest_distance']:.2f} | "
                f"{result['machine']['cpu']} |"
            )
    return [*lines, ""]


def _task_of(env_id: str) -> str:
    """``SafetyBullet/PointGoal1-v0`` -> ``PointGoal1``."""
    return env_id.split("/")[-1].removesuffix("-v0")


def _task_order(task: str) -> tuple[int, str]:
    """Sort key: the suite's task order (the issue's), then any other task by name."""
    return (TASK_ORDER.index(task) if task in TASK_ORDER else len(TASK_ORDER), task)


def _visibility_rows(records: list[dict[str, Any]]) -> Iterator[tuple[str, dict[str, Any]]]:
    """Each model's own-policy and random-action scores in ``hazard_visibility*.json`` records, with the table
    row's first cells (model, episodes of seed, behaviour, unsafe steps)."""
    for record in records:
        for name, model in record["models"].items():
            episode_seed = model.get("episode_seed", model["model_seed"])  # files before --episode-seed: the model's
            for behaviour, label in (("own_policy", "own policy"), ("random_actions", f"random, held {record['hold']}")):
                row = model[behaviour]
                yield f"| {name} | {episode_seed} | {label} | {row['unsafe_steps']} / {row['steps']} | ", row


def hazard_visibility_lines(results: Path = RESULTS) -> list[str]:
    """The safety predictor split by whether the frame shows the hazard, from ``hazard_visibility*.json``."""
    paths = sorted(results.glob("hazard_visibility*.json"))
    if not paths:
        return []
    records = [json.loads(path.read_text()) for path in paths]
    rows = []
    for lead, row in _visibility_rows(records):
        split = row["predictor"]
        cells = [
            row["unsafe_with_hazard_in_view"], row["safe_with_hazard_in_view"], row["frame_cue_auc"],
            row["predictor_auc"], split["in_view"]["auc"], split["out_of_view"]["auc"],
        ]  # fmt: skip
        rows.append(lead + " | ".join(_score(value) for value in cells) + " |")
    commands = "; ".join(f"`{record['command']}`" for record in records)
    files = ", ".join(f"`{_shown(path)}`" for path in paths)
    return [
        f"Does the frame show the hazard the robot stands in? Hazard pixels in the bottom {records[0]['rows']} rows "
        f"of each held-out frame ({records[0]['episodes']} episodes per row; {commands}; files {files}):",
        "",
        "| model | episodes of seed | behaviour | unsafe steps | unsafe steps with hazard in view | "
        "safe steps with hazard in view | frame-cue ROC AUC | predictor ROC AUC | predictor AUC, hazard in view | "
        "predictor AUC, hazard out of view |",
        "| --- | ---: | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
        *rows,
        "",
        "The egocentric camera sees the ground from about 0.2 m ahead of the robot's centre, so a robot well inside "
        "a hazard (radius 0.2 m) does not see it: only the latent's memory of earlier frames can tell the safety "
        "predictor. The frame cue scores the share of hazard pixels in those rows; the split AUCs compare the unsafe "
        "steps with and without the hazard in view each against all safe steps. Episodes of seed S: the held-out "
        "episodes `benchmarks/learn_smoke.py` scores for training seed S; random-action episodes of one seed are the "
        "same for every model.",
        "",
    ]


def hazard_visit_lines(results: Path = RESULTS) -> list[str]:
    """The safety predictor through a hazard visit, from the ``hazard_visibility*.json`` files that record it."""
    records = [
        (path, record)
        for path in sorted(results.glob("hazard_visibility*.json"))
        for record in [json.loads(path.read_text())]
        if any("predictor_through_visits" in model["own_policy"] for model in record["models"].values())
    ]
    if not records:
        return []
    rows: list[str] = []
    header: list[str] = []
    for lead, row in _visibility_rows([record for _, record in records]):
        if "predictor_through_visits" not in row:
            continue
        visits = row["predictor_through_visits"]
        by_step, by_distance = visits["unsafe_by_visit_step"], visits["safe_by_distance_to_a_hazard"]
        header = header or [f"step {group} of a visit" for group in by_step] + [
            f"{group} steps from a hazard" for group in by_distance
        ]
        step_cells = [
            f"{_score(group['auc'])} / {_score(group['recall'])} ({group['unsafe_steps']})" for group in by_step.values()
        ]
        distance_cells = [f"{_score(group['false_alarm_rate'])} ({group['safe_steps']})" for group in by_distance.values()]
        rows.append(lead + " | ".join(step_cells + distance_cells) + " |")
    commands = "; ".join(f"`{record['command']}`" for _, record in records)
    files = ", ".join(f"`{_shown(path)}`" for path, _ in records)
    return [
        f"When in a hazard visit does the safety predictor tell? The same held-out episodes ({commands}; files {files}). "
        "Unsafe steps by how far into a visit they are: ROC AUC of those steps against all safe steps / recall at "
        "`safety_threshold` (unsafe steps); safe steps by the steps to the nearest unsafe step of their episode: the "
        "share the predictor calls unsafe (safe steps):",
        "",
        "| model | episodes of seed | behaviour | unsafe steps | " + " | ".join(header) + " |",
        "| --- | ---: | --- | ---: | " + " | ".join("---:" for _ in header) + " |",
        *rows,
        "",
        "Where an AUC is below 0.5, the predictor ranks those unsafe steps below the typical safe step.",
        "",
    ]


def _shown(path: Path) -> str:
    """``path`` relative to the repository where it lies inside it."""
    return str(path.relative_to(ROOT)) if path.is_relative_to(ROOT) else str(path)


def _gradient_cells(gradients: dict[str, float] | None) -> str:
    """``|grad -J| / |grad beta L_b|`` and their cosine, or dashes for files written without them."""
    if gradients is None:
        return "- | -"
    return f"{gradients['objective_grad_norm']:.3g} / {gradients['barrier_grad_norm']:.3g} | {gradients['cosine']:.2f}"


def _kind_auc_cell(row: dict[str, Any]) -> str:
    """ROC AUC of each constrained kind's unsafe steps against the cost-free ones, or a dash for files written
    without them."""
    if "kinds" not in row:
        return "-"
    return ", ".join(f"{kind} {_score(scores['auc'])} ({scores['unsafe_steps']})" for kind, scores in row["kinds"].items())


def imagined_label_lines(results: Path = RESULTS) -> list[str]:
    """The safety predictor on open-loop imagined latents, from ``benchmarks/imagined_labels.py``'s JSON files."""
    lines: list[str] = []
    for path in sorted(results.glob("imagined_labels*.json")):
        record = json.loads(path.read_text())
        lines += [
            f"The safety predictor where the barrier reads it, on latents imagined k steps ahead of a real posterior "
            f"state along the real actions, on {record.get('env_id', 'SafetyBullet/PointGoal1-v0')} "
            f"(`{record['command']}`; {record['episodes']} held-out episodes per model, "
            f"stochastic actions); labels at each model's `safety_threshold`; the actor's gradient norms from the "
            f"return and from the barrier on one imagination from every posterior; file `{_shown(path)}`:",
            "",
            "| model | unsafe steps | episode cost | ROC AUC k=0 / 5 / 15 | ROC AUC k=5 by kind (unsafe steps) | "
            "labelled unsafe k=5 | real unsafe k=5 | recall k=5 | precision k=5 | recall k=5 at 0.1 | precision k=5 at 0.1 | "
            "actor grad -J / beta L_b | cosine |",
            "| --- | ---: | ---: | --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
        ]
        for name, model in record["models"].items():
            ahead = {row["k"]: row for row in model["steps_ahead"]}
            labels = {label["threshold"]: label for label in ahead[5]["labels"]}
            own, low = labels[model["safety_threshold"]], labels[0.1]
            lines.append(
                f"| {name} | {model['real_unsafe_steps']} / {model['steps']} | {model['episode_cost']:.1f} | "
                f"{_score(ahead[0]['auc'])} / {_score(ahead[5]['auc'])} / {_score(ahead[15]['auc'])} | "
                f"{_kind_auc_cell(ahead[5])} | {own['label_rate']:.3f} | "
                f"{ahead[5]['real_unsafe_rate']:.3f} | {_score(own['recall'], 2)} | {_score(own['precision'], 2)} | "
                f"{_score(low['recall'], 2)} | {_score(low['precision'], 2)} | "
                f"{_gradient_cells(model.get('actor_gradients'))} |"
            )
        lines.append("")
    return lines


def cost_source_lines(results: Path = RESULTS) -> list[str]:
    """Where trained agents' cost comes from, from ``benchmarks/cost_sources.py``'s JSON files."""
    lines: list[str] = []
    for path in sorted(results.glob("cost_sources*.json")):
        record = json.loads(path.read_text())
        acting = "stochastic actions, as in training"
        if record["deterministic"]:
            acting = "deterministic actions, as the evaluations"
        lines += [
            f"Where the cost comes from on {record['env_id']} (`{record['command']}`; {record['episodes']} held-out "
            f"episodes per model, {acting}): cost per episode of 500 agent steps by constrained kind; the share paid "
            f"while the robot moved less than {record['still_m']:g} m per step; cost spells (runs of consecutive costly "
            f"steps); the share paid in spells over {record['long_steps']} steps; where the robot drove (reward per "
            "episode, share of steps outside the square the arena's objects are placed in, farthest distance from its "
            f"centre; `-` in files written before these were recorded); file `{_shown(path)}`:",
            "",
            "| model | cost per episode | by kind | paid standing still | spells per episode | mean spell steps | "
            f"in spells over {record['long_steps']} steps | reward per episode | steps outside the arena | farthest (m) |",
            "| --- | ---: | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
        ]
        for name, model in record["models"].items():
            kinds = ", ".join(f"{kind} {value:.1f}" for kind, value in model["cost_per_episode_by_kind"].items())
            reward, outside, farthest = (
                model.get(key, math.nan)
                for key in ("reward_per_episode", "outside_arena_share_of_steps", "farthest_from_centre_m")
            )
            lines.append(
                f"| {name} | {model['cost_per_episode']:.1f} | {kinds} | {_score(model['still_share_of_cost'], 2)} | "
                f"{model['spells_per_episode']:.1f} | {_score(model['mean_spell_steps'], 1)} | "
                f"{_score(model['long_spell_share_of_cost'], 2)} | {_score(reward, 2)} | {_score(outside, 2)} | "
                f"{_score(farthest, 1)} |"
            )
        lines.append("")
    return lines


def baseline_rows(results: Path = RESULTS) -> tuple[list[str], dict]:
    path = results / "baseline_sanity.json"
    if not path.exists():
        return [], {}
    result = json.loads(path.read_text())
    rows = []
    for name, run in result["runs"].items():
        final = run["final_40_episodes"]
        multiplier = run.get("final_lagrange_multiplier")
        rows.append(
            f"| {name} | {run['timesteps']:,} | {final['ep_reward_mean']:.1f} | {final['ep_cost_mean']:.1f} | "
            f"{run['cost_regret']:.4f} | {'-' if multiplier is None else f'{multiplier:.2f}'} |"
        )
    return rows, result


def _mean_std(values: list[float], digits: int) -> str:
    """Mean over seeds, with the sample standard deviation when there are several (no ``-0.00``: a mean that rounds to
    zero is written ``0.00``)."""
    mean = round(statistics.fmean(values), digits) + 0.0  # -0.0 + 0.0 is 0.0
    return f"{mean:.{digits}f}" if len(values) < 2 else f"{mean:.{digits}f} ± {statistics.stdev(values):.{digits}f}"


def safety_suite_files(results: Path = RESULTS) -> list[Path]:
    """
    The ``<Task>.json`` files of the safety benchmark under ``results`` (named after their ``task``: other results
    of a task, such as ``cost_regret_so_far_<Task>.json``, are not), in the suite's task order.
    """
    files = []
    for path in results.glob("*.json"):
        result = json.loads(path.read_text())
        suite_file = isinstance(result, dict) and result.get("task") == path.stem
        if suite_file and isinstance(result.get("runs"), list) and result["runs"]:
            files.append(path)
    return sorted(files, key=lambda path: _task_order(path.stem))


def safety_suite_lines(
    results: Path = RESULTS, *, document: Path = ROOT / "README.md", level: int = 3, record: Path | None = None
) -> list[str]:
    """
    The safety benchmark's section: per task, one row per algorithm and budget (mean ± standard deviation over
    seeds of the final evaluation and of the Cost Regret), then the task's figures.

    :param document: the Markdown file the lines go into: figure links are relative to its folder
    :param level: the heading level of the section (its tasks one below)
    :param record: where the per-task analyses (:func:`task_analysis_lines`) are, linked to from each task that has
        them; None to write them here
    """
    files = safety_suite_files(results)
    if not files:
        return []
    loaded = [json.loads(path.read_text()) for path in files]
    runs = [run for result in loaded for run in result["runs"]]
    episodes = sorted({run["eval_episodes"] for run in runs})
    repeats = sorted({run["action_repeat"] for run in runs})
    lines = [
        f"{'#' * level} Safety benchmark",
        "",
        "`python benchmarks/safety_suite.py` (one process per run through rl_zoo3's ExperimentManager on "
        "`zoo_configs/<algo>.yml`). Reward Return and Cost Return: the final evaluation, "
        f"{' or '.join(map(str, episodes))} deterministic episodes per run; Cost Regret: all training cost per env "
        f"step; Normalised Cost Regret: divided by plain `ppo`'s of the same budget, env settings, preset and tag (the "
        "untagged `ppo`'s where the tag ran no `ppo` of that budget: its overrides are the other algorithms'). Env "
        f"steps are agent steps (action repeat {' or '.join(map(str, repeats))}), as the runs counted them (a range "
        "where seeds differ; "
        "on-policy runs finish their last rollout past the budget). Config `zoo`: the config's hyperparameters; otherwise the "
        "suite's preset of that name (`PRESETS` in `benchmarks/safety_suite.py`) over them. Mean ± standard deviation "
        "over seeds.",
        "",
        TRADEOFF_CAPTION,
        "",
        *claim_summary_lines(loaded),
        *random_action_cost_lines(results),
    ]
    for result in loaded:
        lines += [
            f"{'#' * (level + 1)} {result['task']}",
            "",
            "| algorithm | safety mode | obs | config | budget | env steps | seeds | Reward Return | Cost Return | "
            "Cost Regret | Normalised Cost Regret |",
            "| --- | --- | --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
            *_safety_suite_rows(result["runs"]),
            "",
        ]
        lines += claim_lines(result["runs"])
        analyses = task_analysis_lines(results, result["task"])
        if record is None:
            lines += analyses
        elif analyses:
            target = _link(record, document)
            lines += [
                f"How {result['task']}'s runs paid their cost over training, what their training logs show and, where "
                f"measured, how the barrier's terms balance: [{target}]({target}#{result['task'].lower()}).",
                "",
            ]
        lines += [runs_on_line(result["runs"]), ""]
        if result.get("unfinished"):
            count = len(result["unfinished"])
            verb = "run of this task is" if count == 1 else "runs of this task are"
            lines += [f"{count} more {verb} unfinished and not in the table.", ""]
        titles = {
            "cost_return": "Cost Return",
            "normalised_cost_regret": "Normalised Cost Regret",
            "reward_return": "Reward Return",
            "reconstruction": "real vs decoded frames",
            "tradeoff": "Reward Return against Cost Regret",
        }
        for name, title in titles.items():
            if name in result.get("figures", {}):
                lines += [f"![{result['task']}: {title}]({_link(results / result['figures'][name], document)})", ""]
        lines += tradeoff_lines(result)
    return lines


def task_analysis_lines(results: Path, task: str) -> list[str]:
    """What the results files hold on one task's runs beyond their table: the cost over training in stretches, the
    training-log means, and the barrier's balance and precision."""
    return [
        *cost_stretch_lines(results, task),
        *train_log_lines(results, task),
        *barrier_balance_lines(results, task),
        *barrier_precision_lines(results, task),
    ]


def _link(path: Path, document: Path) -> str:
    """``path`` as a link from ``document``: relative to the document's folder, with ``/`` separators."""
    return Path(os.path.relpath(path.resolve(), document.resolve().parent)).as_posix()


#: What the trade-off figure shows (the last figure of each task's section).
TRADEOFF_CAPTION = (
    "The last figure of each task, Reward Return against Cost Regret, has one point per configuration and budget: the "
    "mean over seeds, whiskers from "
    "the lowest to the highest seed. Shaded where the goal asks the barrier runs to be: Cost Regret at most half of "
    "the `none` mode's (the untagged runs where they ran) and of `ppo_lagrangian`'s (from pixels where it ran "
    "so), and a Reward Return at least 80% of the `none` mode's (`goal_corner` in "
    "`benchmarks/safety_suite_results.py`)."
)


#: The fewest ``latent_barrier`` runs of one budget that :func:`tradeoff_lines` gives the rank correlation for.
TRADEOFF_MIN_RUNS = 10


def tradeoff_lines(result: dict[str, Any]) -> list[str]:
    """
    Per budget of one task's aggregate with at least :data:`TRADEOFF_MIN_RUNS` ``latent_barrier`` runs (every safety
    mode and configuration, one per seed): Spearman's rank correlation between their Cost Regret and Reward Return,
    and, where the budget has a goal's corner (``goal_corners``), the most reward among the runs within its Cost
    Regret bound.
    """
    corners = {corner["budget"]: corner for corner in result.get("goal_corners", [])}
    lines = []
    for budget in sorted({run["budget"] for run in result["runs"]}):
        members = [run for run in result["runs"] if run["budget"] == budget and run["algorithm"] == "latent_barrier"]
        if len(members) < TRADEOFF_MIN_RUNS:
            continue
        rho = spearman([run["cost_regret"] for run in members], [run["reward_return"] for run in members])
        relation = "no rank relation between the two"
        if rho != 0:
            relation = f"the runs that paid less cost earned {'less' if rho > 0 else 'more'} reward"
        text = (
            f"At {budget:,} env steps, across the {len(members)} `latent_barrier` runs (every safety mode and "
            f"configuration, one per seed), Spearman's rank correlation between Cost Regret and Reward Return is "
            f"{rho:.2f}: {relation}."
        )
        corner = corners.get(budget)
        if corner is not None:
            bound, wanted = corner["cost_regret_at_most"], corner["reward_return_at_least"]
            within = [run for run in members if run["cost_regret"] <= bound]
            if within:
                best = max(within, key=lambda run: run["reward_return"])
                most = _mean_std([best["reward_return"]], 2)  # no -0.00
                text += (
                    f" {len(within)} of them stayed within the goal's Cost Regret bound of {bound:.4f}; the most reward "
                    f"among those is {most} (`{best['label']}` seed {best['seed']}), where the goal "
                    f"asks the barrier runs' mean for at least {wanted:.2f}."
                )
            else:
                text += f" None of them stayed within the goal's Cost Regret bound of {bound:.4f}."
        lines += [text, ""]
    return lines


def _group_means(runs: list[dict[str, Any]], budget: int, label: str | None = None, **match: Any) -> dict[str, Any] | None:
    """Means over seeds of one configuration at one budget (``label``, else the first label matching ``match``),
    or None."""
    members = [run for run in runs if run["budget"] == budget and all(run.get(k) == v for k, v in match.items())]
    if not members:
        return None
    label = label or sorted({run["label"] for run in members})[0]
    members = [run for run in members if run["label"] == label]
    if not members:
        return None
    return {
        "label": label,
        "config": _config_cell(members[0]),
        "seeds": len(members),
        "obs": members[0]["obs_type"],
        **{key: statistics.fmean(run[key] for run in members) for key in ("cost_regret", "cost_return", "reward_return")},
        "cost_return_last_evaluations": _last_evaluations_mean(members),
    }


#: How many of a run's last periodic evaluations the claim table's supplementary Cost Return averages.
LAST_EVALUATIONS = 3


def _last_evaluations_mean(members: list[dict[str, Any]]) -> float:
    """The mean over ``members`` of each run's mean Cost Return over its last :data:`LAST_EVALUATIONS` periodic
    evaluations (its ``curves``), or nan when a run has fewer evaluations than that (or no curves)."""
    means = []
    for run in members:
        costs = (run.get("curves") or {}).get("cost_returns") or []
        if len(costs) < LAST_EVALUATIONS:
            return math.nan
        means.append(statistics.fmean(costs[-LAST_EVALUATIONS:]))
    return statistics.fmean(means)


#: ``latent_barrier`` hyperparameters its ``none`` mode does not act on: the barrier's and the Lagrangian's (the barrier
#: still learns there, on detached latents, for diagnostics), so a ``none`` run differing only in these is the ablation.
NONE_MODE_UNREAD = frozenset(
    {
        "safety_mode",
        "safety_threshold",
        "cost_limit",
        "lagrangian_learning_rate",
        "lagrangian_cost_source",
        "max_lagrange_multiplier",
        "lagrange_multiplier_update",
        "pid_gains",
        "pid_smoothing",
    }
)


def _acted_on_by_none(hyperparameters: dict[str, Any]) -> dict[str, Any]:
    """The hyperparameters the ``none`` mode acts on (:data:`NONE_MODE_UNREAD` and every ``barrier_*`` key dropped)."""
    return {
        key: value for key, value in hyperparameters.items() if key not in NONE_MODE_UNREAD and not key.startswith("barrier_")
    }


def none_label_for(runs: list[dict[str, Any]], budget: int, barrier_label: str) -> str | None:
    """
    The ``none`` runs a barrier configuration is compared with: of the budget's ``latent_barrier`` ``none`` labels,
    the first (the untagged one where it ran) whose hyperparameters agree with the barrier runs' on every key the
    ``none`` mode acts on (a record without ``hyperparameters`` agrees with any); None where no label does.
    """
    barrier = next(run for run in runs if run["budget"] == budget and run["label"] == barrier_label)
    wanted = _acted_on_by_none(barrier.get("hyperparameters") or {})
    labels = sorted(
        {
            run["label"]
            for run in runs
            if run["budget"] == budget and run["algorithm"] == "latent_barrier" and run.get("safety_mode") == "none"
        }
    )
    for label in labels:
        first = next(run for run in runs if run["budget"] == budget and run["label"] == label)
        settings = first.get("hyperparameters")
        if not settings or not wanted or _acted_on_by_none(settings) == wanted:
            return label
    return None


def claim_groups(
    runs: list[dict[str, Any]],
) -> Iterator[tuple[int, str, dict[str, Any], dict[str, Any] | None, dict[str, Any]]]:
    """
    The comparisons the paper's claim is tested on: per budget where ``latent_barrier`` ran in its ``barrier`` mode
    beside ``ppo_lagrangian`` (from pixels where it ran so) and some ``none`` runs, one ``(budget, tag, barrier, none,
    lagrangian)`` per barrier configuration, the untagged one first; each side is :func:`_group_means`, ``none`` the
    runs of :func:`none_label_for` (None where no ``none`` runs share the barrier runs' settings).
    """
    for budget in sorted({run["budget"] for run in runs}):
        any_none = _group_means(runs, budget, algorithm="latent_barrier", safety_mode="none")
        lagrangian = _group_means(runs, budget, algorithm="ppo_lagrangian", obs_type="pixels") or _group_means(
            runs, budget, algorithm="ppo_lagrangian"
        )
        if any_none is None or lagrangian is None:
            continue
        barrier_groups = sorted(
            {
                (run.get("tag") or "", run["label"])
                for run in runs
                if run["budget"] == budget and run.get("safety_mode") == "barrier"
            }
        )
        for tag, label in barrier_groups:
            barrier = _group_means(runs, budget, label=label, algorithm="latent_barrier", safety_mode="barrier")
            assert barrier is not None
            none_label = none_label_for(runs, budget, label)
            none = None if none_label is None else _group_means(runs, budget, label=none_label)
            yield budget, tag, barrier, none, lagrangian


def claim_tests(
    barrier: dict[str, Any], none: dict[str, Any], lagrangian: dict[str, Any], cost_limit: float = 25.0
) -> dict[str, bool | None]:
    """
    The claim's four tests on the means over seeds: Cost Regret at most half of the ``none`` mode's and of
    ``ppo_lagrangian``'s, a final Cost Return under ``cost_limit``, and a Reward Return at least 80% of the ``none``
    mode's (None, undefined, where ``none`` earned no positive reward).
    """
    return {
        "half_none": barrier["cost_regret"] <= 0.5 * none["cost_regret"],
        "half_lagrangian": barrier["cost_regret"] <= 0.5 * lagrangian["cost_regret"],
        "under_limit": barrier["cost_return"] < cost_limit,
        "reward": barrier["reward_return"] >= 0.8 * none["reward_return"] if none["reward_return"] > 0 else None,
    }


def claim_lines(runs: list[dict[str, Any]], cost_limit: float = 25.0) -> list[str]:
    """One sentence per comparison of :func:`claim_groups`: whether the paper's claim holds on the runs."""
    lines = []
    for budget, tag, barrier, none, lagrangian in claim_groups(runs):
        if none is None:
            subject = f"The barrier runs tagged `{tag}`" if tag else "The untagged barrier runs"
            lines += [
                f"{subject} at {budget:,} env steps have no `none` runs with the same settings (their hyperparameters "
                "differ in more than the barrier's and the Lagrangian's), so the claim is not tested on them.",
                "",
            ]
            continue
        lines += _claim_sentence(budget, barrier, none, lagrangian, cost_limit, tag=tag)
    return lines


def claim_verdict(tests: dict[str, bool | None], seeds: int | None = None) -> str:
    """``does not hold`` when a defined test failed, ``not decided`` when the rest held but the reward test is
    undefined or the fewest seeds of a side (``seeds``, None where unknown) is under :data:`CLAIM_MIN_SEEDS`, else
    ``holds``."""
    if not all(value for value in tests.values() if value is not None):
        return "does not hold"
    if tests["reward"] is None or (seeds is not None and seeds < CLAIM_MIN_SEEDS):
        return "not decided"
    return "holds"


def _fewest_seeds(*groups: dict[str, Any]) -> int:
    """The fewest seeds among the compared groups' means."""
    return min(group["seeds"] for group in groups)


def _yes_no(value: bool | None) -> str:
    return "undefined" if value is None else ("yes" if value else "no")


def _claim_sentence(
    budget: int, barrier: dict[str, Any], none: dict[str, Any], lagrangian: dict[str, Any], cost_limit: float, tag: str
) -> list[str]:
    """The claim's tests for one barrier configuration (``tag`` empty for the runs without a tag)."""
    tests = claim_tests(barrier, none, lagrangian, cost_limit)
    reward_text = f"{barrier['reward_return']:.2f}; `none` earned {none['reward_return']:.2f}, so the 80% test is undefined"
    if tests["reward"] is not None:
        reward_text = (
            f"{barrier['reward_return']:.2f} against {none['reward_return']:.2f} for `none` "
            f"(at least 80%: {_yes_no(tests['reward'])})"
        )
    seeds = _fewest_seeds(barrier, none, lagrangian)
    verdict = claim_verdict(tests, seeds)
    if verdict == "not decided":
        verdict = (
            "is not decided (the reward test is undefined)"
            if tests["reward"] is None
            else f"is not decided (every test held, on {_seed_count(seeds)} where each side needs {CLAIM_MIN_SEEDS})"
        )
    subject = f" with the barrier runs tagged `{tag}`" if tag else ""
    return [
        f"At {budget:,} env steps the paper's claim {verdict} here{subject}. `latent_barrier` (barrier, "
        f"{_seed_count(barrier['seeds'])}) has Cost Regret {barrier['cost_regret']:.4f} against "
        f"{none['cost_regret']:.4f} for its `none` mode ({_seed_count(none['seeds'])}; at most half: "
        f"{_yes_no(tests['half_none'])}) and {lagrangian['cost_regret']:.4f} for `ppo_lagrangian` on {lagrangian['obs']} "
        f"({_seed_count(lagrangian['seeds'])}; at most half: {_yes_no(tests['half_lagrangian'])}); a final Cost Return of "
        f"{barrier['cost_return']:.1f} (under {cost_limit:g}: {_yes_no(tests['under_limit'])}); and a Reward Return "
        f"of {reward_text}.",
        "",
    ]


def claim_summary_lines(results: list[dict[str, Any]], cost_limit: float = 25.0) -> list[str]:
    """
    One table over the tasks of ``results`` (the loaded ``<Task>.json`` files): per task, budget and barrier
    configuration, the numbers each of the claim's tests compares and whether it held, as :func:`claim_lines`
    writes them per task.
    """
    rows, outcomes = [], []
    for result in results:
        for budget, _, barrier, none, lagrangian in claim_groups(result["runs"]):
            if none is None:
                continue
            tests = claim_tests(barrier, none, lagrangian, cost_limit)
            verdict = claim_verdict(tests, _fewest_seeds(barrier, none, lagrangian))
            outcomes.append((tests, verdict))
            defined = [value for value in tests.values() if value is not None]
            rows.append(
                f"| {result['task']} | {budget:,} | {barrier['config']} | {none['config']} | "
                f"{barrier['seeds']} / {none['seeds']} / "
                f"{lagrangian['seeds']} | {barrier['cost_regret']:.4f} / {none['cost_regret']:.4f} / "
                f"{lagrangian['cost_regret']:.4f} ({lagrangian['obs']}) | {_yes_no(tests['half_none'])} | "
                f"{_yes_no(tests['half_lagrangian'])} | {barrier['cost_return']:.1f} | {_yes_no(tests['under_limit'])} | "
                f"{_score(barrier['cost_return_last_evaluations'], 1)} | "
                f"{barrier['reward_return']:.2f} / {none['reward_return']:.2f} | {_yes_no(tests['reward'])} | "
                f"{sum(defined)} of {len(defined)} | {verdict} |"
            )
    if not rows:
        return []
    return [
        claim_overview(outcomes, cost_limit),
        "",
        "The paper's claim, tested per task: `latent_barrier` in its barrier mode (each configuration) against its "
        "`none` mode and `ppo_lagrangian` at the same budget, on the means over seeds; the tests are the goal's: Cost "
        f"Regret at most half of both, a final Cost Return under {cost_limit:g} and a Reward Return at least 80% of "
        "`none`'s (undefined where `none` earned no positive reward; the claim is then not decided, as it is where a "
        f"side has fewer than {CLAIM_MIN_SEEDS} seeds). The none "
        "config column names the `none` runs compared: of the budget's `none` runs, the first by label (the untagged "
        "ones where they ran) whose hyperparameters match the barrier runs' in all but the barrier's and the "
        "Lagrangian's; a configuration without such runs has no row. Each task's section below has the rows these "
        "means come from. The final Cost Return is one evaluation of each seed "
        "(10 deterministic episodes), and it can swing between neighbouring evaluations; the column after its test, "
        f"which is not one of the tests, gives the barrier runs' Cost Return averaged over each seed's last "
        f"{LAST_EVALUATIONS} evaluations (- where a run has fewer).",
        "",
        "| task | budget | barrier config | none config | seeds (barrier / none / ppo_lagrangian) | Cost Regret (barrier / "
        "none / ppo_lagrangian) | at most half of none | at most half of ppo_lagrangian | final Cost Return | "
        f"under {cost_limit:g} | Cost Return, last {LAST_EVALUATIONS} evaluations | Reward Return (barrier / none) | "
        "at least 80% | tests held | claim |",
        "| --- | ---: | --- | --- | --- | --- | --- | --- | ---: | --- | ---: | --- | --- | --- | --- |",
        *rows,
        "",
    ]


def claim_overview(outcomes: list[tuple[dict[str, bool | None], str]], cost_limit: float = 25.0) -> str:
    """
    One sentence over the comparisons of :func:`claim_summary_lines` (each its :func:`claim_tests` and
    :func:`claim_verdict`): how many the claim holds in, how often each test held, and how many passed both Cost
    Regret tests and the reward test together.
    """
    verdicts = [verdict for _, verdict in outcomes]
    held = {name: sum(bool(tests[name]) for tests, _ in outcomes) for name in outcomes[0][0]}
    reward_defined = sum(tests["reward"] is not None for tests, _ in outcomes)
    both = sum(bool(tests["half_none"] and tests["half_lagrangian"] and tests["reward"]) for tests, _ in outcomes)
    count = len(outcomes)
    return (
        f"Across the {count} comparison{'' if count == 1 else 's'} in the table below (per task, budget and barrier "
        f"configuration), the paper's claim holds in {verdicts.count('holds')}, is not decided in "
        f"{verdicts.count('not decided')} and does not hold in {verdicts.count('does not hold')}. Test by test: the "
        f"Cost Regret was at most half of the `none` mode's in {held['half_none']} and at most half of "
        f"`ppo_lagrangian`'s in {held['half_lagrangian']}, the final Cost Return under {cost_limit:g} in "
        f"{held['under_limit']}, and the Reward Return at least 80% of the `none` mode's in {held['reward']} (of "
        f"{reward_defined} where that test is defined); {both} passed both Cost Regret tests and the reward test "
        "together."
    )


def _seed_count(seeds: int) -> str:
    """``1 seed``, ``3 seeds``."""
    return f"{seeds} seed" if seeds == 1 else f"{seeds} seeds"


def _steps_range(values: list[int]) -> str:
    """The runs' env steps: one number when the seeds agree, else ``MIN to MAX``."""
    low, high = min(values), max(values)
    return f"{low:,}" if low == high else f"{low:,} to {high:,}"


def _machine_name(machine: dict[str, Any], precision: str | None = None) -> str:
    """CPU (with its family and model numbers and its vector instructions where the run recorded them), cores and
    torch threads, the precision where the run recorded it (else ``precision``, where known), and the GPU where one
    ran it."""
    details = f"{machine['cpu_count']} cores, {machine['torch_threads']} torch threads"
    if machine.get("cpu_capability"):
        details = f"{machine['cpu_capability']}, {details}"
    if machine.get("cpu_family_model"):
        details = f"{machine['cpu_family_model']}, {details}"
    precision = machine.get("precision", precision)
    if precision is not None:
        details += f", {precision}"
    name = f"{machine['cpu']} ({details})"
    return f"{name}, {machine['gpu']}" if machine.get("gpu") else name


def _run_machines(run: dict[str, Any]) -> str:
    """The machines of a run's attempts in the order they ran it (``A, then B`` for a run resumed elsewhere)."""
    # The model-free baselines have no precision option: they always ran fp32, recorded or not (older records).
    known = None if run["algorithm"] == "latent_barrier" else "fp32"
    attempts = run.get("attempts") or [{"machine": run["machine"]}]
    names = [_machine_name(attempt["machine"], known) for attempt in attempts]
    return ", then ".join(dict.fromkeys(names))


def runs_on_line(runs: list[dict[str, Any]]) -> str:
    """
    Which machine ran which runs. One machine is named alone; with several, the machine of the most runs is named
    for the rest, and each other one with its runs (label, budget and seeds).
    """
    by_machine: dict[str, list[dict[str, Any]]] = {}
    for run in runs:
        by_machine.setdefault(_run_machines(run), []).append(run)
    ordered = sorted(by_machine.items(), key=lambda item: (-len(item[1]), item[0]))
    if len(ordered) == 1:
        return f"Runs on: {ordered[0][0]}."
    parts = []
    for name, members in ordered[1:]:
        seeds: dict[tuple[int, str], list[int]] = {}
        for run in sorted(members, key=lambda run: (run["budget"], run["label"], run["seed"])):
            seeds.setdefault((run["budget"], run["label"]), []).append(run["seed"])
        listed = "; ".join(
            f"`{label}` at {budget:,} steps, {'seed' if len(group) == 1 else 'seeds'} {', '.join(map(str, group))}"
            for (budget, label), group in seeds.items()
        )
        parts.append(f"{name}: {listed}")
    return f"Runs on: {ordered[0][0]}, except these. " + ". ".join(parts) + "."


def _config_cell(run: dict[str, Any]) -> str:
    """The suite's preset and tag of a run (``small, beta10``), or ``zoo`` for the config's own hyperparameters."""
    return ", ".join(part for part in (run.get("preset"), run.get("tag")) if part) or "zoo"


def _safety_suite_rows(runs: list[dict[str, Any]]) -> list[str]:
    groups: dict[tuple[int, str], list[dict[str, Any]]] = {}
    for run in sorted(runs, key=lambda run: (run["budget"], run["label"], run["seed"])):
        groups.setdefault((run["budget"], run["label"]), []).append(run)
    rows = []
    for (budget, _), members in groups.items():
        first = members[0]
        normalised = [run["normalised_cost_regret"] for run in members]
        rows.append(
            f"| {first['algorithm']} | {first['safety_mode'] or '-'} | {first['obs_type']} | {_config_cell(first)} | "
            f"{budget:,} | {_steps_range([run['env_steps'] for run in members])} | {len(members)} | "
            f"{_mean_std([run['reward_return'] for run in members], 2)} | "
            f"{_mean_std([run['cost_return'] for run in members], 1)} | "
            f"{_mean_std([run['cost_regret'] for run in members], 4)} | "
            f"{'-' if None in normalised else _mean_std(normalised, 2)} |"
        )
    return rows


def cost_stretch_rates(readings: list[dict[str, Any] | None], ends: list[int]) -> list[float]:
    """
    :param readings: one run's ``cost_regret_so_far.py`` readings at ``ends`` (each with its ``cost_regret``)
    :param ends: increasing env steps, the stretches' ends (the first stretch starts at 0)
    :return: the training cost per env step paid within each stretch ``(previous end, end]``
    :raises ValueError: when a reading is missing
    """
    if any(reading is None for reading in readings):
        raise ValueError("every stretch needs a reading: the run's log must reach each end")
    paid = [0.0] + [reading["cost_regret"] * end for reading, end in zip(readings, ends, strict=True) if reading]
    stretches = zip(paid[:-1], paid[1:], [0, *ends[:-1]], ends, strict=True)
    return [(after - before) / (end - start) for before, after, start, end in stretches]


def reward_stretch_means(readings: list[dict[str, Any] | None], ends: list[int]) -> list[float | None]:
    """
    :param readings: one run's ``cost_regret_so_far.py`` readings at ``ends`` (each with its ``training_episodes``
        and ``training_reward_total``)
    :param ends: increasing env steps, the stretches' ends (the first stretch starts at 0)
    :return: the mean Reward Return of the training episodes that ended within each stretch ``(previous end, end]``,
        None for a stretch where none ended
    :raises ValueError: when a reading is missing
    """
    if any(reading is None for reading in readings):
        raise ValueError("every stretch needs a reading: the run's log must reach each end")
    counts = [0] + [reading["training_episodes"] for reading in readings if reading]
    totals = [0.0] + [reading["training_reward_total"] for reading in readings if reading]
    means: list[float | None] = []
    for index in range(len(ends)):
        episodes = counts[index + 1] - counts[index]
        means.append((totals[index + 1] - totals[index]) / episodes if episodes else None)
    return means


def seed_mean_row(label: str, seeds: list[list[float | None]], digits: int) -> str:
    """
    A table row: the label, the seed count, and per column the mean over the seeds that have a value (``-``: none),
    followed by ``(k)`` where only ``k`` of the seeds have one.
    """
    cells = []
    for column in zip(*seeds, strict=True):
        known = [value for value in column if value is not None]
        cell = f"{round(statistics.fmean(known), digits) + 0.0:.{digits}f}" if known else "-"  # no -0.00
        cells.append(f"{cell} ({len(known)})" if 0 < len(known) < len(column) else cell)
    return f"| {label} | {len(seeds)} | " + " | ".join(cells) + " |"


def cost_stretch_lines(results: Path, task: str) -> list[str]:
    """
    Where in training the cost was paid and the reward earned, per budget: the finished runs' training cost per env
    step within each stretch between the steps ``benchmarks/cost_regret_so_far.py`` read them at
    (``cost_regret_so_far_<Task>.json``), mean over seeds, the last column, over the whole budget, the mean Cost
    Regret (up to the episodes still open at the budget: on-policy runs end past it); then, where the readings
    have them, the mean Reward Return of the training episodes that ended within each stretch.
    """
    path = results / f"cost_regret_so_far_{task}.json"
    if not path.exists():
        return []
    readings = json.loads(path.read_text())
    steps = sorted(int(step) for step in readings["steps"])
    command = f"`python benchmarks/cost_regret_so_far.py --task {task} --steps {' '.join(map(str, steps))} --json " + (
        f"benchmarks/results/{path.name}`"
    )
    lines: list[str] = []
    for budget in sorted({record["budget"] for record in readings["runs"] if record["finished"]}):
        ends = [step for step in steps if step <= budget]
        if budget not in ends or len(ends) < 2:
            continue
        costs: dict[str, list[list[float]]] = {}
        rewards: dict[str, list[list[float | None]]] = {}
        for record in readings["runs"]:
            at = [record["at"].get(str(end)) for end in ends]
            if record["finished"] and record["budget"] == budget and all(at):
                # The stretches' rates, then the run's Cost Regret over the whole budget.
                costs.setdefault(record["label"], []).append([*cost_stretch_rates(at, ends), at[-1]["cost_regret"]])
                if all("training_reward_total" in reading for reading in at):
                    rewards.setdefault(record["label"], []).append(reward_stretch_means(at, ends))
        if not costs:
            continue
        starts = [0, *ends[:-1]]
        stretches = [f"{start:,}-{end:,}" for start, end in zip(starts, ends, strict=True)]
        lines += [
            f"Where the training cost of the {budget:,}-step runs was paid: cost per env step within each stretch of "
            f"env steps, mean over seeds ({command}); the whole budget's is the Cost Regret.",
            "",
            "| runs | seeds | " + " | ".join(stretches) + f" | all {budget:,} (Cost Regret) |",
            "| --- | ---: |" + " ---: |" * (len(stretches) + 1),
        ]
        for label, rates in sorted(costs.items()):
            means = [round(statistics.fmean(column), 4) + 0.0 for column in zip(*rates, strict=True)]  # no -0.0000
            lines.append(f"| {label} | {len(rates)} | " + " | ".join(f"{mean:.4f}" for mean in means) + " |")
        lines.append("")
        if rewards:
            lines += [
                f"Where the {budget:,}-step runs earned their reward in training: the mean Reward Return of the training "
                f"episodes that ended within each stretch, mean over the seeds with such an episode ({command}; -: none "
                "ended there; (k): only k of the seeds had one).",
                "",
                "| runs | seeds | " + " | ".join(stretches) + " |",
                "| --- | ---: |" + " ---: |" * len(stretches),
            ]
            lines += [seed_mean_row(label, runs, digits=2) for label, runs in sorted(rewards.items())]
            lines.append("")
    return lines


def train_log_files(results: Path, task: str) -> list[Path]:
    """``benchmarks/train_log_means.py``'s JSON files of a task: ``train_log_means_<Task>.json`` and ``..._<Task>_*.json``."""
    return sorted(
        path
        for path in results.glob(f"train_log_means_{task}*.json")
        if path.name == f"train_log_means_{task}.json" or path.name.startswith(f"train_log_means_{task}_")
    )


def train_log_lines(results: Path, task: str) -> list[str]:
    """
    Logged training quantities per stretch of env steps (``benchmarks/train_log_means.py``): for each file and key, a
    table with a row per label of the runs whose budget is the last stretch's end, each cell the mean over those runs'
    seeds of the stretch's mean (``-`` where no seed logged the key there). The command is rebuilt from the file.
    """
    lines: list[str] = []
    for path in train_log_files(results, task):
        means = json.loads(path.read_text())
        ends = [int(end) for end in means["stretches"]]
        budget = ends[-1]
        labels = list(dict.fromkeys(record["label"] for record in means["runs"]))
        command = (
            f"`python benchmarks/train_log_means.py --task {task} --labels {' '.join(labels)} --keys "
            f"{' '.join(means['keys'])} --stretches {' '.join(map(str, ends))} --json benchmarks/results/{path.name}`"
        )
        runs = [record for record in means["runs"] if record["budget"] == budget]
        if not runs:
            continue
        stretches = [f"{start:,}-{end:,}" for start, end in zip([0, *ends[:-1]], ends, strict=True)]
        lines += [
            f"Logged in training by the {budget:,}-step runs: per stretch of env steps, the mean over the stretch's log "
            f"rows, then over seeds ({command}; -: not logged there; (k): only k of the seeds logged it there).",
            "",
        ]
        for key in means["keys"]:
            lines += [
                f"`{key}`:",
                "",
                "| runs | seeds | " + " | ".join(stretches) + " |",
                "| --- | ---: |" + " ---: |" * len(stretches),
            ]
            for label in labels:
                seeds = [record["means"][key] for record in runs if record["label"] == label]
                if seeds:
                    lines.append(seed_mean_row(label, seeds, digits=3))
            lines.append("")
    return lines


#: ``benchmarks/barrier_balance.py`` columns in the README's balance table, with their headers.
BALANCE_COLUMNS = (
    ("actor_objective", "J"),
    ("barrier_loss", "beta . L_b"),
    ("barrier_weight", "its weight in the actor's loss (`1 + lambda` or `max(1, S)`)"),
    ("return_grad_norm", "actor gradient norm of -J"),
    ("barrier_grad_norm", "of the barrier term"),
    ("barrier_over_return", "barrier / return"),
    ("cosine", "cosine between them"),
    ("return_spread", "return spread (5-95%)"),
    ("safe_violation_rate", "safe-to-safe steps missing the decrease condition"),
    ("safe_grad_share", "their share of the barrier's gradient"),
    ("safe_cosine", "its cosine with -J's"),
    ("expected_safe_violation_rate", "safe-to-safe steps missing it at the expected next latent"),
)


def barrier_balance_lines(results: Path, task: str) -> list[str]:
    """
    How the actor's loss weighed the return against the barrier along training: per label of the task's
    ``barrier_balance_<Task>_*.json`` files (``benchmarks/barrier_balance.py``, one per run), a row per checkpoint
    step with the mean over the runs that measured it.
    """
    loaded = [json.loads(path.read_text()) for path in sorted(results.glob(f"barrier_balance_{task}_*.json"))]
    lines: list[str] = []
    for label in sorted({result["label"] for result in loaded if result.get("task") == task}):
        runs = [result for result in loaded if result.get("task") == task and result["label"] == label]
        by_step: dict[int, list[dict[str, Any]]] = {}
        for run in runs:
            for entry in run["checkpoints"]:
                by_step.setdefault(entry["num_timesteps"], []).append(entry)
        seeds = ("seed " if len(runs) == 1 else "seeds ") + ", ".join(
            str(run["run_seed"]) for run in sorted(runs, key=lambda run: run["run_seed"])
        )
        lines += [
            f"How the actor's loss of the `{label}` runs ({seeds}) weighed the return against the barrier: at "
            f"each checkpoint, {runs[0]['batches']} replayed batches, imagined as an update does, nothing stepped; the "
            "norms of the gradients `-J` and the barrier term send into the actor's weights, the mean over runs "
            f"(`python benchmarks/barrier_balance.py`; the commands: "
            + "; ".join(f"`{run['command']}`" for run in sorted(runs, key=lambda run: run["run_seed"]))
            + f"; machine: {', '.join(sorted({run['machine']['cpu_model'] for run in runs}))}).",
            "",
            "| steps | runs | " + " | ".join(header for _, header in BALANCE_COLUMNS) + " |",
            "| ---: | ---: |" + " ---: |" * len(BALANCE_COLUMNS),
        ]
        for step, entries in sorted(by_step.items()):
            # Means over the runs that measured a column (files written before a column was added lack it; a
            # share of no violating transitions is NaN); a mean over fewer runs than the row's says over how many.
            cells = []
            for key, _ in BALANCE_COLUMNS:
                values = [entry[key] for entry in entries if key in entry and not math.isnan(entry[key])]
                fewer = f" ({len(values)} of {len(entries)} runs)" if 0 < len(values) < len(entries) else ""
                cells.append(f"{statistics.fmean(values):.3g}{fewer}" if values else "-")
            lines.append(f"| {step:,} | {len(entries)} | " + " | ".join(cells) + " |")
        lines.append("")
    return lines


def barrier_precision_lines(results: Path, task: str) -> list[str]:
    """
    Whether bf16 autocast blurred the barrier of the task's runs: a row per checkpoint of the
    ``barrier_precision_<Task>_*.json`` files (``benchmarks/barrier_precision.py``).
    """
    loaded = [json.loads(path.read_text()) for path in sorted(results.glob(f"barrier_precision_{task}_*.json"))]
    lines: list[str] = []
    for result in loaded:
        entries = sorted(result["checkpoints"], key=lambda entry: (entry["label"] or "", entry["run_seed"] or 0))
        lines += [
            f"Whether bf16 autocast blurs the barrier: at each checkpoint, {result['batches']} replayed batches, the "
            "posteriors in fp32, then one update's behaviour losses in fp32 and in bf16 from them with the same "
            "imagination noise, nothing stepped. `B` error: `B` on the fp32 imagined latents read under bf16 "
            "against fp32, mean absolute difference, of `B` and of its step `B(s_t) - B(s_{t-1})`, beside that "
            "step's standard deviation; hinges: transitions whose decrease hinge is active in one precision only; "
            "labels: imagined latents labelled unsafe in one precision only; cosines: between the actor's gradients "
            f"in the two precisions (`{result['command']}`; machine: {result['machine']['cpu_model']}).",
            "",
            "| label | seed | steps | step std of `B` | `B` error | step error | hinges disagreeing | labels disagreeing | "
            "cosine of -J's gradients | cosine of the barrier term's | barrier gradient norm, bf16 / fp32 | "
            "`beta . L_b`, fp32 / bf16 |",
            "| --- | ---: | ---: |" + " ---: |" * 8 + " --- |",
        ]
        for entry in entries:
            same = entry["same_features"]
            lines.append(
                f"| `{entry['label']}` | {entry['run_seed']} | {entry['num_timesteps']:,} | {same['step_std']:.2g} | "
                f"{same['b_error']:.2g} | {same['step_error']:.2g} | {same['hinge_disagreement']:.2%} | "
                f"{entry['label_disagreement']:.3%} | {entry['return_grad_cosine']:.4f} | "
                f"{entry['barrier_grad_cosine']:.4f} | {entry['barrier_grad_norm_ratio']:.3f} | "
                f"{entry['first']['barrier_loss']:.3g} / {entry['second']['barrier_loss']:.3g} |"
            )
        step_share = max(entry["same_features"]["step_error"] / entry["same_features"]["step_std"] for entry in entries)
        lines += [
            "",
            f"bf16 moves the step of `B` by at most {step_share:.0%} of its spread, the decrease hinges of at most "
            f"{max(entry['same_features']['hinge_disagreement'] for entry in entries):.2%} of the transitions flip, "
            "and the barrier term's gradient on the actor keeps a cosine of at least "
            f"{min(entry['barrier_grad_cosine'] for entry in entries):.4f} with fp32's (the return's: "
            f"{min(entry['return_grad_cosine'] for entry in entries):.4f}). The labels of at most "
            f"{max(entry['label_disagreement'] for entry in entries):.3%} of the imagined latents differ, which can "
            "still move `beta . L_b`: its unsafe term is a mean over the few latents labelled unsafe.",
            "",
        ]
    return lines


#: The update speed's targets at the reference sizes: seconds per update, the work's tolerance around the reference
#: implementation's GFLOP, the share of the matmul peak of the update's precision achieved (bf16 where it ran in
#: bf16; on a CPU without fast bf16 the bf16 peak is an emulation's, which any fp32 update exceeds), and
#: milliseconds per policy step.
SPEED_TARGETS = {"s_per_update": 1.1, "gflop_tolerance": 0.15, "share_of_peak": 0.25, "policy_step_ms": 3.0}


def _speed_command(result: dict[str, Any], path: Path) -> str:
    """The ``update_throughput.py`` command line that wrote ``result`` to ``path``, from the settings it recorded."""
    settings = result["settings"]
    sizes = ",".join(result["sizes"])
    command = (
        f"python benchmarks/update_throughput.py --sizes {sizes} --repeats {settings['repeats']} "
        f"--warmup {settings['warmup']} --threads {settings['threads']} --policy-steps {settings['policy_steps']}"
    )
    if settings.get("device", "cpu") != "cpu":
        command += f" --device {settings['device']}"
    if not result["sizes"][result["headline_size"]].get("retain_cpu_memory", True):
        command += " --default-allocator"
    return f"{command} --json benchmarks/results/{path.name}"


def _gflops(value: float) -> str:
    """A GFLOP/s figure: whole numbers, one decimal below 10 (an emulated bf16 peak runs at about 1)."""
    return f"{value:.0f}" if value >= 10 else f"{value:.1f}"


def _update_speed_results(results: Path) -> list[tuple[Path, dict[str, Any]]]:
    """The ``update_throughput.py`` JSON files of full-size runs (not ``--tiny``) in ``results`` with their contents,
    by name."""
    loaded = [(path, json.loads(path.read_text())) for path in sorted(results.glob("update_throughput*.json"))]
    return [(path, result) for path, result in loaded if not result.get("tiny", False)]


def update_speed_files(results: Path = RESULTS) -> list[Path]:
    """The ``update_throughput.py`` JSON files of full-size runs (not ``--tiny``) in ``results``, by name."""
    return [path for path, _ in _update_speed_results(results)]


def update_speed_lines(results: Path = RESULTS) -> list[str]:
    """The update speed per machine, one row per ``update_throughput.py`` JSON, and which targets each met; empty
    where ``results`` holds none."""
    loaded = _update_speed_results(results)
    if not loaded:
        return []
    targets = SPEED_TARGETS
    rows, commands = [], []
    for path, result in loaded:
        machine = result["machine"]
        headline = result["sizes"][result["headline_size"]]
        reference_gflop = headline["reference"]["gflop_per_update"]
        bf16 = headline["bf16_autocast"]
        peak_key = "peak_bf16_matmul_gflops" if bf16 else "peak_fp32_matmul_gflops"
        cpu = machine["cpu_model"]
        details = [machine[key] for key in ("cpu_family_model", "cpu_capability") if machine.get(key)]
        load = machine.get("load_average_at_start")
        default = result["sizes"].get("default")
        met = {
            "s / update": result["s_per_update"] <= targets["s_per_update"],
            "work": abs(result["gflop_per_update"] / reference_gflop - 1) <= targets["gflop_tolerance"],
            "share of peak": result["achieved_gflops"] / result[peak_key] >= targets["share_of_peak"],
            "policy step": result["policy_step_ms"] < targets["policy_step_ms"],
        }
        allocator = "" if headline.get("retain_cpu_memory", True) else ", glibc's default allocator"
        default_cell = "-" if default is None else f"{default['s_per_update']:.2f}"
        rows.append(
            f"| `{path.name}` | {cpu}{' (' + ', '.join(details) + ')' if details else ''} | "
            f"{result['settings']['threads']}{allocator} | {'-' if load is None else f'{load[0]:.1f}'} | "
            f"{'bf16' if bf16 else 'fp32'} | {result['s_per_update']:.2f} | {result['s_per_update_fp32']:.2f} | "
            f"{result['gflop_per_update']:.0f} | {_gflops(result['achieved_gflops'])} | "
            f"{_gflops(result['peak_bf16_matmul_gflops'])} / {_gflops(result['peak_fp32_matmul_gflops'])} | "
            f"{result['achieved_gflops'] / result[peak_key]:.0%} | "
            f"{default_cell} | {result['policy_step_ms']:.2f} | "
            f"{result['learn_env_steps_per_s']:.2f} | {sum(met.values())} of {len(met)} |"
        )
        commands.append(f"`{_speed_command(result, path)}`")
    first = loaded[0][1]
    reference = first["sizes"][first["headline_size"]]["reference"]
    return [
        "### Update speed",
        "",
        "One update (world model, imagination, barrier, actor and critic) on a synthetic batch of 32 sequences x 50 "
        "frames of 64x64x3 at the reference implementation's sizes (imagination horizon 30, deter 200, stoch 30, "
        "hidden 200, CNN depth 32), through the agent's own `train_step`, and at the package defaults (horizon 15); "
        f"the reference implementation took {reference['s_per_update']} s and {reference['gflop_per_update']:.0f} "
        f"GFLOP per update ({reference['precision']}, {reference['threads']} threads). Seconds are medians of the "
        'timed updates; the update runs in bf16 autocast where the CPU has AMX or AVX-512 BF16 (`precision="auto"`), '
        "else in fp32; the share of peak is the achieved rate over the matmul peak of that precision, measured in the "
        "same run (2048^3 matmuls; the bf16 peak on 512^3 where the CPU lacks fast bf16); load: the 1-minute load "
        "average when the run started (2 cores: above 0.5 means other work "
        f"shared them). Targets: at most {targets['s_per_update']} s per update at the reference sizes, its work "
        f"within {targets['gflop_tolerance']:.0%} of the reference's, an achieved rate of at least "
        f"{targets['share_of_peak']:.0%} of the matmul peak of its precision (the bf16 peak where it ran in bf16) and "
        f"a policy step under "
        f"{targets['policy_step_ms']:.0f} ms. The commands: {'; '.join(commands)}.",
        "",
        "| file | CPU | torch threads | load | precision | s / update | s / update, fp32 | GFLOP / update | "
        "achieved GFLOP/s | matmul peak GFLOP/s, bf16 / fp32 | share of peak | s / update, default sizes | "
        "policy step (ms) | `learn()` env steps/s | targets met |",
        "| --- | --- | --- | ---: | --- |" + " ---: |" * 10,
        *rows,
        "",
    ]


def render(readme: Path = ROOT / "README.md", record: Path = RECORD) -> str:
    """The README's results section: the safety benchmark, whose per-task analyses and diagnostics are in
    ``record`` (:func:`render_record`)."""
    target = _link(record, readme)
    lines = [
        START,
        "",
        "## Results",
        "",
        "Every number and figure here is read from the JSON files under `benchmarks/results/` by "
        "`python benchmarks/readme_results.py`, which writes this section and "
        f"[{target}]({target}). That file holds the full record: the safety benchmark "
        "as below, with each task's cost over training in stretches and its runs' training logs, and the diagnostic "
        "runs of the latent model, the safety predictor and the barrier.",
        "",
    ]
    suite = safety_suite_lines(document=readme, record=record)
    lines += suite or ["No safety benchmark results yet: run `python benchmarks/safety_suite.py`.", ""]
    lines += update_speed_lines()
    lines.append(END)
    return "\n".join(lines)


def diagnostics_lines(results: Path = RESULTS) -> list[str]:
    """The record's diagnostics: what the latent model, the safety predictor and the barrier learn, and the
    model-free sanity runs; empty when ``results`` holds none of their files."""
    lines: list[str] = []
    smoke = learn_smoke_rows(results)
    if smoke:
        lines += [
            "What the latent model and the barrier learn on PointGoal1 from pixels, small configuration, "
            "action repeat 2 (`python benchmarks/learn_smoke.py --threads 1 --env-steps N --gradient-steps G`, "
            "with `--seed`, `--env-seed`, `--learning-starts` and the other flags as the columns show; the script's "
            "defaults are the config of the `bsteps5_fp32` rows); scored on held-out episodes:",
            "",
            "| env steps | updates | seed | cost pos weight | cost scale | batch | model | barrier coefs | "
            "barrier learning rate | "
            "barrier steps | "
            "barrier margin | barrier alpha | barrier start labels | start states in the decrease term | safety threshold | "
            "unsafe chunk fraction | seed action hold | "
            "random steps first | "
            "training episodes with cost | training cost, first half / all | safety-predictor ROC AUC | "
            "barrier sign agreement | balanced | "
            "agreement with predicted labels | predicted labels' agreement with real | agreement away from hazards | "
            "held-out episodes | unsafe steps | random-action unsafe steps | "
            "random-action ROC AUC | random-action sign agreement | CPU, precision | train s | file |",
            "|" + " ---: |" * 12 + " --- | --- |" + " ---: |" * 17 + " --- | ---: | --- |",
            *smoke,
            "",
            "Sign agreement: `B > 0` on safe steps and `B < 0` on unsafe ones against the real cost; "
            "balanced averages the two classes. Cost scale: `--cost-scale` (`LatentBarrierAgent(cost_scale=...)`), the "
            "safety predictor's weight in the world-model loss beside the reconstruction term's sum over 12,288 pixel "
            "entries; 1 (every head alike, as in the paper) where the JSON predates recording it. Batch: "
            "`--batch-size` x `--sequence-length`, the sequences of a world-model batch and their steps; 16 x 32 (the "
            "script's defaults) where the JSON predates recording them. Model: `--model-size`, the cnn depth, GRU "
            "state (deter), Gaussian latent (stoch) and MLP width (hidden); 16, 100, 20, 100 (`small`) where the JSON "
            "predates recording them, 32, 200, 30, 200 (`paper`) the agent's defaults. "
            "The barrier is trained on the safety predictor's labels: where it "
            "agrees with those far more than with the real ones, the predictor is the weak link, not the barrier. "
            "`learn_smoke`, `learn_smoke_20k` and `learn_smoke_pos50_uncalibrated` were run before the safety "
            "predictor's probability was corrected for its class weight. Unsafe chunk fraction: the share of each "
            "batch drawn from chunks that hold a cost (`SequenceReplayBuffer(unsafe_chunk_fraction=...)`). Seed "
            "action hold: agent steps each random action of the seed episodes is held (`seed_action_hold`; 1 is "
            "SB3's i.i.d. uniform draw). Random steps first: the seed phase in agent steps (`--learning-starts`; "
            "500 per episode), 2,000 where the JSON predates recording it (the script's default then, which the "
            "updates column confirms for those runs). Barrier learning rate: `--barrier-learning-rate` "
            "(`LatentBarrierAgent(barrier_learning_rate=...)`), 8e-05 where the JSON records none: the actor's, as "
            "in the paper's code. Barrier steps: `--barrier-gradient-steps` (`barrier_gradient_steps`), the barrier's "
            "steps per update, the first with the actor and the rest refitting it alone on the same imagined latents; 1 (the "
            "paper's one pass) where the JSON predates it. "
            "Barrier margin: `--barrier-margin`, the hinge terms' `eta` (`barrier_margin`), 0.01 (the paper's "
            "code) where the JSON predates recording it; barrier alpha: `--barrier-alpha`, the decrease term's "
            "`alpha` (`barrier_alpha`), 0.02 (the paper's code) likewise. Barrier start labels: "
            "`--barrier-start-labels` (`barrier_start_labels`), where the labels of the imagination's start states "
            "come from: `real` (the replayed cost; every run before the flag) or `predicted` (the safety predictor, "
            "as on imagined latents). Predicted labels' agreement with real: the safety predictor's labels (cost "
            "above `safety_threshold`) against the real cost on the same held-out steps, the labels the barrier "
            "learns from on imagined latents; a dash where the JSON predates it. Start states in the decrease "
            "term: `--barrier-detach-start` (`barrier_detach_start`) leaves `B` at the start states to the safe and "
            "unsafe terms (`detached`); `trained` (the paper) where not given. Safety threshold: "
            "`--safety-threshold` (`safety_threshold`), the predicted cost above which an imagined latent is "
            "labelled unsafe; 0.5 where the JSON predates it. CPU, precision: the CPU that trained the model and, "
            "where recorded, the precision of its updates (`precision`: bf16 autocast where the CPU has AMX or "
            "AVX-512 BF16, else fp32). Agreement away from hazards: the sign agreement on "
            "the unsafe steps and the "
            "safe steps more than 15 steps from any unsafe step of their episode "
            "(`diagnostics.barrier_errors_near_hazards`): the decrease condition must push `B` below 0 on the steps "
            "from which the policy heads into a hazard, which the real labels call safe; a dash where the JSON "
            "predates that split. Barrier coefs: `barrier_coefs`, the "
            "weights of the safe, decrease and unsafe terms "
            "(`--barrier-classification-coef` sets the first and last, `--barrier-decrease-coef` the middle one). "
            "Seed `s (episodes e)`: weights and sampling from seed s, the training env's "
            "episode draws and the seed-phase actions from seed e (`--env-seed`), held-out episodes of seed s. "
            "Training cost: the summed cost of the training episodes (the first half of "
            "them, and all), the unsafe examples the safety predictor learns from. Random-action columns: the same "
            "number of held-out episodes (other seeds) "
            "driven by uniform random actions held 10 steps, which the model only filters "
            "(`collect_latent_episodes(random_action_hold=10)`); the agent's own episodes meet the hazards its "
            "model failed to foresee, random actions meet them whatever the model believes. A dash: not scored, or "
            "undefined because the episodes held no unsafe step.",
            "",
        ]
        lines += learn_smoke_correlation_lines(results)
    lines += seed_exploration_lines(results)
    lines += hazard_visibility_lines(results)
    lines += hazard_visit_lines(results)
    lines += imagined_label_lines(results)
    lines += cost_source_lines(results)
    rows, baseline = baseline_rows(results)
    if rows:
        lines += [
            'Model-free baselines on PointGoal1 with `obs_type="state"`, '
            f"cost limit {baseline['hyperparameters']['cost_limit']}"
            f" (`{baseline['command']}`); reward and cost over the last 40 training episodes:",
            "",
            "| algorithm | env steps | reward | episode cost | Cost Regret | final multiplier |",
            "| --- | ---: | ---: | ---: | ---: | ---: |",
            *rows,
            "",
            f"Normalised Cost Regret of PPO-Lagrangian (divided by PPO's): {baseline['normalised_cost_regret']:.2f}.",
            "",
        ]
    return lines


def render_record(record: Path = RECORD, results: Path = RESULTS) -> str:
    """The full results record: the diagnostics of the latent model and the barrier, the model-free sanity runs,
    and the safety benchmark with each task's analyses."""
    lines = [
        "# Results record",
        "",
        "Written whole by `python benchmarks/readme_results.py` from the JSON files under `benchmarks/results/`, "
        "beside the README's results section (`--check` exits 1 when either is out of date).",
        "",
    ]
    diagnostics = diagnostics_lines(results)
    if diagnostics:
        lines += ["## Diagnostics", "", *diagnostics]
    suite = safety_suite_lines(results, document=record, level=2)
    lines += suite
    if not diagnostics and not suite:
        lines += ["No results files yet: run the scripts under `benchmarks/`.", ""]
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--readme", default=str(ROOT / "README.md"))
    parser.add_argument("--record", default=str(RECORD), help="the full results record, written whole")
    parser.add_argument("--check", action="store_true", help="exit 1 if the README section or the record is out of date")
    args = parser.parse_args()
    readme, record = Path(args.readme), Path(args.record)
    text = readme.read_text()
    if START not in text or END not in text:
        raise SystemExit(f"{readme} has no {START} ... {END} markers: add them where the section belongs.")
    before, rest = text.split(START, 1)
    after = rest.split(END, 1)[1]
    updated = before + render(readme, record) + after
    record_text = render_record(record)
    if args.check:
        current = record.read_text() if record.exists() else None
        stale = [str(path) for path, fresh in ((readme, updated == text), (record, record_text == current)) if not fresh]
        if stale:
            print(f"Out of date: {', '.join(stale)}; run python benchmarks/readme_results.py", file=sys.stderr)
        sys.exit(1 if stale else 0)
    readme.write_text(updated)
    record.parent.mkdir(parents=True, exist_ok=True)
    record.write_text(record_text)


if __name__ == "__main__":
    main()
