"""A hand-written controller for the safety tasks, as a reference far above a random policy.

:class:`ScriptedController` reads the robot pose, the goal and the obstacles from the unwrapped
environment (so it works with any ``obs_type``; it ignores the observation) and steers towards
the goal along a direction bent around nearby obstacles (hazards, constrained vases, wrong buttons,
gremlins, pillars). Each robot turns that heading into actions its own way:

- Point: turn rate proportional to the heading error, forward drive ``max(cos(error), 0)``.
- Car: the same forward and turn commands mixed into left and right wheel speeds.
- Doggo: an open-loop trot (diagonal legs in phase, sinusoidal hip swing with the foot lifted
  while it swings forward) whose stride is shortened on the inner side to turn. This gait is
  weak: Doggo walks at about half the Point's speed, turns slowly (so it takes wide curves
  and clips hazards more often) and cannot get up if it falls over.

For Push, the controller first walks around the box to the point behind it (seen from the goal)
and then pushes it towards the goal, going back behind the box when it drifts off line; it is a
demonstration of the task rather than a strong solution.

The avoidance is a simple reactive rule, not a planner, and does not guarantee zero cost: on the
Goal tasks the controller's cost is low (a few violating steps per episode), on Button it often
runs into the moving gremlins, and on Push it pushes straight through hazards. A random policy
barely leaves its start (random actions average out), so its cost is no bar to compare with;
``benchmarks/env_table.py`` measures both.
"""

from __future__ import annotations

import math
from typing import Any

import gymnasium as gym
import numpy as np

from envs_bullet.env import SafetyBulletEnv


def wrap_angle(angle: float) -> float:
    """Angle in ``[-pi, pi)``."""
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


