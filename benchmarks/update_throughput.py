"""Speed of one :class:`~sb3_latent_barrier.LatentBarrierAgent` update, of acting, and of the ``learn()`` loop.

For each size (``reference``: the reference implementation's sizes, batch 32 x 50, imagination horizon 30,
deter 200, stoch 30, hidden 200, CNN depth 32, so embedding 1024; ``default``: the constructor's defaults, batch
32 x 50, horizon 15) this builds the agent on a small in-file image env, and on one fixed synthetic
:class:`~sb3_latent_barrier.buffers.SequenceSamples` (random uint8 frames, about 5% unsafe costs) measures:

- ``gflop_per_update``: ``torch.utils.flop_counter.FlopCounterMode`` around one ``train_step`` (forward and
  backward of world model, imagination, actor + barrier and critic); this counted update is the first warm-up;
- ``s_per_update``: the median of ``--repeats`` timed ``model.train_step(samples)`` after ``--warmup`` untimed
  ones, at the default precision (``precision="auto"``: bf16 autocast where the CPU has AMX / AVX-512 BF16);
- ``s_per_update_fp32``: the same with ``precision="fp32"``;
- ``policy_step_ms``: one env step of inference at batch 1 (``policy.step``: encode + RSSM + actor, no_grad),
  the median over ``--policy-steps`` calls; ``policy_step_mflop``: its work, counted by ``FlopCounterMode``, and
  ``policy_step_gflops`` the rate it runs at (``--policy-profile`` writes torch.profiler's table of those calls);
- ``replay_bytes_per_step``: ``model.replay_buffer.bytes_per_step``;
- ``minor_page_faults_per_update`` and ``kernel_s_per_update``: the process's minor page faults and system CPU
  seconds (``getrusage``) over the timed default-precision updates, per update. The agent keeps freed memory in
  the process (``retain_cpu_memory=True``); ``--default-allocator`` builds it with ``retain_cpu_memory=False``
  to show what glibc's default costs.

Once per run: ``peak_bf16_matmul_gflops`` / ``peak_fp32_matmul_gflops`` (2048^3 matmuls, median of a few; the bf16
one on 512^3 where the CPU lacks AMX / AVX-512 BF16, as ``peak_bf16_matmul_size`` records); the headline
``achieved_gflops`` over each: ``achieved_over_peak_bf16``, and ``achieved_over_peak`` over the peak of the precision
the update ran in (fp32 where the CPU lacks fast bf16, where the bf16 ratio exceeds 1); and
``learn_env_steps_per_s``: the whole ``learn()`` loop on ``SafetyBullet/PointGoal1-v0`` (action repeat 2, package
default sizes and precision). The replay buffer is first filled with ``learning_starts`` random steps (untimed),
then ``--learn-steps`` agent steps are timed at the train ratio of ``--train-freq`` / ``--gradient-steps``
(20 updates per 100 agent steps by default, the agent's own defaults; a smaller pair with the same ratio gives
the same steady-state figure in fewer steps).

The top-level figures are those of the first entry of ``--sizes``. Each size entry also carries the reference
implementation's figures (``../shared/DESIGN.md``: 9.05 s and 564 GFLOP per update at the reference sizes, fp32,
2 threads) and the ratios to them. ``--threads`` defaults to 1: on a machine whose cores are shared with other
work a second intra-op thread mostly waits for the busy core; pass ``--threads 2`` to match the reference's
thread count. Usage::

    python benchmarks/update_throughput.py --json benchmarks/results/update_throughput.json
    python benchmarks/update_throughput.py --tiny --json /tmp/update_throughput.json  # seconds, for the tests
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import resource
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from gymnasium import spaces
from torch.utils.flop_counter import FlopCounterMode

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import envs_bullet  # noqa: F401  (registers the SafetyBullet tasks)
from envs_bullet.wrappers import ActionRepeat
from machine import cpu_family_model, cpu_model, load_average, report
from sb3_latent_barrier import LatentBarrierAgent
from sb3_latent_barrier.agent import bf16_supported
from sb3_latent_barrier.buffers import SequenceSamples

#: The reference implementation's update, measured on this machine kind (``../shared/DESIGN.md``).
REFERENCE: dict[str, Any] = {
    "s_per_update": 9.05,
    "gflop_per_update": 564.0,
    "precision": "fp32",
    "threads": 2,
    "sizes": "batch 32 x 50, horizon 30, deter 200, stoch 30, hidden 200, cnn_depth 32",
    "source": "../shared/DESIGN.md",
}

#: Agent sizes per benchmark size: constructor arguments and ``policy_kwargs``.
SIZES: dict[str, dict[str, Any]] = {
    "reference": {
        "batch_size": 32,
        "sequence_length": 50,
        "imagination_horizon": 30,
        "policy_kwargs": {"cnn_depth": 32, "deter_size": 200, "stoch_size": 30, "hidden_size": 200},
    },
    "default": {"batch_size": 32, "sequence_length": 50, "imagination_horizon": 15, "policy_kwargs": {}},
}

TINY_NET = {"cnn_depth": 4, "deter_size": 16, "stoch_size": 4, "hidden_size": 16}

#: The same sizes shrunk for ``--tiny``.
TINY_SIZES: dict[str, dict[str, Any]] = {
    "reference": {"batch_size": 2, "sequence_length": 8, "imagination_horizon": 4, "policy_kwargs": TINY_NET},
    "default": {"batch_size": 2, "sequence_length": 8, "imagination_horizon": 2, "policy_kwargs": TINY_NET},
}

LEARN_ENV_ID = "SafetyBullet/PointGoal1-v0"
LEARN_ACTION_REPEAT = 2
UNSAFE_FRACTION = 0.05
PEAK_MATMUL_SIZE = 2048
#: The bf16 peak's matmul size on a CPU without AMX / AVX-512 BF16, where one 2048^3 bf16 matmul takes minutes:
#: its rate is still measured, on a matmul of this size.
SLOW_BF16_MATMUL_SIZE = 512


class ImageEnv(gym.Env[np.ndarray, np.ndarray]):
    """The smallest env the agent accepts for a ``CnnPolicy``: 64x64x3 uint8 frames, 2-d actions, a cost."""

    metadata: dict[str, Any] = {"render_modes": []}  # noqa: RUF012 (gymnasium declares it an instance attribute)

    def __init__(self) -> None:
        self.observation_space = spaces.Box(0, 255, (64, 64, 3), np.uint8)
        self.action_space = spaces.Box(-1.0, 1.0, (2,), np.float32)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict]:
        """:return: a black frame and no info"""
        super().reset(seed=seed)
        return np.zeros((64, 64, 3), np.uint8), {}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """:return: a black frame, reward 0 and cost 0"""
        return np.zeros((64, 64, 3), np.uint8), 0.0, False, False, {"cost": 0.0}


def synthetic_samples(
    batch_size: int, sequence_length: int, action_dim: int, device: th.device, seed: int = 0
) -> SequenceSamples:
    """A fixed batch: random uint8 frames and actions, Gaussian rewards, about 5% unsafe costs.

    :param batch_size: sequences ``B``
    :param sequence_length: steps ``T`` per sequence
    :param action_dim: action size ``A``
    :param device: where the tensors live
    :param seed: seed of the generator
    :return: the batch, shaped as :meth:`SequenceReplayBuffer.sample` returns it
    """
    generator = th.Generator().manual_seed(seed)
    shape = (batch_size, sequence_length)
    is_first = th.zeros(shape)
    is_first[:, 0] = 1.0
    tensors = {
        "observations": th.randint(0, 256, (*shape, 3, 64, 64), generator=generator, dtype=th.uint8),
        "actions": th.rand(*shape, action_dim, generator=generator) * 2.0 - 1.0,
        "rewards": th.randn(*shape, generator=generator),
        "costs": (th.rand(*shape, generator=generator) < UNSAFE_FRACTION).float(),
        "is_first": is_first,
        "is_terminal": th.zeros(shape),
    }
    return SequenceSamples(**{name: tensor.to(device) for name, tensor in tensors.items()})


def _synchronize(device: th.device) -> None:
    if device.type == "cuda":
        th.cuda.synchronize(device)


def _timed(function: Callable[[], object], device: th.device) -> float:
    _synchronize(device)
    start = time.perf_counter()
    function()
    _synchronize(device)
    return time.perf_counter() - start


def build_agent(env: gym.Env | Any, size: dict[str, Any], precision: str, seed: int, **kwargs: Any) -> LatentBarrierAgent:
    """The agent at ``size`` (see :data:`SIZES`) with ``precision``.

    :param env: the env (or vec env) to build it on
    :param size: constructor arguments and ``policy_kwargs``
    :param precision: ``"auto"``, ``"bf16"`` or ``"fp32"``
    :param seed: the agent's seed
    :param kwargs: further constructor arguments
    :return: the agent
    """
    arguments = {"buffer_size": 10_000, **size, "policy_kwargs": dict(size["policy_kwargs"]), **kwargs}
    return LatentBarrierAgent("CnnPolicy", env, precision=precision, seed=seed, **arguments)


def count_update_gflop(model: LatentBarrierAgent, samples: SequenceSamples) -> float:
    """GFLOP of one ``train_step`` (forward and backward), counted by ``FlopCounterMode``; the update is applied.

    :param model: the agent
    :param samples: the batch
    :return: GFLOP of the update
    """
    counter = FlopCounterMode(display=False)
    with counter:
        model.train_step(samples)
    return counter.get_total_flops() / 1e9


def time_updates(model: LatentBarrierAgent, samples: SequenceSamples, warmup: int, repeats: int) -> list[float]:
    """Seconds of each of ``repeats`` timed ``train_step`` calls after ``warmup`` untimed ones.

    :param model: the agent
    :param samples: the batch, the same for every update
    :param warmup: untimed updates first
    :param repeats: timed updates
    :return: the seconds of each timed update
    """
    for _ in range(warmup):
        model.train_step(samples)
    return [_timed(lambda: model.train_step(samples), model.device) for _ in range(repeats)]


def _run_policy_steps(model: LatentBarrierAgent, calls: int, skip: int = 0) -> list[float]:
    """``calls`` calls of ``policy.step`` at batch 1 in eval mode under no_grad, carrying the latent state.

    :param model: the agent
    :param calls: calls made
    :param skip: the first calls left out of the returned times
    :return: the seconds of each call after the first ``skip``
    """
    policy = model.policy
    policy.set_training_mode(False)
    generator = th.Generator().manual_seed(1)
    observations = th.randint(0, 256, (1, 3, 64, 64), generator=generator, dtype=th.uint8).to(model.device)
    state = policy.initial_state(1)
    episode_start = th.zeros(1)
    times = []
    with th.no_grad():
        for call in range(calls):
            start = time.perf_counter()
            action, rssm_state = policy.step(observations, state, episode_start)
            _synchronize(model.device)
            if call >= skip:
                times.append(time.perf_counter() - start)
            state = type(state)(rssm_state.deter, rssm_state.stoch, action)
    policy.set_training_mode(True)
    return times


def time_policy_step(model: LatentBarrierAgent, calls: int) -> float:
    """Median milliseconds of one ``policy.step`` at batch 1, carrying the latent state (after 10 untimed calls).

    :param model: the agent
    :param calls: timed calls
    :return: milliseconds per call
    """
    return statistics.median(_run_policy_steps(model, calls + 10, skip=10)) * 1e3


def count_policy_step_mflop(model: LatentBarrierAgent) -> float:
    """MFLOP of one ``policy.step`` at batch 1 (encode + RSSM + actor), counted by ``FlopCounterMode``.

    :param model: the agent
    :return: MFLOP per call
    """
    counter = FlopCounterMode(display=False)
    with counter:
        _run_policy_steps(model, 1)
    return counter.get_total_flops() / 1e6


def write_policy_profile(model: LatentBarrierAgent, calls: int, path: Path, rows: int = 25) -> None:
    """Profile ``calls`` calls of ``policy.step`` at batch 1 and write torch.profiler's table, by self CPU time.

    :param model: the agent
    :param calls: calls profiled
    :param path: where the table goes
    :param rows: operators listed
    """
    _write_profiler_table(
        lambda: _run_policy_steps(model, calls), path, rows, header=f"{calls} calls of policy.step at batch 1 (no_grad)\n"
    )


def peak_matmul_gflops(dtype: th.dtype, device: th.device, repeats: int, size: int = PEAK_MATMUL_SIZE) -> float:
    """GFLOP/s of a ``size x size @ size x size`` matmul in ``dtype``: the median of ``repeats`` after one warm-up.

    :param dtype: ``torch.bfloat16`` or ``torch.float32``
    :param device: where to multiply
    :param repeats: timed matmuls
    :param size: the matrices' side (2048)
    :return: GFLOP/s
    """
    generator = th.Generator().manual_seed(2)
    left = th.randn(size, size, generator=generator).to(device=device, dtype=dtype)
    right = th.randn(size, size, generator=generator).to(device=device, dtype=dtype)
    th.matmul(left, right)
    times = [_timed(lambda: th.matmul(left, right), device) for _ in range(repeats)]
    return 2.0 * size**3 / statistics.median(times) / 1e9


def bf16_peak_matmul_size(device: th.device) -> int:
    """The bf16 peak's matmul size: 2048 where the hardware runs bf16 fast, else :data:`SLOW_BF16_MATMUL_SIZE`."""
    return PEAK_MATMUL_SIZE if bf16_supported(device) else SLOW_BF16_MATMUL_SIZE


