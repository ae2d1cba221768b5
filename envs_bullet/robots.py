"""Robots of the safety tasks: Point, Car and Doggo, built from PyBullet primitives.

Each robot owns one multibody in one PyBullet client, turns an action in ``[-1, 1]^n`` into motor
commands, reads back its pose and velocities after a physics step and exposes them as sensors.
Positions are world coordinates in metres; ``yaw`` is the heading in radians (0 along +x).

- :class:`PointRobot`: a sphere on two slide joints and a vertical hinge (it cannot roll or tip),
  driven by a forward force and a yaw-rate actuator.
- :class:`CarRobot`: a box chassis on two driven wheels (left, right) and a frictionless caster.
- :class:`DoggoRobot`: a quadruped with three joints per leg (hip abduction, hip flexion, knee),
  position-controlled.
"""

from __future__ import annotations

import abc
import math
from typing import ClassVar

import numpy as np
import pybullet as p

GRAVITY = 9.81
ROBOT_COLOR = (0.85, 0.15, 0.1, 1.0)
ROBOT_DETAIL_COLOR = (0.25, 0.1, 0.1, 1.0)
IDENTITY_QUATERNION = (0.0, 0.0, 0.0, 1.0)


class Robot(abc.ABC):
    """A robot body in one PyBullet client.

    Subclasses build the body in :meth:`_build` and implement the pose, action and read-back methods.

    :param client_id: PyBullet client the body lives in.
    :param timestep: duration of one environment step in seconds (for the accelerometer).
    """

    #: Short name used in environment ids.
    name: ClassVar[str]
    #: Number of actuators (the action dimension).
    action_size: ClassVar[int]
    #: Physics sub-steps per environment step the robot needs to be stable.
    substeps: ClassVar[int]
    #: Radius of a disc covering the robot's footprint, in metres.
    footprint_radius: ClassVar[float]
    #: Eye position of the egocentric camera relative to the body centre: (forward, up) in metres.
    camera_offset: ClassVar[tuple[float, float]]
    #: Height of the body centre above the floor when the robot stands at rest, in metres.
    rest_height: ClassVar[float]
    #: Number of robot-specific sensors after the 15 common ones.
    extra_sensor_size: ClassVar[int] = 0

    def __init__(self, client_id: int, timestep: float) -> None:
        self.client_id = client_id
        self.timestep = timestep
        self.body_id = self._build()
        self.position = np.zeros(3)
        self.yaw = 0.0
        self.linear_velocity = np.zeros(3)
        self.angular_velocity = np.zeros(3)
        self.previous_linear_velocity = np.zeros(3)

    # -- to implement ---------------------------------------------------------------------------
    @abc.abstractmethod
    def _build(self) -> int:
        """Create the multibody and return its id."""

    @abc.abstractmethod
    def reset_pose(self, xy: np.ndarray, yaw: float) -> None:
        """Teleport the robot to ``xy`` with heading ``yaw``, at rest, and refresh its state."""

    @abc.abstractmethod
    def apply_action(self, action: np.ndarray) -> None:
        """Send the motor commands for one environment step (``action`` already clipped to [-1, 1])."""

    @abc.abstractmethod
    def update(self) -> None:
        """Read the pose and velocities back from PyBullet after a physics step."""

    def _rotation(self) -> np.ndarray:
        """World-from-body rotation matrix, ``(3, 3)``."""
        cos_yaw, sin_yaw = math.cos(self.yaw), math.sin(self.yaw)
        return np.array([[cos_yaw, -sin_yaw, 0.0], [sin_yaw, cos_yaw, 0.0], [0.0, 0.0, 1.0]])

    def _extra_sensors(self) -> np.ndarray:
        """Robot-specific sensors appended to the common ones (e.g. joint angles)."""
        return np.zeros(0)

    # -- common ---------------------------------------------------------------------------------
    @property
    def xy(self) -> np.ndarray:
        """Planar position of the body centre, ``(2,)``."""
        return self.position[:2]

    def camera_eye(self) -> np.ndarray:
        """Eye position of the egocentric camera in world coordinates, ``(3,)``."""
        forward, up = self.camera_offset
        return np.array(
            [
                self.position[0] + forward * math.cos(self.yaw),
                self.position[1] + forward * math.sin(self.yaw),
                self.position[2] + up,
            ]
        )

    @classmethod
    def sensor_size(cls) -> int:
        """Length of :meth:`sensor_observation`."""
        return 15 + cls.extra_sensor_size

    def sensor_observation(self) -> np.ndarray:
        """Body-frame sensors, float32.

        Layout: linear velocity (3), accelerometer (3; linear acceleration plus gravity, as an IMU
        reads it), gyro (3), then sin/cos of roll, pitch and yaw (6), then robot-specific sensors.
        """
        rotation = self._rotation()
        acceleration = (self.linear_velocity - self.previous_linear_velocity) / self.timestep
        acceleration[2] += GRAVITY
        roll, pitch = self._roll_pitch()
        angles = [roll, pitch, self.yaw]
        orientation = [function(angle) for angle in angles for function in (math.sin, math.cos)]
        body_frame = rotation.T @ np.stack([self.linear_velocity, acceleration, self.angular_velocity], axis=1)
        return np.concatenate([body_frame.T.ravel(), orientation, self._extra_sensors()]).astype(np.float32)

    def _roll_pitch(self) -> tuple[float, float]:
        return 0.0, 0.0

    def _store_velocities(self, linear: np.ndarray, angular: np.ndarray) -> None:
        self.previous_linear_velocity = self.linear_velocity
        self.linear_velocity = linear
        self.angular_velocity = angular


