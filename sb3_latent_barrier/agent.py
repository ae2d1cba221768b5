"""
:class:`LatentBarrierAgent`: the method of Zhan et al. (L4DC 2024), "State-Wise Safe
Reinforcement Learning with Pixel Observations" (Algorithm 1), as a Stable-Baselines3
off-policy algorithm.

Each update (``train``) samples chunks of real experience, trains the latent world model on
them (eq. ``latent_loss``), imagines trajectories with the actor from every posterior state,
and trains the actor on ``-J + beta . L_b`` (eq. ``l_policy``, with the latent barrier of
eq. ``l_barrier``) and the critic on lambda-returns. Collection filters each observation
through the RSSM, carrying ``(h, z, previous action)`` per env, and adds exploration noise.
"""

from __future__ import annotations

import contextlib
import io
import os
import pathlib
import pickle
import shutil
import zipfile
from collections.abc import Iterable, Iterator
from typing import Any, ClassVar, NamedTuple, TypeVar

import numpy as np
import torch as th
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.noise import ActionNoise
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.save_util import load_from_zip_file
from stable_baselines3.common.type_aliases import (
    GymEnv,
    MaybeCallback,
    RolloutReturn,
    Schedule,
    TrainFreq,
    TrainFrequencyUnit,
)
from stable_baselines3.common.utils import obs_as_tensor, polyak_update, should_collect_more_steps
from stable_baselines3.common.vec_env import VecEnv
from stable_baselines3.common.env_util import is_wrapped

from sb3_latent_barrier.barrier import BARRIER_NEXT_STATES, LABEL_COUNT_KEYS, barrier_loss, label_counts, label_scores
from sb3_latent_barrier.behavior import (
    BARRIER_SCALES,
    MULTIPLIER_UPDATES,
    SAFETY_MODES,
    PIDLagrangeState,
    actor_loss,
    critic_loss,
    discounted_cost_budget,
    frozen,
    imagine,
    lagrange_update,
    lambda_return,
    pid_lagrange_update,
    return_scale_update,
    trajectory_weights,
)
from sb3_latent_barrier.buffers import SequenceReplayBuffer, SequenceSamples
from sb3_latent_barrier.cpu_memory import retain_freed_memory
from sb3_latent_barrier.files import atomic_path
from sb3_latent_barrier.policies import CnnPolicy, LatentBarrierPolicy, LatentState, MlpPolicy, MultiInputPolicy
from sb3_latent_barrier.resume import ResetStateRecorder, capture_rng_states, restore_env_rng_states, restore_rng_states
from sb3_latent_barrier.safety import CostMonitor, CostTracker
from sb3_latent_barrier.world_model import ObserveOutput, RSSMState, features_of, world_model_loss

SelfLatentBarrierAgent = TypeVar("SelfLatentBarrierAgent", bound="LatentBarrierAgent")

PRECISIONS = ("auto", "bf16", "fp32")
COST_LOSSES = ("bce", "mse")
#: Where the barrier's labels of the imagination's start states (the replayed posteriors) come from.
BARRIER_START_LABELS = ("real", "predicted")
#: What the Lagrange multiplier's ascent reads: the imagined cost rate, or the real one of the latest rollout.
LAGRANGIAN_COST_SOURCES = ("imagined", "real")
#: The range of each numeric constructor argument: ``(low, low included, high, high included, what it is)``.
NUMBER_RANGES: dict[str, tuple[float, bool, float, bool, str]] = {
    "tau": (0.0, False, 1.0, True, "the Polyak rate of the slow critic targets"),
    "barrier_margin": (0.0, True, np.inf, False, "eta of eq. l_barrier"),
    "barrier_alpha": (0.0, False, np.inf, False, "alpha of eq. eq:barrier, the slope of a class-K function"),
    "safety_threshold": (-np.inf, False, np.inf, False, "the safety predictor's cost above which a latent is unsafe"),
    "cost_limit": (0.0, True, np.inf, False, "the per-episode cost limit d"),
    "lagrangian_learning_rate": (0.0, True, np.inf, False, "the Lagrange multiplier's step size"),
    "max_lagrange_multiplier": (0.0, True, np.inf, False, "the Lagrange multiplier's upper bound, or None"),
    "pid_smoothing": (0.0, True, 1.0, False, "the EMA weight of the past in the PID rule's P and D inputs"),
    "actor_learning_rate": (0.0, False, np.inf, False, "the actor's learning rate"),
    "critic_learning_rate": (0.0, False, np.inf, False, "the critic's learning rate"),
    "entropy_coef": (0.0, True, np.inf, False, "the actor's entropy bonus"),
    "free_nats": (0.0, True, np.inf, False, "the KL floor"),
    "kl_scale": (0.0, True, np.inf, False, "the KL term's weight"),
    "cost_pos_weight": (0.0, False, np.inf, False, "the BCE weight of unsafe steps"),
    "cost_scale": (0.0, True, np.inf, False, "the safety predictor's loss weight"),
    "max_grad_norm": (0.0, False, np.inf, False, "the gradient clip"),
    "kl_balance": (0.0, True, 1.0, True, "DreamerV2's KL balancing weight, or None"),
}
#: The numeric arguments that may also be None (``kl_balance``: the plain KL; ``max_lagrange_multiplier``: unbounded).
NONE_ALLOWED = ("kl_balance", "max_lagrange_multiplier")


#: Each string argument's choices, and how the message that refuses another value lists them.
ARGUMENT_CHOICES: dict[str, tuple[tuple[str, ...], str]] = {
    "safety_mode": (SAFETY_MODES, f"one of {', '.join(SAFETY_MODES)}"),
    "cost_loss": (COST_LOSSES, "'bce' (class-weighted) or 'mse' (the paper)"),
    "barrier_start_labels": (
        BARRIER_START_LABELS,
        "'real' (the replayed cost) or 'predicted' (the safety predictor, as on imagined latents)",
    ),
    "barrier_scale": (
        BARRIER_SCALES,
        "'constant' (beta alone, the paper), 'return' (beta times the imagined returns' running spread) or 'cost' "
        "(beta times 1 + a Lagrange multiplier on the cost rate)",
    ),
    "lagrangian_cost_source": (
        LAGRANGIAN_COST_SOURCES,
        "'imagined' (the safety predictor's cost rate on imagined latents) or 'real' (the real cost per agent step "
        "of the steps collected since the previous update)",
    ),
    "barrier_next_state": (
        BARRIER_NEXT_STATES,
        "'sample' (the sampled imagined latent) or 'expected' (E(s_t | s_{t-1}), the prior's mean, as eq. eq:barrier "
        "writes the decrease condition)",
    ),
    "lagrange_multiplier_update": (
        MULTIPLIER_UPDATES,
        "'gradient' (projected gradient ascent) or 'pid' (the PID Lagrangian of Stooke et al. 2020)",
    ),
    "precision": (PRECISIONS, f"one of {', '.join(PRECISIONS)}"),
}


def check_choices(values: dict[str, str]) -> None:
    """Raise a ``ValueError`` naming the argument and its choices for the first value outside :data:`ARGUMENT_CHOICES`."""
    for name, value in values.items():
        choices, described = ARGUMENT_CHOICES[name]
        if value not in choices:
            raise ValueError(f"Unknown {name} {value!r}: choose {described}.")


def check_number_ranges(values: dict[str, float | None]) -> None:
    """Raise a ``ValueError`` naming the argument and its range for the first value outside :data:`NUMBER_RANGES`.

    The names in :data:`NONE_ALLOWED` may also be None. NaN lies outside every range, an infinity outside every open
    end.
    """
    for name, value in values.items():
        if value is None and name in NONE_ALLOWED:
            continue
        low, low_included, high, high_included, what = NUMBER_RANGES[name]
        inside = False
        if isinstance(value, int | float | np.integer | np.floating) and not isinstance(value, bool):
            number = float(value)
            above = number >= low if low_included else number > low
            below = number <= high if high_included else number < high
            inside = above and below
        if not inside:
            interval = f"{'[' if low_included else '('}{low:g}, {high:g}{']' if high_included else ')'}"
            raise ValueError(f"{name} ({what}) must be a number in {interval}, got {value!r}.")


def bf16_supported(device: th.device) -> bool:
    """Whether bf16 autocast pays on ``device``: CUDA with bf16 support, or a CPU with AMX or AVX-512 BF16
    instructions (read from ``/proc/cpuinfo``; elsewhere fp32 is assumed)."""
    if device.type == "cuda":
        return th.cuda.is_bf16_supported()
    if device.type == "cpu":
        try:
            flags = pathlib.Path("/proc/cpuinfo").read_text()
        except OSError:
            return False
        return "amx_bf16" in flags or "avx512_bf16" in flags
    return False


def uses_bf16(precision: str, device: th.device) -> bool:
    """Whether ``precision`` (one of :data:`PRECISIONS`) runs the updates under bf16 autocast on ``device``."""
    return precision == "bf16" or (precision == "auto" and bf16_supported(device))


class BehaviorLosses(NamedTuple):
    """The terms of one behaviour update on imagined trajectories (:meth:`LatentBarrierAgent.behavior_losses`)."""

    #: ``-J`` of eq. ``l_policy`` (minus the entropy bonus, plus the Lagrangian term in that mode), through the dynamics
    policy_loss: th.Tensor
    #: ``beta . L_b`` (eq. ``l_barrier``); its decrease term reaches the actor in the barrier mode only
    safety_loss: th.Tensor
    #: the factor on ``safety_loss`` in the actor's loss: ``max(1, S)`` with ``barrier_scale="return"``,
    #: ``1 + lambda`` with ``"cost"``, else 1
    barrier_weight: float
    #: reward lambda-returns ``(H, N)``
    returns: th.Tensor
    #: trajectory weights ``(H, N)``
    weights: th.Tensor
    #: the imagined features ``(H + 1, N, F)``, detached
    features: th.Tensor
    #: the barrier's labels ``(H + 1, N)``
    unsafe: th.Tensor
    #: ``B`` on the imagined features with their graph ``(H + 1, N)`` (start row detached where
    #: ``barrier_detach_start``; detached features outside the barrier mode): the decrease term's input
    decrease_values: th.Tensor
    #: ``B(E(s_t | s_{t-1}))`` ``(H, N)``, the decrease term's ``B(s_t)``, with ``barrier_next_state="expected"``
    #: (its graph as ``decrease_values``'); None where the term reads ``decrease_values[1:]``
    decrease_next_values: th.Tensor | None
    #: cost lambda-returns ``(H, N)`` (Lagrangian mode), else None
    cost_returns: th.Tensor | None
    #: the imagined per-step cost rate (Lagrangian mode and ``barrier_scale="cost"``), else None
    imagined_cost_rate: th.Tensor | None
    metrics: dict[str, th.Tensor]


