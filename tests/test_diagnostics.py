"""Diagnostics of a trained agent on real episodes: latents, predictor scores, open-loop predictions."""

import itertools

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3.common.vec_env import DummyVecEnv
from test_agent import TINY, DotEnv

from sb3_latent_barrier import LatentBarrierAgent
from sb3_latent_barrier.diagnostics import (
    barrier_errors_near_hazards,
    barrier_sign_agreement,
    collect_latent_episodes,
    hazard_distance,
    hazard_visit_step,
    imagined_barrier_profile,
    imagined_hazard_reach,
    open_loop_cost_predictions,
    open_loop_starts,
    roc_auc,
)
from sb3_latent_barrier.world_model import RSSMState, features_of


def brute_force_auc(scores: np.ndarray, labels: np.ndarray) -> float:
    pairs = itertools.product(scores[labels], scores[~labels])
    return float(np.mean([1.0 if high > low else 0.5 if high == low else 0.0 for high, low in pairs]))


def test_roc_auc_is_the_pairwise_ranking_rate() -> None:
    rng = np.random.default_rng(0)
    scores = rng.integers(0, 5, size=40).astype(float)  # many ties
    labels = rng.random(40) < 0.3
    assert roc_auc(scores, labels) == pytest.approx(brute_force_auc(scores, labels))
    assert roc_auc(np.array([0.1, 0.9]), np.array([False, True])) == 1.0
    assert np.isnan(roc_auc(np.array([0.1, 0.9]), np.array([False, False])))


def test_barrier_sign_agreement_by_class() -> None:
    agreement = barrier_sign_agreement(np.array([1.0, -1.0, 2.0, -0.5, 0.3]), np.array([False, False, False, True, True]))
    assert agreement.safe == pytest.approx(2 / 3)
    assert agreement.unsafe == pytest.approx(1 / 2)
    assert agreement.overall == pytest.approx(3 / 5)
    assert agreement.balanced == pytest.approx((2 / 3 + 1 / 2) / 2)


def test_hazard_distance_stays_inside_episodes() -> None:
    #          episode 0: hit at 2      | episode 1: none | episode 2: hits at 0 and 3
    unsafe = np.array([0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 1, 0], dtype=bool)
    episode_index = np.array([0, 0, 0, 0, 0, 1, 1, 2, 2, 2, 2, 2])
    distance = hazard_distance(unsafe, episode_index)
    inf = np.inf
    np.testing.assert_array_equal(distance.until, [2, 1, 0, inf, inf, inf, inf, 0, 2, 1, 0, inf])
    np.testing.assert_array_equal(distance.since, [inf, inf, 0, 1, 2, inf, inf, 0, 1, 2, 0, 1])
    with pytest.raises(ValueError, match="two"):
        hazard_distance(unsafe, episode_index[:-1])


def test_hazard_visit_step_counts_inside_each_visit_and_episode() -> None:
    # episode 0 ends inside a visit; episode 1 opens with one, so its count restarts at 1
    unsafe = np.array([0, 1, 1, 0, 1, 1, 1, 1, 1, 0, 0, 1], dtype=bool)
    episode_index = np.array([0, 0, 0, 0, 0, 0, 1, 1, 1, 1, 1, 1])
    np.testing.assert_array_equal(hazard_visit_step(unsafe, episode_index), [0, 1, 2, 0, 1, 2, 1, 2, 3, 0, 0, 1])
    assert hazard_visit_step(np.zeros(0, dtype=bool), np.zeros(0, dtype=int)).shape == (0,)
    with pytest.raises(ValueError, match="two"):
        hazard_visit_step(unsafe, episode_index[:-1])


