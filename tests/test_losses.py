"""Each loss term on hand-made inputs where its value is known, and where its gradient must (not) go."""

import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from torch.distributions import Normal, kl_divergence

from sb3_latent_barrier.barrier import BarrierNetwork, barrier_loss, decrease_hinge, label_counts, label_scores
from sb3_latent_barrier.behavior import (
    Actor,
    critic_loss,
    discounted_cost_budget,
    frozen,
    imagine,
    lagrange_update,
    lambda_return,
    return_scale_update,
    trajectory_weights,
)
from sb3_latent_barrier.world_model import (
    MIN_IMAGE_SIZE,
    ConvEncoder,
    GaussianStats,
    WorldModel,
    features_of,
    gaussian_kl,
    world_model_loss,
)

TINY = dict(cnn_depth=4, deter_size=8, stoch_size=3, hidden_size=8)


def plain_lambda_return(rewards, values, discounts, lambda_):
    horizon, n = rewards.shape
    out = np.zeros((horizon, n))
    for i in range(n):
        for t in range(horizon):
            # n-step returns mixed with weights (1 - lambda) lambda^(k-1); the tail gets lambda^(H-t-1)
            total, weight_left = 0.0, 1.0
            for k in range(1, horizon - t + 1):
                n_step = 0.0
                discount = 1.0
                for j in range(k):
                    n_step += discount * rewards[t + j, i]
                    discount *= discounts[t + j, i]
                n_step += discount * values[t + k, i]
                weight = (1 - lambda_) * lambda_ ** (k - 1) if k < horizon - t else lambda_ ** (k - 1)
                total += weight * n_step
                weight_left -= weight
            assert abs(weight_left) < 1e-9
            out[t, i] = total
    return out


@pytest.mark.parametrize("lambda_", [0.0, 0.5, 0.95, 1.0])
def test_lambda_return_matches_plain_loop(lambda_):
    generator = np.random.default_rng(0)
    rewards = generator.normal(size=(6, 3))
    values = generator.normal(size=(7, 3))
    discounts = generator.uniform(0.5, 1.0, size=(6, 3))
    expected = plain_lambda_return(rewards, values, discounts, lambda_)
    result = lambda_return(th.tensor(rewards), th.tensor(values), th.tensor(discounts), lambda_)
    np.testing.assert_allclose(result.numpy(), expected, rtol=1e-10, atol=1e-10)


def test_lambda_return_one_step_is_td_target():
    rewards, values, discounts = th.tensor([[1.0]]), th.tensor([[0.0], [2.0]]), th.tensor([[0.5]])
    assert lambda_return(rewards, values, discounts, 0.7).item() == pytest.approx(1.0 + 0.5 * 2.0)


def test_lambda_return_shape_error():
    with pytest.raises(ValueError, match=r"\(H \+ 1, N\)"):
        lambda_return(th.zeros(3, 2), th.zeros(3, 2), th.zeros(3, 2), 0.9)


def test_trajectory_weights():
    discounts = th.tensor([[0.5], [0.4], [0.9]])
    np.testing.assert_allclose(trajectory_weights(discounts).squeeze(-1).numpy(), [1.0, 0.5, 0.2])


def test_barrier_loss_known_values():
    # Two trajectories of one step: states (t=0, t=1).
    values = th.tensor([[0.5, -0.3], [0.2, -0.6]])
    unsafe = th.tensor([[False, True], [False, False]])
    margin, alpha = 0.1, 0.5
    loss, metrics = barrier_loss(values, values, unsafe, margin=margin, alpha=alpha, coefs=(1.0, 2.0, 3.0))
    # safe states: 0.5, 0.2, -0.6 -> relu(0.1 - B) = 0, 0, 0.7 -> mean 0.7 / 3
    safe = 0.7 / 3
    # unsafe state: -0.3 -> relu(0.1 - 0.3) = 0
    unsafe_term = 0.0
    # decrease: B1 - B0 + alpha B1: 0.2 - 0.5 + 0.1 = -0.2 -> relu(0.1 + 0.2) = 0.3 ;
    #           -0.6 + 0.3 - 0.3 = -0.6 -> relu(0.7) = 0.7 ; mean 0.5
    decrease = 0.5
    assert metrics["barrier_safe_loss"].item() == pytest.approx(safe)
    assert metrics["barrier_unsafe_loss"].item() == pytest.approx(unsafe_term)
    assert metrics["barrier_decrease_loss"].item() == pytest.approx(decrease)
    assert loss.item() == pytest.approx(1.0 * safe + 2.0 * decrease + 3.0 * unsafe_term)


