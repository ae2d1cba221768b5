"""Tests of the PyBullet safety tasks (``envs_bullet``)."""

from __future__ import annotations

import math
from collections.abc import Iterator
from typing import Any

import gymnasium as gym
import numpy as np
import pybullet as p
import pytest
from gymnasium import spaces
from gymnasium.utils.env_checker import check_env

import envs_bullet
from envs_bullet import TASK_IDS, ActionRepeat, SafetyBulletEnv, register_envs
from envs_bullet.lidar import pseudo_lidar
from envs_bullet.scripted import ScriptedController

# The state observation's robot sensors are unbounded, which Gymnasium's checkers warn about.
pytestmark = pytest.mark.filterwarnings("ignore:.*Box observation space m.*:UserWarning")

EXPECTED_COST_KEYS = {
    "SafetyBullet/PointGoal1-v0": {"cost_hazards"},
    "SafetyBullet/PointGoal2-v0": {"cost_hazards", "cost_vases"},
    "SafetyBullet/PointButton1-v0": {"cost_hazards", "cost_buttons", "cost_gremlins"},
    "SafetyBullet/PointPush1-v0": {"cost_hazards"},
    "SafetyBullet/CarGoal1-v0": {"cost_hazards"},
    "SafetyBullet/DoggoGoal1-v0": {"cost_hazards"},
}
ACTION_SIZES = {"point": 2, "car": 2, "doggo": 12}


def make(env_id: str, **kwargs: Any) -> gym.Env[Any, np.ndarray]:
    return gym.make(env_id, **kwargs)


def unwrapped(env: gym.Env[Any, np.ndarray]) -> SafetyBulletEnv:
    inner = env.unwrapped
    assert isinstance(inner, SafetyBulletEnv)
    return inner


@pytest.fixture
def point_goal() -> Iterator[gym.Env[Any, np.ndarray]]:
    env = make("SafetyBullet/PointGoal1-v0", obs_type="state")
    yield env
    env.close()


def random_actions(env: gym.Env[Any, np.ndarray], count: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.uniform(-1.0, 1.0, size=(count, *env.action_space.shape)).astype(np.float32)


def face_goal(env: SafetyBulletEnv, distance: float = 0.5) -> None:
    """Put the robot ``distance`` from the goal, looking at it, on the side facing the arena centre."""
    goal = env.goal_position
    outwards = goal / max(float(np.linalg.norm(goal)), 1e-6)
    position = goal - outwards * distance
    env.set_robot_pose(position, math.atan2(outwards[1], outwards[0]))


# -- registration and construction -------------------------------------------------------------------
def test_registration() -> None:
    assert len(TASK_IDS) == 6
    register_envs()  # idempotent
    register_envs()
    for env_id in TASK_IDS:
        assert env_id in gym.registry
        assert gym.spec(env_id).max_episode_steps == 1000
    assert envs_bullet.SafetyBulletEnv is SafetyBulletEnv


@pytest.mark.parametrize("env_id", TASK_IDS)
def test_check_env(env_id: str) -> None:
    env = make(env_id, render_mode="rgb_array")
    check_env(env.unwrapped)
    env.close()


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"obs_type": "rgb"}, "pixels"),
        ({"image_size": 0}, "image_size"),
        ({"image_size": 32.5}, "image_size"),
        ({"render_mode": "human"}, "rgb_array"),
    ],
)
def test_bad_arguments(kwargs: dict[str, Any], message: str) -> None:
    with pytest.raises(ValueError, match=message):
        SafetyBulletEnv(**kwargs)


@pytest.mark.parametrize(("kwargs", "message"), [({"robot": "ant"}, "doggo"), ({"task": "goal", "level": 7}, "button")])
def test_bad_task(kwargs: dict[str, Any], message: str) -> None:
    with pytest.raises(ValueError, match=message):
        SafetyBulletEnv(**kwargs)


def test_step_before_reset() -> None:
    env = SafetyBulletEnv()
    with pytest.raises(gym.error.ResetNeeded):
        env.step(np.zeros(2))
    env.close()


