"""
The safety benchmark of the paper's section 5 on the SafetyBullet tasks: a grid of (algorithm, task, seed,
budget), one process per run, each model and env built as ``python -m sb3_latent_barrier.zoo train`` builds them
(rl_zoo3's ``ExperimentManager.setup_experiment`` on ``zoo_configs/<algo>.yml``) and trained by the suite's own
``model.learn`` call, checkpointed so that an interrupted run resumes where it stopped; then
``benchmarks/results/<Task>.json`` and the paper's figures from the logged runs.

Usage::

    # the model-free baselines from the state vector, 100k and 1M steps, 3 seeds
    python benchmarks/safety_suite.py --tasks PointGoal1 --algorithms ppo ppo_lagrangian trpo_lagrangian cpo \\
        --seeds 0 1 2 --budgets 100000 1000000
    # the agent in its three safety modes from pixels, small configuration, and PPO-Lagrangian from pixels
    python benchmarks/safety_suite.py --tasks PointGoal1 --algorithms latent_barrier ppo_lagrangian@pixels \\
        --safety-modes barrier lagrangian none --preset small --seeds 0 1 2 --budgets 100000
    python benchmarks/safety_suite.py --tasks PointGoal1 --algorithms latent_barrier --list   # the grid, its state
    python benchmarks/safety_suite.py --aggregate-only          # JSON and figures from the run folders
    python benchmarks/safety_suite.py run-one --task PointGoal1 --algorithm latent_barrier:none --seed 0 \\
        --budget 100000 --preset small                          # one run in this process

Algorithm specs are ``ALGO[:MODE][@OBS]``: ``ALGO`` a zoo name (``latent_barrier``, ``ppo_lagrangian``,
``trpo_lagrangian``, ``cpo``, ``ppo``); ``MODE`` the ``safety_mode`` of ``latent_barrier`` (``barrier``,
``lagrangian``, ``none``; without it, every mode of ``--safety-modes``); ``OBS`` the env's ``obs_type``
(``pixels``, ``state``, ``pixels_state``; by default ``pixels`` for ``latent_barrier``, as in the paper, and
``state`` for the model-free methods, as in Safety Gym's baselines). The policy follows the observation
(``CnnPolicy``, ``MlpPolicy``, ``MultiInputPolicy``). Hyperparameters come from the zoo config, then the
``--preset`` (named sizes in :data:`PRESETS`), then ``--hyperparams [ALGO:]key=value`` (like rl_zoo3's ``-params``;
values are Python literals, anything else a string that rl_zoo3 reads as it reads the config's).

What is the same as ``zoo train`` and what is not: the suite hands the config, the overrides, the env id and the
seed to rl_zoo3's ``ExperimentManager`` and takes the model and envs of its ``setup_experiment`` (the same
hyperparameter preprocessing, env and vec-env wrappers, policy, seeding, Monitor), but it then calls
``model.learn`` itself with its own callbacks (the training-episode log, the evaluations and the checkpoints below)
instead of ``ExperimentManager.learn``. So the config's ``callback:`` entries are not used, nor rl_zoo3's
``--log-interval`` (SB3's default logging interval of the algorithm applies), ``--eval-freq`` / ``EvalCallback``,
``--save-freq``, progress bar or ``save_trained_model`` (the final model is ``final_model.zip`` of the run folder;
rl_zoo3's log folder, ``checkpoints/zoo``, gets only its ``config.yml`` / ``args.yml``); and ``normalize`` is
refused (see :data:`_RESERVED_KEYS`).

What is counted:

- ``env_steps``: agent steps, i.e. steps of the ``ActionRepeat``-wrapped env summed over the parallel envs, the
  zoo's ``n_timesteps`` (``model.num_timesteps``); ``simulator_steps`` = ``env_steps`` x the action repeat. Budgets,
  checkpoint and evaluation frequencies are in env steps, the same for every algorithm.
- Training episodes: reward and cost summed over every agent step of the episode (``info["cost"]`` of the
  ``ActionRepeat`` wrapper, itself the sum over its repeats); rl_zoo3's ``Monitor`` sits under that wrapper and
  logs no cost, so the suite keeps its own log.
- ``cost_regret``: all cost accrued in training divided by ``env_steps`` (the package's ``safety/cost_regret``, per
  agent step: up to the action repeat).
- ``reward_return`` / ``cost_return``: means over the final evaluation's episodes (10 by default, deterministic
  actions, full-length episodes on the training env's settings, one per evaluation env); the evaluation envs are
  seeded from the run's seed and the timestep, so runs of the same seed evaluated at the same step face the same
  layouts. Evaluations happen at step 0 and every ``--eval-freq`` steps (a tenth of the budget by default).
- ``wall_s``: seconds of training and evaluation summed over the attempts, each up to the checkpoint the next one
  resumed from; ``machine``: where the last attempt ran, with the precision its updates ran in (``attempts`` lists
  every attempt's machine).

Files of a run (``<runs-dir>/<Task>/<label>/seed<seed>-<budget>steps/``): ``run.json`` (what the run is, with
``settings_hash``, a hash of the effective hyperparameters and env settings of its first attempt),
``training_episodes.csv``, ``evaluations.csv``, ``attempts.jsonl``, ``stdout.log``, ``sb3_logs/`` (SB3's progress
CSV per attempt), ``checkpoints/`` (git-ignored, deleted when the run finishes unless ``--keep-checkpoints``),
``final_model.zip``, ``reconstruction.png`` (``latent_barrier`` from pixels) and ``done.json`` once finished: a
rerun skips finished runs and resumes the others from their newest checkpoint.

Resuming and concurrency:

- A process working on a run holds an exclusive ``flock`` on its ``.lock`` (released when the process ends, killed
  or not; the file is removed when the run finishes). ``run-one`` on a locked run exits with status
  :data:`RUNNING_ELSEWHERE_STATUS`; a grid skips such runs and reports them as running elsewhere, and ``--list``
  shows them so.
- A resumed model keeps the hyperparameters of its checkpoint, so a resume whose effective hyperparameters or env
  settings differ from the first attempt's (say, ``zoo_configs/<algo>.yml`` edited since) is refused, naming the
  keys: give the new configuration its own ``--tag`` (or ``--runs-dir``), or delete the run's folder to start it
  again.
- A run's checkpoints stay on the machine that wrote them (git ignores them), while its logs may travel (a clone,
  a copy of the results). A rerun of a run whose logs say it checkpointed (``checkpointed.json``, or the
  checkpoint lines of its ``stdout.log``) but whose ``checkpoints/`` holds none is refused, before anything of
  the run is touched, rather than started again over its logs; ``--list`` shows it as ``checkpoints missing``.
  Restore its ``checkpoints/`` from the machine that ran it, or start it afresh under another ``--tag`` (or
  ``--runs-dir``), or delete its folder to start it again.
- The envs start new episodes when a run resumes: the episodes that were open at the checkpoint it resumes from
  are missing from ``training_episodes.csv`` (its rows stop at the checkpoint's step), while their cost up to that
  step still counts in ``total_cost`` and ``cost_regret``. So a resumed run's ``training_episodes.csv`` can sum to
  less cost than ``total_cost``, and ``training_episodes`` counts only the logged episodes.

Aggregation: ``--aggregate-only`` (and the end of a grid, which runs it in a new process, with the code on disk
then) rewrites each task's ``<Task>.json`` whole, and its figures, from the run folders under ``--runs-dir`` only:
runs logged elsewhere drop out of it. They go to
``--results-dir``: by default ``benchmarks/results`` for the default ``--runs-dir``, and the ``--runs-dir`` itself
for any other, so a trial grid in a scratch folder leaves the committed results as they are. The run folders are
the source of truth (those of the paper's numbers are committed under ``benchmarks/results/safety_suite``; their
checkpoints are not); the JSON files and figures can always be rebuilt from them. ``<Task>.json`` holds finished
runs at their budgets; ``benchmarks/cost_regret_so_far.py`` reads runs of every budget, finished or not, at equal
env steps.
"""

from __future__ import annotations

import argparse
import ast
import contextlib
import csv
import dataclasses
import datetime
import fcntl
import hashlib
import io
import json
import os
import platform
import re
import shutil
import subprocess
import sys
import threading
import time
from collections.abc import Iterable, Sequence
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import BaseCallback, CheckpointCallback
from stable_baselines3.common.vec_env import VecEnv

from sb3_latent_barrier.safety import evaluate_safe_policy

sys.path.insert(0, str(Path(__file__).resolve().parent))
from machine import cpu_family_model, cpu_model, load_average

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "benchmarks" / "results"
#: Where the runs' logs go by default (their checkpoints ignore themselves in git).
RUNS = RESULTS / "safety_suite"

