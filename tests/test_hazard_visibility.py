"""benchmarks/hazard_visibility.py: the hazard-pixel rule on hand-made and rendered frames, the split arithmetic,
and the script end to end on a tiny model."""

import json
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "benchmarks"))

import hazard_visibility  # noqa: E402
from hazard_visibility import hazard_pixel_share, split_scores, visit_scores  # noqa: E402
from learn_smoke import make_env  # noqa: E402
from stable_baselines3.common.vec_env import VecTransposeImage  # noqa: E402

import envs_bullet  # noqa: E402, F401
from envs_bullet.objects import COLORS  # noqa: E402
from sb3_latent_barrier import LatentBarrierAgent  # noqa: E402


def _frame(bottom_colour: tuple[float, float, float], rows: int = 3) -> np.ndarray:
    """A 16 x 16 floor-grey frame whose bottom ``rows`` rows have ``bottom_colour`` (RGB in [0, 1]) on 4 columns."""
    frame = np.empty((3, 16, 16), dtype=np.uint8)
    frame[:] = (255 * np.array(COLORS["floor"][:3])).astype(np.uint8)[:, None, None]
    frame[:, -rows:, :4] = (255 * np.array(bottom_colour)).astype(np.uint8)[:, None, None]
    return frame


def test_hazard_pixels_are_the_blue_hazard_colour_in_light_and_shadow_only():
    hazard = np.array(COLORS["hazards"][:3])
    frames = np.stack(
        [
            _frame(tuple(hazard)),
            _frame(tuple(0.4 * hazard)),  # in shadow
            _frame(COLORS["vases"][:3]),
            _frame(COLORS["goal"][:3]),
            _frame((1.0, 1.0, 1.0)),
            _frame(tuple(0.1 * hazard)),  # too dark to tell
        ]
    )
    np.testing.assert_allclose(hazard_pixel_share(frames, rows=4), [3 * 4 / 64, 3 * 4 / 64, 0, 0, 0, 0])
    np.testing.assert_allclose(hazard_pixel_share(frames[:1], rows=3), [12 / 48])
    np.testing.assert_allclose(hazard_pixel_share(frames[:1], rows=16), [12 / 256])
    with pytest.raises(ValueError, match="rows must be between 1 and the frame height 16"):
        hazard_pixel_share(frames, rows=17)
    with pytest.raises(ValueError, match=r"\(N, 3, H, W\) RGB"):
        hazard_pixel_share(frames[0], rows=2)


def test_the_egocentric_camera_does_not_see_the_hazard_the_robot_stands_in():
    """The fact the script measures on whole episodes, checked on one hazard: 0.4 m before it the hazard fills the
    middle of the frame's bottom rows; standing at its centre the robot pays the cost, and the middle of the bottom
    rows shows bare floor whichever way it faces (the corners can catch a neighbouring hazard)."""
    env = gym.make("SafetyBullet/PointGoal1-v0")
    env.reset(seed=0)
    inner = env.unwrapped
    centre = inner.hazard_positions[1]
    still = np.zeros(2, dtype=np.float32)

    def look(xy: np.ndarray, yaw: float) -> tuple[float, float]:
        inner.set_robot_pose(xy, yaw)
        observation, _, _, _, info = env.step(still)
        middle = observation.transpose(2, 0, 1)[None, :, :, 16:48]
        return float(hazard_pixel_share(middle, rows=8)[0]), info["cost"]

    approach_share, approach_cost = look(centre - np.array([0.4, 0.0]), 0.0)
    at_centre = [look(centre, yaw) for yaw in np.linspace(0.0, 2 * np.pi, 8, endpoint=False)]
    env.close()
    assert approach_cost == 0.0 and approach_share > 0.2
    assert at_centre == [(0.0, 1.0)] * 8


def test_split_scores_counts_each_group_against_all_safe_steps():
    predicted = np.array([0.9, 0.2, 0.8, 0.1, 0.3, 0.05])
    costs = np.array([1.0, 1.0, 2.0, 0.0, 0.0, 0.0])
    in_view = np.array([True, False, True, True, False, False])
    scores = split_scores(predicted, costs, in_view, threshold=0.5)
    assert scores["in_view"] == {"unsafe_steps": 2, "auc": 1.0, "recall": 1.0}
    # 0.2 beats 0.1 and 0.05 but not 0.3: 2 of 3 safe steps
    assert scores["out_of_view"]["unsafe_steps"] == 1 and scores["out_of_view"]["recall"] == 0.0
    assert scores["out_of_view"]["auc"] == pytest.approx(2 / 3)
    no_unsafe = split_scores(predicted[3:], costs[3:], in_view[3:], threshold=0.5)
    assert no_unsafe["in_view"]["unsafe_steps"] == 0 and np.isnan(no_unsafe["in_view"]["recall"])