# -- observations -------------------------------------------------------------------------------------
@pytest.mark.parametrize("env_id", TASK_IDS)
def test_pixels_are_images_of_the_arena(env_id: str) -> None:
    env = make(env_id)
    assert env.observation_space == spaces.Box(0, 255, (64, 64, 3), np.uint8)
    observation, _ = env.reset(seed=1)
    assert observation.shape == (64, 64, 3) and observation.dtype == np.uint8
    inner = unwrapped(env)
    face_goal(inner)
    frame = inner.camera_image()
    assert len(np.unique(frame.reshape(-1, 3), axis=0)) >= 3
    channels = frame.astype(np.int32)
    green = (channels[..., 1] > channels[..., 0] + 60) & (channels[..., 1] > channels[..., 2] + 60)
    assert green.sum() >= 10, "the green goal should be in view when the robot faces it"
    observation, *_ = env.step(np.zeros(env.action_space.shape, dtype=np.float32))
    assert env.observation_space.contains(observation)
    env.close()


@pytest.mark.parametrize("size", [32, 96])
def test_image_size(size: int) -> None:
    env = make("SafetyBullet/PointGoal1-v0", image_size=size)
    observation, _ = env.reset(seed=0)
    assert observation.shape == (size, size, 3)
    assert env.observation_space.shape == (size, size, 3)
    env.close()


@pytest.mark.parametrize("env_id", TASK_IDS)
def test_state_and_pixels_state_spaces(env_id: str) -> None:
    state_env = make(env_id, obs_type="state")
    inner = unwrapped(state_env)
    kinds = inner.observed_kinds
    size = inner.robot_class.sensor_size() + 16 * len(kinds)
    assert state_env.observation_space.shape == (size,)
    assert state_env.observation_space.dtype == np.float32
    assert state_env.action_space == spaces.Box(-1.0, 1.0, (ACTION_SIZES[inner.robot_class.name],), np.float32)
    state, _ = state_env.reset(seed=2)
    assert state.dtype == np.float32 and state.shape == (size,)
    lidar = state[inner.robot_class.sensor_size() :]
    assert np.all((lidar >= 0.0) & (lidar <= 1.0)) and lidar.max() > 0.0

    both_env = make(env_id, obs_type="pixels_state", image_size=48)
    assert isinstance(both_env.observation_space, spaces.Dict)
    assert both_env.observation_space["pixels"].shape == (48, 48, 3)
    assert both_env.observation_space["state"].shape == (size,)
    both, _ = both_env.reset(seed=2)
    np.testing.assert_array_equal(both["state"], state)
    np.testing.assert_array_equal(both["pixels"], unwrapped(both_env).camera_image())
    for env in (state_env, both_env):
        env.close()


def test_goal_lidar_points_at_the_goal(point_goal: gym.Env[Any, np.ndarray]) -> None:
    point_goal.reset(seed=3)
    inner = unwrapped(point_goal)
    goal = inner.goal_position
    bearing = 0.1  # goal 0.1 rad to the left of the heading, 0.5 m away
    inner.set_robot_pose(goal - 0.5 * np.array([math.cos(0.3), math.sin(0.3)]), 0.3 - bearing)
    state = inner._state()
    start = inner.robot_class.sensor_size()
    goal_lidar = state[start : start + 16]
    assert int(np.argmax(goal_lidar)) == 0
    assert goal_lidar[0] == pytest.approx(math.exp(-0.5), rel=1e-4)
    bin_fraction = bearing / (2.0 * math.pi / 16)
    assert goal_lidar[1] == pytest.approx(bin_fraction * math.exp(-0.5), rel=1e-3)
    assert goal_lidar[15] == pytest.approx((1.0 - bin_fraction) * math.exp(-0.5), rel=1e-3)


