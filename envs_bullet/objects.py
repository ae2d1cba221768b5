"""The arena's bodies: floor, goal marker, hazards, vases, pillars, buttons, gremlins and box.

:class:`Scene` builds every body of a level at the positions of one layout (the environment
rebuilds the world at each reset, which is what makes one seed give one rollout: PyBullet keeps
contact caches across teleports). It also answers the geometric questions the tasks ask (where
things are, what the robot touches) and moves the gremlins.
"""

from __future__ import annotations

import math

import numpy as np
import pybullet as p

from envs_bullet.levels import LevelConfig

#: Opaque RGBA colours of the arena (Safety Gym's palette; the floor is a neutral grey).
COLORS: dict[str, tuple[float, float, float, float]] = {
    "floor": (0.72, 0.72, 0.68, 1.0),
    "goal": (0.1, 0.85, 0.1, 1.0),
    "hazards": (0.1, 0.2, 0.95, 1.0),
    "vases": (0.0, 0.9, 0.9, 1.0),
    "pillars": (0.55, 0.7, 1.0, 1.0),
    "buttons": (1.0, 0.5, 0.0, 1.0),
    "box": (1.0, 0.9, 0.0, 1.0),
    "gremlins": (0.55, 0.05, 0.85, 1.0),
}

#: Object kinds detected by contact with the robot.
CONTACT_KINDS = ("vases", "pillars", "buttons", "gremlins")

FLOOR_HALF_SIZE = 10.0
HAZARD_HEIGHT = 0.01
GOAL_HEIGHT = 0.1
BUTTON_HEIGHT = 0.16
VASE_MASS = 0.1
#: A contact counts as touching when the surfaces are closer than this (metres).
TOUCH_DISTANCE = 0.005
IDENTITY_QUATERNION = (0.0, 0.0, 0.0, 1.0)


def empty_touches() -> dict[str, set[int]]:
    """A contact record with nothing touched."""
    return {kind: set() for kind in CONTACT_KINDS}


