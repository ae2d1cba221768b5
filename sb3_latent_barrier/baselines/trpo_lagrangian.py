"""
:class:`TRPOLagrangian`: TRPO (Schulman et al. 2015) on the Lagrangian of the CMDP, as the
TRPO-Lagrangian baseline of Safety Gym (Ray et al. 2019).

Each update moves the Lagrange multiplier as :class:`~sb3_latent_barrier.baselines.PPOLagrangian`
does, then takes TRPO's natural-gradient step (conjugate gradient on the Fisher matrix, step
length from the KL radius, backtracking line search) on the surrogate of the penalised advantage
``(A_R - lambda A_C) / (1 + lambda)``, and regresses both critics.
"""

from __future__ import annotations

from typing import Any, ClassVar, TypeVar

import numpy as np
import torch as th
from sb3_contrib.common.utils import conjugate_gradient_solver
from stable_baselines3.common.buffers import RolloutBuffer
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, Schedule

from sb3_latent_barrier.baselines.policies import CnnPolicy, CostActorCriticPolicy, MlpPolicy, MultiInputPolicy
from sb3_latent_barrier.baselines.trust_region import CostTrustRegionAlgorithm, Surrogates

SelfTRPOLagrangian = TypeVar("SelfTRPOLagrangian", bound="TRPOLagrangian")


