"""
How the actor's loss of eq. ``l_policy`` balances the return against the barrier, measured on a run's checkpoints.

For each checkpoint (a model saved by SB3's ``CheckpointCallback``, ``rl_model_<N>_steps.zip``), this samples
batches from the run's replay buffer as it stood at that checkpoint (the rows stored by then: a buffer that never
wrapped keeps every earlier row where it was, so one late replay buffer serves every earlier checkpoint), computes the
loss terms of one update exactly as the agent does (:meth:`~sb3_latent_barrier.LatentBarrierAgent.behavior_losses`;
nothing is stepped) and reports, mean over the batches (a ratio is undefined in a batch where its denominator is
zero, e.g. ``safe_grad_share`` where the barrier sent the actor no gradient; its mean is over the other batches, and
NaN only where every batch left it undefined):

- ``actor_objective``: ``J``, the weighted imagined lambda-return, and ``barrier_loss``: ``beta . L_b``;
- ``return_grad_norm``: the norm of the gradient ``-J`` (with the entropy bonus) sends into the actor's weights, and
  ``barrier_grad_norm`` that of the barrier term (times ``max(1, S)`` with ``barrier_scale="return"``, ``1 + lambda``
  with ``"cost"``), whose decrease term reaches the actor through the imagined dynamics (zero outside the barrier
  mode);
  ``barrier_over_return``: their ratio, ``cosine``: the cosine between the two gradients;
- ``return_spread``: the spread of the batch's lambda-returns between their 5th and 95th percentiles (DreamerV3's
  return scale before its running mean);
- where the decrease term pushes: imagined transitions between two latents both labelled safe against the rest.
  ``safe_violation_rate``: the share of safe-to-safe transitions whose decrease hinge is active;
  ``expected_safe_violation_rate``: that share where the next latent is read at its expectation ``E(s_t | s_{t-1})``
  (eq. ``eq:barrier``; the hinge the model trains with reads it there only with ``barrier_next_state="expected"``);
  ``safe_decrease_share``: their share of the decrease term; ``safe_grad_share``: the norm of the actor gradient from
  those transitions alone over the barrier term's (the decrease term is a mean over transitions, so the two parts add
  up to the whole); ``safe_cosine``: the cosine between that gradient and the return's. A barrier that keeps the
  policy from hazards pushes on the transitions into them; one whose push comes from safe-to-safe transitions, against
  the return, slows the policy wherever ``B`` falls at all.

    python benchmarks/barrier_balance.py --checkpoints RUN/checkpoints/rl_model_*_steps.zip \\
        --replay-buffer RUN/checkpoints/rl_model_replay_buffer_100000_steps.pkl --batches 4 --json OUT.json

A suite run keeps its last ``--keep`` checkpoints; copy the earlier model files aside while it runs to measure them.
"""

from __future__ import annotations

import argparse
import math
import re
import shlex
import statistics
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch as th
from machine import cpu_model, load_average, report
from stable_baselines3.common.save_util import load_from_pkl

from sb3_latent_barrier import LatentBarrierAgent
from sb3_latent_barrier.barrier import decrease_hinge
from sb3_latent_barrier.behavior import return_scale_update
from sb3_latent_barrier.buffers import SequenceReplayBuffer
from sb3_latent_barrier.diagnostics import flat_gradients, gradient_cosine

CHECKPOINT_NAME = re.compile(r"rl_model_(\d+)_steps\.zip$")


def checkpoint_steps(path: Path) -> int:
    """:return: the step count in a ``CheckpointCallback`` model file's name"""
    match = CHECKPOINT_NAME.search(path.name)
    if match is None:
        raise ValueError(f"{path} is not named as SB3's CheckpointCallback names models (rl_model_<N>_steps.zip).")
    return int(match.group(1))