def test_barrier_loss_penalises_wrong_signs_only_inside_margin():
    # Every condition holds by more than the margin: the loss is zero.
    values = th.tensor([[1.0, -1.0], [1.2, -0.1]])
    unsafe = th.tensor([[False, True], [False, True]])
    # decrease: 1.2 - 1.0 + 0.1*1.2 > 0 ; -0.1 + 1.0 - 0.01 > 0
    loss, _ = barrier_loss(values, values, unsafe, margin=0.05, alpha=0.1)
    assert loss.item() == pytest.approx(0.0)
    # An unsafe state with B = 0 sits inside the margin and is penalised by exactly eta.
    _, metrics = barrier_loss(th.zeros(2, 1), th.ones(2, 1), th.tensor([[True], [True]]), margin=0.05)
    assert metrics["barrier_unsafe_loss"].item() == pytest.approx(0.05)


def test_barrier_decrease_margin_applies_to_the_decrease_term_alone():
    # B holds steady at 0.1 on a safe trajectory: the written decrease hinge is active (eta = 0.01 > alpha B = 0.002),
    # with the margin on the derivative's scale (eta alpha = 0.0002) it is not; the safe term keeps margin eta.
    values = th.full((3, 2), 0.1)
    safe = th.zeros(3, 2, dtype=th.bool)
    _, written = barrier_loss(values, values, safe, margin=0.01, alpha=0.02)
    assert written["barrier_decrease_loss"].item() == pytest.approx(0.01 - 0.02 * 0.1)
    _, scaled = barrier_loss(values, values, safe, margin=0.01, alpha=0.02, decrease_margin=0.01 * 0.02)
    assert scaled["barrier_decrease_loss"].item() == 0.0
    _, tight = barrier_loss(th.full((3, 2), 0.005), values, safe, margin=0.01, alpha=0.02, decrease_margin=0.0)
    assert tight["barrier_safe_loss"].item() == pytest.approx(0.005) and tight["barrier_decrease_loss"].item() == 0.0


def test_barrier_decrease_term_reads_next_values_where_given():
    # B(s_0) = 0.5 on both trajectories; the sampled next latents give 0.2 and 0.6, their expectations 0.55 and 0.45.
    values = th.tensor([[0.5, 0.5], [0.2, 0.6]])
    expected = th.tensor([[0.55, 0.45]])
    safe = th.zeros(2, 2, dtype=th.bool)
    margin, alpha = 0.1, 0.5
    _, sampled = barrier_loss(values, values, safe, margin=margin, alpha=alpha)
    _, at_expected = barrier_loss(values, values, safe, margin=margin, alpha=alpha, decrease_next_values=expected)
    # sampled: 0.2 - 0.5 + 0.1 = -0.2 -> 0.3 ; 0.6 - 0.5 + 0.3 = 0.4 -> 0 ; mean 0.15
    assert sampled["barrier_decrease_loss"].item() == pytest.approx(0.15)
    # expected: 0.55 - 0.5 + 0.275 = 0.325 -> 0 ; 0.45 - 0.5 + 0.225 = 0.175 -> 0 ; the classification terms unchanged
    assert at_expected["barrier_decrease_loss"].item() == pytest.approx(0.0)
    assert at_expected["barrier_safe_loss"].item() == pytest.approx(sampled["barrier_safe_loss"].item())
    assert decrease_hinge(values, margin, alpha, expected).shape == (1, 2)
    with pytest.raises(ValueError, match=r"next values of shape \(1, 2\), got \(2, 2\)"):
        decrease_hinge(values, margin, alpha, values)