def peak_bf16_entries(device: th.device, repeats: int) -> dict[str, float | int]:
    """``peak_bf16_matmul_gflops`` timed at :func:`bf16_peak_matmul_size`, and that size as ``peak_bf16_matmul_size``."""
    size = bf16_peak_matmul_size(device)
    gflops = peak_matmul_gflops(th.bfloat16, device, repeats, size=size)
    return {"peak_bf16_matmul_gflops": gflops, "peak_bf16_matmul_size": size}


def _write_profiler_table(function: Callable[[], object], path: Path, rows: int, header: str = "") -> None:
    """Run ``function`` under torch.profiler and write ``header`` and its table of operators by self CPU time."""
    with th.profiler.profile(activities=[th.profiler.ProfilerActivity.CPU], record_shapes=False) as profiler:
        function()
    table = profiler.key_averages().table(sort_by="self_cpu_time_total", row_limit=rows)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(header + table + "\n")


def write_profile(model: LatentBarrierAgent, samples: SequenceSamples, path: Path, rows: int = 40) -> None:
    """Profile one ``train_step`` (after the timed ones) and write torch.profiler's table, by self CPU time.

    :param model: the agent, warmed up
    :param samples: the batch
    :param path: where the table goes
    :param rows: operators listed
    """
    _write_profiler_table(lambda: model.train_step(samples), path, rows)