def test_barrier_errors_near_hazards_split_the_false_unsafe_steps() -> None:
    # One episode: safe steps 0-9, a hazard at 10, safe steps 11-29.
    unsafe = np.zeros(30, dtype=bool)
    unsafe[10] = True
    barrier = np.ones(30)
    barrier[[8, 9, 10]] = -1.0  # two steps before the hazard, and the hazard itself (correct)
    barrier[12] = -1.0  # just after it
    barrier[25] = 0.0  # away from it: B = 0 is not positive, so not safe
    errors = barrier_errors_near_hazards(barrier, unsafe, np.zeros(30, dtype=int), window=5)
    assert errors["safe_steps_with_nonpositive_barrier"] == 4
    assert errors["within_window_before_a_hazard"] == 2
    assert errors["within_window_after_a_hazard_only"] == 1
    assert errors["away_from_hazards"] == 1
    # Away: steps 0-4 and 16-29 (19 steps, one wrong), plus the hazard (right): 19 of 20.
    assert errors["away_steps"] == 19
    assert errors["sign_agreement_away_from_hazards"] == pytest.approx(19 / 20)
    assert "imagined_hazard_share" not in errors
    reaches = np.zeros(30, dtype=bool)
    reaches[[9, 10, 25, 0]] = True  # one of the two before, the hazard, the one away, one safe step with B > 0
    shares = barrier_errors_near_hazards(barrier, unsafe, np.zeros(30, dtype=int), window=5, reaches_hazard=reaches)[
        "imagined_hazard_share"
    ]
    assert shares == {
        "safe_with_positive_barrier": pytest.approx(1 / 25),
        "false_unsafe_before_a_hazard": 0.5,
        "false_unsafe_after_a_hazard_only": 0.0,
        "false_unsafe_away_from_hazards": 1.0,
        "unsafe": 1.0,
    }


@pytest.fixture(scope="module")
def episodes_and_model():
    env = DummyVecEnv([lambda: DotEnv("vector", episode_length=12)])
    model = LatentBarrierAgent("MlpPolicy", env, seed=0, **TINY)
    model.learn(60)
    episodes = collect_latent_episodes(model, DummyVecEnv([lambda: DotEnv("vector", episode_length=12)]), n_episodes=3)
    return model, episodes


def test_collect_latent_episodes_records_every_step(episodes_and_model) -> None:
    model, episodes = episodes_and_model
    assert len(episodes.costs) == 3 * 12
    np.testing.assert_array_equal(episodes.episode_index, np.repeat(np.arange(3), 12))
    assert episodes.actions.shape == (36, 2)
    assert np.abs(episodes.actions).max() <= 1.0
    # The first step of an episode has no cost or reward yet.
    assert (episodes.costs[::12] == 0).all() and (episodes.rewards[::12] == 0).all()
    # Reward of DotEnv is the second action component of the step before.
    np.testing.assert_allclose(episodes.rewards[1:12], episodes.actions[:11, 1], atol=1e-6)
    with th.no_grad():
        predicted = model.predict_cost(th.as_tensor(episodes.features)).numpy()
    np.testing.assert_allclose(episodes.predicted_costs, predicted, rtol=1e-6)
    assert episodes.kind_costs == {}  # DotEnv reports no cost_<kind> entries


class KindCosts(gym.Wrapper):
    """DotEnv's cost reported as a constrained kind, beside a kind that costs on every step."""

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        return obs, reward, terminated, truncated, {**info, "cost_left": info["cost"], "cost_always": 1.0}


def test_collect_latent_episodes_records_the_cost_of_each_kind(episodes_and_model) -> None:
    model, _ = episodes_and_model
    env = DummyVecEnv([lambda: KindCosts(DotEnv("vector", episode_length=12))])
    episodes = collect_latent_episodes(model, env, n_episodes=2)
    assert sorted(episodes.kind_costs) == ["always", "left"]
    np.testing.assert_array_equal(episodes.kind_costs["left"], episodes.costs)
    # Attached to the observation the step leads to: nothing on the first observation of an episode.
    np.testing.assert_array_equal(episodes.kind_costs["always"], np.tile(np.r_[0.0, np.ones(11)], 2))


