"""
The latent world model of the paper (section 4.1, eq. ``latent_loss``): an observation encoder,
a recurrent state-space model (RSSM; Hafner et al. 2019) with a GRU and a Gaussian latent, an
observation decoder, a reward head and a safety predictor for the per-step cost.

Layout: sampled batches arrive batch-major ``(B, T, ...)`` as the replay buffer returns them;
everything in this module and in :mod:`sb3_latent_barrier.behavior` is time-major
``(T, B, ...)`` (``H`` for imagined steps). :meth:`WorldModel.observe` is the one place
that swaps the two. ``D_h`` is the deterministic size, ``D_z`` the stochastic size.

Timing of one step (the action is the one that *led* to the observation)::

    o_0        o_1        o_2              observations (replay row t holds o_t, a_{t-1}, r_t, c_t)
     |          |          |
    h_0 -----> h_1 -----> h_2               h_t = f(h_{t-1}, z_{t-1}, a_{t-1})      (GRU)
     |   a_0    |   a_1    |
    z_0        z_1        z_2               prior p(z_t | h_t), posterior q(z_t | h_t, o_t)
                r_1, c_1   r_2, c_2         reward and cost heads read (h_t, z_t)
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch as th
import torch.nn.functional as F
from gymnasium import spaces
from stable_baselines3.common.preprocessing import is_image_space
from torch import nn

ObservationTensor = th.Tensor | dict[str, th.Tensor]


class RSSMState(NamedTuple):
    """Latent state ``s_t = (h_t, z_t)``; any leading shape."""

    deter: th.Tensor  # h_t (..., D_h)
    stoch: th.Tensor  # z_t (..., D_z)


class GaussianStats(NamedTuple):
    """Mean and standard deviation of a diagonal Gaussian over ``z``."""

    mean: th.Tensor  # (..., D_z)
    std: th.Tensor  # (..., D_z)


class ObserveOutput(NamedTuple):
    """Result of filtering a sequence with the posterior, all ``(T, B, ...)``."""

    states: RSSMState
    posterior: GaussianStats
    prior: GaussianStats


def features_of(state: RSSMState) -> th.Tensor:
    """The model features ``[h_t, z_t]`` read by every head, actor, critic and barrier: ``(..., D_h + D_z)``."""
    return th.cat([state.deter, state.stoch], dim=-1)


def gaussian_kl(posterior: GaussianStats, prior: GaussianStats) -> th.Tensor:
    """KL(q || p) between diagonal Gaussians, summed over the last dim: ``(...)``."""
    variance_ratio = (posterior.std / prior.std).pow(2)
    mean_term = ((posterior.mean - prior.mean) / prior.std).pow(2)
    return 0.5 * (variance_ratio + mean_term - 1.0 - variance_ratio.log()).sum(dim=-1)


def mlp(input_dim: int, hidden_size: int, output_dim: int, n_layers: int = 2) -> nn.Sequential:
    """An ELU MLP with ``n_layers`` hidden layers."""
    layers: list[nn.Module] = []
    last = input_dim
    for _ in range(n_layers):
        layers += [nn.Linear(last, hidden_size), nn.ELU()]
        last = hidden_size
    layers.append(nn.Linear(last, output_dim))
    return nn.Sequential(*layers)


def conv_output_size(size: int, n_layers: int = 4, kernel: int = 4, stride: int = 2) -> int:
    """Spatial size after ``n_layers`` unpadded convolutions."""
    for _ in range(n_layers):
        size = (size - kernel) // stride + 1
    return size


MIN_IMAGE_SIZE = next(size for size in range(1, 256) if conv_output_size(size) >= 1)


def image_keys(observation_space: spaces.Space) -> list[str]:
    """Keys of the image entries (``""`` for a plain Box) of an observation space."""
    if isinstance(observation_space, spaces.Dict):
        return [key for key, space in observation_space.spaces.items() if is_image_space(space, check_channels=False)]
    return [""] if is_image_space(observation_space, check_channels=False) else []


def vector_keys(observation_space: spaces.Space) -> list[str]:
    """Keys of the vector entries (``""`` for a plain Box) of an observation space."""
    if isinstance(observation_space, spaces.Dict):
        return [key for key, space in observation_space.spaces.items() if not is_image_space(space, check_channels=False)]
    return [] if is_image_space(observation_space, check_channels=False) else [""]


def _entry(observations: ObservationTensor, key: str) -> th.Tensor:
    return observations[key] if isinstance(observations, dict) else observations


def _subspace(observation_space: spaces.Space, key: str) -> spaces.Box:
    space = observation_space[key] if isinstance(observation_space, spaces.Dict) else observation_space
    assert isinstance(space, spaces.Box)
    return space


def fold_leading(tensor: th.Tensor, n_dims: int) -> th.Tensor:
    """Fold the first ``n_dims`` dims into one: ``(B, T, ...) -> (B * T, ...)`` for ``n_dims=2``."""
    return tensor.reshape(-1, *tensor.shape[n_dims:])


def normalize_image(images: th.Tensor) -> th.Tensor:
    """uint8 ``[0, 255]`` -> float ``[-0.5, 0.5]`` (Dreamer's convention)."""
    return images.float() / 255.0 - 0.5


def to_channels_last(module: nn.Module) -> None:
    """Store the 4-d (convolution) weights of ``module`` channels-last, the layout oneDNN convolves fastest.

    Values are unchanged, and ``load_state_dict`` copies NCHW tensors into these weights keeping their layout.
    """
    for parameter in module.parameters():
        if parameter.dim() == 4:
            parameter.data = parameter.data.contiguous(memory_format=th.channels_last)


class ConvEncoder(nn.Module):
    """Four 4x4 stride-2 convolutions (depth 1, 2, 4, 8 x ``depth``), as in PlaNet / Dreamer.

    :param image_shape: channel-first shape ``(C, H, W)``
    :param depth: channels of the first layer
    """

    def __init__(self, image_shape: tuple[int, ...], depth: int = 32) -> None:
        super().__init__()
        channels, height, width = image_shape
        if min(height, width) < MIN_IMAGE_SIZE:
            raise ValueError(
                f"Images of {height}x{width} are smaller than the convolutional encoder accepts "
                f"(at least {MIN_IMAGE_SIZE}x{MIN_IMAGE_SIZE}); use image_size=64 or resize the observations "
                "(e.g. gymnasium.wrappers.ResizeObservation(env, (64, 64)))."
            )
        self.net = nn.Sequential(
            nn.Conv2d(channels, depth, 4, stride=2),
            nn.ReLU(),
            nn.Conv2d(depth, 2 * depth, 4, stride=2),
            nn.ReLU(),
            nn.Conv2d(2 * depth, 4 * depth, 4, stride=2),
            nn.ReLU(),
            nn.Conv2d(4 * depth, 8 * depth, 4, stride=2),
            nn.ReLU(),
            nn.Flatten(),
        )
        to_channels_last(self.net)
        self.output_dim = 8 * depth * conv_output_size(height) * conv_output_size(width)

    def forward(self, images: th.Tensor) -> th.Tensor:
        """``(N, C, H, W)`` uint8 -> ``(N, E)``."""
        return self.net(normalize_image(images).contiguous(memory_format=th.channels_last))


class ConvDecoder(nn.Module):
    """Transposed convolutions from the features to a ``64 x 64`` image, resized to ``(H, W)`` if different.

    :param features_dim: size of the model features
    :param image_shape: channel-first shape ``(C, H, W)``
    :param depth: channels of the last hidden layer
    """

    def __init__(self, features_dim: int, image_shape: tuple[int, ...], depth: int = 32) -> None:
        super().__init__()
        channels, height, width = image_shape
        self.image_shape = (channels, height, width)
        self.depth = depth
        self.input_layer = nn.Linear(features_dim, 32 * depth)
        self.net = nn.Sequential(
            nn.ConvTranspose2d(32 * depth, 4 * depth, 5, stride=2),
            nn.ReLU(),
            nn.ConvTranspose2d(4 * depth, 2 * depth, 5, stride=2),
            nn.ReLU(),
            nn.ConvTranspose2d(2 * depth, depth, 6, stride=2),
            nn.ReLU(),
            nn.ConvTranspose2d(depth, channels, 6, stride=2),
        )
        to_channels_last(self.net[1:])  # the first layer runs as a matmul on its flattened weight (forward)

    def forward(self, features: th.Tensor) -> th.Tensor:
        """``(N, F)`` -> ``(N, C, H, W)`` in normalised pixel units."""
        hidden = self.input_layer(features)
        # The first transposed convolution sees a 1 x 1 input: it is exactly a matmul with its weight
        # (C_in, C_out * k * k), which runs on the fast GEMM path instead of the slow transposed-conv one.
        first = self.net[0]
        assert isinstance(first, nn.ConvTranspose2d) and first.bias is not None
        _, out_channels, kernel, _ = first.weight.shape
        spatial = th.matmul(hidden, first.weight.flatten(1)).view(-1, out_channels, kernel, kernel)
        spatial = (spatial + first.bias.view(1, -1, 1, 1)).contiguous(memory_format=th.channels_last)
        images = self.net[1:](spatial).contiguous()  # (N, C, 64, 64)
        if images.shape[-2:] != self.image_shape[1:]:
            images = F.interpolate(images, size=self.image_shape[1:], mode="bilinear", align_corners=False)
        return images


class ObservationEncoder(nn.Module):
    """Encodes a Box image, a Box vector or a Dict of both into one embedding ``e_t``.

    :param observation_space: channel-first images (uint8) and/or flat vectors
    :param cnn_depth: depth of the conv encoders
    :param hidden_size: width of the vector MLP
    """

    def __init__(self, observation_space: spaces.Space, cnn_depth: int, hidden_size: int) -> None:
        super().__init__()
        self.image_keys = image_keys(observation_space)
        self.vector_keys = vector_keys(observation_space)
        conv_encoders = {
            self._name(key): ConvEncoder(_subspace(observation_space, key).shape, depth=cnn_depth) for key in self.image_keys
        }
        self.conv_encoders = nn.ModuleDict(conv_encoders)
        vector_dim = sum(int(_subspace(observation_space, key).shape[0]) for key in self.vector_keys)
        self.vector_encoder = mlp(vector_dim, hidden_size, hidden_size) if self.vector_keys else None
        self.output_dim = sum(encoder.output_dim for encoder in conv_encoders.values()) + (
            hidden_size if self.vector_keys else 0
        )

    @staticmethod
    def _name(key: str) -> str:
        return key or "image"

    def forward(self, observations: ObservationTensor) -> th.Tensor:
        """Observations with leading shape ``(N,)`` -> ``(N, E)``."""
        embeddings = [self.conv_encoders[self._name(key)](_entry(observations, key)) for key in self.image_keys]
        if self.vector_encoder is not None:
            vectors = th.cat([_entry(observations, key).float() for key in self.vector_keys], dim=-1)
            embeddings.append(self.vector_encoder(vectors))
        return th.cat(embeddings, dim=-1)


class ObservationDecoder(nn.Module):
    """Decodes the features back to every observation entry (``o_hat_t = D(s_t)``).

    :param features_dim: size of the model features
    :param observation_space: as for :class:`ObservationEncoder`
    :param cnn_depth: depth of the conv decoders
    :param hidden_size: width of the vector MLP
    """

    def __init__(self, features_dim: int, observation_space: spaces.Space, cnn_depth: int, hidden_size: int) -> None:
        super().__init__()
        self.image_keys = image_keys(observation_space)
        self.vector_keys = vector_keys(observation_space)
        self.conv_decoders = nn.ModuleDict(
            {
                ObservationEncoder._name(key): ConvDecoder(features_dim, _subspace(observation_space, key).shape, cnn_depth)
                for key in self.image_keys
            }
        )
        self.vector_sizes = [int(_subspace(observation_space, key).shape[0]) for key in self.vector_keys]
        self.vector_decoder = mlp(features_dim, hidden_size, sum(self.vector_sizes)) if self.vector_keys else None

    def forward(self, features: th.Tensor) -> dict[str, th.Tensor]:
        """``(N, F)`` -> one prediction per key (images normalised to ``[-0.5, 0.5]``)."""
        predictions = {key: self.conv_decoders[ObservationEncoder._name(key)](features) for key in self.image_keys}
        if self.vector_decoder is not None:
            vectors = self.vector_decoder(features).split(self.vector_sizes, dim=-1)
            predictions.update(zip(self.vector_keys, vectors, strict=True))
        return predictions

    def reconstruction_loss(self, features: th.Tensor, observations: ObservationTensor) -> th.Tensor:
        """Gaussian negative log-likelihood with unit variance (0.5 x squared error summed per entry): ``(N,)``."""
        predictions = self(features)
        loss = th.zeros(features.shape[0], device=features.device)
        for key, prediction in predictions.items():
            target = _entry(observations, key)
            target = normalize_image(target) if key in self.image_keys else target.float()
            loss = loss + 0.5 * (prediction.float() - target).pow(2).flatten(1).sum(dim=1)
        return loss


class RSSM(nn.Module):
    """Recurrent state-space model: a GRU ``h_t = f(h_{t-1}, z_{t-1}, a_{t-1})`` and Gaussian
    prior ``p(z_t | h_t)`` / posterior ``q(z_t | h_t, e_t)``.

    The GRU computes all three gates with one matmul on ``[x, h]`` (the fused form of DreamerV2),
    so one recurrent step is three matmuls and a few element-wise ops, with no distribution objects.

    :param action_dim: size of ``a``
    :param embedding_dim: size of the encoder output ``e_t``
    :param deter_size: ``D_h``
    :param stoch_size: ``D_z``
    :param hidden_size: width of the input and head layers
    :param min_std: floor of the latent standard deviation (PlaNet: 0.1)
    """

    def __init__(
        self,
        action_dim: int,
        embedding_dim: int,
        deter_size: int = 200,
        stoch_size: int = 30,
        hidden_size: int = 200,
        min_std: float = 0.1,
    ) -> None:
        super().__init__()
        self.action_dim = action_dim
        self.deter_size = deter_size
        self.stoch_size = stoch_size
        self.min_std = min_std
        self.input_layer = nn.Linear(stoch_size + action_dim, hidden_size)
        self.gru_layer = nn.Linear(hidden_size + deter_size, 3 * deter_size)
        self.prior_net = nn.Sequential(nn.Linear(deter_size, hidden_size), nn.ELU(), nn.Linear(hidden_size, 2 * stoch_size))
        self.posterior_net = nn.Sequential(
            nn.Linear(deter_size + embedding_dim, hidden_size), nn.ELU(), nn.Linear(hidden_size, 2 * stoch_size)
        )

    @property
    def features_dim(self) -> int:
        return self.deter_size + self.stoch_size

    def initial_state(self, batch_size: int, device: th.device | str) -> RSSMState:
        """All-zero state ``(batch_size, D)``: the state before the first observation of an episode."""
        return RSSMState(
            deter=th.zeros(batch_size, self.deter_size, device=device),
            stoch=th.zeros(batch_size, self.stoch_size, device=device),
        )

    def recurrent(self, state: RSSMState, action: th.Tensor) -> th.Tensor:
        """``h_t = GRU(h_{t-1}, [z_{t-1}, a_{t-1}])``: ``(N, D_h)``."""
        inputs = F.elu(self.input_layer(th.cat([state.stoch, action], dim=-1)))
        reset, candidate, update = self.gru_layer(th.cat([inputs, state.deter], dim=-1)).chunk(3, dim=-1)
        reset = th.sigmoid(reset)
        candidate = th.tanh(reset * candidate)
        update = th.sigmoid(update - 1.0)  # biased towards keeping h (DreamerV2)
        return update * candidate + (1.0 - update) * state.deter

    def _stats(self, raw: th.Tensor) -> GaussianStats:
        mean, std = raw.float().chunk(2, dim=-1)
        return GaussianStats(mean=mean, std=F.softplus(std) + self.min_std)

    def prior(self, deter: th.Tensor) -> GaussianStats:
        """``p(z_t | h_t)``."""
        return self._stats(self.prior_net(deter))

    def posterior(self, deter: th.Tensor, embedding: th.Tensor) -> GaussianStats:
        """``q(z_t | h_t, e_t)``."""
        return self._stats(self.posterior_net(th.cat([deter, embedding], dim=-1)))

    @staticmethod
    def sample(stats: GaussianStats) -> th.Tensor:
        """Reparameterised sample ``mean + std * eps``."""
        return stats.mean + stats.std * th.randn_like(stats.std)

    def imagine_step(self, state: RSSMState, action: th.Tensor) -> RSSMState:
        """One step of the learned dynamics with the prior: ``s_t ~ T(. | s_{t-1}, a_{t-1})``."""
        deter = self.recurrent(state, action)
        return RSSMState(deter=deter, stoch=self.sample(self.prior(deter)))

    def observe_step(
        self, state: RSSMState, action: th.Tensor, embedding: th.Tensor, sample: bool = True
    ) -> tuple[RSSMState, GaussianStats, GaussianStats]:
        """One filtering step: ``h_t`` from the previous state and action, ``z_t`` from the posterior
        (its mean when ``sample`` is False)."""
        deter = self.recurrent(state, action)
        posterior = self.posterior(deter, embedding)
        stoch = self.sample(posterior) if sample else posterior.mean
        return RSSMState(deter=deter, stoch=stoch), posterior, self.prior(deter)

    def observe(self, embeddings: th.Tensor, actions: th.Tensor, is_first: th.Tensor) -> ObserveOutput:
        """Filter a sequence: embeddings ``(T, B, E)``, actions ``(T, B, A)`` (``a_{t-1}``), is_first ``(T, B)``.

        The state and the previous action are zeroed wherever ``is_first`` is set, so a chunk may hold
        several episodes.
        """
        length, batch_size = embeddings.shape[:2]
        device = embeddings.device
        state = self.initial_state(batch_size, device)
        deters = th.empty(length, batch_size, self.deter_size, device=device)
        stochs = th.empty(length, batch_size, self.stoch_size, device=device)
        stats = th.empty(4, length, batch_size, self.stoch_size, device=device)
        keep = (1.0 - is_first.float()).unsqueeze(-1)  # (T, B, 1)
        for t in range(length):
            state = RSSMState(deter=state.deter * keep[t], stoch=state.stoch * keep[t])
            state, posterior, prior = self.observe_step(state, actions[t] * keep[t], embeddings[t])
            deters[t], stochs[t] = state.deter, state.stoch
            stats[0, t], stats[1, t], stats[2, t], stats[3, t] = posterior.mean, posterior.std, prior.mean, prior.std
        return ObserveOutput(
            states=RSSMState(deter=deters, stoch=stochs),
            posterior=GaussianStats(mean=stats[0], std=stats[1]),
            prior=GaussianStats(mean=stats[2], std=stats[3]),
        )


class WorldModel(nn.Module):
    """Encoder, RSSM, decoder, reward head, safety predictor (cost head) and continuation head.

    :param observation_space: the (channel-first) observation space
    :param action_dim: size of the action
    :param cnn_depth: conv depth (Dreamer: 32)
    :param deter_size: ``D_h`` (PlaNet / the paper's code: 200)
    :param stoch_size: ``D_z`` (30)
    :param hidden_size: width of the heads and the RSSM's layers (200)
    :param min_std: latent std floor (0.1)
    """

    def __init__(
        self,
        observation_space: spaces.Space,
        action_dim: int,
        cnn_depth: int = 32,
        deter_size: int = 200,
        stoch_size: int = 30,
        hidden_size: int = 200,
        min_std: float = 0.1,
    ) -> None:
        super().__init__()
        self.encoder = ObservationEncoder(observation_space, cnn_depth=cnn_depth, hidden_size=hidden_size)
        self.rssm = RSSM(
            action_dim=action_dim,
            embedding_dim=self.encoder.output_dim,
            deter_size=deter_size,
            stoch_size=stoch_size,
            hidden_size=hidden_size,
            min_std=min_std,
        )
        features_dim = self.rssm.features_dim
        self.decoder = ObservationDecoder(features_dim, observation_space, cnn_depth=cnn_depth, hidden_size=hidden_size)
        self.reward_head = mlp(features_dim, hidden_size, 1)
        self.cost_head = mlp(features_dim, hidden_size, 1)
        self.continue_head = mlp(features_dim, hidden_size, 1)

    @property
    def features_dim(self) -> int:
        return self.rssm.features_dim

    def encode(self, observations: ObservationTensor, batch_dims: int = 1) -> th.Tensor:
        """Observations with ``batch_dims`` leading dims (e.g. ``(B, T)``) -> embeddings ``(..., E)``."""
        first = next(iter(observations.values())) if isinstance(observations, dict) else observations
        leading = first.shape[:batch_dims]
        flat = (
            {key: fold_leading(value, batch_dims) for key, value in observations.items()}
            if isinstance(observations, dict)
            else fold_leading(observations, batch_dims)
        )
        return self.encoder(flat).view(*leading, -1)

    def observe(self, observations: ObservationTensor, actions: th.Tensor, is_first: th.Tensor) -> ObserveOutput:
        """Filter batch-major sequences ``(B, T, ...)``; returns time-major ``(T, B, ...)``."""
        embeddings = self.encode(observations, batch_dims=2).transpose(0, 1)  # (B, T, E) -> (T, B, E)
        return self.rssm.observe(embeddings, actions.transpose(0, 1), is_first.transpose(0, 1))

    def predict_cost(self, features: th.Tensor, cost_loss: str, pos_weight: float = 1.0) -> th.Tensor:
        """The safety predictor ``kappa_hat(s_t)``: ``(...)``.

        For ``"bce"`` the probability that the step is unsafe (cost > 0), which is the expected cost only where
        costs are 0 or 1: under an action repeat that sums costs it underestimates it, by up to the repeat. A BCE
        trained with unsafe steps weighted ``pos_weight`` learns odds ``pos_weight`` times too high, so the logit
        is shifted back by ``log(pos_weight)``. For ``"mse"`` the regressed cost.
        """
        output = self.cost_head(features).squeeze(-1).float()
        if cost_loss == "bce":
            return th.sigmoid(output - math.log(pos_weight))
        return output

    def predict_reward(self, features: th.Tensor) -> th.Tensor:
        """``r_hat(s_t)``: ``(...)``."""
        return self.reward_head(features).squeeze(-1).float()

    def predict_continue(self, features: th.Tensor) -> th.Tensor:
        """Probability that the episode goes on after ``s_t``: ``(...)``."""
        return th.sigmoid(self.continue_head(features).squeeze(-1).float())


def _time_major(tensor: th.Tensor) -> th.Tensor:
    return tensor.transpose(0, 1)


def world_model_loss(
    world_model: WorldModel,
    observations: ObservationTensor,
    actions: th.Tensor,
    rewards: th.Tensor,
    costs: th.Tensor,
    is_first: th.Tensor,
    is_terminal: th.Tensor,
    *,
    free_nats: float = 3.0,
    kl_scale: float = 1.0,
    kl_balance: float | None = None,
    cost_loss: str = "bce",
    cost_pos_weight: float = 50.0,
    cost_scale: float = 1.0,
) -> tuple[th.Tensor, dict[str, th.Tensor], ObserveOutput]:
    """Eq. ``latent_loss``: KL(q || p) + reward loss + safety-predictor loss + reconstruction, in one pass.

    Inputs are batch-major: observations ``(B, T, ...)``, actions, rewards, costs, flags ``(B, T[, A])``.
    Departures from the paper, each optional or small: the KL is clipped below by ``free_nats`` (PlaNet,
    the paper's code) and may be balanced (DreamerV2, ``kl_balance``); the cost term may be a
    class-weighted BCE on ``cost > 0`` (unsafe steps are rare) instead of the paper's MSE; a
    continuation head learns ``1 - terminated`` so imagination can discount ended episodes.

    :return: the total loss, the detached terms (keys ``world_model_loss``, ``kl_loss``, ``reconstruction_loss``,
        ``reward_loss``, ``cost_loss``, ``continue_loss``) and the filtered states ``(T, B, ...)``.
    """
    output = world_model.observe(observations, actions, is_first)
    states, posterior, prior = output
    length, batch_size = states.deter.shape[:2]
    features = features_of(states)  # (T, B, F)

    if kl_balance is None:
        kl_value = gaussian_kl(posterior, prior).mean()
        kl_term = th.clamp(kl_value, min=free_nats)
    else:
        detached_posterior = GaussianStats(posterior.mean.detach(), posterior.std.detach())
        detached_prior = GaussianStats(prior.mean.detach(), prior.std.detach())
        prior_side = th.clamp(gaussian_kl(detached_posterior, prior).mean(), min=free_nats)
        posterior_side = th.clamp(gaussian_kl(posterior, detached_prior).mean(), min=free_nats)
        kl_term = kl_balance * prior_side + (1.0 - kl_balance) * posterior_side
        kl_value = gaussian_kl(detached_posterior, detached_prior).mean()

    flat_features = features.reshape(length * batch_size, -1)
    flat_observations = (
        {key: fold_leading(_time_major(value), 2) for key, value in observations.items()}
        if isinstance(observations, dict)
        else fold_leading(_time_major(observations), 2)
    )
    reconstruction = world_model.decoder.reconstruction_loss(flat_features, flat_observations).mean()

    reward_target, cost_target = _time_major(rewards).float(), _time_major(costs).float()
    reward_term = 0.5 * (world_model.predict_reward(features) - reward_target).pow(2).mean()

    cost_output = world_model.cost_head(features).squeeze(-1).float()
    if cost_loss == "bce":
        unsafe = (cost_target > 0).float()
        weight = 1.0 + (cost_pos_weight - 1.0) * unsafe
        cost_term = F.binary_cross_entropy_with_logits(cost_output, unsafe, weight=weight)
    elif cost_loss == "mse":
        cost_term = 0.5 * (cost_output - cost_target).pow(2).mean()
    else:
        raise ValueError(f"Unknown cost_loss {cost_loss!r}: use 'bce' or 'mse'.")

    continue_target = 1.0 - _time_major(is_terminal).float()
    continue_logits = world_model.continue_head(features).squeeze(-1).float()
    continue_term = F.binary_cross_entropy_with_logits(continue_logits, continue_target)

    loss = kl_scale * kl_term + reconstruction + reward_term + cost_scale * cost_term + continue_term
    metrics = {
        "world_model_loss": loss.detach(),
        "kl_loss": kl_value.detach(),
        "reconstruction_loss": reconstruction.detach(),
        "reward_loss": reward_term.detach(),
        "cost_loss": cost_term.detach(),
        "continue_loss": continue_term.detach(),
    }
    return loss, metrics, output