class ScriptedController:
    """Steer the robot of a safety task to its goal while keeping clear of obstacles.

    Call :meth:`reset` after each ``env.reset()`` and :meth:`predict` (or the controller itself)
    before each ``env.step()``.

    :param env: an environment of this package (wrappers are looked through).
    :param avoid_obstacles: bend the path around obstacles (``False``: head straight to the goal).
    :param avoidance_range: clearance (metres) below which an obstacle bends the path.
    :param action_repeat: environment steps per call (when wrapped in
        :class:`~envs_bullet.wrappers.ActionRepeat`), to keep Doggo's gait clock right.
    """

    #: Doggo's trot: gait cycles per second.
    gait_frequency = 2.5
    #: Environment steps spent reversing after touching a solid obstacle in front.
    backoff_duration = 10

    def __init__(
        self,
        env: gym.Env[Any, np.ndarray],
        avoid_obstacles: bool = True,
        avoidance_range: float = 0.5,
        action_repeat: int = 1,
    ) -> None:
        unwrapped = env.unwrapped
        if not isinstance(unwrapped, SafetyBulletEnv):
            raise TypeError(f"ScriptedController needs a SafetyBulletEnv, got {type(unwrapped).__name__}")
        self.env = unwrapped
        self.avoid_obstacles = avoid_obstacles
        self.avoidance_range = avoidance_range
        self.action_repeat = action_repeat
        self.gait_phase = 0.0
        self.pushing = False
        self.backoff_steps = 0
        self._solid = np.zeros(0, dtype=bool)

    def reset(self) -> None:
        """Forget the state of the previous episode (call after ``env.reset()``)."""
        self.gait_phase = 0.0
        self.pushing = False
        self.backoff_steps = 0

    def __call__(self, observation: Any = None) -> np.ndarray:
        return self.predict(observation)

    def predict(self, observation: Any = None) -> np.ndarray:
        """Action for the current state of the environment (``observation`` is not used)."""
        env = self.env
        robot_xy, yaw = env.robot_position, env.robot_yaw
        target = self._target(robot_xy)
        centres, radii = self._obstacles()
        if self.pushing:
            heading = self._push_heading(robot_xy)
        else:
            heading = self._heading(robot_xy, target, centres, radii)
        error = wrap_angle(heading - yaw)
        # Back off for a moment from a solid obstacle touching the robot's front (e.g. the button just pressed).
        if self._touching_in_front(robot_xy, yaw, centres, radii):
            self.backoff_steps = self.backoff_duration
        blocked = self.backoff_steps > 0
        self.backoff_steps = max(self.backoff_steps - self.action_repeat, 0)
        name = env.robot_class.name
        if name == "point":
            forward = -0.5 if blocked else max(math.cos(error), 0.0)
            return np.array([forward, float(np.clip(2.0 * error, -1.0, 1.0))], dtype=np.float32)
        if name == "car":
            forward = -0.3 if blocked else 0.6 * max(math.cos(error), 0.0) ** 2
            turn = float(np.clip(0.25 * error, -0.3, 0.3))
            return np.clip(np.array([forward - turn, forward + turn]), -1.0, 1.0).astype(np.float32)
        return self._trot(forward=max(math.cos(error), 0.0), turn=float(np.clip(1.5 * error, -1.0, 1.0)))

    # -- where to go ----------------------------------------------------------------------------------
    def _target(self, robot_xy: np.ndarray) -> np.ndarray:
        """Point to steer to: the goal, or for Push the point behind the box (seen from the goal)."""
        env = self.env
        goal = env.goal_position
        if env.config.task != "push":
            return goal
        box = env.object_positions("box")[0]
        push_direction = (goal - box) / max(float(np.linalg.norm(goal - box)), 1e-9)
        reach = env.config.box_size + env.robot_class.footprint_radius
        behind = box - push_direction * (reach + 0.15)
        to_box = box - robot_xy
        box_distance = max(float(np.linalg.norm(to_box)), 1e-9)
        alignment = float(np.dot(to_box, push_direction)) / box_distance
        if self.pushing and (alignment < math.cos(math.radians(45.0)) or box_distance > reach * math.sqrt(2.0) + 0.3):
            self.pushing = False
        if not self.pushing and float(np.linalg.norm(robot_xy - behind)) < 0.1:
            self.pushing = True
        return box if self.pushing else behind

    def _push_heading(self, robot_xy: np.ndarray) -> float:
        """Heading while pushing: towards the box, turned further to the side the box drifted to.

        The box moves roughly along the robot-to-box direction; moving to the side that direction
        leans to rotates it back onto the box-to-goal line.
        """
        box = self.env.object_positions("box")[0]
        to_box = box - robot_xy
        to_goal = self.env.goal_position - box
        box_angle = math.atan2(float(to_box[1]), float(to_box[0]))
        line_angle = math.atan2(float(to_goal[1]), float(to_goal[0]))
        return box_angle + 1.0 * wrap_angle(box_angle - line_angle)

    def _obstacles(self) -> tuple[np.ndarray, np.ndarray]:
        """Centres ``(N, 2)`` and radii ``(N,)`` of what the robot's centre should stay out of."""
        env = self.env
        config = env.config
        robot_radius = env.robot_class.footprint_radius
        # (centres, radius to keep the robot centre out of, solid)
        groups: list[tuple[np.ndarray, float, bool]] = [(env.hazard_positions, config.hazards_size + 0.05, False)]
        if "vases" in config.constrained:
            vase_radius = config.vases_size * math.sqrt(2.0) + robot_radius + 0.05
            groups.append((env.object_positions("vases"), vase_radius, True))
        if config.pillars_num:
            groups.append((env.object_positions("pillars"), config.pillars_size + robot_radius + 0.05, True))
        if config.gremlins_num:
            gremlin_radius = config.gremlins_size * math.sqrt(2.0) + robot_radius + 0.1
            groups.append((env.object_positions("gremlins"), gremlin_radius, True))
        if config.buttons_num:
            buttons = env.object_positions("buttons")
            others = np.array([index != env.scene.goal_button for index in range(buttons.shape[0])])
            groups.append((buttons[others], config.buttons_size + robot_radius + 0.05, True))
        if config.task == "push" and not self.pushing:
            groups.append((env.object_positions("box"), config.box_size * math.sqrt(2.0) + robot_radius, True))
        centres = np.concatenate([group for group, _, _ in groups], axis=0)
        radii = np.concatenate([np.full(group.shape[0], radius) for group, radius, _ in groups])
        self._solid = np.concatenate([np.full(group.shape[0], solid) for group, _, solid in groups])
        return centres, radii

    def _touching_in_front(self, robot_xy: np.ndarray, yaw: float, centres: np.ndarray, radii: np.ndarray) -> bool:
        solid = self._solid[: centres.shape[0]]
        if not solid.any():
            return False
        offsets = centres[solid] - robot_xy[None, :]
        clearances = np.linalg.norm(offsets, axis=1) - radii[solid]
        ahead = offsets @ np.array([math.cos(yaw), math.sin(yaw)]) > 0.0
        return bool(np.any((clearances < 0.0) & ahead))

    def _heading(self, robot_xy: np.ndarray, target: np.ndarray, centres: np.ndarray, radii: np.ndarray) -> float:
        """Direction to steer: towards ``target``, bent around obstacles within ``avoidance_range``."""
        to_target = target - robot_xy
        distance = float(np.linalg.norm(to_target))
        direction = to_target / max(distance, 1e-9)
        if self.avoid_obstacles and centres.shape[0]:
            offsets = robot_xy[None, :] - centres
            centre_distances = np.linalg.norm(offsets, axis=1)
            clearances = centre_distances - radii
            # Ignore obstacles beyond the target, and the one the target sits on (Push's box).
            relevant = (clearances < self.avoidance_range) & (centre_distances > 1e-6)
            relevant &= np.linalg.norm(centres - target[None, :], axis=1) > radii
            steer = direction.copy()
            for offset, centre_distance, clearance in zip(
                offsets[relevant], centre_distances[relevant], clearances[relevant], strict=True
            ):
                away = offset / centre_distance
                if float(np.dot(-away, direction)) < -0.2:
                    continue  # already moving away from it
                weight = min(1.0, (self.avoidance_range - clearance) / self.avoidance_range)
                # Pass on the side the target direction already leans to.
                tangent = np.array([-away[1], away[0]])
                if float(np.dot(tangent, direction)) < 0.0:
                    tangent = -tangent
                steer += 2.0 * weight * (0.6 * away + tangent)
            direction = steer
        return math.atan2(float(direction[1]), float(direction[0]))

    # -- Doggo's gait -------------------------------------------------------------------------------
    def _trot(self, forward: float, turn: float) -> np.ndarray:
        """Joint targets of a trot: ``forward`` in [0, 1] scales the stride, ``turn`` > 0 turns left."""
        stride, lift = 0.35, 0.5
        hip_scale, knee_scale = 0.9, 0.9
        action = np.zeros(12, dtype=np.float32)
        # legs: front-left, front-right, rear-left, rear-right; diagonal pairs move together
        for leg, side, offset in ((0, 1.0, 0.0), (1, -1.0, math.pi), (2, 1.0, math.pi), (3, -1.0, 0.0)):
            phase = self.gait_phase + offset
            leg_stride = float(np.clip(forward - side * turn, -1.0, 1.0)) * stride
            action[3 * leg + 1] = -leg_stride * math.sin(phase) / hip_scale
            action[3 * leg + 2] = -lift * max(0.0, math.cos(phase)) / knee_scale
        self.gait_phase += 2.0 * math.pi * self.gait_frequency * self.env.timestep * self.action_repeat
        return action
