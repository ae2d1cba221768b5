"""
Trust-region pieces shared by :class:`~sb3_latent_barrier.baselines.TRPOLagrangian` and
:class:`~sb3_latent_barrier.baselines.CPO`, on sb3-contrib's TRPO (Schulman et al. 2015): the
surrogates of the reward and of the cost, the KL gradient and Fisher-vector products, the
backtracking line search, and the regression of both critics.

Notation (as in Achiam et al. 2017): ``g`` the gradient of the reward surrogate, ``b`` that of the
cost surrogate, ``H`` the Fisher matrix of the mean KL (plus TRPO's damping), ``delta`` the KL
radius (``target_kl``). Flat parameter vectors are ``(P,)``.
"""

from __future__ import annotations

import copy
from collections.abc import Callable
from functools import partial
from typing import NamedTuple

import numpy as np
import torch as th
import torch.nn.functional as F
from sb3_contrib import TRPO
from stable_baselines3.common.distributions import Distribution, kl_divergence
from stable_baselines3.common.utils import explained_variance
from torch import nn

from sb3_latent_barrier.baselines.buffers import CostRolloutBufferSamples, subsample
from sb3_latent_barrier.baselines.common import CostOnPolicyAlgorithm
from sb3_latent_barrier.baselines.lagrange import penalised_advantage


class Surrogates(NamedTuple):
    """
    The importance-sampled surrogates at the current parameters.

    :param objective: ``E[ratio A_R]`` (reward surrogate, maximised)
    :param cost: ``E[ratio A_C]`` (cost surrogate)
    :param kl: ``E[KL(pi_old || pi)]``
    """

    objective: th.Tensor
    cost: th.Tensor
    kl: th.Tensor


class FrozenRollout(NamedTuple):
    """
    The rollout one trust-region update is computed from, prepared once before the step.

    :param batch: the rollout in one batch (sub-sampled by ``sub_sampling_factor``)
    :param advantages: ``(B,)`` reward advantages as the objective uses them
    :param cost_advantages: ``(B,)`` cost advantages, centred over the rollout
    :param old_distribution: ``pi_old``, the policy's distribution on the batch before the step
    """

    batch: CostRolloutBufferSamples
    advantages: th.Tensor
    cost_advantages: th.Tensor
    old_distribution: Distribution


class LineSearchResult(NamedTuple):
    """
    :param accepted: whether a step fraction passed the test (otherwise the parameters are restored)
    :param step_fraction: the fraction of the full step taken (0 when rejected)
    :param surrogates: the surrogates after the step (before it when rejected)
    """

    accepted: bool
    step_fraction: float
    surrogates: Surrogates


