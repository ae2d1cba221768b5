"""
Actor-critic policies with a cost critic ``V_C(s)`` beside SB3's reward critic ``V(s)``, for the
CMDP baselines (PPO-Lagrangian, TRPO-Lagrangian, CPO).

The cost critic is a network of its own (hidden layers of the ``vf`` part of ``net_arch``, then a
linear output), as in Safety Gym's baselines (Ray et al. 2019) and OmniSafe, fed with the critic's
features (the shared features extractor when ``share_features_extractor``, SB3's default).
"""

from __future__ import annotations

from functools import partial
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import ActorCriticPolicy
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor, CombinedExtractor, NatureCNN
from stable_baselines3.common.type_aliases import PyTorchObs, Schedule
from torch import nn


class CostActorCriticPolicy(ActorCriticPolicy):
    """
    SB3's :class:`~stable_baselines3.common.policies.ActorCriticPolicy` plus ``cost_value_net``, the cost
    critic ``V_C(s)``; every constructor argument is ActorCriticPolicy's (see there).

    The cost critic has the hidden layers of ``net_arch``'s ``vf`` part and reads the critic's features.
    """

    cost_value_net: nn.Sequential

    def _cost_critic_arch(self) -> list[int]:
        if isinstance(self.net_arch, dict):
            return list(self.net_arch.get("vf", []))
        return list(self.net_arch)

    def _build(self, lr_schedule: Schedule) -> None:
        super()._build(lr_schedule)
        layers: list[nn.Module] = []
        last_width = self.features_dim
        for width in self._cost_critic_arch():
            layers += [nn.Linear(last_width, width), self.activation_fn()]
            last_width = width
        output = nn.Linear(last_width, 1)
        self.cost_value_net = nn.Sequential(*layers, output).to(self.device)
        if self.ortho_init:
            # The gains of SB3's critic: sqrt(2) for hidden layers, 1 for the value output.
            self.cost_value_net.apply(partial(self.init_weights, gain=np.sqrt(2)))
            output.apply(partial(self.init_weights, gain=1.0))
        # Rebuilt so that it also holds the cost critic's parameters.
        self.optimizer = self.optimizer_class(self.parameters(), lr=lr_schedule(1), **self.optimizer_kwargs)  # type: ignore[call-arg]

    def _actor_critic_features(self, obs: PyTorchObs) -> tuple[th.Tensor, th.Tensor]:
        features = self.extract_features(obs)
        if self.share_features_extractor:
            assert isinstance(features, th.Tensor)
            return features, features
        assert isinstance(features, tuple)
        return features

    def forward_with_costs(
        self, obs: PyTorchObs, deterministic: bool = False
    ) -> tuple[th.Tensor, th.Tensor, th.Tensor, th.Tensor]:
        """
        One pass through actor, critic and cost critic (what collection needs).

        :param obs: observations ``(B, ...)``
        :param deterministic: take the distribution's mode
        :return: actions, values ``(B, 1)``, cost values ``(B, 1)`` and log-probabilities ``(B,)``
        """
        pi_features, vf_features = self._actor_critic_features(obs)
        latent_pi = self.mlp_extractor.forward_actor(pi_features)
        latent_vf = self.mlp_extractor.forward_critic(vf_features)
        distribution = self._get_action_dist_from_latent(latent_pi)
        actions = distribution.get_actions(deterministic=deterministic)
        log_prob = distribution.log_prob(actions)
        actions = actions.reshape((-1, *self.action_space.shape))  # type: ignore[misc]
        return actions, self.value_net(latent_vf), self.cost_value_net(vf_features), log_prob

    def evaluate_actions_with_costs(
        self, obs: PyTorchObs, actions: th.Tensor
    ) -> tuple[th.Tensor, th.Tensor, th.Tensor, th.Tensor | None]:
        """
        :param obs: observations ``(B, ...)``
        :param actions: actions ``(B, ...)``
        :return: values ``(B, 1)``, cost values ``(B, 1)``, log-probabilities ``(B,)`` and entropies ``(B,)`` (or None)
        """
        pi_features, vf_features = self._actor_critic_features(obs)
        latent_pi = self.mlp_extractor.forward_actor(pi_features)
        latent_vf = self.mlp_extractor.forward_critic(vf_features)
        distribution = self._get_action_dist_from_latent(latent_pi)
        return (
            self.value_net(latent_vf),
            self.cost_value_net(vf_features),
            distribution.log_prob(actions),
            distribution.entropy(),
        )

    def predict_values_and_costs(self, obs: PyTorchObs) -> tuple[th.Tensor, th.Tensor]:
        """
        :param obs: observations ``(B, ...)``
        :return: ``V(s)`` and ``V_C(s)``, ``(B, 1)`` each
        """
        # BasePolicy's extraction with the critic's extractor (ActorCriticPolicy's would run both when not shared).
        features = super(ActorCriticPolicy, self).extract_features(obs, self.vf_features_extractor)
        return self.value_net(self.mlp_extractor.forward_critic(features)), self.cost_value_net(features)

    def predict_cost_values(self, obs: PyTorchObs) -> th.Tensor:
        """
        :param obs: observations ``(B, ...)``
        :return: ``V_C(s)``, ``(B, 1)``
        """
        return self.predict_values_and_costs(obs)[1]


class CostActorCriticCnnPolicy(CostActorCriticPolicy):
    """:class:`CostActorCriticPolicy` on images: SB3's NatureCNN features extractor by default.

    :param observation_space: observation space (images)
    :param action_space: action space
    :param lr_schedule: learning-rate schedule
    :param features_extractor_class: features extractor (NatureCNN)
    :param kwargs: ActorCriticPolicy's other keyword arguments
    """

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        lr_schedule: Schedule,
        features_extractor_class: type[BaseFeaturesExtractor] = NatureCNN,
        **kwargs: Any,
    ):
        super().__init__(
            observation_space, action_space, lr_schedule, features_extractor_class=features_extractor_class, **kwargs
        )


class MultiInputCostActorCriticPolicy(CostActorCriticPolicy):
    """:class:`CostActorCriticPolicy` on ``Dict`` observations: SB3's CombinedExtractor by default.

    :param observation_space: observation space (a ``Dict``)
    :param action_space: action space
    :param lr_schedule: learning-rate schedule
    :param features_extractor_class: features extractor (CombinedExtractor)
    :param kwargs: ActorCriticPolicy's other keyword arguments
    """

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        lr_schedule: Schedule,
        features_extractor_class: type[BaseFeaturesExtractor] = CombinedExtractor,
        **kwargs: Any,
    ):
        super().__init__(
            observation_space, action_space, lr_schedule, features_extractor_class=features_extractor_class, **kwargs
        )


MlpPolicy = CostActorCriticPolicy
CnnPolicy = CostActorCriticCnnPolicy
MultiInputPolicy = MultiInputCostActorCriticPolicy

__all__ = [
    "CnnPolicy",
    "CostActorCriticCnnPolicy",
    "CostActorCriticPolicy",
    "MlpPolicy",
    "MultiInputCostActorCriticPolicy",
    "MultiInputPolicy",
]
