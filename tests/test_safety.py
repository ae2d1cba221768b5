import csv
import json
import warnings
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3 import PPO
from stable_baselines3.common.env_util import is_wrapped
from stable_baselines3.common.logger import Logger, configure
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv

from sb3_latent_barrier.safety import CostMonitor, CostTracker, SafeEvaluation, SafetyEvalCallback, evaluate_safe_policy


class ScheduleEnv(gym.Env):
    """
    Episodes of ``episode_length`` steps; observation ``[steps since reset, episode_length]``;
    reward 0.5 per step; ``info["cost"]`` is 1.0 on even step numbers (1-based), else 0.0.
    So an episode of 3 steps has reward 1.5 and cost 1; one of 5 steps, reward 2.5 and cost 2.
    """

    observation_space = spaces.Box(-np.inf, np.inf, shape=(2,), dtype=np.float32)
    action_space = spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32)

    def __init__(self, episode_length: int = 3, provide_cost: bool = True):
        self.episode_length = episode_length
        self.provide_cost = provide_cost
        self.steps = 0

    def _observation(self) -> np.ndarray:
        return np.array([self.steps, self.episode_length], dtype=np.float32)

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        self.steps = 0
        return self._observation(), {}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        self.steps += 1
        info = {"cost": float(self.steps % 2 == 0)} if self.provide_cost else {}
        return self._observation(), 0.5, self.steps == self.episode_length, False, info


class StepCountingModel:
    """A recurrent-style predictor whose state counts the steps since each env's episode start;
    it fails unless ``evaluate_safe_policy`` passes the state back and flags every episode start."""

    def __init__(self) -> None:
        self.calls = 0

    def predict(
        self,
        observation: np.ndarray,
        state: np.ndarray | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, np.ndarray]:
        assert deterministic
        assert episode_start is not None
        n_envs = observation.shape[0]
        if state is None:
            assert episode_start.all(), "state may only be None at the start of every episode"
            state = np.zeros(n_envs, dtype=int)
        state = np.where(episode_start, 0, state)
        np.testing.assert_array_equal(observation[:, 0], state)
        self.calls += 1
        return np.zeros((n_envs, 1), dtype=np.float32), state + 1


def make_vec_env_of(episode_lengths: list[int], wrapper: type[Monitor] | None, provide_cost: bool = True) -> DummyVecEnv:
    def make(episode_length: int):
        def thunk() -> gym.Env:
            env: gym.Env = ScheduleEnv(episode_length, provide_cost=provide_cost)
            return wrapper(env) if wrapper is not None else env

        return thunk

    return DummyVecEnv([make(episode_length) for episode_length in episode_lengths])


# ---------------------------------------------------------------- CostTracker


def test_cost_tracker_arithmetic() -> None:
    tracker = CostTracker()
    assert tracker.cost_regret == 0.0
    assert np.isnan(tracker.ep_cost_mean)
    tracker.update([{"cost": 1.0}, {"cost": 0.0}], np.array([False, False]))
    tracker.update([{"cost": 0.5}, {"cost": 2.0}], np.array([True, False]))
    tracker.update([{"cost": 1.0}, {"cost": 1.0}], np.array([False, True]))
    assert tracker.n_envs == 2
    assert tracker.total_steps == 6
    assert tracker.total_cost == pytest.approx(5.5)
    assert tracker.cost_regret == pytest.approx(5.5 / 6)
    assert list(tracker.episode_costs) == [1.5, 3.0]
    assert tracker.ep_cost_mean == pytest.approx(2.25)
    np.testing.assert_allclose(tracker.running_costs, [1.0, 0.0])


def test_cost_tracker_keeps_the_last_episodes() -> None:
    tracker = CostTracker(n_envs=1, max_episodes=2)
    for cost in [1.0, 2.0, 4.0]:
        tracker.update([{"cost": cost}], np.array([True]))
    assert list(tracker.episode_costs) == [2.0, 4.0]
    assert tracker.ep_cost_mean == pytest.approx(3.0)
    assert tracker.cost_regret == pytest.approx(7.0 / 3)


def test_cost_tracker_warns_once_on_missing_cost() -> None:
    tracker = CostTracker(n_envs=2)
    with pytest.warns(UserWarning, match="no info\\['cost'\\]") as record:
        tracker.update([{}, {"cost": 1.0}], np.array([False, False]))
        tracker.update([{}, {}], np.array([True, True]))
    assert len([warning for warning in record if "info['cost']" in str(warning.message)]) == 1
    assert list(tracker.episode_costs) == [0.0, 1.0]
    assert tracker.total_steps == 4


