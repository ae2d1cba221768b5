"""
Resuming interrupted runs: the random-number states a checkpoint carries, the env wrapper that lets a
resumed run replay the episode an uninterrupted one would have started, and finding the newest
complete checkpoint that :class:`~stable_baselines3.common.callbacks.CheckpointCallback` left behind.

A run killed at any moment resumes from its newest checkpoint::

    checkpoint = latest_checkpoint("logs/checkpoints")
    model = load_checkpoint(LatentBarrierAgent, checkpoint, env=env)
    model.learn(total_timesteps - model.num_timesteps, callback=callbacks, reset_num_timesteps=False)
"""

from __future__ import annotations

import pathlib
import pickle
import random
import re
import warnings
import zipfile
from typing import Any, NamedTuple

import gymnasium as gym
from gymnasium.utils import seeding
import numpy as np
import torch as th
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.vec_env import VecEnv


class ResetStateRecorder(gym.Wrapper):
    """
    Remembers the state of the env's random generator just before its latest ``reset`` and can make
    the next ``reset`` start from a given state. With it, a run resumed from a checkpoint taken at an
    episode boundary draws the same next episode (layout, start pose) as the run that was interrupted.
    :class:`~sb3_latent_barrier.LatentBarrierAgent` adds it to envs it wraps itself.

    :param env: the env to wrap
    """

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self._state_before_reset: dict[str, Any] | None = None
        self._next_reset_state: dict[str, Any] | None = None

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict[str, Any]]:
        base = self.env.unwrapped
        if self._next_reset_state is not None:
            # Resuming: the saved generator replaces any seed the vectorised env passes on.
            base.np_random = generator_from_state(self._next_reset_state)
            self._next_reset_state, seed = None, None
        if seed is not None:
            # A seeded reset draws from the seed's generator: that is the state to replay.
            self._state_before_reset = dict(seeding.np_random(seed)[0].bit_generator.state)
        else:
            self._state_before_reset = rng_state(base)
        return self.env.reset(seed=seed, options=options)

    def rng_state_for_resume(self, at_episode_start: bool) -> dict[str, Any] | None:
        """
        The generator state a resumed run should start this env from.

        :param at_episode_start: whether the env has just been reset (the checkpoint sits at an episode
            boundary); then the state before that reset is returned, so the resumed run redraws the same
            episode; otherwise the current state, so the resumed run continues the generator's stream
        :return: the bit generator's state, or None when the env has no generator yet
        """
        return self._state_before_reset if at_episode_start else rng_state(self.env.unwrapped)

    def set_next_reset_rng_state(self, state: dict[str, Any] | None) -> None:
        """
        Make the next ``reset`` start from ``state`` (from :meth:`rng_state_for_resume`), ignoring its seed.

        :param state: a bit generator's state; None leaves the env's own generator alone
        """
        self._next_reset_state = state


def rng_state(env: gym.Env) -> dict[str, Any] | None:
    """
    :param env: a base env
    :return: its random generator's state, or None when it has none yet
    """
    generator = getattr(env, "_np_random", None)
    return None if generator is None else dict(generator.bit_generator.state)


def generator_from_state(state: dict[str, Any]) -> np.random.Generator:
    """
    :param state: a bit generator's state (``generator.bit_generator.state``)
    :return: a new generator in that state
    """
    bit_generator = getattr(np.random, state["bit_generator"])()
    bit_generator.state = state
    return np.random.Generator(bit_generator)


def capture_rng_states(model: BaseAlgorithm) -> dict[str, Any]:
    """
    Everything random a run draws from, in the state it is in now: Python's, NumPy's and torch's
    global generators (CUDA's too where present), the action space's generator (warm-up actions) and,
    for envs wrapped in :class:`ResetStateRecorder`, each env's generator (not for a closed ``SubprocVecEnv``).
    CUDA's generators are read only once CUDA is in use.

    :param model: the algorithm whose run is checkpointed
    :return: the states, for :func:`restore_rng_states`
    """
    states: dict[str, Any] = {
        "python": random.getstate(),
        "numpy": np.random.get_state(),
        "torch": th.get_rng_state(),
        "action_space": dict(model.action_space.np_random.bit_generator.state),
        "envs": None,
    }
    if th.cuda.is_initialized():  # never start CUDA only to read its generators
        states["cuda"] = th.cuda.get_rng_state_all()
    env = model.get_env()
    if env is not None:
        try:
            states["envs"] = _env_rng_states(env, getattr(model, "_last_episode_starts", None))
        except (OSError, EOFError, BrokenPipeError):
            states["envs"] = None  # a closed SubprocVecEnv: the model is saved without the envs' states
    return states


def _env_rng_states(env: VecEnv, episode_starts: np.ndarray | None) -> list[dict[str, Any] | None] | None:
    if not all(env.env_is_wrapped(ResetStateRecorder)):
        return None
    if episode_starts is None or len(episode_starts) != env.num_envs:
        episode_starts = np.zeros(env.num_envs, dtype=bool)
    return [
        env.env_method("rng_state_for_resume", bool(episode_starts[index]), indices=[index])[0]
        for index in range(env.num_envs)
    ]


