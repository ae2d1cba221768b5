"""
The Lagrange multiplier ``lambda >= 0`` of the CMDP Lagrangian ``J_R - lambda (J_C - d)``, updated once
per rollout from the mean episode cost ``J_C`` of the episodes that rollout finished, against the
per-episode cost limit ``d``.

Two update rules:

- ``"gradient"``: projected gradient ascent on the dual, ``lambda <- max(0, lambda + lr (J_C - d))``
  (:func:`sb3_latent_barrier.behavior.lagrange_update`, the rule of the agent's Lagrangian mode).
- ``"pid"``: the PID Lagrangian of Stooke, Achiam and Abbeel (ICML 2020, Algorithm 2),
  ``lambda = max(0, K_P Delta + K_I I + K_D (J_C - J_C,prev)_+)`` with ``Delta = J_C - d`` and the
  integral ``I <- max(0, I + Delta)``. Gradient ascent is its integral-only special case
  (``K_I = lr``); the proportional and derivative terms damp the oscillation of the plain rule.
  As in their section 5 (and OmniSafe), the proportional and derivative terms read exponential
  moving averages of the cost (``pid_smoothing``); the derivative is taken between consecutive
  updates (no extra delay). The rule is :func:`sb3_latent_barrier.behavior.pid_lagrange_update`, which the
  agent's ``lagrange_multiplier_update="pid"`` also uses.
"""

from __future__ import annotations

import torch as th

from sb3_latent_barrier.baselines.buffers import AdvantageStatistics
from sb3_latent_barrier.behavior import MULTIPLIER_UPDATES, PIDLagrangeState, lagrange_update, pid_lagrange_update


def check_multiplier_arguments(
    update: str, initial_value: float, learning_rate: float, pid_gains: tuple[float, ...] | list[float], pid_smoothing: float
) -> None:
    """
    :raises ValueError: on an unknown rule or out-of-range numbers (see :meth:`LagrangeMultiplier.update`)
    """
    if update not in MULTIPLIER_UPDATES:
        raise ValueError(f"Unknown Lagrange multiplier update {update!r}: choose one of {', '.join(MULTIPLIER_UPDATES)}.")
    if len(pid_gains) != 3 or any(float(gain) < 0 for gain in pid_gains):
        raise ValueError(f"pid_gains must be three non-negative numbers (K_P, K_I, K_D), got {list(pid_gains)}.")
    if not 0.0 <= pid_smoothing < 1.0:
        raise ValueError(f"pid_smoothing must be in [0, 1), got {pid_smoothing}.")
    if initial_value < 0 or learning_rate < 0:
        raise ValueError(f"The initial multiplier and its learning rate must be >= 0, got {initial_value}, {learning_rate}.")


class LagrangeMultiplier:
    """
    The state of the multiplier: ``lambda`` and the PID controller's state. The rule's hyperparameters are the
    algorithm's (constructor arguments, saved with it) and are passed to every :meth:`update`.

    :param initial_value: ``lambda`` before the first update
    :param integral_gain: ``K_I`` of the PID rule: its integral starts at ``initial_value / K_I``, so that the PID
        rule also starts from ``initial_value``
    """

    def __init__(self, initial_value: float = 0.0, integral_gain: float = 0.0) -> None:
        self.value = float(initial_value)
        self.pid_state = PIDLagrangeState(integral=self.value / integral_gain if integral_gain > 0 else 0.0)

    def update(
        self,
        episode_cost: float,
        *,
        cost_limit: float,
        update: str = "gradient",
        learning_rate: float = 0.01,
        pid_gains: tuple[float, float, float] | list[float] = (0.1, 0.01, 0.01),
        pid_smoothing: float = 0.95,
        max_value: float | None = None,
    ) -> float:
        """
        Move ``lambda`` against the limit: it rises while ``episode_cost > cost_limit`` and falls below.

        :param episode_cost: ``J_C``, the mean cost of the episodes finished since the previous update
        :param cost_limit: ``d``
        :param update: ``"gradient"`` (projected gradient ascent) or ``"pid"`` (Stooke et al. 2020)
        :param learning_rate: step size of the gradient rule, per unit of episode cost above the limit
        :param pid_gains: ``(K_P, K_I, K_D)`` of the PID rule
        :param pid_smoothing: EMA weight of the past in the PID rule's P and D inputs, in ``[0, 1)``
        :param max_value: an upper bound on ``lambda`` (None: unbounded)
        :return: the new ``lambda``
        """
        if update == "gradient":
            value = lagrange_update(self.value, cost_value=episode_cost, budget=cost_limit, learning_rate=learning_rate)
        elif update == "pid":
            gains = (float(pid_gains[0]), float(pid_gains[1]), float(pid_gains[2]))
            value, self.pid_state = pid_lagrange_update(
                self.pid_state, episode_cost, cost_limit=cost_limit, gains=gains, smoothing=pid_smoothing
            )
        else:
            raise ValueError(f"Unknown Lagrange multiplier update {update!r}: choose one of {', '.join(MULTIPLIER_UPDATES)}.")
        if max_value is not None:
            value = min(value, max_value)
        self.value = value
        return value

    def __repr__(self) -> str:
        return f"LagrangeMultiplier(value={self.value:.4g})"


def penalised_advantage(
    advantages: th.Tensor,
    cost_advantages: th.Tensor,
    multiplier: float,
    statistics: AdvantageStatistics,
    normalize: bool = True,
) -> th.Tensor:
    """
    The Lagrangian advantage ``(A_R - lambda A_C) / (1 + lambda)`` of Safety Gym's PPO- and
    TRPO-Lagrangian (Ray et al. 2019), with ``A_R`` standardised and ``A_C`` centred over the rollout.
    Dividing by ``1 + lambda`` keeps the advantage's scale (and so the step size) bounded as
    ``lambda`` grows.

    :param advantages: reward advantages ``(B,)``
    :param cost_advantages: cost advantages ``(B,)``
    :param multiplier: ``lambda``
    :param statistics: whole-rollout statistics from :meth:`CostRolloutBuffer.advantage_statistics`
    :param normalize: standardise ``A_R`` and centre ``A_C`` (else use them as they are)
    :return: ``(B,)``
    """
    if normalize:
        advantages = statistics.standardise(advantages)
        cost_advantages = statistics.centre(cost_advantages)
    return (advantages - multiplier * cost_advantages) / (1.0 + multiplier)


__all__ = [
    "MULTIPLIER_UPDATES",
    "LagrangeMultiplier",
    "PIDLagrangeState",
    "check_multiplier_arguments",
    "penalised_advantage",
    "pid_lagrange_update",
]