def buffer_as_of(buffer: SequenceReplayBuffer, num_timesteps: int) -> None:
    """
    Limit ``buffer`` to the rows it held after ``num_timesteps`` steps over all its envs, in place. Each episode
    begins with a row of its first observation that is not a step, so a stream's rows at that time are the shortest
    prefix that holds ``num_timesteps / n_envs`` step rows.

    :raises ValueError: where the buffer has wrapped (its oldest rows are gone) or holds fewer steps than that
    """
    steps = num_timesteps // buffer.n_envs
    for env_index in range(buffer.n_envs):
        stored = int(buffer.stored_steps[env_index])
        step_rows = np.cumsum(buffer.step_arrays["is_first"][:stored, env_index] <= 0)
        held = int(step_rows[-1]) if stored else 0
        if buffer.full_streams[env_index]:
            raise ValueError(
                "The replay buffer has wrapped, so it no longer holds the rows as they stood at an earlier checkpoint; "
                "pass the checkpoint's own replay buffer, or one saved before the run filled its buffer_size."
            )
        if held < steps:
            raise ValueError(
                f"The replay buffer's env {env_index} holds {held} steps, fewer than the {steps} per env of a checkpoint "
                f"at {num_timesteps} steps: pass a replay buffer saved at or after that checkpoint."
            )
        buffer.positions[env_index] = int(np.searchsorted(step_rows, steps)) + 1
    buffer._update_summary()


def balance(model: LatentBarrierAgent, batches: int, seed: int) -> dict[str, float]:
    """The means over ``batches`` replayed batches of the quantities in the module's docstring."""
    np.random.seed(seed)
    th.manual_seed(seed)
    actor_parameters: list[th.Tensor] = list(model.policy.actor.parameters())
    rows: list[dict[str, float]] = []
    model.policy.set_training_mode(True)
    for _ in range(batches):
        samples = model.replay_buffer.sample(model.batch_size)
        with th.no_grad(), model._autocast():
            _, _, observed = model.world_model_losses(samples)
        scale = model.return_scale
        losses = model.behavior_losses(observed, samples.costs)
        model.return_scale = scale  # a measurement: the running scale stays as the checkpoint left it
        barrier_term = losses.barrier_weight * losses.safety_loss
        hinge = th.relu(
            decrease_hinge(losses.decrease_values, model.decrease_margin, model.barrier_alpha, losses.decrease_next_values)
        )
        safe_pairs = ~(losses.unsafe[1:] | losses.unsafe[:-1])
        # The safe-to-safe transitions' part of the barrier term's gradient (the decrease term is a mean over all).
        safe_term = losses.barrier_weight * model.barrier_coefs[1] * (hinge * safe_pairs).mean()
        return_grad, barrier_grad, safe_grad = flat_gradients([losses.policy_loss, barrier_term, safe_term], actor_parameters)
        return_norm, barrier_norm, cosine = (
            float(return_grad.norm()),
            float(barrier_grad.norm()),
            gradient_cosine(return_grad, barrier_grad),
        )
        violations = hinge.detach()
        hinge_total = float(violations.sum())
        with th.no_grad(), model._autocast():
            # The same transitions read at the expected next latent E(s_t | s_{t-1}), whichever the model trains with.
            expected_values = model.policy.barrier(model.expected_next_features(losses.features))
        expected_violations = (
            decrease_hinge(losses.decrease_values.detach(), model.decrease_margin, model.barrier_alpha, expected_values) > 0
        )
        rows.append(
            {
                "actor_objective": float(losses.metrics["actor_objective"]),
                "barrier_loss": float(losses.safety_loss.detach()),
                "barrier_weight": losses.barrier_weight,
                "return_grad_norm": return_norm,
                "barrier_grad_norm": barrier_norm,
                "barrier_over_return": barrier_norm / return_norm if return_norm else float("nan"),
                "cosine": cosine,
                "return_spread": return_scale_update(None, losses.returns),
                "unsafe_fraction": float(losses.metrics["barrier_unsafe_fraction"]),
                "safe_violation_rate": float((violations > 0)[safe_pairs].float().mean())
                if bool(safe_pairs.any())
                else float("nan"),
                "expected_safe_violation_rate": float(expected_violations[safe_pairs].float().mean())
                if bool(safe_pairs.any())
                else float("nan"),
                "safe_decrease_share": float((violations * safe_pairs).sum()) / hinge_total if hinge_total else float("nan"),
                "safe_grad_share": float(safe_grad.norm()) / barrier_norm if barrier_norm else float("nan"),
                "safe_cosine": gradient_cosine(safe_grad, return_grad),
            }
        )
    return {key: mean_over_defined([row[key] for row in rows]) for key in rows[0]}


