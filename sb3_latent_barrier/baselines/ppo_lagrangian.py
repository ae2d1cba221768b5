"""
:class:`PPOLagrangian`: PPO (Schulman et al. 2017) on the Lagrangian of the CMDP, as the
PPO-Lagrangian baseline of Safety Gym (Ray et al. 2019).

Each update first moves the Lagrange multiplier ``lambda`` against the cost limit ``d`` on the mean
episode cost of the last rollout (plain gradient ascent or the PID rule of Stooke et al. 2020),
then runs PPO's clipped surrogate on the penalised advantage
``(A_R - lambda A_C) / (1 + lambda)`` (reward advantages standardised and cost advantages centred
over the rollout), and regresses both critics, ``V`` on the reward returns and ``V_C`` on the cost
returns, in the same loss.
"""

from __future__ import annotations

from typing import Any, ClassVar, TypeVar

import numpy as np
import torch as th
import torch.nn.functional as F
from stable_baselines3 import PPO
from stable_baselines3.common.buffers import RolloutBuffer
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, Schedule
from stable_baselines3.common.utils import explained_variance

from sb3_latent_barrier.baselines.common import CostOnPolicyAlgorithm
from sb3_latent_barrier.baselines.lagrange import penalised_advantage
from sb3_latent_barrier.baselines.policies import CnnPolicy, CostActorCriticPolicy, MlpPolicy, MultiInputPolicy

SelfPPOLagrangian = TypeVar("SelfPPOLagrangian", bound="PPOLagrangian")