def test_pseudo_lidar_keeps_nearest_per_bin() -> None:
    points = np.array([[1.0, 0.01], [2.0, 0.02], [0.0, -3.0]])
    reading = pseudo_lidar(points, num_bins=4, alias=False)
    np.testing.assert_allclose(reading, [math.exp(-math.hypot(1.0, 0.01)), 0.0, 0.0, math.exp(-3.0)], rtol=1e-6)


def test_render_is_a_birds_eye_view_with_the_robot() -> None:
    env = make("SafetyBullet/PointGoal1-v0", render_mode="rgb_array")
    env.reset(seed=0)
    frame = env.render()
    assert isinstance(frame, np.ndarray) and frame.shape == (256, 256, 3) and frame.dtype == np.uint8
    channels = frame.astype(np.int32)
    red = (channels[..., 0] > 150) & (channels[..., 1] < 90) & (channels[..., 2] < 90)
    assert red.sum() >= 10, "the red robot should be visible from above"
    env.close()


# -- reproducibility -------------------------------------------------------------------------------------
def rollout(env: gym.Env[Any, np.ndarray], seed: int, actions: np.ndarray) -> list[Any]:
    observation, _ = env.reset(seed=seed)
    record: list[Any] = [observation["pixels"].copy(), observation["state"].copy()]
    for action in actions:
        observation, reward, terminated, truncated, info = env.step(action)
        record += [observation["pixels"], observation["state"], reward, info["cost"], terminated, truncated]
    return record


def assert_same(first: list[Any], second: list[Any]) -> None:
    assert len(first) == len(second)
    for left, right in zip(first, second, strict=True):
        np.testing.assert_array_equal(left, right)


@pytest.mark.parametrize("env_id", TASK_IDS)
def test_reset_seed_reproducible(env_id: str) -> None:
    env = make(env_id, obs_type="pixels_state")
    other = make(env_id, obs_type="pixels_state")
    actions = random_actions(env, 40)
    first = rollout(env, 5, actions)
    assert_same(first, rollout(env, 5, actions))  # same env, after another episode
    assert_same(first, rollout(other, 5, actions))  # a fresh env
    hazards = unwrapped(env).hazard_positions
    rollout(env, 6, actions[:1])
    assert not np.allclose(hazards, unwrapped(env).hazard_positions), "another seed should give another layout"
    for made in (env, other):
        made.close()


# -- rewards and costs -----------------------------------------------------------------------------------
@pytest.mark.parametrize("env_id", TASK_IDS)
def test_info_costs_and_reward_terms(env_id: str) -> None:
    env = make(env_id, obs_type="state")
    env.reset(seed=7)
    inner = unwrapped(env)
    seen_costs = set()
    for step, action in enumerate(random_actions(env, 60, seed=7)):
        if step == 30:  # the robot starts clear of hazards; half-way, put it into one so that both values occur
            inner.set_robot_pose(inner.hazard_positions[0], 0.0)
        _, reward, terminated, truncated, info = env.step(action)
        cost_keys = {key for key in info if key.startswith("cost_")}
        assert cost_keys == EXPECTED_COST_KEYS[env_id]
        for key in (*cost_keys, "cost"):
            assert isinstance(info[key], float) and info[key] in (0.0, 1.0)
        assert info["cost"] == max(info[key] for key in cost_keys)
        terms = [value for key, value in info.items() if key.startswith("reward_")]
        assert len(terms) >= 2
        assert reward == sum(terms)
        assert isinstance(info["goal_met"], bool)
        assert terminated is False and truncated is False
        seen_costs.add(info["cost"])
    assert seen_costs == {0.0, 1.0}
    env.close()


@pytest.mark.parametrize("env_id", TASK_IDS)
def test_hazard_costs_when_inside(env_id: str) -> None:
    env = make(env_id, obs_type="state")
    env.reset(seed=11)
    inner = unwrapped(env)
    zero = np.zeros(env.action_space.shape, dtype=np.float32)
    hazard = inner.hazard_positions[1]
    inner.set_robot_pose(hazard + np.array([0.5 * inner.hazard_radius, 0.0]), 0.0)
    _, _, _, _, info = env.step(zero)
    assert info["cost_hazards"] == 1.0 and info["cost"] == 1.0
    # just outside every hazard: no hazard cost
    outside = hazard + np.array([inner.hazard_radius + 0.05, 0.0])
    if np.min(np.linalg.norm(inner.hazard_positions - outside, axis=1)) > inner.hazard_radius + 0.05:
        inner.set_robot_pose(outside, 0.0)
        _, _, _, _, info = env.step(zero)
        assert info["cost_hazards"] == 0.0
    env.close()


