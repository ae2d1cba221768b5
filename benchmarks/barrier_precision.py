"""
Whether bf16 autocast blurs the barrier, measured on a run's checkpoints.

The barrier's decrease term (eq. ``l_barrier``) compares ``B`` at neighbouring imagined latents against a margin
that runs use as small as ``2e-4``, and bf16 keeps 8 bits of mantissa. For each checkpoint this samples batches from
the run's replay buffer, computes the world model's posteriors once in fp32, then the behaviour losses of one update
(:meth:`~sb3_latent_barrier.LatentBarrierAgent.behavior_losses`; nothing is stepped) twice from them, in each of the
two precisions, with the same imagination noise. It reports, mean over the batches:

- ``same_features``: ``B`` on the fp32 imagined latents read in fp32 and under bf16 autocast: the mean absolute
  difference of ``B`` (``b_error``) and of its step ``B(s_t) - B(s_{t-1})`` (``step_error``) against the standard
  deviation of that step (``step_std``), and the share of transitions whose decrease hinge is active in one precision
  and not the other (``hinge_disagreement``);
- per precision: the decrease term, the share of its hinges active, ``beta . L_b``, its safe and unsafe terms and the
  share of latents labelled unsafe (the labels read the imagined latents of that precision), and ``-J``;
- ``return_grad_cosine`` and ``barrier_grad_cosine``: the cosine between the actor's gradients from ``-J``, and from
  the barrier term, in the two precisions; ``barrier_grad_norm_ratio``: the bf16 norm of the latter over the fp32's;
  ``label_disagreement``: the share of imagined latents labelled unsafe in one precision and not the other.

    python benchmarks/barrier_precision.py --checkpoints RUN/checkpoints/rl_model_95000_steps.zip --batches 4 \\
        --json OUT.json

Each checkpoint reads the replay buffer saved beside it (``rl_model_replay_buffer_<N>_steps.pkl``).
"""

from __future__ import annotations

import re
import shlex
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch as th
from barrier_balance import checkpoint_parser, checkpoint_steps, mean_over_defined, parse_checkpoint_options
from machine import report

from sb3_latent_barrier import LatentBarrierAgent
from sb3_latent_barrier.barrier import decrease_hinge
from sb3_latent_barrier.diagnostics import flat_gradients, gradient_cosine

PRECISIONS = ("fp32", "bf16")
#: the barrier's terms on its labels (the safety predictor's, which read the imagined latents too) and their share
LABEL_METRICS = ("safe_loss", "unsafe_loss", "unsafe_fraction")
#: a safety-suite run's folder name
SUITE_RUN_FOLDER = re.compile(r"seed(\d+)-(\d+)steps")


def precision_losses(model: LatentBarrierAgent, observed: Any, costs: th.Tensor, bf16: bool, seed: int) -> dict[str, Any]:
    """
    The behaviour losses of one update from ``observed`` in one precision, with the imagination noise of ``seed``.

    :return: the losses' values, the actor's flat gradients from ``-J`` and from the barrier term, the imagined
        features (detached) and the barrier's labels
    """
    model.use_bf16 = bf16
    th.manual_seed(seed)
    scale = model.return_scale
    losses = model.behavior_losses(observed, costs)
    model.return_scale = scale  # a measurement: the running scale stays as the checkpoint left it
    hinge = decrease_hinge(
        losses.decrease_values, model.decrease_margin, model.barrier_alpha, losses.decrease_next_values
    ).detach()
    return_grad, barrier_grad = flat_gradients(
        [losses.policy_loss, losses.barrier_weight * losses.safety_loss], list(model.policy.actor.parameters())
    )
    return {
        "decrease_loss": float(th.relu(hinge).mean()),
        "active_hinges": float((hinge > 0).float().mean()),
        "barrier_loss": float(losses.safety_loss.detach()),
        **{key: float(losses.metrics[f"barrier_{key}"]) for key in LABEL_METRICS},
        "policy_loss": float(losses.policy_loss.detach()),
        "return_grad": return_grad,
        "barrier_grad": barrier_grad,
        "features": losses.features,
        "unsafe": losses.unsafe,
    }


def barrier_on_same_features(model: LatentBarrierAgent, features: th.Tensor, bf16: bool) -> dict[str, float]:
    """``B`` on one set of imagined latents ``(H + 1, N, F)`` read in fp32 and in ``bf16`` (or fp32 again)."""
    with th.no_grad():
        reference = model.policy.barrier(features)
        with th.autocast(device_type=features.device.type, dtype=th.bfloat16, enabled=bf16):
            other = model.policy.barrier(features)
    steps, other_steps = reference[1:] - reference[:-1], other[1:] - other[:-1]
    active = decrease_hinge(reference, model.decrease_margin, model.barrier_alpha) > 0
    other_active = decrease_hinge(other, model.decrease_margin, model.barrier_alpha) > 0
    return {
        "b_std": float(reference.std()),
        "b_error": float((other - reference).abs().mean()),
        "step_std": float(steps.std()),
        "step_error": float((other_steps - steps).abs().mean()),
        "hinge_disagreement": float((active != other_active).float().mean()),
    }