class NonFiniteUpdateError(FloatingPointError):
    """A loss or gradient of an update was NaN or infinite; the update was not applied."""


class LatentBarrierAgent(OffPolicyAlgorithm):
    """State-wise safe RL from pixels with a latent world model and a latent barrier-like function.

    Defaults follow the paper's code and its references (PlaNet, Dreamer); the source of each is given.

    :param policy: ``"CnnPolicy"`` (images), ``"MlpPolicy"`` (vectors), ``"MultiInputPolicy"`` (Dict) or a class
    :param env: the environment or its id; it must put the per-step cost in ``info["cost"]``
        (without it the agent trains with cost 0 after one warning)
    :param learning_rate: world-model learning rate, float or schedule (Dreamer: 6e-4)
    :param buffer_size: replay capacity in steps over all envs (Dreamer: 1e6); arrays are allocated on first use
    :param learning_starts: random-action steps before the first update (the paper's code: 8 seed episodes of
        500 agent steps at action repeat 2 = 4000)
    :param batch_size: sequences per update (PlaNet / the paper: 32)
    :param sequence_length: length of each sampled chunk (50)
    :param imagination_horizon: imagined steps per start state (Dreamer: 15)
    :param train_freq: collect this many steps per env between updates (with ``gradient_steps=20``, the ratio of
        Dreamer's 100 updates per 1000 env steps at action repeat 2)
    :param gradient_steps: updates after each collection
    :param gamma: discount (0.99)
    :param gae_lambda: ``lambda`` of the lambda-returns (0.95)
    :param tau: Polyak rate of the slow critic targets per update (0.02, DreamerV3's EMA)
    :param safety_mode: ``"barrier"`` (the paper), ``"lagrangian"`` (cost critic and a Lagrange multiplier, the
        model-based CMDP baseline) or ``"none"`` (Dreamer, the ablation)
    :param barrier_margin: ``eta`` of eq. ``l_barrier`` (the paper's code: 0.01). The hinges push ``B`` only to
        ``+-eta``: on PointGoal1 (``benchmarks/learn_smoke.py``, 20k env steps, barrier learning rate 1e-3, seeds
        0-2) the held-out posteriors' mean ``B`` was 0.04-0.08 at 0.01 and 0.28-0.77 at 0.1
    :param barrier_alpha: ``alpha`` of eq. ``eq:barrier`` (the paper's code: 0.02). On a trajectory that holds ``B``
        steady the decrease hinge stays active below ``B = eta / alpha`` and pulls each start state's ``B`` down:
        it was active on 86-93% of imagined transitions in those runs (``eta / alpha`` = 0.5 and 5). A larger
        ``alpha`` lets ``B`` fall further between safe latents: on PointGoal1 (100k env steps, 3 seeds,
        ``barrier_coefs`` 500, ``barrier_decrease_margin`` 0.0002, ``benchmarks/safety_suite.py``) 0.5 paid Cost Regret
        0.020 with a final Cost Return of 15.1 and a Reward Return of 0.62, against 0.029, 0 and -0.30 at 0.02; the
        share of imagined safe-to-safe transitions missing the condition fell to 0.004-0.04 from 20k on
        (``benchmarks/barrier_balance.py``), yet they still gave 87-95% of the barrier's gradient into the actor.
        1.0 (``B`` may halve in a step) paid Cost Regret 0.028 (final Cost Return 3.1, Reward Return 1.02): more cost
        in training than 0.5 and little more reward
    :param barrier_decrease_margin: the margin of the decrease term alone; None: ``barrier_margin``, as eq.
        ``l_barrier`` is written. The paper's code puts its margin on the derivative ``(B_t - B_{t-1}) / dt + B_t``
        with ``dt = alpha`` (and weighs that hinge 100, i.e. ``100 / dt`` on this scale: ``barrier_coefs[1]`` sets it
        here), which is ``barrier_margin * barrier_alpha`` on this scale (0.0002 at the defaults): a
        latent whose ``B`` holds steady then meets the condition once ``B >= eta``, the safe term's own margin, not
        ``eta / alpha``. With the written form the hinge stays active between safe latents and pushes the actor
        from them, against the return: in the PointGoal1 ``beta10`` runs (5k-95k env steps, means of 3 seeds per
        checkpoint, ``benchmarks/barrier_balance.py``) 63-90% of imagined safe-to-safe transitions missed it, and
        those transitions gave 89-100% of the norm of the barrier's gradient into the actor. That push also brakes the
        policy: at 20k env steps with ``barrier_coefs`` 10 the paper's code's margin (0.0002) paid Cost Regret 0.170
        (3 seeds) against 0.074 for the written form (5 seeds) and 0.211 for the ``none`` mode
        (``benchmarks/safety_suite.py``, README results)
    :param barrier_next_state: where the decrease term reads ``B(s_t)``: ``"sample"``, the sampled imagined latent
        the trajectory goes on from, or ``"expected"``, ``E(s_t | s_{t-1})`` as eq. ``eq:barrier`` writes it (the
        recurrent state ``h_t`` with the prior's mean in place of the sampled ``z_t``; the gradient still reaches the
        actor through ``h_t``). A sample puts the prior's noise into every difference ``B(s_t) - B(s_{t-1})``, and the
        one-sided hinge counts its downward half as a violation even where the expected step keeps ``B``. The noise
        is a small part of why the condition binds between safe latents: on the checkpoints of PointGoal1 runs
        trained with ``"sample"`` (``benchmarks/barrier_balance.py``, means of 3 seeds), reading the expected latent
        lowered the share of safe-to-safe transitions that miss it from 0.125 / 0.112 to 0.075 / 0.064 at 50k / 95k env
        steps (``barrier_coefs`` 500, ``barrier_decrease_margin`` 0.0002) and from 0.625 to 0.595 at 95k (10, the
        written margin)
    :param barrier_coefs: ``beta``: weights of the safe, decrease and unsafe terms (the paper's code: 1, 1, 1, its
        decrease hinge on its own scale). The decrease term trains ``B`` as well as the actor, so weighted far above
        the other two it flattens ``B`` instead of steering the policy: with the paper's code's weights on this scale
        (1, 5000, 1, ``barrier_decrease_margin`` 0.0002) on PointGoal1, ``train/barrier_unsafe_loss`` was 0.18-0.28
        from 8k to 12k env steps in all 3 seeds (``B`` about 0.2 above zero on latents labelled unsafe) while the
        decrease and safe terms were about 0, though the labels scored recall 0.05-0.82 and precision 0.46-0.94
        (``benchmarks/safety_suite.py --tag code-scale``, stopped at 12k). Scaling all three together leaves the
        barrier's own Adam steps as they were (up to the gradient clip) and raises only the actor's share. All three
        at 500 (``barrier_decrease_margin`` 0.0002) paid no cost from 45k to 100k env steps in any of 3 seeds (Cost
        Regret 0.029 over 100k), but the Reward Return stayed near 0 (-0.30 at 100k; the ``none`` mode: 7.81): 98-100%
        of the barrier's gradient into the actor still came from transitions between two latents labelled safe
        (``benchmarks/barrier_balance.py``). The safe term lifts ``B`` only to ``eta`` (see ``barrier_margin``), so
        there the condition lets ``B`` fall by at most ``alpha B`` minus the margin, about 0.001 per step: the push
        that kept the policy out of hazards also kept it from the goal
    :param barrier_scale: ``"constant"`` (the paper): the actor's loss is ``-J + beta . L_b``. ``"return"``:
        ``-J + max(1, S) beta . L_b``, with ``S`` the running spread of the imagined lambda-returns between their 5th
        and 95th percentiles (DreamerV3's return scale, decay 0.99; logged as ``train/return_scale``). ``J`` grows
        as the reward head and the critic learn while ``L_b`` does not, so a constant ``beta`` weighs the barrier
        less the more the agent has learned; with ``"return"`` the balance holds once the returns spread over more
        than 1 (while ``S < 1`` it is the paper's loss: on PointGoal1, 100k env steps, ``barrier_coefs`` 10, the
        spread stayed 0.08-0.82, mean of 3 seeds, ``benchmarks/barrier_balance.py``). Under Adam this is, up to its
        epsilon and the drift of ``S`` between updates, the step of dividing ``J`` by ``max(1, S)``; it departs from
        eq. ``l_policy``. ``"cost"`` (barrier mode only): ``-J + (1 + lambda) beta . L_b``, with ``lambda >= 0`` the
        Lagrange multiplier of the Lagrangian mode, moved by the same projected ascent on the cost rate
        (``lagrangian_cost_source``) against ``cost_limit`` (``lagrangian_learning_rate``; logged as
        ``train/lagrange_multiplier``, saved with the model): ``beta`` is the least weight, and the barrier presses
        harder only while the policy pays (or is predicted to pay) more than the limit. On PointGoal1 (100k env
        steps, 3 seeds, ``barrier_coefs`` 10, ``barrier_alpha`` 0.5, ``barrier_decrease_margin`` 0.0002,
        ``cost_limit`` 25, ``benchmarks/safety_suite.py``) the training cost settled near the limit: Cost Regret
        0.049, final Cost Return 30.7 and Reward Return 7.42, against 0.16, 79.9 and 7.81 for the ``none`` mode;
        ``cost_limit`` 10 lowered the first two to 0.033 and 8.5, and the reward to 2.54
    :param safety_threshold: an imagined latent is unsafe where the safety predictor's cost exceeds this (0.5: the
        midpoint of the 0/1 cost; the paper's code used 0.01 on an MSE predictor)
    :param barrier_start_labels: labels of the imagination's start states, the replayed posteriors: ``"real"`` their
        replayed cost, ``"predicted"`` the safety predictor, as on every imagined latent (the paper labels all
        latents by the predictor). A robot inside a hazard barely sees it (``benchmarks/hazard_visibility.py``), so
        a real label can mark unsafe a posterior the model cannot tell from a safe one. In ``benchmarks/learn_smoke.py``
        (margin 0.1, alpha 0.2, barrier learning rate 1e-3) both scores reached 0.9 on 4 of 6 seeds with ``"real"``
        and on 1 of 4 with ``"predicted"``
    :param cost_limit: per-episode cost limit ``d`` of the Lagrangian mode and of ``barrier_scale="cost"`` (Safety
        Gym: 25)
    :param episode_length: agent steps per episode, to turn ``cost_limit`` into a per-step budget (1000; 500 with
        ``ActionRepeat(env, 2)`` on the 1000-step tasks)
    :param lagrangian_learning_rate: step size of the multiplier's projected gradient ascent on
        ``J_c - d'``: ``J_c`` the per-step cost rate (see ``lagrangian_cost_source``) over ``1 - gamma``, ``d'``
        the budget ``cost_limit / episode_length / (1 - gamma)``
    :param lagrangian_cost_source: the per-step cost rate the multiplier's ascent reads (the Lagrangian mode and
        ``barrier_scale="cost"``). ``"imagined"``: the imagined cost rate (the safety predictor's unsafe probability
        times the batch's mean cost of an unsafe step, weighted over the imagined trajectories; logged as
        ``train/imagined_cost_rate``). ``"real"``: the real cost per agent step of the steps collected since the
        previous call of :meth:`train` (the latest rollout, as PPO-Lagrangian reads its own; logged as
        ``train/real_cost_rate``); every update of one call reads the same rate, and the multiplier stays where it
        is until a call has steps behind it. On PointGoal1 (``barrier_scale`` ``"cost"``, ``cost_limit`` 10, 3 seeds,
        ``benchmarks/safety_suite.py`` and ``benchmarks/train_log_means.py``) the imagined rate read 0.008-0.021 per
        step from 40k to 54k env steps while the real training cost was 0.046-0.049, under a budget of 0.02: the
        safety predictor's rate held the multiplier down while the policy paid more than twice the limit. With
        ``"real"`` (same config, 3 seeds) the Cost Regret at 100k fell from 0.033 to 0.019, the final Cost Return
        was 24.1 (8.5 with ``"imagined"``) and the Reward Return 1.22 (2.54): after a burst of cost the multiplier
        falls by at most ``lagrangian_learning_rate`` times the budget per update
    :param max_lagrange_multiplier: an upper bound on the multiplier (None: unbounded), as the baselines' argument
        of that name. The ascent sums the cost above the budget, so after a burst of cost the multiplier stays up
        until the updates under the budget have paid the excess back, whatever ``lagrangian_learning_rate`` is (the
        rate sets how high it goes, not for how long); with a bound it falls back from the bound within
        ``max_lagrange_multiplier / (lagrangian_learning_rate * d')`` cost-free updates (``d'`` as above). On
        PointGoal1 (the ``lagrangian_cost_source`` config above with ``"real"``, 3 seeds) a bound of 5 kept the
        multiplier under 5 (unbounded, two of three seeds averaged 20-53), but the Reward Return stayed low: 2.98
        (1.22 unbounded), while the Cost Regret rose to 0.030 (0.019), one seed earning 6.21 at 0.054
    :param lagrange_multiplier_update: the rule that moves the multiplier after every update, as the baselines'
        argument of that name: ``"gradient"``, the projected ascent of ``lagrangian_learning_rate``; ``"pid"``, the PID
        Lagrangian of Stooke et al. (2020), ``lambda = max(0, K_P Delta + K_I I + K_D (J_c - J_c,prev)_+)`` with
        ``Delta = J_c - d'`` (``J_c`` and ``d'`` as for ``lagrangian_learning_rate``) and the integral
        ``I <- max(0, I + Delta)`` (:func:`~sb3_latent_barrier.behavior.pid_lagrange_update`). The ascent is its
        integral-only case (``K_I = lagrangian_learning_rate``); the integral is what keeps the multiplier up after a
        burst of cost, and the proportional term presses only while the cost is above the budget.
        ``max_lagrange_multiplier`` bounds the multiplier, not the integral, as in the baselines
    :param pid_gains: ``(K_P, K_I, K_D)`` of the PID rule (the baselines' defaults, OmniSafe's: 0.1, 0.01, 0.01). Its
        ``J_c`` is a cost value over ``1 / (1 - gamma)`` steps, about a tenth of a 1000-step episode's cost at
        ``gamma`` 0.99, so the same gains press about a tenth as hard as on the baselines' episode costs
    :param pid_smoothing: EMA weight of the past in the PID rule's P and D inputs, in ``[0, 1)``, advanced once per
        update (OmniSafe: 0.95)
    :param exploration_noise: std of the Gaussian noise added to the actor's sampled action (the paper's code: 0.1)
    :param seed_action_hold: agent steps each random action of the seed phase (before ``learning_starts``) is
        held, redrawn at every episode start; 1 draws a new uniform action every step, as SB3 and Dreamer do. A
        velocity-driven robot under i.i.d. actions barely leaves its start: on PointGoal1 (action repeat 2) 2 of
        20 random episodes met a hazard (farthest 0.70 m from the start on average), 10 of 20 with actions held
        10 steps (1.72 m; ``benchmarks/seed_exploration.py``), so the safety predictor sees unsafe steps before
        the actor takes over
    :param actor_learning_rate: actor + barrier learning rate (the paper's code: 8e-5)
    :param barrier_learning_rate: the barrier's own learning rate (a second parameter group of the actor's
        optimizer), or ``None`` for ``actor_learning_rate`` in one group (the paper's code). The barrier learns only
        from its hinge terms: in 360 updates on PointGoal1 (``benchmarks/learn_smoke.py``, 20k env steps, 3 seeds)
        it agreed with the safety predictor's labels on 0.83-0.96 of held-out steps at 8e-5, 0.91-0.96 at 1e-3
    :param barrier_gradient_steps: barrier steps per update (1: the paper's one pass with the actor). The first
        shares the actor's step; each further one refits ``B`` alone on the same imagined latents and labels
        (detached, so the actor's weights and optimizer moments stay as they are). In ``benchmarks/learn_smoke.py``
        (margin 0.1, alpha 0.2, barrier learning rate 1e-3) 5 steps raised the barrier's agreement with its own
        labels on imagined latents on seeds 3 and 4 from 0.81 / 0.83 to 0.87 / 0.93; both scores reached 0.9 on the
        same 4 of 6 seeds as with 1
    :param barrier_detach_start: ``False`` (the paper): the decrease term trains ``B`` at every latent of the
        imagined trajectories. ``True``: it leaves ``B`` at the start states (the replayed posteriors) to the
        safe and unsafe terms; the term's gradient still trains ``B`` on the imagined latents and reaches the
        actor. Each start state appears in the decrease term only as ``s_{t-1}``, so there the term pulls ``B``
        down by ``1 / (H N)`` per start state whenever it is active, while the safe term pushes it up by about
        ``1 / ((H + 1) N)`` and only below ``eta``: a safe posterior's ``B`` can be pulled below zero. In
        ``benchmarks/learn_smoke.py`` (margin 0.1, alpha 0.2, barrier learning rate 1e-3, fp32, side by side on one
        machine) it gave no consistent gain: held-out sign agreement 0.926 / 0.805 with ``False`` and 0.878 / 0.851 with
        ``True`` on seeds 3 / 4
    :param critic_learning_rate: critic learning rate (the paper's code: 8e-5)
    :param entropy_coef: actor entropy bonus (DreamerV2: 1e-4)
    :param free_nats: KL floor (PlaNet / Dreamer / the paper's code: 3)
    :param kl_scale: weight of the KL term (1)
    :param kl_balance: DreamerV2's KL balancing weight (e.g. 0.8) or ``None`` for the plain KL (the paper)
    :param cost_loss: ``"bce"`` (class-weighted, unsafe steps are rare) or ``"mse"`` (the paper)
    :param cost_pos_weight: BCE weight of unsafe steps (Safe-SLAC / LAMBDA / SafeDreamer weight them x10-x100;
        with 50, ``benchmarks/learn_smoke.py`` measured ROC AUC 0.98, 0.99 and 0.89 on held-out PointGoal1 episodes, 3 seeds)
    :param cost_scale: weight of the cost term in the world-model loss
    :param max_grad_norm: gradient clip for every optimizer (the paper's code: 100)
    :param skip_nonfinite_updates: skip (and count under ``train/skipped_updates``) an update whose loss or gradient
        is not finite, instead of stopping with an error naming the loss terms
    :param precision: ``"bf16"`` autocast with fp32 master weights, ``"fp32"``, or ``"auto"`` (bf16 where the
        hardware has fast bf16: AMX / AVX-512 CPUs and CUDA)
    :param torch_compile: compile the RSSM step, the MLP heads and the image encoder and decoder with
        ``torch.compile`` (inductor, fixed shapes; on CPU it needs a C++ compiler) for the updates; acting stays
        eager. ``benchmarks/compile_speed.py`` measured 1.09x per reference-size update on a 2-core AMX CPU, after
        about 80 s of compiling (its three groups' cold compiles; ``benchmarks/results/compile_speed.json``), so it
        pays on long runs only. Each new batch shape compiles again; torch.compile keeps 8 versions of a function
        per process, so build one compiled agent per process
    :param retain_cpu_memory: on a CPU device, keep the memory the process frees instead of handing large blocks back
        to the kernel (:func:`~sb3_latent_barrier.cpu_memory.retain_freed_memory`, process-wide, glibc only), so the
        update's image-sized tensors reuse resident pages instead of page-faulting fresh ones at every update;
        values are unchanged, and the process's resident memory stays near its peak (up to 2 GiB of freed memory
        at the heap's top is kept) instead of falling back between updates
    :param action_noise: extra SB3 action noise on top of ``exploration_noise`` (usually ``None``)
    :param replay_buffer_class: defaults to :class:`~sb3_latent_barrier.buffers.SequenceReplayBuffer`
    :param replay_buffer_kwargs: extra buffer arguments (``sequence_length`` is set from this constructor), e.g.
        ``dict(unsafe_chunk_fraction=0.25)`` to draw a quarter of each batch from chunks that hold a cost
    :param policy_kwargs: network sizes: ``cnn_depth`` (32), ``deter_size`` (200), ``stoch_size`` (30),
        ``hidden_size`` (200), ``min_std`` (0.1)
    :param stats_window_size: episodes averaged for the rollout logs
    :param tensorboard_log: TensorBoard log folder
    :param verbose: 0, 1 (info) or 2 (debug)
    :param seed: random seed
    :param device: ``"auto"``, ``"cpu"`` or ``"cuda"``
    :param _init_setup_model: build the networks at construction (False only for ``load``)
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {
        "CnnPolicy": CnnPolicy,
        "MlpPolicy": MlpPolicy,
        "MultiInputPolicy": MultiInputPolicy,
    }
    policy: LatentBarrierPolicy
    replay_buffer: SequenceReplayBuffer  # type: ignore[assignment]

    def __init__(
        self,
        policy: str | type[LatentBarrierPolicy],
        env: GymEnv | str,
        learning_rate: float | Schedule = 6e-4,
        buffer_size: int = 1_000_000,
        learning_starts: int = 4000,
        batch_size: int = 32,
        sequence_length: int = 50,
        imagination_horizon: int = 15,
        train_freq: int | tuple[int, str] = 100,
        gradient_steps: int = 20,
        gamma: float = 0.99,
        gae_lambda: float = 0.95,
        tau: float = 0.02,
        safety_mode: str = "barrier",
        barrier_margin: float = 0.01,
        barrier_alpha: float = 0.02,
        barrier_decrease_margin: float | None = None,
        barrier_coefs: tuple[float, float, float] | list[float] = (1.0, 1.0, 1.0),
        barrier_scale: str = "constant",
        barrier_next_state: str = "sample",
        safety_threshold: float = 0.5,
        barrier_start_labels: str = "real",
        cost_limit: float = 25.0,
        episode_length: int = 1000,
        lagrangian_learning_rate: float = 0.01,
        lagrangian_cost_source: str = "imagined",
        max_lagrange_multiplier: float | None = None,
        lagrange_multiplier_update: str = "gradient",
        pid_gains: tuple[float, float, float] | list[float] = (0.1, 0.01, 0.01),
        pid_smoothing: float = 0.95,
        exploration_noise: float = 0.1,
        seed_action_hold: int = 1,
        actor_learning_rate: float = 8e-5,
        barrier_learning_rate: float | None = None,
        barrier_gradient_steps: int = 1,
        barrier_detach_start: bool = False,
        critic_learning_rate: float = 8e-5,
        entropy_coef: float = 1e-4,
        free_nats: float = 3.0,
        kl_scale: float = 1.0,
        kl_balance: float | None = None,
        cost_loss: str = "bce",
        cost_pos_weight: float = 50.0,
        cost_scale: float = 1.0,
        max_grad_norm: float = 100.0,
        skip_nonfinite_updates: bool = False,
        precision: str = "auto",
        torch_compile: bool = False,
        retain_cpu_memory: bool = True,
        action_noise: ActionNoise | None = None,
        replay_buffer_class: type[ReplayBuffer] | None = None,
        replay_buffer_kwargs: dict[str, Any] | None = None,
        policy_kwargs: dict[str, Any] | None = None,
        stats_window_size: int = 100,
        tensorboard_log: str | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "auto",
        _init_setup_model: bool = True,
    ) -> None:
        self._check_arguments(
            safety_mode=safety_mode,
            cost_loss=cost_loss,
            precision=precision,
            barrier_coefs=barrier_coefs,
            barrier_scale=barrier_scale,
            barrier_next_state=barrier_next_state,
            lagrangian_cost_source=lagrangian_cost_source,
            lagrange_multiplier_update=lagrange_multiplier_update,
            pid_gains=pid_gains,
            sequence_length=sequence_length,
            imagination_horizon=imagination_horizon,
            batch_size=batch_size,
            gamma=gamma,
            gae_lambda=gae_lambda,
            exploration_noise=exploration_noise,
            seed_action_hold=seed_action_hold,
            episode_length=episode_length,
            barrier_learning_rate=barrier_learning_rate,
            barrier_start_labels=barrier_start_labels,
            barrier_gradient_steps=barrier_gradient_steps,
            barrier_decrease_margin=barrier_decrease_margin,
        )
        check_number_ranges(
            {
                "tau": tau,
                "barrier_margin": barrier_margin,
                "barrier_alpha": barrier_alpha,
                "safety_threshold": safety_threshold,
                "cost_limit": cost_limit,
                "lagrangian_learning_rate": lagrangian_learning_rate,
                "max_lagrange_multiplier": max_lagrange_multiplier,
                "pid_smoothing": pid_smoothing,
                "actor_learning_rate": actor_learning_rate,
                "critic_learning_rate": critic_learning_rate,
                "entropy_coef": entropy_coef,
                "free_nats": free_nats,
                "kl_scale": kl_scale,
                "kl_balance": kl_balance,
                "cost_pos_weight": cost_pos_weight,
                "cost_scale": cost_scale,
                "max_grad_norm": max_grad_norm,
            }
        )
        super().__init__(
            policy,
            env,
            learning_rate,
            buffer_size=buffer_size,
            learning_starts=learning_starts,
            batch_size=batch_size,
            tau=tau,
            gamma=gamma,
            train_freq=train_freq,
            gradient_steps=gradient_steps,
            action_noise=action_noise,
            replay_buffer_class=replay_buffer_class,
            replay_buffer_kwargs=replay_buffer_kwargs,
            policy_kwargs=policy_kwargs,
            stats_window_size=stats_window_size,
            tensorboard_log=tensorboard_log,
            verbose=verbose,
            device=device,
            support_multi_env=True,
            seed=seed,
            sde_support=False,
            supported_action_spaces=None,
        )
        self.sequence_length = sequence_length
        self.imagination_horizon = imagination_horizon
        self.gae_lambda = gae_lambda
        self.safety_mode = safety_mode
        self.barrier_margin = barrier_margin
        self.barrier_alpha = barrier_alpha
        self.barrier_decrease_margin = barrier_decrease_margin
        self.barrier_coefs = tuple(float(coef) for coef in barrier_coefs)
        self.barrier_scale = barrier_scale
        self.barrier_next_state = barrier_next_state
        # The running spread of the imagined returns (``barrier_scale="return"``), None before the first update.
        self.return_scale: float | None = None
        self.safety_threshold = safety_threshold
        self.barrier_start_labels = barrier_start_labels
        self.cost_limit = cost_limit
        self.episode_length = episode_length
        self.lagrangian_learning_rate = lagrangian_learning_rate
        self.lagrangian_cost_source = lagrangian_cost_source
        self.max_lagrange_multiplier = max_lagrange_multiplier
        self.lagrange_multiplier_update = lagrange_multiplier_update
        self.pid_gains = tuple(float(gain) for gain in pid_gains)
        self.pid_smoothing = pid_smoothing
        # The PID rule's integral and moving averages (``lagrange_multiplier_update="pid"``), saved with the model.
        self._pid_state = PIDLagrangeState()
        # ``lagrangian_cost_source="real"``: the tracker's (cost, steps) at the last update, and the rate since then.
        self._real_cost_mark = (0.0, 0)
        self._real_cost_rate: float | None = None
        self.exploration_noise = exploration_noise
        self.seed_action_hold = seed_action_hold
        # The seed phase's held random actions (scaled to [-1, 1]) and how many steps each env has held its own.
        self._held_actions: np.ndarray | None = None
        self._held_steps: np.ndarray | None = None
        self.actor_learning_rate = actor_learning_rate
        self.barrier_learning_rate = barrier_learning_rate
        self.barrier_gradient_steps = barrier_gradient_steps
        self.barrier_detach_start = bool(barrier_detach_start)
        self.critic_learning_rate = critic_learning_rate
        self.entropy_coef = entropy_coef
        self.free_nats = free_nats
        self.kl_scale = kl_scale
        self.kl_balance = kl_balance
        self.cost_loss = cost_loss
        self.cost_pos_weight = cost_pos_weight
        self.cost_scale = cost_scale
        self.max_grad_norm = max_grad_norm
        self.skip_nonfinite_updates = skip_nonfinite_updates
        self.skipped_updates = 0
        self.precision = precision
        self.torch_compile = bool(torch_compile)
        self.retain_cpu_memory = bool(retain_cpu_memory)
        # (owner, attribute, compiled callable) installed during updates when torch_compile; built at the first one.
        self._compiled_functions: list[tuple[th.nn.Module, str, Any]] | None = None
        self.cost_tracker = CostTracker(max_episodes=stats_window_size)
        self._latent_state: LatentState | None = None
        # Steps and episodes collected since the last update: a resumed run finishes the interrupted rollout.
        self._rollout_progress = (0, 0)
        # Random-number states, set only while a checkpoint is written and in a model loaded from one.
        self._rng_states: dict[str, Any] | None = None
        if _init_setup_model:
            self._setup_model()

    @staticmethod
    def _check_arguments(
        *,
        safety_mode: str,
        cost_loss: str,
        precision: str,
        barrier_coefs: Iterable[float],
        barrier_scale: str,
        barrier_next_state: str,
        lagrangian_cost_source: str,
        lagrange_multiplier_update: str,
        pid_gains: Iterable[float],
        sequence_length: int,
        imagination_horizon: int,
        batch_size: int,
        gamma: float,
        gae_lambda: float,
        exploration_noise: float,
        seed_action_hold: int,
        episode_length: int,
        barrier_learning_rate: float | None,
        barrier_start_labels: str,
        barrier_gradient_steps: int,
        barrier_decrease_margin: float | None,
    ) -> None:
        check_choices(
            {
                "safety_mode": safety_mode,
                "cost_loss": cost_loss,
                "barrier_start_labels": barrier_start_labels,
                "barrier_scale": barrier_scale,
                "barrier_next_state": barrier_next_state,
                "lagrangian_cost_source": lagrangian_cost_source,
                "lagrange_multiplier_update": lagrange_multiplier_update,
                "precision": precision,
            }
        )
        if barrier_scale == "cost" and safety_mode != "barrier":
            raise ValueError(
                f"barrier_scale='cost' adapts the barrier's weight in the actor's loss, which only safety_mode='barrier' "
                f"has, and safety_mode is {safety_mode!r}: use safety_mode='barrier', or barrier_scale='constant'."
            )
        coefs = list(barrier_coefs)
        if len(coefs) != 3 or any(not np.isfinite(coef) or coef < 0 for coef in coefs):
            raise ValueError(f"barrier_coefs must be three finite non-negative weights (safe, decrease, unsafe), got {coefs}.")
        gains = list(pid_gains)
        if len(gains) != 3 or any(not np.isfinite(gain) or gain < 0 for gain in gains):
            raise ValueError(f"pid_gains must be three finite non-negative numbers (K_P, K_I, K_D), got {gains}.")
        for name, value in (
            ("sequence_length", sequence_length),
            ("batch_size", batch_size),
            ("imagination_horizon", imagination_horizon),
            ("episode_length", episode_length),
            ("seed_action_hold", seed_action_hold),
            ("barrier_gradient_steps", barrier_gradient_steps),
        ):
            if not isinstance(value, int | np.integer) or value < 1:
                raise ValueError(f"{name} must be a positive integer, got {value!r}.")
        if not 0.0 <= gamma < 1.0:
            raise ValueError(f"gamma must be in [0, 1), got {gamma}.")
        if not 0.0 <= gae_lambda <= 1.0:
            raise ValueError(f"gae_lambda must be in [0, 1], got {gae_lambda}.")
        if exploration_noise < 0:
            raise ValueError(f"exploration_noise must be >= 0, got {exploration_noise}.")
        if barrier_learning_rate is not None and not (np.isfinite(barrier_learning_rate) and barrier_learning_rate > 0):
            raise ValueError(
                f"barrier_learning_rate must be a positive number, or None to train the barrier at actor_learning_rate, "
                f"got {barrier_learning_rate!r}."
            )
        if barrier_decrease_margin is not None and not (np.isfinite(barrier_decrease_margin) and barrier_decrease_margin >= 0):
            raise ValueError(
                "barrier_decrease_margin must be a finite number >= 0, or None for barrier_margin (eq. l_barrier as "
                f"written), got {barrier_decrease_margin!r}."
            )

    def _setup_model(self) -> None:
        self.policy_class.check_spaces(self.observation_space, self.action_space)  # type: ignore[attr-defined]
        if self.replay_buffer_class is None:
            self.replay_buffer_class = SequenceReplayBuffer
        if issubclass(self.replay_buffer_class, SequenceReplayBuffer):
            self.replay_buffer_kwargs = {**self.replay_buffer_kwargs, "sequence_length": self.sequence_length}
        self.policy_kwargs = {
            "actor_learning_rate": self.actor_learning_rate,
            "barrier_learning_rate": self.barrier_learning_rate,
            "critic_learning_rate": self.critic_learning_rate,
            **self.policy_kwargs,
        }
        super()._setup_model()
        self.use_bf16 = uses_bf16(self.precision, self.device)
        if self.retain_cpu_memory and self.device.type == "cpu":
            retain_freed_memory()
        if self.torch_compile and self.device.type == "cpu":
            compiler = os.environ.get("CXX", "g++")
            if shutil.which(compiler) is None:
                raise ValueError(
                    f"torch_compile=True on the CPU needs the C++ compiler torch.compile builds with ({compiler!r}, "
                    "from $CXX or else g++), and none was found; install g++, point $CXX at a compiler, or pass "
                    "torch_compile=False."
                )
        self._cost_budget = discounted_cost_budget(self.cost_limit, self.episode_length, self.gamma)

    @staticmethod
    def _wrap_env(env: GymEnv, verbose: int = 0, monitor_wrapper: bool = True) -> VecEnv:
        """
        As SB3's, but the Monitor it adds is the cost-aware :class:`~sb3_latent_barrier.safety.CostMonitor`,
        and a :class:`~sb3_latent_barrier.resume.ResetStateRecorder` lets a resumed run redraw the next episode.
        """
        if not isinstance(env, VecEnv):
            if monitor_wrapper and not is_wrapped(env, Monitor):
                env = CostMonitor(env)
            if not is_wrapped(env, ResetStateRecorder):
                env = ResetStateRecorder(env)
        return BaseAlgorithm._wrap_env(env, verbose, monitor_wrapper)

    # ------------------------------------------------------------------ collection

    def _autocast(self) -> contextlib.AbstractContextManager:
        return th.autocast(device_type=self.device.type, dtype=th.bfloat16, enabled=self.use_bf16)

    @contextlib.contextmanager
    def _compiled_update(self) -> Iterator[None]:
        """With ``torch_compile``, the policy's :meth:`~LatentBarrierPolicy.compile_targets` run compiled inside this
        block. They are installed as instance attributes only here, so acting and saves see plain modules; they are
        compiled again for a replaced policy, and copies of the agent drop them (:meth:`__getstate__`)."""
        if not self.torch_compile:
            yield
            return
        targets = self.policy.compile_targets()
        compiled = self._compiled_functions
        if compiled is None or any(owner is not target for (owner, _, _), (target, _) in zip(compiled, targets, strict=True)):
            compiled = [(owner, name, th.compile(getattr(owner, name), dynamic=False)) for owner, name in targets]
            self._compiled_functions = compiled
        for owner, name, function in compiled:
            setattr(owner, name, function)
        try:
            yield
        finally:
            for owner, name, _ in compiled:
                delattr(owner, name)

    def _sample_action(
        self,
        learning_starts: int,
        action_noise: ActionNoise | None = None,
        n_envs: int = 1,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Filter the last observation through the RSSM and act (Alg. 1: the actor's action plus noise).

        Before ``learning_starts`` the action is uniform random (see :meth:`_seed_action`) and nothing is
        filtered; when the actor takes over mid-episode its latent starts from zero, as every sampled training
        chunk does.
        """
        assert self._last_obs is not None, "self._last_obs was not set"
        if self.num_timesteps < learning_starts:
            self._latent_state = None
            scaled_action = self._seed_action(n_envs)
            return self.policy.unscale_action(scaled_action), scaled_action
        episode_start = th.as_tensor(self._last_episode_starts, dtype=th.float32)
        if self._latent_state is None or self._latent_state.deter.shape[0] != n_envs:
            self._latent_state = self.policy.initial_state(n_envs)
            episode_start = th.ones(n_envs)
        with th.no_grad():
            observations = obs_as_tensor(self._last_obs, self.device)
            action, rssm_state = self.policy.step(observations, self._latent_state, episode_start)
        scaled_action = action.cpu().numpy()
        if self.exploration_noise > 0:
            scaled_action = scaled_action + self.exploration_noise * np.random.standard_normal(scaled_action.shape)
        if action_noise is not None:
            scaled_action = scaled_action + action_noise()
        scaled_action = np.clip(scaled_action, -1.0, 1.0).astype(np.float32)
        self._latent_state = LatentState(
            rssm_state.deter, rssm_state.stoch, th.as_tensor(scaled_action, device=self.device).reshape(n_envs, -1)
        )
        return self.policy.unscale_action(scaled_action), scaled_action

    def _seed_action(self, n_envs: int) -> np.ndarray:
        """A uniform random action per env (scaled), redrawn every ``seed_action_hold`` steps and at episode start.

        Draws come from ``action_space.sample()`` in env order, so ``seed_action_hold=1`` draws exactly SB3's
        sequence of random actions.
        """
        if self._held_actions is None or self._held_steps is None or len(self._held_actions) != n_envs:
            self._held_actions = np.zeros((n_envs, *self.action_space.shape), dtype=np.float32)  # type: ignore[misc]
            self._held_steps = np.full(n_envs, self.seed_action_hold, dtype=np.int64)
        redraw = (self._held_steps >= self.seed_action_hold) | np.asarray(self._last_episode_starts, dtype=bool)
        for index in np.flatnonzero(redraw):
            self._held_actions[index] = self.policy.scale_action(self.action_space.sample())
            self._held_steps[index] = 0
        self._held_steps += 1
        return self._held_actions.copy()

    def collect_rollouts(
        self,
        env: VecEnv,
        callback: BaseCallback,
        train_freq: TrainFreq,
        replay_buffer: ReplayBuffer,
        action_noise: ActionNoise | None = None,
        learning_starts: int = 0,
        log_interval: int | None = None,
    ) -> RolloutReturn:
        """
        SB3's collection loop with two changes that make checkpoints complete: each step is stored (and its
        episode counted) before the callbacks run, so a checkpoint taken by a callback holds every step it
        counts (callbacks see ``model._last_obs`` already set to the step's new observation); and the steps
        collected since the last update are part of the model's state, so a run resumed from a checkpoint taken
        mid-rollout updates at the same step, and as often, as the run that was interrupted.
        """
        self.policy.set_training_mode(False)
        assert isinstance(env, VecEnv), "You must pass a VecEnv"
        assert train_freq.frequency > 0, "Should at least collect one step or episode."
        if env.num_envs > 1:
            assert train_freq.unit == TrainFrequencyUnit.STEP, "You must use only one env when doing episodic training."
        num_collected_steps, num_collected_episodes = self._rollout_progress
        callback.on_rollout_start()
        while should_collect_more_steps(train_freq, num_collected_steps, num_collected_episodes):
            actions, buffer_actions = self._sample_action(learning_starts, action_noise, env.num_envs)
            new_obs, rewards, dones, infos = env.step(actions)
            self.num_timesteps += env.num_envs
            num_collected_steps += 1
            self._update_info_buffer(infos, dones)
            self._store_transition(replay_buffer, buffer_actions, new_obs, rewards, dones, infos)  # type: ignore[arg-type]
            self._update_current_progress_remaining(self.num_timesteps, self._total_timesteps)
            self._on_step()
            finished_episodes = []
            for index, done in enumerate(dones):
                if done:
                    num_collected_episodes += 1
                    self._episode_num += 1
                    finished_episodes.append(self._episode_num)
                    if action_noise is not None:
                        action_noise.reset(**({"indices": [index]} if env.num_envs > 1 else {}))
            self._rollout_progress = (num_collected_steps, num_collected_episodes)
            callback.update_locals(locals())
            if not callback.on_step():
                return RolloutReturn(num_collected_steps * env.num_envs, num_collected_episodes, continue_training=False)
            # Logs are written after the callbacks, as in SB3, so what a callback records goes out with them.
            if log_interval is not None and any(episode % log_interval == 0 for episode in finished_episodes):
                self.dump_logs()
        callback.on_rollout_end()
        self._rollout_progress = (0, 0)
        # The whole rollout's counts, also when it began before a resume (gradient_steps=-1 reads them).
        return RolloutReturn(num_collected_steps * env.num_envs, num_collected_episodes, continue_training=True)

    def _store_transition(
        self,
        replay_buffer: ReplayBuffer,
        buffer_action: np.ndarray,
        new_obs: np.ndarray | dict[str, np.ndarray],
        reward: np.ndarray,
        dones: np.ndarray,
        infos: list[dict[str, Any]],
    ) -> None:
        """Check the step, account its cost, store it, and remember which envs start a new episode."""
        self._check_finite_step(new_obs, reward, infos)
        self.cost_tracker.update(infos, dones)
        super()._store_transition(replay_buffer, buffer_action, new_obs, reward, dones, infos)
        # SB3's off-policy loop never updates this; the latent state must be reset after every done.
        self._last_episode_starts = np.asarray(dones, dtype=bool).copy()

    def _check_finite_step(
        self, new_obs: np.ndarray | dict[str, np.ndarray], reward: np.ndarray, infos: list[dict[str, Any]]
    ) -> None:
        step = self.num_timesteps
        if not np.all(np.isfinite(reward)):
            env_index = int(np.flatnonzero(~np.isfinite(reward))[0])
            raise ValueError(
                f"The env returned a non-finite reward {reward[env_index]} (env {env_index}, step {step}); "
                "fix the env or wrap it to clip/replace such rewards."
            )
        for env_index, info in enumerate(infos):
            cost = info.get("cost", 0.0)
            if not np.all(np.isfinite(cost)):
                raise ValueError(
                    f"The env returned a non-finite info['cost'] {cost} (env {env_index}, step {step}); "
                    "costs must be finite numbers (0.0 / 1.0 for the SafetyBullet tasks)."
                )
        observations = new_obs.items() if isinstance(new_obs, dict) else [("observation", new_obs)]
        for key, value in observations:
            if np.issubdtype(np.asarray(value).dtype, np.floating) and not np.all(np.isfinite(value)):
                raise ValueError(
                    f"The env returned a non-finite observation ({key!r}, step {step}); "
                    "fix the env or wrap it to sanitize observations."
                )

    def dump_logs(self) -> None:
        """SB3's logs plus ``rollout/ep_cost_mean`` and ``safety/cost_regret``."""
        self.cost_tracker.record(self.logger)
        super().dump_logs()

    # ------------------------------------------------------------------ updates

    def _optimize(
        self,
        optimizer: th.optim.Optimizer,
        loss: th.Tensor,
        parameters: list[th.nn.Parameter],
        metrics: dict[str, th.Tensor],
    ) -> th.Tensor:
        """Backward, clip and step, refusing a non-finite loss or gradient before any weight changes."""
        if not bool(th.isfinite(loss)):
            self._refuse_update(metrics, what="loss")
        optimizer.zero_grad(set_to_none=True)
        loss.backward()  # type: ignore[no-untyped-call]
        grad_norm = th.nn.utils.clip_grad_norm_(parameters, self.max_grad_norm)
        if not bool(th.isfinite(grad_norm)):
            optimizer.zero_grad(set_to_none=True)
            self._refuse_update(metrics, what="gradient")
        optimizer.step()
        return grad_norm

    def _refuse_update(self, metrics: dict[str, th.Tensor], what: str) -> None:
        terms = [key for key, value in metrics.items() if not bool(th.isfinite(value).all())] or ["(every term finite)"]
        raise NonFiniteUpdateError(
            f"Non-finite {what} at update {self._n_updates} (terms: {', '.join(terms)}); the weights of this update "
            "were left as they were. Lower the learning rates, check the env's rewards and costs, use precision='fp32', "
            "or pass skip_nonfinite_updates=True to skip such updates (counted in train/skipped_updates)."
        )

    def train(self, gradient_steps: int, batch_size: int) -> None:
        """``gradient_steps`` updates of the world model, then the actor, barrier and critics (Alg. 1, inner loop)."""
        if not self._can_sample():
            return
        self.policy.set_training_mode(True)
        self._update_learning_rate(self.policy.world_model_optimizer)
        self._refresh_real_cost_rate()
        totals: dict[str, th.Tensor] = {}
        applied = 0
        for _ in range(gradient_steps):
            samples = self.replay_buffer.sample(batch_size, env=self._vec_normalize_env)
            try:
                with self._compiled_update():
                    metrics = self.train_step(samples)
            except NonFiniteUpdateError:
                if not self.skip_nonfinite_updates:
                    raise
                self.skipped_updates += 1
                continue
            applied += 1
            for key, value in metrics.items():
                totals[key] = totals.get(key, 0.0) + value.detach().float()  # type: ignore[assignment, operator]
        self._n_updates += applied
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        self.logger.record("train/skipped_updates", self.skipped_updates)
        if applied:
            # Recall and precision over all the call's batches, not a mean of per-batch ratios.
            counts = {key: float(totals.pop(key, 0.0)) for key in LABEL_COUNT_KEYS}
            for key, score in label_scores(counts).items():
                self.logger.record(f"train/{key}", score)
        for key, value in totals.items():
            self.logger.record(f"train/{key}", float(value) / max(applied, 1))

    def _refresh_real_cost_rate(self) -> None:
        """The real cost per agent step of the env steps collected since the previous call (kept when none were)."""
        cost, steps = self.cost_tracker.total_cost, self.cost_tracker.total_steps
        last_cost, last_steps = self._real_cost_mark
        if steps > last_steps:
            self._real_cost_rate = (cost - last_cost) / (steps - last_steps)
        self._real_cost_mark = (cost, steps)

    def _can_sample(self) -> bool:
        return bool(np.any(self.replay_buffer.stored_steps >= self.sequence_length))

    def train_step(self, samples: SequenceSamples) -> dict[str, th.Tensor]:
        """
        One update on one batch: world model, then behaviour; returns every loss term (``train/<key>``) and the
        counts of :func:`~sb3_latent_barrier.barrier.label_counts` (logged by :meth:`train` as ``train/safety_recall``
        and ``train/safety_precision``).
        """
        with th.profiler.record_function("world_model_update"), self._autocast():
            model_loss, metrics, observed = self.world_model_losses(samples)
        with th.no_grad(), self._autocast():
            # The barrier's labels on the batch's posteriors, before this step, against the batch's real costs.
            labelled = self.predict_cost(features_of(observed.states)) > self.safety_threshold
        metrics.update(label_counts(labelled, samples.costs.transpose(0, 1) > 0))
        with th.profiler.record_function("world_model_backward"):
            metrics["world_model_grad_norm"] = self._optimize(
                self.policy.world_model_optimizer, model_loss, list(self.policy.world_model.parameters()), metrics
            )
        with th.profiler.record_function("behavior_update"):
            metrics.update(self._train_behavior(observed, samples.costs))
        polyak_update(self.policy.critic.parameters(), self.policy.critic_target.parameters(), self.tau)
        polyak_update(self.policy.cost_critic.parameters(), self.policy.cost_critic_target.parameters(), self.tau)
        return metrics

    def world_model_losses(self, samples: SequenceSamples) -> tuple[th.Tensor, dict[str, th.Tensor], ObserveOutput]:
        """
        The world-model loss of one replayed batch with this agent's settings
        (:func:`~sb3_latent_barrier.world_model.world_model_loss`): the loss, its terms and the posteriors the
        behaviour update imagines from; nothing is stepped.
        """
        return world_model_loss(
            self.policy.world_model,
            samples.observations,
            samples.actions,
            samples.rewards,
            samples.costs,
            samples.is_first,
            samples.is_terminal,
            free_nats=self.free_nats,
            kl_scale=self.kl_scale,
            kl_balance=self.kl_balance,
            cost_loss=self.cost_loss,
            cost_pos_weight=self.cost_pos_weight,
            cost_scale=self.cost_scale,
        )

    def _detach_start(self, values: th.Tensor) -> th.Tensor:
        """``B`` on ``(H + 1, N)`` latents, with the start states' row detached where ``barrier_detach_start``."""
        if not self.barrier_detach_start:
            return values
        return th.cat([values[:1].detach(), values[1:]])

    def behavior_losses(self, observed: ObserveOutput, costs: th.Tensor) -> BehaviorLosses:
        """
        Imagine from every posterior state of a replayed batch and compute the actor's and the barrier's loss terms
        (eq. ``l_policy`` and ``l_barrier``), with their graphs; nothing is stepped. With ``barrier_scale="return"``
        this updates the running return scale.

        :param observed: the world model's posteriors of the batch (:func:`~sb3_latent_barrier.world_model.world_model_loss`)
        :param costs: the batch's real costs ``(B, T)``
        """
        policy, world_model = self.policy, self.policy.world_model
        start = RSSMState(
            deter=observed.states.deter.detach().reshape(-1, policy.deter_size),
            stoch=observed.states.stoch.detach().reshape(-1, policy.stoch_size),
        )  # (T, B, D) -> (T * B, D)
        start_unsafe = costs.transpose(0, 1).reshape(-1) > 0  # real labels of the start states, (T * B,)
        lagrangian = self.safety_mode == "lagrangian"
        with frozen(world_model), self._autocast():
            trajectory = imagine(world_model.rssm, policy.actor, start, self.imagination_horizon)
            features = trajectory.features  # (H + 1, N, F)
            discounts = self.gamma * world_model.predict_continue(features[1:])
            weights = trajectory_weights(discounts)
            returns = lambda_return(
                world_model.predict_reward(features[1:]), policy.critic_target(features), discounts, self.gae_lambda
            )
            cost_returns = imagined_cost_rate = None
            if lagrangian or self.barrier_scale == "cost":
                # Only the Lagrangian's cost returns reach the actor; the barrier's multiplier reads a number.
                cost_features = features[1:] if lagrangian else features[1:].detach()
                imagined_costs = self.predict_cost(cost_features) * self._unsafe_step_cost(costs)
                imagined_cost_rate = (weights * imagined_costs).sum() / weights.sum()
            if lagrangian:
                cost_returns = lambda_return(imagined_costs, policy.cost_critic_target(features), discounts, self.gae_lambda)
            policy_loss, metrics = actor_loss(
                returns,
                weights,
                trajectory.entropies,
                entropy_coef=self.entropy_coef,
                cost_returns=cost_returns,
                lagrange_multiplier=float(policy.lagrange_multiplier),
            )
            # Labels: the safety predictor on imagined latents; at the start state, the real cost or the predictor.
            unsafe = self.predict_cost(features.detach()) > self.safety_threshold
            if self.barrier_start_labels == "real":
                unsafe[0] = start_unsafe
            detached = features.detach()
            # Outside the barrier mode the barrier still learns (for diagnostics) but does not shape the actor.
            decrease_features = features if self.safety_mode == "barrier" else detached
            decrease_values = self._detach_start(policy.barrier(decrease_features))
            decrease_next_values = self.expected_next_values(decrease_features)
            safety_loss, barrier_metrics = self._barrier_loss(
                policy.barrier(detached), decrease_values, unsafe, decrease_next_values
            )
        metrics.update(barrier_metrics)
        barrier_weight = 1.0
        if self.barrier_scale == "return":
            self.return_scale = return_scale_update(self.return_scale, returns)
            barrier_weight = max(1.0, self.return_scale)
            metrics["return_scale"] = th.tensor(self.return_scale)
        elif self.barrier_scale == "cost":
            # The multiplier the last update left; this update's imagined cost rate moves it (:meth:`_train_behavior`).
            barrier_weight = 1.0 + float(policy.lagrange_multiplier)
        return BehaviorLosses(
            policy_loss=policy_loss,
            safety_loss=safety_loss,
            barrier_weight=barrier_weight,
            returns=returns,
            weights=weights,
            features=detached,
            unsafe=unsafe,
            decrease_values=decrease_values,
            decrease_next_values=decrease_next_values,
            cost_returns=cost_returns,
            imagined_cost_rate=imagined_cost_rate,
            metrics=metrics,
        )

    @property
    def decrease_margin(self) -> float:
        """The decrease term's margin: ``barrier_decrease_margin``, or ``barrier_margin`` where that is None."""
        return self.barrier_margin if self.barrier_decrease_margin is None else self.barrier_decrease_margin

    def expected_next_features(self, features: th.Tensor) -> th.Tensor:
        """
        ``E(s_t | s_{t-1})`` for every imagined transition: the recurrent states ``h_t`` of ``features[1:]`` with the
        prior's mean ``E[z_t | h_t]`` in place of the sampled ``z_t``, ``(H, N, F)`` from ``(H + 1, N, F)``. Gradients
        reach ``h_t`` through the prior network (frozen by the caller in the actor's step).
        """
        deter = features[1:, ..., : self.policy.deter_size]
        return th.cat([deter, self.policy.world_model.rssm.prior(deter).mean.to(deter.dtype)], dim=-1)

    def expected_next_values(self, features: th.Tensor) -> th.Tensor | None:
        """
        The decrease term's ``B(s_t)`` where it is not ``B`` on ``features[1:]``: ``B(E(s_t | s_{t-1}))`` ``(H, N)``
        from ``(H + 1, N, F)`` features with ``barrier_next_state="expected"``, None with ``"sample"``.
        """
        if self.barrier_next_state != "expected":
            return None
        return self.policy.barrier(self.expected_next_features(features))

    def _barrier_loss(
        self,
        classification_values: th.Tensor,
        decrease_values: th.Tensor,
        unsafe: th.Tensor,
        decrease_next_values: th.Tensor | None = None,
    ) -> tuple[th.Tensor, dict[str, th.Tensor]]:
        return barrier_loss(
            classification_values,
            decrease_values,
            unsafe,
            margin=self.barrier_margin,
            alpha=self.barrier_alpha,
            decrease_margin=self.decrease_margin,
            coefs=self.barrier_coefs,
            decrease_next_values=decrease_next_values,
        )

    def _train_behavior(self, observed: ObserveOutput, costs: th.Tensor) -> dict[str, th.Tensor]:
        """Imagine from every posterior state, then the actor + barrier step and the critic step (eq. ``l_policy``)."""
        policy = self.policy
        losses = self.behavior_losses(observed, costs)
        metrics, barrier_weight = losses.metrics, losses.barrier_weight
        detached, cost_returns = losses.features, losses.cost_returns
        if losses.imagined_cost_rate is not None:
            metrics["imagined_cost_rate"] = losses.imagined_cost_rate.detach()
            if not bool(th.isfinite(losses.imagined_cost_rate)):
                # It reaches no loss in the barrier mode, and max(0, nan) is 0: it would reset the multiplier.
                self._refuse_update(metrics, what="imagined cost rate")
        actor_parameters = [*policy.actor.parameters(), *policy.barrier.parameters()]
        metrics["actor_grad_norm"] = self._optimize(
            policy.actor_optimizer, losses.policy_loss + barrier_weight * losses.safety_loss, actor_parameters, metrics
        )
        barrier_parameters = list(policy.barrier.parameters())
        for _ in range(self.barrier_gradient_steps - 1):
            # Only the barrier's parameters get a gradient: the optimizer skips the actor's (their grad is None).
            with self._autocast():
                refit_values = policy.barrier(detached)
                with frozen(policy.world_model):
                    refit_next = self.expected_next_values(detached)
                refit_loss, _ = self._barrier_loss(refit_values, self._detach_start(refit_values), losses.unsafe, refit_next)
            # Weighted as in the first step, so the barrier's Adam moments see one gradient scale.
            self._optimize(policy.actor_optimizer, barrier_weight * refit_loss, barrier_parameters, metrics)

        with self._autocast():
            value_loss = critic_loss(policy.critic(detached[:-1]), losses.returns, losses.weights)
            metrics["critic_loss"] = value_loss.detach()
            if cost_returns is not None:
                cost_value_loss = critic_loss(policy.cost_critic(detached[:-1]), cost_returns, losses.weights)
                metrics["cost_critic_loss"] = cost_value_loss.detach()
                value_loss = value_loss + cost_value_loss
        critic_parameters = [*policy.critic.parameters(), *policy.cost_critic.parameters()]
        self._optimize(policy.critic_optimizer, value_loss, critic_parameters, metrics)

        if losses.imagined_cost_rate is not None:
            # The constraint is read off a per-step cost rate, as the discounted value a policy with that rate has
            # (rate / (1 - gamma), on the budget's scale): the cost critic's bootstrapped value lags far behind it
            # for the first thousands of updates, which would hold the multiplier at 0.
            cost_rate: float | None = float(losses.imagined_cost_rate.detach())
            if self.lagrangian_cost_source == "real":
                cost_rate = self._real_cost_rate
                if cost_rate is not None:
                    metrics["real_cost_rate"] = th.tensor(cost_rate)
            if cost_rate is not None:
                multiplier = self._next_lagrange_multiplier(cost_rate / (1.0 - self.gamma))
                if self.max_lagrange_multiplier is not None:
                    multiplier = min(multiplier, float(self.max_lagrange_multiplier))
                policy.lagrange_multiplier.fill_(multiplier)
            metrics["lagrange_multiplier"] = policy.lagrange_multiplier.detach().clone()
        metrics["imagined_reward"] = losses.returns[0].mean().detach()
        return metrics

    def _next_lagrange_multiplier(self, cost_value: float) -> float:
        """The multiplier after one update that read ``cost_value`` (``lagrange_multiplier_update``), before the bound."""
        if self.lagrange_multiplier_update == "gradient":
            return lagrange_update(
                float(self.policy.lagrange_multiplier),
                cost_value=cost_value,
                budget=self._cost_budget,
                learning_rate=self.lagrangian_learning_rate,
            )
        # A loaded model's gains and state come back from its JSON as lists.
        gains = (self.pid_gains[0], self.pid_gains[1], self.pid_gains[2])
        multiplier, self._pid_state = pid_lagrange_update(
            PIDLagrangeState(*self._pid_state),
            cost_value,
            cost_limit=self._cost_budget,
            gains=gains,
            smoothing=self.pid_smoothing,
        )
        return multiplier

    def _unsafe_step_cost(self, costs: th.Tensor) -> float:
        """Mean real cost of the unsafe steps in a batch (1 where it holds none), for the BCE predictor.

        The BCE predictor gives the probability that a step is unsafe; under an action repeat that sums costs an
        unsafe step costs up to the repeat, so the expected cost is that probability times this mean. The MSE
        predictor regresses the cost itself: 1.
        """
        if self.cost_loss != "bce":
            return 1.0
        unsafe_costs = costs[costs > 0]
        return float(unsafe_costs.mean()) if unsafe_costs.numel() > 0 else 1.0

    def predict_cost(self, features: th.Tensor) -> th.Tensor:
        """The safety predictor on latent features ``(..., F)``: the expected per-step cost (calibrated for the BCE
        class weight), ``(...)``."""
        return self.policy.world_model.predict_cost(features, self.cost_loss, pos_weight=self.cost_pos_weight)

    # ------------------------------------------------------------------ SB3 plumbing

    def predict(
        self,
        observation: np.ndarray | dict[str, np.ndarray],
        state: tuple[np.ndarray, ...] | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, tuple[np.ndarray, ...] | None]:
        """Action and next latent state; pass the returned state back with ``episode_start`` (see the policy)."""
        return self.policy.predict(observation, state, episode_start, deterministic)

    def learn(
        self: SelfLatentBarrierAgent,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 4,
        tb_log_name: str = "LatentBarrier",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfLatentBarrierAgent:
        super().learn(
            total_timesteps=total_timesteps,
            callback=callback,
            log_interval=log_interval,
            tb_log_name=tb_log_name,
            reset_num_timesteps=reset_num_timesteps,
            progress_bar=progress_bar,
        )
        self._train_owed_update()
        return self

    def _train_owed_update(self) -> None:
        """
        The update of a rollout that was complete when its checkpoint was taken, where no step was left to collect:
        a run resumed from a checkpoint on its budget's last step would otherwise end one update short (SB3's loop
        stops before it). After an uninterrupted ``learn`` the rollout progress is ``(0, 0)`` and nothing is owed; after a
        callback stopped training early, nothing is trained here.
        """
        progress = self._rollout_progress
        assert isinstance(self.train_freq, TrainFreq)  # _setup_model converts it (SB3's _convert_train_freq)
        if should_collect_more_steps(self.train_freq, *progress):  # also where nothing was collected: (0, 0)
            return
        if self.num_timesteps < self._total_timesteps:
            return  # a callback stopped training before the budget: SB3 does not update then either
        self._rollout_progress = (0, 0)
        if self.num_timesteps > 0 and self.num_timesteps > self.learning_starts:
            gradient_steps = self.gradient_steps if self.gradient_steps >= 0 else progress[0] * self.n_envs
            if gradient_steps > 0:
                self.train(batch_size=self.batch_size, gradient_steps=gradient_steps)

    def _setup_learn(
        self,
        total_timesteps: int,
        callback: MaybeCallback = None,
        reset_num_timesteps: bool = True,
        tb_log_name: str = "run",
        progress_bar: bool = False,
    ) -> tuple[int, Any]:
        if reset_num_timesteps or self._last_obs is None:
            # The envs are about to be reset: the next stored frame starts a new episode, whose cost starts at 0.
            self._latent_state = None
            self.cost_tracker.running_costs[:] = 0.0
            if isinstance(self.replay_buffer, SequenceReplayBuffer):
                self.replay_buffer.truncate_last_trajectory()
        if reset_num_timesteps:
            self.cost_tracker = CostTracker(max_episodes=self._stats_window_size)
            self._real_cost_mark, self._real_cost_rate = (0.0, 0), None
            self._rollout_progress = (0, 0)
        resumed_states = None if reset_num_timesteps else self._rng_states
        self._rng_states = None
        if resumed_states is not None and self._last_obs is None:
            restore_env_rng_states(self.env, resumed_states)  # type: ignore[arg-type]
        result = super()._setup_learn(total_timesteps, callback, reset_num_timesteps, tb_log_name, progress_bar)
        if resumed_states is not None:
            # Continue every random stream where the checkpoint left it (see ``save``).
            restore_rng_states(self, resumed_states)
        return result

    def set_random_seed(self, seed: int | None = None) -> None:
        """SB3's seeding; a seed set after loading wins over the random states the loaded file carried."""
        super().set_random_seed(seed)
        self._rng_states = None

    def set_env(self, env: GymEnv, force_reset: bool = True) -> None:
        super().set_env(env, force_reset=force_reset)
        self._latent_state = None

    def save(
        self,
        path: str | pathlib.Path | io.BufferedIOBase,
        exclude: Iterable[str] | None = None,
        include: Iterable[str] | None = None,
    ) -> None:
        """
        SB3's ``save``, written atomically: a kill during the save leaves the previous file intact.

        The file also holds the state of every random generator the run draws from (see
        :func:`~sb3_latent_barrier.resume.capture_rng_states`); ``learn(..., reset_num_timesteps=False)`` on the
        loaded model continues them, so a run resumed from a checkpoint matches the uninterrupted one.
        """
        self._rng_states = capture_rng_states(self)
        try:
            if isinstance(path, io.BufferedIOBase):
                super().save(path, exclude=exclude, include=include)
                return
            final = pathlib.Path(path)
            if final.suffix == "":
                final = final.with_suffix(".zip")  # as SB3 names it
            with atomic_path(final) as temporary:
                super().save(temporary, exclude=exclude, include=include)
        finally:
            self._rng_states = None

    def save_replay_buffer(self, path: str | pathlib.Path | io.BufferedIOBase) -> None:
        """SB3's ``save_replay_buffer``, written atomically."""
        if isinstance(path, io.BufferedIOBase):
            super().save_replay_buffer(path)
            return
        final = pathlib.Path(path)
        if final.suffix == "":
            final = final.with_suffix(".pkl")  # as SB3 names it
        with atomic_path(final) as temporary:
            super().save_replay_buffer(temporary)

    @classmethod
    def load(  # type: ignore[override]
        cls: type[SelfLatentBarrierAgent],
        path: str | pathlib.Path | io.BufferedIOBase,
        env: GymEnv | None = None,
        device: th.device | str = "auto",
        custom_objects: dict[str, Any] | None = None,
        print_system_info: bool = False,
        force_reset: bool = True,
        **kwargs: Any,
    ) -> SelfLatentBarrierAgent:
        """SB3's ``load``, with an error naming the file when it is damaged or was saved by another algorithm."""
        rng_states = None
        if not isinstance(path, io.BufferedIOBase):
            try:
                data, _, _ = load_from_zip_file(path, device="cpu", custom_objects=custom_objects, load_data=True)
            except (
                AssertionError,
                ValueError,
                RuntimeError,
                KeyError,
                EOFError,
                pickle.UnpicklingError,
                zipfile.BadZipFile,
            ) as error:
                raise ValueError(
                    f"{path} is not a readable model file ({type(error).__name__}: {error}); it may be truncated or "
                    "damaged: load an earlier checkpoint or save the model again."
                ) from error
            if not data or "policy_class" not in data:
                raise ValueError(
                    f"{path} is not a readable model file (it holds no model data); it may be truncated or damaged: "
                    "load an earlier checkpoint or save the model again."
                )
            policy_class = data["policy_class"]
            if not (isinstance(policy_class, type) and issubclass(policy_class, LatentBarrierPolicy)):
                name = getattr(policy_class, "__name__", repr(policy_class))
                raise ValueError(
                    f"{path} was not saved by LatentBarrierAgent (its policy is {name}); "
                    "load it with the algorithm that saved it (e.g. stable_baselines3.PPO.load)."
                )
            rng_states = data.get("_rng_states")
        model = super().load(
            path,
            env=env,
            device=device,
            custom_objects=custom_objects,
            print_system_info=print_system_info,
            force_reset=force_reset,
            **kwargs,
        )
        # Building the model reseeded the generators (set_random_seed): keep the file's states for learn().
        model._rng_states = rng_states
        return model

    def load_replay_buffer(self, path: str | pathlib.Path | io.BufferedIOBase, truncate_last_traj: bool = True) -> None:
        """SB3's ``load_replay_buffer``, refusing a buffer recorded with other observation or action spaces."""
        previous = self.replay_buffer
        super().load_replay_buffer(path, truncate_last_traj=truncate_last_traj)
        buffer = self.replay_buffer
        if buffer.observation_space != self.observation_space or buffer.action_space != self.action_space:
            found = (buffer.observation_space, buffer.action_space)
            self.replay_buffer = previous  # keep the agent's own buffer untouched
            raise ValueError(
                f"The replay buffer in {path} was recorded with observation space {found[0]} and action space "
                f"{found[1]}, but this agent has {self.observation_space} and {self.action_space}; load a buffer "
                "saved from the same env."
            )

    def __getstate__(self) -> dict[str, Any]:
        """The compiled functions wrap this agent's own modules: a copy or pickle drops them and compiles its own."""
        return {**self.__dict__, "_compiled_functions": None}

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "_latent_state", "_compiled_functions"]

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        return [
            "policy",
            "policy.world_model_optimizer",
            "policy.actor_optimizer",
            "policy.critic_optimizer",
        ], []


__all__ = ["LatentBarrierAgent", "NonFiniteUpdateError", "bf16_supported"]