class TRPOLagrangian(CostTrustRegionAlgorithm):
    """
    TRPO-Lagrangian. The arguments up to ``sub_sampling_factor`` are sb3-contrib TRPO's; the cost arguments
    follow and are :class:`~sb3_latent_barrier.baselines.PPOLagrangian`'s.

    :param policy: ``"MlpPolicy"``, ``"CnnPolicy"``, ``"MultiInputPolicy"`` or a :class:`CostActorCriticPolicy` class
    :param env: the environment or its id; it must put the per-step cost in ``info["cost"]``
    :param learning_rate: learning rate of the critics (float or schedule)
    :param n_steps: steps per env per rollout
    :param batch_size: minibatch size of the critic regression
    :param gamma: discount, for rewards and costs
    :param cg_max_steps: conjugate-gradient iterations
    :param cg_damping: damping added to the Fisher matrix
    :param line_search_shrinking_factor: backtracking factor
    :param line_search_max_iter: backtracking tries
    :param n_critic_updates: epochs of critic regression per update
    :param gae_lambda: GAE ``lambda``, for rewards and costs
    :param use_sde: generalised State-Dependent Exploration
    :param sde_sample_freq: gSDE noise resampling period
    :param rollout_buffer_class: a :class:`CostRolloutBuffer` subclass (chosen from the observation space if None)
    :param rollout_buffer_kwargs: extra buffer arguments
    :param normalize_advantage: standardise the reward advantages and centre the cost advantages over the rollout
    :param target_kl: ``delta``, the KL radius of the trust region
    :param sub_sampling_factor: use one sample in this many for the policy step
    :param cost_limit: ``d``, the per-episode cost limit (Safety Gym: 25)
    :param lagrange_multiplier_update: ``"gradient"`` (projected gradient ascent) or ``"pid"`` (Stooke et al. 2020)
    :param initial_lagrange_multiplier: ``lambda`` before the first update
    :param lagrangian_learning_rate: step size of the gradient rule per unit of episode cost above the limit
    :param pid_gains: ``(K_P, K_I, K_D)`` of the PID rule
    :param pid_smoothing: EMA weight of the past in the PID rule's P and D inputs
    :param max_lagrange_multiplier: upper bound on ``lambda`` (None: unbounded)
    :param stats_window_size: episodes averaged for the rollout logs
    :param tensorboard_log: TensorBoard log folder
    :param policy_kwargs: extra policy arguments
    :param verbose: 0, 1 (info) or 2 (debug)
    :param seed: random seed
    :param device: ``"auto"``, ``"cpu"`` or ``"cuda"``
    :param _init_setup_model: build the networks at construction (False only for ``load``)
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {
        "MlpPolicy": MlpPolicy,
        "CnnPolicy": CnnPolicy,
        "MultiInputPolicy": MultiInputPolicy,
    }
    policy: CostActorCriticPolicy

    def __init__(
        self,
        policy: str | type[CostActorCriticPolicy],
        env: GymEnv | str,
        learning_rate: float | Schedule = 1e-3,
        n_steps: int = 2048,
        batch_size: int = 128,
        gamma: float = 0.99,
        cg_max_steps: int = 15,
        cg_damping: float = 0.1,
        line_search_shrinking_factor: float = 0.8,
        line_search_max_iter: int = 10,
        n_critic_updates: int = 10,
        gae_lambda: float = 0.95,
        use_sde: bool = False,
        sde_sample_freq: int = -1,
        rollout_buffer_class: type[RolloutBuffer] | None = None,
        rollout_buffer_kwargs: dict[str, Any] | None = None,
        normalize_advantage: bool = True,
        target_kl: float = 0.01,
        sub_sampling_factor: int = 1,
        cost_limit: float = 25.0,
        lagrange_multiplier_update: str = "gradient",
        initial_lagrange_multiplier: float = 0.0,
        lagrangian_learning_rate: float = 0.01,
        pid_gains: tuple[float, float, float] | list[float] = (0.1, 0.01, 0.01),
        pid_smoothing: float = 0.95,
        max_lagrange_multiplier: float | None = None,
        stats_window_size: int = 100,
        tensorboard_log: str | None = None,
        policy_kwargs: dict[str, Any] | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "auto",
        _init_setup_model: bool = True,
    ) -> None:
        super().__init__(
            policy,
            env,
            learning_rate=learning_rate,
            n_steps=n_steps,
            batch_size=batch_size,
            gamma=gamma,
            cg_max_steps=cg_max_steps,
            cg_damping=cg_damping,
            line_search_shrinking_factor=line_search_shrinking_factor,
            line_search_max_iter=line_search_max_iter,
            n_critic_updates=n_critic_updates,
            gae_lambda=gae_lambda,
            use_sde=use_sde,
            sde_sample_freq=sde_sample_freq,
            rollout_buffer_class=rollout_buffer_class,
            rollout_buffer_kwargs=rollout_buffer_kwargs,
            normalize_advantage=normalize_advantage,
            target_kl=target_kl,
            sub_sampling_factor=sub_sampling_factor,
            stats_window_size=stats_window_size,
            tensorboard_log=tensorboard_log,
            policy_kwargs=policy_kwargs,
            verbose=verbose,
            seed=seed,
            device=device,
            _init_setup_model=False,
        )
        self._init_cost_machinery(cost_limit)
        self._init_lagrange_multiplier(
            update=lagrange_multiplier_update,
            initial_value=initial_lagrange_multiplier,
            learning_rate=lagrangian_learning_rate,
            pid_gains=pid_gains,
            pid_smoothing=pid_smoothing,
            max_value=max_lagrange_multiplier,
        )
        if _init_setup_model:
            self._setup_model()

    def train(self) -> None:
        """One TRPO-Lagrangian update: multiplier step, natural-gradient step on the penalised surrogate, critics."""
        self.policy.set_training_mode(True)
        self._update_learning_rate(self.policy.optimizer)
        multiplier = self._update_lagrange_multiplier()
        rollout = self._freeze_rollout(cost_penalty=multiplier)

        def evaluate() -> Surrogates:
            return self._surrogates(rollout)

        before = evaluate()
        parameters, kl_gradient = self._kl_gradient(before.kl)
        fisher_product = self._fisher_product(parameters, kl_gradient)
        gradient = self._flat_gradient(before.objective, parameters)
        # Natural gradient H^-1 g, scaled to the trust region's boundary 0.5 x^T H x = delta.
        direction = conjugate_gradient_solver(fisher_product, gradient, max_iter=self.cg_max_steps)
        curvature = float(th.dot(direction, fisher_product(direction)))
        step_size = float(np.sqrt(2.0 * self.target_kl / max(curvature, 1e-12)))

        def accept(surrogates: Surrogates) -> bool:
            return bool(surrogates.kl < self.target_kl and surrogates.objective > before.objective)

        search = self._line_search(parameters, step_size * direction, evaluate, accept, before)
        self._n_updates += 1
        critic_losses = self._train_critics(parameters)
        self._record_common(critic_losses, search)

    def learn(
        self: SelfTRPOLagrangian,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 1,
        tb_log_name: str = "TRPOLagrangian",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfTRPOLagrangian:
        return super().learn(
            total_timesteps=total_timesteps,
            callback=callback,
            log_interval=log_interval,
            tb_log_name=tb_log_name,
            reset_num_timesteps=reset_num_timesteps,
            progress_bar=progress_bar,
        )


__all__ = ["TRPOLagrangian"]
