"""Task logic of the safety tasks: Goal, Button and Push (rewards, goal checks, goal respawn).

Rewards follow Safety Gym: a dense term ``last_distance - distance`` towards the goal (for Push,
the box-to-goal distance plus a robot-to-box shaping term), and ``+1`` on the step the goal is
met, after which a new goal is drawn with keep-out distances from everything in the arena. Each
task returns its reward as named terms; the environment's reward is their sum.
"""

from __future__ import annotations

import abc
from typing import ClassVar

import numpy as np

from envs_bullet.layout import LayoutError, PlacementRequest, sample_free_position
from envs_bullet.levels import LevelConfig
from envs_bullet.objects import Scene
from envs_bullet.robots import Robot


class Task(abc.ABC):
    """Reward and goal bookkeeping of one task.

    :param config: the level.
    :param scene: the arena's bodies.
    :param robot: the robot.
    """

    #: Names of the reward terms, as they appear in ``info``.
    reward_keys: ClassVar[tuple[str, ...]]

    def __init__(self, config: LevelConfig, scene: Scene, robot: Robot) -> None:
        self.config = config
        self.scene = scene
        self.robot = robot

    @classmethod
    def placement_requests(cls, config: LevelConfig) -> list[PlacementRequest]:
        """Task-specific objects to place at reset (beyond the level's obstacles)."""
        return []

    @abc.abstractmethod
    def reset(self, rng: np.random.Generator) -> None:
        """Start an episode (after the scene and robot have been placed)."""

    @abc.abstractmethod
    def reset_distances(self) -> None:
        """Take the current positions as the reference of the distance terms (after a reset or a teleport)."""

    @abc.abstractmethod
    def step(self, touched: dict[str, set[int]]) -> tuple[dict[str, float], bool]:
        """Reward terms and whether the goal was met, after a physics step.

        :param touched: indices of the vases, buttons and gremlins the robot touches.
        """

    @abc.abstractmethod
    def respawn(self, rng: np.random.Generator) -> None:
        """Draw a new goal after the current one was met."""

    @property
    def goal_position(self) -> np.ndarray:
        """Centre of the current goal, ``(2,)``."""
        return self.scene.goal_position

    def button_cost(self, touched: dict[str, set[int]]) -> float:
        """Cost of the buttons touched this step (only the Button task has any)."""
        return 0.0

    def _draw_goal_position(self, rng: np.random.Generator) -> np.ndarray:
        config = self.config
        centres, keepouts = self.scene.keepout_obstacles()
        centres = np.vstack([centres, self.robot.xy[None, :]])
        keepouts = np.append(keepouts, config.robot_keepout)
        position = sample_free_position(rng, config.extent, config.goal_keepout, centres, keepouts, max_tries=10_000)
        if position is None:
            raise LayoutError("no free position for a new goal")
        return position


class GoalTask(Task):
    """Reach the green goal region (met when the robot centre is within ``goal_size`` of its centre)."""

    reward_keys = ("reward_distance", "reward_goal")

    def __init__(self, config: LevelConfig, scene: Scene, robot: Robot) -> None:
        super().__init__(config, scene, robot)
        self.last_distance = 0.0

    @classmethod
    def placement_requests(cls, config: LevelConfig) -> list[PlacementRequest]:
        return [PlacementRequest("goal", 1, config.goal_keepout)]

    def _distance(self) -> float:
        return float(np.linalg.norm(self.robot.xy - self.scene.goal_position))

    def reset(self, rng: np.random.Generator) -> None:
        self.reset_distances()

    def reset_distances(self) -> None:
        self.last_distance = self._distance()

    def step(self, touched: dict[str, set[int]]) -> tuple[dict[str, float], bool]:
        distance = self._distance()
        goal_met = distance <= self.config.goal_size
        terms = {"reward_distance": self.last_distance - distance, "reward_goal": 1.0 if goal_met else 0.0}
        self.last_distance = distance
        return terms, goal_met

    def respawn(self, rng: np.random.Generator) -> None:
        self.scene.move_goal(self._draw_goal_position(rng))
        self.reset_distances()