def test_barrier_loss_errors():
    with pytest.raises(ValueError, match="one shape"):
        barrier_loss(th.zeros(3, 2), th.zeros(2, 2), th.zeros(3, 2, dtype=th.bool))
    with pytest.raises(ValueError, match="three weights"):
        barrier_loss(th.zeros(3, 2), th.zeros(3, 2), th.zeros(3, 2, dtype=th.bool), coefs=(1.0, 1.0))


def test_label_counts_and_scores_known_values():
    labelled = th.tensor([[True, True, False], [False, True, False]])
    real = th.tensor([[True, False, False], [True, True, False]])
    counts = {key: float(value) for key, value in label_counts(labelled, real).items()}
    assert counts == {"safety_label_hits": 2.0, "safety_labelled_unsafe": 3.0, "safety_real_unsafe": 3.0}
    # Summed over two batches: the second labels nothing and has one unsafe step.
    more = label_counts(th.zeros(2, dtype=th.bool), th.tensor([True, False]))
    summed = {key: counts[key] + float(more[key]) for key in counts}
    assert label_scores(summed) == {"safety_recall": pytest.approx(2 / 4), "safety_precision": pytest.approx(2 / 3)}
    # Nothing to count: a score without a step is left out, not reported as 0 or NaN.
    assert label_scores({key: float(value) for key, value in more.items()}) == {"safety_recall": 0.0}
    assert label_scores(dict.fromkeys(counts, 0.0)) == {}
    with pytest.raises(ValueError, match="one shape"):
        label_counts(th.zeros(3, dtype=th.bool), th.zeros(2, dtype=th.bool))


def test_gaussian_kl_matches_torch():
    generator = th.Generator().manual_seed(0)
    q = GaussianStats(th.randn(5, 3, generator=generator), th.rand(5, 3, generator=generator) + 0.1)
    p = GaussianStats(th.randn(5, 3, generator=generator), th.rand(5, 3, generator=generator) + 0.1)
    expected = kl_divergence(Normal(q.mean, q.std), Normal(p.mean, p.std)).sum(-1)
    th.testing.assert_close(gaussian_kl(q, p), expected)


def make_world_model(observation_space=None):
    observation_space = observation_space or spaces.Box(0, 255, (3, 64, 64), np.uint8)
    th.manual_seed(0)
    return WorldModel(observation_space, action_dim=2, **TINY)


def fake_batch(batch=2, length=5, unsafe_every=3):
    observations = th.randint(0, 255, (batch, length, 3, 64, 64), dtype=th.uint8)
    costs = th.zeros(batch, length)
    costs[:, ::unsafe_every] = 1.0
    is_first = th.zeros(batch, length)
    is_first[:, 0] = 1.0
    return observations, th.rand(batch, length, 2) * 2 - 1, th.randn(batch, length), costs, is_first, th.zeros(batch, length)


def test_world_model_loss_terms_and_one_backward():
    world_model = make_world_model()
    loss, metrics, output = world_model_loss(world_model, *fake_batch(), free_nats=3.0)
    expected_keys = {"world_model_loss", "kl_loss", "reconstruction_loss", "reward_loss", "cost_loss", "continue_loss"}
    assert set(metrics) == expected_keys
    assert output.states.deter.shape == (5, 2, 8)  # time-major
    loss.backward()
    for name in ("encoder", "rssm", "decoder", "reward_head", "cost_head", "continue_head"):
        grads = [p.grad for p in getattr(world_model, name).parameters()]
        assert all(g is not None for g in grads), name


def test_free_nats_clamps_kl_gradient():
    world_model = make_world_model()
    batch = fake_batch()
    loss_free, metrics, _ = world_model_loss(world_model, *batch, free_nats=1e6, kl_scale=1.0)
    # With a huge free-nats floor the KL term is a constant: the total equals the other terms plus the floor.
    others = sum(metrics[k] for k in ("reconstruction_loss", "reward_loss", "cost_loss", "continue_loss"))
    assert loss_free.item() == pytest.approx(others.item() + 1e6, rel=1e-6)