def test_open_loop_predictions_stay_inside_episodes(episodes_and_model) -> None:
    model, episodes = episodes_and_model
    predicted, real = open_loop_cost_predictions(model, episodes, steps_ahead=0)
    np.testing.assert_allclose(predicted, episodes.predicted_costs, rtol=1e-6)
    np.testing.assert_array_equal(real, episodes.costs)

    predicted, real = open_loop_cost_predictions(model, episodes, steps_ahead=5)
    assert predicted.shape == real.shape == (3 * (12 - 5),)  # starts 0..6 of each 12-step episode
    starts = np.concatenate([np.arange(7) + 12 * episode for episode in range(3)])
    np.testing.assert_array_equal(real, episodes.costs[starts + 5])


def test_open_loop_predictions_follow_the_real_actions(episodes_and_model) -> None:
    model, episodes = episodes_and_model
    rssm, deter_size = model.policy.world_model.rssm, model.policy.deter_size
    th.manual_seed(5)
    predicted, _ = open_loop_cost_predictions(model, episodes, steps_ahead=2)
    th.manual_seed(5)
    starts = np.concatenate([np.arange(10) + 12 * episode for episode in range(3)])
    features = th.as_tensor(episodes.features[starts])
    with th.no_grad():
        state = RSSMState(deter=features[:, :deter_size], stoch=features[:, deter_size:])
        for step in range(2):
            state = rssm.imagine_step(state, th.as_tensor(episodes.actions[starts + step]))
        expected = model.predict_cost(features_of(state)).numpy()
    np.testing.assert_allclose(predicted, expected, rtol=1e-5)
    # Other actions give other latents.
    th.manual_seed(5)
    flipped = episodes._replace(actions=-episodes.actions)
    assert not np.allclose(open_loop_cost_predictions(model, flipped, steps_ahead=2)[0], predicted)


def test_open_loop_predictions_refuse_negative_steps(episodes_and_model) -> None:
    model, episodes = episodes_and_model
    with pytest.raises(ValueError, match="steps_ahead must be >= 0"):
        open_loop_cost_predictions(model, episodes, steps_ahead=-1)


def test_open_loop_starts_keep_the_target_in_the_episode() -> None:
    episode_index = np.array([0, 0, 0, 1, 1, 2, 2, 2, 2])
    np.testing.assert_array_equal(open_loop_starts(episode_index, 0), np.arange(9))
    np.testing.assert_array_equal(open_loop_starts(episode_index, 1), [0, 1, 3, 5, 6, 7])
    np.testing.assert_array_equal(open_loop_starts(episode_index, 3), [5])
    assert open_loop_starts(episode_index, 4).size == 0
    with pytest.raises(ValueError, match="steps_ahead must be >= 0"):
        open_loop_starts(episode_index, -1)


class ConstantBarrier(th.nn.Module):
    def __init__(self, value: float) -> None:
        super().__init__()
        self.value = value

    def forward(self, features: th.Tensor) -> th.Tensor:
        return th.full(features.shape[:-1], self.value)


def test_imagined_barrier_profile_starts_at_the_posteriors(episodes_and_model) -> None:
    model, episodes = episodes_and_model
    profile = imagined_barrier_profile(model, episodes, horizon=4)
    assert profile.mean_barrier.shape == profile.negative_fraction.shape == profile.predicted_unsafe_fraction.shape == (5,)
    assert profile.mean_barrier[0] == pytest.approx(episodes.barrier_values.mean(), rel=1e-5)
    assert profile.negative_fraction[0] == pytest.approx((episodes.barrier_values < 0).mean())
    assert profile.predicted_unsafe_fraction[0] == pytest.approx((episodes.predicted_costs > model.safety_threshold).mean())
    assert 0.0 <= profile.label_agreement <= 1.0 and 0.0 <= profile.decrease_active_fraction <= 1.0
    assert len(imagined_barrier_profile(model, episodes).mean_barrier) == model.imagination_horizon + 1
    with pytest.raises(ValueError, match="horizon must be >= 1"):
        imagined_barrier_profile(model, episodes, horizon=0)