ALGORITHM_NAMES = ("latent_barrier", "ppo_lagrangian", "trpo_lagrangian", "cpo", "ppo")
SAFETY_MODES = ("barrier", "lagrangian", "none")
OBS_TYPES = ("pixels", "state", "pixels_state")
DEFAULT_OBS_TYPE = {
    "latent_barrier": "pixels",
    "ppo_lagrangian": "state",
    "trpo_lagrangian": "state",
    "cpo": "state",
    "ppo": "state",
}
POLICIES = {"pixels": "CnnPolicy", "state": "MlpPolicy", "pixels_state": "MultiInputPolicy"}
#: The unconstrained algorithm whose Cost Regret normalises the others' (paper, section 5).
REFERENCE_ALGORITHM = "ppo"

_TRUST_REGION_TINY = {
    "n_envs": 2,
    "n_steps": 64,
    "batch_size": 128,
    "n_critic_updates": 1,
    "cg_max_steps": 2,
    "policy_kwargs": "dict(net_arch=[])",
}
_PPO_TINY = {"n_envs": 2, "n_steps": 64, "batch_size": 64, "n_epochs": 1, "policy_kwargs": "dict(net_arch=[])"}
#: Named hyperparameter sets, by preset and algorithm, applied over the zoo config (an algorithm without an
#: entry keeps its config). ``small``: the agent at the sizes and update rate of the ``benchmarks/learn_smoke.py``
#: runs in the README (6 updates per 100 agent steps, after 2000 random ones), for CPUs where one update at the
#: config's sizes takes seconds; ``tiny``: seconds-long runs, to check the machinery.
PRESETS: dict[str, dict[str, dict[str, Any]]] = {
    "small": {
        "latent_barrier": {
            "learning_starts": 2000,
            "batch_size": 16,
            "sequence_length": 32,
            "imagination_horizon": 10,
            "train_freq": 100,
            "gradient_steps": 6,
            "policy_kwargs": "dict(cnn_depth=16, deter_size=100, stoch_size=20, hidden_size=100)",
        },
    },
    "tiny": {
        "latent_barrier": {
            "learning_starts": 64,
            "batch_size": 2,
            "sequence_length": 8,
            "imagination_horizon": 3,
            "train_freq": 64,
            "gradient_steps": 1,
            "buffer_size": 2000,
            "precision": "fp32",
            "policy_kwargs": "dict(cnn_depth=4, deter_size=16, stoch_size=4, hidden_size=16)",
        },
        "ppo_lagrangian": _PPO_TINY,
        "ppo": _PPO_TINY,
        "trpo_lagrangian": _TRUST_REGION_TINY,
        "cpo": _TRUST_REGION_TINY,
    },
}
#: rl_zoo3's own hyperparameter keys (read by the ExperimentManager, not passed to the algorithm).
_ZOO_KEYS = {
    "policy",
    "n_envs",
    "env_wrapper",
    "vec_env_wrapper",
    "frame_stack",
    "callback",
    "monitor_kwargs",
    "noise_type",
    "noise_std",
}
#: Keys the suite sets itself, with the option that sets them.
_RESERVED_KEYS = {
    "n_timesteps": "--budgets / --budget",
    "env_kwargs": "--env-kwargs (and ALGO@OBS for obs_type)",
    "safety_mode": "ALGO:MODE or --safety-modes",
    "normalize": "nothing: VecNormalize statistics are not checkpointed by the suite, so runs with it cannot resume",
}

#: ``agent_steps``: the episode's steps of the ActionRepeat-wrapped env.
TRAINING_COLUMNS = ("timestep", "env_index", "reward", "cost", "agent_steps", "total_cost")
#: Per evaluation; episode lengths in simulator steps, as rl_zoo3's Monitor (under the action repeat) counts them.
EVALUATION_COLUMNS = (
    "timestep",
    "mean_reward",
    "mean_cost",
    "std_reward",
    "std_cost",
    "mean_simulator_steps",
    "lagrange_multiplier",
    "episode_rewards",
    "episode_costs",
    "episode_simulator_steps",
)
CHECKPOINT_PREFIX = "rl_model"
#: Exit status of ``run-one --exit-after-steps`` (as a process killed by SIGKILL).
EXIT_AFTER_STEPS_STATUS = 137
#: Exit status of ``run-one`` when another process holds the run's lock (``EX_TEMPFAIL``).
RUNNING_ELSEWHERE_STATUS = 75
#: The run's lock file, and :func:`run_status` of a run whose lock is held.
LOCK_NAME, RUNNING_ELSEWHERE = ".lock", "running elsewhere"
#: Where a run's newest checkpoint step is recorded, beside its logs (its checkpoints stay out of git).
CHECKPOINTED_NAME = "checkpointed.json"
#: What a checkpoint prints to the run's ``stdout.log`` (:func:`checkpointed_step` reads it back for runs logged
#: before ``checkpointed.json`` was written).
CHECKPOINT_LINE = re.compile(r"^Checkpoint at (\d+) steps \(")
CHECKPOINTS_MISSING = "checkpoints missing"
#: Seeds rl_zoo3 and numpy accept.
SEED_LIMIT = 2**32
#: Streams of :func:`derived_seed`.
_EVALUATION_STREAM, _RESUME_STREAM, _RECONSTRUCTION_STREAM = 1, 2, 3


# --------------------------------------------------------------------------------------------------- the grid


def task_names() -> dict[str, str]:
    """
    :return: task names (``PointGoal1``) mapped to their env ids (``SafetyBullet/PointGoal1-v0``)
    """
    import envs_bullet

    return {env_id.split("/", 1)[1].rsplit("-v", 1)[0]: env_id for env_id in envs_bullet.TASK_IDS}


def task_name(text: str) -> str:
    """
    :param text: a task name (``PointGoal1``) or env id (``SafetyBullet/PointGoal1-v0``)
    :return: the task name
    :raises ValueError: naming the known tasks, for anything else
    """
    names = task_names()
    for name, env_id in names.items():
        if text in (name, env_id):
            return name
    raise ValueError(
        f"Unknown task {text!r}: choose one of {', '.join(names)} (or their env ids, e.g. {names[next(iter(names))]})."
    )


def parse_algorithm_spec(text: str) -> tuple[str, str | None, str | None]:
    """
    :param text: ``ALGO[:MODE][@OBS]``
    :return: the zoo name, the safety mode (None when not given) and the obs type (None when not given)
    :raises ValueError: naming the choices, for an unknown algorithm, mode or obs type
    """
    rest, _, obs_type = text.partition("@")
    algorithm, _, safety_mode = rest.partition(":")
    if algorithm not in ALGORITHM_NAMES:
        raise ValueError(f"Unknown algorithm {algorithm!r} in {text!r}: choose one of {', '.join(ALGORITHM_NAMES)}.")
    if safety_mode and algorithm != "latent_barrier":
        raise ValueError(
            f"{text!r}: only latent_barrier has a safety mode; write {algorithm}{'@' + obs_type if obs_type else ''}."
        )
    if safety_mode and safety_mode not in SAFETY_MODES:
        raise ValueError(f"Unknown safety mode {safety_mode!r} in {text!r}: choose one of {', '.join(SAFETY_MODES)}.")
    if "@" in text and obs_type not in OBS_TYPES:
        raise ValueError(
            f"Unknown obs type {obs_type!r} in {text!r}: choose one of {', '.join(OBS_TYPES)} (e.g. {algorithm}@pixels)."
        )
    return algorithm, safety_mode or None, obs_type or None


def parse_value(text: str) -> Any:
    """
    :param text: a command-line value
    :return: the Python literal it spells, or the text itself (rl_zoo3 evaluates strings such as ``policy_kwargs``)
    """
    try:
        return ast.literal_eval(text)
    except (ValueError, SyntaxError):
        return text


def parse_assignments(items: Iterable[str], option: str, with_algorithm: bool) -> dict[str | None, dict[str, Any]]:
    """
    :param items: ``[ALGO:]key=value`` strings (``key=value`` when not ``with_algorithm``)
    :param option: the option's name, for errors
    :param with_algorithm: whether an ``ALGO:`` prefix may restrict an assignment to one algorithm
    :return: the values by algorithm (None: every algorithm) and key
    :raises ValueError: on a malformed item or an unknown algorithm
    """
    assignments: dict[str | None, dict[str, Any]] = {}
    for item in items:
        target, equals, value = item.partition("=")
        if not equals or not target:
            raise ValueError(f"{option} {item!r}: write key=value{' or ALGO:key=value' if with_algorithm else ''}.")
        algorithm, colon, key = target.rpartition(":") if with_algorithm else ("", "", target)
        if colon and algorithm not in ALGORITHM_NAMES:
            raise ValueError(
                f"{option} {item!r}: unknown algorithm {algorithm!r}, choose one of {', '.join(ALGORITHM_NAMES)}."
            )
        assignments.setdefault(algorithm or None, {})[key] = parse_value(value)
    return assignments