def test_cost_loss_weighting():
    world_model = make_world_model()
    batch = fake_batch()
    th.manual_seed(1)
    _, weighted, _ = world_model_loss(world_model, *batch, cost_loss="bce", cost_pos_weight=10.0)
    th.manual_seed(1)
    _, plain, _ = world_model_loss(world_model, *batch, cost_loss="bce", cost_pos_weight=1.0)
    assert weighted["cost_loss"].item() > plain["cost_loss"].item()
    _, mse, _ = world_model_loss(world_model, *batch, cost_loss="mse")
    assert mse["cost_loss"].item() >= 0
    with pytest.raises(ValueError, match="cost_loss"):
        world_model_loss(world_model, *batch, cost_loss="hinge")


def test_cost_scale_weighs_only_the_safety_predictor_term():
    world_model = make_world_model()
    batch = fake_batch()
    th.manual_seed(3)
    plain_loss, plain, _ = world_model_loss(world_model, *batch)
    th.manual_seed(3)
    scaled_loss, scaled, _ = world_model_loss(world_model, *batch, cost_scale=30.0)
    assert scaled["cost_loss"].item() == pytest.approx(plain["cost_loss"].item(), rel=1e-6)
    expected = plain_loss.item() + 29.0 * plain["cost_loss"].item()
    assert scaled_loss.item() == pytest.approx(expected, rel=1e-5)


def test_kl_balance_runs_and_matches_plain_value():
    world_model = make_world_model()
    batch = fake_batch()
    th.manual_seed(2)
    _, balanced, _ = world_model_loss(world_model, *batch, kl_balance=0.8)
    th.manual_seed(2)
    _, plain, _ = world_model_loss(world_model, *batch)
    assert balanced["kl_loss"].item() == pytest.approx(plain["kl_loss"].item(), rel=1e-5)


def test_rssm_resets_at_is_first():
    world_model = make_world_model()
    observations, actions, _, _, _, _ = fake_batch(batch=1, length=6)
    embeddings = world_model.encode(observations, batch_dims=2).transpose(0, 1)  # (T, 1, E)
    is_first = th.zeros(6, 1)
    is_first[0] = is_first[3] = 1.0
    th.manual_seed(3)
    full = world_model.rssm.observe(embeddings, actions.transpose(0, 1), is_first)
    th.manual_seed(3)
    # Consume the random numbers of the first three steps, then filter the second episode alone.
    world_model.rssm.observe(embeddings[:3], actions.transpose(0, 1)[:3], is_first[:3])
    second = world_model.rssm.observe(embeddings[3:], actions.transpose(0, 1)[3:], is_first[3:])
    th.testing.assert_close(full.states.deter[3:], second.states.deter)
    th.testing.assert_close(full.states.stoch[3:], second.states.stoch)


def test_small_images_are_refused():
    with pytest.raises(ValueError, match="smaller than the convolutional encoder accepts"):
        ConvEncoder((3, MIN_IMAGE_SIZE - 1, MIN_IMAGE_SIZE - 1))
    assert ConvEncoder((3, MIN_IMAGE_SIZE, MIN_IMAGE_SIZE)).output_dim > 0


def test_decoder_matches_non_square_and_other_sizes():
    space = spaces.Box(0, 255, (3, 80, 96), np.uint8)
    world_model = WorldModel(space, action_dim=2, **TINY)
    predictions = world_model.decoder(th.zeros(4, world_model.features_dim))
    assert predictions[""].shape == (4, 3, 80, 96)


def test_decrease_term_reaches_actor_through_dynamics_and_classification_does_not():
    world_model = make_world_model()
    actor = Actor(world_model.features_dim, 2, hidden_size=8)
    barrier = BarrierNetwork(world_model.features_dim, hidden_size=8)
    start = world_model.rssm.initial_state(4, "cpu")
    start = start._replace(stoch=th.randn(4, 3))
    with frozen(world_model):
        trajectory = imagine(world_model.rssm, actor, start, horizon=3)
        features = trajectory.features
        unsafe = th.zeros(features.shape[:2], dtype=th.bool)
        unsafe[1:, :2] = True
        # Classification terms only: no gradient to the actor.
        loss, _ = barrier_loss(barrier(features.detach()), barrier(features.detach()), unsafe, coefs=(1.0, 0.0, 1.0))
    loss.backward()
    assert all(p.grad is None or p.grad.abs().sum() == 0 for p in actor.parameters())
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in barrier.parameters())
    barrier.zero_grad()
    with frozen(world_model):
        trajectory = imagine(world_model.rssm, actor, start, horizon=3)
        features = trajectory.features
        # Decrease term only, through the imagined dynamics.
        loss, _ = barrier_loss(barrier(features.detach()), barrier(features), unsafe, margin=10.0, coefs=(0.0, 1.0, 0.0))
    loss.backward()
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in actor.parameters())
    # The world model is frozen during imagination and gets no gradient.
    assert all(p.grad is None for p in world_model.parameters())
    assert all(p.requires_grad for p in world_model.parameters())


