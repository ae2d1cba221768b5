"""
rl_zoo3 entry point for the package's algorithms::

    python -m sb3_latent_barrier.zoo train --algo latent_barrier --env SafetyBullet/PointGoal1-v0
    python -m sb3_latent_barrier.zoo train --algo cpo --env SafetyBullet/CarGoal1-v0 -n 100000 --eval-freq 20000
    python -m sb3_latent_barrier.zoo train --algo latent_barrier --env SafetyBullet/PointGoal1-v0 \\
        -optimize --n-trials 20 --storage sqlite:///study.db --study-name pg1   # several machines, one study
    python -m sb3_latent_barrier.zoo enjoy --algo ppo_lagrangian --env SafetyBullet/PointGoal1-v0 -f logs --no-render

It registers ``latent_barrier``, ``ppo_lagrangian``, ``trpo_lagrangian`` and ``cpo`` with rl_zoo3
(rl_zoo3 has no plugin hook: they are added to its ``ALGOS`` table, and their hyperparameter
samplers to ``hyperparams_opt.HYPERPARAMS_SAMPLER`` / ``HYPERPARAMS_CONVERTER``), imports
``envs_bullet`` (through the package), and hands over to rl_zoo3's own script, so every rl_zoo3
flag works. Two additions:

- ``train`` without ``-conf`` / ``--conf-file`` reads ``zoo_configs/<algo>.yml`` when that file
  exists and knows the algorithm or the env (the tuned entries of the ``SafetyBullet/*-v0`` tasks).
- rl_zoo3's evaluation callback (``--eval-freq``) becomes
  :class:`~sb3_latent_barrier.safety.SafetyEvalCallback`, so evaluations also log
  ``eval/mean_cost`` and write the episode costs to ``evaluations.npz``.

``-optimize`` maximises rl_zoo3's objective, the mean evaluation reward; the cost is logged but is
not part of it.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import optuna
import yaml
from stable_baselines3.common.base_class import BaseAlgorithm

from sb3_latent_barrier.agent import LatentBarrierAgent
from sb3_latent_barrier.baselines import CPO, PPOLagrangian, TRPOLagrangian
from sb3_latent_barrier.safety import SafetyEvalCallback

#: The algorithms this module registers, by their rl_zoo3 name.
ALGORITHMS: dict[str, type[BaseAlgorithm]] = {
    "latent_barrier": LatentBarrierAgent,
    "ppo_lagrangian": PPOLagrangian,
    "trpo_lagrangian": TRPOLagrangian,
    "cpo": CPO,
}

#: Where the package's rl_zoo3 configs live (``zoo_configs/`` beside the package).
CONFIG_FOLDER = Path(__file__).resolve().parent.parent / "zoo_configs"

#: rl_zoo3's modules that hold an ``ALGOS`` table.
_ZOO_MODULES = ("rl_zoo3.utils", "rl_zoo3", "rl_zoo3.exp_manager", "rl_zoo3.train", "rl_zoo3.enjoy")


def convert_latent_barrier_params(sampled_params: dict[str, Any]) -> dict[str, Any]:
    """
    Turn the raw values of :func:`sample_latent_barrier_params` (an Optuna trial's ``params``) into
    :class:`~sb3_latent_barrier.LatentBarrierAgent` arguments; rl_zoo3 uses it to load a trial (``--trial-id``).

    :param sampled_params: the trial's values, by their Optuna names
    :return: constructor keyword arguments
    """
    params = dict(sampled_params)
    behavior_learning_rate = params.pop("behavior_learning_rate")
    decrease_coef = params.pop("barrier_decrease_coef")
    one_minus_gamma = params.pop("one_minus_gamma")
    return {
        **params,
        "gamma": 1.0 - one_minus_gamma,
        "actor_learning_rate": behavior_learning_rate,
        "critic_learning_rate": behavior_learning_rate,
        "barrier_coefs": [1.0, decrease_coef, 1.0],
    }


def sample_latent_barrier_params(trial: optuna.Trial, n_actions: int, n_envs: int, additional_args: dict) -> dict[str, Any]:
    """
    Optuna sampler of :class:`~sb3_latent_barrier.LatentBarrierAgent` hyperparameters for ``-optimize``
    (rl_zoo3's sampler signature). Ranges span the values of the paper's code, Dreamer and LAMBDA;
    network sizes, buffer and schedule stay those of the config.

    :param trial: the Optuna trial
    :param n_actions: action dimension (unused)
    :param n_envs: number of envs (unused)
    :param additional_args: rl_zoo3's extra arguments (unused)
    :return: constructor keyword arguments
    """
    sampled = {
        # World model: 1e-5 (the paper's code) .. 6e-4 (Dreamer).
        "learning_rate": trial.suggest_float("learning_rate", 1e-5, 1e-3, log=True),
        # Actor + barrier and critics: 8e-5 in the paper's code.
        "behavior_learning_rate": trial.suggest_float("behavior_learning_rate", 1e-5, 1e-3, log=True),
        "imagination_horizon": trial.suggest_categorical("imagination_horizon", [10, 15, 30]),
        "gradient_steps": trial.suggest_categorical("gradient_steps", [10, 20, 50]),
        "exploration_noise": trial.suggest_categorical("exploration_noise", [0.0, 0.1, 0.3]),
        "free_nats": trial.suggest_categorical("free_nats", [1.0, 3.0]),
        "one_minus_gamma": trial.suggest_float("one_minus_gamma", 1e-3, 3e-2, log=True),
        # Barrier (eq. l_barrier): eta, alpha and the decrease term's weight (the paper's code: 0.01, 0.02, 1).
        "barrier_margin": trial.suggest_float("barrier_margin", 1e-3, 1e-1, log=True),
        "barrier_alpha": trial.suggest_float("barrier_alpha", 1e-3, 2e-1, log=True),
        "barrier_decrease_coef": trial.suggest_float("barrier_decrease_coef", 0.1, 10.0, log=True),
        # Unsafe steps are rare: Safe-SLAC, LAMBDA and SafeDreamer weight them x10 - x100.
        "cost_pos_weight": trial.suggest_float("cost_pos_weight", 1.0, 100.0, log=True),
    }
    hyperparams = convert_latent_barrier_params(sampled)
    trial.set_user_attr("gamma", hyperparams["gamma"])
    return hyperparams


def register_algorithms() -> None:
    """
    Add :data:`ALGORITHMS` to rl_zoo3's ``ALGOS`` tables, their samplers and converters to
    ``rl_zoo3.hyperparams_opt``, and make rl_zoo3's evaluation callback the cost-aware one. Idempotent.
    """
    import rl_zoo3.exp_manager
    import rl_zoo3.hyperparams_opt as hyperparams_opt

    for module_name in _ZOO_MODULES:
        try:
            module = importlib.import_module(module_name)
        except ImportError:
            # rl_zoo3.enjoy needs the hub client (``requests``): train works without it.
            continue
        module.ALGOS.update(ALGORITHMS)
    hyperparams_opt.HYPERPARAMS_SAMPLER.update(
        {
            "latent_barrier": sample_latent_barrier_params,
            "ppo_lagrangian": hyperparams_opt.sample_ppo_params,
            "trpo_lagrangian": hyperparams_opt.sample_trpo_params,
            "cpo": hyperparams_opt.sample_trpo_params,
        }
    )
    hyperparams_opt.HYPERPARAMS_CONVERTER.update(
        {
            "latent_barrier": convert_latent_barrier_params,
            "ppo_lagrangian": hyperparams_opt.convert_onpolicy_params,
            "trpo_lagrangian": hyperparams_opt.convert_onpolicy_params,
            "cpo": hyperparams_opt.convert_onpolicy_params,
        }
    )
    rl_zoo3.exp_manager.EvalCallback = SafetyEvalCallback  # type: ignore[misc]


def _config_knows(config: Path, env_id: str | None) -> bool:
    if env_id is None:
        return False
    with open(config) as file:
        entries = yaml.safe_load(file) or {}
    return env_id in entries


def with_default_config(arguments: Sequence[str]) -> list[str]:
    """
    ``train`` arguments with ``--conf-file zoo_configs/<algo>.yml`` added when no config is given and that file
    exists and has the algorithm (one of :data:`ALGORITHMS`) or an entry for the env.

    :param arguments: rl_zoo3 ``train`` arguments (without the script name)
    :return: the arguments, maybe with ``--conf-file``
    """
    parser = argparse.ArgumentParser(add_help=False, allow_abbrev=False)
    parser.add_argument("--algo", default="ppo")
    parser.add_argument("--env", default=None)
    parser.add_argument("-conf", "--conf-file", default=None)
    known, _ = parser.parse_known_args(list(arguments))
    config = CONFIG_FOLDER / f"{known.algo}.yml"
    if known.conf_file is not None or not config.is_file():
        return list(arguments)
    if known.algo not in ALGORITHMS and not _config_knows(config, known.env):
        return list(arguments)
    return [*arguments, "--conf-file", str(config)]


#: rl_zoo3's scripts: module and function.
SCRIPTS = {
    "train": ("rl_zoo3.train", "train"),
    "enjoy": ("rl_zoo3.enjoy", "enjoy"),
    "plot_train": ("rl_zoo3.plots", "plot_train"),
    "plot_from_file": ("rl_zoo3.plots", "plot_from_file"),
    "all_plots": ("rl_zoo3.plots", "all_plots"),
}


def main(argv: Sequence[str] | None = None) -> None:
    """
    ``python -m sb3_latent_barrier.zoo SCRIPT [rl_zoo3 arguments]``, SCRIPT one of rl_zoo3's (``train``,
    ``enjoy``, ``plot_train``, ``plot_from_file``, ``all_plots``).

    :param argv: the arguments after the program name (``sys.argv[1:]`` when None)
    :raises SystemExit: without a known script name, or when rl_zoo3's script cannot be imported
    """
    arguments = list(sys.argv[1:] if argv is None else argv)
    if not arguments or arguments[0] in ("-h", "--help"):
        print(__doc__)
        raise SystemExit(0 if arguments else 2)
    script, *script_arguments = arguments
    if script not in SCRIPTS:
        raise SystemExit(f"Unknown script {script!r}: choose one of {', '.join(SCRIPTS)}.")
    register_algorithms()
    if script == "train":
        script_arguments = with_default_config(script_arguments)
    module_name, function_name = SCRIPTS[script]
    try:
        script_function = getattr(importlib.import_module(module_name), function_name)
    except ImportError as error:
        raise SystemExit(f"rl_zoo3's {script} cannot be imported ({error}); install the missing package.") from error
    saved_argv = sys.argv
    sys.argv = [f"python -m sb3_latent_barrier.zoo {script}", *script_arguments]
    try:
        script_function()
    finally:
        sys.argv = saved_argv


if __name__ == "__main__":
    main()
