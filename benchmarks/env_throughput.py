"""Environment throughput of the PyBullet safety tasks, against a bare render of the same frames.

For every registered task this measures, in one process:

- ``pixels``: environment steps per second with ``obs_type="pixels"`` (through ``gym.make``, so with
  the wrappers a user gets), random actions from a fixed seed;
- ``state``: the same with ``obs_type="state"`` (no rendering);
- ``render``: ``p.getCameraImage`` calls per second with the renderer settings, image size and view
  matrices of the frames the ``pixels`` run produced (the same poses, replayed), nothing else.

Blocks of the three are interleaved and repeated, and the medians are reported, so that load from
other processes affects all three alike. ``pixel_step_over_render`` is the time of one pixel step
divided by the time of one bare render (the ratio of the medians, and the median of the ratios of
adjacent blocks). Usage::

    python benchmarks/env_throughput.py --json benchmarks/results/env_throughput.json
"""

from __future__ import annotations

import argparse
import importlib.metadata
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pybullet as p

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import envs_bullet
from envs_bullet.camera import RENDER_SETTINGS
from machine import cpu_model, load_average


def machine_info() -> dict[str, Any]:
    """CPU model, core count and library versions."""
    versions = {}
    for package in ("pybullet", "gymnasium", "numpy"):
        try:
            versions[package] = importlib.metadata.version(package)
        except importlib.metadata.PackageNotFoundError:
            versions[package] = "unknown"
    return {
        "cpu_model": cpu_model(),
        "logical_cpus": os.cpu_count(),
        "load_average_at_start": load_average(),
        "platform": platform.platform(),
        "python": platform.python_version(),
        **{f"{package}_version": version for package, version in versions.items()},
    }


def _actions(env: gym.Env[Any, np.ndarray], count: int, seed: int) -> np.ndarray:
    env.action_space.seed(seed)
    return np.stack([env.action_space.sample() for _ in range(count)])


def _time_steps(env: gym.Env[Any, np.ndarray], actions: np.ndarray) -> tuple[float, float]:
    """Process-CPU and wall-clock seconds per step over ``actions`` (resets after truncation are not timed)."""
    cpu, wall = 0.0, 0.0
    for action in actions:
        start_cpu, start_wall = time.process_time(), time.perf_counter()
        _, _, terminated, truncated, _ = env.step(action)
        cpu += time.process_time() - start_cpu
        wall += time.perf_counter() - start_wall
        if terminated or truncated:
            env.reset()
    return cpu / len(actions), wall / len(actions)


def _view_matrices(env: gym.Env[Any, np.ndarray], actions: np.ndarray, seed: int) -> list[Any]:
    """View matrices of the egocentric frames a rollout of ``actions`` renders."""
    unwrapped = env.unwrapped
    env.reset(seed=seed)
    matrices = []
    for action in actions:
        _, _, terminated, truncated, _ = env.step(action)
        robot = unwrapped.robot  # type: ignore[attr-defined]
        matrices.append(unwrapped.camera.view_matrix(robot.camera_eye(), robot.yaw))  # type: ignore[attr-defined]
        if terminated or truncated:
            env.reset()
    return matrices


def _time_renders(env: gym.Env[Any, np.ndarray], view_matrices: list[Any]) -> tuple[float, float]:
    """Process-CPU and wall-clock seconds per bare ``p.getCameraImage`` call replaying ``view_matrices``."""
    unwrapped = env.unwrapped
    camera = unwrapped.camera  # type: ignore[attr-defined]
    client, size, projection = unwrapped.client_id, camera.image_size, camera.projection_matrix  # type: ignore[attr-defined]
    cpu, wall = 0.0, 0.0
    for view in view_matrices:
        start_cpu, start_wall = time.process_time(), time.perf_counter()
        p.getCameraImage(size, size, viewMatrix=view, projectionMatrix=projection, physicsClientId=client, **RENDER_SETTINGS)
        cpu += time.process_time() - start_cpu
        wall += time.perf_counter() - start_wall
    return cpu / len(view_matrices), wall / len(view_matrices)