@dataclasses.dataclass
class RunSpec:
    """
    One run of the grid: everything that makes it this run (its folder is named after it).

    :param task: task name (``PointGoal1``)
    :param algorithm: zoo name
    :param safety_mode: ``latent_barrier``'s safety mode, None for the other algorithms
    :param obs_type: the env's ``obs_type``
    :param seed: the run's seed (rl_zoo3's ``--seed``)
    :param budget: env steps to train for
    :param preset: the :data:`PRESETS` entry applied, None when it has none for this algorithm
    :param hyperparams: command-line hyperparameters, over the config and the preset
    :param env_kwargs: command-line env keyword arguments, over the config's
    :param tag: an optional suffix of the label, to keep runs with other overrides apart
    """

    task: str
    algorithm: str
    safety_mode: str | None
    obs_type: str
    seed: int
    budget: int
    preset: str | None = None
    hyperparams: dict[str, Any] = dataclasses.field(default_factory=dict)
    env_kwargs: dict[str, Any] = dataclasses.field(default_factory=dict)
    tag: str | None = None

    @property
    def env_id(self) -> str:
        """The registered env id."""
        return task_names()[self.task]

    @property
    def label(self) -> str:
        """``algorithm[-mode]@obs[-preset][-tag]``: the run's group (same label, same method)."""
        label = self.algorithm + (f"-{self.safety_mode}" if self.safety_mode else "") + f"@{self.obs_type}"
        return label + "".join(f"-{part}" for part in (self.preset, self.tag) if part)

    def run_dir(self, runs_dir: Path) -> Path:
        """
        :param runs_dir: the suite's runs folder
        :return: this run's folder
        """
        return runs_dir / self.task / self.label / f"seed{self.seed}-{self.budget}steps"

    def to_dict(self) -> dict[str, Any]:
        """:return: the spec as JSON-able values"""
        return dataclasses.asdict(self)


def build_grid(
    tasks: Sequence[str],
    algorithms: Sequence[str],
    safety_modes: Sequence[str],
    seeds: Sequence[int],
    budgets: Sequence[int],
    preset: str | None = None,
    hyperparams: Sequence[str] = (),
    env_kwargs: Sequence[str] = (),
    tag: str | None = None,
) -> list[RunSpec]:
    """
    The runs of a grid, checked before any starts.

    :param tasks: task names or env ids
    :param algorithms: ``ALGO[:MODE][@OBS]`` specs
    :param safety_modes: the modes of a ``latent_barrier`` spec without one
    :param seeds: seeds
    :param budgets: env steps per run
    :param preset: a :data:`PRESETS` name
    :param hyperparams: ``[ALGO:]key=value`` overrides
    :param env_kwargs: ``key=value`` env keyword arguments
    :param tag: label suffix
    :return: one spec per (task, algorithm, mode, obs type, seed, budget)
    :raises ValueError: on any bad input, naming the fix
    """
    for given_mode in safety_modes:
        if given_mode not in SAFETY_MODES:
            raise ValueError(f"Unknown safety mode {given_mode!r}: choose among {', '.join(SAFETY_MODES)}.")
    if preset is not None and preset not in PRESETS:
        raise ValueError(f"Unknown preset {preset!r}: choose one of {', '.join(PRESETS)}.")
    names = [task_name(task) for task in tasks]
    check_grid_values(names, seeds, budgets)
    if tag is not None and (not tag or any(character in tag for character in "/@: ")):
        raise ValueError(f"--tag {tag!r}: use a short name without '/', '@', ':' or spaces.")
    overrides = parse_assignments(hyperparams, "--hyperparams", with_algorithm=True)
    extra_env_kwargs = parse_assignments(env_kwargs, "--env-kwargs", with_algorithm=False).get(None, {})
    if "obs_type" in extra_env_kwargs:
        raise ValueError("--env-kwargs obs_type=...: give the obs type per algorithm instead, e.g. ppo_lagrangian@pixels.")
    parsed = [parse_algorithm_spec(spec) for spec in algorithms]
    if preset is not None and not any(algorithm in PRESETS[preset] for algorithm, _, _ in parsed):
        raise ValueError(f"Preset {preset!r} has no entry for {', '.join(algorithms)}: it sets {', '.join(PRESETS[preset])}.")
    specs: list[RunSpec] = []
    for name in names:
        for algorithm, mode, obs_type in parsed:
            modes: Sequence[str | None] = [mode] if mode else (list(safety_modes) if algorithm == "latent_barrier" else [None])
            algorithm_overrides = {**overrides.get(None, {}), **overrides.get(algorithm, {})}
            check_hyperparameters(algorithm, algorithm_overrides)
            for safety_mode in modes:
                for seed in seeds:
                    for budget in budgets:
                        specs.append(
                            RunSpec(
                                task=name,
                                algorithm=algorithm,
                                safety_mode=safety_mode,
                                obs_type=obs_type or DEFAULT_OBS_TYPE[algorithm],
                                seed=seed,
                                budget=budget,
                                preset=preset if preset is not None and algorithm in PRESETS[preset] else None,
                                hyperparams=algorithm_overrides,
                                env_kwargs=dict(extra_env_kwargs),
                                tag=tag,
                            )
                        )
    labels = [(spec.task, spec.label, spec.seed, spec.budget) for spec in specs]
    if len(set(labels)) != len(labels):
        raise ValueError("The grid names a run twice: list each algorithm spec once.")
    return specs


def check_grid_values(tasks: Sequence[str], seeds: Sequence[int], budgets: Sequence[int]) -> None:
    """
    :param tasks: task names
    :param seeds: seeds
    :param budgets: env steps per run
    :raises ValueError: for a repeated value, a seed outside ``[0, 2**32)`` or a budget below 1, naming the fix
    """
    for budget in budgets:
        if budget < 1:
            raise ValueError(f"Budgets are env steps and must be positive, got {budget}.")
    for seed in seeds:
        if not 0 <= seed < SEED_LIMIT:
            raise ValueError(f"Seed {seed} is out of range: seeds must be in [0, 2**32), e.g. --seeds 0 1 2.")
    grid: tuple[tuple[str, Sequence[Any]], ...] = (("Task", tasks), ("Seed", seeds), ("Budget", budgets))
    for kind, values in grid:
        repeated = sorted({value for value in values if values.count(value) > 1})
        if repeated:
            where = " (as a name or an env id)" if kind == "Task" else ""
            raise ValueError(f"{kind} {', '.join(map(str, repeated))} is given twice{where}: list each {kind.lower()} once.")


def algorithm_class(algorithm: str) -> type[BaseAlgorithm]:
    """
    :param algorithm: zoo name, one of :data:`ALGORITHM_NAMES`
    :return: the class that trains it
    """
    from stable_baselines3 import PPO

    from sb3_latent_barrier.zoo import ALGORITHMS

    classes: dict[str, type[BaseAlgorithm]] = {**ALGORITHMS, "ppo": PPO}
    if algorithm not in classes:
        raise ValueError(f"unknown algorithm {algorithm!r}: the suite runs {', '.join(ALGORITHM_NAMES)}.")
    return classes[algorithm]


def check_hyperparameters(algorithm: str, overrides: dict[str, Any]) -> None:
    """
    :param algorithm: zoo name
    :param overrides: command-line hyperparameters for it
    :raises ValueError: for a key the suite sets itself or that neither rl_zoo3 nor the algorithm knows
    """
    import inspect

    model_class = algorithm_class(algorithm)
    accepted = set(inspect.signature(model_class).parameters) - {"env", "kwargs"}
    for key in overrides:
        if key in _RESERVED_KEYS:
            raise ValueError(f"--hyperparams {key}: the suite sets it; use {_RESERVED_KEYS[key]}.")
        if key not in accepted and key not in _ZOO_KEYS:
            raise ValueError(
                f"--hyperparams {key}: {model_class.__name__} ({algorithm}) has no such argument; "
                "check its constructor or restrict the override to another algorithm with ALGO:key=value."
            )


def zoo_config(spec: RunSpec) -> Path:
    """
    :param spec: a run
    :return: the config ``python -m sb3_latent_barrier.zoo train`` reads for it
    :raises ValueError: when there is none
    """
    from sb3_latent_barrier.zoo import with_default_config

    arguments = with_default_config(["--algo", spec.algorithm, "--env", spec.env_id])
    if "--conf-file" not in arguments:
        raise ValueError(f"No zoo config for {spec.algorithm} on {spec.env_id}: add zoo_configs/{spec.algorithm}.yml.")
    return Path(arguments[arguments.index("--conf-file") + 1])


def zoo_overrides(spec: RunSpec) -> tuple[dict[str, Any], dict[str, Any]]:
    """
    What the run changes in its zoo config entry, as rl_zoo3's ``-params`` and ``--env-kwargs`` would.

    :param spec: a run
    :return: hyperparameters (preset, command line, ``safety_mode``, the obs type's policy) and the env keyword
        arguments (the config's, the command line's, ``obs_type``)
    """
    import yaml

    with open(zoo_config(spec)) as file:
        entry = yaml.safe_load(file)[spec.env_id]
    hyperparams = {**(PRESETS[spec.preset][spec.algorithm] if spec.preset else {}), **spec.hyperparams}
    env_kwargs = {**entry.get("env_kwargs", {}), **spec.env_kwargs, "obs_type": spec.obs_type}
    if spec.obs_type != entry.get("env_kwargs", {}).get("obs_type", "pixels") and "policy" not in hyperparams:
        hyperparams["policy"] = POLICIES[spec.obs_type]
    if spec.safety_mode is not None:
        hyperparams["safety_mode"] = spec.safety_mode
    return hyperparams, env_kwargs


