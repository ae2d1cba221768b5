"""
The policy of :class:`~sb3_latent_barrier.LatentBarrierAgent`: it owns the world model, the
actor, the critics and the latent barrier, and acts from pixels by filtering observations
through the RSSM while carrying the latent state ``(h, z, previous action)`` between calls.

The recurrent state handed to and returned by :meth:`LatentBarrierPolicy.predict` is a tuple
of numpy arrays ``(deter (n, D_h), stoch (n, D_z), action (n, A))``, as sb3-contrib's recurrent
policies do, so ``evaluate_policy``, ``EvalCallback`` and rl_zoo3's enjoy drive it correctly.
"""

from __future__ import annotations

import copy
from typing import Any, NamedTuple

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.preprocessing import is_image_space
from stable_baselines3.common.type_aliases import PyTorchObs, Schedule

from sb3_latent_barrier.barrier import BarrierNetwork
from sb3_latent_barrier.behavior import Actor, Critic
from sb3_latent_barrier.world_model import RSSMState, WorldModel, features_of


class LatentState(NamedTuple):
    """What the agent carries between environment steps, per env: ``(h_{t-1}, z_{t-1}, a_{t-1})``."""

    deter: th.Tensor  # (n_envs, D_h)
    stoch: th.Tensor  # (n_envs, D_z)
    action: th.Tensor  # (n_envs, A), scaled to [-1, 1]


