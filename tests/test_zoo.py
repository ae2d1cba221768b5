"""rl_zoo3 integration: registration, the config files, ``zoo train`` / ``enjoy`` end to end, the Optuna sampler."""

from __future__ import annotations

import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import optuna
import pytest
import torch as th
import yaml
from stable_baselines3 import PPO

import envs_bullet
from sb3_latent_barrier import LatentBarrierAgent, SafetyEvalCallback
from sb3_latent_barrier.baselines import CPO, PPOLagrangian, TRPOLagrangian
from sb3_latent_barrier.zoo import (
    ALGORITHMS,
    CONFIG_FOLDER,
    convert_latent_barrier_params,
    main,
    register_algorithms,
    sample_latent_barrier_params,
    with_default_config,
)

ENV_ID = "SafetyBullet/PointGoal1-v0"
#: The config's pixels, with 40-step episodes so that evaluations take a moment (given on the command line, these
#: replace the entry's env_kwargs for training and evaluation).
SHORT_EPISODES = ["--env-kwargs", "obs_type:'pixels'", "image_size:64", "max_episode_steps:40"]
CONFIG_FILES = ("latent_barrier", "ppo_lagrangian", "trpo_lagrangian", "cpo", "ppo")

TRUST_REGION_OVERRIDES = [
    "n_envs:2",
    "n_steps:64",
    "batch_size:128",
    "n_critic_updates:1",
    "cg_max_steps:2",
    "policy_kwargs:dict(net_arch=[])",
]
#: Hyperparameters that make each config's PointGoal1 entry run in seconds (everything else is the entry's own).
TINY_OVERRIDES = {
    "latent_barrier": [
        "learning_starts:64",
        "batch_size:2",
        "sequence_length:8",
        "imagination_horizon:3",
        "train_freq:64",
        "gradient_steps:1",
        "buffer_size:1000",
        "precision:'fp32'",
        "policy_kwargs:dict(cnn_depth=4,deter_size=16,stoch_size=4,hidden_size=16)",
    ],
    "ppo_lagrangian": ["n_envs:2", "n_steps:64", "batch_size:64", "n_epochs:1", "policy_kwargs:dict(net_arch=[])"],
    "trpo_lagrangian": TRUST_REGION_OVERRIDES,
    "cpo": TRUST_REGION_OVERRIDES,
    "ppo": ["n_envs:2", "n_steps:64", "batch_size:64", "n_epochs:1", "policy_kwargs:dict(net_arch=[])"],
}


@pytest.fixture(autouse=True, scope="module")
def one_torch_thread() -> Iterator[None]:
    threads = th.get_num_threads()
    th.set_num_threads(1)
    yield
    th.set_num_threads(threads)


def load_config(name: str) -> dict[str, Any]:
    with open(CONFIG_FOLDER / f"{name}.yml") as file:
        return yaml.safe_load(file)


def zoo_train(algo: str, folder: Path, steps: int, *extra: str) -> Path:
    """Run ``zoo train`` in this process on the config's PointGoal1 entry; return the run folder."""
    main(
        [
            "train", "--algo", algo, "--env", ENV_ID, "-n", str(steps), "-f", str(folder), "--seed", "0",
            "--eval-freq", "-1", "--verbose", "0", "-params", *TINY_OVERRIDES[algo], *extra,
        ]
    )  # fmt: skip
    runs = sorted((folder / algo).glob("SafetyBullet-PointGoal1-v0_*"))
    assert runs, f"no run folder under {folder / algo}"
    return runs[-1]


def test_registration() -> None:
    import rl_zoo3
    import rl_zoo3.enjoy
    import rl_zoo3.exp_manager
    import rl_zoo3.hyperparams_opt
    import rl_zoo3.train

    register_algorithms()
    for module in (rl_zoo3, rl_zoo3.train, rl_zoo3.exp_manager, rl_zoo3.enjoy):
        for name, algorithm in ALGORITHMS.items():
            assert module.ALGOS[name] is algorithm
    assert ALGORITHMS == {
        "latent_barrier": LatentBarrierAgent,
        "ppo_lagrangian": PPOLagrangian,
        "trpo_lagrangian": TRPOLagrangian,
        "cpo": CPO,
    }
    assert rl_zoo3.hyperparams_opt.HYPERPARAMS_SAMPLER["latent_barrier"] is sample_latent_barrier_params
    assert rl_zoo3.hyperparams_opt.HYPERPARAMS_CONVERTER["latent_barrier"] is convert_latent_barrier_params
    assert rl_zoo3.exp_manager.EvalCallback is SafetyEvalCallback


@pytest.mark.parametrize("name", CONFIG_FILES)
def test_config_files_cover_every_task(name: str) -> None:
    config = load_config(name)
    assert set(envs_bullet.TASK_IDS) <= set(config)
    for env_id in envs_bullet.TASK_IDS:
        entry = config[env_id]
        assert entry["n_timesteps"] == (2e6 if env_id == "SafetyBullet/DoggoGoal1-v0" else 1e6)
        assert entry["env_kwargs"]["obs_type"] == "pixels"
        assert entry["policy"] == "CnnPolicy"
        action_repeat = {"envs_bullet.wrappers.ActionRepeat": {"repeat": 2}}
        if name == "latent_barrier":
            assert entry["env_wrapper"] == [action_repeat, "sb3_latent_barrier.resume.ResetStateRecorder"]
            assert entry["episode_length"] == 500
        else:
            assert entry["env_wrapper"] == [action_repeat]
        if name != "ppo":
            assert entry["cost_limit"] == 25.0