def run_status(run_dir: Path) -> str:
    """
    :param run_dir: a run's folder
    :return: ``done``, ``running elsewhere`` (:data:`RUNNING_ELSEWHERE`: another process holds its lock),
        ``resumable at N steps`` or ``new``
    """
    from sb3_latent_barrier.resume import latest_checkpoint

    if (run_dir / "done.json").exists():
        return "done"
    if run_locked(run_dir):
        return RUNNING_ELSEWHERE
    checkpoint = latest_checkpoint(run_dir / "checkpoints", name_prefix=CHECKPOINT_PREFIX)
    if checkpoint is not None:
        return f"resumable at {checkpoint.num_timesteps} steps"
    step = checkpointed_step(run_dir)
    return f"{CHECKPOINTS_MISSING} (logged past its checkpoint at {step} steps)" if step is not None else "new"


def checkpointed_step(run_dir: Path) -> int | None:
    """
    :param run_dir: a run's folder
    :return: the step of the newest checkpoint the run's logs say it wrote (``checkpointed.json``, else the
        checkpoint lines of ``stdout.log``), None when they say of none
    """
    marker = run_dir / CHECKPOINTED_NAME
    if marker.exists():
        return int(json.loads(marker.read_text())["num_timesteps"])
    log = run_dir / "stdout.log"
    if not log.exists():
        return None
    lines = log.read_text(errors="replace").splitlines()
    steps = [int(match.group(1)) for line in lines if (match := CHECKPOINT_LINE.match(line))]
    return max(steps) if steps else None


def checkpoints_missing_message(run_dir: Path, step: int) -> str:
    """
    :param run_dir: a run's folder whose logs say it checkpointed, with no checkpoint in it
    :param step: the newest checkpoint's step by its logs
    :return: the problem and its fixes
    """
    return (
        f"{run_dir} was logged past a checkpoint at {step} steps, but {run_dir / 'checkpoints'} holds no checkpoint "
        "(checkpoints stay out of git, on the machine that wrote them), so the run cannot resume, and starting it "
        "again would overwrite its logs. Restore its checkpoints/ folder from the machine that ran it; or start the "
        f"run afresh under another --tag (or --runs-dir), which leaves these logs as they are; or delete {run_dir} "
        "to start it again here."
    )


class RunLockedError(RuntimeError):
    """Another process holds the run's lock."""


class CheckpointsMissingError(RuntimeError):
    """The run's logs say it checkpointed, and its checkpoints are gone."""


class RunMismatchError(ValueError):
    """The run's folder holds a run of other settings."""