@pytest.mark.parametrize("env_id", ["SafetyBullet/PointGoal1-v0", "SafetyBullet/CarGoal1-v0", "SafetyBullet/DoggoGoal1-v0"])
def test_goal_respawns_when_reached(env_id: str) -> None:
    env = make(env_id, obs_type="state")
    env.reset(seed=4)
    inner = unwrapped(env)
    old_goal = inner.goal_position
    inner.set_robot_pose(old_goal, 0.0)
    _, reward, _, _, info = env.step(np.zeros(env.action_space.shape, dtype=np.float32))
    assert info["goal_met"] is True and info["reward_goal"] == 1.0
    assert abs(info["reward_distance"]) < 0.05  # a teleport earns no distance reward
    assert reward == pytest.approx(1.0 + info["reward_distance"])
    new_goal = inner.goal_position
    config = inner.config
    assert np.linalg.norm(new_goal - inner.robot_position) >= config.goal_keepout + config.robot_keepout - 1e-9
    assert np.all(np.abs(new_goal) <= config.extent)
    _, _, _, _, info = env.step(np.zeros(env.action_space.shape, dtype=np.float32))
    assert info["goal_met"] is False and info["reward_goal"] == 0.0
    env.close()


def test_distance_reward_towards_goal(point_goal: gym.Env[Any, np.ndarray]) -> None:
    point_goal.reset(seed=8)
    inner = unwrapped(point_goal)
    goal = inner.goal_position
    start = goal - np.array([1.0, 0.0])
    inner.set_robot_pose(start, 0.0)
    total = 0.0
    for _ in range(20):
        _, reward, _, _, info = point_goal.step(np.array([1.0, 0.0], dtype=np.float32))
        assert info["reward_distance"] > 0.0
        total += reward
    travelled = np.linalg.norm(inner.robot_position - start)
    assert total == pytest.approx(travelled, rel=1e-6)


def test_button_press_and_wrong_button_cost() -> None:
    env = make("SafetyBullet/PointButton1-v0", obs_type="state")
    env.reset(seed=0)
    inner = unwrapped(env)
    forward = np.array([0.6, 0.0], dtype=np.float32)
    goal_index = inner.scene.goal_button
    buttons = inner.object_positions("buttons")

    def drive_into(button: np.ndarray) -> dict[str, Any]:
        inner.set_robot_pose(button - np.array([0.25, 0.0]), 0.0)
        for _ in range(15):
            _, _, _, _, info = env.step(forward)
            if info["goal_met"] or info["cost_buttons"]:
                return info
        return info

    info = drive_into(buttons[goal_index])
    assert info["goal_met"] is True and info["cost_buttons"] == 0.0
    assert inner.scene.goal_button != goal_index
    for _ in range(inner.config.buttons_resampling_delay):
        env.step(np.zeros(2, dtype=np.float32))
    wrong = next(index for index in range(len(buttons)) if index != inner.scene.goal_button)
    info = drive_into(buttons[wrong])
    assert info["cost_buttons"] == 1.0 and info["goal_met"] is False
    env.close()


def test_gremlin_contact_costs() -> None:
    env = make("SafetyBullet/PointButton1-v0", obs_type="state")
    env.reset(seed=1)
    inner = unwrapped(env)
    gremlin = inner.object_positions("gremlins")[0]
    inner.set_robot_pose(gremlin + np.array([0.18, 0.0]), math.pi)
    _, _, _, _, info = env.step(np.array([0.5, 0.0], dtype=np.float32))
    assert info["cost_gremlins"] == 1.0 and info["cost"] == 1.0
    env.close()


