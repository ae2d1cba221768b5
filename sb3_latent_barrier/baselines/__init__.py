"""
Model-free CMDP baselines of the paper's comparison on SB3 / sb3-contrib, trained and logged the
same way as :class:`~sb3_latent_barrier.LatentBarrierAgent` (cost-aware Monitor,
``rollout/ep_cost_mean``, ``safety/cost_regret``, ``train/lagrange_multiplier``):

- :class:`PPOLagrangian`: PPO on the Lagrangian, multiplier by gradient ascent or PID (Ray et al. 2019;
  Stooke et al. 2020).
- :class:`TRPOLagrangian`: TRPO on the Lagrangian (Ray et al. 2019).
- :class:`CPO`: Constrained Policy Optimization (Achiam et al. 2017).

Each takes ``"MlpPolicy"``, ``"CnnPolicy"`` or ``"MultiInputPolicy"`` (actor-critic policies with a cost
critic) and a per-episode ``cost_limit``; the env must put the per-step cost in ``info["cost"]``.

Logged keys beyond SB3's (``J_C`` the mean cost of the episodes a rollout finished, ``d`` the limit):

- ``rollout/ep_cost_mean``: mean summed cost of the last 100 training episodes; ``safety/cost_regret``: all
  training cost over all training steps (the paper's Cost Regret).
- ``train/lagrange_multiplier``: ``lambda`` after this update's step, ``lambda <- max(0, lambda + lr (J_C - d))``
  or the PID rule; for CPO, ``nu*`` of the cost constraint in the dual of its linearised problem (nan in
  its recovery step). ``train/episode_cost``: the ``J_C`` the multiplier stepped on.
- ``train/value_loss`` and ``train/cost_value_loss``: ``E[(V(s) - R^lambda)^2]`` and ``E[(V_C(s) - C^lambda)^2]``;
  ``train/cost_explained_variance``: of ``V_C`` for the cost returns.
- TRPO-Lagrangian and CPO: ``train/policy_objective`` ``E[ratio A]`` and ``train/cost_surrogate`` ``E[ratio A_C]``
  after the step, ``train/step_fraction`` of the full step the line search took.
- CPO: ``train/constraint_value`` ``c = (J_C - d) / T``, ``train/cpo_constrained`` (the constraint bound the
  step), ``train/cpo_recovery`` (the infeasible case's recovery step), ``train/trust_multiplier`` ``lambda*``.
"""

from sb3_latent_barrier.baselines.buffers import (
    AdvantageStatistics,
    CostRolloutBuffer,
    CostRolloutBufferSamples,
    DictCostRolloutBuffer,
    generalized_advantage_estimate,
)
from sb3_latent_barrier.baselines.common import CostOnPolicyAlgorithm
from sb3_latent_barrier.baselines.cpo import CPO, CPOStep, cpo_step
from sb3_latent_barrier.baselines.lagrange import (
    LagrangeMultiplier,
    PIDLagrangeState,
    penalised_advantage,
    pid_lagrange_update,
)
from sb3_latent_barrier.baselines.policies import (
    CnnPolicy,
    CostActorCriticCnnPolicy,
    CostActorCriticPolicy,
    MlpPolicy,
    MultiInputCostActorCriticPolicy,
    MultiInputPolicy,
)
from sb3_latent_barrier.baselines.ppo_lagrangian import PPOLagrangian
from sb3_latent_barrier.baselines.trpo_lagrangian import TRPOLagrangian

__all__ = [
    "CPO",
    "AdvantageStatistics",
    "CPOStep",
    "CnnPolicy",
    "CostActorCriticCnnPolicy",
    "CostActorCriticPolicy",
    "CostOnPolicyAlgorithm",
    "CostRolloutBuffer",
    "CostRolloutBufferSamples",
    "DictCostRolloutBuffer",
    "LagrangeMultiplier",
    "MlpPolicy",
    "MultiInputCostActorCriticPolicy",
    "MultiInputPolicy",
    "PIDLagrangeState",
    "PPOLagrangian",
    "TRPOLagrangian",
    "cpo_step",
    "generalized_advantage_estimate",
    "penalised_advantage",
    "pid_lagrange_update",
]