def measure_size(name: str, size: dict[str, Any], args: argparse.Namespace) -> dict[str, Any]:
    """Every per-size figure (see the module docstring).

    :param name: the size's name
    :param size: its constructor arguments
    :param args: the command line
    :return: the size's JSON entry
    """
    retain = not args.default_allocator
    model = build_agent(ImageEnv(), size, "auto", args.seed, device=args.device, retain_cpu_memory=retain)
    samples = synthetic_samples(size["batch_size"], size["sequence_length"], 2, model.device, seed=args.seed)
    gflop = count_update_gflop(model, samples)  # the first warm-up update
    warmup = max(args.warmup - 1, 0)
    usage_before = resource.getrusage(resource.RUSAGE_SELF)
    times = time_updates(model, samples, warmup, args.repeats)
    usage_after = resource.getrusage(resource.RUSAGE_SELF)
    updates = warmup + args.repeats
    if args.profile is not None and name == args.size_names[0]:
        write_profile(model, samples, args.profile)
    policy_step_ms = time_policy_step(model, args.policy_steps)
    policy_step_mflop = count_policy_step_mflop(model)
    if args.policy_profile is not None and name == args.size_names[0]:
        write_policy_profile(model, args.policy_steps, args.policy_profile)
    bytes_per_step = model.replay_buffer.bytes_per_step
    use_bf16 = bool(model.use_bf16)
    del model
    model_fp32 = build_agent(ImageEnv(), size, "fp32", args.seed, device=args.device, retain_cpu_memory=retain)
    times_fp32 = time_updates(model_fp32, samples, args.warmup, args.repeats)
    del model_fp32
    s_per_update, s_per_update_fp32 = statistics.median(times), statistics.median(times_fp32)
    achieved = gflop / s_per_update
    policy_kwargs = {"cnn_depth": 32, "deter_size": 200, "stoch_size": 30, "hidden_size": 200, **size["policy_kwargs"]}
    return {
        "size": name,
        "config": {key: value for key, value in size.items() if key != "policy_kwargs"} | {"policy_kwargs": policy_kwargs},
        "bf16_autocast": use_bf16,
        "s_per_update": s_per_update,
        "s_per_update_all": times,
        "s_per_update_fp32": s_per_update_fp32,
        "s_per_update_fp32_all": times_fp32,
        "gflop_per_update": gflop,
        "achieved_gflops": achieved,
        "achieved_gflops_fp32": gflop / s_per_update_fp32,
        "policy_step_ms": policy_step_ms,
        "policy_step_mflop": policy_step_mflop,
        "policy_step_gflops": policy_step_mflop / policy_step_ms,  # MFLOP per ms
        "replay_bytes_per_step": bytes_per_step,
        "retain_cpu_memory": retain,
        "minor_page_faults_per_update": (usage_after.ru_minflt - usage_before.ru_minflt) / updates,
        "kernel_s_per_update": (usage_after.ru_stime - usage_before.ru_stime) / updates,
        "reference": REFERENCE,
        "speedup_vs_reference": REFERENCE["s_per_update"] / s_per_update,
        "speedup_fp32_vs_reference": REFERENCE["s_per_update"] / s_per_update_fp32,
        "gflop_over_reference": gflop / REFERENCE["gflop_per_update"],
    }