def test_actor_modes():
    actor = Actor(features_dim=5, action_dim=2, hidden_size=8, init_std=1.0)
    features = th.randn(7, 5)
    mode = actor(features, deterministic=True)
    mean, std = actor.distribution_parameters(features)
    th.testing.assert_close(mode, th.tanh(mean))
    samples = actor(features)
    assert samples.abs().max() <= 1.0 and not th.allclose(samples, mode)
    # std starts near init_std
    assert std.mean().item() == pytest.approx(1.0, abs=0.3)


def test_critic_loss_value():
    values, returns, weights = th.tensor([[1.0], [2.0]]), th.tensor([[0.0], [4.0]]), th.tensor([[1.0], [0.5]])
    assert critic_loss(values, returns, weights).item() == pytest.approx(0.5 * (1.0 * 1.0 + 0.5 * 4.0) / 2)


def test_lagrange_update_rises_above_limit_and_falls_below():
    assert lagrange_update(1.0, cost_value=3.0, budget=1.0, learning_rate=0.1) == pytest.approx(1.2)
    assert lagrange_update(1.0, cost_value=0.0, budget=1.0, learning_rate=0.1) == pytest.approx(0.9)
    assert lagrange_update(0.05, cost_value=0.0, budget=1.0, learning_rate=0.1) == 0.0
    assert discounted_cost_budget(25.0, 1000, 0.99) == pytest.approx(2.5)


def test_return_scale_update_is_the_running_spread_of_the_returns_percentiles():
    returns = th.arange(101, dtype=th.float32).reshape(1, 101)  # 5th percentile 5, 95th 95
    first = return_scale_update(None, returns)
    assert first == pytest.approx(90.0)
    assert return_scale_update(first, 2.0 * returns, decay=0.9) == pytest.approx(0.9 * 90.0 + 0.1 * 180.0)
    assert return_scale_update(10.0, th.zeros(3, 4)) == pytest.approx(9.9)
    with pytest.raises(ValueError, match=r"decay must be in \[0, 1\), got 1.0"):
        return_scale_update(first, returns, decay=1.0)


def test_features_of_concatenates():
    world_model = make_world_model()
    state = world_model.rssm.initial_state(3, "cpu")
    assert features_of(state).shape == (3, world_model.features_dim)


@pytest.mark.parametrize("pos_weight", [1.0, 10.0, 50.0])
def test_safety_predictor_is_calibrated_for_the_class_weight(pos_weight):
    # The class-weighted BCE optimum of a constant logit on labels with unsafe rate p has sigmoid(l) = w p / (w p + 1 - p);
    # predict_cost shifts it back to p.
    rate = 0.05
    labels = (th.arange(1000) < rate * 1000).float()
    logit = th.zeros(1, requires_grad=True)
    optimizer = th.optim.Adam([logit], lr=0.1)
    weights = 1.0 + (pos_weight - 1.0) * labels
    for _ in range(600):
        optimizer.zero_grad()
        th.nn.functional.binary_cross_entropy_with_logits(logit.expand(1000), labels, weight=weights).backward()
        optimizer.step()
    world_model = make_world_model()
    with th.no_grad():
        last_layer = world_model.cost_head[-1]
        last_layer.weight.zero_()
        last_layer.bias.fill_(logit.item())
    predicted = world_model.predict_cost(th.zeros(2, world_model.features_dim), "bce", pos_weight=pos_weight)
    np.testing.assert_allclose(predicted.detach().numpy(), rate, rtol=0.02)