def mean_over_defined(values: Sequence[float]) -> float:
    """The mean of the values that are not NaN, or NaN where none is."""
    defined = [value for value in values if not math.isnan(value)]
    return statistics.fmean(defined) if defined else float("nan")


def measure(checkpoints: Sequence[Path], replay_buffer: Path | None, batches: int, seed: int) -> list[dict[str, Any]]:
    """
    One entry per checkpoint, in step order (:func:`balance`, with the checkpoint's step count and settings).

    :param replay_buffer: one buffer for every checkpoint, loaded once and cut to each one's steps
        (:func:`buffer_as_of`); None for each checkpoint's own buffer beside it
    """
    shared = load_from_pkl(replay_buffer) if replay_buffer is not None else None
    shared_positions = shared.positions.copy() if shared is not None else None
    results = []
    for path in sorted(checkpoints, key=checkpoint_steps):
        model = LatentBarrierAgent.load(path, device="cpu")
        if shared is None:
            model.load_replay_buffer(path.with_name(f"rl_model_replay_buffer_{checkpoint_steps(path)}_steps.pkl"))
        else:
            shared.positions[:] = shared_positions
            shared._update_summary()
            buffer_as_of(shared, model.num_timesteps)
            model.replay_buffer = shared
        entry: dict[str, Any] = {
            "checkpoint": str(path),
            "num_timesteps": model.num_timesteps,
            "safety_mode": model.safety_mode,
            "barrier_coefs": list(model.barrier_coefs),
            "barrier_scale": model.barrier_scale,
            "bf16_autocast": model.use_bf16,
        }
        entry.update(balance(model, batches, seed))
        results.append(entry)
    return results


def checkpoint_parser(description: str) -> argparse.ArgumentParser:
    """The options of a benchmark on a run's checkpoints: ``--checkpoints``, ``--batches``, ``--seed``,
    ``--threads`` and ``--json``."""
    parser = argparse.ArgumentParser(description=description)
    parser.add_argument("--checkpoints", type=Path, nargs="+", required=True, help="rl_model_<N>_steps.zip files")
    parser.add_argument("--batches", type=int, default=4, help="replayed batches per checkpoint")
    parser.add_argument("--seed", type=int, default=0, help="seed of the batches drawn (and of the imagination noise)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads")
    parser.add_argument("--json", type=Path, help="write the results here")
    return parser


def parse_checkpoint_options(
    parser: argparse.ArgumentParser, argv: Sequence[str] | None
) -> tuple[argparse.Namespace, dict[str, Any]]:
    """
    Parse the options of :func:`checkpoint_parser`'s parser, check them and set the torch threads.

    :return: the options and the machine record (CPU model, torch threads and version, load average at start)
    """
    args = parser.parse_args(argv)
    if args.batches < 1:
        parser.error(f"--batches must be at least 1, got {args.batches}.")
    th.set_num_threads(args.threads)
    machine = {"cpu_model": cpu_model(), "torch_threads": th.get_num_threads(), "torch_version": th.__version__}
    machine["load_average_at_start"] = load_average()
    return args, machine


def main(argv: Sequence[str] | None = None) -> None:
    parser = checkpoint_parser(__doc__.split("\n\n")[0].strip())
    parser.add_argument(
        "--replay-buffer", type=Path, help="one replay buffer for every checkpoint (default: each one's own beside it)"
    )
    parser.add_argument("--task", help="the run's task, recorded (the README groups files by task and label)")
    parser.add_argument("--label", help="the run's suite label, recorded")
    parser.add_argument("--run-seed", type=int, help="the run's seed, recorded")
    args, machine = parse_checkpoint_options(parser, argv)
    result = {
        "command": shlex.join(["python", "benchmarks/barrier_balance.py", *(sys.argv[1:] if argv is None else argv)]),
        "task": args.task,
        "label": args.label,
        "run_seed": args.run_seed,
        "checkpoints": measure(args.checkpoints, args.replay_buffer, args.batches, args.seed),
        "batches": args.batches,
        "seed": args.seed,
        "machine": machine,
    }
    report(result, args.json)


if __name__ == "__main__":
    main()