@pytest.mark.parametrize("bad_cost", [np.nan, np.inf, -np.inf])
def test_cost_tracker_refuses_non_finite_cost(bad_cost: float) -> None:
    tracker = CostTracker(n_envs=2)
    with pytest.raises(ValueError, match="env index 1"):
        tracker.update([{"cost": 0.0}, {"cost": bad_cost}], np.array([False, False]))
    with pytest.raises(ValueError, match="tracks 2 envs"):
        tracker.update([{"cost": 0.0}], np.array([False]))


def test_cost_tracker_state_dict_round_trip(tmp_path: Path) -> None:
    tracker = CostTracker(n_envs=2, max_episodes=3)
    tracker.update([{"cost": 1.0}, {"cost": 0.0}], np.array([True, False]))
    tracker.update([{"cost": 1.0}, {"cost": 1.0}], np.array([False, False]))
    path = tmp_path / "tracker.pt"
    th.save(tracker.state_dict(), path)
    restored = CostTracker()
    restored.load_state_dict(th.load(path, weights_only=True))
    assert restored.state_dict() == tracker.state_dict()
    assert restored.episode_costs.maxlen == 3
    # Both go on identically, the running episode costs included.
    for each in (tracker, restored):
        each.update([{"cost": 0.0}, {"cost": 2.0}], np.array([True, True]))
    assert list(restored.episode_costs) == list(tracker.episode_costs) == [1.0, 1.0, 3.0]
    assert restored.cost_regret == tracker.cost_regret == pytest.approx(5.0 / 6)


def test_cost_tracker_records_to_logger() -> None:
    logger = Logger(folder=None, output_formats=[])
    tracker = CostTracker(n_envs=1)
    tracker.update([{"cost": 1.0}], np.array([False]))
    tracker.record(logger)
    assert "rollout/ep_cost_mean" not in logger.name_to_value
    assert logger.name_to_value["safety/cost_regret"] == pytest.approx(1.0)
    tracker.update([{"cost": 0.0}], np.array([True]))
    tracker.record(logger)
    assert logger.name_to_value["rollout/ep_cost_mean"] == pytest.approx(1.0)
    assert logger.name_to_value["safety/cost_regret"] == pytest.approx(0.5)


# ---------------------------------------------------------------- CostMonitor


def test_cost_monitor_adds_episode_cost_and_csv_column(tmp_path: Path) -> None:
    env = CostMonitor(ScheduleEnv(episode_length=3), filename=str(tmp_path / "run"), info_keywords=("cost",))
    assert is_wrapped(env, Monitor)
    episode_infos = []
    for episode in range(2):
        env.reset(seed=episode)
        terminated = False
        while not terminated:
            _, _, terminated, _, info = env.step(np.zeros(1, dtype=np.float32))
        episode_infos.append(info["episode"])
    env.close()
    for episode_info in episode_infos:
        assert episode_info["r"] == pytest.approx(1.5)
        assert episode_info["l"] == 3
        # Summed over the episode (steps 1, 2, 3 cost 0, 1, 0), unlike the last step's "cost".
        assert episode_info["c"] == pytest.approx(1.0)
        assert episode_info["cost"] == 0.0
    assert env.get_episode_costs() == [1.0, 1.0]
    assert env.get_episode_rewards() == [1.5, 1.5]

    lines = (tmp_path / "run.monitor.csv").read_text().splitlines()
    assert json.loads(lines[0][1:])["env_id"] == "None"
    rows = list(csv.DictReader(lines[1:]))
    assert list(rows[0].keys()) == ["r", "l", "t", "c", "cost"]
    assert [float(row["c"]) for row in rows] == [1.0, 1.0]
    assert [float(row["cost"]) for row in rows] == [0.0, 0.0]


# ---------------------------------------------------------------- evaluate_safe_policy