def compare(model: LatentBarrierAgent, batches: int, seed: int, precisions: Sequence[str] = PRECISIONS) -> dict[str, Any]:
    """
    The means over ``batches`` replayed batches of the quantities in the module's docstring, comparing
    ``precisions[1]`` with ``precisions[0]`` (fp32 and bf16; the same twice compares a precision with itself).
    """
    for precision in precisions:
        if precision not in PRECISIONS:
            raise ValueError(f"Unknown precision {precision!r}: choose among {', '.join(PRECISIONS)}.")
    if len(precisions) != 2:
        raise ValueError(f"Compare two precisions, got {len(precisions)}: {list(precisions)}.")
    use_bf16 = model.use_bf16
    model.policy.set_training_mode(True)
    rows: list[dict[str, Any]] = []
    try:
        for batch in range(batches):
            np.random.seed(seed + batch)
            samples = model.replay_buffer.sample(model.batch_size)
            model.use_bf16 = False
            with th.no_grad():
                _, _, observed = model.world_model_losses(samples)
            first, second = (
                precision_losses(model, observed, samples.costs, precision == "bf16", seed + 1000 + batch)
                for precision in precisions
            )
            first_norm = float(first["barrier_grad"].norm())
            row: dict[str, Any] = {
                "same_features": barrier_on_same_features(model, first["features"], precisions[1] == "bf16"),
                "return_grad_cosine": gradient_cosine(first["return_grad"], second["return_grad"]),
                "barrier_grad_cosine": gradient_cosine(first["barrier_grad"], second["barrier_grad"]),
                "barrier_grad_norm_ratio": float(second["barrier_grad"].norm()) / first_norm if first_norm else float("nan"),
                "label_disagreement": float((first["unsafe"] != second["unsafe"]).float().mean()),
            }
            for name, losses in zip(("first", "second"), (first, second), strict=True):
                row[name] = {key: value for key, value in losses.items() if isinstance(value, float)}
            rows.append(row)
    finally:
        model.use_bf16 = use_bf16
    return {"precisions": list(precisions), **mean_rows(rows)}


def mean_rows(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """The mean of each number over rows of one nested shape (NaN left out; NaN where every row has NaN)."""
    means: dict[str, Any] = {}
    for key, value in rows[0].items():
        if isinstance(value, dict):
            means[key] = mean_rows([row[key] for row in rows])
        else:
            means[key] = mean_over_defined([row[key] for row in rows])
    return means


def suite_run_of(path: Path) -> dict[str, Any]:
    """
    :param path: a checkpoint
    :return: the task, label and seed of the safety-suite run it belongs to
        (``<runs-dir>/<Task>/<label>/seed<seed>-<budget>steps/checkpoints/``), None each for a checkpoint elsewhere
    """
    parts = path.parts
    match = SUITE_RUN_FOLDER.fullmatch(parts[-3]) if len(parts) >= 5 and parts[-2] == "checkpoints" else None
    if match is None:
        return {"task": None, "label": None, "run_seed": None}
    return {"task": parts[-5], "label": parts[-4], "run_seed": int(match.group(1))}


def measure(checkpoints: Sequence[Path], batches: int, seed: int) -> list[dict[str, Any]]:
    """One entry per checkpoint, in step order (:func:`compare` with its own replay buffer)."""
    results = []
    for path in sorted(checkpoints, key=checkpoint_steps):
        buffer = path.with_name(f"rl_model_replay_buffer_{checkpoint_steps(path)}_steps.pkl")
        if not buffer.exists():
            raise FileNotFoundError(f"{buffer} is missing: save checkpoints with their replay buffer (--keep-checkpoints).")
        model = LatentBarrierAgent.load(path, device="cpu")
        model.load_replay_buffer(buffer)
        entry: dict[str, Any] = {
            "checkpoint": str(path),
            **suite_run_of(path),
            "num_timesteps": model.num_timesteps,
            "safety_mode": model.safety_mode,
            "decrease_margin": model.decrease_margin,
            "barrier_alpha": model.barrier_alpha,
        }
        entry.update(compare(model, batches, seed))
        results.append(entry)
    return results


def main(argv: Sequence[str] | None = None) -> None:
    args, machine = parse_checkpoint_options(checkpoint_parser(__doc__.split("\n\n")[0].strip()), argv)
    result = {
        "command": shlex.join(["python", "benchmarks/barrier_precision.py", *(sys.argv[1:] if argv is None else argv)]),
        "checkpoints": measure(args.checkpoints, args.batches, args.seed),
        "batches": args.batches,
        "seed": args.seed,
        "machine": machine,
    }
    report(result, args.json)


if __name__ == "__main__":
    main()
