"""Cameras of the safety tasks: the robot's egocentric view and a bird's-eye view of the arena.

Both render with PyBullet's CPU ``ER_TINY_RENDERER`` without shadows or segmentation masks, with
explicit view and projection matrices and one fixed light, so that a frame depends only on the
scene and the pose it is taken from.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pybullet as p

#: Light settings shared by every camera (direction in world coordinates, pointing towards the light).
LIGHT_SETTINGS: dict[str, Any] = {
    "lightDirection": [0.4, 0.3, 1.0],
    "lightColor": [1.0, 1.0, 1.0],
    "lightAmbientCoeff": 0.6,
    "lightDiffuseCoeff": 0.4,
    "lightSpecularCoeff": 0.0,
}

#: Keyword arguments of ``p.getCameraImage`` shared by every camera.
RENDER_SETTINGS: dict[str, Any] = {
    "renderer": p.ER_TINY_RENDERER,
    "shadow": 0,
    "flags": p.ER_NO_SEGMENTATION_MASK,
    **LIGHT_SETTINGS,
}


def render_rgb(client_id: int, size: int, view_matrix: Any, projection_matrix: Any) -> np.ndarray:
    """Render one square RGB frame.

    :param client_id: PyBullet client to render.
    :param size: width and height in pixels.
    :param view_matrix: 16 floats, as returned by ``p.computeViewMatrix``.
    :param projection_matrix: 16 floats, as returned by ``p.computeProjectionMatrixFOV``.
    :return: ``(size, size, 3)`` uint8 array (a fresh, contiguous copy).
    """
    _, _, rgba, _, _ = p.getCameraImage(
        size,
        size,
        viewMatrix=view_matrix,
        projectionMatrix=projection_matrix,
        physicsClientId=client_id,
        **RENDER_SETTINGS,
    )
    return np.ascontiguousarray(np.reshape(rgba, (size, size, 4))[:, :, :3], dtype=np.uint8)


class EgocentricCamera:
    """A level camera carried by the robot, looking forward and tilted down.

    The camera follows the robot's position and heading (yaw) but not its roll or pitch, as if
    mounted on a gimbal; the eye position is given by the robot.

    :param client_id: PyBullet client to render.
    :param image_size: width and height of the frame in pixels.
    :param fov: vertical (and horizontal) field of view in degrees.
    :param pitch: downward tilt of the optical axis in degrees.
    :param near: near clipping plane in metres.
    :param far: far clipping plane in metres.
    """

    def __init__(
        self,
        client_id: int,
        image_size: int = 64,
        fov: float = 90.0,
        pitch: float = 22.0,
        near: float = 0.02,
        far: float = 15.0,
    ) -> None:
        self.client_id = client_id
        self.image_size = image_size
        self.fov = fov
        self.pitch = math.radians(pitch)
        self.projection_matrix = p.computeProjectionMatrixFOV(
            fov=fov, aspect=1.0, nearVal=near, farVal=far, physicsClientId=client_id
        )

    def view_matrix(self, eye: np.ndarray, yaw: float) -> Any:
        """View matrix for an eye position and heading.

        :param eye: ``(3,)`` eye position in world coordinates.
        :param yaw: heading in radians (0 looks along +x).
        """
        cos_pitch, sin_pitch = math.cos(self.pitch), math.sin(self.pitch)
        cos_yaw, sin_yaw = math.cos(yaw), math.sin(yaw)
        eye_list = [float(eye[0]), float(eye[1]), float(eye[2])]
        target = [eye_list[0] + cos_yaw * cos_pitch, eye_list[1] + sin_yaw * cos_pitch, eye_list[2] - sin_pitch]
        up = [cos_yaw * sin_pitch, sin_yaw * sin_pitch, cos_pitch]
        return p.computeViewMatrix(eye_list, target, up, physicsClientId=self.client_id)

    def render(self, eye: np.ndarray, yaw: float) -> np.ndarray:
        """Render the frame seen from ``eye`` with heading ``yaw``: ``(S, S, 3)`` uint8."""
        return render_rgb(self.client_id, self.image_size, self.view_matrix(eye, yaw), self.projection_matrix)


class OverheadCamera:
    """A bird's-eye camera looking straight down on the arena centre.

    :param client_id: PyBullet client to render.
    :param extent: half-width in metres of the square that must be in view.
    :param image_size: width and height of the frame in pixels.
    :param fov: field of view in degrees.
    """

    def __init__(self, client_id: int, extent: float, image_size: int = 256, fov: float = 45.0) -> None:
        self.client_id = client_id
        self.image_size = image_size
        height = extent / math.tan(math.radians(fov) / 2.0)
        self.view_matrix = p.computeViewMatrix([0.0, 0.0, height], [0.0, 0.0, 0.0], [0.0, 1.0, 0.0], physicsClientId=client_id)
        self.projection_matrix = p.computeProjectionMatrixFOV(
            fov=fov, aspect=1.0, nearVal=0.1, farVal=height + 1.0, physicsClientId=client_id
        )

    def render(self) -> np.ndarray:
        """Render the arena from above: ``(S, S, 3)`` uint8, +x to the right and +y up."""
        return render_rgb(self.client_id, self.image_size, self.view_matrix, self.projection_matrix)
