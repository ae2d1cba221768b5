"""
:class:`CPO`: Constrained Policy Optimization (Achiam, Held, Tamar and Abbeel, ICML 2017) on
sb3-contrib's TRPO.

Each update solves the linearised problem of the paper's section 6.1 around the current parameters,

    max_x  g^T x   s.t.   c + b^T x <= 0,   0.5 x^T H x <= delta,

with ``g`` and ``b`` the gradients of the reward and cost surrogates, ``H`` the Fisher matrix and
``c = (J_C - d) / T`` the constraint value in the per-step units of the cost surrogate (``J_C`` and
``T`` the mean cost and length of the episodes the last rollout finished; ``(1 - gamma)`` times a
discounted episode budget is the same per-step rate). The solution comes from the dual
(:func:`cpo_step`, the analytic solution of the paper's section 6.1); when no policy in the trust region
satisfies the linearised constraint, CPO takes the recovery step of its section 6.3,
``x = -sqrt(2 delta / s) H^-1 b``, which purely decreases the cost. A backtracking line search
then enforces the KL radius and that the cost surrogate grows by no more than the slack ``-c``.
"""

from __future__ import annotations

from typing import Any, ClassVar, NamedTuple, TypeVar

import numpy as np
import torch as th
from sb3_contrib.common.utils import conjugate_gradient_solver
from stable_baselines3.common.buffers import RolloutBuffer
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, Schedule

from sb3_latent_barrier.baselines.policies import CnnPolicy, CostActorCriticPolicy, MlpPolicy, MultiInputPolicy
from sb3_latent_barrier.baselines.trust_region import CostTrustRegionAlgorithm, Surrogates

SelfCPO = TypeVar("SelfCPO", bound="CPO")

#: The cases of :func:`cpo_step`.
CPO_CASES = ("unconstrained", "constrained", "recovery")


class CPOStep(NamedTuple):
    """
    The solution of CPO's linearised problem.

    :param direction: ``x`` ``(P,)``, the parameter change
    :param case: ``"unconstrained"`` (the constraint is inactive: TRPO's step), ``"constrained"`` (the dual
        solution) or ``"recovery"`` (no feasible point in the trust region)
    :param trust_multiplier: ``lambda*``, the multiplier of the trust region (0 in recovery)
    :param cost_multiplier: ``nu*``, the multiplier of the cost constraint (0 when inactive, nan in recovery)
    """

    direction: th.Tensor
    case: str
    trust_multiplier: float
    cost_multiplier: float