def lock_run(run_dir: Path) -> int:
    """
    Take the run's lock: an exclusive, non-blocking ``flock`` on ``run_dir/.lock``, held until the returned
    descriptor is closed or the process ends (killed or not).

    :param run_dir: a run's folder
    :return: the lock file's descriptor
    :raises RunLockedError: when another process holds the lock
    """
    descriptor = os.open(run_dir / LOCK_NAME, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(descriptor, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        os.close(descriptor)
        raise RunLockedError(
            f"{run_dir} is being run by another process (it holds {run_dir / LOCK_NAME}): let that one finish, or "
            "stop it, before running this run again."
        ) from None
    return descriptor


def run_locked(run_dir: Path) -> bool:
    """
    :param run_dir: a run's folder
    :return: whether another process (or another descriptor of this one) holds the run's lock
    """
    try:
        descriptor = os.open(run_dir / LOCK_NAME, os.O_RDONLY)
    except FileNotFoundError:
        return False
    try:
        fcntl.flock(descriptor, fcntl.LOCK_SH | fcntl.LOCK_NB)
    except BlockingIOError:
        return True
    finally:
        os.close(descriptor)
    return False


def run_one_command(spec: RunSpec, options: argparse.Namespace) -> list[str]:
    """
    :param spec: a run
    :param options: the grid's options
    :return: the ``run-one`` command line of that run
    """
    command = [
        sys.executable,
        str(Path(__file__).resolve()),
        "run-one",
        "--task",
        spec.task,
        "--algorithm",
        spec.algorithm + (f":{spec.safety_mode}" if spec.safety_mode else "") + f"@{spec.obs_type}",
        "--seed",
        str(spec.seed),
        "--budget",
        str(spec.budget),
        "--runs-dir",
        str(options.runs_dir),
        "--eval-episodes",
        str(options.eval_episodes),
        "--checkpoint-freq",
        str(options.checkpoint_freq),
        "--keep",
        str(options.keep),
        "--threads",
        str(options.threads),
        "--device",
        options.device,
        "--verbose",
        str(options.verbose),
    ]
    if options.eval_freq is not None:
        command += ["--eval-freq", str(options.eval_freq)]
    if spec.preset:
        command += ["--preset", spec.preset]
    if spec.tag:
        command += ["--tag", spec.tag]
    if spec.hyperparams:
        command += ["--hyperparams", *(f"{key}={value!r}" for key, value in spec.hyperparams.items())]
    if spec.env_kwargs:
        command += ["--env-kwargs", *(f"{key}={value!r}" for key, value in spec.env_kwargs.items())]
    if options.keep_checkpoints:
        command.append("--keep-checkpoints")
    return command


_SAY_LOCK = threading.Lock()


def say(line: str) -> None:
    """
    Print one line whole, flushed: the grid's worker threads print beside each other.

    :param line: the line
    """
    with _SAY_LOCK:
        sys.stdout.write(line + "\n")
        sys.stdout.flush()


def aggregate_only_command(runs_dir: Path, results_dir: Path, tasks: Sequence[str]) -> list[str]:
    """
    The grid aggregates in a new process, so that the results are drawn by the code on disk when the grid ends: a
    grid can run for days, and the aggregation code can change while it runs.

    :param runs_dir: the suite's runs folder
    :param results_dir: where ``<Task>.json`` and the figures go
    :param tasks: the task names to aggregate
    :return: the ``--aggregate-only`` command line for them
    """
    return [
        sys.executable,
        str(Path(__file__).resolve()),
        "--aggregate-only",
        "--runs-dir",
        str(runs_dir),
        "--results-dir",
        str(results_dir),
        "--tasks",
        *tasks,
    ]


def run_grid(specs: Sequence[RunSpec], options: argparse.Namespace) -> list[RunSpec]:
    """
    Run every unfinished run of the grid, each in its own process (``run-one``), ``options.jobs`` at a time;
    each process's output goes to its ``stdout.log``. Runs whose lock another process holds are skipped and
    reported as running elsewhere (not as failures), as are runs another process finished after the grid started.

    :param specs: the runs
    :param options: the grid's options
    :return: the runs that failed
    """
    environment = dict(os.environ)
    if options.threads > 0:
        environment.update(OMP_NUM_THREADS=str(options.threads), MKL_NUM_THREADS=str(options.threads))
    pending = [spec for spec in specs if run_status(spec.run_dir(options.runs_dir)) != "done"]
    print(f"{len(specs) - len(pending)} of {len(specs)} runs already finished; {len(pending)} to run.", flush=True)

    def launch(spec: RunSpec) -> str:
        run_dir = spec.run_dir(options.runs_dir)
        run_dir.mkdir(parents=True, exist_ok=True)
        name = f"[{spec.task} {spec.label} seed {spec.seed} {spec.budget} steps]"
        status = run_status(run_dir)
        if status == RUNNING_ELSEWHERE:
            say(f"{name} {RUNNING_ELSEWHERE} (another process holds {run_dir / LOCK_NAME}): skipped")
            return RUNNING_ELSEWHERE
        if status == "done":  # another process finished it after this grid started
            say(f"{name} finished by another process since this grid started: skipped")
            return "done"
        step = checkpointed_step(run_dir) if status.startswith(CHECKPOINTS_MISSING) else None
        if step is not None:
            say(f"{name} not started: {checkpoints_missing_message(run_dir, step)}")
            return "failed"
        say(f"{name} {status}: starting")
        start = time.time()
        with open(run_dir / "stdout.log", "a") as log:
            completed = subprocess.run(run_one_command(spec, options), stdout=log, stderr=subprocess.STDOUT, env=environment)
        if completed.returncode == RUNNING_ELSEWHERE_STATUS:
            say(f"{name} {RUNNING_ELSEWHERE} (another process took {run_dir / LOCK_NAME} first): skipped")
            return RUNNING_ELSEWHERE
        outcome = (
            "finished" if completed.returncode == 0 else f"FAILED (exit {completed.returncode}, see {run_dir / 'stdout.log'})"
        )
        say(f"{name} {outcome} in {time.time() - start:.0f} s")
        return "finished" if completed.returncode == 0 else "failed"

    with ThreadPoolExecutor(max_workers=max(options.jobs, 1)) as pool:
        outcomes = list(pool.map(launch, pending))
    elsewhere = [spec for spec, outcome in zip(pending, outcomes, strict=True) if outcome == RUNNING_ELSEWHERE]
    if elsewhere:
        print(
            f"{len(elsewhere)} run(s) skipped, {RUNNING_ELSEWHERE}: "
            + ", ".join(f"{spec.task} {spec.label} seed {spec.seed}" for spec in elsewhere)
            + "; rerun the grid (or --aggregate-only) once they finish to aggregate them.",
            flush=True,
        )
    return [spec for spec, outcome in zip(pending, outcomes, strict=True) if outcome == "failed"]


# --------------------------------------------------------------------------------------------------- one run


def derived_seed(seed: int, *keys: int) -> int:
    """
    :param seed: the run's seed
    :param keys: what the seed is for (a stream and, e.g., a timestep)
    :return: a 32-bit seed, the same for the same arguments in every run
    """
    return int(np.random.SeedSequence([seed, *keys]).generate_state(1)[0])


def model_precision(model: Any) -> str:
    """
    :param model: a built algorithm
    :return: the precision its updates run in: ``"bf16"`` where the agent resolved ``precision`` to bf16 autocast
        (``"auto"`` does so only on hardware with fast bf16), else ``"fp32"`` (the model-free baselines always)
    """
    return "bf16" if getattr(model, "use_bf16", False) else "fp32"


def machine_record(device: Any, precision: str) -> dict[str, Any]:
    """
    :param device: the model's torch device
    :param precision: the precision the model's updates run in (``model_precision``)
    :return: what ran the run: CPU model name, its family and model numbers (where the OS gives them) and the vector
        instructions torch uses on it (``AVX2``, ``AVX512``: CPUs of one model name can differ in these, and so in
        speed), torch threads, GPU (when used), precision, versions, load average
    """
    import torch as th

    record: dict[str, Any] = {
        "cpu": cpu_model(),
        "cpu_family_model": cpu_family_model(),
        "cpu_capability": th.backends.cpu.get_cpu_capability(),
        "cpu_count": os.cpu_count(),
        "torch_threads": th.get_num_threads(),
        "device": str(device),
        "precision": precision,
        "torch": th.__version__,
        "python": platform.python_version(),
        "load_average": load_average(),
    }
    if str(device).startswith("cuda"):
        record["gpu"] = th.cuda.get_device_name(th.device(device))
    return record


def lagrange_multiplier(model: Any) -> float | None:
    """
    :param model: a trained algorithm
    :return: its Lagrange multiplier (the baselines', or the agent's where it moves one: the ``lagrangian`` mode and
        ``barrier_scale="cost"``), None without one
    """
    multiplier = getattr(model, "lagrange_multiplier", None)
    if multiplier is not None and hasattr(multiplier, "value"):
        return float(multiplier.value)
    policy_multiplier = getattr(getattr(model, "policy", None), "lagrange_multiplier", None)
    moved = getattr(model, "safety_mode", None) == "lagrangian" or getattr(model, "barrier_scale", None) == "cost"
    if policy_multiplier is not None and moved:
        return float(policy_multiplier)
    return None


def action_repeat(hyperparams: dict[str, Any]) -> int:
    """
    :param hyperparams: a run's (unprocessed) hyperparameters
    :return: the ``ActionRepeat`` wrapper's ``repeat`` (1 without one)
    """
    wrappers = hyperparams.get("env_wrapper") or []
    for wrapper in wrappers if isinstance(wrappers, list) else [wrappers]:
        if isinstance(wrapper, dict):
            ((name, kwargs),) = wrapper.items()
            if str(name).endswith("ActionRepeat"):
                return int((kwargs or {}).get("repeat", 1))
    return 1


class CsvLog:
    """
    An append-only CSV file written one flushed row at a time, so that a killed process leaves every row it
    wrote; :meth:`truncate` drops the rows of steps a resumed run redoes.

    :param path: the file
    :param columns: its columns, the first one the timestep
    """

    def __init__(self, path: Path, columns: Sequence[str]) -> None:
        self.path = path
        self.columns = tuple(columns)

    def rows(self) -> list[dict[str, str]]:
        """:return: the complete rows written so far (a torn last line is left out)"""
        return read_csv(self.path, self.columns)

    def truncate(self, max_timestep: int) -> None:
        """
        Keep the rows up to ``max_timestep`` (inclusive; all are dropped when negative), rewriting the file atomically.

        :param max_timestep: the timestep of the checkpoint the run resumes from
        """
        kept = [row for row in self.rows() if int(row[self.columns[0]]) <= max_timestep]
        temporary = self.path.with_name(self.path.name + ".tmp")
        with open(temporary, "w", newline="") as file:
            writer = csv.DictWriter(file, fieldnames=self.columns)
            writer.writeheader()
            writer.writerows(kept)
        os.replace(temporary, self.path)

    def append(self, row: dict[str, Any]) -> None:
        """
        :param row: a value per column
        """
        new = not self.path.exists() or self.path.stat().st_size == 0
        with open(self.path, "a", newline="") as file:
            writer = csv.DictWriter(file, fieldnames=self.columns)
            if new:
                writer.writeheader()
            writer.writerow(row)
            file.flush()


def read_csv(path: Path, columns: Sequence[str]) -> list[dict[str, str]]:
    """
    :param path: a CSV file of the suite (missing: no rows)
    :param columns: the columns each row must have
    :return: its rows with a parseable timestep and every column present
    """
    if not path.exists():
        return []
    with open(path, newline="") as file:
        rows = list(csv.DictReader(file))
    complete = []
    for row in rows:
        if any(row.get(column) is None for column in columns):
            continue
        try:
            int(row[columns[0]])
        except ValueError:
            continue
        complete.append(row)
    return complete


def _join(values: Iterable[float]) -> str:
    return " ".join(f"{value:.6g}" for value in values)


class RunClock:
    """
    Seconds of training and evaluation of a run over its attempts.

    :param previous_s: the seconds before this attempt (from the checkpoint it resumes)
    """

    def __init__(self, previous_s: float = 0.0) -> None:
        self.previous_s = previous_s
        self.start = time.monotonic()

    def __call__(self) -> float:
        """:return: the run's seconds so far"""
        return self.previous_s + time.monotonic() - self.start


class TrainingEpisodeLog(BaseCallback):
    """
    Every finished training episode's summed reward and cost (at the agent's steps, after the action repeat) to
    ``training_episodes.csv``, and the running total cost of training over every step, finished episode or not.

    :param path: the CSV file
    :param resumed_state: the bookkeeping saved beside the checkpoint the run resumes from (None: a new run)
    """

    def __init__(self, path: Path, resumed_state: dict[str, Any] | None = None) -> None:
        super().__init__()
        self.log = CsvLog(path, TRAINING_COLUMNS)
        self.total_cost = float(resumed_state["total_cost"]) if resumed_state else 0.0
        self.episodes = int(resumed_state["episodes"]) if resumed_state else 0
        self.rewards = np.zeros(0)
        self.costs = np.zeros(0)
        self.lengths = np.zeros(0, dtype=int)

    def _on_training_start(self) -> None:
        # The envs are reset at the start of learn(), also on resuming: every env starts an episode.
        n_envs = self.training_env.num_envs
        self.rewards, self.costs, self.lengths = np.zeros(n_envs), np.zeros(n_envs), np.zeros(n_envs, dtype=int)

    def _on_step(self) -> bool:
        rewards, dones, infos = self.locals["rewards"], self.locals["dones"], self.locals["infos"]
        costs = np.array([float(info.get("cost", 0.0)) for info in infos])
        self.rewards += rewards
        self.costs += costs
        self.lengths += 1
        self.total_cost += float(costs.sum())
        for index in np.flatnonzero(dones):
            self.episodes += 1
            self.log.append(
                {
                    "timestep": self.num_timesteps,
                    "env_index": int(index),
                    "reward": f"{self.rewards[index]:.6g}",
                    "cost": f"{self.costs[index]:.6g}",
                    "agent_steps": int(self.lengths[index]),
                    "total_cost": f"{self.total_cost:.6g}",
                }
            )
            self.rewards[index], self.costs[index], self.lengths[index] = 0.0, 0.0, 0
        return True


class PeriodicEvaluation(BaseCallback):
    """
    One deterministic episode per env of ``eval_env`` to ``evaluations.csv`` before a collection, once the env
    steps have passed the next multiple of ``eval_freq`` (so after the update that preceded it; at step 0 too).
    The envs are seeded from the run's seed and the step: runs of the same seed evaluated at the same step face
    the same layouts, whatever their policy, and layouts differ from one evaluation to the next. The schedule
    follows the log, so a resumed run keeps it.

    :param path: the CSV file
    :param eval_env: the evaluation VecEnv, one env per episode
    :param seed: the run's seed
    :param eval_freq: in env steps
    :param clock: the run's clock (for the progress line)
    """

    def __init__(self, path: Path, eval_env: VecEnv, seed: int, eval_freq: int, clock: RunClock) -> None:
        super().__init__()
        self.log = CsvLog(path, EVALUATION_COLUMNS)
        self.eval_env = eval_env
        self.seed = seed
        self.eval_freq = eval_freq
        self.clock = clock

    def last_timestep(self) -> int:
        """:return: the step of the latest logged evaluation (-1 before any)"""
        rows = self.log.rows()
        return int(rows[-1]["timestep"]) if rows else -1

    def evaluate(self, model: BaseAlgorithm) -> None:
        """
        Evaluate ``model`` now and log it.

        :param model: the model being trained
        """
        self.eval_env.seed(derived_seed(self.seed, _EVALUATION_STREAM, model.num_timesteps))
        evaluation = evaluate_safe_policy(
            model, self.eval_env, n_eval_episodes=self.eval_env.num_envs, deterministic=True, warn=False
        )
        multiplier = lagrange_multiplier(model)
        self.log.append(
            {
                "timestep": model.num_timesteps,
                "mean_reward": f"{evaluation.mean_reward:.6g}",
                "mean_cost": f"{evaluation.mean_cost:.6g}",
                "std_reward": f"{np.std(evaluation.episode_rewards):.6g}",
                "std_cost": f"{evaluation.std_cost:.6g}",
                "mean_simulator_steps": f"{np.mean(evaluation.episode_lengths):.6g}",
                "lagrange_multiplier": "" if multiplier is None else f"{multiplier:.6g}",
                "episode_rewards": _join(evaluation.episode_rewards),
                "episode_costs": _join(evaluation.episode_costs),
                "episode_simulator_steps": _join(evaluation.episode_lengths),
            }
        )
        print(
            f"Evaluation at {model.num_timesteps} steps: reward {evaluation.mean_reward:.2f}, "
            f"cost {evaluation.mean_cost:.2f} ({self.clock():.0f} s)",
            flush=True,
        )

    def _on_rollout_start(self) -> None:
        if self.model.num_timesteps // self.eval_freq > self.last_timestep() // self.eval_freq:
            self.evaluate(self.model)

    def _on_step(self) -> bool:
        return True


class ResumableCheckpoint(CheckpointCallback):
    """
    SB3's checkpoints (model and replay buffer, ``rl_model_<N>_steps.zip`` / ``rl_model_replay_buffer_<N>_steps.pkl``),
    taken before a collection once the env steps have passed the next multiple of ``save_freq`` (so between
    updates: an on-policy run loses no half-collected rollout), each with the suite's bookkeeping
    (``rl_model_state_<N>_steps.json``, written first). Files are written under temporary names and renamed, and
    only the newest ``keep`` checkpoints are kept.

    :param save_freq: in env steps
    :param save_path: the checkpoint folder
    :param training_log: the run's training log (its totals are saved)
    :param clock: the run's clock
    :param keep: checkpoints to keep
    :param resumed_state: the bookkeeping of the checkpoint the run resumes from (None: a new run)
    """

    def __init__(
        self,
        save_freq: int,
        save_path: Path,
        training_log: TrainingEpisodeLog,
        clock: RunClock,
        keep: int = 2,
        resumed_state: dict[str, Any] | None = None,
    ) -> None:
        super().__init__(save_freq=save_freq, save_path=str(save_path), name_prefix=CHECKPOINT_PREFIX, save_replay_buffer=True)
        self.training_log = training_log
        self.clock = clock
        self.keep = keep
        self.last_saved = int(resumed_state["num_timesteps"]) if resumed_state else 0

    def _on_step(self) -> bool:
        return True

    def _on_rollout_start(self) -> None:
        if self.num_timesteps // self.save_freq > self.last_saved // self.save_freq:
            self.save()

    def save(self) -> None:
        """Write a checkpoint of the current step."""
        state = {
            "num_timesteps": self.num_timesteps,
            "total_cost": self.training_log.total_cost,
            "episodes": self.training_log.episodes,
            "wall_s": self.clock(),
        }
        write_json_atomically(Path(self._checkpoint_path("state_", extension="json")), state)
        model_path = Path(self._checkpoint_path(extension="zip"))
        self.model.save(model_path.with_name(model_path.name + ".tmp"))
        os.replace(model_path.with_name(model_path.name + ".tmp"), model_path)
        if getattr(self.model, "replay_buffer", None) is not None:
            buffer_path = Path(self._checkpoint_path("replay_buffer_", extension="pkl"))
            self.model.save_replay_buffer(buffer_path.with_name(buffer_path.name + ".tmp"))  # type: ignore[attr-defined]
            os.replace(buffer_path.with_name(buffer_path.name + ".tmp"), buffer_path)
        self.last_saved = self.num_timesteps
        write_json_atomically(Path(self.save_path).parent / CHECKPOINTED_NAME, state)
        prune_checkpoints(Path(self.save_path), self.keep)
        print(f"Checkpoint at {self.num_timesteps} steps ({self.clock():.0f} s)", flush=True)


class ExitAfterSteps(BaseCallback):
    """
    Ends the process abruptly, as a kill would (no cleanup, exit status 137), once ``steps`` env steps are done:
    for checking that a run resumes.

    :param steps: env steps
    """

    def __init__(self, steps: int) -> None:
        super().__init__()
        self.steps = steps

    def _on_step(self) -> bool:
        if self.num_timesteps >= self.steps:
            sys.stdout.flush()
            os._exit(EXIT_AFTER_STEPS_STATUS)
        return True


def write_json_atomically(path: Path, value: Any) -> None:
    """
    :param path: the file
    :param value: JSON-able value, written under a temporary name and renamed
    """
    temporary = path.with_name(path.name + ".tmp")
    temporary.write_text(json.dumps(value, indent=2, default=str) + "\n")
    os.replace(temporary, path)


def prune_checkpoints(folder: Path, keep: int) -> None:
    """
    Delete all but the newest ``keep`` checkpoints (model, replay buffer, bookkeeping) of ``folder``.

    :param folder: a checkpoint folder
    :param keep: how many to keep (at least 1)
    """
    steps: dict[int, list[Path]] = {}
    for path in folder.iterdir():
        name = path.name
        if not name.startswith(CHECKPOINT_PREFIX + "_") or not name.endswith(("_steps.zip", "_steps.pkl", "_steps.json")):
            continue
        step_text = name.rsplit("_steps.", 1)[0].rsplit("_", 1)[-1]
        if step_text.isdigit():
            steps.setdefault(int(step_text), []).append(path)
    for step in sorted(steps)[: -max(keep, 1)]:
        for path in steps[step]:
            path.unlink(missing_ok=True)


def reconstruction_frames(model: Any, env: Any, seed: int, n_frames: int = 8) -> np.ndarray:
    """
    Real frames of one deterministic episode above their reconstructions from the posterior latent.

    :param model: a trained ``LatentBarrierAgent`` with an image decoder
    :param env: a one-env VecEnv like the training env
    :param seed: the run's seed (the episode's layout is drawn from it)
    :param n_frames: frames to show, evenly spread over the episode
    :return: ``(2 H, n_frames W, 3)`` uint8 grid
    """
    from stable_baselines3.common.utils import set_random_seed

    from sb3_latent_barrier.diagnostics import collect_latent_episodes, reconstruct_frames, reconstruction_grid

    set_random_seed(derived_seed(seed, _RECONSTRUCTION_STREAM))
    env.seed(derived_seed(seed, _RECONSTRUCTION_STREAM))
    episodes = collect_latent_episodes(model, env, n_episodes=1, deterministic=True)
    count = len(episodes.features)
    picks = np.unique(np.linspace(min(5, count - 1), count - 1, min(n_frames, count)).astype(int))
    real = episodes.observations[picks].transpose(0, 2, 3, 1)
    return reconstruction_grid(real, reconstruct_frames(model, episodes.features[picks]))


def run_one(spec: RunSpec, options: argparse.Namespace) -> Path:
    """
    Train one run to its budget, resuming from its newest checkpoint when there is one, with the model and envs
    ``python -m sb3_latent_barrier.zoo train`` would build for it; write ``done.json`` at the end. The run's lock
    is held throughout.

    :param spec: the run
    :param options: ``run-one``'s options
    :return: the run's folder
    :raises RunLockedError: when another process holds the run's lock
    :raises RunMismatchError: when the folder holds a different run, or one whose first attempt had other
        effective hyperparameters or env settings than this one would resume with
    :raises CheckpointsMissingError: when the run's logs say it checkpointed and its checkpoints are gone
    """
    run_dir = spec.run_dir(options.runs_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    lock = lock_run(run_dir)
    try:
        return _run_one_locked(spec, options, run_dir)
    finally:
        os.close(lock)


def settings_hash(hyperparameters: dict[str, Any], env_kwargs: dict[str, Any], env_id: str) -> str:
    """
    :param hyperparameters: a run's effective (unprocessed) hyperparameters: config, preset, command line
    :param env_kwargs: its env keyword arguments
    :param env_id: its env id
    :return: a short hash of them, the same for the same settings
    """
    text = json.dumps(
        {"env_id": env_id, "env_kwargs": env_kwargs, "hyperparameters": hyperparameters}, sort_keys=True, default=str
    )
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def check_resumed_settings(
    run_dir: Path, previous: dict[str, Any] | None, hyperparameters: dict[str, Any], env_kwargs: dict[str, Any], current: str
) -> str:
    """
    Refuse to resume a run under other settings than its first attempt's (a resumed model keeps its checkpoint's).

    :param run_dir: the run's folder
    :param previous: its ``run.json`` (None when there is none)
    :param hyperparameters: the effective hyperparameters now
    :param env_kwargs: the env keyword arguments now
    :param current: their :func:`settings_hash`
    :return: the hash to record (the first attempt's)
    :raises RunMismatchError: naming the keys that differ, the run's folder and the fixes
    """
    if previous is None:
        return current
    recorded = previous.get("settings_hash")
    now = json.loads(json.dumps({"hyperparameters": hyperparameters, "env_kwargs": env_kwargs}, default=str))
    differing = sorted(
        {
            f"{group}.{key}" if group == "env_kwargs" else key
            for group in ("hyperparameters", "env_kwargs")
            if group in previous
            for key in set(previous[group]) | set(now[group])
            if previous[group].get(key) != now[group].get(key)
        }
    )
    # Runs logged before the hash was recorded: their hyperparameters are compared instead.
    if (recorded is not None and recorded != current) or (recorded is None and differing):
        shown = ", ".join(differing[:8]) + (", ..." if len(differing) > 8 else "") if differing else "unknown keys"
        raise RunMismatchError(
            f"{run_dir} was started with other hyperparameters or env settings than it would resume with now "
            f"(differing: {shown}; settings hash {recorded} then, {current} now), e.g. because the zoo config was "
            "edited since; its checkpoint would go on with the old ones. Give the new configuration its own --tag "
            f"(or --runs-dir), or delete {run_dir} to start this run again."
        )
    return recorded or current


def _run_one_locked(spec: RunSpec, options: argparse.Namespace, run_dir: Path) -> Path:
    """:func:`run_one`, once the run's lock is held."""
    import torch as th
    from rl_zoo3.exp_manager import ExperimentManager
    from rl_zoo3.utils import ALGOS
    from stable_baselines3.common.logger import configure
    from stable_baselines3.common.utils import set_random_seed

    from sb3_latent_barrier.resume import latest_checkpoint, load_checkpoint
    from sb3_latent_barrier.zoo import register_algorithms

    if options.threads > 0:
        th.set_num_threads(options.threads)
    eval_freq = options.eval_freq or max(spec.budget // 10, 1)
    described = {"spec": spec.to_dict(), "eval_freq": eval_freq, "eval_episodes": options.eval_episodes}
    previous = None
    if (run_dir / "run.json").exists():
        previous = json.loads((run_dir / "run.json").read_text())
        if {key: previous.get(key) for key in described} != json.loads(json.dumps(described, default=str)):
            raise RunMismatchError(
                f"{run_dir} holds a run with other settings ({previous['spec']}, eval every {previous.get('eval_freq')} "
                "steps): delete that folder, or give this run another --tag or --runs-dir."
            )
    if (run_dir / "done.json").exists():
        print(f"{run_dir} is finished; nothing to do.")
        return run_dir
    checkpoint = latest_checkpoint(run_dir / "checkpoints", name_prefix=CHECKPOINT_PREFIX)
    checkpointed = checkpointed_step(run_dir) if checkpoint is None else None
    if checkpointed is not None:
        raise CheckpointsMissingError(checkpoints_missing_message(run_dir, checkpointed))

    # Checkpoints hold the replay buffer (a GB from pixels) and rl_zoo3's own files: keep them out of git.
    (run_dir / "checkpoints").mkdir(exist_ok=True)
    (run_dir / "checkpoints" / ".gitignore").write_text("*\n")
    register_algorithms()
    hyperparams, env_kwargs = zoo_overrides(spec)
    config = zoo_config(spec)
    set_random_seed(spec.seed)  # as rl_zoo3.train does
    zoo_arguments = argparse.Namespace(**{key: str(value) for key, value in vars(options).items()})
    exp_manager = ExperimentManager(
        zoo_arguments,
        spec.algorithm,
        spec.env_id,
        str(run_dir / "checkpoints" / "zoo"),
        n_timesteps=spec.budget,
        eval_freq=-1,
        save_freq=-1,
        hyperparams=hyperparams,
        env_kwargs=env_kwargs,
        eval_env_kwargs=env_kwargs,
        seed=spec.seed,
        verbose=options.verbose,
        device=options.device,
        config=str(config),
    )
    # The settings this attempt would train with (setup_experiment reads them again, and prints them).
    with contextlib.redirect_stdout(io.StringIO()):
        effective = dict(exp_manager.read_hyperparameters()[1])
    current_hash = settings_hash(effective, env_kwargs, spec.env_id)
    recorded_hash = (
        check_resumed_settings(run_dir, previous, effective, env_kwargs, current_hash)
        if checkpoint is not None
        else current_hash
    )
    setup = exp_manager.setup_experiment()
    assert setup is not None, "setup_experiment returns None only when optimizing hyperparameters"
    model, saved_hyperparams = setup
    env = model.get_env()
    assert env is not None, "setup_experiment builds the model on its training env"
    # One env per evaluation episode, each seeded for it: the same layouts for every run of the seed at that step.
    eval_env = exp_manager.create_envs(options.eval_episodes, eval_env=True)

    resumed_state = None
    if checkpoint is not None:
        state_path = checkpoint.model_path.with_name(f"{CHECKPOINT_PREFIX}_state_{checkpoint.num_timesteps}_steps.json")
        if not state_path.exists():
            raise FileNotFoundError(
                f"{checkpoint.model_path} has no {state_path.name} beside it (the suite's training totals), so the run "
                f"cannot resume its logs: delete {run_dir} to start it again."
            )
        resumed_state = json.loads(state_path.read_text())
        model = load_checkpoint(ALGOS[spec.algorithm], checkpoint, env=env, device=options.device)
        assert model.num_timesteps == checkpoint.num_timesteps == resumed_state["num_timesteps"]
        # New episodes and noise from here on (the agent restores its saved generators over these).
        restart_seed = derived_seed(spec.seed, _RESUME_STREAM, checkpoint.num_timesteps)
        env.seed(restart_seed)
        set_random_seed(restart_seed)
        print(f"Resuming {run_dir} from {checkpoint.model_path.name}", flush=True)
    start_step = checkpoint.num_timesteps if checkpoint is not None else 0
    for log_name, columns in (("training_episodes.csv", TRAINING_COLUMNS), ("evaluations.csv", EVALUATION_COLUMNS)):
        CsvLog(run_dir / log_name, columns).truncate(start_step if checkpoint is not None else -1)

    write_json_atomically(
        run_dir / "run.json",
        {
            **described,
            "config": str(config.relative_to(ROOT)),
            "hyperparameters": dict(saved_hyperparams),
            "env_kwargs": env_kwargs,
            "env_id": spec.env_id,
            "settings_hash": recorded_hash,
        },
    )
    machine = machine_record(model.device, model_precision(model))
    with open(run_dir / "attempts.jsonl", "a") as file:
        started = datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")
        file.write(json.dumps({"started": started, "from_step": start_step, "machine": machine}) + "\n")

    clock = RunClock(float(resumed_state["wall_s"]) if resumed_state else 0.0)
    training_log = TrainingEpisodeLog(run_dir / "training_episodes.csv", resumed_state)
    evaluation = PeriodicEvaluation(run_dir / "evaluations.csv", eval_env, spec.seed, eval_freq, clock)
    checkpoints = ResumableCheckpoint(
        options.checkpoint_freq, run_dir / "checkpoints", training_log, clock, options.keep, resumed_state
    )
    callbacks: list[BaseCallback] = [training_log, evaluation, checkpoints]
    if options.exit_after_steps is not None:
        callbacks.append(ExitAfterSteps(options.exit_after_steps))
    model.set_logger(configure(str(run_dir / "sb3_logs" / f"from_step_{start_step}"), ["stdout", "csv"]))
    remaining = spec.budget - model.num_timesteps
    if remaining > 0:
        model.learn(remaining, callback=callbacks, reset_num_timesteps=checkpoint is None)
    if evaluation.last_timestep() != model.num_timesteps:
        evaluation.evaluate(model)
    wall_s = clock()

    model.save(run_dir / "final_model.zip")
    if spec.algorithm == "latent_barrier" and spec.obs_type != "state":
        import matplotlib.image

        matplotlib.image.imsave(
            run_dir / "reconstruction.png", reconstruction_frames(model, exp_manager.create_envs(1, eval_env=True), spec.seed)
        )
    done = {
        "env_steps": int(model.num_timesteps),
        "action_repeat": action_repeat(dict(saved_hyperparams)),
        "total_cost": training_log.total_cost,
        "training_episodes": training_log.episodes,
        "wall_s": wall_s,
        "machine": machine,
        "finished": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
    }
    write_json_atomically(run_dir / "done.json", done)
    if not options.keep_checkpoints:
        shutil.rmtree(run_dir / "checkpoints", ignore_errors=True)
    # Safe while held: a process that opened the old file and locks it later finds done.json and does nothing.
    (run_dir / LOCK_NAME).unlink(missing_ok=True)
    env.close()
    eval_env.close()
    print(f"Finished {run_dir}: {done['env_steps']} steps in {wall_s:.0f} s", flush=True)
    return run_dir


# --------------------------------------------------------------------------------------------------- the CLI


def _add_run_options(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--preset", default=None, help=f"named sizes over the zoo config: {', '.join(PRESETS)}")
    parser.add_argument(
        "--hyperparams",
        nargs="+",
        default=[],
        metavar="[ALGO:]KEY=VALUE",
        help="hyperparameters over the config and preset (ALGO: restricts one to that algorithm)",
    )
    parser.add_argument(
        "--env-kwargs", nargs="+", default=[], metavar="KEY=VALUE", help="env keyword arguments over the config's"
    )
    parser.add_argument("--tag", default=None, help="label suffix, to keep runs with other overrides apart")
    parser.add_argument("--runs-dir", type=Path, default=RUNS, help="where the runs' folders go")
    parser.add_argument(
        "--eval-freq", type=int, default=None, help="evaluate every this many env steps (default: budget / 10)"
    )
    parser.add_argument("--eval-episodes", type=int, default=10, help="episodes per evaluation, one per evaluation env")
    parser.add_argument("--checkpoint-freq", type=int, default=5_000, help="checkpoint every this many env steps")
    parser.add_argument("--keep", type=int, default=2, help="checkpoints kept per run")
    parser.add_argument("--keep-checkpoints", action="store_true", help="keep the checkpoints of finished runs")
    parser.add_argument("--threads", type=int, default=0, help="torch threads per run (0: torch's default); 1 on a shared CPU")
    parser.add_argument("--device", default="auto", help="torch device (auto: cuda when there is one)")
    parser.add_argument("--verbose", type=int, default=1, help="SB3 / rl_zoo3 verbosity of the runs")


def _check_frequencies(parser: argparse.ArgumentParser, options: argparse.Namespace) -> None:
    for name in ("eval_freq", "eval_episodes", "checkpoint_freq", "keep", "jobs"):
        if getattr(options, name, None) is not None and getattr(options, name) < 1:
            parser.error(f"--{name.replace('_', '-')} must be at least 1, got {getattr(options, name)}.")
    if options.threads < 0:
        parser.error(f"--threads must be 0 (torch's default) or a number of threads, got {options.threads}.")


def results_dir_for(runs_dir: Path) -> Path:
    """
    :param runs_dir: a grid's runs folder
    :return: where its aggregate goes when ``--results-dir`` is not given: :data:`RESULTS` for :data:`RUNS`, the
        runs folder itself for any other, since an aggregate holds the runs of its runs folder only
    """
    return RESULTS if runs_dir.resolve() == RUNS.resolve() else runs_dir


def run_one_main(argv: Sequence[str]) -> None:
    """
    ``run-one``: one run in this process.

    :param argv: the arguments after ``run-one``
    """
    parser = argparse.ArgumentParser(prog="safety_suite.py run-one", description="Train (or resume) one run of the suite.")
    parser.add_argument("--task", required=True, help="task name (PointGoal1) or env id")
    parser.add_argument("--algorithm", required=True, help="ALGO[:MODE][@OBS]; latent_barrier needs its MODE")
    parser.add_argument("--seed", type=int, required=True)
    parser.add_argument("--budget", type=int, required=True, help="env steps")
    parser.add_argument(
        "--exit-after-steps",
        type=int,
        default=None,
        help="exit abruptly, as if killed, once this many env steps are done (to check resuming)",
    )
    _add_run_options(parser)
    options = parser.parse_args(argv)
    _check_frequencies(parser, options)
    try:
        algorithm, mode, _ = parse_algorithm_spec(options.algorithm)
        if algorithm == "latent_barrier" and mode is None:
            raise ValueError(f"run-one --algorithm {options.algorithm}: give the safety mode, e.g. latent_barrier:barrier.")
        (spec,) = build_grid(
            [options.task],
            [options.algorithm],
            [],
            [options.seed],
            [options.budget],
            options.preset,
            options.hyperparams,
            options.env_kwargs,
            options.tag,
        )
    except ValueError as error:
        parser.error(str(error))
    try:
        run_one(spec, options)
    except RunLockedError as error:
        print(f"{RUNNING_ELSEWHERE}: {error}", file=sys.stderr, flush=True)
        raise SystemExit(RUNNING_ELSEWHERE_STATUS) from None
    except (RunMismatchError, CheckpointsMissingError) as error:
        raise SystemExit(f"error: {error}") from None


def main(argv: Sequence[str] | None = None) -> None:
    """
    The grid (and its aggregation), ``--aggregate-only``, or ``run-one``.

    :param argv: the arguments after the program name (``sys.argv[1:]`` when None)
    """
    arguments = list(sys.argv[1:] if argv is None else argv)
    if arguments[:1] == ["run-one"]:
        run_one_main(arguments[1:])
        return
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0].strip(),
        epilog="run-one --help: one run.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--tasks", nargs="+", default=["PointGoal1"], help="task names (PointGoal1) or env ids")
    parser.add_argument(
        "--algorithms",
        nargs="+",
        default=list(ALGORITHM_NAMES),
        metavar="ALGO[:MODE][@OBS]",
        help=f"zoo names ({', '.join(ALGORITHM_NAMES)}), maybe with latent_barrier's mode and an obs type",
    )
    parser.add_argument("--safety-modes", nargs="+", default=list(SAFETY_MODES), help="latent_barrier's modes")
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    parser.add_argument("--budgets", nargs="+", type=int, default=[100_000], help="env steps per run")
    parser.add_argument("--jobs", type=int, default=1, help="runs at a time")
    parser.add_argument(
        "--results-dir",
        type=Path,
        default=None,
        help=f"where <Task>.json and the figures go (default: {RESULTS} for the default --runs-dir, else the --runs-dir "
        "itself, so that a grid run elsewhere does not rewrite the committed results from its own runs only)",
    )
    parser.add_argument(
        "--aggregate-only",
        action="store_true",
        help="rewrite <Task>.json (whole) and the figures from the run folders under --runs-dir only, the source of "
        "truth (committed under benchmarks/results/safety_suite): runs logged elsewhere drop out",
    )
    parser.add_argument("--list", action="store_true", help="print the grid's runs and their state, run nothing")
    _add_run_options(parser)
    options = parser.parse_args(arguments)
    _check_frequencies(parser, options)
    if options.results_dir is None:
        options.results_dir = results_dir_for(options.runs_dir)
    if options.aggregate_only:
        from safety_suite_results import aggregate

        tasks = options.tasks if "--tasks" in arguments else None
        try:
            written = aggregate(options.runs_dir, options.results_dir, tasks)
        except ValueError as error:
            parser.error(str(error))
        if not written:
            print(f"No logged runs under {options.runs_dir}.")
        return
    try:
        specs = build_grid(
            options.tasks,
            options.algorithms,
            options.safety_modes,
            options.seeds,
            options.budgets,
            options.preset,
            options.hyperparams,
            options.env_kwargs,
            options.tag,
        )
    except ValueError as error:
        parser.error(str(error))
    if options.list:
        for spec in specs:
            status = run_status(spec.run_dir(options.runs_dir))
            print(f"{spec.task:13} {spec.label:40} seed {spec.seed:<3} {spec.budget:>9} steps  {status}")
        return
    failed = run_grid(specs, options)
    aggregate_command = aggregate_only_command(options.runs_dir, options.results_dir, sorted({spec.task for spec in specs}))
    problems = []
    if failed:
        problems.append(
            f"{len(failed)} run(s) failed: " + ", ".join(f"{spec.task} {spec.label} seed {spec.seed}" for spec in failed)
        )
    if subprocess.run(aggregate_command).returncode != 0:
        problems.append(f"The aggregation failed; rerun it once fixed: {' '.join(aggregate_command)}")
    if problems:
        raise SystemExit(". ".join(problems))


if __name__ == "__main__":
    main()
