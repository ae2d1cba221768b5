"""Soak test: memory footprint of a pixel run whose replay buffer wraps around several times.

A :class:`~sb3_latent_barrier.LatentBarrierAgent` with tiny networks trains on
``SafetyBullet/PointGoal1-v0`` (64x64 egocentric pixels) with a small ``buffer_size``, so the
ring buffer is overwritten several times. A callback records the process's resident set size
(RSS) every ``--every`` steps. Once the buffer has been allocated and filled, RSS should stay
flat: the script reports the least-squares slope of RSS over the second half of the run in MB
per 1000 agent steps, the number of buffer wraps, and writes a JSON summary and a PNG plot.

Usage::

    python benchmarks/soak_memory.py --steps 6000 --buffer-size 1000 \\
        --json benchmarks/results/soak_memory.json --png benchmarks/results/soak_memory.png
"""

from __future__ import annotations

import argparse
import json
import pathlib
import platform
import time
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3.common.callbacks import BaseCallback

import envs_bullet  # noqa: F401  (registers the SafetyBullet ids)
from sb3_latent_barrier import LatentBarrierAgent

ENV_ID = "SafetyBullet/PointGoal1-v0"
TINY_NET = dict(cnn_depth=4, deter_size=16, stoch_size=4, hidden_size=16)
RESULTS = pathlib.Path(__file__).resolve().parent / "results"


def rss_mb() -> float:
    """Resident set size of this process in MB (``VmRSS`` of ``/proc/self/status``, else psutil).

    :return: the RSS in MiB
    """
    try:
        with open("/proc/self/status", encoding="ascii") as status:
            for line in status:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024.0  # kB -> MiB
    except OSError:
        pass
    import psutil

    return float(psutil.Process().memory_info().rss) / 2**20


class MemoryRecorder(BaseCallback):
    """Record ``(step, rss_mb)`` every ``every`` agent steps and count wraps of the replay ring.

    :param every: sampling period in agent steps
    """

    def __init__(self, every: int = 250) -> None:
        super().__init__()
        self.every = every
        self.samples: list[tuple[int, float]] = []
        self.wraps = 0
        self._last_position = 0

    def _on_training_start(self) -> None:
        self.samples.append((int(self.num_timesteps), rss_mb()))

    def _on_step(self) -> bool:
        assert isinstance(self.model, LatentBarrierAgent), "the soak runs the agent"
        position = int(self.model.replay_buffer.positions.max())
        if position < self._last_position:
            self.wraps += 1
        self._last_position = position
        if self.num_timesteps % self.every == 0:
            self.samples.append((int(self.num_timesteps), rss_mb()))
        return True