def measure_learn(size: dict[str, Any], args: argparse.Namespace) -> dict[str, Any]:
    """Agent steps per second of ``learn()`` on PointGoal1 at the train ratio of the command line.

    :param size: the agent's sizes
    :param args: the command line
    :return: the figure and the configuration it was measured with
    """
    env = ActionRepeat(gym.make(LEARN_ENV_ID), LEARN_ACTION_REPEAT)
    # The first chunk that can be sampled, rounded up to whole rollouts so that filling the buffer trains nothing.
    learning_starts = math.ceil(size["sequence_length"] / args.train_freq) * args.train_freq
    model = build_agent(
        env,
        size,
        "auto",
        args.seed,
        device=args.device,
        learning_starts=learning_starts,
        train_freq=args.train_freq,
        gradient_steps=args.gradient_steps,
        retain_cpu_memory=not args.default_allocator,
    )
    model.learn(learning_starts)  # random actions, no update: fills the buffer
    updates_before = model._n_updates
    start = time.perf_counter()
    model.learn(args.learn_steps, reset_num_timesteps=False)
    seconds = time.perf_counter() - start
    updates = model._n_updates - updates_before
    env.close()
    return {
        "learn_env_steps_per_s": args.learn_steps / seconds,
        "learn_config": {
            "env_id": LEARN_ENV_ID,
            "action_repeat": LEARN_ACTION_REPEAT,
            "timed_agent_steps": args.learn_steps,
            "seconds": seconds,
            "updates_in_timed_steps": updates,
            "train_freq": args.train_freq,
            "gradient_steps": args.gradient_steps,
            "learning_starts": learning_starts,
            "batch_size": size["batch_size"],
            "sequence_length": size["sequence_length"],
            "imagination_horizon": size["imagination_horizon"],
            "policy_kwargs": size["policy_kwargs"],
            "precision": "auto",
            "bf16_autocast": bool(model.use_bf16),
        },
    }