def restore_env_rng_states(env: VecEnv, states: dict[str, Any]) -> None:
    """
    Make each env's next reset start from its saved generator state (envs wrapped in
    :class:`ResetStateRecorder` only; a different number of envs than was saved leaves them alone).

    :param env: the vectorised env about to be reset
    :param states: from :func:`capture_rng_states`
    """
    env_states = states.get("envs")
    if env_states is None or not all(env.env_is_wrapped(ResetStateRecorder)):
        return
    if len(env_states) != env.num_envs:
        warnings.warn(
            f"The checkpoint was taken with {len(env_states)} envs and the run resumes with {env.num_envs}; "
            "the envs keep their own random generators, so the resumed episodes differ from the original run's.",
            stacklevel=2,
        )
        return
    for index, state in enumerate(env_states):
        env.env_method("set_next_reset_rng_state", state, indices=[index])


def restore_rng_states(model: BaseAlgorithm, states: dict[str, Any]) -> None:
    """
    Put the global generators and the action space's generator back in the saved states.

    :param model: the resumed algorithm
    :param states: from :func:`capture_rng_states`
    """
    random.setstate(states["python"])
    np.random.set_state(states["numpy"])
    th.set_rng_state(states["torch"])
    if "cuda" in states and th.cuda.is_available() and len(states["cuda"]) == th.cuda.device_count():
        th.cuda.set_rng_state_all(states["cuda"])
    model.action_space.np_random.bit_generator.state = states["action_space"]


class Checkpoint(NamedTuple):
    """A complete checkpoint written by ``CheckpointCallback``."""

    num_timesteps: int
    model_path: pathlib.Path
    replay_buffer_path: pathlib.Path | None


def latest_checkpoint(folder: str | pathlib.Path, name_prefix: str = "rl_model") -> Checkpoint | None:
    """
    The newest complete checkpoint ``CheckpointCallback(save_path=folder, name_prefix=name_prefix)`` wrote:
    a model file, and the replay buffer of the same step when the newest model has one (a run killed
    between writing the model and its buffer falls back to the previous step that has both). Temporary
    files of a save that was interrupted, and files torn by a save that was not atomic (a damaged zip, a
    pickle without its end), are ignored.

    :param folder: the callback's ``save_path``
    :param name_prefix: the callback's ``name_prefix``
    :return: the checkpoint, or None when the folder holds none
    """
    folder = pathlib.Path(folder)
    if not folder.is_dir():
        return None
    model_pattern = re.compile(rf"^{re.escape(name_prefix)}_(\d+)_steps\.zip$")
    buffer_pattern = re.compile(rf"^{re.escape(name_prefix)}_replay_buffer_(\d+)_steps\.pkl$")
    models: dict[int, pathlib.Path] = {}
    buffers: dict[int, pathlib.Path] = {}
    for path in folder.iterdir():
        if (match := model_pattern.match(path.name)) and _complete_zip(path):
            models[int(match.group(1))] = path
        elif (match := buffer_pattern.match(path.name)) and _complete_pickle(path):
            buffers[int(match.group(1))] = path
    if not models:
        return None
    with_buffer = [step for step in models if step in buffers]
    newest = max(models)
    if buffers and newest not in buffers:
        # The newest model's buffer was never written (killed in between): resume from a pair.
        if not with_buffer:
            return None
        newest = max(with_buffer)
    return Checkpoint(newest, models[newest], buffers.get(newest))


def _complete_zip(path: pathlib.Path) -> bool:
    """Whether ``path`` is a whole zip archive (a save torn by a kill fails the check)."""
    try:
        with zipfile.ZipFile(path) as archive:
            return archive.testzip() is None
    except (OSError, zipfile.BadZipFile, EOFError):
        return False


def _complete_pickle(path: pathlib.Path) -> bool:
    """Whether ``path`` ends with pickle's STOP opcode (a save torn by a kill does not)."""
    try:
        with open(path, "rb") as file:
            file.seek(-1, 2)
            return file.read(1) == pickle.STOP
    except OSError:
        return False


def load_checkpoint(
    algorithm_class: type[BaseAlgorithm],
    checkpoint: Checkpoint,
    env: Any,
    **load_kwargs: Any,
) -> BaseAlgorithm:
    """
    Load a checkpoint's model onto ``env`` and, for off-policy algorithms, its replay buffer; continue with
    ``model.learn(remaining, reset_num_timesteps=False)``.

    :param algorithm_class: the algorithm that saved it (``LatentBarrierAgent``, ``PPOLagrangian``, ...)
    :param checkpoint: from :func:`latest_checkpoint`
    :param env: the env to continue on, built as the interrupted run's was
    :param load_kwargs: passed on to ``algorithm_class.load``
    :return: the model, ready to continue
    """
    model = algorithm_class.load(checkpoint.model_path, env=env, **load_kwargs)
    if isinstance(model, OffPolicyAlgorithm):
        if checkpoint.replay_buffer_path is None:
            raise FileNotFoundError(
                f"The checkpoint {checkpoint.model_path} has no replay buffer beside it; save checkpoints with "
                "CheckpointCallback(save_replay_buffer=True) to resume off-policy runs without losing their data."
            )
        model.load_replay_buffer(checkpoint.replay_buffer_path)
    return model


__all__ = [
    "Checkpoint",
    "ResetStateRecorder",
    "capture_rng_states",
    "latest_checkpoint",
    "load_checkpoint",
    "restore_env_rng_states",
    "restore_rng_states",
]