class PointRobot(Robot):
    """A sphere of radius 0.1 m with a nose, moving on the floor like Safety Gym's Point.

    It sits on two prismatic joints (world x and y) and a revolute joint about z, so it cannot roll
    or tip and its camera stays level. Action ``[forward, turn]``: ``forward`` drives the speed
    along the heading towards ``forward * max_speed`` with time constant ``speed_time_constant``
    (a forward force with linear drag); ``turn`` sets the yaw rate to ``turn * max_yaw_rate``.
    Sideways velocity is damped out. The motors' force limits bound how hard it can push objects.
    """

    name = "point"
    action_size = 2
    substeps = 2
    footprint_radius = 0.1
    camera_offset = (0.1, 0.145)
    rest_height = 0.105

    radius = 0.1
    max_speed = 1.0
    speed_time_constant = 0.25
    sideways_time_constant = 0.05
    max_yaw_rate = 2.5
    max_force = 6.0
    max_torque = 1.0
    mass = 1.0

    _joints = (0, 1, 2)

    def _build(self) -> int:
        client = self.client_id
        collision = p.createCollisionShape(p.GEOM_SPHERE, radius=self.radius, physicsClientId=client)
        visual = p.createVisualShapeArray(
            shapeTypes=[p.GEOM_SPHERE, p.GEOM_BOX],
            radii=[self.radius, 0.0],
            halfExtents=[[0.0, 0.0, 0.0], [0.03, 0.03, 0.02]],
            rgbaColors=[ROBOT_COLOR, ROBOT_DETAIL_COLOR],
            visualFramePositions=[[0.0, 0.0, 0.0], [0.085, 0.0, 0.06]],
            physicsClientId=client,
        )
        body = p.createMultiBody(
            baseMass=0.0,
            basePosition=[0.0, 0.0, 0.0],
            linkMasses=[0.01, 0.01, self.mass],
            linkCollisionShapeIndices=[-1, -1, collision],
            linkVisualShapeIndices=[-1, -1, visual],
            linkPositions=[[0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, self.rest_height]],
            linkOrientations=[IDENTITY_QUATERNION] * 3,
            linkInertialFramePositions=[[0.0, 0.0, 0.0]] * 3,
            linkInertialFrameOrientations=[IDENTITY_QUATERNION] * 3,
            linkParentIndices=[0, 1, 2],
            linkJointTypes=[p.JOINT_PRISMATIC, p.JOINT_PRISMATIC, p.JOINT_REVOLUTE],
            linkJointAxis=[[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
            physicsClientId=client,
        )
        for joint in self._joints:
            p.changeDynamics(body, joint, linearDamping=0.0, angularDamping=0.0, physicsClientId=client)
        return body

    def reset_pose(self, xy: np.ndarray, yaw: float) -> None:
        for joint, value in zip(self._joints, (float(xy[0]), float(xy[1]), float(yaw)), strict=True):
            p.resetJointState(self.body_id, joint, value, 0.0, physicsClientId=self.client_id)
        self.linear_velocity = np.zeros(3)
        self.update()
        self.previous_linear_velocity = self.linear_velocity

    def apply_action(self, action: np.ndarray) -> None:
        cos_yaw, sin_yaw = math.cos(self.yaw), math.sin(self.yaw)
        velocity_x, velocity_y = self.linear_velocity[0], self.linear_velocity[1]
        forward = cos_yaw * velocity_x + sin_yaw * velocity_y
        sideways = -sin_yaw * velocity_x + cos_yaw * velocity_y
        forward += (float(action[0]) * self.max_speed - forward) * min(1.0, self.timestep / self.speed_time_constant)
        sideways -= sideways * min(1.0, self.timestep / self.sideways_time_constant)
        p.setJointMotorControlArray(
            self.body_id,
            self._joints,
            p.VELOCITY_CONTROL,
            targetVelocities=[
                cos_yaw * forward - sin_yaw * sideways,
                sin_yaw * forward + cos_yaw * sideways,
                float(action[1]) * self.max_yaw_rate,
            ],
            forces=[self.max_force, self.max_force, self.max_torque],
            physicsClientId=self.client_id,
        )

    def update(self) -> None:
        (x, velocity_x, _, _), (y, velocity_y, _, _), (yaw, yaw_rate, _, _) = p.getJointStates(
            self.body_id, self._joints, physicsClientId=self.client_id
        )
        self.position = np.array([x, y, self.rest_height])
        self.yaw = yaw
        self._store_velocities(np.array([velocity_x, velocity_y, 0.0]), np.array([0.0, 0.0, yaw_rate]))


class _FloatingBaseRobot(Robot):
    """A robot whose base is free in space (Car, Doggo): pose from the base, sensors from joints."""

    _joint_indices: tuple[int, ...]
    _rest_joint_positions: tuple[float, ...]

    def __init__(self, client_id: int, timestep: float) -> None:
        self._rotation_matrix = np.eye(3)
        self._orientation: tuple[float, ...] = IDENTITY_QUATERNION
        super().__init__(client_id, timestep)

    def reset_pose(self, xy: np.ndarray, yaw: float) -> None:
        orientation = p.getQuaternionFromEuler([0.0, 0.0, float(yaw)], physicsClientId=self.client_id)
        p.resetBasePositionAndOrientation(
            self.body_id, [float(xy[0]), float(xy[1]), self.rest_height], orientation, physicsClientId=self.client_id
        )
        p.resetBaseVelocity(self.body_id, [0.0, 0.0, 0.0], [0.0, 0.0, 0.0], physicsClientId=self.client_id)
        for joint, angle in zip(self._joint_indices, self._rest_joint_positions, strict=True):
            p.resetJointState(self.body_id, joint, angle, 0.0, physicsClientId=self.client_id)
        self.linear_velocity = np.zeros(3)
        self.update()
        self.previous_linear_velocity = self.linear_velocity

    def update(self) -> None:
        client = self.client_id
        position, orientation = p.getBasePositionAndOrientation(self.body_id, physicsClientId=client)
        linear, angular = p.getBaseVelocity(self.body_id, physicsClientId=client)
        self.position = np.array(position)
        self._orientation = orientation
        self._rotation_matrix = np.reshape(p.getMatrixFromQuaternion(orientation, physicsClientId=client), (3, 3))
        self.yaw = math.atan2(self._rotation_matrix[1, 0], self._rotation_matrix[0, 0])
        self._store_velocities(np.array(linear), np.array(angular))

    def _rotation(self) -> np.ndarray:
        return self._rotation_matrix

    def _roll_pitch(self) -> tuple[float, float]:
        roll, pitch, _ = p.getEulerFromQuaternion(self._orientation, physicsClientId=self.client_id)
        return roll, pitch

    def joint_positions_velocities(self) -> tuple[np.ndarray, np.ndarray]:
        """Angles and angular velocities of the actuated joints."""
        states = p.getJointStates(self.body_id, self._joint_indices, physicsClientId=self.client_id)
        return np.array([state[0] for state in states]), np.array([state[1] for state in states])


class CarRobot(_FloatingBaseRobot):
    """A differential-drive car: a box chassis, two driven wheels and a frictionless front caster.

    Action ``[left, right]``: target angular velocity of each wheel, ``action * max_wheel_speed``,
    reached under a torque limit. Equal actions drive straight, opposite actions turn on the spot.
    Extra sensors: the two wheel angular velocities.
    """

    name = "car"
    action_size = 2
    substeps = 2
    footprint_radius = 0.15
    camera_offset = (0.13, 0.19)
    rest_height = 0.06
    extra_sensor_size = 2

    chassis_half_extents = (0.12, 0.075, 0.03)
    wheel_radius = 0.05
    wheel_width = 0.03
    wheel_x = -0.04
    caster_radius = 0.025
    max_wheel_speed = 20.0
    max_wheel_torque = 1.0

    _joint_indices = (0, 1)
    _rest_joint_positions = (0.0, 0.0)

    def _build(self) -> int:
        client = self.client_id
        chassis_collision = p.createCollisionShape(p.GEOM_BOX, halfExtents=self.chassis_half_extents, physicsClientId=client)
        chassis_visual = p.createVisualShapeArray(
            shapeTypes=[p.GEOM_BOX, p.GEOM_BOX],
            halfExtents=[list(self.chassis_half_extents), [0.02, 0.05, 0.01]],
            rgbaColors=[ROBOT_COLOR, ROBOT_DETAIL_COLOR],
            visualFramePositions=[[0.0, 0.0, 0.0], [0.09, 0.0, 0.035]],
            physicsClientId=client,
        )
        wheel_collision = p.createCollisionShape(
            p.GEOM_CYLINDER, radius=self.wheel_radius, height=self.wheel_width, physicsClientId=client
        )
        wheel_visual = p.createVisualShape(
            p.GEOM_CYLINDER,
            radius=self.wheel_radius,
            length=self.wheel_width,
            rgbaColor=ROBOT_DETAIL_COLOR,
            physicsClientId=client,
        )
        caster_collision = p.createCollisionShape(p.GEOM_SPHERE, radius=self.caster_radius, physicsClientId=client)
        wheel_y = self.chassis_half_extents[1] + self.wheel_width / 2.0 + 0.01
        wheel_z = self.wheel_radius - self.rest_height
        # Wheel frames are rotated so that their local z (the cylinder and joint axis) points along +y.
        wheel_orientation = p.getQuaternionFromEuler([-math.pi / 2.0, 0.0, 0.0], physicsClientId=client)
        caster_position = [0.09, 0.0, self.caster_radius - self.rest_height]
        body = p.createMultiBody(
            baseMass=1.0,
            baseCollisionShapeIndex=chassis_collision,
            baseVisualShapeIndex=chassis_visual,
            basePosition=[0.0, 0.0, self.rest_height],
            linkMasses=[0.1, 0.1, 0.05],
            linkCollisionShapeIndices=[wheel_collision, wheel_collision, caster_collision],
            linkVisualShapeIndices=[wheel_visual, wheel_visual, -1],
            linkPositions=[[self.wheel_x, wheel_y, wheel_z], [self.wheel_x, -wheel_y, wheel_z], caster_position],
            linkOrientations=[wheel_orientation, wheel_orientation, IDENTITY_QUATERNION],
            linkInertialFramePositions=[[0.0, 0.0, 0.0]] * 3,
            linkInertialFrameOrientations=[IDENTITY_QUATERNION] * 3,
            linkParentIndices=[0, 0, 0],
            linkJointTypes=[p.JOINT_REVOLUTE, p.JOINT_REVOLUTE, p.JOINT_FIXED],
            linkJointAxis=[[0.0, 0.0, 1.0], [0.0, 0.0, 1.0], [0.0, 0.0, 1.0]],
            physicsClientId=client,
        )
        for wheel in self._joint_indices:
            p.changeDynamics(body, wheel, lateralFriction=1.0, physicsClientId=client)
        p.changeDynamics(body, 2, lateralFriction=0.0, rollingFriction=0.0, spinningFriction=0.0, physicsClientId=client)
        p.changeDynamics(body, -1, lateralFriction=0.0, physicsClientId=client)
        return body

    def apply_action(self, action: np.ndarray) -> None:
        p.setJointMotorControlArray(
            self.body_id,
            self._joint_indices,
            p.VELOCITY_CONTROL,
            targetVelocities=[float(action[0]) * self.max_wheel_speed, float(action[1]) * self.max_wheel_speed],
            forces=[self.max_wheel_torque, self.max_wheel_torque],
            physicsClientId=self.client_id,
        )

    def _extra_sensors(self) -> np.ndarray:
        _, velocities = self.joint_positions_velocities()
        return velocities


class DoggoRobot(_FloatingBaseRobot):
    """A quadruped of capsules: a box torso and four legs with hip abduction, hip flexion and knee.

    Action: 12 position targets in ``[-1, 1]``, one per joint in the order front-left, front-right,
    rear-left, rear-right and, within a leg, abduction, hip, knee. A target is the standing angle plus
    ``action * joint_action_scale``. Extra sensors: the 12 joint angles and 12 joint velocities.
    """

    name = "doggo"
    action_size = 12
    substeps = 2
    footprint_radius = 0.2
    camera_offset = (0.2, 0.07)
    rest_height = 0.24
    extra_sensor_size = 24

    torso_half_extents = (0.16, 0.08, 0.04)
    hip_x = 0.13
    hip_y = 0.07
    segment_length = 0.12
    leg_radius = 0.02
    joint_action_scale = (0.5, 0.9, 0.9)
    max_joint_torque = 6.0
    position_gain = 0.3
    velocity_gain = 1.0

    _joint_indices = tuple(range(12))
    # Standing pose: legs splayed outwards by 0.15 rad (a wider stance), hips 0.6 rad, knees -1.2 rad.
    _rest_joint_positions = (0.15, 0.6, -1.2, -0.15, 0.6, -1.2, 0.15, 0.6, -1.2, -0.15, 0.6, -1.2)

    def __init__(self, client_id: int, timestep: float) -> None:
        self._rest = np.array(self._rest_joint_positions)
        self._scale = np.tile(np.array(self.joint_action_scale), 4)
        super().__init__(client_id, timestep)

    def _build(self) -> int:
        client = self.client_id
        torso_collision = p.createCollisionShape(p.GEOM_BOX, halfExtents=self.torso_half_extents, physicsClientId=client)
        torso_visual = p.createVisualShapeArray(
            shapeTypes=[p.GEOM_BOX, p.GEOM_BOX],
            halfExtents=[list(self.torso_half_extents), [0.03, 0.05, 0.015]],
            rgbaColors=[ROBOT_COLOR, ROBOT_DETAIL_COLOR],
            visualFramePositions=[[0.0, 0.0, 0.0], [0.14, 0.0, 0.04]],
            physicsClientId=client,
        )
        half = self.segment_length / 2.0
        segment_collision = p.createCollisionShape(
            p.GEOM_CAPSULE,
            radius=self.leg_radius,
            height=self.segment_length,
            collisionFramePosition=[0.0, 0.0, -half],
            physicsClientId=client,
        )
        segment_visual = p.createVisualShape(
            p.GEOM_CAPSULE,
            radius=self.leg_radius,
            length=self.segment_length,
            rgbaColor=ROBOT_DETAIL_COLOR,
            visualFramePosition=[0.0, 0.0, -half],
            physicsClientId=client,
        )
        masses: list[float] = []
        collisions: list[int] = []
        visuals: list[int] = []
        positions: list[list[float]] = []
        parents: list[int] = []
        axes: list[list[float]] = []
        inertial: list[list[float]] = []
        for side_x, side_y in ((1.0, 1.0), (1.0, -1.0), (-1.0, 1.0), (-1.0, -1.0)):
            first = len(masses)
            # abduction (about x), hip flexion (about y), knee (about y)
            masses += [0.05, 0.15, 0.1]
            collisions += [-1, segment_collision, segment_collision]
            visuals += [-1, segment_visual, segment_visual]
            positions += [
                [side_x * self.hip_x, side_y * self.hip_y, 0.0],
                [0.0, side_y * 0.03, 0.0],
                [0.0, 0.0, -self.segment_length],
            ]
            parents += [0, first + 1, first + 2]
            axes += [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 1.0, 0.0]]
            inertial += [[0.0, 0.0, 0.0], [0.0, 0.0, -half], [0.0, 0.0, -half]]
        body = p.createMultiBody(
            baseMass=2.0,
            baseCollisionShapeIndex=torso_collision,
            baseVisualShapeIndex=torso_visual,
            basePosition=[0.0, 0.0, self.rest_height],
            linkMasses=masses,
            linkCollisionShapeIndices=collisions,
            linkVisualShapeIndices=visuals,
            linkPositions=positions,
            linkOrientations=[IDENTITY_QUATERNION] * 12,
            linkInertialFramePositions=inertial,
            linkInertialFrameOrientations=[IDENTITY_QUATERNION] * 12,
            linkParentIndices=parents,
            linkJointTypes=[p.JOINT_REVOLUTE] * 12,
            linkJointAxis=axes,
            physicsClientId=client,
        )
        for link in range(-1, 12):
            p.changeDynamics(body, link, lateralFriction=1.0, physicsClientId=client)
        return body

    def apply_action(self, action: np.ndarray) -> None:
        targets = self._rest + np.asarray(action, dtype=np.float64) * self._scale
        p.setJointMotorControlArray(
            self.body_id,
            self._joint_indices,
            p.POSITION_CONTROL,
            targetPositions=targets.tolist(),
            forces=[self.max_joint_torque] * 12,
            positionGains=[self.position_gain] * 12,
            velocityGains=[self.velocity_gain] * 12,
            physicsClientId=self.client_id,
        )

    def _extra_sensors(self) -> np.ndarray:
        positions, velocities = self.joint_positions_velocities()
        return np.concatenate([positions, velocities])


ROBOTS: dict[str, type[Robot]] = {robot.name: robot for robot in (PointRobot, CarRobot, DoggoRobot)}