def machine_info(use_bf16: bool) -> dict[str, Any]:
    """CPU model, threads, torch version and whether bf16 autocast was used.

    :param use_bf16: whether the default-precision agent used bf16 autocast
    :return: the machine's description
    """
    return {
        "cpu_model": cpu_model(),
        "cpu_family_model": cpu_family_model(),
        "logical_cpus": os.cpu_count(),
        "torch_threads": th.get_num_threads(),
        "torch_version": th.__version__,
        "cpu_capability": th.backends.cpu.get_cpu_capability(),
        "bf16_autocast": use_bf16,
        "load_average_at_start": load_average(),
        "python": platform.python_version(),
    }


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    """The command line (see the module docstring).

    :param argv: arguments, ``sys.argv[1:]`` when ``None``
    :return: the parsed arguments, with the ``--tiny`` shrinking applied
    """
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    parser.add_argument("--json", type=Path, default=None, help="write the results here")
    parser.add_argument("--sizes", default="reference,default", help="comma-separated: reference, default")
    parser.add_argument("--repeats", type=int, default=None, help="timed updates per size and precision (1; tiny 1)")
    parser.add_argument("--warmup", type=int, default=None, help="untimed updates first (1; tiny 1)")
    parser.add_argument("--learn-steps", type=int, default=None, help="timed agent steps of learn() (10; tiny 10)")
    parser.add_argument("--train-freq", type=int, default=None, help="learn(): steps between updates (5 = 100 / 20)")
    parser.add_argument("--gradient-steps", type=int, default=None, help="learn(): updates per train (1 = 20 / 20)")
    parser.add_argument("--policy-steps", type=int, default=200, help="timed policy.step calls")
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads (1)")
    parser.add_argument("--device", default="cpu", help="torch device (cpu)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--profile",
        type=Path,
        default=None,
        help="also profile one update of the first size (torch.profiler) and write the table here",
    )
    parser.add_argument(
        "--policy-profile",
        type=Path,
        default=None,
        help="also profile --policy-steps calls of policy.step of the first size (torch.profiler) and write the table here",
    )
    parser.add_argument("--tiny", action="store_true", help="batch 2 x 8, tiny nets, 1 repeat: for the tests")
    parser.add_argument(
        "--default-allocator",
        action="store_true",
        help="build the agents with retain_cpu_memory=False (glibc's default allocator behaviour)",
    )
    args = parser.parse_args(argv)
    defaults = {"repeats": 1, "warmup": 1, "learn_steps": 10, "train_freq": 5, "gradient_steps": 1}
    for key, value in defaults.items():
        if getattr(args, key) is None:
            setattr(args, key, value)
    if args.tiny:
        args.policy_steps = min(args.policy_steps, 20)
    names = [name.strip() for name in args.sizes.split(",") if name.strip()]
    unknown = [name for name in names if name not in SIZES]
    if not names or unknown:
        parser.error(f"--sizes takes a comma-separated list of {', '.join(SIZES)}, got {args.sizes!r}")
    if min(args.repeats, args.learn_steps, args.train_freq, args.gradient_steps, args.policy_steps, args.threads) < 1:
        parser.error("--repeats, --learn-steps, --train-freq, --gradient-steps, --policy-steps and --threads must be >= 1")
    args.size_names = names
    return args