class PPOLagrangian(CostOnPolicyAlgorithm, PPO):
    """
    PPO-Lagrangian. The arguments up to ``target_kl`` are SB3 PPO's; the cost arguments follow.

    :param policy: ``"MlpPolicy"``, ``"CnnPolicy"``, ``"MultiInputPolicy"`` or a :class:`CostActorCriticPolicy` class
    :param env: the environment or its id; it must put the per-step cost in ``info["cost"]``
    :param learning_rate: learning rate (float or schedule)
    :param n_steps: steps per env per rollout
    :param batch_size: minibatch size
    :param n_epochs: epochs over each rollout
    :param gamma: discount, for rewards and costs
    :param gae_lambda: GAE ``lambda``, for rewards and costs
    :param clip_range: PPO's clipping (float or schedule)
    :param clip_range_vf: clipping of both critics' change (None: no clipping)
    :param normalize_advantage: standardise the reward advantages and centre the cost advantages over the rollout
    :param ent_coef: entropy coefficient
    :param vf_coef: weight of the two critic losses
    :param max_grad_norm: gradient clipping
    :param use_sde: generalised State-Dependent Exploration
    :param sde_sample_freq: gSDE noise resampling period
    :param rollout_buffer_class: a :class:`CostRolloutBuffer` subclass (chosen from the observation space if None)
    :param rollout_buffer_kwargs: extra buffer arguments
    :param target_kl: KL early-stopping threshold (None: off)
    :param cost_limit: ``d``, the per-episode cost limit (Safety Gym: 25)
    :param lagrange_multiplier_update: ``"gradient"`` (projected gradient ascent) or ``"pid"`` (Stooke et al. 2020)
    :param initial_lagrange_multiplier: ``lambda`` before the first update
    :param lagrangian_learning_rate: step size of the gradient rule per unit of episode cost above the limit
        (0.01: the integral gain of OmniSafe's PID defaults, which the gradient rule equals)
    :param pid_gains: ``(K_P, K_I, K_D)`` of the PID rule (OmniSafe's defaults: 0.1, 0.01, 0.01)
    :param pid_smoothing: EMA weight of the past in the PID rule's P and D inputs (OmniSafe: 0.95)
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
        learning_rate: float | Schedule = 3e-4,
        n_steps: int = 2048,
        batch_size: int = 64,
        n_epochs: int = 10,
        gamma: float = 0.99,
        gae_lambda: float = 0.95,
        clip_range: float | Schedule = 0.2,
        clip_range_vf: float | Schedule | None = None,
        normalize_advantage: bool = True,
        ent_coef: float = 0.0,
        vf_coef: float = 0.5,
        max_grad_norm: float = 0.5,
        use_sde: bool = False,
        sde_sample_freq: int = -1,
        rollout_buffer_class: type[RolloutBuffer] | None = None,
        rollout_buffer_kwargs: dict[str, Any] | None = None,
        target_kl: float | None = None,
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
            n_epochs=n_epochs,
            gamma=gamma,
            gae_lambda=gae_lambda,
            clip_range=clip_range,
            clip_range_vf=clip_range_vf,
            normalize_advantage=normalize_advantage,
            ent_coef=ent_coef,
            vf_coef=vf_coef,
            max_grad_norm=max_grad_norm,
            use_sde=use_sde,
            sde_sample_freq=sde_sample_freq,
            rollout_buffer_class=rollout_buffer_class,
            rollout_buffer_kwargs=rollout_buffer_kwargs,
            target_kl=target_kl,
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
        """
        One PPO-Lagrangian update on the rollout buffer: the multiplier step, then ``n_epochs`` passes of
        minibatch gradient steps on ``L_clip(penalised advantage) - c_H H + c_V (L_V + L_VC)``.
        """
        self.policy.set_training_mode(True)
        self._update_learning_rate(self.policy.optimizer)
        clip_range = self.clip_range(self._current_progress_remaining)  # type: ignore[operator]
        clip_range_vf = None
        if self.clip_range_vf is not None:
            clip_range_vf = self.clip_range_vf(self._current_progress_remaining)  # type: ignore[operator]
        multiplier = self._update_lagrange_multiplier()
        statistics = self.rollout_buffer.advantage_statistics()

        metrics: dict[str, list[float]] = {
            key: [] for key in ("policy_gradient_loss", "value_loss", "cost_value_loss", "entropy_loss", "clip_fraction")
        }
        approx_kl_divs: list[float] = []
        continue_training = True
        loss = th.zeros(())
        for epoch in range(self.n_epochs):
            approx_kl_divs = []
            for batch in self.rollout_buffer.get(self.batch_size):
                actions = self._actions_for_distribution(batch.actions)
                values, cost_values, log_prob, entropy = self.policy.evaluate_actions_with_costs(batch.observations, actions)
                values, cost_values = values.flatten(), cost_values.flatten()
                advantages = penalised_advantage(
                    batch.advantages, batch.cost_advantages, multiplier, statistics, normalize=self.normalize_advantage
                )
                # PPO's clipped surrogate (Schulman et al. 2017, eq. 7) on the penalised advantage.
                ratio = th.exp(log_prob - batch.old_log_prob)
                policy_loss = -th.min(advantages * ratio, advantages * th.clamp(ratio, 1 - clip_range, 1 + clip_range)).mean()
                if clip_range_vf is not None:
                    values = batch.old_values + th.clamp(values - batch.old_values, -clip_range_vf, clip_range_vf)
                    cost_values = batch.old_cost_values + th.clamp(
                        cost_values - batch.old_cost_values, -clip_range_vf, clip_range_vf
                    )
                value_loss = F.mse_loss(batch.returns, values)
                cost_value_loss = F.mse_loss(batch.cost_returns, cost_values)
                entropy_loss = -th.mean(-log_prob) if entropy is None else -th.mean(entropy)
                loss = policy_loss + self.ent_coef * entropy_loss + self.vf_coef * (value_loss + cost_value_loss)

                metrics["policy_gradient_loss"].append(policy_loss.item())
                metrics["value_loss"].append(value_loss.item())
                metrics["cost_value_loss"].append(cost_value_loss.item())
                metrics["entropy_loss"].append(entropy_loss.item())
                metrics["clip_fraction"].append(th.mean((th.abs(ratio - 1) > clip_range).float()).item())
                with th.no_grad():
                    # The low-variance KL estimate ``E[(r - 1) - log r]`` used by SB3 for early stopping.
                    log_ratio = log_prob - batch.old_log_prob
                    approx_kl_div = th.mean((th.exp(log_ratio) - 1) - log_ratio).item()
                    approx_kl_divs.append(approx_kl_div)
                if self.target_kl is not None and approx_kl_div > 1.5 * self.target_kl:
                    continue_training = False
                    if self.verbose >= 1:
                        print(f"Early stopping at step {epoch} due to reaching max kl: {approx_kl_div:.2f}")
                    break

                self.policy.optimizer.zero_grad()
                loss.backward()  # type: ignore[no-untyped-call]
                th.nn.utils.clip_grad_norm_(self.policy.parameters(), self.max_grad_norm)
                self.policy.optimizer.step()
            self._n_updates += 1
            if not continue_training:
                break

        buffer = self.rollout_buffer
        for key, values_list in metrics.items():
            if values_list:
                self.logger.record(f"train/{key}", float(np.mean(values_list)))
        if approx_kl_divs:
            self.logger.record("train/approx_kl", float(np.mean(approx_kl_divs)))
        self.logger.record("train/loss", loss.item())
        self.logger.record("train/explained_variance", explained_variance(buffer.values.flatten(), buffer.returns.flatten()))
        self.logger.record(
            "train/cost_explained_variance", explained_variance(buffer.cost_values.flatten(), buffer.cost_returns.flatten())
        )
        if hasattr(self.policy, "log_std"):
            self.logger.record("train/std", th.exp(self.policy.log_std).mean().item())
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        self.logger.record("train/clip_range", clip_range)
        if clip_range_vf is not None:
            self.logger.record("train/clip_range_vf", clip_range_vf)

    def learn(
        self: SelfPPOLagrangian,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 1,
        tb_log_name: str = "PPOLagrangian",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfPPOLagrangian:
        return super().learn(
            total_timesteps=total_timesteps,
            callback=callback,
            log_interval=log_interval,
            tb_log_name=tb_log_name,
            reset_num_timesteps=reset_num_timesteps,
            progress_bar=progress_bar,
        )


__all__ = ["PPOLagrangian"]
