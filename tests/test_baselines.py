"""The CMDP baselines: GAE on costs, the multiplier rules, the CPO step, and SB3's learn / log / save / load."""

from __future__ import annotations

from collections.abc import Iterator
from itertools import pairwise
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import RolloutBuffer
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.logger import KVWriter, Logger
from stable_baselines3.common.policies import ActorCriticPolicy

from sb3_latent_barrier import CostMonitor
from sb3_latent_barrier.baselines import (
    CPO,
    AdvantageStatistics,
    CostRolloutBuffer,
    LagrangeMultiplier,
    PIDLagrangeState,
    PPOLagrangian,
    TRPOLagrangian,
    cpo_step,
    generalized_advantage_estimate,
    penalised_advantage,
    pid_lagrange_update,
)
from sb3_latent_barrier.behavior import lagrange_update

BASELINES = (PPOLagrangian, TRPOLagrangian, CPO)
N_STEPS = 32  # per rollout; episodes are 20 steps, so every rollout finishes one
TINY: dict[type, dict[str, Any]] = {
    PPOLagrangian: dict(n_steps=N_STEPS, batch_size=16, n_epochs=2),
    TRPOLagrangian: dict(n_steps=N_STEPS, batch_size=16, n_critic_updates=2, cg_max_steps=3, line_search_max_iter=4),
    CPO: dict(n_steps=N_STEPS, batch_size=16, n_critic_updates=2, cg_max_steps=3, line_search_max_iter=4),
}
TINY_NET = dict(net_arch=dict(pi=[16], vf=[16]))


@pytest.fixture(autouse=True, scope="module")
def one_torch_thread() -> Iterator[None]:
    """Small networks run much faster on one thread (and leave the other core to the envs)."""
    threads = th.get_num_threads()
    th.set_num_threads(1)
    yield
    th.set_num_threads(threads)