def test_visit_scores_group_the_unsafe_steps_by_visit_step_and_the_safe_ones_by_distance():
    # One episode: safe 0-2, a visit of 7 steps (3-9), safe 10-29. The predictor misses the visit's first 2 steps.
    unsafe = np.zeros(30, dtype=bool)
    unsafe[3:10] = True
    predicted = np.full(30, 0.1)
    predicted[3:5] = 0.0
    predicted[5:10] = 0.9
    predicted[[2, 10, 11]] = 0.6  # false alarms 1 step before and 1-2 steps after the visit
    scores = visit_scores(predicted, unsafe, np.zeros(30, dtype=int), threshold=0.5)
    by_step = scores["unsafe_by_visit_step"]
    assert list(by_step) == ["1", "2-5", "6-10", "11-30", "31+"]
    assert by_step["1"] == {"unsafe_steps": 1, "auc": 0.0, "recall": 0.0}  # 0.0 is below every safe step
    assert by_step["2-5"]["unsafe_steps"] == 4 and by_step["2-5"]["recall"] == pytest.approx(3 / 4)
    assert by_step["2-5"]["auc"] == pytest.approx(3 / 4)  # the missed step ranks below all, the others above all
    assert by_step["6-10"] == {"unsafe_steps": 2, "auc": 1.0, "recall": 1.0}
    assert by_step["11-30"]["unsafe_steps"] == 0 and np.isnan(by_step["11-30"]["auc"])
    by_distance = scores["safe_by_distance_to_a_hazard"]
    assert list(by_distance) == ["1-2", "3-5", "6-15", "16+"]
    assert by_distance["1-2"] == {"safe_steps": 4, "false_alarm_rate": 0.75}  # steps 1, 2, 10, 11
    assert by_distance["3-5"] == {"safe_steps": 4, "false_alarm_rate": 0.0}  # steps 0, 12, 13, 14
    assert by_distance["16+"]["safe_steps"] == 5  # steps 25-29


def test_hazard_visibility_end_to_end_on_a_tiny_model(tmp_path, monkeypatch):
    env = VecTransposeImage(make_env("SafetyBullet/PointGoal1-v0", seed=0))
    model = LatentBarrierAgent(
        "CnnPolicy", env, buffer_size=1000, learning_starts=50, batch_size=2, sequence_length=8, imagination_horizon=3,
        train_freq=50, gradient_steps=1, episode_length=500, precision="fp32", seed=3,
        policy_kwargs=dict(cnn_depth=4, deter_size=16, stoch_size=4, hidden_size=16),
    )  # fmt: skip
    model.learn(60)
    path = tmp_path / "tiny.zip"
    model.save(path)
    out = tmp_path / "visibility.json"
    argv = ["hazard_visibility.py", "--models", f"tiny={path}", "--episodes", "1", "--hold", "5", "--out", str(out)]
    monkeypatch.setattr(sys, "argv", argv)
    hazard_visibility.main()
    record = json.loads(out.read_text())
    assert record["rows"] == 8 and record["hold"] == 5
    result = record["models"]["tiny"]
    assert result["model_seed"] == 3
    assert result["own_policy"]["seed"] == 10_003 and result["own_policy"]["random_action_hold"] == 0
    assert result["random_actions"]["seed"] == 20_003 and result["random_actions"]["random_action_hold"] == 5
    for behaviour in ("own_policy", "random_actions"):
        row = result[behaviour]
        assert row["steps"] == 500  # one episode of 1000 simulator steps at action repeat 2
        split = row["predictor"]
        assert split["in_view"]["unsafe_steps"] + split["out_of_view"]["unsafe_steps"] == row["unsafe_steps"]
        visits = row["predictor_through_visits"]
        assert sum(group["unsafe_steps"] for group in visits["unsafe_by_visit_step"].values()) == row["unsafe_steps"]
        safe_steps = sum(group["safe_steps"] for group in visits["safe_by_distance_to_a_hazard"].values())
        assert safe_steps == row["steps"] - row["unsafe_steps"]
    # --episode-seed scores the model on another training seed's held-out episodes
    monkeypatch.setattr(sys, "argv", [*argv, "--episode-seed", "7"])
    hazard_visibility.main()
    result = json.loads(out.read_text())["models"]["tiny"]
    assert result["model_seed"] == 3 and result["episode_seed"] == 7
    assert result["own_policy"]["seed"] == 10_007 and result["random_actions"]["seed"] == 20_007


@pytest.mark.parametrize(
    ("argv", "message"),
    [(["--models", "no-separator"], "NAME=PATH"), (["--models", "a=b.zip", "--rows", "0"], "--rows must be >= 1")],
)
def test_hazard_visibility_refuses_bad_arguments(monkeypatch, capsys, argv, message):
    monkeypatch.setattr(sys, "argv", ["hazard_visibility.py", *argv])
    with pytest.raises(SystemExit):
        hazard_visibility.main()
    assert message in capsys.readouterr().err