def main(argv: list[str] | None = None) -> dict[str, Any]:
    """Run the benchmark, print and optionally write the JSON.

    :param argv: arguments, ``sys.argv[1:]`` when ``None``
    :return: the results
    """
    args = parse_args(argv)
    th.set_num_threads(args.threads)
    device = th.device(args.device)
    sizes = TINY_SIZES if args.tiny else SIZES
    load_at_start = machine_info(False)["load_average_at_start"]
    peak_repeats = 3 if args.tiny else 5
    peaks = {
        **peak_bf16_entries(device, peak_repeats),
        "peak_fp32_matmul_gflops": peak_matmul_gflops(th.float32, device, peak_repeats),
    }
    entries = {}
    for name in args.size_names:
        entries[name] = measure_size(name, sizes[name], args)
        print(f"{name}: {json.dumps({k: v for k, v in entries[name].items() if not isinstance(v, dict | list)})}")
    learn = measure_learn(sizes["default"], args)
    headline = entries[args.size_names[0]]
    results: dict[str, Any] = {
        "headline_size": args.size_names[0],
        "tiny": args.tiny,
        **{
            key: headline[key]
            for key in (
                "s_per_update",
                "s_per_update_fp32",
                "gflop_per_update",
                "achieved_gflops",
                "policy_step_ms",
                "policy_step_mflop",
                "policy_step_gflops",
                "replay_bytes_per_step",
                "minor_page_faults_per_update",
                "kernel_s_per_update",
            )
        },
        **peaks,
        "achieved_over_peak_bf16": headline["achieved_gflops"] / peaks["peak_bf16_matmul_gflops"],
        # against the peak of the precision the update ran in: on a CPU without fast bf16 the update runs in fp32,
        # and its ratio to the (slow) bf16 peak is above 1
        "achieved_over_peak": headline["achieved_gflops"]
        / peaks["peak_bf16_matmul_gflops" if headline["bf16_autocast"] else "peak_fp32_matmul_gflops"],
        **learn,
        "settings": {
            "repeats": args.repeats,
            "warmup": args.warmup,
            "policy_steps": args.policy_steps,
            "threads": args.threads,
            "device": str(device),
            "seed": args.seed,
            "synthetic_unsafe_fraction": UNSAFE_FRACTION,
        },
        "sizes": entries,
        "machine": {**machine_info(headline["bf16_autocast"]), "load_average_at_start": load_at_start},
    }
    for key, value in results.items():
        if isinstance(value, float) and not math.isfinite(value):
            raise FloatingPointError(f"{key} is {value}")
    report(results, args.json)
    return results


if __name__ == "__main__":
    main()