def cpo_step(
    reward_gradient: th.Tensor,
    cost_gradient: th.Tensor,
    constraint_value: float,
    inverse_fisher_reward_gradient: th.Tensor,
    inverse_fisher_cost_gradient: th.Tensor,
    max_kl: float,
    eps: float = 1e-8,
) -> CPOStep:
    """
    Solve ``max g^T x  s.t.  c + b^T x <= 0,  0.5 x^T H x <= delta`` through its dual (Achiam et al. 2017,
    section 6.1; section 6.3 for the recovery step): with ``q = g^T H^-1 g``, ``r = g^T H^-1 b``, ``s = b^T H^-1 b``,

    - the whole trust region is feasible (``c < 0`` and ``c^2 / s >= 2 delta``) or ``b ~ 0``: the constraint is
      inactive and ``x = sqrt(2 delta / q) H^-1 g`` (TRPO's step);
    - no point of it is (``c > 0`` and ``c^2 / s >= 2 delta``): the recovery step ``x = -sqrt(2 delta / s) H^-1 b``;
    - otherwise ``x = (H^-1 g - nu* H^-1 b) / lambda*`` with ``nu* = (lambda* c + r)_+ / s`` and ``lambda*`` the
      better of ``sqrt((q - r^2/s) / (2 delta - c^2/s))`` projected on ``{lambda c + r > 0}`` (where the
      constraint binds) and ``sqrt(q / (2 delta))`` projected on ``{lambda c + r <= 0}`` (where it does not), by
      the dual functions ``f_a(l) = -(q - r^2/s) / (2 l) - l (2 delta - c^2/s) / 2 + r c / s`` and
      ``f_b(l) = -q / (2 l) - l delta``.

    Here ``g`` is the ascent direction of the reward, so ``r`` has the sign opposite to the paper's (where
    ``g`` is the gradient of a loss): ``nu* = (lambda* c + r)_+ / s`` is the paper's ``(lambda* c - r)_+ / s``.

    :param reward_gradient: ``g`` ``(P,)``
    :param cost_gradient: ``b`` ``(P,)``
    :param constraint_value: ``c``, the constraint's value at the current policy (> 0: violated)
    :param inverse_fisher_reward_gradient: ``H^-1 g`` ``(P,)`` (conjugate gradient)
    :param inverse_fisher_cost_gradient: ``H^-1 b`` ``(P,)`` (conjugate gradient)
    :param max_kl: ``delta``
    :param eps: below this, ``s`` counts as zero (the cost does not depend on the parameters to first order)
    :return: the step and the multipliers
    """
    q = float(th.dot(reward_gradient, inverse_fisher_reward_gradient))
    r = float(th.dot(reward_gradient, inverse_fisher_cost_gradient))
    s = float(th.dot(cost_gradient, inverse_fisher_cost_gradient))
    c = float(constraint_value)
    delta = float(max_kl)

    def trpo_step() -> CPOStep:
        trust_multiplier = np.sqrt(max(q, eps) / (2.0 * delta))
        return CPOStep(inverse_fisher_reward_gradient / trust_multiplier, "unconstrained", float(trust_multiplier), 0.0)

    if s <= eps:
        return trpo_step()
    slack_to_boundary = 2.0 * delta - c**2 / s  # < 0: the constraint's boundary misses the trust region
    if slack_to_boundary < 0 and c < 0:
        return trpo_step()
    if slack_to_boundary < 0 and c > 0:
        recovery = -np.sqrt(2.0 * delta / s) * inverse_fisher_cost_gradient
        return CPOStep(recovery, "recovery", 0.0, float("nan"))

    reward_residual = max(q - r**2 / s, 0.0)  # q - r^2/s >= 0 by Cauchy-Schwarz in the H^-1 inner product

    def f_a(value: float) -> float:
        return -reward_residual / (2.0 * value) - value * slack_to_boundary / 2.0 + r * c / s

    def f_b(value: float) -> float:
        return -q / (2.0 * value) - value * delta

    # The sets {lambda >= 0 : lambda c + r > 0} (the constraint binds) and {lambda >= 0 : lambda c + r <= 0}
    # (it does not), as intervals (low, high); None when empty.
    binding: tuple[float, float] | None
    non_binding: tuple[float, float] | None
    if c != 0:
        boundary = -r / c
        if c < 0:
            binding = (0.0, boundary) if boundary > 0 else None
            non_binding = (max(boundary, 0.0), np.inf)
        else:
            binding = (max(boundary, 0.0), np.inf)
            non_binding = (0.0, boundary) if boundary >= 0 else None
    else:
        binding, non_binding = ((0.0, np.inf), None) if r > 0 else (None, (0.0, np.inf))

    candidates: list[tuple[float, float]] = []  # (dual value, lambda)
    if binding is not None:
        # With a tangent boundary (slack_to_boundary == 0) f_a increases with lambda: its supremum is the limit.
        best_a = np.sqrt(reward_residual / slack_to_boundary) if slack_to_boundary > 0 else np.inf
        value_a = float(np.clip(best_a, binding[0], binding[1]))
        value_a = min(max(value_a, eps), 1.0 / eps)
        candidates.append((f_a(value_a), value_a))
    if non_binding is not None:
        value_b = float(np.clip(np.sqrt(q / (2.0 * delta)), non_binding[0], non_binding[1]))
        value_b = min(max(value_b, eps), 1.0 / eps)
        candidates.append((f_b(value_b), value_b))
    trust_multiplier = max(candidates)[1]
    cost_multiplier = max(0.0, trust_multiplier * c + r) / s
    direction = (inverse_fisher_reward_gradient - cost_multiplier * inverse_fisher_cost_gradient) / trust_multiplier
    case = "constrained" if cost_multiplier > 0 else "unconstrained"
    return CPOStep(direction, case, float(trust_multiplier), float(cost_multiplier))


