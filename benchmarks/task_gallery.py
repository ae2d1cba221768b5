"""One picture per SafetyBullet task: what the agent sees and the arena from above.

For each registered task the arena of ``reset(seed=SEED)`` is shown twice, side by side: the
egocentric 64x64 observation (scaled up, pixel for pixel) with the robot turned towards the goal,
and the bird's-eye view of ``render_mode="rgb_array"``. The images go to
``docs/gallery/<Task>.png`` (e.g. ``docs/gallery/PointGoal1.png``)::

    python benchmarks/task_gallery.py --out docs/gallery
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import cv2
import gymnasium as gym
import numpy as np

from envs_bullet import TASK_IDS, SafetyBulletEnv

SEED = 0
PANEL_SIZE = 256
TITLE_HEIGHT = 32


def task_name(env_id: str) -> str:
    """``"SafetyBullet/PointGoal1-v0"`` -> ``"PointGoal1"``."""
    return env_id.split("/")[-1].rsplit("-v", 1)[0]


def labelled_panel(image: np.ndarray, label: str) -> np.ndarray:
    """``image`` scaled to the panel size (nearest neighbour) with ``label`` on a dark tab at its foot."""
    panel = cv2.resize(image, (PANEL_SIZE, PANEL_SIZE), interpolation=cv2.INTER_NEAREST)
    (width, height), _ = cv2.getTextSize(label, cv2.FONT_HERSHEY_SIMPLEX, 0.45, 1)
    cv2.rectangle(panel, (0, PANEL_SIZE - height - 12), (width + 11, PANEL_SIZE - 1), (24, 24, 24), thickness=-1)
    cv2.putText(panel, label, (5, PANEL_SIZE - 6), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA)
    return panel


def gallery_image(env_id: str, seed: int = SEED) -> np.ndarray:
    """The egocentric and the bird's-eye view of ``env_id`` under a title band: ``(32 + 256, 512, 3)`` uint8 RGB.

    :param env_id: a registered SafetyBullet task id
    :param seed: the reset seed, which fixes the layout
    :return: the picture
    """
    env = gym.make(env_id, render_mode="rgb_array")
    try:
        observation, _ = env.reset(seed=seed)
        task = env.unwrapped
        assert isinstance(task, SafetyBulletEnv)
        offset = task.goal_position - task.robot_position
        task.set_robot_pose(task.robot_position, yaw=math.atan2(offset[1], offset[0]))
        camera = task.camera_image()
        birds_eye = env.render()
        assert isinstance(birds_eye, np.ndarray)
        size = observation.shape[0]
    finally:
        env.close()
    panels = np.concatenate(
        [labelled_panel(camera, f"camera {size}x{size}, facing the goal"), labelled_panel(birds_eye, "bird's-eye view")],
        axis=1,
    )
    title = np.full((TITLE_HEIGHT, panels.shape[1], 3), 24, dtype=np.uint8)
    cv2.putText(title, env_id, (8, TITLE_HEIGHT - 10), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 1, cv2.LINE_AA)
    return np.concatenate([title, panels], axis=0)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description="Write one picture per SafetyBullet task.")
    parser.add_argument("--out", default="docs/gallery", help="output folder")
    parser.add_argument("--seed", type=int, default=SEED, help="reset seed of every task")
    args = parser.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    for env_id in TASK_IDS:
        path = out / f"{task_name(env_id)}.png"
        image = gallery_image(env_id, seed=args.seed)
        if not cv2.imwrite(str(path), cv2.cvtColor(image, cv2.COLOR_RGB2BGR)):
            raise OSError(f"Could not write {path}")
        print(f"Wrote {path}")


if __name__ == "__main__":
    main()