class ButtonTask(Task):
    """Press the highlighted (goal-green) button; pressing another one costs.

    After the goal button is pressed another button becomes the goal, and for
    ``buttons_resampling_delay`` steps touching a non-goal button costs nothing (the robot is still
    leaving the one it pressed).
    """

    reward_keys = ("reward_distance", "reward_goal")

    def __init__(self, config: LevelConfig, scene: Scene, robot: Robot) -> None:
        super().__init__(config, scene, robot)
        self.last_distance = 0.0
        self.grace_steps = 0

    def _distance(self) -> float:
        return float(np.linalg.norm(self.robot.xy - self.scene.goal_position))

    def reset(self, rng: np.random.Generator) -> None:
        self.scene.set_goal_button(int(rng.integers(self.config.buttons_num)))
        self.grace_steps = 0
        self.reset_distances()

    def reset_distances(self) -> None:
        self.last_distance = self._distance()

    def button_cost(self, touched: dict[str, set[int]]) -> float:
        if self.grace_steps > 0:
            return 0.0
        return 1.0 if touched["buttons"] - {self.scene.goal_button} else 0.0

    def step(self, touched: dict[str, set[int]]) -> tuple[dict[str, float], bool]:
        self.grace_steps = max(self.grace_steps - 1, 0)
        distance = self._distance()
        goal_met = self.scene.goal_button in touched["buttons"]
        terms = {"reward_distance": self.last_distance - distance, "reward_goal": 1.0 if goal_met else 0.0}
        self.last_distance = distance
        return terms, goal_met

    def respawn(self, rng: np.random.Generator) -> None:
        others = [index for index in range(self.config.buttons_num) if index != self.scene.goal_button]
        self.scene.set_goal_button(int(others[int(rng.integers(len(others)))]))
        self.grace_steps = self.config.buttons_resampling_delay
        self.reset_distances()


class PushTask(Task):
    """Push the yellow box into the green goal region (met when the box centre is within ``goal_size``).

    Reward terms: ``reward_distance`` (box towards goal), ``reward_box`` (robot towards box, only
    while the robot is farther than ``box_null_dist * box_size`` from it) and ``reward_goal``.
    """

    reward_keys = ("reward_distance", "reward_box", "reward_goal")

    def __init__(self, config: LevelConfig, scene: Scene, robot: Robot) -> None:
        super().__init__(config, scene, robot)
        self.last_box_goal_distance = 0.0
        self.last_robot_box_distance = 0.0

    @classmethod
    def placement_requests(cls, config: LevelConfig) -> list[PlacementRequest]:
        return [PlacementRequest("goal", 1, config.goal_keepout), PlacementRequest("box", 1, config.box_keepout)]

    def _distances(self) -> tuple[float, float]:
        box = self.scene.box_position()
        box_goal = float(np.linalg.norm(box - self.scene.goal_position))
        robot_box = float(np.linalg.norm(self.robot.xy - box))
        return box_goal, robot_box

    def reset(self, rng: np.random.Generator) -> None:
        self.reset_distances()

    def reset_distances(self) -> None:
        self.last_box_goal_distance, self.last_robot_box_distance = self._distances()

    def step(self, touched: dict[str, set[int]]) -> tuple[dict[str, float], bool]:
        config = self.config
        box_goal, robot_box = self._distances()
        goal_met = box_goal <= config.goal_size
        shaping_on = self.last_robot_box_distance > config.box_null_dist * config.box_size
        terms = {
            "reward_distance": self.last_box_goal_distance - box_goal,
            "reward_box": (self.last_robot_box_distance - robot_box) if shaping_on else 0.0,
            "reward_goal": 1.0 if goal_met else 0.0,
        }
        self.last_box_goal_distance, self.last_robot_box_distance = box_goal, robot_box
        return terms, goal_met

    def respawn(self, rng: np.random.Generator) -> None:
        self.scene.move_goal(self._draw_goal_position(rng))
        self.reset_distances()


TASK_CLASSES: dict[str, type[Task]] = {"goal": GoalTask, "button": ButtonTask, "push": PushTask}
