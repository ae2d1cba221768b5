"""Episode videos, their frames, and the reconstruction image logged at every evaluation."""

import sys
from pathlib import Path
from typing import Any, ClassVar

import cv2
import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces
from stable_baselines3.common.logger import HumanOutputFormat, Image, KVWriter, Logger
from stable_baselines3.common.vec_env import DummyVecEnv, VecTransposeImage

from envs_bullet.wrappers import ActionRepeat
from sb3_latent_barrier import LatentBarrierAgent
from sb3_latent_barrier.video import (
    TEXT_BAND_HEIGHT,
    ReconstructionEvalCallback,
    VideoRecorderCallback,
    compose_frame,
    reconstruction_image,
    write_episode_video,
)

TINY_NET = dict(cnn_depth=4, deter_size=16, stoch_size=4, hidden_size=16)
TINY = dict(
    buffer_size=500,
    learning_starts=10,
    batch_size=2,
    sequence_length=4,
    imagination_horizon=2,
    train_freq=10,
    gradient_steps=1,
    policy_kwargs=TINY_NET,
    precision="fp32",
)


class RenderedDotEnv(gym.Env):
    """A dot moved by 2-D actions, seen in a 64x64 image; costly in the lower third; renders a view from above."""

    metadata: ClassVar[dict] = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, episode_length: int = 12, render_mode: str | None = "rgb_array", obs_type: str = "pixels"):
        self.episode_length = episode_length
        self.render_mode = render_mode
        self.obs_type = obs_type
        pixels = spaces.Box(0, 255, (64, 64, 3), np.uint8)
        self.observation_space = pixels if obs_type == "pixels" else spaces.Box(-1.0, 1.0, (2,), np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, (2,), np.float32)

    def _image(self, size: int) -> np.ndarray:
        image = np.full((size, size, 3), 40, np.uint8)
        image[2 * size // 3 :, :, 2] = 160
        row, col = ((self.position + 1.0) / 2.0 * (size - 6)).astype(int)
        image[row : row + 6, col : col + 6] = 255
        return image

    def _observation(self) -> np.ndarray:
        return self._image(64) if self.obs_type == "pixels" else self.position.astype(np.float32)

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        self.position = self.np_random.uniform(-0.5, 0.5, size=2)
        self.steps = 0
        return self._observation(), {}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        self.position = np.clip(self.position + 0.2 * np.asarray(action), -1.0, 1.0)
        self.steps += 1
        cost = float(self.position[0] > 1.0 / 3.0)
        return self._observation(), float(action[1]), False, self.steps >= self.episode_length, {"cost": cost}

    def render(self) -> np.ndarray | None:
        return self._image(96) if self.render_mode == "rgb_array" else None


class ImageCapture(KVWriter):
    """Keeps every ``Image`` the logger writes, with its key and step."""

    def __init__(self) -> None:
        self.images: list[tuple[str, Image, int]] = []

    def write(self, key_values: dict[str, Any], key_excluded: dict[str, tuple[str, ...]], step: int = 0) -> None:
        self.images.extend((key, value, step) for key, value in key_values.items() if isinstance(value, Image))


def tiny_model(env: gym.Env | DummyVecEnv, **kwargs: Any) -> LatentBarrierAgent:
    return LatentBarrierAgent("CnnPolicy", env, seed=0, **{**TINY, **kwargs})


def read_video(path: Path) -> list[np.ndarray]:
    capture = cv2.VideoCapture(str(path))
    assert capture.isOpened(), f"OpenCV cannot open {path}"
    frames = []
    while True:
        ok, frame = capture.read()
        if not ok:
            break
        frames.append(frame)
    capture.release()
    return frames


def test_mp4_of_a_safety_bullet_task_has_the_frames_and_size(tmp_path: Path) -> None:
    env = ActionRepeat(gym.make("SafetyBullet/PointGoal1-v0", render_mode="rgb_array"), 2)
    model = tiny_model(env)
    path = tmp_path / "episode.mp4"
    n_frames = write_episode_video(model, env, path, n_steps=6, fps=10, seed=0, panel_size=128)
    env.close()
    frames = read_video(path)
    assert n_frames == 6
    assert len(frames) == 6
    assert all(frame.shape == (TEXT_BAND_HEIGHT + 128, 3 * 128, 3) for frame in frames)


def test_gif_stops_at_the_end_of_the_episode(tmp_path: Path) -> None:
    pillow = pytest.importorskip("PIL.Image")
    env = RenderedDotEnv(episode_length=5)
    path = tmp_path / "episode.gif"
    n_frames = write_episode_video(tiny_model(env), env, path, n_steps=50, fps=5, seed=1, panel_size=64)
    assert n_frames == 5
    with pillow.open(path) as gif:
        assert gif.n_frames == 5
        assert gif.size == (3 * 64, TEXT_BAND_HEIGHT + 64)


def test_video_from_a_vec_env(tmp_path: Path) -> None:
    env = DummyVecEnv([lambda: RenderedDotEnv(episode_length=30)])
    path = tmp_path / "nested" / "episode.mp4"
    assert write_episode_video(tiny_model(env), env, path, n_steps=4, panel_size=64) == 4
    assert len(read_video(path)) == 4


def _band_has(frame: np.ndarray, channel: int) -> bool:
    """Whether the text band holds pixels dominated by ``channel`` (0 red, 1 green)."""
    band = frame[:TEXT_BAND_HEIGHT].astype(int)
    other = [index for index in range(3) if index != channel]
    return bool(np.any((band[..., channel] > 150) & (band[..., other].max(axis=-1) < 120)))


def test_frame_shows_the_three_views_and_colours_the_barrier_sign() -> None:
    rng = np.random.default_rng(0)
    camera = rng.integers(0, 256, (64, 64, 3), dtype=np.uint8)
    reconstruction = rng.integers(0, 256, (3, 64, 64), dtype=np.uint8)  # channel-first is accepted too
    birds_eye = rng.integers(0, 256, (96, 96, 3), dtype=np.uint8)
    safe = compose_frame(camera, reconstruction, birds_eye, barrier_value=0.5, cost=0.0, panel_size=128)
    unsafe = compose_frame(camera, reconstruction, birds_eye, barrier_value=-0.5, cost=1.0, panel_size=128)
    assert safe.shape == (TEXT_BAND_HEIGHT + 128, 384, 3) and safe.dtype == np.uint8
    views = safe[TEXT_BAND_HEIGHT : TEXT_BAND_HEIGHT + 96]  # above the label tabs
    expected = [
        cv2.resize(camera, (128, 128), interpolation=cv2.INTER_NEAREST),
        cv2.resize(reconstruction.transpose(1, 2, 0), (128, 128), interpolation=cv2.INTER_NEAREST),
        cv2.resize(birds_eye, (128, 128), interpolation=cv2.INTER_NEAREST),
    ]
    for index, view in enumerate(expected):
        np.testing.assert_array_equal(views[:, 128 * index : 128 * (index + 1)], view[:96])
    assert _band_has(safe, channel=1) and not _band_has(safe, channel=0)
    assert _band_has(unsafe, channel=0) and not _band_has(unsafe, channel=1)


def test_bad_inputs_are_refused(tmp_path: Path) -> None:
    env = RenderedDotEnv()
    model = tiny_model(env)
    with pytest.raises(ValueError, match="extension"):
        write_episode_video(model, env, tmp_path / "episode.avi")
    with pytest.raises(ValueError, match="render_mode='rgb_array'"):
        write_episode_video(model, RenderedDotEnv(render_mode=None), tmp_path / "episode.mp4")
    vector_env = RenderedDotEnv(obs_type="state")
    vector_model = LatentBarrierAgent("MlpPolicy", vector_env, **TINY)
    with pytest.raises(ValueError, match="no image"):
        write_episode_video(vector_model, vector_env, tmp_path / "episode.mp4")
    image = np.zeros((64, 64, 3), np.uint8)
    with pytest.raises(ValueError, match="even"):
        compose_frame(image, image, image, barrier_value=0.0, cost=0.0, panel_size=63)


def test_reconstruction_image_puts_real_frames_above_decoded_ones() -> None:
    env = RenderedDotEnv(episode_length=30)
    model = tiny_model(env)
    image = reconstruction_image(model, env, n_frames=3, frame_interval=2, seed=3)
    assert image.shape == (128, 3 * 64, 3)
    first_observation, _ = env.reset(seed=3)
    np.testing.assert_array_equal(image[:64, :64], first_observation)


def test_recorder_callback_writes_a_video_every_record_freq_steps(tmp_path: Path) -> None:
    model = tiny_model(RenderedDotEnv(episode_length=8))
    recorder = VideoRecorderCallback(RenderedDotEnv(episode_length=8), tmp_path, record_freq=10, n_steps=3, panel_size=64)
    model.learn(20, callback=recorder)
    assert [path.name for path in recorder.video_paths] == ["latent-barrier-step-10.mp4", "latent-barrier-step-20.mp4"]
    assert all(len(read_video(path)) == 3 for path in recorder.video_paths)


def test_every_evaluation_logs_a_reconstruction_image(capsys: pytest.CaptureFixture[str]) -> None:
    model = tiny_model(RenderedDotEnv(episode_length=8))
    capture = ImageCapture()
    model.set_logger(Logger(folder=None, output_formats=[capture, HumanOutputFormat(sys.stdout)]))
    # Wrapped as SB3 wraps the training env: the observations arrive channel-first.
    callback = ReconstructionEvalCallback(
        VecTransposeImage(DummyVecEnv([lambda: RenderedDotEnv(episode_length=8)])),
        n_reconstruction_frames=3,
        reconstruction_frame_interval=2,
        eval_freq=10,
        n_eval_episodes=1,
        verbose=0,
        warn=False,
    )
    model.learn(20, callback=callback)
    assert [(key, step) for key, _, step in capture.images] == [("eval/reconstruction", 10), ("eval/reconstruction", 20)]
    last = capture.images[-1][1]
    assert last.dataformats == "HWC"
    assert last.image.shape == (128, 3 * 64, 3)
    assert callback.last_reconstruction is not None
    np.testing.assert_array_equal(last.image, callback.last_reconstruction)
    text_output = capsys.readouterr().out  # the text output skips the image but keeps the other keys
    assert "mean_cost" in text_output and "reconstruction" not in text_output


def test_reconstruction_image_reaches_tensorboard(tmp_path: Path) -> None:
    pytest.importorskip("tensorboard")
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    model = tiny_model(RenderedDotEnv(episode_length=8), tensorboard_log=str(tmp_path))
    eval_env = VecTransposeImage(DummyVecEnv([lambda: RenderedDotEnv(episode_length=8)]))
    callback = ReconstructionEvalCallback(eval_env, eval_freq=10, n_eval_episodes=1, verbose=0, warn=False)
    model.learn(20, callback=callback, tb_log_name="run")
    accumulator = EventAccumulator(str(next(tmp_path.glob("run_*"))))
    accumulator.Reload()
    assert "eval/reconstruction" in accumulator.Tags()["images"]
    assert [event.step for event in accumulator.Images("eval/reconstruction")] == [10, 20]
