"""
The latent barrier-like function of the paper (section 4.2): a network ``B(s)`` on the latent
features, trained so that (eq. ``eq:barrier``)

    B(s_safe) > 0,    B(s_t) - B(s_{t-1}) + alpha * B(s_t) > 0,    B(s_unsafe) < 0,

through the three hinge terms of eq. ``l_barrier`` with margin ``eta``. Tensors are time-major:
``(H + 1, N)`` for ``N`` imagined trajectories of ``H`` steps plus their start state. In eq. ``eq:barrier`` the
decrease condition reads ``B`` at the expected next state ``E(s_t | s_{t-1})``; :data:`BARRIER_NEXT_STATES` names the
two readings the agent offers.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch as th
from torch import nn

from sb3_latent_barrier.world_model import mlp

BARRIER_TERMS = ("barrier_safe_loss", "barrier_decrease_loss", "barrier_unsafe_loss")
#: counts of :func:`label_counts`, summed over a batch's latents: labelled and really unsafe, labelled, really unsafe
LABEL_COUNT_KEYS = ("safety_label_hits", "safety_labelled_unsafe", "safety_real_unsafe")
#: Where the decrease term reads ``B(s_t)``: at the sampled imagined latent, or at the expected one
#: ``E(s_t | s_{t-1})`` (eq. ``eq:barrier``: ``h_t`` with the prior's mean in place of the sampled ``z_t``).
BARRIER_NEXT_STATES = ("sample", "expected")


class BarrierNetwork(nn.Module):
    """``B_theta``: an ELU MLP from the latent features to one real value.

    :param features_dim: size of the latent features ``[h, z]``
    :param hidden_size: width of the hidden layers
    :param n_layers: number of hidden layers
    """

    def __init__(self, features_dim: int, hidden_size: int = 200, n_layers: int = 2) -> None:
        super().__init__()
        self.net = mlp(features_dim, hidden_size, 1, n_layers=n_layers)

    def forward(self, features: th.Tensor) -> th.Tensor:
        """``(..., F)`` -> ``(...)``."""
        return self.net(features).squeeze(-1).float()


def _masked_mean(values: th.Tensor, mask: th.Tensor) -> th.Tensor:
    """Mean of ``values`` where ``mask``; 0 (with a gradient path) when the mask is empty."""
    mask = mask.float()
    return (values * mask).sum() / mask.sum().clamp(min=1.0)


def decrease_hinge(values: th.Tensor, margin: float, alpha: float, next_values: th.Tensor | None = None) -> th.Tensor:
    """``eta - (B(s_t) - B(s_{t-1}) + alpha B(s_t))`` per transition: ``(H, N)`` from ``B`` on ``(H + 1, N)``.

    :param next_values: ``B(s_t)`` ``(H, N)`` read elsewhere than ``values[1:]`` (at ``E(s_t | s_{t-1})``, eq.
        ``eq:barrier``), or None for ``values[1:]``
    """
    previous = values[:-1]
    current = values[1:] if next_values is None else next_values
    if current.shape != previous.shape:
        raise ValueError(
            f"The decrease term needs one next value per transition: B on (H + 1, N) = {tuple(values.shape)} latents "
            f"takes next values of shape {tuple(previous.shape)}, got {tuple(current.shape)}."
        )
    return margin - (current - previous + alpha * current)


def barrier_loss(
    classification_values: th.Tensor,
    decrease_values: th.Tensor,
    unsafe: th.Tensor,
    *,
    margin: float = 0.01,
    alpha: float = 0.02,
    coefs: Sequence[float] = (1.0, 1.0, 1.0),
    decrease_margin: float | None = None,
    decrease_next_values: th.Tensor | None = None,
) -> tuple[th.Tensor, dict[str, th.Tensor]]:
    """Eq. ``l_barrier``, weighted by ``beta`` (eq. ``l_policy``)::

        beta_1 ReLU(eta - B(s_safe))
        + beta_2 ReLU(eta - (B(s_t) - B(s_{t-1}) + alpha B(s_t)))
        + beta_3 ReLU(eta + B(s_unsafe))

    :param classification_values: ``B`` on *detached* latents ``(H + 1, N)``: the safe/unsafe terms train
        the barrier only
    :param decrease_values: ``B`` on latents that keep their graph through the imagined dynamics ``(H + 1, N)``:
        the decrease term's gradient reaches the actor
    :param unsafe: ``(H + 1, N)`` bool, the label of every latent
    :param margin: ``eta``
    :param alpha: the class-K coefficient ``alpha``
    :param coefs: ``beta``: weights of the safe, decrease and unsafe terms
    :param decrease_margin: the decrease term's margin, None for ``margin`` (the equation as written)
    :param decrease_next_values: ``B(E(s_t | s_{t-1}))`` ``(H, N)`` with its graph, the decrease term's ``B(s_t)``
        (eq. ``eq:barrier``); None for ``decrease_values[1:]``, the sampled latents
    :return: the weighted sum and the unweighted terms (keys in :data:`BARRIER_TERMS`), plus
        ``barrier_unsafe_fraction``
    """
    if classification_values.shape != decrease_values.shape or classification_values.shape != unsafe.shape:
        raise ValueError(
            f"Barrier inputs must share one shape (H + 1, N); got {tuple(classification_values.shape)}, "
            f"{tuple(decrease_values.shape)} and {tuple(unsafe.shape)}."
        )
    if len(coefs) != 3:
        raise ValueError(f"barrier_coefs needs three weights (safe, decrease, unsafe), got {list(coefs)}.")
    unsafe = unsafe.bool()
    safe_term = _masked_mean(th.relu(margin - classification_values), ~unsafe)
    unsafe_term = _masked_mean(th.relu(margin + classification_values), unsafe)
    decrease_margin = margin if decrease_margin is None else decrease_margin
    decrease_term = th.relu(decrease_hinge(decrease_values, decrease_margin, alpha, decrease_next_values)).mean()
    loss = coefs[0] * safe_term + coefs[1] * decrease_term + coefs[2] * unsafe_term
    metrics = {
        "barrier_safe_loss": safe_term.detach(),
        "barrier_decrease_loss": decrease_term.detach(),
        "barrier_unsafe_loss": unsafe_term.detach(),
        "barrier_unsafe_fraction": unsafe.float().mean().detach(),
    }
    return loss, metrics


def label_counts(labelled_unsafe: th.Tensor, real_unsafe: th.Tensor) -> dict[str, th.Tensor]:
    """
    How the barrier's labels (the safety predictor above ``safety_threshold``) match the real costs on replayed
    latents: the counts of :data:`LABEL_COUNT_KEYS`, to be summed over batches and read by :func:`label_scores`.

    :param labelled_unsafe: bool, any shape: the latents labelled unsafe
    :param real_unsafe: bool, the same shape: the steps whose real cost is positive
    """
    if labelled_unsafe.shape != real_unsafe.shape:
        raise ValueError(
            f"Labels and real costs must share one shape; got {tuple(labelled_unsafe.shape)} and {tuple(real_unsafe.shape)}."
        )
    labelled, real = labelled_unsafe.bool(), real_unsafe.bool()
    hits, labelled_count, real_count = (labelled & real).sum(), labelled.sum(), real.sum()
    return dict(zip(LABEL_COUNT_KEYS, (hits.float(), labelled_count.float(), real_count.float()), strict=True))


def label_scores(counts: dict[str, float]) -> dict[str, float]:
    """
    Recall and precision of the barrier's labels from summed :func:`label_counts`: ``safety_recall`` (the share of
    really unsafe steps labelled unsafe) where some step was unsafe, ``safety_precision`` (the share of labelled
    steps really unsafe) where some step was labelled; a score without a step to count is left out.
    """
    hits, labelled, real = (float(counts[key]) for key in LABEL_COUNT_KEYS)
    scores = {}
    if real > 0:
        scores["safety_recall"] = hits / real
    if labelled > 0:
        scores["safety_precision"] = hits / labelled
    return scores