@pytest.mark.parametrize("wrapper", [None, Monitor, CostMonitor])
@pytest.mark.parametrize(
    ("episode_lengths", "n_eval_episodes", "expected_lengths", "expected_calls"),
    # With two envs the targets are 1 and 2 episodes: 10 steps until the second env is done.
    [([3], 2, [3, 3], 6), ([3, 5], 3, [3, 5, 5], 10)],
)
def test_evaluate_safe_policy_known_costs(
    wrapper: type[Monitor] | None,
    episode_lengths: list[int],
    n_eval_episodes: int,
    expected_lengths: list[int],
    expected_calls: int,
) -> None:
    env = make_vec_env_of(episode_lengths, wrapper)
    model = StepCountingModel()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        evaluation = evaluate_safe_policy(model, env, n_eval_episodes=n_eval_episodes, deterministic=True)
    monitor_warnings = [warning for warning in caught if "Monitor" in str(warning.message)]
    assert len(monitor_warnings) == (1 if wrapper is None else 0)
    assert isinstance(evaluation, SafeEvaluation)
    assert evaluation.episode_lengths == expected_lengths
    assert evaluation.episode_rewards == pytest.approx([0.5 * length for length in expected_lengths])
    assert evaluation.episode_costs == pytest.approx([length // 2 for length in expected_lengths])
    assert evaluation.mean_cost == pytest.approx(np.mean([length // 2 for length in expected_lengths]))
    assert evaluation.mean_reward == pytest.approx(np.mean([0.5 * length for length in expected_lengths]))
    assert model.calls == expected_calls


def test_evaluate_safe_policy_from_a_gym_env_and_without_cost() -> None:
    evaluation = evaluate_safe_policy(StepCountingModel(), Monitor(ScheduleEnv(episode_length=4)), n_eval_episodes=2)
    assert evaluation.episode_costs == [2.0, 2.0]
    with pytest.warns(UserWarning, match="no info\\['cost'\\]"):
        evaluation = evaluate_safe_policy(
            StepCountingModel(), make_vec_env_of([4], Monitor, provide_cost=False), n_eval_episodes=1
        )
    assert evaluation.episode_costs == [0.0]
    assert evaluation.episode_rewards == [2.0]


def test_safe_evaluation_statistics() -> None:
    evaluation = SafeEvaluation(episode_rewards=[1.0, 3.0], episode_costs=[0.0, 4.0], episode_lengths=[2, 2])
    assert evaluation.mean_reward == 2.0
    assert evaluation.mean_cost == 2.0
    assert evaluation.std_cost == 2.0
    assert np.isnan(SafeEvaluation([], [], []).mean_cost)


# ---------------------------------------------------------------- SafetyEvalCallback


def test_safety_eval_callback_logs_cost(tmp_path: Path) -> None:
    env = make_vec_env_of([3], CostMonitor)
    eval_env = make_vec_env_of([5], CostMonitor)
    model = PPO("MlpPolicy", env, n_steps=8, batch_size=8, n_epochs=1, policy_kwargs={"net_arch": [8]}, device="cpu", seed=0)
    model.set_logger(configure(str(tmp_path), ["csv"]))
    callback = SafetyEvalCallback(
        eval_env, n_eval_episodes=2, eval_freq=8, log_path=str(tmp_path), best_model_save_path=str(tmp_path), verbose=0
    )
    model.learn(total_timesteps=16, callback=callback)

    assert callback.evaluations_costs == [[2.0, 2.0], [2.0, 2.0]]
    assert callback.last_mean_cost == 2.0
    assert callback.last_mean_reward == pytest.approx(2.5)
    assert (tmp_path / "best_model.zip").exists()
    with np.load(tmp_path / "evaluations.npz") as log:
        np.testing.assert_array_equal(log["timesteps"], [8, 16])
        np.testing.assert_allclose(log["costs"], [[2.0, 2.0], [2.0, 2.0]])
        np.testing.assert_allclose(log["results"], [[2.5, 2.5], [2.5, 2.5]])
        np.testing.assert_array_equal(log["ep_lengths"], [[5, 5], [5, 5]])
    rows = list(csv.DictReader((tmp_path / "progress.csv").read_text().splitlines()))
    evaluated = [row for row in rows if row.get("eval/mean_cost")]
    assert len(evaluated) == 2
    assert all(float(row["eval/mean_cost"]) == 2.0 and float(row["eval/std_cost"]) == 0.0 for row in evaluated)
    assert all(float(row["eval/mean_ep_length"]) == 5.0 for row in evaluated)


def test_safety_eval_callback_without_log_path() -> None:
    model: Any = PPO("MlpPolicy", make_vec_env_of([3], None), n_steps=8, batch_size=8, n_epochs=1, device="cpu")
    model.set_logger(Logger(folder=None, output_formats=[]))
    callback = SafetyEvalCallback(make_vec_env_of([3], CostMonitor), n_eval_episodes=1, eval_freq=8, verbose=0)
    model.learn(total_timesteps=8, callback=callback)
    assert callback.evaluations_costs == []
    assert callback.last_mean_cost == 1.0
