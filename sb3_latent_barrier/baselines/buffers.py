"""
Rollout buffers that keep the cost signal beside the reward: per-step costs ``c_t``, cost values
``V_C(s_t)``, cost advantages ``A_C`` and cost returns, estimated with the same GAE(lambda) as the
reward (Schulman et al. 2016, eq. 16) and the same ``gamma`` and ``lambda``.

Arrays are time-major as in SB3's :class:`~stable_baselines3.common.buffers.RolloutBuffer`:
``(n_steps, n_envs)`` while filling, flattened to ``(n_steps * n_envs,)`` on the first ``get()``.
"""

from __future__ import annotations

from collections.abc import Generator
from typing import NamedTuple

import numpy as np
import torch as th
from stable_baselines3.common.buffers import DictRolloutBuffer, RolloutBuffer
from stable_baselines3.common.type_aliases import TensorDict
from stable_baselines3.common.vec_env import VecNormalize

#: The arrays a cost rollout buffer adds to SB3's, all ``(n_steps, n_envs)`` float32.
COST_ARRAYS = ("costs", "cost_values", "cost_advantages", "cost_returns")


def generalized_advantage_estimate(
    rewards: np.ndarray,
    values: np.ndarray,
    episode_starts: np.ndarray,
    last_values: np.ndarray,
    last_dones: np.ndarray,
    gamma: float,
    gae_lambda: float,
) -> np.ndarray:
    """
    GAE(lambda) (Schulman et al. 2016, eq. 16): ``A_t = sum_l (gamma lambda)^l delta_{t+l}`` with
    ``delta_t = r_t + gamma V(s_{t+1}) (1 - done_t) - V(s_t)``, cut at every episode start.

    Used for the reward (``r``, ``V``) and for the cost (``c``, ``V_C``) alike.

    :param rewards: ``(T, N)`` per-step reward (or cost) of the transition ``t -> t + 1``
    :param values: ``(T, N)`` ``V(s_t)``
    :param episode_starts: ``(T, N)`` 1 where ``s_t`` is the first state of an episode
    :param last_values: ``(N,)`` ``V(s_T)`` of the observation after the last step
    :param last_dones: ``(N,)`` whether the last step ended its episode
    :param gamma: discount
    :param gae_lambda: ``lambda`` of GAE
    :return: ``(T, N)`` advantages (float32)
    """
    n_steps = rewards.shape[0]
    advantages = np.zeros_like(rewards, dtype=np.float32)
    last_advantage = np.zeros_like(last_values, dtype=np.float32)
    for step in reversed(range(n_steps)):
        if step == n_steps - 1:
            next_non_terminal = 1.0 - np.asarray(last_dones, dtype=np.float32)
            next_values = last_values
        else:
            next_non_terminal = 1.0 - episode_starts[step + 1]
            next_values = values[step + 1]
        delta = rewards[step] + gamma * next_values * next_non_terminal - values[step]
        last_advantage = delta + gamma * gae_lambda * next_non_terminal * last_advantage
        advantages[step] = last_advantage
    return advantages


class AdvantageStatistics(NamedTuple):
    """
    Whole-rollout statistics used to normalise advantages once per update, as Safety Gym's
    baselines (Ray et al. 2019) and OmniSafe do: reward advantages are standardised, cost
    advantages only centred (their scale must stay that of the cost, which CPO's constraint needs).

    :param mean: mean of the reward advantages
    :param std: standard deviation of the reward advantages
    :param cost_mean: mean of the cost advantages
    """

    mean: float
    std: float
    cost_mean: float

    def standardise(self, advantages: th.Tensor) -> th.Tensor:
        """
        :param advantages: reward advantages ``A_R``
        :return: ``(A_R - mean) / (std + 1e-8)``
        """
        return (advantages - self.mean) / (self.std + 1e-8)

    def centre(self, cost_advantages: th.Tensor) -> th.Tensor:
        """
        :param cost_advantages: cost advantages ``A_C``
        :return: ``A_C - cost_mean``
        """
        return cost_advantages - self.cost_mean


class CostRolloutBufferSamples(NamedTuple):
    """A minibatch of a cost rollout buffer: SB3's rollout samples plus the cost fields, all ``(B, ...)``."""

    observations: th.Tensor | TensorDict
    actions: th.Tensor
    old_values: th.Tensor
    old_log_prob: th.Tensor
    advantages: th.Tensor
    returns: th.Tensor
    old_cost_values: th.Tensor
    cost_advantages: th.Tensor
    cost_returns: th.Tensor