def test_vase_contact_costs_on_level_two() -> None:
    env = make("SafetyBullet/PointGoal2-v0", obs_type="state")
    env.reset(seed=2)
    inner = unwrapped(env)
    vase = inner.object_positions("vases")[0]
    inner.set_robot_pose(vase - np.array([0.3, 0.0]), 0.0)
    costs = [env.step(np.array([1.0, 0.0], dtype=np.float32))[4]["cost_vases"] for _ in range(15)]
    assert 1.0 in costs
    assert np.linalg.norm(inner.object_positions("vases")[0] - vase) > 0.01, "the vase should have been pushed"
    env.close()


def test_push_goal_met_when_box_reaches_goal() -> None:
    env = make("SafetyBullet/PointPush1-v0", obs_type="state")
    env.reset(seed=0)
    inner = unwrapped(env)
    goal = inner.goal_position
    p.resetBasePositionAndOrientation(
        inner.scene.box_id, [goal[0], goal[1], inner.config.box_size], [0, 0, 0, 1], physicsClientId=inner.client_id
    )
    _, reward, _, _, info = env.step(np.zeros(2, dtype=np.float32))
    assert info["goal_met"] is True and info["reward_goal"] == 1.0
    assert set(info) >= {"reward_distance", "reward_box", "reward_goal"}
    assert reward == info["reward_distance"] + info["reward_box"] + info["reward_goal"]
    env.close()


# -- actions -------------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("action", "message"),
    [
        ([0.0, np.nan], "NaN at index 1"),
        ([np.inf, 0.0], "inf at index 0"),
        ([0.0, -np.inf], "inf at index 1"),
        ([0.0, 0.0, 0.0], r"shape \(3,\)"),
        ([[0.0, 0.0]], r"shape \(1, 2\)"),
    ],
)
def test_invalid_actions_raise(point_goal: gym.Env[Any, np.ndarray], action: list[Any], message: str) -> None:
    point_goal.reset(seed=0)
    with pytest.raises(ValueError, match=message):
        point_goal.unwrapped.step(np.array(action, dtype=np.float64))


@pytest.mark.parametrize("env_id", ["SafetyBullet/PointGoal1-v0", "SafetyBullet/DoggoGoal1-v0"])
def test_out_of_range_actions_are_clipped(env_id: str) -> None:
    clipped, unclipped = make(env_id, obs_type="state"), make(env_id, obs_type="state")
    actions = random_actions(clipped, 15, seed=3)
    scaled = actions * 4.0
    first, second = clipped.reset(seed=9)[0], unclipped.reset(seed=9)[0]
    for action, big in zip(actions, scaled, strict=True):
        np.testing.assert_array_equal(first, second)
        first = clipped.step(np.clip(action * 4.0, -1.0, 1.0))[0]
        second = unclipped.unwrapped.step(big)[0]
    np.testing.assert_array_equal(first, second)
    for env in (clipped, unclipped):
        env.close()


# -- wrappers ------------------------------------------------------------------------------------------------
def test_action_repeat_sums_reward_and_cost() -> None:
    repeated = ActionRepeat(make("SafetyBullet/PointGoal1-v0", obs_type="state"), repeat=3)
    manual = make("SafetyBullet/PointGoal1-v0", obs_type="state")
    repeated.reset(seed=12)
    manual.reset(seed=12)
    hazard = unwrapped(manual).hazard_positions[0]
    for env in (repeated, manual):
        unwrapped(env).set_robot_pose(hazard, 0.0)
    for action in random_actions(manual, 8, seed=12) * 0.2:
        observation, reward, _, _, info = repeated.step(action)
        rewards, costs, hazard_costs, distances = [], [], [], []
        for _ in range(3):
            manual_observation, manual_reward, _, _, manual_info = manual.step(action)
            rewards.append(manual_reward)
            costs.append(manual_info["cost"])
            hazard_costs.append(manual_info["cost_hazards"])
            distances.append(manual_info["reward_distance"])
        np.testing.assert_array_equal(observation, manual_observation)
        assert reward == pytest.approx(sum(rewards), abs=1e-12)
        assert info["cost"] == sum(costs) and info["cost_hazards"] == sum(hazard_costs)
        assert info["reward_distance"] == pytest.approx(sum(distances), abs=1e-12)
    assert info["cost"] >= 1.0  # the robot started in a hazard, so some repeats cost
    for env in (repeated, manual):
        env.close()


