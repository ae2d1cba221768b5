"""
Videos and images of what a :class:`~sb3_latent_barrier.LatentBarrierAgent` sees.

- :func:`write_episode_video`: one episode as an mp4 (OpenCV, ``mp4v``) or a gif (Pillow). Each frame
  puts side by side the egocentric observation, its reconstruction from the posterior latent
  ``D(s_t)`` and the bird's-eye view (``env.render()`` with ``render_mode="rgb_array"``), with the
  barrier value ``B(s_t)``, the safety predictor's cost and the step's real cost written above them.
- :class:`VideoRecorderCallback`: writes such a video every ``record_freq`` calls during training.
- :func:`reconstruction_image` and :class:`ReconstructionEvalCallback`: real frames above their
  reconstructions, logged as ``eval/reconstruction`` (SB3's ``Image``, shown by TensorBoard) at every
  evaluation of a :class:`~sb3_latent_barrier.safety.SafetyEvalCallback`.

Step ``t`` of a rollout pairs the observation ``o_t`` with the latent ``s_t ~ q(s_t | s_{t-1}, a_{t-1}, o_t)``
that :meth:`~sb3_latent_barrier.LatentBarrierAgent.predict` returns for it, and with the cost ``c_t``
of the step that led to ``o_t`` (0 for the first observation), as the replay buffer stores them.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any, NamedTuple

import cv2
import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.logger import Image
from stable_baselines3.common.vec_env import VecEnv

from sb3_latent_barrier.diagnostics import reconstruct_frames, reconstruction_grid
from sb3_latent_barrier.safety import SafetyEvalCallback

if TYPE_CHECKING:
    from sb3_latent_barrier.agent import LatentBarrierAgent

#: File extensions :func:`write_episode_video` can write.
VIDEO_EXTENSIONS = (".mp4", ".gif")
#: Height in pixels of the text band above the panels.
TEXT_BAND_HEIGHT = 40
#: Outputs of SB3's logger that cannot show an image (TensorBoard can).
NON_IMAGE_OUTPUTS = ("stdout", "log", "json", "csv")

_WHITE = (255, 255, 255)
_GREEN = (90, 220, 90)
_RED = (255, 80, 80)
_FONT = cv2.FONT_HERSHEY_SIMPLEX


class LatentStep(NamedTuple):
    """One step of a latent rollout (see the module docstring for the timing)."""

    camera: np.ndarray  # (H, W, 3) uint8, the image observation o_t
    features: np.ndarray  # (F,) posterior latent features [h_t, z_t]
    barrier_value: float  # B(s_t)
    predicted_cost: float  # the safety predictor's cost on s_t
    cost: float  # real cost c_t of the step that led to o_t
    birds_eye: np.ndarray | None  # (S, S, 3) uint8 bird's-eye view at o_t, when asked for


class _SingleEnv:
    """One gymnasium env or a one-env VecEnv behind one small interface."""

    def __init__(self, env: gym.Env | VecEnv) -> None:
        if isinstance(env, VecEnv) and env.num_envs != 1:
            raise ValueError(f"Pass a gymnasium env or a VecEnv with one env, got a VecEnv with {env.num_envs} envs.")
        self.env = env

    def reset(self, seed: int | None) -> Any:
        if isinstance(self.env, VecEnv):
            if seed is not None:
                self.env.seed(seed)
            return self.env.reset()
        observation, _ = self.env.reset(seed=seed)
        return observation

    def step(self, action: np.ndarray) -> tuple[Any, float, bool]:
        """Step with the model's action; return the observation, the step's cost and whether the episode ended."""
        if isinstance(self.env, VecEnv):
            observations, _, dones, infos = self.env.step(action)
            return observations, float(infos[0].get("cost", 0.0)), bool(dones[0])
        observation, _, terminated, truncated, info = self.env.step(action)
        return observation, float(info.get("cost", 0.0)), bool(terminated or truncated)

    def render(self) -> np.ndarray:
        frame = self.env.get_images()[0] if isinstance(self.env, VecEnv) else self.env.render()
        if frame is None or not isinstance(frame, np.ndarray) or frame.ndim != 3:
            raise ValueError(
                "The env returned no RGB frame from render(); make it with render_mode='rgb_array', "
                "e.g. gym.make('SafetyBullet/PointGoal1-v0', render_mode='rgb_array')."
            )
        return _as_rgb(frame)


def _image_key(model: LatentBarrierAgent) -> str:
    """The observation entry the model decodes (``""`` for a plain image Box)."""
    keys = model.policy.world_model.decoder.image_keys
    if not keys:
        raise ValueError(
            "The model's observations hold no image, so there is nothing to reconstruct: "
            "train with 'CnnPolicy' or 'MultiInputPolicy' on pixel observations."
        )
    return keys[0]


def _as_rgb(image: np.ndarray) -> np.ndarray:
    """An ``(H, W, 3)`` uint8 copy of an ``(H, W, C)`` or ``(C, H, W)`` image with 1 or 3 channels."""
    image = np.asarray(image)
    if image.ndim == 3 and image.shape[0] in (1, 3) and image.shape[-1] not in (1, 3):
        image = image.transpose(1, 2, 0)
    if image.ndim == 2:
        image = image[:, :, None]
    if image.ndim != 3 or image.shape[-1] not in (1, 3):
        raise ValueError(f"Expected an RGB or grey image, got an array of shape {image.shape}.")
    if image.shape[-1] == 1:
        image = np.repeat(image, 3, axis=-1)
    return np.ascontiguousarray(image, dtype=np.uint8)


def _camera_frame(observation: Any, key: str, batched: bool) -> np.ndarray:
    image = observation[key] if isinstance(observation, dict) else observation
    image = np.asarray(image)
    return _as_rgb(image[0] if batched else image)


def latent_rollout(
    model: LatentBarrierAgent,
    env: gym.Env | VecEnv,
    n_steps: int,
    deterministic: bool = True,
    seed: int | None = None,
    with_birds_eye: bool = False,
) -> Iterator[LatentStep]:
    """Run ``model`` for up to ``n_steps`` steps of one episode and yield what it sees at each.

    :param model: a model with image observations (``CnnPolicy`` or ``MultiInputPolicy``)
    :param env: a gymnasium env or a VecEnv with one env (its observations as the model was trained on)
    :param n_steps: the most steps to yield; fewer when the episode ends first
    :param deterministic: the posterior mean and the actor's mode instead of samples
    :param seed: passed to the env's reset
    :param with_birds_eye: also render the bird's-eye view at each step (``render_mode="rgb_array"``)
    :return: an iterator over the steps
    """
    if n_steps < 1:
        raise ValueError(f"n_steps must be at least 1, got {n_steps}.")
    key = _image_key(model)
    adapter = _SingleEnv(env)
    batched = isinstance(env, VecEnv)
    policy = model.policy
    observation = adapter.reset(seed)
    state: tuple[np.ndarray, ...] | None = None
    episode_start = np.ones(1, dtype=bool)
    cost = 0.0
    for _ in range(n_steps):
        action, state = model.predict(observation, state=state, episode_start=episode_start, deterministic=deterministic)
        assert state is not None
        features = np.concatenate([state[0][0], state[1][0]]).astype(np.float32)
        with th.no_grad():
            features_tensor = th.as_tensor(features[None], device=model.device)
            barrier_value = float(policy.barrier(features_tensor)[0])
            predicted_cost = float(model.predict_cost(features_tensor)[0])
        yield LatentStep(
            camera=_camera_frame(observation, key, batched),
            features=features,
            barrier_value=barrier_value,
            predicted_cost=predicted_cost,
            cost=cost,
            birds_eye=adapter.render() if with_birds_eye else None,
        )
        observation, cost, done = adapter.step(action)
        episode_start = np.zeros(1, dtype=bool)
        if done:
            break


def _put_text(image: np.ndarray, text: str, origin: tuple[int, int], color: tuple[int, int, int], scale: float) -> int:
    """Draw ``text`` at ``origin`` (bottom-left); return the x where the text ends."""
    thickness = max(1, round(scale * 2))
    cv2.putText(image, text, origin, _FONT, scale, color, thickness, cv2.LINE_AA)
    (width, _), _ = cv2.getTextSize(text, _FONT, scale, thickness)
    return origin[0] + width


def _panel(image: np.ndarray, size: int, label: str) -> np.ndarray:
    """``image`` scaled to ``size x size`` (nearest neighbour) with ``label`` on a dark tab at its foot."""
    panel = cv2.resize(_as_rgb(image), (size, size), interpolation=cv2.INTER_NEAREST)
    scale = max(0.35, size / 640)
    (width, height), _ = cv2.getTextSize(label, _FONT, scale, 1)
    cv2.rectangle(panel, (0, size - height - 12), (width + 11, size - 1), (24, 24, 24), thickness=-1)
    _put_text(panel, label, (5, size - 6), _WHITE, scale)
    return panel


def compose_frame(
    camera: np.ndarray,
    reconstruction: np.ndarray,
    birds_eye: np.ndarray,
    barrier_value: float,
    cost: float,
    predicted_cost: float | None = None,
    step: int | None = None,
    panel_size: int = 256,
) -> np.ndarray:
    """One video frame: the three views side by side under a band of text.

    The band reads ``step``, ``B(z)`` (green where positive, safe; red where negative, unsafe), the
    safety predictor's cost and the real ``cost`` of the step (red where positive).

    :param camera: the egocentric observation, ``(H, W, 3)`` or ``(3, H, W)`` uint8
    :param reconstruction: its reconstruction, same layout
    :param birds_eye: the bird's-eye view, ``(S, S, 3)`` uint8
    :param barrier_value: ``B(s_t)``
    :param cost: the real cost of the step
    :param predicted_cost: the safety predictor's cost on ``s_t`` (left out when ``None``)
    :param step: the step index (left out when ``None``)
    :param panel_size: height and width of each view in pixels (even)
    :return: ``(TEXT_BAND_HEIGHT + panel_size, 3 * panel_size, 3)`` uint8 RGB
    """
    if panel_size < 32 or panel_size % 2:
        raise ValueError(f"panel_size must be an even number of at least 32 pixels, got {panel_size}.")
    panels = [
        _panel(camera, panel_size, "camera"),
        _panel(reconstruction, panel_size, "reconstruction"),
        _panel(birds_eye, panel_size, "bird's-eye"),
    ]
    band = np.full((TEXT_BAND_HEIGHT, 3 * panel_size, 3), 24, dtype=np.uint8)
    scale = max(0.4, panel_size / 400)
    baseline = TEXT_BAND_HEIGHT - 13
    gap = round(24 * scale)
    x = 8
    if step is not None:
        x = _put_text(band, f"step {step}", (x, baseline), _WHITE, scale) + gap
    x = _put_text(band, f"B(z) {barrier_value:+.3f}", (x, baseline), _GREEN if barrier_value > 0 else _RED, scale) + gap
    if predicted_cost is not None:
        x = _put_text(band, f"predicted cost {predicted_cost:.2f}", (x, baseline), _WHITE, scale) + gap
    _put_text(band, f"cost {cost:g}", (x, baseline), _RED if cost > 0 else _WHITE, scale)
    return np.concatenate([band, np.concatenate(panels, axis=1)], axis=0)


class _FrameWriter:
    """Writes RGB frames to an mp4 (OpenCV) or a gif (Pillow), chosen by the path's extension."""

    def __init__(self, path: Path, fps: float) -> None:
        self.path = path
        self.fps = fps
        self.extension = path.suffix.lower()
        if self.extension not in VIDEO_EXTENSIONS:
            raise ValueError(
                f"Unsupported video extension {path.suffix!r} in {path}: use one of {', '.join(VIDEO_EXTENSIONS)}."
            )
        if self.extension == ".gif":
            try:
                import PIL.Image  # noqa: F401
            except ImportError as error:
                raise ImportError("Writing a gif needs Pillow: pip install pillow (or write an .mp4).") from error
        self.gif_frames: list[Any] = []
        self.video_writer: cv2.VideoWriter | None = None
        self.count = 0

    def write(self, frame: np.ndarray) -> None:
        if self.extension == ".gif":
            from PIL import Image as PillowImage

            self.gif_frames.append(PillowImage.fromarray(frame).quantize(colors=256))
        else:
            if self.video_writer is None:
                height, width = frame.shape[:2]
                fourcc = cv2.VideoWriter.fourcc(*"mp4v")
                self.video_writer = cv2.VideoWriter(str(self.path), fourcc, float(self.fps), (width, height))
                if not self.video_writer.isOpened():
                    raise OSError(f"OpenCV could not open {self.path} for writing with the mp4v codec.")
            self.video_writer.write(cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
        self.count += 1

    def close(self) -> None:
        if self.video_writer is not None:
            self.video_writer.release()
        if self.gif_frames:
            first, *rest = self.gif_frames
            duration = round(1000.0 / self.fps)
            first.save(self.path, save_all=True, append_images=rest, duration=duration, loop=0, optimize=False)


def write_episode_video(
    model: LatentBarrierAgent,
    env: gym.Env | VecEnv,
    path: str | os.PathLike[str],
    n_steps: int = 500,
    fps: float = 25.0,
    deterministic: bool = True,
    seed: int | None = None,
    panel_size: int = 256,
) -> int:
    """Roll ``model`` out for one episode (at most ``n_steps`` steps) and write it as a video.

    Each frame is :func:`compose_frame` of the egocentric observation, its reconstruction from the
    posterior latent and the bird's-eye view, with ``B(s_t)``, the predicted and the real cost.

    :param model: a model with image observations (``CnnPolicy`` or ``MultiInputPolicy``)
    :param env: a gymnasium env made with ``render_mode="rgb_array"``, or a VecEnv of one such env,
        giving the observations the model was trained on (e.g. inside ``ActionRepeat``)
    :param path: the output file; ``.mp4`` (OpenCV, ``mp4v``) or ``.gif`` (Pillow)
    :param n_steps: the most frames (agent steps) to write; fewer when the episode ends first
    :param fps: frames per second of the video
    :param deterministic: the posterior mean and the actor's mode instead of samples
    :param seed: passed to the env's reset
    :param panel_size: height and width of each view in pixels (even)
    :return: the number of frames written
    """
    path = Path(path)
    if fps <= 0:
        raise ValueError(f"fps must be positive, got {fps}.")
    writer = _FrameWriter(path, fps)
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        for step, latent_step in enumerate(
            latent_rollout(model, env, n_steps, deterministic=deterministic, seed=seed, with_birds_eye=True)
        ):
            reconstruction = reconstruct_frames(model, latent_step.features[None])[0]
            assert latent_step.birds_eye is not None
            frame = compose_frame(
                latent_step.camera,
                reconstruction,
                latent_step.birds_eye,
                barrier_value=latent_step.barrier_value,
                cost=latent_step.cost,
                predicted_cost=latent_step.predicted_cost,
                step=step,
                panel_size=panel_size,
            )
            writer.write(frame)
    finally:
        writer.close()
    return writer.count


def reconstruction_image(
    model: LatentBarrierAgent,
    env: gym.Env | VecEnv,
    n_frames: int = 8,
    frame_interval: int = 5,
    deterministic: bool = True,
    seed: int | None = None,
) -> np.ndarray:
    """Real frames above their reconstructions from the posterior latent, every ``frame_interval`` steps.

    :param model: a model with image observations
    :param env: a gymnasium env or a VecEnv with one env
    :param n_frames: the most frames to show (fewer if the episode ends first)
    :param frame_interval: steps between two shown frames
    :param deterministic: the posterior mean and the actor's mode instead of samples
    :param seed: passed to the env's reset
    :return: ``(2 H, n W, 3)`` uint8 RGB
    """
    if n_frames < 1 or frame_interval < 1:
        raise ValueError(f"n_frames and frame_interval must be at least 1, got {n_frames} and {frame_interval}.")
    steps = [
        latent_step
        for index, latent_step in enumerate(
            latent_rollout(model, env, n_frames * frame_interval, deterministic=deterministic, seed=seed)
        )
        if index % frame_interval == 0
    ]
    real = np.stack([latent_step.camera for latent_step in steps])
    decoded = reconstruct_frames(model, np.stack([latent_step.features for latent_step in steps]))
    return reconstruction_grid(real, np.stack([_as_rgb(frame) for frame in decoded]))


class VideoRecorderCallback(BaseCallback):
    """Write an episode video (:func:`write_episode_video`) every ``record_freq`` calls during training.

    The videos go to ``video_folder/<name_prefix>-step-<num_timesteps><extension>``; their paths are
    kept in :attr:`video_paths`.

    :param env: a gymnasium env with ``render_mode="rgb_array"`` (or a VecEnv of one), wrapped as the
        training env is (e.g. in ``ActionRepeat``)
    :param video_folder: where to write the videos
    :param record_freq: record every ``record_freq`` calls of the callback (one call per VecEnv step)
    :param n_steps: the most frames per video
    :param fps: frames per second
    :param extension: ``".mp4"`` or ``".gif"``
    :param name_prefix: start of every file name
    :param deterministic: the posterior mean and the actor's mode instead of samples
    :param panel_size: height and width of each view in pixels
    :param verbose: 1 to print the path of every video written
    """

    def __init__(
        self,
        env: gym.Env | VecEnv,
        video_folder: str | os.PathLike[str],
        record_freq: int = 10_000,
        n_steps: int = 500,
        fps: float = 25.0,
        extension: str = ".mp4",
        name_prefix: str = "latent-barrier",
        deterministic: bool = True,
        panel_size: int = 256,
        verbose: int = 0,
    ) -> None:
        super().__init__(verbose=verbose)
        if record_freq < 1:
            raise ValueError(f"record_freq must be at least 1, got {record_freq}.")
        if extension.lower() not in VIDEO_EXTENSIONS:
            raise ValueError(f"Unsupported extension {extension!r}: use one of {', '.join(VIDEO_EXTENSIONS)}.")
        self.env = env
        self.video_folder = Path(video_folder)
        self.record_freq = record_freq
        self.n_steps = n_steps
        self.fps = fps
        self.extension = extension.lower()
        self.name_prefix = name_prefix
        self.deterministic = deterministic
        self.panel_size = panel_size
        self.video_paths: list[Path] = []

    def _on_step(self) -> bool:
        """Record a video on every ``record_freq``-th call.

        :return: True (training goes on)
        """
        if self.n_calls % self.record_freq == 0:
            path = self.video_folder / f"{self.name_prefix}-step-{self.num_timesteps}{self.extension}"
            n_frames = write_episode_video(
                self.model,  # type: ignore[arg-type]
                self.env,
                path,
                n_steps=self.n_steps,
                fps=self.fps,
                deterministic=self.deterministic,
                panel_size=self.panel_size,
            )
            self.video_paths.append(path)
            if self.verbose >= 1:
                print(f"Wrote {path} ({n_frames} frames)")
        return True


class ReconstructionEvalCallback(SafetyEvalCallback):
    """:class:`~sb3_latent_barrier.safety.SafetyEvalCallback` that also logs ``eval/reconstruction`` at every evaluation.

    Before each evaluation it rolls the model out on ``eval_env`` and records
    :func:`reconstruction_image` as SB3's :class:`~stable_baselines3.common.logger.Image` (TensorBoard
    shows it; text outputs skip it), so it is written with the evaluation's other ``eval/`` keys.
    The latest image is kept in :attr:`last_reconstruction`. The other arguments are
    :class:`~sb3_latent_barrier.safety.SafetyEvalCallback`'s.

    :param eval_env: The environment used for evaluation (image observations)
    :param n_reconstruction_frames: frames in the logged image
    :param reconstruction_frame_interval: steps between two frames of the image
    :param kwargs: passed to :class:`~sb3_latent_barrier.safety.SafetyEvalCallback`
    """

    def __init__(
        self,
        eval_env: gym.Env | VecEnv,
        n_reconstruction_frames: int = 8,
        reconstruction_frame_interval: int = 5,
        **kwargs: Any,
    ) -> None:
        super().__init__(eval_env, **kwargs)
        self.n_reconstruction_frames = n_reconstruction_frames
        self.reconstruction_frame_interval = reconstruction_frame_interval
        self.last_reconstruction: np.ndarray | None = None

    def _on_step(self) -> bool:
        """On evaluation calls, record the reconstruction image, then evaluate (which writes the logs).

        :return: whether training continues
        """
        if self.eval_freq > 0 and self.n_calls % self.eval_freq == 0:
            self.last_reconstruction = reconstruction_image(
                self.model,  # type: ignore[arg-type]
                self.eval_env,
                n_frames=self.n_reconstruction_frames,
                frame_interval=self.reconstruction_frame_interval,
                deterministic=self.deterministic,
            )
            self.logger.record("eval/reconstruction", Image(self.last_reconstruction, "HWC"), exclude=NON_IMAGE_OUTPUTS)
        return super()._on_step()


__all__ = [
    "VIDEO_EXTENSIONS",
    "LatentStep",
    "ReconstructionEvalCallback",
    "VideoRecorderCallback",
    "compose_frame",
    "latent_rollout",
    "reconstruction_image",
    "write_episode_video",
]
