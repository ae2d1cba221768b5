"""Safety-Gym-style pseudo-lidar: one ring of angular bins per object kind.

Each object at distance ``d`` and bearing ``theta`` (in the robot's frame, counter-clockwise from
its heading) lights the bin containing ``theta`` with ``exp(-gain * d)``; bins keep the largest
value that reaches them. With aliasing, the two neighbouring bins also receive that value scaled
by how close ``theta`` lies to their side of the bin, so the reading varies smoothly with bearing.
Values are in ``[0, 1]``: 1 means the object is at the robot's centre, 0 that there is none.
"""

from __future__ import annotations

import math

import numpy as np


def to_robot_frame(points: np.ndarray, robot_xy: np.ndarray, robot_yaw: float) -> np.ndarray:
    """Express world points in the robot's planar frame (x forward, y left).

    :param points: ``(N, 2)`` world positions.
    :param robot_xy: ``(2,)`` robot position.
    :param robot_yaw: robot heading in radians.
    :return: ``(N, 2)`` positions relative to the robot.
    """
    cos_yaw, sin_yaw = math.cos(robot_yaw), math.sin(robot_yaw)
    offsets = points - robot_xy[None, :]
    forward = offsets[:, 0] * cos_yaw + offsets[:, 1] * sin_yaw
    left = -offsets[:, 0] * sin_yaw + offsets[:, 1] * cos_yaw
    return np.stack([forward, left], axis=1)


def pseudo_lidar(
    relative_points: np.ndarray,
    num_bins: int = 16,
    gain: float = 1.0,
    alias: bool = True,
    groups: np.ndarray | None = None,
    num_groups: int = 1,
) -> np.ndarray:
    """Lidar reading of a set of objects, one ring per group of objects.

    :param relative_points: ``(N, 2)`` object centres in the robot's frame.
    :param num_bins: number of angular bins covering the full circle.
    :param gain: decay rate of the reading with distance (per metre).
    :param alias: spread each reading onto the neighbouring bins.
    :param groups: ``(N,)`` ring index of each object (all in ring 0 when ``None``).
    :param num_groups: number of rings.
    :return: ``(num_groups * num_bins,)`` float32 readings in ``[0, 1]``, ring after ring.
    """
    reading = np.zeros(num_groups * num_bins)
    if relative_points.shape[0] == 0:
        return reading.astype(np.float32)
    distances = np.hypot(relative_points[:, 0], relative_points[:, 1])
    bearings = np.mod(np.arctan2(relative_points[:, 1], relative_points[:, 0]), 2.0 * math.pi)
    positions = bearings * (num_bins / (2.0 * math.pi))
    bins = np.minimum(positions.astype(np.int64), num_bins - 1)
    values = np.exp(-gain * distances)
    offsets = 0 if groups is None else groups * num_bins
    np.maximum.at(reading, offsets + bins, values)
    if alias:
        towards_next = positions - bins
        np.maximum.at(reading, offsets + (bins + 1) % num_bins, towards_next * values)
        np.maximum.at(reading, offsets + (bins - 1) % num_bins, (1.0 - towards_next) * values)
    return reading.astype(np.float32)
