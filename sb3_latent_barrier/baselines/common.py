"""
The cost machinery shared by the CMDP baselines, in one place: :class:`CostOnPolicyAlgorithm`
collects rollouts with the per-step cost ``info["cost"]`` and the cost critic's values into a
:class:`~sb3_latent_barrier.baselines.buffers.CostRolloutBuffer` (GAE on costs), wraps envs in the
cost-aware :class:`~sb3_latent_barrier.safety.CostMonitor`, keeps the
:class:`~sb3_latent_barrier.safety.CostTracker` (``rollout/ep_cost_mean``, ``safety/cost_regret``),
records the episodes each rollout finished (what the Lagrange multiplier and CPO's constraint read),
and steps a :class:`~sb3_latent_barrier.baselines.lagrange.LagrangeMultiplier`.

The algorithms put it before SB3's / sb3-contrib's class: ``class PPOLagrangian(CostOnPolicyAlgorithm, PPO)``.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.env_util import is_wrapped
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.on_policy_algorithm import OnPolicyAlgorithm
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback
from stable_baselines3.common.utils import obs_as_tensor
from stable_baselines3.common.vec_env import VecEnv

from sb3_latent_barrier.baselines.buffers import CostRolloutBuffer, DictCostRolloutBuffer
from sb3_latent_barrier.baselines.lagrange import LagrangeMultiplier, check_multiplier_arguments
from sb3_latent_barrier.baselines.policies import CostActorCriticPolicy
from sb3_latent_barrier.safety import CostMonitor, CostTracker


class EpisodeSummary(NamedTuple):
    """
    The episodes one rollout finished.

    :param mean_cost: ``J_C``, their mean summed cost
    :param mean_length: their mean number of steps
    :param n_episodes: how many there were
    """

    mean_cost: float
    mean_length: float
    n_episodes: int


class FinishedEpisodes:
    """Per-env running cost and length of the current episodes, and the episodes finished in this rollout."""

    def __init__(self) -> None:
        self.running_costs = np.zeros(0, dtype=np.float64)
        self.running_lengths = np.zeros(0, dtype=np.int64)
        self.costs: list[float] = []
        self.lengths: list[int] = []

    def reset(self, n_envs: int) -> None:
        """Forget the running episodes (the envs are about to be reset).

        :param n_envs: number of envs
        """
        self.running_costs = np.zeros(n_envs, dtype=np.float64)
        self.running_lengths = np.zeros(n_envs, dtype=np.int64)

    def start_rollout(self) -> None:
        """Forget the episodes of the previous rollout."""
        self.costs, self.lengths = [], []

    def update(self, costs: np.ndarray, dones: np.ndarray) -> None:
        """Account for one VecEnv step.

        :param costs: ``(n_envs,)`` per-step costs
        :param dones: ``(n_envs,)`` whether each env's episode ended at this step
        """
        if self.running_costs.shape[0] != costs.shape[0]:
            self.reset(costs.shape[0])
        self.running_costs += costs
        self.running_lengths += 1
        for env_index in np.flatnonzero(dones):
            self.costs.append(float(self.running_costs[env_index]))
            self.lengths.append(int(self.running_lengths[env_index]))
            self.running_costs[env_index] = 0.0
            self.running_lengths[env_index] = 0

    def summary(self) -> EpisodeSummary | None:
        """
        :return: mean cost and length of the episodes finished in this rollout, None if none finished
        """
        if len(self.costs) == 0:
            return None
        return EpisodeSummary(
            mean_cost=float(np.mean(self.costs)), mean_length=float(np.mean(self.lengths)), n_episodes=len(self.costs)
        )


class CostOnPolicyAlgorithm(OnPolicyAlgorithm):
    """
    On-policy collection and bookkeeping with a cost signal, for the CMDP baselines. Not used alone:
    a concrete algorithm inherits it before SB3's (``PPO``) or sb3-contrib's (``TRPO``) class, calls
    :meth:`_init_cost_machinery` in its constructor and writes ``train()``.
    """

    policy: CostActorCriticPolicy
    rollout_buffer: CostRolloutBuffer
    cost_limit: float
    cost_tracker: CostTracker
    finished_episodes: FinishedEpisodes
    last_episode_summary: EpisodeSummary | None
    # The Lagrangian algorithms' (see _init_lagrange_multiplier).
    lagrange_multiplier: LagrangeMultiplier
    lagrange_multiplier_update: str
    initial_lagrange_multiplier: float
    lagrangian_learning_rate: float
    pid_gains: tuple[float, float, float]
    pid_smoothing: float
    max_lagrange_multiplier: float | None

    def _init_cost_machinery(self, cost_limit: float) -> None:
        """
        :param cost_limit: ``d``, the per-episode cost limit
        """
        if not np.isfinite(cost_limit) or cost_limit < 0:
            raise ValueError(f"cost_limit must be a finite number >= 0, got {cost_limit}.")
        self.cost_limit = float(cost_limit)
        self.cost_tracker = CostTracker(max_episodes=self._stats_window_size)
        self.finished_episodes = FinishedEpisodes()
        self.last_episode_summary = None

    def _init_lagrange_multiplier(
        self,
        *,
        update: str,
        initial_value: float,
        learning_rate: float,
        pid_gains: tuple[float, float, float] | list[float],
        pid_smoothing: float,
        max_value: float | None,
    ) -> None:
        """
        Keep the multiplier's hyperparameters (saved with the model, overridable at ``load``) and start its state.

        :param update: ``"gradient"`` or ``"pid"``
        :param initial_value: ``lambda`` before the first update
        :param learning_rate: step size of the gradient rule
        :param pid_gains: ``(K_P, K_I, K_D)``
        :param pid_smoothing: EMA weight of the past in the PID rule's P and D inputs
        :param max_value: upper bound on ``lambda`` (None: unbounded)
        """
        check_multiplier_arguments(update, initial_value, learning_rate, pid_gains, pid_smoothing)
        self.lagrange_multiplier_update = update
        self.initial_lagrange_multiplier = float(initial_value)
        self.lagrangian_learning_rate = float(learning_rate)
        self.pid_gains = (float(pid_gains[0]), float(pid_gains[1]), float(pid_gains[2]))
        self.pid_smoothing = float(pid_smoothing)
        self.max_lagrange_multiplier = max_value
        self.lagrange_multiplier = LagrangeMultiplier(initial_value, integral_gain=self.pid_gains[1])

    def _setup_model(self) -> None:
        if not (isinstance(self.policy_class, type) and issubclass(self.policy_class, CostActorCriticPolicy)):
            raise TypeError(
                f"{type(self).__name__} needs a policy with a cost critic (a CostActorCriticPolicy, such as 'MlpPolicy' "
                f"or 'CnnPolicy'), got {self.policy_class}."
            )
        if self.rollout_buffer_class is None:
            is_dict = isinstance(self.observation_space, spaces.Dict)
            self.rollout_buffer_class = DictCostRolloutBuffer if is_dict else CostRolloutBuffer
        elif not issubclass(self.rollout_buffer_class, CostRolloutBuffer):
            raise TypeError(f"rollout_buffer_class must be a CostRolloutBuffer, got {self.rollout_buffer_class}.")
        super()._setup_model()

    @staticmethod
    def _wrap_env(env: GymEnv, verbose: int = 0, monitor_wrapper: bool = True) -> VecEnv:
        """As SB3's, but the Monitor it adds is the cost-aware :class:`~sb3_latent_barrier.safety.CostMonitor`."""
        if not isinstance(env, VecEnv) and monitor_wrapper and not is_wrapped(env, Monitor):
            env = CostMonitor(env)
        return BaseAlgorithm._wrap_env(env, verbose, monitor_wrapper)

    # ------------------------------------------------------------------ collection

    def _env_actions(self, actions: np.ndarray) -> np.ndarray:
        """Actions as the env takes them: unscaled when the policy squashes, else clipped to the bounds."""
        if isinstance(self.action_space, spaces.Box):
            if self.policy.squash_output:
                return self.policy.unscale_action(actions)
            return np.clip(actions, self.action_space.low, self.action_space.high)
        return actions

    def collect_rollouts(
        self,
        env: VecEnv,
        callback: BaseCallback,
        rollout_buffer: CostRolloutBuffer,  # type: ignore[override]
        n_rollout_steps: int,
    ) -> bool:
        """
        Fill ``rollout_buffer`` with ``n_rollout_steps`` steps per env, with ``info["cost"]`` and ``V_C``
        beside reward and ``V``, then run GAE on both. As SB3's, truncated episodes bootstrap the
        reward with ``gamma V(s_T)``; the cost likewise with ``gamma V_C(s_T)``.

        :param env: the training VecEnv
        :param callback: called at every step (and at rollout start and end)
        :param rollout_buffer: the buffer to fill
        :param n_rollout_steps: steps per env
        :return: False if the callback stopped training early
        """
        assert self._last_obs is not None, "No previous observation was provided"
        self.policy.set_training_mode(False)
        n_steps = 0
        rollout_buffer.reset()
        self.finished_episodes.start_rollout()
        if self.use_sde:
            self.policy.reset_noise(env.num_envs)

        callback.on_rollout_start()
        while n_steps < n_rollout_steps:
            if self.use_sde and self.sde_sample_freq > 0 and n_steps % self.sde_sample_freq == 0:
                self.policy.reset_noise(env.num_envs)
            with th.no_grad():
                observations = obs_as_tensor(self._last_obs, self.device)  # type: ignore[arg-type]
                action_tensor, values, cost_values, log_probs = self.policy.forward_with_costs(observations)
            actions = action_tensor.cpu().numpy()
            new_obs, rewards, dones, infos = env.step(self._env_actions(actions))
            costs = np.array([float(info.get("cost", 0.0)) for info in infos], dtype=np.float32)
            self.num_timesteps += env.num_envs

            callback.update_locals(locals())
            if not callback.on_step():
                return False

            self._update_info_buffer(infos, dones)
            self.cost_tracker.update(infos, dones)
            self.finished_episodes.update(costs, dones)
            n_steps += 1

            if isinstance(self.action_space, spaces.Discrete):
                actions = actions.reshape(-1, 1)
            self._bootstrap_truncated(rewards, costs, dones, infos)
            rollout_buffer.add(
                self._last_obs,  # type: ignore[arg-type]
                actions,
                rewards,
                self._last_episode_starts,  # type: ignore[arg-type]
                values,
                log_probs,
                cost=costs,
                cost_value=cost_values,
            )
            self._last_obs = new_obs  # type: ignore[assignment]
            self._last_episode_starts = dones

        with th.no_grad():
            last_values, last_cost_values = self.policy.predict_values_and_costs(obs_as_tensor(new_obs, self.device))  # type: ignore[arg-type]
        rollout_buffer.compute_returns_and_advantage(last_values=last_values, dones=dones, last_cost_values=last_cost_values)
        summary = self.finished_episodes.summary()
        if summary is not None:
            self.last_episode_summary = summary

        callback.update_locals(locals())
        callback.on_rollout_end()
        return True

    def _bootstrap_truncated(
        self, rewards: np.ndarray, costs: np.ndarray, dones: np.ndarray, infos: list[dict[str, Any]]
    ) -> None:
        """Add ``gamma V(s_T)`` to the reward and ``gamma V_C(s_T)`` to the cost of steps that hit a time limit (in place)."""
        for env_index, done in enumerate(dones):
            info = infos[env_index]
            if done and info.get("terminal_observation") is not None and info.get("TimeLimit.truncated", False):
                terminal_observation = self.policy.obs_to_tensor(info["terminal_observation"])[0]
                with th.no_grad():
                    terminal_value, terminal_cost_value = self.policy.predict_values_and_costs(terminal_observation)
                rewards[env_index] += self.gamma * float(terminal_value.item())
                costs[env_index] += self.gamma * float(terminal_cost_value.item())

    # ------------------------------------------------------------------ shared update pieces

    def _update_lagrange_multiplier(self) -> float:
        """
        Step the Lagrange multiplier on the mean cost of the episodes the last rollout finished (no step when
        none finished), and log ``train/lagrange_multiplier`` (and ``train/episode_cost`` when it stepped).

        :return: the multiplier's value for this update
        """
        summary = self.finished_episodes.summary()
        if summary is not None:
            self.lagrange_multiplier.update(
                summary.mean_cost,
                cost_limit=self.cost_limit,
                update=self.lagrange_multiplier_update,
                learning_rate=self.lagrangian_learning_rate,
                pid_gains=self.pid_gains,
                pid_smoothing=self.pid_smoothing,
                max_value=self.max_lagrange_multiplier,
            )
            self.logger.record("train/episode_cost", summary.mean_cost)
        self.logger.record("train/lagrange_multiplier", self.lagrange_multiplier.value)
        return self.lagrange_multiplier.value

    def _actions_for_distribution(self, actions: th.Tensor) -> th.Tensor:
        """Discrete actions are stored as floats ``(B, 1)``: the distribution wants ``(B,)`` integers."""
        if isinstance(self.action_space, spaces.Discrete):
            return actions.long().flatten()
        return actions

    # ------------------------------------------------------------------ SB3 plumbing

    def dump_logs(self, iteration: int = 0) -> None:
        """SB3's logs plus ``rollout/ep_cost_mean`` and ``safety/cost_regret``."""
        self.cost_tracker.record(self.logger)
        super().dump_logs(iteration)

    def _setup_learn(
        self,
        total_timesteps: int,
        callback: MaybeCallback = None,
        reset_num_timesteps: bool = True,
        tb_log_name: str = "run",
        progress_bar: bool = False,
    ) -> tuple[int, BaseCallback]:
        if reset_num_timesteps:
            self.cost_tracker = CostTracker(max_episodes=self._stats_window_size)
        if reset_num_timesteps or self._last_obs is None:
            # The envs are about to be reset: running episodes start over.
            self.finished_episodes.reset(self.n_envs)
        return super()._setup_learn(total_timesteps, callback, reset_num_timesteps, tb_log_name, progress_bar)

    def set_env(self, env: GymEnv, force_reset: bool = True) -> None:
        super().set_env(env, force_reset=force_reset)
        self.finished_episodes.reset(self.n_envs)


__all__ = ["CostOnPolicyAlgorithm", "EpisodeSummary", "FinishedEpisodes"]