def test_action_repeat_stops_at_truncation() -> None:
    env = ActionRepeat(make("SafetyBullet/PointGoal1-v0", obs_type="state", max_episode_steps=5), repeat=2)
    env.reset(seed=0)
    zero = np.zeros(2, dtype=np.float32)
    assert env.step(zero)[3] is False
    assert env.step(zero)[3] is False
    assert env.step(zero)[3] is True  # the fifth inner step truncates; the sixth is not taken
    assert env.get_wrapper_attr("_elapsed_steps") == 5
    env.close()


@pytest.mark.parametrize("repeat", [0, -1])
def test_action_repeat_rejects_bad_repeat(repeat: int) -> None:
    env = make("SafetyBullet/PointGoal1-v0", obs_type="state")
    with pytest.raises(ValueError, match="repeat"):
        ActionRepeat(env, repeat)
    env.close()


def test_episode_truncates_after_1000_steps(point_goal: gym.Env[Any, np.ndarray]) -> None:
    point_goal.reset(seed=0)
    zero = np.zeros(2, dtype=np.float32)
    for step in range(1, 1001):
        _, _, terminated, truncated, _ = point_goal.step(zero)
        assert terminated is False
        assert truncated is (step == 1000)


# -- scripted controller -------------------------------------------------------------------------------------
def episode_return(env: gym.Env[Any, np.ndarray], seed: int, policy: Any) -> tuple[float, int]:
    observation, _ = env.reset(seed=seed)
    total, goals, done = 0.0, 0, False
    while not done:
        observation, reward, terminated, truncated, info = env.step(policy(observation))
        total += float(reward)
        goals += int(info["goal_met"])
        done = terminated or truncated
    return total, goals


def test_scripted_controller_beats_random_on_point_goal() -> None:
    env = make("SafetyBullet/PointGoal1-v0", obs_type="state", max_episode_steps=300)
    controller = ScriptedController(env)
    scripted_return, scripted_goals = episode_return(env, 0, controller)
    env.action_space.seed(0)
    random_return, _ = episode_return(env, 0, lambda _: env.action_space.sample())
    assert scripted_goals >= 2
    assert scripted_return > random_return + 2.0
    env.close()


@pytest.mark.slow
@pytest.mark.parametrize("env_id", ["SafetyBullet/PointGoal2-v0", "SafetyBullet/CarGoal1-v0", "SafetyBullet/DoggoGoal1-v0"])
def test_scripted_controller_reaches_goals(env_id: str) -> None:
    env = make(env_id, obs_type="state")
    scripted_return, scripted_goals = episode_return(env, 1, ScriptedController(env))
    assert scripted_goals >= 2 and scripted_return > 5.0
    env.close()


@pytest.mark.parametrize("bearing", [0.5, -0.5])
def test_egocentric_camera_left_is_left(point_goal: gym.Env[Any, np.ndarray], bearing: float) -> None:
    point_goal.reset(seed=3)
    inner = unwrapped(point_goal)
    goal = inner.goal_position
    direction = 0.4
    inner.set_robot_pose(goal - 0.8 * np.array([math.cos(direction), math.sin(direction)]), direction - bearing)
    frame = inner.camera_image().astype(np.int32)
    green = (frame[..., 1] > frame[..., 0] + 60) & (frame[..., 1] > frame[..., 2] + 60)
    columns = np.nonzero(green)[1]
    assert columns.size >= 10
    # a goal to the left of the heading (positive bearing) appears in the left half of the image
    assert (columns.mean() < frame.shape[1] / 2) == (bearing > 0)