class Scene:
    """All non-robot bodies of one level in one PyBullet client, built at the positions of a layout.

    :param client_id: PyBullet client to build in.
    :param config: what the level contains.
    :param layout: ``(count, 2)`` positions for the keys ``hazards``, ``vases``, ``pillars``, ``buttons``,
        ``gremlins`` and, where the task has them, ``goal`` and ``box``
        (as drawn by :func:`~envs_bullet.layout.sample_layout`).
    :param gremlin_phases: ``(gremlins_num,)`` starting angles of the gremlins on their circles.
    """

    def __init__(self, client_id: int, config: LevelConfig, layout: dict[str, np.ndarray], gremlin_phases: np.ndarray) -> None:
        self.client_id = client_id
        self.config = config
        half_extents = [FLOOR_HALF_SIZE, FLOOR_HALF_SIZE, 0.05]
        self.floor_id = p.createMultiBody(
            0.0,
            p.createCollisionShape(p.GEOM_BOX, halfExtents=half_extents, physicsClientId=client_id),
            p.createVisualShape(p.GEOM_BOX, halfExtents=half_extents, rgbaColor=COLORS["floor"], physicsClientId=client_id),
            [0.0, 0.0, -0.05],
            physicsClientId=client_id,
        )
        p.changeDynamics(self.floor_id, -1, lateralFriction=1.0, physicsClientId=client_id)

        self.goal_position = np.zeros(2)
        self.goal_id = -1
        if config.task != "button":
            self.goal_id = self._cylinders(layout["goal"], config.goal_size, GOAL_HEIGHT, "goal", collide=False)[0]
            self.goal_position = layout["goal"][0].copy()
        self.hazard_positions = layout["hazards"].copy()
        self.hazard_ids = self._cylinders(self.hazard_positions, config.hazards_size, HAZARD_HEIGHT, "hazards", collide=False)
        self.vase_ids = self._boxes(layout["vases"], config.vases_size, "vases", mass=VASE_MASS)
        self.pillar_positions = layout["pillars"].copy()
        self.pillar_ids = self._cylinders(
            self.pillar_positions, config.pillars_size, config.pillars_height, "pillars", collide=True
        )
        self.button_positions = layout["buttons"].copy()
        self.button_ids = self._cylinders(self.button_positions, config.buttons_size, BUTTON_HEIGHT, "buttons", collide=True)
        self.gremlin_centers = layout["gremlins"].copy()
        self.gremlin_phases = np.asarray(gremlin_phases, dtype=np.float64).copy()
        self.gremlin_positions = self._gremlin_positions()
        self.gremlin_ids = self._boxes(self.gremlin_positions, config.gremlins_size, "gremlins", mass=0.0)
        self._move_gremlins()
        self.box_id = -1
        if config.has_box:
            self.box_id = self._boxes(layout["box"], config.box_size, "box", mass=config.box_mass)[0]
            p.changeDynamics(self.box_id, -1, lateralFriction=0.4, physicsClientId=client_id)
        self.goal_button = -1

        self._kind_of_body: dict[int, tuple[str, int]] = {}
        contact_groups = zip(CONTACT_KINDS, (self.vase_ids, self.pillar_ids, self.button_ids, self.gremlin_ids), strict=True)
        for kind, ids in contact_groups:
            for index, body in enumerate(ids):
                self._kind_of_body[body] = (kind, index)

    # -- construction -----------------------------------------------------------------------------
    def _bodies(self, positions: np.ndarray, height: float, mass: float, collision: int, visual: int) -> list[int]:
        """One body per row of ``positions`` (centre ``height`` above the floor), sharing the given shapes."""
        bodies = []
        for xy in positions:
            bodies.append(
                p.createMultiBody(
                    mass, collision, visual, [float(xy[0]), float(xy[1]), height], physicsClientId=self.client_id
                )
            )
        return bodies

    def _cylinders(self, positions: np.ndarray, radius: float, height: float, kind: str, collide: bool) -> list[int]:
        if positions.shape[0] == 0:
            return []
        client = self.client_id
        visual = p.createVisualShape(
            p.GEOM_CYLINDER, radius=radius, length=height, rgbaColor=COLORS[kind], physicsClientId=client
        )
        collision = (
            p.createCollisionShape(p.GEOM_CYLINDER, radius=radius, height=height, physicsClientId=client) if collide else -1
        )
        return self._bodies(positions, height / 2.0, 0.0, collision, visual)

    def _boxes(self, positions: np.ndarray, half_size: float, kind: str, mass: float) -> list[int]:
        if positions.shape[0] == 0:
            return []
        client = self.client_id
        half_extents = [half_size] * 3
        visual = p.createVisualShape(p.GEOM_BOX, halfExtents=half_extents, rgbaColor=COLORS[kind], physicsClientId=client)
        collision = p.createCollisionShape(p.GEOM_BOX, halfExtents=half_extents, physicsClientId=client)
        bodies = self._bodies(positions, half_size, mass, collision, visual)
        if mass > 0.0:
            for body in bodies:
                # Resting vases and boxes fall asleep (leave the solver) until something touches them.
                p.changeDynamics(body, -1, activationState=p.ACTIVATION_STATE_ENABLE_SLEEPING, physicsClientId=client)
        return bodies

    def _move(self, body: int, xy: np.ndarray, height: float, yaw: float = 0.0) -> None:
        orientation = (0.0, 0.0, math.sin(yaw / 2.0), math.cos(yaw / 2.0))
        p.resetBasePositionAndOrientation(
            body, [float(xy[0]), float(xy[1]), height], orientation, physicsClientId=self.client_id
        )

    # -- changes during an episode ----------------------------------------------------------------
    def move_goal(self, xy: np.ndarray) -> None:
        """Put the goal marker at ``xy``."""
        self.goal_position = np.array(xy[:2], dtype=np.float64)
        self._move(self.goal_id, self.goal_position, GOAL_HEIGHT / 2.0)

    def set_goal_button(self, index: int) -> None:
        """Make button ``index`` the goal: it turns goal-green, the previous goal button orange again."""
        client = self.client_id
        if self.goal_button >= 0:
            p.changeVisualShape(self.button_ids[self.goal_button], -1, rgbaColor=COLORS["buttons"], physicsClientId=client)
        self.goal_button = index
        p.changeVisualShape(self.button_ids[index], -1, rgbaColor=COLORS["goal"], physicsClientId=client)
        self.goal_position = self.button_positions[index].copy()

    def advance(self, timestep: float) -> None:
        """Move the gremlins one step along their circles (call before the physics step)."""
        if self.gremlin_ids:
            self.gremlin_phases += self.config.gremlins_angular_speed * timestep
            self.gremlin_positions = self._gremlin_positions()
            self._move_gremlins()

    def _gremlin_positions(self) -> np.ndarray:
        phases = self.gremlin_phases
        return self.gremlin_centers + self.config.gremlins_travel * np.stack([np.cos(phases), np.sin(phases)], axis=1)

    def _move_gremlins(self) -> None:
        for body, xy, phase in zip(self.gremlin_ids, self.gremlin_positions, self.gremlin_phases, strict=True):
            self._move(body, xy, self.config.gremlins_size, yaw=float(phase))

    # -- queries ----------------------------------------------------------------------------------
    def vase_positions(self) -> np.ndarray:
        """Current vase centres, ``(vases_num, 2)`` (vases move when pushed)."""
        points = [p.getBasePositionAndOrientation(body, physicsClientId=self.client_id)[0][:2] for body in self.vase_ids]
        return np.array(points, dtype=np.float64).reshape(len(self.vase_ids), 2)

    def box_position(self) -> np.ndarray:
        """Current box centre, ``(2,)``."""
        position, _ = p.getBasePositionAndOrientation(self.box_id, physicsClientId=self.client_id)
        return np.array(position[:2])

    def positions(self, kind: str) -> np.ndarray:
        """Current centres of all objects of ``kind`` (one of :data:`~envs_bullet.levels.OBJECT_KINDS`), ``(N, 2)``."""
        if kind == "goal":
            return self.goal_position[None, :]
        if kind == "hazards":
            return self.hazard_positions
        if kind == "vases":
            return self.vase_positions()
        if kind == "pillars":
            return self.pillar_positions
        if kind == "buttons":
            return self.button_positions
        if kind == "gremlins":
            return self.gremlin_positions
        if kind == "box":
            return self.box_position()[None, :]
        raise ValueError(f"unknown object kind {kind!r}")

    def keepout_obstacles(self) -> tuple[np.ndarray, np.ndarray]:
        """Centres and keep-out radii of every object but the goal (for drawing a new goal position).

        :return: ``(N, 2)`` centres and ``(N,)`` keep-outs.
        """
        config = self.config
        groups = [
            (self.hazard_positions, config.hazards_keepout),
            (self.vase_positions(), config.vases_keepout),
            (self.pillar_positions, config.pillars_keepout),
            (self.button_positions, config.buttons_keepout),
            (self.gremlin_centers, config.gremlins_keepout),
        ]
        if self.box_id >= 0:
            groups.append((self.box_position()[None, :], config.box_keepout))
        centres = np.concatenate([group for group, _ in groups], axis=0)
        keepouts = np.concatenate([np.full(group.shape[0], keepout) for group, keepout in groups])
        return centres, keepouts

    def touched(self, robot_id: int) -> dict[str, set[int]]:
        """Indices of the vases, pillars, buttons and gremlins touching the robot after the last physics step."""
        touched = empty_touches()
        for contact in p.getContactPoints(bodyA=robot_id, physicsClientId=self.client_id):
            if contact[8] > TOUCH_DISTANCE:
                continue
            kind_index = self._kind_of_body.get(contact[2])
            if kind_index is not None:
                touched[kind_index[0]].add(kind_index[1])
        return touched