def test_default_config_is_added_for_the_package_algorithms() -> None:
    arguments = with_default_config(["--algo", "cpo", "--env", ENV_ID])
    assert arguments[-2:] == ["--conf-file", str(CONFIG_FOLDER / "cpo.yml")]
    # rl_zoo3's own ppo entries stay rl_zoo3's for other envs; ours serve the SafetyBullet tasks.
    assert with_default_config(["--algo", "ppo", "--env", "CartPole-v1"]) == ["--algo", "ppo", "--env", "CartPole-v1"]
    assert with_default_config(["--algo=ppo", f"--env={ENV_ID}"])[-1] == str(CONFIG_FOLDER / "ppo.yml")
    given = ["--algo", "cpo", "-conf", "mine.yml"]
    assert with_default_config(given) == given


@pytest.mark.parametrize("algo", list(TINY_OVERRIDES))
def test_zoo_train_end_to_end(algo: str, tmp_path: Path) -> None:
    gym.make(ENV_ID, obs_type="state").close()  # the task must exist
    run = zoo_train(algo, tmp_path, 128)
    saved = run / "SafetyBullet-PointGoal1-v0.zip"
    assert saved.is_file()
    config = yaml.load((run / "SafetyBullet-PointGoal1-v0" / "config.yml").read_text(), Loader=yaml.UnsafeLoader)
    assert dict(config)["env_wrapper"][0] == {"envs_bullet.wrappers.ActionRepeat": {"repeat": 2}}
    model: Any = (PPO if algo == "ppo" else ALGORITHMS[algo]).load(saved)
    assert model.num_timesteps >= 128
    assert model.observation_space.shape == (3, 64, 64)  # pixels, channel-first after rl_zoo3's VecTransposeImage
    if algo != "ppo":
        assert model.cost_tracker.total_steps == model.num_timesteps
    monitor = (run / "0.monitor.csv").read_text().splitlines()
    assert monitor[0].startswith("#")


def test_zoo_enjoy_runs_recurrent_and_feed_forward_policies(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    for algo in ("latent_barrier", "ppo_lagrangian"):
        zoo_train(algo, tmp_path, 64)
        main(["enjoy", "--algo", algo, "--env", ENV_ID, "-f", str(tmp_path), "-n", "40", "--no-render", "--deterministic"])
    assert "Loading" in capsys.readouterr().out


def test_zoo_eval_logs_cost(tmp_path: Path) -> None:
    main(
        [
            "train", "--algo", "ppo_lagrangian", "--env", ENV_ID, "-n", "128", "-f", str(tmp_path / "eval"), "--seed", "0",
            "--eval-freq", "128", "--eval-episodes", "2", "--verbose", "0", *SHORT_EPISODES,
            "-params", *TINY_OVERRIDES["ppo_lagrangian"],
        ]
    )  # fmt: skip
    evaluations = np.load(next((tmp_path / "eval" / "ppo_lagrangian").glob("*_1")) / "evaluations.npz")
    assert evaluations["costs"].shape == (1, 2)
    # rl_zoo3 puts its Monitor under the env_wrapper: it counts simulator steps, not ActionRepeat steps.
    assert np.all(evaluations["ep_lengths"] == 40)


def test_latent_barrier_sampler_gives_valid_arguments() -> None:
    study = optuna.create_study(sampler=optuna.samplers.RandomSampler(seed=0))
    for _ in range(3):
        trial = study.ask()
        hyperparams = sample_latent_barrier_params(trial, n_actions=2, n_envs=1, additional_args={})
        assert convert_latent_barrier_params(trial.params) == hyperparams  # what rl_zoo3 loads with --trial-id
        assert 0.97 <= hyperparams["gamma"] < 1.0 and len(hyperparams["barrier_coefs"]) == 3
        env = gym.make(ENV_ID, obs_type="state")
        LatentBarrierAgent("MlpPolicy", env, policy_kwargs=dict(deter_size=8, stoch_size=4, hidden_size=8), **hyperparams)
        env.close()
        study.tell(trial, 0.0)


def test_zoo_optimize_with_shared_storage(tmp_path: Path) -> None:
    storage = f"sqlite:///{tmp_path / 'study.db'}"
    for _ in range(2):  # two workers sharing one study
        main(
            [
                "train", "--algo", "latent_barrier", "--env", ENV_ID, "-n", "32", "-f", str(tmp_path), "--seed", "0",
                "-optimize", "--n-trials", "1", "--n-evaluations", "1", "--eval-episodes", "1", "--storage", storage,
                "--study-name", "pg1", "--no-optim-plots", "--verbose", "0", *SHORT_EPISODES,
                "-params", *TINY_OVERRIDES["latent_barrier"], "learning_starts:1000",
            ]
        )  # fmt: skip
    study = optuna.load_study(study_name="pg1", storage=storage)
    assert len(study.trials) == 2
    assert "barrier_margin" in study.trials[0].params


@pytest.mark.slow
def test_module_entry_point(tmp_path: Path) -> None:
    command = [
        sys.executable, "-m", "sb3_latent_barrier.zoo", "train", "--algo", "cpo", "--env", ENV_ID, "-n", "128",
        "-f", str(tmp_path), "--eval-freq", "-1", "--num-threads", "1", "-params", *TINY_OVERRIDES["cpo"],
    ]  # fmt: skip
    result = subprocess.run(command, capture_output=True, text=True, timeout=600, check=False)
    assert result.returncode == 0, result.stderr[-3000:]
    assert list((tmp_path / "cpo").glob("*/SafetyBullet-PointGoal1-v0.zip"))