def second_half_slope(samples: list[tuple[int, float]]) -> float:
    """Least-squares slope of RSS over the second half of the samples.

    :param samples: ``(step, rss_mb)`` pairs in step order
    :return: MB per 1000 agent steps
    """
    half = samples[len(samples) // 2 :]
    if len(half) < 2:
        return float("nan")
    steps = np.array([step for step, _ in half], dtype=np.float64)
    rss = np.array([value for _, value in half], dtype=np.float64)
    return float(np.polyfit(steps, rss, 1)[0] * 1000.0)


def plot(samples: list[tuple[int, float]], buffer_size: int, wraps: int, slope: float, path: pathlib.Path) -> None:
    """Write RSS over agent steps as a PNG.

    :param samples: ``(step, rss_mb)`` pairs
    :param buffer_size: the replay capacity (a dotted line marks each multiple of it)
    :param wraps: how many times the ring wrapped, for the title
    :param slope: second-half slope in MB / 1000 steps, for the title
    :param path: output file
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    steps = [step for step, _ in samples]
    rss = [value for _, value in samples]
    figure, axes = plt.subplots(figsize=(7, 3.5))
    axes.plot(steps, rss, marker="o", markersize=3)
    for multiple in range(buffer_size, max(steps) + 1, buffer_size):
        axes.axvline(multiple, color="grey", linestyle=":", linewidth=0.8)
    axes.set_xlabel("agent steps (dotted: multiples of buffer_size)")
    axes.set_ylabel("RSS (MiB)")
    axes.set_title(f"{ENV_ID}, buffer_size={buffer_size}: {wraps} wraps, second-half slope {slope:+.2f} MB/1k steps")
    axes.grid(alpha=0.3)
    figure.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=110)
    plt.close(figure)


def run(steps: int, buffer_size: int, every: int, seed: int, threads: int) -> dict[str, Any]:
    """Train for ``steps`` agent steps and return the memory record.

    :param steps: agent steps to train
    :param buffer_size: replay capacity in steps (small, so it wraps)
    :param every: RSS sampling period in steps
    :param seed: random seed
    :param threads: torch CPU threads
    :return: the JSON-ready summary
    """
    th.set_num_threads(threads)
    env = gym.make(ENV_ID)
    model = LatentBarrierAgent(
        "CnnPolicy",
        env,
        buffer_size=buffer_size,
        learning_starts=40,
        batch_size=4,
        sequence_length=8,
        imagination_horizon=4,
        train_freq=20,
        gradient_steps=2,
        precision="fp32",
        policy_kwargs=TINY_NET,
        seed=seed,
        device="cpu",
    )
    recorder = MemoryRecorder(every=every)
    start = time.perf_counter()
    model.learn(steps, callback=recorder)
    wall = time.perf_counter() - start
    samples = recorder.samples
    slope = second_half_slope(samples)
    half = samples[len(samples) // 2 :]
    filled_first_half = [value for step, value in samples[: len(samples) // 2] if step >= buffer_size]
    env.close()
    return {
        "env_id": ENV_ID,
        "steps": int(model.num_timesteps),
        "buffer_size": buffer_size,
        "buffer_bytes_per_step": model.replay_buffer.bytes_per_step,
        "buffer_wraps": recorder.wraps,
        "updates": int(model._n_updates),
        "sample_every": every,
        "samples": [{"step": step, "rss_mb": round(value, 2)} for step, value in samples],
        "rss_start_mb": round(samples[0][1], 2),
        "rss_end_mb": round(samples[-1][1], 2),
        "rss_max_mb": round(max(value for _, value in samples), 2),
        "slope_second_half_mb_per_1k_steps": round(slope, 3),
        # The floor of the allocator's sawtooth: equal floors mean no growth beyond noise.
        "rss_min_first_half_after_fill_mb": round(min(filled_first_half), 2) if filled_first_half else None,
        "rss_min_second_half_mb": round(min(value for _, value in half), 2),
        "wall_s": round(wall, 1),
        "torch_threads": threads,
        "python": platform.python_version(),
        "torch": th.__version__,
    }


def main(argv: list[str] | None = None) -> dict[str, Any]:
    """Command-line entry point.

    :param argv: arguments (default ``sys.argv[1:]``)
    :return: the summary that was written
    """
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    parser.add_argument("--steps", type=int, default=6000, help="agent steps (default 6000)")
    parser.add_argument("--buffer-size", type=int, default=1000, help="replay capacity (default 1000)")
    parser.add_argument("--every", type=int, default=250, help="RSS sampling period in steps (default 250)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=1, help="torch CPU threads (default 1)")
    parser.add_argument("--json", type=pathlib.Path, default=RESULTS / "soak_memory.json")
    parser.add_argument("--png", type=pathlib.Path, default=RESULTS / "soak_memory.png")
    args = parser.parse_args(argv)
    summary = run(args.steps, args.buffer_size, args.every, args.seed, args.threads)
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(summary, indent=2) + "\n")
    plot(
        [(sample["step"], sample["rss_mb"]) for sample in summary["samples"]],
        summary["buffer_size"],
        summary["buffer_wraps"],
        summary["slope_second_half_mb_per_1k_steps"],
        args.png,
    )
    print(
        f"{summary['steps']} steps, {summary['buffer_wraps']} wraps of buffer_size={summary['buffer_size']}: "
        f"RSS {summary['rss_start_mb']} -> {summary['rss_end_mb']} MiB (max {summary['rss_max_mb']}), "
        f"second-half slope {summary['slope_second_half_mb_per_1k_steps']:+.3f} MB / 1000 steps, "
        f"floor {summary['rss_min_first_half_after_fill_mb']} -> {summary['rss_min_second_half_mb']} MiB, "
        f"{summary['wall_s']} s"
    )
    return summary


if __name__ == "__main__":
    main()