class CostTrustRegionAlgorithm(CostOnPolicyAlgorithm, TRPO):
    """TRPO with the cost machinery: the pieces a trust-region CMDP method is written with (see the module)."""

    def _policy_batch(self) -> CostRolloutBufferSamples:
        """The whole rollout in one batch, sub-sampled by ``sub_sampling_factor``."""
        batch = next(self.rollout_buffer.get(batch_size=None))
        return subsample(batch, self.sub_sampling_factor)

    def _old_distribution(self, batch: CostRolloutBufferSamples) -> Distribution:
        """The current policy's distribution on the batch, frozen (``pi_old``)."""
        with th.no_grad():
            # get_distribution returns the policy's one distribution object, refilled at every call: copy it.
            return copy.copy(self.policy.get_distribution(batch.observations))

    def _freeze_rollout(self, cost_penalty: float = 0.0) -> FrozenRollout:
        """
        The rollout buffer's contents as the step uses them. The reward advantages are the Lagrangian advantage
        ``(A_R - lambda A_C) / (1 + lambda)`` with ``lambda = cost_penalty``, so 0 gives ``A_R`` itself; with
        ``normalize_advantage``, ``A_R`` is standardised and ``A_C`` centred over the whole rollout first.
        The cost advantages are always centred and never scaled, to keep the units of the constraint.

        :param cost_penalty: ``lambda`` (``TRPOLagrangian``'s multiplier; 0 for ``CPO``)
        """
        statistics = self.rollout_buffer.advantage_statistics()
        batch = self._policy_batch()
        return FrozenRollout(
            batch=batch,
            advantages=penalised_advantage(
                batch.advantages, batch.cost_advantages, cost_penalty, statistics, normalize=self.normalize_advantage
            ),
            cost_advantages=statistics.centre(batch.cost_advantages),
            old_distribution=self._old_distribution(batch),
        )

    def _surrogates(self, rollout: FrozenRollout) -> Surrogates:
        """
        :param rollout: from :meth:`_freeze_rollout`
        :return: the surrogates at the current parameters
        """
        batch = rollout.batch
        distribution = self.policy.get_distribution(batch.observations)
        log_prob = distribution.log_prob(self._actions_for_distribution(batch.actions))
        ratio = th.exp(log_prob - batch.old_log_prob)
        return Surrogates(
            objective=(rollout.advantages * ratio).mean(),
            cost=(rollout.cost_advantages * ratio).mean(),
            kl=kl_divergence(distribution, rollout.old_distribution).mean(),
        )

    def _kl_gradient(self, kl: th.Tensor) -> tuple[list[nn.Parameter], th.Tensor]:
        """
        The parameters the policy's distribution depends on (those with a KL gradient) and the flat KL
        gradient ``(P,)`` with its graph, for Fisher-vector products.

        :param kl: the mean KL at the current (= old) parameters
        """
        parameters = [parameter for parameter in self.policy.parameters() if parameter.requires_grad]
        gradients = th.autograd.grad(kl, parameters, create_graph=True, allow_unused=True)
        actor_parameters = [
            parameter for parameter, gradient in zip(parameters, gradients, strict=True) if gradient is not None
        ]
        kl_gradient = th.cat([gradient.reshape(-1) for gradient in gradients if gradient is not None])
        return actor_parameters, kl_gradient

    @staticmethod
    def _flat_gradient(output: th.Tensor, parameters: list[nn.Parameter]) -> th.Tensor:
        """``d output / d parameters`` as one ``(P,)`` vector (zeros where ``output`` does not depend on a parameter)."""
        gradients = th.autograd.grad(output, parameters, retain_graph=True, allow_unused=True)
        return th.cat(
            [
                (th.zeros_like(parameter) if gradient is None else gradient).reshape(-1)
                for parameter, gradient in zip(parameters, gradients, strict=True)
            ]
        )

    def _fisher_product(self, parameters: list[nn.Parameter], kl_gradient: th.Tensor) -> Callable[[th.Tensor], th.Tensor]:
        """``x -> (H + damping I) x`` by double back-propagation through the KL (sb3-contrib TRPO's product)."""
        return partial(self.hessian_vector_product, parameters, kl_gradient, retain_graph=True)

    @staticmethod
    def _set_parameters(parameters: list[nn.Parameter], originals: list[th.Tensor], step: th.Tensor) -> None:
        """``theta <- theta_old + step`` for the flat ``step`` ``(P,)``."""
        start = 0
        for parameter, original in zip(parameters, originals, strict=True):
            n_values = parameter.numel()
            parameter.data.copy_(original + step[start : start + n_values].view_as(parameter))
            start += n_values

    def _line_search(
        self,
        parameters: list[nn.Parameter],
        full_step: th.Tensor,
        evaluate: Callable[[], Surrogates],
        accept: Callable[[Surrogates], bool],
        before: Surrogates,
    ) -> LineSearchResult:
        """
        Backtracking line search: try ``theta_old + f * full_step`` for ``f = 1, s, s^2, ...`` (``s`` the
        shrinking factor, ``line_search_max_iter`` tries) until ``accept`` holds; restore ``theta_old`` otherwise.

        :param parameters: the actor parameters
        :param full_step: ``(P,)`` the full step
        :param evaluate: the surrogates at the current parameters (called without gradients)
        :param accept: the acceptance test
        :param before: the surrogates at ``theta_old`` (returned on rejection)
        """
        originals = [parameter.detach().clone() for parameter in parameters]
        fraction = 1.0
        with th.no_grad():
            for _ in range(self.line_search_max_iter):
                self._set_parameters(parameters, originals, fraction * full_step)
                surrogates = evaluate()
                if accept(surrogates):
                    return LineSearchResult(accepted=True, step_fraction=fraction, surrogates=surrogates)
                fraction *= self.line_search_shrinking_factor
            self._set_parameters(parameters, originals, th.zeros_like(full_step))
        return LineSearchResult(accepted=False, step_fraction=0.0, surrogates=before)

    def _train_critics(self, actor_parameters: list[nn.Parameter]) -> dict[str, float]:
        """
        ``n_critic_updates`` epochs of minibatch regression of ``V`` on the reward returns and ``V_C`` on the
        cost returns. As in TRPO, the actor's parameters (shared features included) are left alone: the
        trust region bounds their change.

        :param actor_parameters: parameters not to update
        :return: mean ``value_loss`` and ``cost_value_loss``
        """
        value_losses, cost_value_losses = [], []
        for _ in range(self.n_critic_updates):
            for batch in self.rollout_buffer.get(self.batch_size):
                values, cost_values = self.policy.predict_values_and_costs(batch.observations)
                value_loss = F.mse_loss(batch.returns, values.flatten())
                cost_value_loss = F.mse_loss(batch.cost_returns, cost_values.flatten())
                self.policy.optimizer.zero_grad()
                (value_loss + cost_value_loss).backward()  # type: ignore[no-untyped-call]
                for parameter in actor_parameters:
                    parameter.grad = None
                self.policy.optimizer.step()
                value_losses.append(value_loss.item())
                cost_value_losses.append(cost_value_loss.item())
        return {"value_loss": float(np.mean(value_losses)), "cost_value_loss": float(np.mean(cost_value_losses))}

    def _record_common(self, critic_losses: dict[str, float], search: LineSearchResult) -> None:
        """Log what both trust-region methods share (``train/<key>``)."""
        buffer = self.rollout_buffer
        for key, value in critic_losses.items():
            self.logger.record(f"train/{key}", value)
        self.logger.record("train/policy_objective", search.surrogates.objective.item())
        self.logger.record("train/cost_surrogate", search.surrogates.cost.item())
        self.logger.record("train/kl_divergence_loss", search.surrogates.kl.item() if search.accepted else 0.0)
        self.logger.record("train/is_line_search_success", float(search.accepted))
        self.logger.record("train/step_fraction", search.step_fraction)
        self.logger.record("train/explained_variance", explained_variance(buffer.values.flatten(), buffer.returns.flatten()))
        self.logger.record(
            "train/cost_explained_variance", explained_variance(buffer.cost_values.flatten(), buffer.cost_returns.flatten())
        )
        if hasattr(self.policy, "log_std"):
            self.logger.record("train/std", th.exp(self.policy.log_std).mean().item())
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")


__all__ = ["CostTrustRegionAlgorithm", "FrozenRollout", "LineSearchResult", "Surrogates"]