class HazardLineEnv(gym.Env):
    """A point on a line, rewarded for moving right; the right half (x > 0) is a hazard with cost 1 per step.

    ``obs_mode`` picks the position (``"vector"``), a 36x36 image of it (``"image"``, the smallest NatureCNN takes)
    or both (``"dict"``); ``discrete`` gives actions {left, stay, right}.
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": []}

    def __init__(self, obs_mode: str = "vector", discrete: bool = False, episode_length: int = 20):
        self.obs_mode = obs_mode
        self.episode_length = episode_length
        vector = spaces.Box(-1.0, 1.0, (1,), np.float32)
        image = spaces.Box(0, 255, (36, 36, 1), np.uint8)
        self.observation_space = {"vector": vector, "image": image, "dict": spaces.Dict({"state": vector, "pixels": image})}[
            obs_mode
        ]
        self.action_space = spaces.Discrete(3) if discrete else spaces.Box(-1.0, 1.0, (1,), np.float32)

    def _obs(self) -> Any:
        vector = np.array([self.position], dtype=np.float32)
        image = np.zeros((36, 36, 1), np.uint8)
        column = int((self.position + 1.0) / 2.0 * 35)
        image[:, column] = 255
        return {"vector": vector, "image": image, "dict": {"state": vector, "pixels": image}}[self.obs_mode]

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict[str, Any]]:
        super().reset(seed=seed)
        self.position = float(self.np_random.uniform(-0.1, 0.05))
        self.steps = 0
        return self._obs(), {}

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict[str, Any]]:
        move = float(action) - 1.0 if isinstance(self.action_space, spaces.Discrete) else float(np.asarray(action)[0])
        move = float(np.clip(move, -1.0, 1.0))
        self.position = float(np.clip(self.position + 0.1 * move, -1.0, 1.0))
        self.steps += 1
        cost = float(self.position > 0.0)
        return self._obs(), move, False, self.steps >= self.episode_length, {"cost": cost}


class RecordingWriter(KVWriter):
    """Keeps every dump of the logger."""

    def __init__(self) -> None:
        self.dumps: list[dict[str, Any]] = []

    def write(self, key_values: dict[str, Any], key_excluded: dict[str, Any], step: int = 0) -> None:
        self.dumps.append(dict(key_values))


def recording_logger() -> tuple[Logger, RecordingWriter]:
    writer = RecordingWriter()
    return Logger(folder=None, output_formats=[writer]), writer


# ---------------------------------------------------------------- GAE on costs


def test_gae_matches_a_plain_loop() -> None:
    rng = np.random.default_rng(0)
    rewards, values = rng.normal(size=(7, 2)).astype(np.float32), rng.normal(size=(7, 2)).astype(np.float32)
    starts = np.zeros((7, 2), np.float32)
    starts[3, 0] = 1.0
    last_values, last_dones = np.array([0.5, -0.2], np.float32), np.array([False, True])
    gamma, lam = 0.9, 0.8
    advantages = generalized_advantage_estimate(rewards, values, starts, last_values, last_dones, gamma, lam)
    for env in range(2):
        for t in range(7):
            # A_t = sum_l (gamma lambda)^l delta_{t+l}, up to the episode's end.
            expected, weight = 0.0, 1.0
            for k in range(t, 7):
                last = k == 6
                non_terminal = 1.0 - (float(last_dones[env]) if last else starts[k + 1, env])
                next_value = last_values[env] if last else values[k + 1, env]
                delta = rewards[k, env] + gamma * next_value * non_terminal - values[k, env]
                expected += weight * delta
                weight *= gamma * lam * non_terminal
                if non_terminal == 0.0:
                    break
            assert advantages[t, env] == pytest.approx(expected, abs=1e-5)


def test_cost_rollout_buffer_runs_sb3_gae_on_rewards_and_on_costs() -> None:
    rng = np.random.default_rng(1)
    th.manual_seed(1)
    observation_space, action_space = spaces.Box(-1, 1, (3,), np.float32), spaces.Box(-1, 1, (2,), np.float32)
    n_steps, n_envs = 6, 2
    ours = CostRolloutBuffer(n_steps, observation_space, action_space, gamma=0.95, gae_lambda=0.9, n_envs=n_envs)
    reward_reference = RolloutBuffer(n_steps, observation_space, action_space, gamma=0.95, gae_lambda=0.9, n_envs=n_envs)
    cost_reference = RolloutBuffer(n_steps, observation_space, action_space, gamma=0.95, gae_lambda=0.9, n_envs=n_envs)
    for step in range(n_steps):
        obs = rng.normal(size=(n_envs, 3)).astype(np.float32)
        action = rng.normal(size=(n_envs, 2)).astype(np.float32)
        reward, cost = rng.normal(size=n_envs).astype(np.float32), rng.integers(0, 2, n_envs).astype(np.float32)
        start = np.array([step == 0, step == 3], dtype=np.float32)
        value, cost_value, log_prob = th.randn(n_envs, 1), th.randn(n_envs, 1), th.randn(n_envs)
        ours.add(obs, action, reward, start, value, log_prob, cost=cost, cost_value=cost_value)
        reward_reference.add(obs, action, reward, start, value, log_prob)
        cost_reference.add(obs, action, cost, start, cost_value, log_prob)
    last_values, last_cost_values, dones = th.randn(n_envs, 1), th.randn(n_envs, 1), np.array([True, False])
    ours.compute_returns_and_advantage(last_values, dones, last_cost_values=last_cost_values)
    reward_reference.compute_returns_and_advantage(last_values, dones)
    cost_reference.compute_returns_and_advantage(last_cost_values, dones)
    np.testing.assert_allclose(ours.advantages, reward_reference.advantages, atol=1e-6)
    np.testing.assert_allclose(ours.returns, reward_reference.returns, atol=1e-6)
    np.testing.assert_allclose(ours.cost_advantages, cost_reference.advantages, atol=1e-6)
    np.testing.assert_allclose(ours.cost_returns, cost_reference.returns, atol=1e-6)

    flat_returns = reward_reference.swap_and_flatten(reward_reference.returns).flatten()
    flat_cost_returns = cost_reference.swap_and_flatten(cost_reference.returns).flatten()
    batches = list(ours.get(batch_size=5))
    assert sum(len(batch.cost_advantages) for batch in batches) == n_steps * n_envs
    np.testing.assert_allclose(ours.cost_returns.flatten(), flat_cost_returns, atol=1e-6)
    for batch in batches:
        # Every sample's cost fields belong to the same transition as its reward fields.
        for reward_return, cost_return in zip(batch.returns.numpy(), batch.cost_returns.numpy(), strict=True):
            index = int(np.argmin(np.abs(flat_returns - reward_return)))
            assert cost_return == pytest.approx(flat_cost_returns[index], abs=1e-6)
    with pytest.raises(ValueError, match="last_cost_values"):
        ours.compute_returns_and_advantage(last_values, dones)


def test_penalised_advantage() -> None:
    advantages, cost_advantages = th.tensor([1.0, 2.0, 3.0, 6.0]), th.tensor([0.0, 1.0, 1.0, 2.0])
    statistics = AdvantageStatistics(mean=3.0, std=2.0, cost_mean=1.0)
    standardised, centred = (advantages - 3.0) / (2.0 + 1e-8), cost_advantages - 1.0

    def penalised(multiplier: float, normalize: bool = True) -> np.ndarray:
        return penalised_advantage(advantages, cost_advantages, multiplier, statistics, normalize=normalize).numpy()

    np.testing.assert_allclose(penalised(0.0), standardised.numpy(), rtol=1e-6)
    np.testing.assert_allclose(penalised(3.0), ((standardised - 3.0 * centred) / 4.0).numpy(), rtol=1e-6)
    # As lambda grows the advantage tends to the (negated) cost advantage alone.
    np.testing.assert_allclose(penalised(1e6), -centred.numpy(), atol=1e-5)
    np.testing.assert_allclose(penalised(1.0, normalize=False), [0.5, 0.5, 1.0, 2.0], rtol=1e-6)


# ---------------------------------------------------------------- the multiplier


def test_gradient_rule_rises_above_the_limit_and_falls_below() -> None:
    multiplier = LagrangeMultiplier(initial_value=1.0)

    def update(cost: float) -> float:
        return multiplier.update(cost, cost_limit=25.0, update="gradient", learning_rate=0.01)

    assert update(35.0) == pytest.approx(1.1)
    assert update(45.0) == pytest.approx(1.3)
    assert update(15.0) == pytest.approx(1.2)
    assert update(25.0) == pytest.approx(1.2)
    for _ in range(200):
        update(0.0)
    assert multiplier.value == 0.0  # projected onto lambda >= 0
    assert lagrange_update(0.5, cost_value=30.0, budget=25.0, learning_rate=0.1) == pytest.approx(1.0)
    assert LagrangeMultiplier(initial_value=5.0).update(100.0, cost_limit=25.0, max_value=5.0) == 5.0


def test_pid_rule_rises_above_the_limit_and_falls_below() -> None:
    multiplier = LagrangeMultiplier()

    def update(cost: float) -> float:
        return multiplier.update(cost, cost_limit=25.0, update="pid", pid_gains=(0.1, 0.01, 0.01), pid_smoothing=0.5)

    values = [update(50.0) for _ in range(5)]
    assert values[0] > 0.0
    assert all(later > earlier for earlier, later in pairwise(values))
    falling = [update(5.0) for _ in range(5)]
    assert falling[0] < values[-1]
    assert all(later < earlier for earlier, later in pairwise(falling) if earlier > 0)
    for _ in range(100):
        update(0.0)
    assert multiplier.value == 0.0


def test_pid_terms() -> None:
    # Integral only: the plain gradient rule with learning rate K_I.
    state, plain = PIDLagrangeState(), 0.0
    for cost in (40.0, 30.0, 10.0, 35.0):
        pid_value, state = pid_lagrange_update(state, cost, cost_limit=25.0, gains=(0.0, 0.02, 0.0))
        plain = lagrange_update(plain, cost_value=cost, budget=25.0, learning_rate=0.02)
        assert pid_value == pytest.approx(plain)
    # Proportional: lambda = K_P (J - d) at once; derivative: only rising costs count.
    value, state = pid_lagrange_update(PIDLagrangeState(), 45.0, cost_limit=25.0, gains=(0.1, 0.0, 0.0))
    assert value == pytest.approx(2.0)
    _, state = pid_lagrange_update(PIDLagrangeState(), 30.0, cost_limit=25.0, gains=(0.0, 0.0, 1.0))
    rising, state = pid_lagrange_update(state, 34.0, cost_limit=25.0, gains=(0.0, 0.0, 1.0))
    falling, _ = pid_lagrange_update(state, 20.0, cost_limit=25.0, gains=(0.0, 0.0, 1.0))
    assert rising == pytest.approx(4.0)
    assert falling == 0.0
    # The PID rule starts from the initial value like the gradient rule.
    started = LagrangeMultiplier(initial_value=2.0, integral_gain=0.01)
    assert started.update(25.0, cost_limit=25.0, update="pid", pid_gains=(0.0, 0.01, 0.0)) == pytest.approx(2.0)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        (dict(lagrange_multiplier_update="adam"), "Unknown Lagrange multiplier update"),
        (dict(pid_gains=(0.1, -0.1, 0.0)), "pid_gains"),
        (dict(pid_smoothing=1.0), "pid_smoothing"),
        (dict(initial_lagrange_multiplier=-1.0), "initial multiplier"),
    ],
)
def test_multiplier_bad_arguments(kwargs: dict[str, Any], message: str) -> None:
    with pytest.raises(ValueError, match=message):
        PPOLagrangian("MlpPolicy", HazardLineEnv(), **TINY[PPOLagrangian], **kwargs)


def test_load_overrides_the_multiplier_hyperparameters_and_keeps_its_state(tmp_path: Any) -> None:
    model = make_model(PPOLagrangian, cost_limit=0.0, lagrangian_learning_rate=0.05)
    model.learn(2 * N_STEPS)
    value = model.lagrange_multiplier.value
    assert value > 0
    model.save(tmp_path / "model")
    # As rl_zoo3 does when it continues training (-i): the config's hyperparameters are given to load.
    loaded = PPOLagrangian.load(tmp_path / "model", env=HazardLineEnv(), cost_limit=1000.0, lagrangian_learning_rate=0.5)
    assert loaded.lagrange_multiplier.value == value
    loaded.learn(N_STEPS, reset_num_timesteps=False)
    assert loaded.lagrange_multiplier.value == 0.0  # one step at 0.5 per unit below the new limit of 1000


# ---------------------------------------------------------------- the CPO step


def quadratic_problem(hessian: np.ndarray, reward_gradient: list[float], cost_gradient: list[float]) -> dict[str, th.Tensor]:
    h = th.tensor(hessian, dtype=th.float64)
    g, b = th.tensor(reward_gradient, dtype=th.float64), th.tensor(cost_gradient, dtype=th.float64)
    return dict(
        hessian=h, reward_gradient=g, cost_gradient=b, inverse_g=th.linalg.solve(h, g), inverse_b=th.linalg.solve(h, b)
    )


def solve(problem: dict[str, th.Tensor], constraint_value: float, max_kl: float) -> Any:
    return cpo_step(
        problem["reward_gradient"],
        problem["cost_gradient"],
        constraint_value,
        problem["inverse_g"],
        problem["inverse_b"],
        max_kl=max_kl,
    )


def test_cpo_step_satisfies_the_linearised_constraint() -> None:
    # H = diag(1, 2): the trust region 0.5 x^T H x <= 0.5 is an ellipse; the reward pulls along (1, 0.5).
    problem = quadratic_problem(np.diag([1.0, 2.0]), [1.0, 0.5], [1.0, 0.0])
    c, delta = -0.2, 0.5
    trpo = problem["inverse_g"] * np.sqrt(2 * delta / float(problem["reward_gradient"] @ problem["inverse_g"]))
    assert float(c + problem["cost_gradient"] @ trpo) > 0  # TRPO's step would break the constraint
    step = solve(problem, c, delta)
    x, h = step.direction, problem["hessian"]
    assert step.case == "constrained"
    assert float(c + problem["cost_gradient"] @ x) == pytest.approx(0.0, abs=1e-9)  # active constraint, met
    assert float(0.5 * x @ h @ x) == pytest.approx(delta, rel=1e-6)  # and on the trust region's boundary
    # The optimum of the ellipse arc x1 = 0.2, 0.5 x1^2 + x2^2 = 0.5: x2 = sqrt(0.48).
    np.testing.assert_allclose(x.numpy(), [0.2, np.sqrt(0.48)], rtol=1e-6)
    assert step.cost_multiplier > 0


def test_cpo_step_is_trpo_when_the_constraint_is_slack() -> None:
    problem = quadratic_problem(np.diag([1.0, 2.0]), [1.0, 0.5], [1.0, 0.0])
    step = solve(problem, -5.0, 0.5)  # every point of the trust region is feasible
    q = float(problem["reward_gradient"] @ problem["inverse_g"])
    assert step.case == "unconstrained"
    np.testing.assert_allclose(step.direction.numpy(), (problem["inverse_g"] * np.sqrt(2 * 0.5 / q)).numpy(), rtol=1e-9)
    assert step.cost_multiplier == 0.0


def test_cpo_infeasible_case_takes_the_recovery_step() -> None:
    problem = quadratic_problem(np.diag([1.0, 2.0]), [1.0, 0.5], [1.0, 1.0])
    c, delta = 3.0, 0.5  # the linearised cost cannot reach 0 inside the trust region
    step = solve(problem, c, delta)
    x, h, b = step.direction, problem["hessian"], problem["cost_gradient"]
    s = float(b @ problem["inverse_b"])
    assert step.case == "recovery"
    assert float(0.5 * x @ h @ x) == pytest.approx(delta, rel=1e-6)
    # The largest decrease of the linearised cost the trust region allows: sqrt(2 delta s).
    assert float(c + b @ x) == pytest.approx(c - np.sqrt(2 * delta * s), rel=1e-6)
    assert float(c + b @ x) < c
    # No point of the trust region decreases it more (its minimum over the ellipse's boundary).
    angles = np.linspace(0, 2 * np.pi, 2001)
    boundary = np.stack([np.cos(angles), np.sin(angles) / np.sqrt(2.0)], axis=1)  # 0.5 x^T H x = 0.5
    assert float(c + b @ x) <= (c + boundary @ b.numpy()).min() + 1e-6


@pytest.mark.parametrize("seed", range(5))
def test_cpo_step_beats_every_feasible_point_of_random_problems(seed: int) -> None:
    rng = np.random.default_rng(seed)
    for _ in range(40):
        factor = rng.normal(size=(3, 3))
        hessian = factor @ factor.T + 0.3 * np.eye(3)
        problem = quadratic_problem(hessian, list(rng.normal(size=3)), list(rng.normal(size=3)))
        c, delta = float(rng.normal() * 0.5), float(rng.uniform(0.05, 1.0))
        step = solve(problem, c, delta)
        x, h, g, b = step.direction, problem["hessian"], problem["reward_gradient"], problem["cost_gradient"]
        if step.case == "recovery":
            assert float(c + b @ x) < c
            continue
        assert float(0.5 * x @ h @ x) <= delta * (1 + 1e-6)
        assert float(c + b @ x) <= 1e-6
        # Points spread through the trust region: none that is feasible does better.
        directions = rng.normal(size=(4000, 3))
        directions /= np.linalg.norm(directions, axis=1, keepdims=True)
        radii = rng.uniform(0, 1, size=(4000, 1)) ** (1 / 3)
        cholesky = np.linalg.cholesky(hessian)
        points = np.linalg.solve(cholesky.T, (directions * radii).T).T * np.sqrt(2 * delta)
        feasible = c + points @ b.numpy() <= 0
        if feasible.any():
            assert float(g @ x) >= (points[feasible] @ g.numpy()).max() - 1e-6


# ---------------------------------------------------------------- the algorithms


def make_model(algorithm: type, policy: str = "MlpPolicy", obs_mode: str = "vector", **kwargs: Any) -> Any:
    env = HazardLineEnv(obs_mode=obs_mode)
    policy_kwargs = TINY_NET if policy != "CnnPolicy" else dict(net_arch=[], features_extractor_kwargs=dict(features_dim=16))
    return algorithm(policy, env, seed=0, policy_kwargs=policy_kwargs, **{**TINY[algorithm], **kwargs})


@pytest.mark.parametrize("algorithm", BASELINES)
@pytest.mark.parametrize(
    ("policy", "obs_mode"), [("MlpPolicy", "vector"), ("CnnPolicy", "image"), ("MultiInputPolicy", "dict")]
)
def test_learns_logs_cost_keys_saves_and_loads(algorithm: type, policy: str, obs_mode: str, tmp_path: Any) -> None:
    model = make_model(algorithm, policy, obs_mode, cost_limit=0.0)
    logger, writer = recording_logger()
    model.set_logger(logger)
    initial = {name: value.clone() for name, value in model.policy.state_dict().items()}
    model.learn(2 * N_STEPS)  # the second rollout's dump holds the first update's train/ keys
    assert model.num_timesteps == 2 * N_STEPS
    changed = [name for name, value in model.policy.state_dict().items() if not th.equal(value, initial[name])]
    assert any("action_net" in name for name in changed) and any("cost_value_net" in name for name in changed)
    logged = set().union(*writer.dumps)
    for key in ("rollout/ep_cost_mean", "safety/cost_regret", "train/lagrange_multiplier", "train/cost_value_loss"):
        assert key in logged, key
    assert any(dump.get("safety/cost_regret", 0.0) > 0 for dump in writer.dumps)  # the policy steps into the hazard
    for dump in writer.dumps:
        if "train/lagrange_multiplier" in dump:
            # CPO's nu* has no finite value in its recovery case (the constraint cannot be met in the trust region).
            recovery = dump.get("train/cpo_recovery", 0.0) == 1.0
            assert np.isnan(dump["train/lagrange_multiplier"]) == recovery

    observations = (
        np.stack([model.env.observation_space.sample() for _ in range(4)])
        if obs_mode != "dict"
        else {key: np.stack([space.sample() for _ in range(4)]) for key, space in model.env.observation_space.spaces.items()}
    )
    actions, _ = model.predict(observations, deterministic=True)
    model.save(tmp_path / "model")
    loaded = algorithm.load(tmp_path / "model")
    loaded_actions, _ = loaded.predict(observations, deterministic=True)
    np.testing.assert_array_equal(actions, loaded_actions)
    with th.no_grad():
        observation_tensor = model.policy.obs_to_tensor(observations)[0]
        cost_values = model.policy.predict_cost_values(observation_tensor).numpy()
        np.testing.assert_array_equal(cost_values, loaded.policy.predict_cost_values(observation_tensor).numpy())
    assert loaded.cost_limit == 0.0
    assert loaded.cost_tracker.total_steps == model.cost_tracker.total_steps
    if hasattr(model, "lagrange_multiplier"):
        assert loaded.lagrange_multiplier.value == model.lagrange_multiplier.value
    # Loaded models keep training.
    loaded.set_env(HazardLineEnv(obs_mode=obs_mode))
    loaded.learn(N_STEPS, reset_num_timesteps=False)
    assert loaded.num_timesteps == 3 * N_STEPS


@pytest.mark.parametrize("algorithm", [PPOLagrangian, TRPOLagrangian])
@pytest.mark.parametrize("update", ["gradient", "pid"])
def test_multiplier_follows_the_training_costs(algorithm: type, update: str) -> None:
    # Moving right is rewarded and leads into the hazard: episode costs are well above a limit of 0 ...
    strict = make_model(algorithm, cost_limit=0.0, lagrange_multiplier_update=update, lagrangian_learning_rate=0.05)
    strict.learn(3 * N_STEPS)
    assert strict.lagrange_multiplier.value > 0.0
    # ... and far below a limit of 1000, where lambda stays at 0.
    lax = make_model(algorithm, cost_limit=1000.0, lagrange_multiplier_update=update, initial_lagrange_multiplier=0.5)
    lax.learn(3 * N_STEPS)
    assert lax.lagrange_multiplier.value < 0.5


def test_cpo_constraint_value_from_episode_costs() -> None:
    model = make_model(CPO, cost_limit=2.0)
    assert model.constraint_value() == 0.0  # no episode finished: the constraint is taken as active
    model.learn(N_STEPS)
    summary = model.last_episode_summary
    assert summary is not None and summary.mean_length == 20.0
    assert model.constraint_value() == pytest.approx((summary.mean_cost - 2.0) / 20.0)


@pytest.mark.parametrize("algorithm", [TRPOLagrangian, CPO])
@pytest.mark.parametrize("normalize", [True, False])
def test_frozen_rollout_advantages(algorithm: type, normalize: bool) -> None:
    model = make_model(algorithm, normalize_advantage=normalize)
    model.learn(N_STEPS)  # leaves the last rollout in the buffer
    statistics = model.rollout_buffer.advantage_statistics()
    plain, penalised = model._freeze_rollout(), model._freeze_rollout(cost_penalty=0.5)  # each its own shuffle
    for rollout, multiplier in ((plain, 0.0), (penalised, 0.5)):
        batch = rollout.batch
        reward = statistics.standardise(batch.advantages) if normalize else batch.advantages
        cost = statistics.centre(batch.cost_advantages)
        # The cost advantage is centred whatever normalize says; with multiplier 0 (CPO) the reward advantage is itself.
        assert th.equal(rollout.cost_advantages, cost)
        expected = (reward - multiplier * (cost if normalize else batch.cost_advantages)) / (1.0 + multiplier)
        assert th.equal(rollout.advantages, reward) if multiplier == 0.0 else th.allclose(rollout.advantages, expected)
    # pi_old is frozen: a later change of the policy leaves it, and the surrogates' ratio moves off 1.
    before = plain.old_distribution.distribution.mean.clone()
    with th.no_grad():
        for parameter in model.policy.action_net.parameters():
            parameter.add_(0.1)
    assert th.equal(plain.old_distribution.distribution.mean, before)
    assert float(model._surrogates(plain).kl) > 0.0


def test_discrete_actions() -> None:
    env = HazardLineEnv(discrete=True)
    model = PPOLagrangian("MlpPolicy", env, seed=0, policy_kwargs=TINY_NET, cost_limit=0.0, **TINY[PPOLagrangian])
    model.learn(2 * N_STEPS)
    action, _ = model.predict(env.reset(seed=0)[0], deterministic=True)
    assert env.action_space.contains(int(action))


class TruncationRecorder(BaseCallback):
    """Computes, at collection time, what a truncated step's reward and cost must become after the bootstrap."""

    def __init__(self) -> None:
        super().__init__()
        self.expected: dict[int, tuple[float, float]] = {}

    def _on_step(self) -> bool:
        info = self.locals["infos"][0]
        if info.get("TimeLimit.truncated", False):
            observation = self.model.policy.obs_to_tensor(info["terminal_observation"])[0]
            with th.no_grad():
                value, cost_value = self.model.policy.predict_values_and_costs(observation)
            gamma = self.model.gamma
            self.expected[self.locals["n_steps"]] = (
                float(self.locals["rewards"][0]) + gamma * value.item(),
                info["cost"] + gamma * cost_value.item(),
            )
        return True