class CostRolloutBuffer(RolloutBuffer):
    """
    SB3's :class:`~stable_baselines3.common.buffers.RolloutBuffer` with the cost signal: ``add`` takes
    the step's ``cost`` and ``cost_value`` as keywords, ``compute_returns_and_advantage`` runs GAE on
    rewards and on costs, and ``get`` yields :class:`CostRolloutBufferSamples`.

    :param buffer_size: steps per env in one rollout (``n_steps``)
    :param observation_space: observation space
    :param action_space: action space
    :param device: PyTorch device
    :param gae_lambda: ``lambda`` of GAE, for rewards and costs
    :param gamma: discount, for rewards and costs
    :param n_envs: number of parallel environments
    """

    costs: np.ndarray
    cost_values: np.ndarray
    cost_advantages: np.ndarray
    cost_returns: np.ndarray

    def reset(self) -> None:
        super().reset()
        for name in COST_ARRAYS:
            setattr(self, name, np.zeros((self.buffer_size, self.n_envs), dtype=np.float32))

    def add(  # type: ignore[override]
        self,
        obs: np.ndarray | dict[str, np.ndarray],
        action: np.ndarray,
        reward: np.ndarray,
        episode_start: np.ndarray,
        value: th.Tensor,
        log_prob: th.Tensor,
        *,
        cost: np.ndarray,
        cost_value: th.Tensor,
    ) -> None:
        """
        :param obs: observation ``s_t``
        :param action: action ``a_t``
        :param reward: reward ``r_t`` (with the timeout bootstrap already added)
        :param episode_start: whether ``s_t`` starts an episode
        :param value: ``V(s_t)``
        :param log_prob: ``log pi(a_t | s_t)``
        :param cost: cost ``c_t`` (with the timeout bootstrap already added)
        :param cost_value: ``V_C(s_t)``
        """
        # Written before ``super().add`` moves ``pos`` on.
        self.costs[self.pos] = np.asarray(cost, dtype=np.float32).reshape(self.n_envs)
        self.cost_values[self.pos] = cost_value.clone().cpu().numpy().flatten()
        super().add(obs, action, reward, episode_start, value, log_prob)  # type: ignore[arg-type]

    def compute_returns_and_advantage(
        self, last_values: th.Tensor, dones: np.ndarray, last_cost_values: th.Tensor | None = None
    ) -> None:
        """
        GAE(lambda) advantages and TD(lambda) returns for the reward and for the cost.

        :param last_values: ``V(s_T)`` of the observation after the last step, one per env
        :param dones: whether the last step ended each env's episode
        :param last_cost_values: ``V_C(s_T)``, one per env
        :raises ValueError: without ``last_cost_values``
        """
        if last_cost_values is None:
            raise ValueError("CostRolloutBuffer needs last_cost_values (V_C of the last observation) for the cost advantages.")
        last_reward_values = last_values.clone().cpu().numpy().flatten()
        last_costs = last_cost_values.clone().cpu().numpy().flatten()
        self.advantages = generalized_advantage_estimate(
            self.rewards, self.values, self.episode_starts, last_reward_values, dones, self.gamma, self.gae_lambda
        )
        self.returns = self.advantages + self.values
        self.cost_advantages = generalized_advantage_estimate(
            self.costs, self.cost_values, self.episode_starts, last_costs, dones, self.gamma, self.gae_lambda
        )
        self.cost_returns = self.cost_advantages + self.cost_values

    def advantage_statistics(self) -> AdvantageStatistics:
        """
        :return: mean and std of the reward advantages and mean of the cost advantages, over the whole rollout
        """
        return AdvantageStatistics(
            mean=float(np.mean(self.advantages)),
            std=float(np.std(self.advantages)),
            cost_mean=float(np.mean(self.cost_advantages)),
        )

    def get(self, batch_size: int | None = None) -> Generator[CostRolloutBufferSamples, None, None]:  # type: ignore[override]
        """
        Yield the rollout in random minibatches (all of it at once with ``batch_size=None``).

        :param batch_size: samples per minibatch
        :return: a generator of :class:`CostRolloutBufferSamples`
        """
        assert self.full, "the rollout buffer is not full yet"
        if not self.generator_ready:
            # SB3's ``get`` flattens its own arrays (and sets ``generator_ready``) when it starts.
            for name in COST_ARRAYS:
                setattr(self, name, self.swap_and_flatten(getattr(self, name)))
        yield from super().get(batch_size)  # type: ignore[misc]

    def _get_samples(  # type: ignore[override]
        self, batch_inds: np.ndarray, env: VecNormalize | None = None
    ) -> CostRolloutBufferSamples:
        samples = super()._get_samples(batch_inds, env)
        return CostRolloutBufferSamples(
            *samples,
            old_cost_values=self.to_torch(self.cost_values[batch_inds].flatten()),
            cost_advantages=self.to_torch(self.cost_advantages[batch_inds].flatten()),
            cost_returns=self.to_torch(self.cost_returns[batch_inds].flatten()),
        )


class DictCostRolloutBuffer(CostRolloutBuffer, DictRolloutBuffer):  # type: ignore[misc]
    """:class:`CostRolloutBuffer` for ``Dict`` observations (SB3's :class:`DictRolloutBuffer` storage)."""


def subsample(samples: CostRolloutBufferSamples, factor: int) -> CostRolloutBufferSamples:
    """
    Every ``factor``-th sample (TRPO's ``sub_sampling_factor``, to make the Fisher products cheaper).

    :param samples: a batch
    :param factor: keep one sample in ``factor``
    :return: the sub-sampled batch
    """
    if factor <= 1:
        return samples
    observations = samples.observations
    if isinstance(observations, dict):
        observations = {key: value[::factor] for key, value in observations.items()}
    else:
        observations = observations[::factor]
    return CostRolloutBufferSamples(observations, *(field[::factor] for field in samples[1:]))


__all__ = [
    "AdvantageStatistics",
    "CostRolloutBuffer",
    "CostRolloutBufferSamples",
    "DictCostRolloutBuffer",
    "generalized_advantage_estimate",
    "subsample",
]
