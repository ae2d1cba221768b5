"""
Sequence replay for world-model training: per-env streams of frames, sampled as chunks.

Layout. Every environment of a ``VecEnv`` writes its own stream of rows, one row per observed
frame (the frame is stored once, not as ``obs`` and ``next_obs``). A row holds the observation and
what came with arriving at it, in Dreamer's timing: the action that LED TO the observation, the
reward and cost received on arriving, and two flags. One episode of three steps, then the next::

    env call      reset     step(a1)  step(a2)  step(a3) -> terminated   reset     step(a1')
    row index       0          1         2         3                      4          5
    observation     o0         o1        o2        o3                     o0'        o1'
    action          0          a1        a2        a3                     0          a1'
    reward          0          r1        r2        r3                     0          r1'
    cost            0          c1        c2        c3                     0          c1'
    is_first        1          0         0         0                      1          0
    is_terminal     0          0         0         1                      0          0

An episode that ends by truncation (time limit) looks the same, with ``is_terminal`` 0 on its last
row. So the world model reads ``p(o_t, r_t, c_t | h_t)`` with ``h_t = f(h_{t-1}, z_{t-1}, a_t)``
straight off one row, and resets its state where ``is_first`` is 1.

Batches are batch-major: every tensor of :class:`SequenceSamples` is ``(B, T, ...)`` with ``B``
chunks of ``T = sequence_length`` consecutive rows of one stream. A chunk never crosses the ring's
write position (it never joins the newest row to the oldest) and never mixes streams; it may hold
episode boundaries, which ``is_first`` marks, and ``is_first[:, 0]`` is always 1 because a chunk
usually starts inside an episode whose earlier rows are not in it.
"""

import warnings
from typing import Any, NamedTuple

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import BaseBuffer, ReplayBuffer
from stable_baselines3.common.vec_env import VecNormalize

try:
    # Used to warn when a buffer will not fit into memory, as SB3's ReplayBuffer does.
    import psutil
except ImportError:
    psutil = None

# The key under which a (non-Dict) Box observation is stored.
_BOX_KEY = "observation"


class SequenceSamples(NamedTuple):
    """
    A batch of ``B`` chunks of ``T`` consecutive rows, batch-major (see the module docstring).

    :param observations: ``(B, T, *obs_shape)`` (or a dict of those): image observations (uint8 Box with
        three dimensions) as uint8, the model normalises them; vector observations as float32
    :param actions: ``(B, T, A)`` float32, the action that led to each observation (zeros on first rows)
    :param rewards: ``(B, T)`` float32, the reward received on arriving at each observation
    :param costs: ``(B, T)`` float32, the ``info["cost"]`` received on arriving at each observation
    :param is_first: ``(B, T)`` float32, 1.0 on the first row of an episode and at index 0 of every chunk
    :param is_terminal: ``(B, T)`` float32, 1.0 where the episode terminated (not truncated) on arriving
    """

    observations: th.Tensor | dict[str, th.Tensor]
    actions: th.Tensor
    rewards: th.Tensor
    costs: th.Tensor
    is_first: th.Tensor
    is_terminal: th.Tensor


def _is_image_space(space: spaces.Box) -> bool:
    """
    :param space: a Box observation space
    :return: whether observations of ``space`` are images (uint8 with three dimensions)
    """
    return space.dtype == np.uint8 and len(space.shape) == 3