class LatentBarrierPolicy(BasePolicy):
    """World model + actor + critic + cost critic + latent barrier.

    :param observation_space: observation space (images channel-first uint8, vectors, or a Dict of both)
    :param action_space: a bounded continuous ``Box``
    :param lr_schedule: learning-rate schedule of the world model
    :param cnn_depth: conv depth of encoder and decoder (Dreamer: 32)
    :param deter_size: GRU state size ``D_h`` (PlaNet / the paper's code: 200)
    :param stoch_size: Gaussian latent size ``D_z`` (30)
    :param hidden_size: width of every MLP (200)
    :param min_std: latent std floor (PlaNet: 0.1)
    :param actor_learning_rate: learning rate of the actor and barrier optimizer (the paper's code: 8e-5)
    :param barrier_learning_rate: learning rate of the barrier, a second parameter group of the actor's
        optimizer; ``None`` trains it at ``actor_learning_rate`` in one group (the paper's code)
    :param critic_learning_rate: learning rate of the critics (the paper's code: 8e-5)
    :param optimizer_class: optimizer of all three parts
    :param optimizer_kwargs: extra optimizer arguments (default ``eps=1e-7``, the paper's code)
    """

    expected_observations = "any"
    lagrange_multiplier: th.Tensor

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        lr_schedule: Schedule,
        cnn_depth: int = 32,
        deter_size: int = 200,
        stoch_size: int = 30,
        hidden_size: int = 200,
        min_std: float = 0.1,
        actor_learning_rate: float = 8e-5,
        barrier_learning_rate: float | None = None,
        critic_learning_rate: float = 8e-5,
        optimizer_class: type[th.optim.Optimizer] = th.optim.Adam,
        optimizer_kwargs: dict[str, Any] | None = None,
    ) -> None:
        if optimizer_kwargs is None:
            optimizer_kwargs = {"eps": 1e-7}
        super().__init__(
            observation_space,
            action_space,
            optimizer_class=optimizer_class,
            optimizer_kwargs=optimizer_kwargs,
            squash_output=True,
        )
        self.check_spaces(observation_space, action_space)
        self.cnn_depth = cnn_depth
        self.deter_size = deter_size
        self.stoch_size = stoch_size
        self.hidden_size = hidden_size
        self.min_std = min_std
        self.actor_learning_rate = actor_learning_rate
        self.critic_learning_rate = critic_learning_rate
        self.barrier_learning_rate = barrier_learning_rate
        self._build(lr_schedule)

    @classmethod
    def check_spaces(cls, observation_space: spaces.Space, action_space: spaces.Space) -> None:
        """Raise an error naming the problem and the fix when the spaces do not suit this policy."""
        if not isinstance(action_space, spaces.Box):
            raise TypeError(
                f"LatentBarrierAgent needs a continuous Box action space, got {action_space}; "
                "discrete actions are not supported (use a continuous-control env, or PPO / DQN for discrete ones)."
            )
        if not (np.all(np.isfinite(action_space.low)) and np.all(np.isfinite(action_space.high))):
            raise ValueError(
                f"The action space {action_space} has infinite bounds; the actor's tanh output is scaled to the bounds, "
                "so give the env finite action bounds (e.g. gymnasium.wrappers.RescaleAction or ClipAction)."
            )
        if cls.expected_observations == "image" and not is_image_space(observation_space, check_channels=False):
            raise ValueError(
                f"CnnPolicy needs image observations (a uint8 Box of shape (H, W, C) or (C, H, W)), got {observation_space}; "
                "use 'MlpPolicy' for vector observations or 'MultiInputPolicy' for a Dict."
            )
        if cls.expected_observations == "vector" and (
            not isinstance(observation_space, spaces.Box) or len(observation_space.shape) != 1
        ):
            raise ValueError(
                f"MlpPolicy needs a flat vector Box observation space, got {observation_space}; "
                "use 'CnnPolicy' for images or 'MultiInputPolicy' for a Dict."
            )
        if cls.expected_observations == "dict" and not isinstance(observation_space, spaces.Dict):
            raise ValueError(
                f"MultiInputPolicy needs a Dict observation space, got {observation_space}; "
                "use 'CnnPolicy' for images or 'MlpPolicy' for vectors."
            )
        subspaces = observation_space.spaces.values() if isinstance(observation_space, spaces.Dict) else [observation_space]
        for subspace in subspaces:
            if not isinstance(subspace, spaces.Box) or (
                len(subspace.shape) != 1 and not is_image_space(subspace, check_channels=False)
            ):
                raise ValueError(
                    f"Unsupported observation space {subspace}: use uint8 images (H, W, C) or flat float vectors "
                    "(flatten other spaces with gymnasium.wrappers.FlattenObservation)."
                )

    def _build(self, lr_schedule: Schedule) -> None:
        action_dim = int(np.prod(self.action_space.shape))  # type: ignore[arg-type]
        self.world_model = WorldModel(
            self.observation_space,
            action_dim=action_dim,
            cnn_depth=self.cnn_depth,
            deter_size=self.deter_size,
            stoch_size=self.stoch_size,
            hidden_size=self.hidden_size,
            min_std=self.min_std,
        )
        features_dim = self.world_model.features_dim
        self.actor = Actor(features_dim, action_dim, hidden_size=self.hidden_size)
        self.critic = Critic(features_dim, hidden_size=self.hidden_size)
        self.cost_critic = Critic(features_dim, hidden_size=self.hidden_size)
        self.barrier = BarrierNetwork(features_dim, hidden_size=self.hidden_size)
        self.critic_target = copy.deepcopy(self.critic)
        self.cost_critic_target = copy.deepcopy(self.cost_critic)
        self.critic_target.requires_grad_(False)
        self.cost_critic_target.requires_grad_(False)
        self.register_buffer("lagrange_multiplier", th.zeros(()))

        self.world_model_optimizer = self.optimizer_class(
            self.world_model.parameters(),
            lr=lr_schedule(1),
            **self.optimizer_kwargs,  # type: ignore[call-arg]
        )
        if self.barrier_learning_rate is None:
            actor_groups: list[dict[str, Any]] = [{"params": [*self.actor.parameters(), *self.barrier.parameters()]}]
        else:
            actor_groups = [
                {"params": list(self.actor.parameters())},
                {"params": list(self.barrier.parameters()), "lr": self.barrier_learning_rate},
            ]
        self.actor_optimizer = self.optimizer_class(
            actor_groups,
            lr=self.actor_learning_rate,
            **self.optimizer_kwargs,  # type: ignore[call-arg]
        )
        self.critic_optimizer = self.optimizer_class(
            [*self.critic.parameters(), *self.cost_critic.parameters()],
            lr=self.critic_learning_rate,
            **self.optimizer_kwargs,  # type: ignore[call-arg]
        )
        # SB3's learning-rate schedule updates ``policy.optimizer``: the world model's.
        self.optimizer = self.world_model_optimizer

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(
            cnn_depth=self.cnn_depth,
            deter_size=self.deter_size,
            stoch_size=self.stoch_size,
            hidden_size=self.hidden_size,
            min_std=self.min_std,
            actor_learning_rate=self.actor_learning_rate,
            critic_learning_rate=self.critic_learning_rate,
            barrier_learning_rate=self.barrier_learning_rate,
            optimizer_class=self.optimizer_class,
            optimizer_kwargs=self.optimizer_kwargs,
            lr_schedule=self._dummy_schedule,
        )
        return data

    def compile_targets(self) -> list[tuple[th.nn.Module, str]]:
        """The callables that ``LatentBarrierAgent(torch_compile=True)`` compiles for its updates: the RSSM step
        (GRU cell, prior, posterior), the MLP heads (reward, safety predictor, continuation, critics and their
        targets, barrier), the image encoder and decoder. ``benchmarks/compile_speed.py`` measures each group; the
        actor's sample stays eager, where compiling it did not pay.

        :return: ``(owner, attribute)`` pairs; compiling sets ``owner.attribute`` to the compiled callable
        """
        rssm = self.world_model.rssm
        heads: list[th.nn.Module] = [
            self.world_model.reward_head,
            self.world_model.cost_head,
            self.world_model.continue_head,
            self.critic,
            self.critic_target,
            self.cost_critic,
            self.cost_critic_target,
            self.barrier,
        ]
        modules = [*heads, self.world_model.encoder, self.world_model.decoder]
        return [(rssm, "recurrent"), (rssm, "prior"), (rssm, "posterior")] + [(module, "forward") for module in modules]

    @property
    def action_dim(self) -> int:
        return int(np.prod(self.action_space.shape))  # type: ignore[arg-type]

    def initial_state(self, n_envs: int) -> LatentState:
        """The all-zero latent state of ``n_envs`` fresh episodes."""
        rssm_state = self.world_model.rssm.initial_state(n_envs, self.device)
        return LatentState(rssm_state.deter, rssm_state.stoch, th.zeros(n_envs, self.action_dim, device=self.device))

    def step(
        self,
        observations: PyTorchObs,
        state: LatentState,
        episode_start: th.Tensor,
        deterministic: bool = False,
    ) -> tuple[th.Tensor, RSSMState]:
        """One filtering step and an action: ``s_t ~ q(. | s_{t-1}, a_{t-1}, o_t)``, ``a_t ~ pi(. | s_t)``.

        :param observations: ``(n, ...)`` (images channel-first uint8)
        :param state: the previous latent state (zeroed where ``episode_start``)
        :param episode_start: ``(n,)``, 1 where ``observations`` is the first of an episode
        :param deterministic: take the posterior mean and the actor's mode instead of samples
        :return: the action scaled to ``[-1, 1]`` ``(n, A)`` and the new RSSM state
        """
        keep = (1.0 - episode_start.float().to(self.device)).unsqueeze(-1)
        previous = RSSMState(deter=state.deter * keep, stoch=state.stoch * keep)
        embedding = self.world_model.encode(observations)
        rssm_state, _, _ = self.world_model.rssm.observe_step(
            previous, state.action * keep, embedding, sample=not deterministic
        )
        action = self.actor(features_of(rssm_state), deterministic=deterministic)
        return action, rssm_state

    def _predict(self, observation: PyTorchObs, deterministic: bool = False) -> th.Tensor:
        """The action for observations taken as the first of their episodes (no history)."""
        n_envs = next(iter(observation.values())).shape[0] if isinstance(observation, dict) else observation.shape[0]
        action, _ = self.step(observation, self.initial_state(n_envs), th.ones(n_envs), deterministic=deterministic)
        return action

    def predict(
        self,
        observation: np.ndarray | dict[str, np.ndarray],
        state: tuple[np.ndarray, ...] | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, tuple[np.ndarray, ...] | None]:
        """Action and next recurrent state, as sb3-contrib's recurrent policies.

        :param observation: one observation or a batch of ``n``
        :param state: ``None`` at the start, then the state this method returned
        :param episode_start: ``(n,)`` bools, True where the observation starts an episode (resets the state)
        :param deterministic: the actor's mode instead of a sample
        :return: the action in the env's bounds and the new state ``(deter, stoch, action)``
        """
        self.set_training_mode(False)
        obs_tensor, vectorized_env = self.obs_to_tensor(observation)
        first = next(iter(obs_tensor.values())) if isinstance(obs_tensor, dict) else obs_tensor
        n_envs = first.shape[0]
        if state is None:
            latent = self.initial_state(n_envs)
            starts = th.ones(n_envs)
        else:
            latent = LatentState(*(th.as_tensor(np.asarray(part), dtype=th.float32, device=self.device) for part in state))
            if latent.deter.shape != (n_envs, self.deter_size):
                raise ValueError(
                    f"The state holds {latent.deter.shape[0]} envs' latents but {n_envs} observations were given; "
                    "pass the state returned by the previous predict() call for the same envs, or state=None."
                )
            starts = th.zeros(n_envs) if episode_start is None else th.as_tensor(np.asarray(episode_start), dtype=th.float32)
        with th.no_grad():
            action, rssm_state = self.step(obs_tensor, latent, starts.reshape(n_envs), deterministic=deterministic)
        scaled = action.cpu().numpy().reshape((n_envs, *self.action_space.shape))  # type: ignore[misc]
        new_state = (rssm_state.deter.cpu().numpy(), rssm_state.stoch.cpu().numpy(), scaled.reshape(n_envs, -1).copy())
        actions = self.unscale_action(scaled)
        if not vectorized_env:
            actions = actions.squeeze(axis=0)
        return actions, new_state


class CnnPolicy(LatentBarrierPolicy):
    """:class:`LatentBarrierPolicy` for image observations."""

    expected_observations = "image"


class MlpPolicy(LatentBarrierPolicy):
    """:class:`LatentBarrierPolicy` for flat vector observations."""

    expected_observations = "vector"


class MultiInputPolicy(LatentBarrierPolicy):
    """:class:`LatentBarrierPolicy` for a Dict of images and vectors."""

    expected_observations = "dict"


__all__ = ["CnnPolicy", "LatentBarrierPolicy", "LatentState", "MlpPolicy", "MultiInputPolicy"]