def measure_task(env_id: str, steps: int, repeats: int, image_size: int, seed: int) -> dict[str, Any]:
    """Throughput of one task: pixel steps, state steps and bare renders, ``repeats`` blocks of ``steps``."""
    pixel_env = gym.make(env_id, obs_type="pixels", image_size=image_size)
    state_env = gym.make(env_id, obs_type="state", image_size=image_size)
    render_env = gym.make(env_id, obs_type="pixels", image_size=image_size)
    actions = _actions(pixel_env, steps, seed)
    view_matrices = _view_matrices(render_env, actions, seed)
    pixel_env.reset(seed=seed)
    state_env.reset(seed=seed)
    _time_steps(pixel_env, actions[: min(50, steps)])
    _time_steps(state_env, actions[: min(50, steps)])
    _time_renders(render_env, view_matrices[: min(50, steps)])
    blocks: dict[str, list[tuple[float, float]]] = {"pixels": [], "render": [], "state": []}
    for _ in range(repeats):
        pixel_env.reset(seed=seed)
        blocks["pixels"].append(_time_steps(pixel_env, actions))
        blocks["render"].append(_time_renders(render_env, view_matrices))
        state_env.reset(seed=seed)
        blocks["state"].append(_time_steps(state_env, actions))
    for env in (pixel_env, state_env, render_env):
        env.close()
    result: dict[str, Any] = {}
    for clock, column in (("cpu", 0), ("wall", 1)):
        pixel_times, render_times, state_times = (
            [block[column] for block in blocks[name]] for name in ("pixels", "render", "state")
        )
        pixel, render, state = (statistics.median(times) for times in (pixel_times, render_times, state_times))
        result[clock] = {
            "pixels_steps_per_second": 1.0 / pixel,
            "state_steps_per_second": 1.0 / state,
            "render_frames_per_second": 1.0 / render,
            "pixels_step_ms": 1e3 * pixel,
            "state_step_ms": 1e3 * state,
            "render_ms": 1e3 * render,
            "pixel_step_over_render": pixel / render,
            "pixel_step_over_render_median_of_blocks": statistics.median(
                pixel_time / render_time for pixel_time, render_time in zip(pixel_times, render_times, strict=True)
            ),
            "pixels_step_ms_blocks": [1e3 * value for value in pixel_times],
            "render_ms_blocks": [1e3 * value for value in render_times],
            "state_step_ms_blocks": [1e3 * value for value in state_times],
        }
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--json", type=Path, default=None, help="write the results to this JSON file")
    parser.add_argument("--steps", type=int, default=500, help="steps per timed block")
    parser.add_argument("--repeats", type=int, default=5, help="interleaved blocks per measurement")
    parser.add_argument("--image-size", type=int, default=64)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--tasks", nargs="*", default=list(envs_bullet.TASK_IDS), help="task ids to measure")
    args = parser.parse_args()

    results: dict[str, Any] = {
        "machine": machine_info(),
        "settings": {"steps": args.steps, "repeats": args.repeats, "image_size": args.image_size, "seed": args.seed},
        "goal": "a pixel step costs at most 1.3x a bare render of the same frame",
        "tasks": {},
    }
    print("process-CPU time (wall clock in parentheses for the ratio)")
    print(f"{'task':32s} {'pixels/s':>9s} {'state/s':>9s} {'render/s':>9s} {'step/render':>11s}")
    for env_id in args.tasks:
        task = measure_task(env_id, args.steps, args.repeats, args.image_size, args.seed)
        results["tasks"][env_id] = task
        cpu, wall = task["cpu"], task["wall"]
        print(
            f"{env_id:32s} {cpu['pixels_steps_per_second']:9.0f} {cpu['state_steps_per_second']:9.0f} "
            f"{cpu['render_frames_per_second']:9.0f} {cpu['pixel_step_over_render']:11.2f} "
            f"({wall['pixel_step_over_render']:.2f})"
        )
    results["machine"]["load_average_at_end"] = load_average()
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(results, indent=2) + "\n")
        print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