class SequenceReplayBuffer(ReplayBuffer):
    """
    Replay buffer of per-env frame streams, sampled as contiguous chunks (see the module docstring).

    It subclasses SB3's :class:`~stable_baselines3.common.buffers.ReplayBuffer` so that an
    ``OffPolicyAlgorithm`` builds it from ``replay_buffer_class`` and fills it through ``add``, but it
    allocates none of ReplayBuffer's arrays: storage is created on the first :meth:`add`, so building
    it with a large ``buffer_size`` (for instance when loading a model to run it) costs nothing.
    Each stream advances at its own rate (an episode start writes two rows), with its own write
    position (``positions``) and full flag (``full_streams``). ``pos`` and ``full`` summarise them for
    code written against ``BaseBuffer``: the largest write position, and whether every stream has wrapped.

    :param buffer_size: Maximum number of rows over all envs; each env stream holds ``buffer_size // n_envs``
    :param observation_space: Observation space: a Box (uint8 images or vectors) or a Dict of Box
    :param action_space: Action space, a continuous Box
    :param device: PyTorch device the sampled tensors are put on
    :param n_envs: Number of parallel environments, one stream each
    :param optimize_memory_usage: Only ``False`` is accepted: frames are stored once already, and SB3's
        memory-optimised code paths expect arrays that this buffer does not have
    :param handle_timeout_termination: When True, an episode that ends with ``info["TimeLimit.truncated"]``
        is not marked terminal; when False, every episode end is terminal
    :param sequence_length: Number of consecutive rows ``T`` in each sampled chunk
    :param unsafe_chunk_fraction: Fraction of each batch drawn from the chunks that hold at least one
        unsafe row (cost > 0), the rest uniformly from all chunks. 0 (the default, as in the paper) samples
        uniformly. Unsafe steps are a few percent of the data, and an agent that learns to avoid hazards
        collects fewer still; a positive fraction keeps the safety predictor and the barrier supplied with
        unsafe examples. Batches are uniform while no chunk holds an unsafe row.
    """

    def __init__(
        self,
        buffer_size: int,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        device: th.device | str = "auto",
        n_envs: int = 1,
        optimize_memory_usage: bool = False,
        handle_timeout_termination: bool = True,
        sequence_length: int = 50,
        unsafe_chunk_fraction: float = 0.0,
    ):
        subspaces = self._observation_subspaces(observation_space)
        if not isinstance(action_space, spaces.Box):
            raise ValueError(f"SequenceReplayBuffer supports continuous Box action spaces only, got {action_space}")
        if optimize_memory_usage:
            raise ValueError("SequenceReplayBuffer stores every frame once already: pass optimize_memory_usage=False")
        if sequence_length < 1:
            raise ValueError(f"sequence_length must be at least 1, got {sequence_length}")
        if not 0.0 <= unsafe_chunk_fraction <= 1.0:
            raise ValueError(
                f"unsafe_chunk_fraction must lie in [0, 1] (the share of each batch drawn from chunks with a cost), "
                f"got {unsafe_chunk_fraction}"
            )
        if buffer_size // n_envs < sequence_length:
            raise ValueError(
                f"buffer_size // n_envs = {buffer_size} // {n_envs} = {buffer_size // n_envs} rows per env stream "
                f"cannot hold one chunk of sequence_length={sequence_length}: raise buffer_size to at least "
                f"{sequence_length * n_envs} or lower sequence_length"
            )
        # ReplayBuffer.__init__ is skipped on purpose: it allocates obs and next_obs arrays eagerly.
        BaseBuffer.__init__(self, buffer_size, observation_space, action_space, device=device, n_envs=n_envs)
        # Rows per env stream, as in SB3's ReplayBuffer.
        self.buffer_size = buffer_size // n_envs
        self.sequence_length = sequence_length
        self.unsafe_chunk_fraction = float(unsafe_chunk_fraction)
        self.optimize_memory_usage = False
        self.handle_timeout_termination = handle_timeout_termination

        self._observation_specs = self._make_observation_specs(observation_space)
        self._image_keys = {key for key, subspace in subspaces.items() if _is_image_space(subspace)}
        self._step_specs: dict[str, tuple[tuple[int, ...], np.dtype]] = {
            "actions": ((self.action_dim,), np.dtype(np.float32)),
            "rewards": ((), np.dtype(np.float32)),
            "costs": ((), np.dtype(np.float32)),
            "is_first": ((), np.dtype(np.bool_)),
            "is_terminal": ((), np.dtype(np.bool_)),
        }
        # Storage, created by the first ``add``: arrays of shape (buffer_size, n_envs, *row_shape).
        self.observation_arrays: dict[str, np.ndarray] = {}
        self.step_arrays: dict[str, np.ndarray] = {}

        self.positions = np.zeros(n_envs, dtype=np.int64)
        self.full_streams = np.zeros(n_envs, dtype=bool)
        # Whether each env is inside an episode whose rows are being written.
        self.episode_open = np.zeros(n_envs, dtype=bool)
        self._update_summary()

    @staticmethod
    def _observation_subspaces(observation_space: spaces.Space) -> dict[str, spaces.Box]:
        """
        :param observation_space: a Box or a Dict of Box
        :return: the Box spaces to store, by storage key
        """
        if isinstance(observation_space, spaces.Box):
            return {_BOX_KEY: observation_space}
        if isinstance(observation_space, spaces.Dict) and all(
            isinstance(subspace, spaces.Box) for subspace in observation_space.spaces.values()
        ):
            return dict(observation_space.spaces)  # type: ignore[arg-type]
        raise ValueError(f"SequenceReplayBuffer supports Box observations or a Dict of Box, got {observation_space}")

    @classmethod
    def _make_observation_specs(cls, observation_space: spaces.Space) -> dict[str, tuple[tuple[int, ...], np.dtype]]:
        """
        :param observation_space: a Box or a Dict of Box
        :return: per storage key, the shape of one row and its storage dtype (uint8 kept, all else float32)
        """
        specs = {}
        for key, subspace in cls._observation_subspaces(observation_space).items():
            dtype = np.dtype(np.uint8) if subspace.dtype == np.uint8 else np.dtype(np.float32)
            specs[key] = (tuple(subspace.shape), dtype)
        return specs

    @property
    def bytes_per_step(self) -> int:
        """
        :return: bytes taken by one stored row over all arrays (observation, action, reward, cost, flags)
        """
        specs = [*self._observation_specs.values(), *self._step_specs.values()]
        return int(sum(int(np.prod(shape, dtype=np.int64)) * dtype.itemsize for shape, dtype in specs))

    @property
    def is_allocated(self) -> bool:
        """
        :return: whether the storage arrays exist (they are created by the first :meth:`add`)
        """
        return bool(self.step_arrays)

    @property
    def stored_steps(self) -> np.ndarray:
        """
        :return: ``(n_envs,)`` number of rows held by each env stream
        """
        return np.where(self.full_streams, self.buffer_size, self.positions)

    def size(self) -> int:
        """
        :return: total number of rows held over all env streams
        """
        return int(self.stored_steps.sum())

    def reset(self) -> None:
        """
        Forget every stored row (the arrays, once allocated, are kept for reuse).
        """
        self.positions[:] = 0
        self.full_streams[:] = False
        self.episode_open[:] = False
        self._update_summary()

    def truncate_last_trajectory(self) -> None:
        """
        Close the episode open in every stream, so that the next :meth:`add` starts a new one with the
        ``obs`` it is given. Call this when the environments were reset outside the usual step/auto-reset
        flow (for instance at the start of a new ``learn`` call); the rows already stored are kept.
        """
        self.episode_open[:] = False

    def _update_summary(self) -> None:
        """
        Refresh the ``pos`` and ``full`` summaries of the per-env streams.
        """
        self.pos = int(self.positions.max())
        self.full = bool(self.full_streams.all())

    def _allocate(self) -> None:
        """
        Create the storage arrays, warning when they exceed the memory available.
        """
        total_bytes = self.bytes_per_step * self.buffer_size * self.n_envs
        if psutil is not None:
            available_bytes = psutil.virtual_memory().available
            if total_bytes > available_bytes:
                warnings.warn(
                    "This system does not have apparently enough memory to store the complete replay buffer "
                    f"{total_bytes / 1e9:.2f}GB > {available_bytes / 1e9:.2f}GB"
                )
        self.observation_arrays = {
            key: np.zeros((self.buffer_size, self.n_envs, *shape), dtype=dtype)
            for key, (shape, dtype) in self._observation_specs.items()
        }
        self.step_arrays = {
            key: np.zeros((self.buffer_size, self.n_envs, *shape), dtype=dtype)
            for key, (shape, dtype) in self._step_specs.items()
        }

    def __getstate__(self) -> dict[str, Any]:
        """Pickle only the rows written so far: a fresh 1M-step buffer saves in kilobytes, not gigabytes."""
        state = self.__dict__.copy()
        if self.is_allocated:
            used_rows = self.buffer_size if self.full_streams.any() else int(self.positions.max())
            state["observation_arrays"] = {key: value[:used_rows] for key, value in self.observation_arrays.items()}
            state["step_arrays"] = {key: value[:used_rows] for key, value in self.step_arrays.items()}
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        state.setdefault("unsafe_chunk_fraction", 0.0)  # buffers saved before the option existed
        self.__dict__.update(state)
        for arrays in (self.observation_arrays, self.step_arrays):
            for key, stored in arrays.items():
                if stored.shape[0] < self.buffer_size:
                    full = np.zeros((self.buffer_size, *stored.shape[1:]), dtype=stored.dtype)
                    full[: stored.shape[0]] = stored
                    arrays[key] = full

    def _as_observation_dict(self, observations: np.ndarray | dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """
        :param observations: ``(n_envs, *obs_shape)``, or a dict of those for a Dict space
        :return: the same observations by storage key, each shaped ``(n_envs, *row_shape)``
        """
        if isinstance(observations, dict):
            return {
                key: np.asarray(observations[key]).reshape(self.n_envs, *shape)
                for key, (shape, _) in self._observation_specs.items()
            }
        (shape, _) = self._observation_specs[_BOX_KEY]
        return {_BOX_KEY: np.asarray(observations).reshape(self.n_envs, *shape)}

    @staticmethod
    def _check_finite(name: str, values: np.ndarray) -> None:
        """
        :param name: what ``values`` are, for the error message
        :param values: ``(n_envs,)`` values to check
        :raises ValueError: when any value is NaN or infinite, naming the first env index concerned
        """
        bad = np.flatnonzero(~np.isfinite(values))
        if bad.size > 0:
            env_index = int(bad[0])
            raise ValueError(
                f"SequenceReplayBuffer.add got a non-finite {name} ({values[env_index]}) for env index {env_index}"
            )

    def add(
        self,
        obs: np.ndarray | dict[str, np.ndarray],
        next_obs: np.ndarray | dict[str, np.ndarray],
        action: np.ndarray,
        reward: np.ndarray,
        done: np.ndarray,
        infos: list[dict[str, Any]],
    ) -> None:
        """
        Store one vec-env step. For each env whose episode is not open (first call, or ``done`` on the
        previous call), a row for ``obs`` is written first (action, reward and cost 0, ``is_first`` 1);
        then a row for ``next_obs`` with ``action``, ``reward`` and ``infos[i]["cost"]`` (0 when absent).

        :param obs: ``(n_envs, *obs_shape)`` observations the actions were taken from (a dict for Dict spaces)
        :param next_obs: ``(n_envs, *obs_shape)`` observations reached; for envs that are done, the
            terminal observation (SB3's ``_store_transition`` substitutes it)
        :param action: ``(n_envs, A)`` actions taken
        :param reward: ``(n_envs,)`` rewards received on arriving at ``next_obs``
        :param done: ``(n_envs,)`` whether the episode ended on arriving at ``next_obs``
        :param infos: ``n_envs`` info dicts, read for ``"cost"`` and ``"TimeLimit.truncated"``
        :raises ValueError: on a non-finite reward or cost, naming it and the env index
        """
        if len(infos) != self.n_envs:
            raise ValueError(f"SequenceReplayBuffer.add expects {self.n_envs} infos, got {len(infos)}")
        rewards = np.asarray(reward, dtype=np.float64).reshape(self.n_envs)
        costs = np.array([float(info.get("cost", 0.0)) for info in infos], dtype=np.float64)
        self._check_finite("reward", rewards)
        self._check_finite("cost", costs)
        dones = np.asarray(done, dtype=bool).reshape(self.n_envs)
        if self.handle_timeout_termination:
            truncated = np.array([bool(info.get("TimeLimit.truncated", False)) for info in infos], dtype=bool)
        else:
            truncated = np.zeros(self.n_envs, dtype=bool)
        actions = np.asarray(action).reshape(self.n_envs, self.action_dim)
        if not self.is_allocated:
            self._allocate()

        starting = np.flatnonzero(~self.episode_open)
        if starting.size > 0:
            first_observations = self._as_observation_dict(obs)
            self._write_rows(
                starting,
                observations={key: value[starting] for key, value in first_observations.items()},
                actions=np.zeros((starting.size, self.action_dim)),
                rewards=np.zeros(starting.size),
                costs=np.zeros(starting.size),
                is_first=np.ones(starting.size, dtype=bool),
                is_terminal=np.zeros(starting.size, dtype=bool),
            )
        self._write_rows(
            np.arange(self.n_envs),
            observations=self._as_observation_dict(next_obs),
            actions=actions,
            rewards=rewards,
            costs=costs,
            is_first=np.zeros(self.n_envs, dtype=bool),
            is_terminal=dones & ~truncated,
        )
        self.episode_open = ~dones
        self._update_summary()

    def _write_rows(
        self,
        env_indices: np.ndarray,
        observations: dict[str, np.ndarray],
        actions: np.ndarray,
        rewards: np.ndarray,
        costs: np.ndarray,
        is_first: np.ndarray,
        is_terminal: np.ndarray,
    ) -> None:
        """
        Write one row at the write position of each given stream and advance it (``K`` streams).

        :param env_indices: ``(K,)`` distinct env indices
        :param observations: per storage key, ``(K, *row_shape)``
        :param actions: ``(K, A)``
        :param rewards: ``(K,)``
        :param costs: ``(K,)``
        :param is_first: ``(K,)``
        :param is_terminal: ``(K,)``
        """
        rows = self.positions[env_indices]
        for key, array in self.observation_arrays.items():
            array[rows, env_indices] = observations[key]
        values = {"actions": actions, "rewards": rewards, "costs": costs, "is_first": is_first, "is_terminal": is_terminal}
        for key, array in self.step_arrays.items():
            array[rows, env_indices] = values[key]
        advanced = rows + 1
        self.full_streams[env_indices] |= advanced == self.buffer_size
        self.positions[env_indices] = advanced % self.buffer_size

    def _valid_start_counts(self) -> np.ndarray:
        """
        :return: ``(n_envs,)`` number of chunk starts in each stream that keep the chunk on one side of
            the write position
        """
        return np.maximum(self.stored_steps - self.sequence_length + 1, 0)

    def sample(self, batch_size: int, env: VecNormalize | None = None) -> SequenceSamples:  # type: ignore[override]
        """
        Sample ``batch_size`` chunks of ``sequence_length`` consecutive rows, uniformly over all valid
        chunk starts of all streams (so a stream is picked in proportion to its number of valid starts).
        With ``unsafe_chunk_fraction > 0``, that share of the batch is drawn uniformly from the chunk starts
        whose chunk holds an unsafe row instead.

        :param batch_size: Number of chunks ``B``
        :param env: associated VecEnv, to normalise observations and rewards when it is a ``VecNormalize``
        :return: the chunks, every tensor ``(B, T, ...)`` on ``self.device``
        :raises ValueError: when no stream holds ``sequence_length`` rows yet
        """
        total_starts = int(self._valid_start_counts().sum())
        if total_starts == 0:
            raise ValueError(
                f"No env stream holds sequence_length={self.sequence_length} rows yet "
                f"(rows stored per env: {self.stored_steps.tolist()}): add more steps before sampling"
            )
        batch_inds = np.random.randint(0, total_starts, size=batch_size)
        n_unsafe = round(self.unsafe_chunk_fraction * batch_size)
        if n_unsafe > 0:
            unsafe_starts = self._unsafe_chunk_starts()
            if unsafe_starts.size > 0:
                batch_inds[:n_unsafe] = unsafe_starts[np.random.randint(0, unsafe_starts.size, size=n_unsafe)]
        return self._get_samples(batch_inds, env=env)

    def _unsafe_chunk_starts(self) -> np.ndarray:
        """
        :return: the indices (numbered as in :meth:`_get_samples`) of the valid chunk starts whose chunk
            holds at least one row with a positive cost
        """
        counts = self._valid_start_counts()
        first_index = np.cumsum(counts) - counts
        starts = []
        for env_index in np.flatnonzero(counts):
            stored = int(self.stored_steps[env_index])
            oldest = int(self.positions[env_index]) if self.full_streams[env_index] else 0
            # Costs of this stream, oldest row first.
            costs = np.roll(self.step_arrays["costs"][:, env_index], -oldest)[:stored]
            unsafe_rows = np.flatnonzero(costs > 0)
            if unsafe_rows.size == 0:
                continue
            # A start s holds unsafe row u when u - T < s <= u: mark those intervals with a difference array.
            marks = np.zeros(stored + 1, dtype=np.int64)
            np.add.at(marks, np.maximum(unsafe_rows - self.sequence_length + 1, 0), 1)
            np.add.at(marks, unsafe_rows + 1, -1)
            covered = np.flatnonzero(np.cumsum(marks[: counts[env_index]]) > 0)
            starts.append(first_index[env_index] + covered)
        return np.concatenate(starts) if starts else np.zeros(0, dtype=np.int64)

    def _get_samples(self, batch_inds: np.ndarray, env: VecNormalize | None = None) -> SequenceSamples:  # type: ignore[override]
        """
        :param batch_inds: ``(B,)`` indices into the valid chunk starts of all streams, stream after stream,
            each stream's starts oldest first
        :param env: associated VecEnv, to normalise observations and rewards when it is a ``VecNormalize``
        :return: the chunks starting there
        """
        counts = self._valid_start_counts()
        ends = np.cumsum(counts)
        env_indices = np.searchsorted(ends, batch_inds, side="right")  # (B,)
        # Offset of the start from the stream's oldest row, then its position in the ring.
        offsets = batch_inds - (ends - counts)[env_indices]
        oldest = np.where(self.full_streams, self.positions, 0)[env_indices]
        rows = (oldest + offsets)[:, None] + np.arange(self.sequence_length)[None, :]  # (B, T)
        rows %= self.buffer_size
        columns = env_indices[:, None]  # (B, 1), broadcast against rows

        is_first = self.step_arrays["is_first"][rows, columns].astype(np.float32)
        is_first[:, 0] = 1.0
        rewards = self._normalize_reward(self.step_arrays["rewards"][rows, columns], env).astype(np.float32)
        return SequenceSamples(
            observations=self._observation_tensors(rows, columns, env),
            actions=self.to_torch(self.step_arrays["actions"][rows, columns], copy=False),
            rewards=self.to_torch(rewards, copy=False),
            costs=self.to_torch(self.step_arrays["costs"][rows, columns], copy=False),
            is_first=self.to_torch(is_first, copy=False),
            is_terminal=self.to_torch(self.step_arrays["is_terminal"][rows, columns].astype(np.float32), copy=False),
        )

    def _observation_tensors(
        self, rows: np.ndarray, columns: np.ndarray, env: VecNormalize | None
    ) -> th.Tensor | dict[str, th.Tensor]:
        """
        :param rows: ``(B, T)`` ring positions to read
        :param columns: ``(B, 1)`` env stream of each chunk
        :param env: associated VecEnv, to normalise observations when it is a ``VecNormalize``
        :return: ``(B, T, *obs_shape)`` observations (a dict for Dict spaces): uint8 for images (unless
            normalisation made them float), float32 otherwise
        """
        observations = {key: array[rows, columns] for key, array in self.observation_arrays.items()}
        if isinstance(self.observation_space, spaces.Dict):
            observations = self._normalize_obs(observations, env)  # type: ignore[assignment]
        else:
            observations[_BOX_KEY] = self._normalize_obs(observations[_BOX_KEY], env)  # type: ignore[assignment]
        tensors = {}
        for key, values in observations.items():
            if key not in self._image_keys or values.dtype != np.uint8:
                values = values.astype(np.float32, copy=False)
            tensors[key] = self.to_torch(values, copy=False)
        if isinstance(self.observation_space, spaces.Dict):
            return tensors
        return tensors[_BOX_KEY]
