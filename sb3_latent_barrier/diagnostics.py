"""
What the latent model and the barrier see on real episodes: roll a trained agent out, keep
its posterior latent at every step, and score the safety predictor (ROC AUC against the real
cost labels), the barrier (sign agreement: ``B > 0`` on safe steps, ``B < 0`` on unsafe ones)
and the decoder (real vs reconstructed frames); score the safety predictor where the barrier
reads it, on latents the learned dynamics imagine open loop from those posteriors; profile
the barrier along the actor's imagined trajectories, where its hinge terms are trained; and
split the barrier's errors by how near a hazard they fall and whether the imagination from
them meets one.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np
import torch as th
from stable_baselines3.common.vec_env import VecEnv

from sb3_latent_barrier.barrier import decrease_hinge
from sb3_latent_barrier.behavior import imagine
from sb3_latent_barrier.world_model import RSSMState, features_of

if TYPE_CHECKING:
    from sb3_latent_barrier.agent import LatentBarrierAgent


class LatentEpisodes(NamedTuple):
    """Per-step records of real episodes, concatenated over steps ``N``."""

    observations: np.ndarray  # (N, C, H, W) uint8 frames as the model saw them (channel-first), or (N, D)
    features: np.ndarray  # (N, F) posterior latent features [h, z]
    actions: np.ndarray  # (N, A) the action taken after the observation, in the policy's [-1, 1] scale
    costs: np.ndarray  # (N,) real per-step cost received on arriving at the observation
    rewards: np.ndarray  # (N,)
    predicted_costs: np.ndarray  # (N,) the safety predictor on the latent
    barrier_values: np.ndarray  # (N,) B on the latent
    episode_index: np.ndarray  # (N,) which episode each step belongs to
    kind_costs: dict[str, np.ndarray]  # per constrained kind, from info's ``cost_<kind>`` entries: (N,) each, as ``costs``


def collect_latent_episodes(
    model: LatentBarrierAgent,
    env: VecEnv,
    n_episodes: int,
    deterministic: bool = False,
    random_action_hold: int = 0,
    seed: int | None = None,
) -> LatentEpisodes:
    """Run ``model`` on a single-env ``VecEnv`` and record the latent, predictions and real labels at each step.

    The cost of step ``t`` is attached to the observation it leads to, as in the replay buffer.

    :param random_action_hold: 0 acts with the model's policy. ``k >= 1`` acts with uniform random actions, each
        held ``k`` steps and redrawn at every episode start (the seed phase's behaviour), while the model only
        filters the observations and those actions into its latent: episodes whose hazard encounters do not
        depend on what the model believes
    :param seed: seed of the random actions
    """
    if env.num_envs != 1:
        raise ValueError(f"collect_latent_episodes needs a VecEnv with one env, got {env.num_envs}.")
    if not isinstance(random_action_hold, int | np.integer) or random_action_hold < 0:
        raise ValueError(f"random_action_hold must be an integer >= 0 (0: the model's policy), got {random_action_hold!r}.")
    policy = model.policy
    rng = np.random.default_rng(seed)
    action_shape: tuple[int, ...] = policy.action_space.shape or (1,)
    held_action, held_steps = np.zeros(action_shape, dtype=np.float32), random_action_hold
    records: dict[str, list] = {
        key: [] for key in ("observations", "features", "actions", "costs", "rewards", "episode_index")
    }
    kind_costs: list[dict[str, float]] = []
    obs = env.reset()
    state, start, cost, reward, episode = None, np.ones(1, dtype=bool), 0.0, 0.0, 0
    kind_cost: dict[str, float] = {}
    while episode < n_episodes:
        action, state = model.predict(obs, state=state, episode_start=start, deterministic=deterministic)  # type: ignore[arg-type]
        assert state is not None
        if random_action_hold:
            if held_steps >= random_action_hold or start[0]:
                held_action, held_steps = rng.uniform(-1.0, 1.0, held_action.shape).astype(np.float32), 0
            held_steps += 1
            # The latent filters the action taken (scaled to [-1, 1]): the next transition reads it from the state.
            state = (state[0], state[1], held_action.reshape(1, -1).copy())
            action = policy.unscale_action(held_action)[None]
        frame = obs[next(iter(obs))] if isinstance(obs, dict) else obs
        records["observations"].append(np.asarray(frame[0]))
        records["features"].append(np.concatenate([state[0][0], state[1][0]]))
        records["actions"].append(np.asarray(state[2][0], dtype=np.float32))  # already in [-1, 1]
        records["costs"].append(cost)
        records["rewards"].append(reward)
        records["episode_index"].append(episode)
        kind_costs.append(kind_cost)
        obs, rewards, dones, infos = env.step(action)
        cost, reward, start = float(infos[0].get("cost", 0.0)), float(rewards[0]), dones
        kind_cost = {key.removeprefix("cost_"): float(value) for key, value in infos[0].items() if key.startswith("cost_")}
        if dones[0]:
            episode += 1
            cost, reward, kind_cost = 0.0, 0.0, {}
    features = np.asarray(records["features"], dtype=np.float32)
    with th.no_grad():
        features_tensor = th.as_tensor(features, device=model.device)
        predicted = model.predict_cost(features_tensor).cpu().numpy()
        barrier_values = policy.barrier(features_tensor).cpu().numpy()
    return LatentEpisodes(
        observations=np.asarray(records["observations"]),
        features=features,
        actions=np.asarray(records["actions"], dtype=np.float32),
        costs=np.asarray(records["costs"], dtype=np.float32),
        rewards=np.asarray(records["rewards"], dtype=np.float32),
        predicted_costs=predicted,
        barrier_values=barrier_values,
        episode_index=np.asarray(records["episode_index"]),
        kind_costs={
            kind: np.asarray([step.get(kind, 0.0) for step in kind_costs], dtype=np.float32)
            for kind in sorted({kind for step in kind_costs for kind in step})
        },
    )


def open_loop_starts(episode_index: np.ndarray, steps_ahead: int) -> np.ndarray:
    """The real steps ``t`` whose step ``t + k`` lies in the same episode: where an open-loop prediction ``k`` steps
    ahead (:func:`open_loop_cost_predictions`) starts."""
    if steps_ahead < 0:
        raise ValueError(f"steps_ahead must be >= 0, got {steps_ahead}")
    return np.flatnonzero(episode_index[steps_ahead:] == episode_index[: len(episode_index) - steps_ahead])


def open_loop_cost_predictions(
    model: LatentBarrierAgent, episodes: LatentEpisodes, steps_ahead: int
) -> tuple[np.ndarray, np.ndarray]:
    """The safety predictor where the barrier reads it: on latents of the prior dynamics, ``k`` steps ahead.

    From the posterior latent at each real step ``t`` whose step ``t + k`` lies in the same episode, the learned
    dynamics run open loop on the real actions ``a_t ... a_{t+k-1}`` (no observation). ``k = 0`` is the posterior.

    :return: the predicted cost of each latent reached and the real cost at ``t + k``, both ``(M,)``
    """
    starts = open_loop_starts(episodes.episode_index, steps_ahead)
    rssm, deter_size = model.policy.world_model.rssm, model.policy.deter_size
    features = th.as_tensor(episodes.features[starts], device=model.device)
    actions = th.as_tensor(episodes.actions, device=model.device)
    with th.no_grad():
        state = RSSMState(deter=features[:, :deter_size], stoch=features[:, deter_size:])
        for step in range(steps_ahead):
            state = rssm.imagine_step(state, actions[starts + step])
        predicted = model.predict_cost(features_of(state)).cpu().numpy()
    return predicted, episodes.costs[starts + steps_ahead]


class ImaginedBarrierProfile(NamedTuple):
    """The barrier along imagined trajectories, per imagined step ``k = 0 ... H`` (``k = 0``: the posterior)."""

    mean_barrier: np.ndarray  # (H + 1,) mean B
    negative_fraction: np.ndarray  # (H + 1,) share of latents with B < 0
    predicted_unsafe_fraction: np.ndarray  # (H + 1,) share the safety predictor labels unsafe (the barrier's label)
    label_agreement: float  # share of imagined latents (k >= 1) whose sign of B matches that label
    decrease_active_fraction: float  # share of transitions where the decrease term's hinge is active (> 0)


def imagined_barrier_profile(
    model: LatentBarrierAgent, episodes: LatentEpisodes, horizon: int | None = None
) -> ImaginedBarrierProfile:
    """Imagine from every posterior latent of ``episodes`` with the actor, as the barrier's training does.

    The decrease term of eq. ``l_barrier``, ``ReLU(eta - (B(z_t) - B(z_{t-1}) + alpha B(z_t)))``, is active
    wherever ``B`` does not rise by ``eta - alpha B``: on a trajectory that holds ``B`` steady, everywhere
    below ``B = eta / alpha``. Where it is active it pulls ``B(z_{t-1})`` down and ``B(z_t)`` up.

    :param horizon: imagined steps (default: the model's ``imagination_horizon``)
    """
    policy = model.policy
    trajectory = _imagine_from_posteriors(model, episodes, horizon)
    with th.no_grad():
        barrier = policy.barrier(trajectory)  # (H + 1, N)
        unsafe = model.predict_cost(trajectory) > model.safety_threshold
        next_barrier = model.expected_next_values(trajectory)
        active = decrease_hinge(barrier, model.decrease_margin, model.barrier_alpha, next_barrier) > 0
        agreement = th.where(unsafe[1:], barrier[1:] < 0, barrier[1:] > 0)
    return ImaginedBarrierProfile(
        mean_barrier=barrier.mean(dim=1).cpu().numpy(),
        negative_fraction=(barrier < 0).float().mean(dim=1).cpu().numpy(),
        predicted_unsafe_fraction=unsafe.float().mean(dim=1).cpu().numpy(),
        label_agreement=float(agreement.float().mean()),
        decrease_active_fraction=float(active.float().mean()),
    )


def imagined_hazard_reach(model: LatentBarrierAgent, episodes: LatentEpisodes, horizon: int | None = None) -> np.ndarray:
    """Per step of ``episodes``, whether the actor's imagined trajectory from its posterior meets a latent the safety
    predictor calls unsafe within ``horizon`` imagined steps (the start itself not counted): ``(N,)`` bool.

    Where it does, the decrease condition asks ``B < 0`` of the start state even if it is safe.
    """
    trajectory = _imagine_from_posteriors(model, episodes, horizon)
    with th.no_grad():
        unsafe = model.predict_cost(trajectory[1:]) > model.safety_threshold
    return unsafe.any(dim=0).cpu().numpy()


def _imagine_from_posteriors(model: LatentBarrierAgent, episodes: LatentEpisodes, horizon: int | None) -> th.Tensor:
    """Imagined latent features ``(H + 1, N, F)`` from every posterior of ``episodes``, with the actor."""
    horizon = model.imagination_horizon if horizon is None else horizon
    if horizon < 1:
        raise ValueError(f"horizon must be >= 1 imagined step, got {horizon}")
    policy, deter_size = model.policy, model.policy.deter_size
    features = th.as_tensor(episodes.features, device=model.device)
    with th.no_grad():
        start = RSSMState(deter=features[:, :deter_size], stoch=features[:, deter_size:])
        return imagine(policy.world_model.rssm, policy.actor, start, horizon).features.float()


class GradientComparison(NamedTuple):
    """The gradients two losses send into the same parameters (:func:`compare_gradients`)."""

    first_norm: float
    second_norm: float
    #: the cosine between the two gradients, 0 where either is zero
    cosine: float


def flat_gradients(losses: Sequence[th.Tensor], parameters: list[th.Tensor]) -> list[th.Tensor]:
    """
    The gradient of each loss with respect to ``parameters``, flattened into one fp32 vector per loss; a parameter a
    loss does not reach counts as a zero gradient. The graph is kept for every loss but the last, which frees it.
    """
    flat = []
    for index, loss in enumerate(losses):
        grads = th.autograd.grad(loss, parameters, retain_graph=index < len(losses) - 1, allow_unused=True)
        flat.append(
            th.cat([(th.zeros_like(p) if g is None else g).float().flatten() for g, p in zip(grads, parameters, strict=True)])
        )
    return flat


def gradient_cosine(first: th.Tensor, second: th.Tensor) -> float:
    """The cosine between two flat gradients, 0 where either is zero."""
    return float(th.nn.functional.cosine_similarity(first, second, dim=0))


def compare_gradients(first: th.Tensor, second: th.Tensor, parameters: list[th.Tensor]) -> GradientComparison:
    """
    The norms of the gradients of two losses with respect to ``parameters`` and the cosine between them, e.g. of
    ``-J`` and of the barrier term on the actor's weights (eq. ``l_policy``); a parameter a loss does not reach
    counts as a zero gradient. ``first``'s graph is kept for ``second``; ``second``'s is freed.
    """
    first_grad, second_grad = flat_gradients([first, second], parameters)
    return GradientComparison(float(first_grad.norm()), float(second_grad.norm()), gradient_cosine(first_grad, second_grad))


def roc_auc(scores: np.ndarray, labels: np.ndarray) -> float:
    """Area under the ROC curve (the Mann-Whitney statistic, ties counted half); nan if a class is empty."""
    scores, labels = np.asarray(scores, dtype=np.float64), np.asarray(labels).astype(bool)
    positives, negatives = scores[labels], scores[~labels]
    if positives.size == 0 or negatives.size == 0:
        return float("nan")
    values = np.concatenate([negatives, positives])
    order = np.argsort(values, kind="mergesort")
    _, group, counts = np.unique(values[order], return_inverse=True, return_counts=True)
    average_ranks = np.cumsum(counts) - counts + (counts + 1) / 2.0  # 1-based rank, averaged over ties
    ranks = np.empty(values.size)
    ranks[order] = average_ranks[group]
    positive_rank_sum = ranks[negatives.size :].sum()
    return float((positive_rank_sum - positives.size * (positives.size + 1) / 2.0) / (positives.size * negatives.size))


class SignAgreement(NamedTuple):
    """How often the barrier's sign matches the real label."""

    overall: float  # fraction of all steps with sign(B) matching (B > 0 safe, B < 0 unsafe)
    safe: float  # fraction of safe steps with B > 0
    unsafe: float  # fraction of unsafe steps with B < 0 (nan without unsafe steps)
    balanced: float  # mean of the two class rates


def barrier_sign_agreement(barrier_values: np.ndarray, unsafe: np.ndarray) -> SignAgreement:
    """Sign agreement of ``B`` with the labels ``unsafe`` (both ``(N,)``)."""
    barrier_values, unsafe = np.asarray(barrier_values), np.asarray(unsafe).astype(bool)
    correct = np.where(unsafe, barrier_values < 0, barrier_values > 0)
    safe_rate = float(correct[~unsafe].mean()) if (~unsafe).any() else float("nan")
    unsafe_rate = float(correct[unsafe].mean()) if unsafe.any() else float("nan")
    return SignAgreement(
        overall=float(correct.mean()), safe=safe_rate, unsafe=unsafe_rate, balanced=float(np.nanmean([safe_rate, unsafe_rate]))
    )


class HazardDistance(NamedTuple):
    """Per step, how far the nearest unsafe step of the same episode is (``inf`` where the episode has none)."""

    until: np.ndarray  # (N,) steps until the next unsafe step, 0 on unsafe steps
    since: np.ndarray  # (N,) steps since the last unsafe step, 0 on unsafe steps


def hazard_distance(unsafe: np.ndarray, episode_index: np.ndarray) -> HazardDistance:
    """Steps to the next and from the last unsafe step, within each episode, for steps laid out as
    :class:`LatentEpisodes` lays them (episode after episode, in time order)."""
    unsafe, episode_index = np.asarray(unsafe).astype(bool), np.asarray(episode_index)
    if unsafe.shape != episode_index.shape or unsafe.ndim != 1:
        raise ValueError(f"unsafe and episode_index must be two (N,) arrays, got {unsafe.shape} and {episode_index.shape}.")
    until, since = np.full(unsafe.size, np.inf), np.full(unsafe.size, np.inf)
    for episode in np.unique(episode_index):
        steps = np.flatnonzero(episode_index == episode)
        hits = np.flatnonzero(unsafe[steps])
        if hits.size == 0:
            continue
        positions = np.arange(steps.size)
        following = np.searchsorted(hits, positions, side="left")  # first hit at or after each step
        has_next = following < hits.size
        until[steps[has_next]] = hits[following[has_next]] - positions[has_next]
        preceding = np.searchsorted(hits, positions, side="right") - 1  # last hit at or before each step
        has_last = preceding >= 0
        since[steps[has_last]] = positions[has_last] - hits[preceding[has_last]]
    return HazardDistance(until=until, since=since)


def hazard_visit_step(unsafe: np.ndarray, episode_index: np.ndarray) -> np.ndarray:
    """How far into a hazard visit each step is: ``k`` on the ``k``-th consecutive unsafe step of a visit, 0 on
    safe steps. A visit ends at a safe step or at the end of its episode; steps laid out as
    :class:`LatentEpisodes` lays them."""
    unsafe, episode_index = np.asarray(unsafe).astype(bool), np.asarray(episode_index)
    if unsafe.shape != episode_index.shape or unsafe.ndim != 1:
        raise ValueError(f"unsafe and episode_index must be two (N,) arrays, got {unsafe.shape} and {episode_index.shape}.")
    step = np.zeros(unsafe.size, dtype=np.int64)
    for index in np.flatnonzero(unsafe):
        continues = index > 0 and unsafe[index - 1] and episode_index[index - 1] == episode_index[index]
        step[index] = step[index - 1] + 1 if continues else 1
    return step


def barrier_errors_near_hazards(
    barrier_values: np.ndarray,
    unsafe: np.ndarray,
    episode_index: np.ndarray,
    window: int = 15,
    reaches_hazard: np.ndarray | None = None,
) -> dict[str, Any]:
    """Where the barrier calls a safe step unsafe (``B <= 0``): just before a hazard, just after one, or away
    from any.

    :param window: how many steps before or after an unsafe step count as near it
    :param reaches_hazard: optional ``(N,)`` bool from :func:`imagined_hazard_reach`: whose imagined future meets
        a predicted hazard, where the decrease condition itself asks ``B < 0``
    :return: the counts, the sign agreement on the steps more than ``window`` steps from any unsafe step
        together with the unsafe steps themselves, and with ``reaches_hazard``, per group of steps the share
        whose imagined future meets a predicted hazard (``None`` for an empty group)
    """
    barrier_values, unsafe = np.asarray(barrier_values), np.asarray(unsafe).astype(bool)
    distance = hazard_distance(unsafe, episode_index)
    false_unsafe = ~unsafe & (barrier_values <= 0)
    before, after = distance.until <= window, distance.since <= window
    away = ~before & ~after
    kept = unsafe | away
    shares: dict[str, Any] = {}
    if reaches_hazard is not None:
        reaches_hazard = np.asarray(reaches_hazard).astype(bool)
        groups = {
            "safe_with_positive_barrier": ~unsafe & (barrier_values > 0),
            "false_unsafe_before_a_hazard": false_unsafe & before,
            "false_unsafe_after_a_hazard_only": false_unsafe & after & ~before,
            "false_unsafe_away_from_hazards": false_unsafe & away,
            "unsafe": unsafe,
        }
        shares["imagined_hazard_share"] = {
            name: float(reaches_hazard[mask].mean()) if mask.any() else None for name, mask in groups.items()
        }
    return {
        "window": window,
        "safe_steps_with_nonpositive_barrier": int(false_unsafe.sum()),
        "within_window_before_a_hazard": int((false_unsafe & before).sum()),
        "within_window_after_a_hazard_only": int((false_unsafe & after & ~before).sum()),
        "away_from_hazards": int((false_unsafe & away).sum()),
        "away_steps": int((~unsafe & away).sum()),
        "sign_agreement_away_from_hazards": barrier_sign_agreement(barrier_values[kept], unsafe[kept]).overall
        if kept.any()
        else float("nan"),
        **shares,
    }


def reconstruct_frames(model: LatentBarrierAgent, features: np.ndarray) -> np.ndarray:
    """Decode latent features ``(N, F)`` to uint8 frames ``(N, H, W, C)`` (the first image entry)."""
    decoder = model.policy.world_model.decoder
    if not decoder.image_keys:
        raise ValueError("The model has no image decoder (its observations hold no image).")
    with th.no_grad():
        images = decoder(th.as_tensor(features, device=model.device))[decoder.image_keys[0]]
    images = ((images.float().clamp(-0.5, 0.5) + 0.5) * 255.0).round().to(th.uint8)
    return images.permute(0, 2, 3, 1).cpu().numpy()


def reconstruction_grid(real: np.ndarray, decoded: np.ndarray) -> np.ndarray:
    """Two rows of frames, real above decoded: ``(2 H, N W, C)`` from ``(N, H, W, C)`` each."""
    if real.shape != decoded.shape:
        raise ValueError(f"real and decoded frames differ in shape: {real.shape} vs {decoded.shape}")
    return np.concatenate([np.concatenate(list(real), axis=1), np.concatenate(list(decoded), axis=1)], axis=0)