class CPO(CostTrustRegionAlgorithm):
    """
    Constrained Policy Optimization. The arguments up to ``sub_sampling_factor`` are sb3-contrib TRPO's
    (``target_kl`` is CPO's ``delta``); ``cost_limit`` is the constraint's ``d``.

    :param policy: ``"MlpPolicy"``, ``"CnnPolicy"``, ``"MultiInputPolicy"`` or a :class:`CostActorCriticPolicy` class
    :param env: the environment or its id; it must put the per-step cost in ``info["cost"]``
    :param learning_rate: learning rate of the critics (float or schedule)
    :param n_steps: steps per env per rollout
    :param batch_size: minibatch size of the critic regression
    :param gamma: discount, for rewards and costs
    :param cg_max_steps: conjugate-gradient iterations (for ``H^-1 g`` and for ``H^-1 b``)
    :param cg_damping: damping added to the Fisher matrix
    :param line_search_shrinking_factor: backtracking factor
    :param line_search_max_iter: backtracking tries
    :param n_critic_updates: epochs of critic regression per update
    :param gae_lambda: GAE ``lambda``, for rewards and costs
    :param use_sde: generalised State-Dependent Exploration
    :param sde_sample_freq: gSDE noise resampling period
    :param rollout_buffer_class: a :class:`CostRolloutBuffer` subclass (chosen from the observation space if None)
    :param rollout_buffer_kwargs: extra buffer arguments
    :param normalize_advantage: standardise the reward advantages over the rollout (cost advantages are always
        centred and never scaled, to keep the units of ``c``)
    :param target_kl: ``delta``, the KL radius of the trust region
    :param sub_sampling_factor: use one sample in this many for the policy step
    :param cost_limit: ``d``, the per-episode cost limit (Safety Gym: 25)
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
        if _init_setup_model:
            self._setup_model()

    def constraint_value(self) -> float:
        """
        ``c = (J_C - d) / T`` from the episodes the last rollout finished (or, when it finished none, the last
        rollout that did). Before any episode has finished the cost is unknown and the constraint is taken as
        active, ``c = 0``: the step may not raise the cost surrogate.

        :return: ``c`` in the per-step units of the cost surrogate
        """
        summary = self.last_episode_summary
        if summary is None:
            return 0.0
        return (summary.mean_cost - self.cost_limit) / max(summary.mean_length, 1.0)

    def train(self) -> None:
        """One CPO update: solve the linearised problem, line-search the step, regress the critics."""
        self.policy.set_training_mode(True)
        self._update_learning_rate(self.policy.optimizer)
        rollout = self._freeze_rollout()

        def evaluate() -> Surrogates:
            return self._surrogates(rollout)

        before = evaluate()
        parameters, kl_gradient = self._kl_gradient(before.kl)
        fisher_product = self._fisher_product(parameters, kl_gradient)
        reward_gradient = self._flat_gradient(before.objective, parameters)
        cost_gradient = self._flat_gradient(before.cost, parameters)
        constraint = self.constraint_value()
        step = cpo_step(
            reward_gradient,
            cost_gradient,
            constraint,
            conjugate_gradient_solver(fisher_product, reward_gradient, max_iter=self.cg_max_steps),
            conjugate_gradient_solver(fisher_product, cost_gradient, max_iter=self.cg_max_steps),
            max_kl=self.target_kl,
        )
        cost_allowance = max(-constraint, 0.0)
        must_improve_reward = constraint < 0 and step.case != "recovery"

        def accept(surrogates: Surrogates) -> bool:
            # CPO's backtracking line search (Achiam et al., section 6): inside the KL radius, the cost surrogate rises
            # by at most the slack, and (from a feasible policy) the reward surrogate improves.
            if surrogates.kl > self.target_kl:
                return False
            if float(surrogates.cost - before.cost) > cost_allowance:
                return False
            return not must_improve_reward or bool(surrogates.objective > before.objective)

        search = self._line_search(parameters, step.direction, evaluate, accept, before)
        self._n_updates += 1
        critic_losses = self._train_critics(parameters)
        self._record_common(critic_losses, search)
        self.logger.record("train/constraint_value", constraint)
        self.logger.record("train/cpo_recovery", float(step.case == "recovery"))
        self.logger.record("train/cpo_constrained", float(step.case == "constrained"))
        self.logger.record("train/trust_multiplier", step.trust_multiplier)
        # nu*, the multiplier of the cost constraint: nan in the recovery case, where the dual has no finite optimum.
        self.logger.record("train/lagrange_multiplier", step.cost_multiplier)

    def learn(
        self: SelfCPO,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 1,
        tb_log_name: str = "CPO",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfCPO:
        return super().learn(
            total_timesteps=total_timesteps,
            callback=callback,
            log_interval=log_interval,
            tb_log_name=tb_log_name,
            reset_num_timesteps=reset_num_timesteps,
            progress_bar=progress_bar,
        )


__all__ = ["CPO", "CPO_CASES", "CPOStep", "cpo_step"]