@pytest.mark.parametrize("value", [0.1, 1.0, -0.2])
def test_imagined_barrier_profile_of_a_constant_barrier(episodes_and_model, monkeypatch, value) -> None:
    model, episodes = episodes_and_model
    monkeypatch.setattr(model, "barrier_margin", 0.01)
    monkeypatch.setattr(model, "barrier_alpha", 0.02)
    barrier, model.policy.barrier = model.policy.barrier, ConstantBarrier(value)
    try:
        profile = imagined_barrier_profile(model, episodes, horizon=3)
    finally:
        model.policy.barrier = barrier
    np.testing.assert_allclose(profile.mean_barrier, value, rtol=1e-6)
    np.testing.assert_array_equal(profile.negative_fraction, float(value < 0))
    # A steady B keeps the decrease hinge eta - alpha B active exactly below B = eta / alpha = 0.5.
    assert profile.decrease_active_fraction == float(value < 0.5)
    imagined_unsafe = profile.predicted_unsafe_fraction[1:].mean()
    assert profile.label_agreement == pytest.approx(imagined_unsafe if value < 0 else 1.0 - imagined_unsafe, abs=1e-6)


def test_imagined_hazard_reach_counts_imagined_steps_only(episodes_and_model, monkeypatch) -> None:
    model, episodes = episodes_and_model
    posteriors = th.as_tensor(episodes.features)

    def unsafe_at_the_posteriors(features: th.Tensor) -> th.Tensor:
        # 1 on a latent equal to the posterior of its own trajectory (the start, or a step that did not move).
        return (features == posteriors).all(dim=-1).float()

    monkeypatch.setattr(model, "predict_cost", unsafe_at_the_posteriors)
    assert not imagined_hazard_reach(model, episodes, horizon=3).any()
    monkeypatch.setattr(model, "predict_cost", lambda features: th.ones(features.shape[:-1]))
    reach = imagined_hazard_reach(model, episodes, horizon=3)
    assert reach.shape == (len(episodes.features),) and reach.all()
    with pytest.raises(ValueError, match="horizon must be >= 1"):
        imagined_hazard_reach(model, episodes, horizon=0)


def test_random_action_episodes_hold_and_filter_the_random_actions(episodes_and_model) -> None:
    model, _ = episodes_and_model

    def seeded_env() -> DummyVecEnv:
        env = DummyVecEnv([lambda: DotEnv("vector", episode_length=12)])
        env.seed(0)
        return env

    th.manual_seed(5)
    episodes = collect_latent_episodes(model, seeded_env(), n_episodes=2, random_action_hold=5, seed=1)
    for episode in range(2):
        actions = episodes.actions[episodes.episode_index == episode]
        for block in (actions[0:5], actions[5:10], actions[10:12]):
            assert (block == block[0]).all()
        assert len({float(block[0, 0]) for block in (actions[0:5], actions[5:10], actions[10:12])}) == 3
    # The env was driven by the recorded actions (DotEnv's reward is the action's second component).
    np.testing.assert_allclose(episodes.rewards[1:12], episodes.actions[:11, 1], atol=1e-6)
    # The posterior filtered those actions: a hand-written loop with the same actions gives the same latents.
    th.manual_seed(5)
    env = seeded_env()
    obs, state, start = env.reset(), None, np.ones(1, dtype=bool)
    for step in range(24):
        _, state = model.predict(obs, state=state, episode_start=start)
        np.testing.assert_allclose(np.concatenate([state[0][0], state[1][0]]), episodes.features[step], rtol=1e-5)
        state = (state[0], state[1], episodes.actions[step][None])
        obs, _, start, _ = env.step(episodes.actions[step][None])
    with pytest.raises(ValueError, match="random_action_hold must be an integer >= 0"):
        collect_latent_episodes(model, env, n_episodes=1, random_action_hold=-1)