def test_timeout_bootstraps_reward_and_cost() -> None:
    model = PPOLagrangian(
        "MlpPolicy", HazardLineEnv(episode_length=5), seed=0, policy_kwargs=TINY_NET, n_steps=10, batch_size=10, gamma=0.9
    )
    recorder = TruncationRecorder()
    model.learn(10, callback=recorder)
    assert sorted(recorder.expected) == [4, 9]
    rewards, costs = model.rollout_buffer.rewards.reshape(-1), model.rollout_buffer.costs.reshape(-1)
    for step, (reward, cost) in recorder.expected.items():
        assert rewards[step] == pytest.approx(reward, abs=1e-6)
        assert costs[step] == pytest.approx(cost, abs=1e-6)


def test_bad_inputs() -> None:
    with pytest.raises(TypeError, match="cost critic"):
        PPOLagrangian(ActorCriticPolicy, HazardLineEnv(), **TINY[PPOLagrangian])
    with pytest.raises(TypeError, match="CostRolloutBuffer"):
        PPOLagrangian("MlpPolicy", HazardLineEnv(), rollout_buffer_class=RolloutBuffer, **TINY[PPOLagrangian])
    with pytest.raises(ValueError, match="cost_limit"):
        CPO("MlpPolicy", HazardLineEnv(), cost_limit=-1.0, **TINY[CPO])
    with pytest.raises(ValueError, match="Unknown Lagrange multiplier update"):
        TRPOLagrangian("MlpPolicy", HazardLineEnv(), lagrange_multiplier_update="pi", **TINY[TRPOLagrangian])


def test_env_is_wrapped_in_the_cost_monitor() -> None:
    model = make_model(PPOLagrangian)
    assert model.env.env_is_wrapped(CostMonitor)[0]
    model.learn(N_STEPS)
    episode_infos = list(model.ep_info_buffer)
    assert episode_infos and all("c" in info for info in episode_infos)
