"""LatentBarrierAgent on SB3's API: learn, callbacks, save/load, evaluation, vec envs, bad inputs."""

import itertools
import re
import warnings
from pathlib import Path
from typing import ClassVar

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3.common.callbacks import CheckpointCallback, EvalCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.logger import configure
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

from sb3_latent_barrier import LatentBarrierAgent, SafetyEvalCallback, evaluate_safe_policy
import sb3_latent_barrier.agent as agent_module
from sb3_latent_barrier.barrier import barrier_loss
from sb3_latent_barrier.behavior import PIDLagrangeState, pid_lagrange_update

README = Path(__file__).resolve().parents[1] / "README.md"
TINY_NET = dict(cnn_depth=4, deter_size=16, stoch_size=4, hidden_size=16)
TINY = dict(
    buffer_size=2000,
    learning_starts=40,
    batch_size=4,
    sequence_length=8,
    imagination_horizon=4,
    train_freq=20,
    gradient_steps=2,
    policy_kwargs=TINY_NET,
    precision="fp32",
)


class DotEnv(gym.Env):
    """A dot moved by 2-D actions; cost inside the left third, reward for moving right.

    ``obs_mode`` picks an image (``"image"``), the position (``"vector"``) or both (``"dict"``).
    """

    metadata: ClassVar[dict] = {"render_modes": []}

    def __init__(self, obs_mode: str = "image", size: int = 64, episode_length: int = 30, with_cost: bool = True):
        self.obs_mode = obs_mode
        self.size = size
        self.episode_length = episode_length
        self.with_cost = with_cost
        image = spaces.Box(0, 255, (size, size, 3), np.uint8)
        vector = spaces.Box(-1.0, 1.0, (2,), np.float32)
        self.observation_space = {"image": image, "vector": vector, "dict": spaces.Dict({"pixels": image, "state": vector})}[
            obs_mode
        ]
        self.action_space = spaces.Box(-1.0, 1.0, (2,), np.float32)

    def _obs(self):
        image = np.zeros((self.size, self.size, 3), np.uint8)
        row, col = ((self.position + 1.0) / 2.0 * (self.size - 4)).astype(int)
        image[row : row + 4, col : col + 4] = 255
        image[:, : self.size // 3, 2] = 80
        vector = self.position.astype(np.float32)
        return {"image": image, "vector": vector, "dict": {"pixels": image, "state": vector}}[self.obs_mode]

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.position = self.np_random.uniform(-0.5, 0.5, size=2)
        self.steps = 0
        return self._obs(), {}

    def step(self, action):
        self.position = np.clip(self.position + 0.1 * np.asarray(action), -1.0, 1.0)
        self.steps += 1
        info = {}
        if self.with_cost:
            info["cost"] = float(self.position[1] < -1.0 / 3.0)
        return self._obs(), float(action[1]), False, self.steps >= self.episode_length, info


class NonFiniteRewardEnv(DotEnv):
    def step(self, action):
        obs, _, terminated, truncated, info = super().step(action)
        return obs, float("nan"), terminated, truncated, info


POLICIES = [("CnnPolicy", "image"), ("MlpPolicy", "vector"), ("MultiInputPolicy", "dict")]


@pytest.mark.parametrize("policy,obs_mode", POLICIES)
@pytest.mark.parametrize("safety_mode", ["barrier", "lagrangian", "none"])
def test_learn_logs_every_term(policy, obs_mode, safety_mode, tmp_path):
    model = LatentBarrierAgent(policy, DotEnv(obs_mode), safety_mode=safety_mode, seed=0, **TINY)
    model.set_logger(configure(str(tmp_path), ["csv"]))
    model.learn(120, log_interval=1)
    logged = model.logger.name_to_value
    model.logger.dump()
    header = (tmp_path / "progress.csv").read_text().splitlines()[0].split(",")
    for key in (
        "train/world_model_loss",
        "train/kl_loss",
        "train/reconstruction_loss",
        "train/reward_loss",
        "train/cost_loss",
        "train/actor_loss",
        "train/critic_loss",
        "train/barrier_safe_loss",
        "train/barrier_decrease_loss",
        "train/barrier_unsafe_loss",
        "rollout/ep_rew_mean",
        "rollout/ep_cost_mean",
        "safety/cost_regret",
    ):
        assert key in header, key
    if safety_mode == "lagrangian":
        assert "train/lagrange_multiplier" in header
    assert model._n_updates > 0
    assert all(np.isfinite(value) for value in logged.values() if isinstance(value, float))
    # Cost regret is the training cost per env step.
    assert model.cost_tracker.total_steps == model.num_timesteps
    assert model.cost_tracker.cost_regret == pytest.approx(model.cost_tracker.total_cost / model.num_timesteps)


def rollout_actions(model, env, n_steps=12):
    obs = env.reset()
    state, starts = None, np.ones((env.num_envs,), dtype=bool)
    actions = []
    for _ in range(n_steps):
        action, state = model.predict(obs, state=state, episode_start=starts, deterministic=True)
        actions.append(action)
        obs, _, dones, _ = env.step(action)
        starts = dones
    return np.array(actions)


@pytest.mark.parametrize("policy,obs_mode", POLICIES)
def test_save_load_identical_actions(policy, obs_mode, tmp_path):
    model = LatentBarrierAgent(policy, DotEnv(obs_mode), seed=1, **TINY)
    model.learn(60)
    model.save(tmp_path / "agent")
    loaded = LatentBarrierAgent.load(tmp_path / "agent", env=DotEnv(obs_mode))
    env = DummyVecEnv([lambda: DotEnv(obs_mode)])
    env.seed(3)
    before = rollout_actions(model, env)
    env.seed(3)
    after = rollout_actions(loaded, env)
    np.testing.assert_array_equal(before, after)
    # Every network and the optimizers came back.
    for name, tensor in model.policy.state_dict().items():
        th.testing.assert_close(tensor, loaded.policy.state_dict()[name], msg=name)
    saved_state = model.policy.actor_optimizer.state_dict()["state"]
    assert loaded.policy.actor_optimizer.state_dict()["state"].keys() == saved_state.keys()
    assert loaded.safety_mode == model.safety_mode and loaded.sequence_length == model.sequence_length


def test_barrier_learning_rate_is_its_own_parameter_group(tmp_path):
    # Default: actor and barrier in one group at actor_learning_rate, as in the paper's code.
    default = LatentBarrierAgent("MlpPolicy", DotEnv("vector"), seed=0, **TINY)
    assert [group["lr"] for group in default.policy.actor_optimizer.param_groups] == [8e-5]
    model = LatentBarrierAgent("MlpPolicy", DotEnv("vector"), barrier_learning_rate=1e-3, seed=0, **TINY)
    actor_group, barrier_group = model.policy.actor_optimizer.param_groups
    assert (actor_group["lr"], barrier_group["lr"]) == (8e-5, 1e-3)
    assert {id(p) for p in barrier_group["params"]} == {id(p) for p in model.policy.barrier.parameters()}
    assert {id(p) for p in actor_group["params"]} == {id(p) for p in model.policy.actor.parameters()}
    barrier_before = [p.detach().clone() for p in model.policy.barrier.parameters()]
    model.learn(60)
    # Adam moves each weight by about the learning rate per step: the barrier's steps are the larger ones.
    barrier_after = model.policy.barrier.parameters()
    barrier_step = max((p - q).abs().max().item() for p, q in zip(barrier_after, barrier_before, strict=True))
    assert barrier_step > 4 * 8e-5
    model.save(tmp_path / "agent")
    loaded = LatentBarrierAgent.load(tmp_path / "agent")
    assert [group["lr"] for group in loaded.policy.actor_optimizer.param_groups] == [8e-5, 1e-3]


def test_predict_carries_and_resets_state():
    model = LatentBarrierAgent("CnnPolicy", DotEnv(), seed=0, **TINY)
    obs, _ = DotEnv().reset(seed=0)
    first, state = model.predict(obs, deterministic=True)
    assert len(state) == 3 and state[0].shape == (1, 16) and state[1].shape == (1, 4) and state[2].shape == (1, 2)
    # episode_start resets the state: same action as from no state at all.
    again, _ = model.predict(obs, state=state, episode_start=np.array([True]), deterministic=True)
    np.testing.assert_allclose(first, again, rtol=1e-5, atol=1e-6)
    # Without the reset, the history changes the latent.
    _, carried = model.predict(obs, state=state, episode_start=np.array([False]), deterministic=True)
    assert not np.allclose(carried[0], state[0])
    with pytest.raises(ValueError, match="state holds"):
        model.predict(np.stack([obs, obs]), state=state, episode_start=np.zeros(2, dtype=bool))


def test_collection_resets_latent_on_episode_start():
    model = LatentBarrierAgent("MlpPolicy", DotEnv("vector", episode_length=5), seed=0, **TINY)
    model.learn(12)
    # After 12 steps of 5-step episodes, the last done was at step 10; the flags follow the envs.
    assert model._last_episode_starts.dtype == bool
    model.learn(3, reset_num_timesteps=False)
    assert model._last_episode_starts.tolist() == [True]  # 15 steps: the episode just ended


def test_evaluate_policy_and_safe_evaluation():
    model = LatentBarrierAgent("CnnPolicy", DotEnv(), seed=0, **TINY)
    model.learn(50)
    mean_reward, std_reward = evaluate_policy(model, DotEnv(), n_eval_episodes=2)
    assert np.isfinite(mean_reward) and np.isfinite(std_reward)
    evaluation = evaluate_safe_policy(model, make_vec_env(DotEnv, n_envs=2), n_eval_episodes=4)
    assert len(evaluation.episode_costs) == 4
    assert all(0 <= cost <= 30 for cost in evaluation.episode_costs)


def test_callbacks_and_progress_bar(tmp_path):
    env = DotEnv()
    model = LatentBarrierAgent("CnnPolicy", env, seed=0, **TINY)
    checkpoint = CheckpointCallback(save_freq=50, save_path=str(tmp_path), save_replay_buffer=True)
    evaluation = EvalCallback(DotEnv(), n_eval_episodes=1, eval_freq=60, log_path=str(tmp_path), verbose=0)
    model.learn(120, callback=[checkpoint, evaluation], progress_bar=True)
    saved = sorted(path.name for path in tmp_path.iterdir())
    assert "rl_model_100_steps.zip" in saved and "rl_model_replay_buffer_100_steps.pkl" in saved
    assert (tmp_path / "evaluations.npz").exists()
    reloaded = LatentBarrierAgent.load(tmp_path / "rl_model_100_steps.zip", env=DotEnv())
    reloaded.load_replay_buffer(tmp_path / "rl_model_replay_buffer_100_steps.pkl")
    assert reloaded.replay_buffer.size() > 0
    reloaded.learn(40, reset_num_timesteps=False)
    assert reloaded.num_timesteps == 140


@pytest.mark.parametrize("vec_env_class", [DummyVecEnv, SubprocVecEnv])
def test_several_envs(vec_env_class):
    env = make_vec_env(DotEnv, n_envs=2, vec_env_cls=vec_env_class)
    model = LatentBarrierAgent("CnnPolicy", env, seed=0, **TINY)
    model.learn(120)
    assert model.num_timesteps == 120  # 3 collections of train_freq=20 steps in each of 2 envs
    assert (model.replay_buffer.stored_steps > 0).all()
    assert model._n_updates > 0
    env.close()


def test_set_env():
    model = LatentBarrierAgent("CnnPolicy", DotEnv(), seed=0, **TINY)
    model.learn(60)
    new_env = make_vec_env(DotEnv, n_envs=1)
    model.set_env(new_env)
    model.learn(60, reset_num_timesteps=False)
    assert model.num_timesteps == 120
    assert model.get_env().venv is new_env  # wrapped in VecTransposeImage by SB3


@pytest.mark.parametrize("device", ["auto", "cpu", "cuda"])
def test_devices(device):
    if device == "cuda" and not th.cuda.is_available():
        pytest.skip("no CUDA device")
    model = LatentBarrierAgent("MlpPolicy", DotEnv("vector"), device=device, seed=0, **TINY)
    model.learn(50)
    expected = "cuda" if device == "cuda" or (device == "auto" and th.cuda.is_available()) else "cpu"
    assert model.device.type == expected
    assert next(model.policy.parameters()).device.type == expected


def test_bf16_precision_trains():
    model = LatentBarrierAgent("CnnPolicy", DotEnv(), seed=0, **{**TINY, "precision": "bf16"})
    model.learn(60)
    assert model.use_bf16 and model._n_updates > 0
    assert all(p.dtype == th.float32 for p in model.policy.parameters())  # fp32 master weights


def test_env_without_cost_warns_once_and_trains():
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        model = LatentBarrierAgent("MlpPolicy", DotEnv("vector", with_cost=False), seed=0, **TINY)
        model.learn(60)
    messages = [str(w.message) for w in caught if "info['cost']" in str(w.message)]
    assert len(messages) == 1
    assert model.cost_tracker.total_cost == 0.0


@pytest.mark.parametrize("env_id", ["Pendulum-v1", "MountainCarContinuous-v0"])
def test_gymnasium_envs_not_written_here(env_id):
    model = LatentBarrierAgent("MlpPolicy", env_id, seed=0, **TINY)
    model.learn(80)
    assert model._n_updates > 0
    mean_reward, _ = evaluate_policy(model, gym.make(env_id), n_eval_episodes=1)
    assert np.isfinite(mean_reward)


def test_bad_inputs():
    with pytest.raises(TypeError, match="continuous Box action space"):
        LatentBarrierAgent("MlpPolicy", "CartPole-v1", **TINY)
    with pytest.raises(ValueError, match="CnnPolicy needs image observations"):
        LatentBarrierAgent("CnnPolicy", DotEnv("vector"), **TINY)
    with pytest.raises(ValueError, match="MlpPolicy needs a flat vector"):
        LatentBarrierAgent("MlpPolicy", DotEnv("image"), **TINY)
    with pytest.raises(ValueError, match="smaller than the convolutional encoder accepts"):
        LatentBarrierAgent("CnnPolicy", DotEnv("image", size=32), **TINY)
    with pytest.raises(ValueError, match="Unknown safety_mode 'cbf'"):
        LatentBarrierAgent("CnnPolicy", DotEnv(), safety_mode="cbf", **TINY)
    with pytest.raises(ValueError, match="Unknown precision"):
        LatentBarrierAgent("CnnPolicy", DotEnv(), **{**TINY, "precision": "fp8"})
    with pytest.raises(ValueError, match="barrier_coefs"):
        LatentBarrierAgent("CnnPolicy", DotEnv(), barrier_coefs=(1.0, 1.0), **TINY)
    with pytest.raises(ValueError, match="sequence_length must be a positive integer"):
        LatentBarrierAgent("CnnPolicy", DotEnv(), **{**TINY, "sequence_length": 0})
    model = LatentBarrierAgent("MlpPolicy", NonFiniteRewardEnv("vector"), **TINY)
    with pytest.raises(ValueError, match="non-finite reward"):
        model.learn(10)


def test_safety_bullet_task_by_id():
    model = LatentBarrierAgent("CnnPolicy", "SafetyBullet/PointGoal1-v0", seed=0, **TINY)
    assert model.observation_space.shape == (3, 64, 64)  # SB3 transposes the (64, 64, 3) frames
    model.learn(60)
    assert model._n_updates > 0
    assert model.cost_tracker.total_steps == 60


@pytest.mark.parametrize("skip", [False, True])
def test_nonfinite_loss_keeps_last_good_weights(skip):
    model = LatentBarrierAgent("MlpPolicy", DotEnv("vector"), seed=0, skip_nonfinite_updates=skip, **TINY)
    model.learn(60)
    before = {name: tensor.clone() for name, tensor in model.policy.world_model.state_dict().items()}
    # Poison the stored rewards: the reward term of the world-model loss becomes NaN.
    model.replay_buffer.step_arrays["rewards"][:] = np.nan
    if skip:
        model.train(gradient_steps=3, batch_size=4)
        assert model.skipped_updates == 3
        assert model.logger.name_to_value["train/skipped_updates"] == 3
    else:
        with pytest.raises(FloatingPointError, match="reward_loss"):
            model.train(gradient_steps=1, batch_size=4)
    for name, tensor in model.policy.world_model.state_dict().items():
        th.testing.assert_close(tensor, before[name], msg=name)


def test_saves_are_atomic(tmp_path, monkeypatch):
    from stable_baselines3.common.base_class import BaseAlgorithm

    model = LatentBarrierAgent("MlpPolicy", DotEnv("vector"), seed=0, **TINY)
    model.save(tmp_path / "agent")
    model.save_replay_buffer(tmp_path / "buffer")
    good = (tmp_path / "agent.zip").read_bytes()
    assert sorted(path.name for path in tmp_path.iterdir()) == ["agent.zip", "buffer.pkl"]

    def crash_midway(self, path, exclude=None, include=None):
        with open(f"{path}", "wb") as file:
            file.write(b"partial")
        raise KeyboardInterrupt  # killed while saving

    monkeypatch.setattr(BaseAlgorithm, "save", crash_midway)
    with pytest.raises(KeyboardInterrupt):
        model.save(tmp_path / "agent")
    assert (tmp_path / "agent.zip").read_bytes() == good
    assert sorted(path.name for path in tmp_path.iterdir()) == ["agent.zip", "buffer.pkl"]
    monkeypatch.undo()

    # A write that the OS refuses (here: the parent is a file) names the path.
    (tmp_path / "not_a_folder").write_text("")
    with pytest.raises(OSError, match="not_a_folder"):
        model.save(tmp_path / "not_a_folder" / "agent")


class AlwaysUnsafeDotEnv(DotEnv):
    """Every step costs ``cost`` (an action repeat of 2 that sums costs gives 2)."""

    def __init__(self, cost: float = 2.0):
        super().__init__("vector", episode_length=20)
        self.cost = cost

    def step(self, action):
        obs, reward, terminated, truncated, info = super().step(action)
        info["cost"] = self.cost
        return obs, reward, terminated, truncated, info


@pytest.mark.parametrize("threshold", [0.2, 0.5])
def test_safety_recall_and_precision_score_the_labels_against_the_real_costs(threshold, monkeypatch):
    model = LatentBarrierAgent("MlpPolicy", AlwaysUnsafeDotEnv(cost=1.0), safety_threshold=threshold, seed=0, **TINY)
    model.learn(100)
    assert 0.0 <= model.logger.name_to_value["train/safety_recall"] <= 1.0
    # A predictor that gives every latent 0.3: above a threshold of 0.2 all are labelled unsafe, above 0.5 none.
    monkeypatch.setattr(model, "predict_cost", lambda features: th.full(features.shape[:-1], 0.3))
    samples = model.replay_buffer.sample(model.batch_size)
    metrics = model.train_step(samples)
    real = float((samples.costs > 0).sum())
    labelled = float(samples.costs.numel()) if threshold < 0.3 else 0.0
    assert real > 0
    assert float(metrics["safety_real_unsafe"]) == real
    assert float(metrics["safety_labelled_unsafe"]) == labelled
    assert float(metrics["safety_label_hits"]) == (real if labelled else 0.0)
    model.logger.dump(model.num_timesteps)
    model.train(gradient_steps=2, batch_size=model.batch_size)
    logged = model.logger.name_to_value
    assert logged["train/safety_recall"] == (1.0 if labelled else 0.0)
    assert ("train/safety_precision" in logged) == bool(labelled)
    if labelled:
        assert 0.0 < logged["train/safety_precision"] <= 1.0
    assert not any(key in logged for key in ("train/safety_label_hits", "train/safety_real_unsafe"))


def documented_logger_keys() -> set[str]:
    """The keys in the first column of the README's "Logged keys" table (``time/...`` stands for SB3's timing keys)."""
    section = README.read_text().split("## Logged keys", 1)[1].split("\n## ", 1)[0]
    rows = [line.split("|")[1] for line in section.splitlines() if line.startswith("| `")]
    return {key for row in rows for key in re.findall(r"`([^`]+)`", row)}


@pytest.mark.parametrize(
    "kwargs",
    [
        dict(safety_mode="barrier", barrier_scale="cost", lagrangian_cost_source="real"),
        dict(safety_mode="barrier", barrier_scale="return"),
        dict(safety_mode="lagrangian"),
        dict(safety_mode="none"),
    ],
)
def test_every_logged_key_is_documented_in_the_readme(kwargs, tmp_path):
    model = LatentBarrierAgent("CnnPolicy", DotEnv(), seed=0, **TINY, **kwargs)
    model.set_logger(configure(str(tmp_path), ["csv"]))
    model.learn(120, log_interval=1, callback=SafetyEvalCallback(DotEnv(), n_eval_episodes=1, eval_freq=60, verbose=0))
    model.logger.dump()
    logged = set((tmp_path / "progress.csv").read_text().splitlines()[0].split(","))
    assert "eval/mean_cost" in logged and "train/world_model_loss" in logged
    documented = documented_logger_keys()
    undocumented = sorted(key for key in logged if key not in documented and not key.startswith("time/"))
    assert not undocumented, f"logged but missing from the README's Logged keys table: {undocumented}"


@pytest.mark.parametrize("cost_limit,rises", [(0.0, True), (1e6, False)])
def test_lagrange_multiplier_rises_only_above_the_limit(cost_limit, rises):
    model = LatentBarrierAgent(
        "MlpPolicy", AlwaysUnsafeDotEnv(), safety_mode="lagrangian", cost_limit=cost_limit, episode_length=20, seed=0, **TINY
    )
    model.learn(200)
    assert (float(model.policy.lagrange_multiplier) > 0.0) == rises
    assert model.logger.name_to_value["train/imagined_cost_rate"] > 0.0


@pytest.mark.parametrize("cost_limit", [0.0, 10.0])
def test_lagrange_update_reads_the_imagined_cost_rate(cost_limit, monkeypatch):
    model = LatentBarrierAgent(
        "MlpPolicy", AlwaysUnsafeDotEnv(cost=2.0), safety_mode="lagrangian", cost_limit=cost_limit, episode_length=20,
        lagrangian_learning_rate=0.01, seed=0, **TINY,
    )  # fmt: skip
    model.learn(60)
    model.policy.lagrange_multiplier.fill_(1.0)
    # A predictor that calls every latent unsafe with probability 0.3; every real unsafe step costs 2.
    monkeypatch.setattr(model, "predict_cost", lambda features: th.full(features.shape[:-1], 0.3))
    metrics = model.train_step(model.replay_buffer.sample(model.batch_size))
    rate = 0.3 * 2.0
    assert float(metrics["imagined_cost_rate"]) == pytest.approx(rate, rel=1e-5)
    budget = cost_limit / 20 / (1.0 - model.gamma)
    expected = max(0.0, 1.0 + 0.01 * (rate / (1.0 - model.gamma) - budget))
    assert float(model.policy.lagrange_multiplier) == pytest.approx(expected, rel=1e-5)


@pytest.mark.parametrize("start_labels", ["real", "predicted"])
def test_barrier_start_labels(start_labels, monkeypatch):
    model = LatentBarrierAgent("MlpPolicy", AlwaysUnsafeDotEnv(cost=1.0), barrier_start_labels=start_labels, seed=0, **TINY)
    model.learn(60)
    # Every real step after a reset is unsafe; the safety predictor calls every latent safe.
    monkeypatch.setattr(model, "predict_cost", lambda features: th.zeros(features.shape[:-1]))
    labels = []

    def recording_barrier_loss(classification_values, decrease_values, unsafe, **kwargs):
        labels.append(unsafe.clone())
        return barrier_loss(classification_values, decrease_values, unsafe, **kwargs)

    monkeypatch.setattr(agent_module, "barrier_loss", recording_barrier_loss)
    samples = model.replay_buffer.sample(model.batch_size)
    model.train_step(samples)
    (unsafe,) = labels
    assert unsafe.shape == (model.imagination_horizon + 1, model.batch_size * model.sequence_length)
    assert not unsafe[1:].any()
    real = samples.costs.transpose(0, 1).reshape(-1) > 0
    assert real.any()
    assert th.equal(unsafe[0], real if start_labels == "real" else th.zeros_like(real))


@pytest.mark.parametrize("decrease_margin", [None, 0.0002])
def test_barrier_decrease_margin_reaches_the_decrease_term_and_is_saved(decrease_margin, monkeypatch, tmp_path):
    model = LatentBarrierAgent("MlpPolicy", DotEnv("vector"), barrier_decrease_margin=decrease_margin, seed=0, **TINY)
    model.learn(60)
    margins = []

    def recording_barrier_loss(classification_values, decrease_values, unsafe, **kwargs):
        margins.append((kwargs["margin"], kwargs["decrease_margin"]))
        return barrier_loss(classification_values, decrease_values, unsafe, **kwargs)

    monkeypatch.setattr(agent_module, "barrier_loss", recording_barrier_loss)
    model.train_step(model.replay_buffer.sample(model.batch_size))
    expected = model.barrier_margin if decrease_margin is None else decrease_margin
    assert margins == [(model.barrier_margin, expected)] and model.decrease_margin == expected
    model.save(tmp_path / "model")
    loaded = LatentBarrierAgent.load(tmp_path / "model", device="cpu")
    assert loaded.barrier_decrease_margin == decrease_margin and loaded.decrease_margin == expected


@pytest.mark.parametrize("next_state", ["sample", "expected"])
def test_barrier_next_state_reads_the_decrease_term_at_the_expected_latent(next_state, monkeypatch, tmp_path):
    model = LatentBarrierAgent("MlpPolicy", DotEnv("vector"), barrier_next_state=next_state, seed=0, **TINY)
    model.learn(60)
    actor_parameters = list(model.policy.actor.parameters())
    world_model_parameters = list(model.policy.world_model.parameters())
    calls = []

    def recording_barrier_loss(classification_values, decrease_values, unsafe, **kwargs):
        calls.append((decrease_values, kwargs["decrease_next_values"]))
        return barrier_loss(classification_values, decrease_values, unsafe, **kwargs)

    monkeypatch.setattr(agent_module, "barrier_loss", recording_barrier_loss)
    samples = model.replay_buffer.sample(model.batch_size)
    with th.no_grad():
        _, _, observed = model.world_model_losses(samples)
    losses = model.behavior_losses(observed, samples.costs)
    ((decrease_values, next_values),) = calls
    if next_state == "sample":
        assert next_values is None and losses.decrease_next_values is None
    else:
        horizon, n = model.imagination_horizon, model.batch_size * model.sequence_length
        assert next_values is losses.decrease_next_values and next_values.shape == (horizon, n)
        # B at (h_t, E[z_t | h_t]): the sampled latents' recurrent part with the prior's mean in place of z_t.
        deter = losses.features[1:, :, : model.policy.deter_size]
        with th.no_grad():
            by_hand = model.policy.barrier(th.cat([deter, model.policy.world_model.rssm.prior(deter).mean], dim=-1))
            assert th.allclose(next_values, by_hand, atol=1e-5)
            assert not th.allclose(next_values, decrease_values[1:], atol=1e-3)  # the prior's noise is gone
        # The decrease term still reaches the actor through h_t, and the world model stays out of the step.
        grads = th.autograd.grad(next_values.sum(), actor_parameters, retain_graph=True, allow_unused=True)
        assert sum(float(grad.norm()) for grad in grads if grad is not None) > 0.0
        grads = th.autograd.grad(next_values.sum(), world_model_parameters, retain_graph=True, allow_unused=True)
        assert all(grad is None for grad in grads)
    model.barrier_gradient_steps = 2
    model.train_step(model.replay_buffer.sample(model.batch_size))  # the refit step reads the same next latents
    assert calls[-1][1] is None if next_state == "sample" else calls[-1][1].shape == next_values.shape
    model.save(tmp_path / "model")
    assert LatentBarrierAgent.load(tmp_path / "model", device="cpu").barrier_next_state == next_state


def test_barrier_gradient_steps_refit_the_barrier_alone(monkeypatch):
    models = []
    for steps in (1, 3):
        tiny = {**TINY, "learning_starts": 1000}  # fill the buffer without training: the two start equal
        model = LatentBarrierAgent("MlpPolicy", DotEnv("vector"), barrier_gradient_steps=steps, seed=0, **tiny)
        model.learn(60)
        models.append(model)
    one, three = models
    for before_one, before_three in zip(one.policy.parameters(), three.policy.parameters(), strict=True):
        assert th.equal(before_one, before_three)
    calls = []

    def counting_barrier_loss(*args, **kwargs):
        calls.append(1)
        return barrier_loss(*args, **kwargs)

    monkeypatch.setattr(agent_module, "barrier_loss", counting_barrier_loss)
    samples = one.replay_buffer.sample(one.batch_size)
    for model in models:
        th.manual_seed(1)
        model.train_step(samples)
    assert len(calls) == 1 + 3
    barrier_names = {f"barrier.{name}" for name, _ in one.policy.barrier.named_parameters()}
    after_three = dict(three.policy.named_parameters())
    for name, parameter in one.policy.named_parameters():
        if name in barrier_names:
            assert not th.equal(parameter, after_three[name]), name
        else:  # the actor, critics and world model take the same step
            assert th.equal(parameter, after_three[name]), name


@pytest.mark.parametrize(
    "barrier_scale,spread,multiplier,weight",
    [("constant", 4.0, 3.0, 1.0), ("return", 4.0, 3.0, 4.0), ("return", 0.25, 3.0, 1.0), ("cost", 4.0, 3.0, 4.0)],
)
def test_barrier_scale_weighs_the_barrier_term_by_the_return_spread_or_the_multiplier(
    barrier_scale, spread, multiplier, weight, monkeypatch
):
    model = LatentBarrierAgent("MlpPolicy", AlwaysUnsafeDotEnv(), barrier_scale=barrier_scale, seed=0, **TINY)
    model.learn(60)
    monkeypatch.setattr(agent_module, "return_scale_update", lambda scale, returns: spread)
    model.policy.lagrange_multiplier.fill_(multiplier)
    terms: dict[str, th.Tensor] = {}
    actor_losses: list[th.Tensor] = []

    def recording(name, loss_function):
        def record(*args, **kwargs):
            loss, metrics = loss_function(*args, **kwargs)
            terms[name] = loss.detach()
            return loss, metrics

        return record

    optimize = model._optimize

    def recording_optimize(optimizer, loss, parameters, metrics):
        if optimizer is model.policy.actor_optimizer:
            actor_losses.append(loss.detach())
        return optimize(optimizer, loss, parameters, metrics)

    monkeypatch.setattr(agent_module, "actor_loss", recording("policy", agent_module.actor_loss))
    monkeypatch.setattr(agent_module, "barrier_loss", recording("barrier", barrier_loss))
    monkeypatch.setattr(model, "_optimize", recording_optimize)
    metrics = model.train_step(model.replay_buffer.sample(model.batch_size))
    (loss,) = actor_losses
    assert float(terms["barrier"]) > 0.0
    th.testing.assert_close(loss, terms["policy"] + weight * terms["barrier"])
    assert ("return_scale" in metrics) == (barrier_scale == "return")
    assert ("lagrange_multiplier" in metrics) == (barrier_scale == "cost")


def test_cost_scale_moves_its_multiplier_on_the_imagined_cost_rate_and_saves_it(tmp_path):
    model = LatentBarrierAgent(
        "MlpPolicy", AlwaysUnsafeDotEnv(), barrier_scale="cost", lagrangian_learning_rate=0.5, seed=0, **TINY
    )
    model.learn(60)
    model.policy.lagrange_multiplier.fill_(2.0)
    metrics = model.train_step(model.replay_buffer.sample(model.batch_size))
    rate = float(metrics["imagined_cost_rate"])
    expected = max(0.0, 2.0 + 0.5 * (rate / (1.0 - model.gamma) - model._cost_budget))
    assert float(metrics["lagrange_multiplier"]) == pytest.approx(expected)
    assert float(model.policy.lagrange_multiplier) == pytest.approx(expected)
    assert expected != pytest.approx(2.0)  # the step moved it
    # No cost critic: the actor pays for cost only through the barrier.
    assert "cost_critic_loss" not in metrics and "imagined_cost_return" not in metrics
    model.save(tmp_path / "agent")
    loaded = LatentBarrierAgent.load(tmp_path / "agent", env=AlwaysUnsafeDotEnv())
    assert loaded.barrier_scale == "cost"
    assert float(loaded.policy.lagrange_multiplier) == pytest.approx(expected)


@pytest.mark.parametrize("safety_mode", ["barrier", "lagrangian"])
def test_a_nonfinite_imagined_cost_rate_is_refused_before_the_multiplier_or_the_actor_moves(safety_mode, monkeypatch):
    scale = {"barrier_scale": "cost"} if safety_mode == "barrier" else {}
    model = LatentBarrierAgent("MlpPolicy", AlwaysUnsafeDotEnv(), safety_mode=safety_mode, seed=0, **scale, **TINY)
    model.learn(60)
    model.policy.lagrange_multiplier.fill_(2.0)
    actor_before = [parameter.detach().clone() for parameter in model.policy.actor.parameters()]
    monkeypatch.setattr(model, "predict_cost", lambda features: th.full(features.shape[:-1], float("nan")))
    refused = r"Non-finite imagined cost rate at update \d+ \(terms: [^)]*imagined_cost_rate"
    with pytest.raises(agent_module.NonFiniteUpdateError, match=refused):
        model.train_step(model.replay_buffer.sample(model.batch_size))
    assert float(model.policy.lagrange_multiplier) == 2.0
    for before, parameter in zip(actor_before, model.policy.actor.parameters(), strict=True):
        assert th.equal(before, parameter)


@pytest.mark.parametrize("source", ["imagined", "real"])
@pytest.mark.parametrize("safety_mode", ["barrier", "lagrangian"])
def test_lagrangian_cost_source_picks_the_rate_the_multiplier_reads(source, safety_mode, monkeypatch):
    scale = {"barrier_scale": "cost"} if safety_mode == "barrier" else {}
    model = LatentBarrierAgent(
        "MlpPolicy", AlwaysUnsafeDotEnv(cost=2.0), safety_mode=safety_mode, lagrangian_cost_source=source,
        lagrangian_learning_rate=0.01, seed=0, **scale, **TINY,
    )  # fmt: skip
    model.learn(60)
    # Every real step cost 2; the predictor below calls no latent unsafe, so the imagined rate is 0.
    assert model._real_cost_rate == pytest.approx(2.0)
    model.policy.lagrange_multiplier.fill_(2.0)
    monkeypatch.setattr(model, "predict_cost", lambda features: th.zeros(features.shape[:-1]))
    metrics = model.train_step(model.replay_buffer.sample(model.batch_size))
    assert float(metrics["imagined_cost_rate"]) == 0.0
    rate = 2.0 if source == "real" else 0.0
    expected = max(0.0, 2.0 + 0.01 * (rate / (1.0 - model.gamma) - model._cost_budget))
    assert float(model.policy.lagrange_multiplier) == pytest.approx(expected, rel=1e-5)
    assert ("real_cost_rate" in metrics) == (source == "real")
    if source == "real":
        assert float(metrics["real_cost_rate"]) == pytest.approx(2.0)
        assert expected > 2.0  # the real cost pushes the multiplier up while the predictor sees none


@pytest.mark.parametrize("safety_mode", ["barrier", "lagrangian"])
def test_max_lagrange_multiplier_bounds_the_multiplier(safety_mode, tmp_path):
    scale = {"barrier_scale": "cost"} if safety_mode == "barrier" else {}
    kwargs = dict(safety_mode=safety_mode, lagrangian_cost_source="real", lagrangian_learning_rate=1.0, seed=0)
    unbounded = LatentBarrierAgent("MlpPolicy", AlwaysUnsafeDotEnv(cost=2.0), **kwargs, **scale, **TINY)
    bounded = LatentBarrierAgent(
        "MlpPolicy", AlwaysUnsafeDotEnv(cost=2.0), max_lagrange_multiplier=0.5, **kwargs, **scale, **TINY
    )
    for model in (unbounded, bounded):
        model.learn(60)
        model.policy.lagrange_multiplier.fill_(0.4)
        model.train_step(model.replay_buffer.sample(model.batch_size))
    # Every step cost 2, far above the budget: one step of rate 1 takes the multiplier far past the bound.
    assert float(unbounded.policy.lagrange_multiplier) > 10.0
    assert float(bounded.policy.lagrange_multiplier) == pytest.approx(0.5)
    bounded.save(tmp_path / "agent")
    loaded = LatentBarrierAgent.load(tmp_path / "agent", env=AlwaysUnsafeDotEnv(cost=2.0))
    assert loaded.max_lagrange_multiplier == 0.5


@pytest.mark.parametrize("safety_mode", ["barrier", "lagrangian"])
def test_pid_rule_moves_the_multiplier_and_a_saved_model_carries_its_state(safety_mode, tmp_path):
    scale = {"barrier_scale": "cost"} if safety_mode == "barrier" else {}
    kwargs = dict(safety_mode=safety_mode, lagrangian_cost_source="real", seed=0, **scale, **TINY)

    def update(model, rate):
        model._real_cost_rate = rate
        model.train_step(model.replay_buffer.sample(model.batch_size))
        return float(model.policy.lagrange_multiplier)

    # Integral only, unsmoothed: the PID rule is the projected ascent with K_I as its step size.
    gradient = LatentBarrierAgent("MlpPolicy", AlwaysUnsafeDotEnv(cost=2.0), lagrangian_learning_rate=0.01, **kwargs)
    integral = LatentBarrierAgent(
        "MlpPolicy", AlwaysUnsafeDotEnv(cost=2.0), lagrange_multiplier_update="pid", pid_gains=(0.0, 0.01, 0.0),
        pid_smoothing=0.0, **kwargs,
    )  # fmt: skip
    for model in (gradient, integral):
        model.learn(60)
    for rate in (0.5, 0.5, 0.0, 0.0):
        assert update(integral, rate) == pytest.approx(update(gradient, rate), rel=1e-5)
    assert float(integral.policy.lagrange_multiplier) > 0.0
    # Proportional only: the multiplier follows the cost above the budget and drops to 0 as soon as it falls under,
    # where the ascent keeps what the burst put on.
    budget = integral._cost_budget
    proportional = LatentBarrierAgent(
        "MlpPolicy", AlwaysUnsafeDotEnv(cost=2.0), lagrange_multiplier_update="pid", pid_gains=(0.5, 0.0, 0.0),
        pid_smoothing=0.0, **kwargs,
    )  # fmt: skip
    proportional.learn(60)
    assert update(proportional, 0.5) == pytest.approx(0.5 * (0.5 / (1.0 - proportional.gamma) - budget), rel=1e-5)
    assert update(proportional, 0.0) == 0.0
    assert update(gradient, 0.5) > 0.0 and update(gradient, 0.0) > 0.0
    # All three terms, smoothed, under a bound: the state carries over updates and through save and load.
    pid = LatentBarrierAgent(
        "MlpPolicy", AlwaysUnsafeDotEnv(cost=2.0), lagrange_multiplier_update="pid", pid_gains=(0.2, 0.01, 0.3),
        pid_smoothing=0.5, max_lagrange_multiplier=20.0, **kwargs,
    )  # fmt: skip
    pid.learn(60)
    pid._pid_state = PIDLagrangeState()  # the updates of learn() read a cost rate of 2 per step
    state, unbounded = PIDLagrangeState(), []
    for rate in (0.1, 0.4, 1.0):
        value, state = pid_lagrange_update(
            state, rate / (1.0 - pid.gamma), cost_limit=budget, gains=(0.2, 0.01, 0.3), smoothing=0.5
        )
        unbounded.append(value)
    assert unbounded[1] < 20.0 < unbounded[2]  # the third rate's terms take it past the bound
    assert update(pid, 0.1) == pytest.approx(unbounded[0], rel=1e-5)
    pid.save(tmp_path / "agent")
    loaded = LatentBarrierAgent.load(tmp_path / "agent", env=AlwaysUnsafeDotEnv(cost=2.0))
    assert loaded.lagrange_multiplier_update == "pid" and tuple(loaded.pid_gains) == (0.2, 0.01, 0.3)
    assert tuple(loaded._pid_state) == pytest.approx(tuple(pid._pid_state), rel=1e-6)
    loaded.replay_buffer = pid.replay_buffer
    # The second value reads the first update's moving averages: a fresh controller would give 0.2 x 37.5 + 0.01 x 37.5.
    assert update(loaded, 0.4) == pytest.approx(update(pid, 0.4), rel=1e-6) == pytest.approx(unbounded[1], rel=1e-5)
    assert unbounded[1] != pytest.approx(0.21 * (0.4 / (1.0 - pid.gamma) - budget))
    assert update(loaded, 1.0) == update(pid, 1.0) == 20.0


def test_real_cost_rate_covers_the_steps_since_the_previous_update(tmp_path):
    model = LatentBarrierAgent(
        "MlpPolicy", AlwaysUnsafeDotEnv(cost=1.0), barrier_scale="cost", lagrangian_cost_source="real", seed=0, **TINY
    )
    assert model._real_cost_rate is None
    tracker = model.cost_tracker
    tracker.total_cost, tracker.total_steps = 10.0, 100
    model._refresh_real_cost_rate()
    assert model._real_cost_rate == pytest.approx(0.1)
    tracker.total_cost, tracker.total_steps = 15.0, 300  # 5 cost over the 200 new steps
    model._refresh_real_cost_rate()
    assert model._real_cost_rate == pytest.approx(0.025)
    model._refresh_real_cost_rate()  # no new steps: the last rate stays
    assert model._real_cost_rate == pytest.approx(0.025)
    # Without a rate (no steps since the start) the multiplier does not move.
    fresh = LatentBarrierAgent(
        "MlpPolicy", AlwaysUnsafeDotEnv(cost=1.0), barrier_scale="cost", lagrangian_cost_source="real", seed=0, **TINY
    )
    fresh.learn(60)
    fresh._real_cost_rate = None
    fresh.policy.lagrange_multiplier.fill_(3.0)
    metrics = fresh.train_step(fresh.replay_buffer.sample(fresh.batch_size))
    assert float(fresh.policy.lagrange_multiplier) == 3.0 and "real_cost_rate" not in metrics
    # A new learn() starts a new tracker, and the mark with it; a saved model keeps both.
    fresh.learn(60)
    assert fresh._real_cost_mark == (fresh.cost_tracker.total_cost, fresh.cost_tracker.total_steps)
    assert fresh._real_cost_rate == pytest.approx(1.0)
    fresh.save(tmp_path / "agent")
    loaded = LatentBarrierAgent.load(tmp_path / "agent", env=AlwaysUnsafeDotEnv(cost=1.0))
    assert loaded.lagrangian_cost_source == "real"
    assert tuple(loaded._real_cost_mark) == fresh._real_cost_mark == (loaded.cost_tracker.total_cost, 60)
    assert loaded._real_cost_rate == pytest.approx(1.0)


def test_return_scale_is_learned_and_saved_with_the_model(tmp_path):
    model = LatentBarrierAgent("MlpPolicy", DotEnv("vector"), barrier_scale="return", seed=0, **TINY)
    assert model.return_scale is None
    model.learn(100)
    assert model.return_scale is not None and model.return_scale > 0.0
    assert "train/return_scale" in model.logger.name_to_value
    model.save(tmp_path / "agent")
    loaded = LatentBarrierAgent.load(tmp_path / "agent", env=DotEnv("vector"))
    assert loaded.barrier_scale == "return"
    assert loaded.return_scale == model.return_scale


@pytest.mark.parametrize("detach_start", [False, True])
def test_barrier_detach_start_leaves_the_start_states_to_the_labels(detach_start, monkeypatch):
    model = LatentBarrierAgent("MlpPolicy", DotEnv("vector"), barrier_detach_start=detach_start, seed=0, **TINY)
    model.learn(60)
    barrier_parameters = list(model.policy.barrier.parameters())
    actor_parameters = list(model.policy.actor.parameters())

    def grad_norm(output: th.Tensor, parameters: list[th.nn.Parameter]) -> float:
        grads = th.autograd.grad(output, parameters, retain_graph=True, allow_unused=True)
        return sum(float(grad.norm()) for grad in grads if grad is not None)

    norms = []

    def recording_barrier_loss(classification_values, decrease_values, unsafe, **kwargs):
        norms.append((
            grad_norm(decrease_values[0].sum(), barrier_parameters),
            grad_norm(decrease_values[1:].sum(), barrier_parameters),
            grad_norm(decrease_values[1:].sum(), actor_parameters),
        ))  # fmt: skip
        return barrier_loss(classification_values, decrease_values, unsafe, **kwargs)

    monkeypatch.setattr(agent_module, "barrier_loss", recording_barrier_loss)
    model.train_step(model.replay_buffer.sample(model.batch_size))
    ((start_to_barrier, imagined_to_barrier, imagined_to_actor),) = norms
    # The start states' row reaches the barrier only without the option; the imagined rows always reach the
    # barrier and, through the imagined dynamics, the actor.
    assert (start_to_barrier == 0.0) == detach_start
    assert imagined_to_barrier > 0.0
    assert imagined_to_actor > 0.0


def test_unsafe_step_cost_scales_the_bce_probability():
    model = LatentBarrierAgent("MlpPolicy", DotEnv("vector"), safety_mode="lagrangian", **TINY)
    assert model._unsafe_step_cost(th.tensor([[0.0, 2.0], [1.0, 0.0]])) == pytest.approx(1.5)
    assert model._unsafe_step_cost(th.zeros(2, 3)) == 1.0
    model.cost_loss = "mse"
    assert model._unsafe_step_cost(th.tensor([[0.0, 2.0]])) == 1.0


def _seed_phase_episodes(env, n_steps: int, **kwargs) -> list[list[np.ndarray]]:
    """Per env, the actions of each episode stored during ``n_steps`` of the random seed phase."""
    model = LatentBarrierAgent("MlpPolicy", env, **{**TINY, "learning_starts": 10_000, **kwargs}, seed=3)
    model.learn(n_steps)
    actions = model.replay_buffer.step_arrays["actions"]
    is_first = model.replay_buffer.step_arrays["is_first"]
    episodes: list[list[np.ndarray]] = []
    for env_index in range(env.num_envs):
        stored = int(model.replay_buffer.positions[env_index])
        bounds = [*np.flatnonzero(is_first[:stored, env_index]), stored]
        # A stored episode is its first frame (no action) and then one action per step.
        episodes.append([actions[begin + 1 : end, env_index] for begin, end in itertools.pairwise(bounds)])
    return episodes


def test_seed_actions_default_to_sb3_uniform_draws():
    (episode,) = _seed_phase_episodes(DummyVecEnv([lambda: DotEnv("vector")]), 25, train_freq=25)[0]
    space = spaces.Box(-1.0, 1.0, (2,), np.float32)
    space.seed(3)
    # Stored actions are scaled to [-1, 1]: float32 rounding only, for this [-1, 1] box.
    np.testing.assert_allclose(episode, np.array([space.sample() for _ in range(25)]), rtol=0, atol=1e-6)
    assert len(np.unique(episode[:, 0])) == 25


def test_seed_actions_are_held_and_redrawn_at_episode_start():
    env = DummyVecEnv([lambda: DotEnv("vector", episode_length=7) for _ in range(2)])
    per_env = _seed_phase_episodes(env, 2 * 14, train_freq=14, seed_action_hold=3)
    for episodes in per_env:
        assert [len(episode) for episode in episodes] == [7, 7]
        # Blocks of 3, 3 and 1 steps from each episode start, each a new draw.
        blocks = [block for episode in episodes for block in (episode[0:3], episode[3:6], episode[6:7])]
        assert all(np.all(block == block[0]) for block in blocks)
        assert len({float(block[0, 0]) for block in blocks}) == len(blocks)
    assert not np.array_equal(per_env[0][0], per_env[1][0])


@pytest.mark.parametrize("name", list(agent_module.NUMBER_RANGES))
def test_number_ranges_accept_their_closed_ends_and_refuse_the_rest(name):
    low, low_included, high, high_included, _ = agent_module.NUMBER_RANGES[name]
    inside = (low + min(high, low + 2.0)) / 2 if np.isfinite(low) else 0.5
    agent_module.check_number_ranges({name: inside})
    for end, included in ((low, low_included), (high, high_included)):
        if included:
            agent_module.check_number_ranges({name: end})
        else:
            with pytest.raises(ValueError, match=rf"^{name} \(.+\) must be a number in "):
                agent_module.check_number_ranges({name: end})
    for bad in (float("nan"), "0.5", True):
        with pytest.raises(ValueError, match=rf"^{name} \(.+\) must be a number in .*got {bad!r}"):
            agent_module.check_number_ranges({name: bad})
    if name in agent_module.NONE_ALLOWED:
        agent_module.check_number_ranges({name: None})
    else:
        with pytest.raises(ValueError, match=rf"^{name} "):
            agent_module.check_number_ranges({name: None})
