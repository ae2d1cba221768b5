import pickle
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3 import SAC
from stable_baselines3.common.env_util import make_vec_env

from sb3_latent_barrier import buffers as buffers_module
from sb3_latent_barrier.buffers import SequenceReplayBuffer, SequenceSamples

VECTOR_SPACE = spaces.Box(-np.inf, np.inf, shape=(2,), dtype=np.float32)
ACTION_SPACE = spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)


class StreamSimulator:
    """
    Feeds a buffer the way SB3's off-policy collection does (VecEnv auto-reset, the terminal
    observation in ``next_obs``). Frame ``f`` of env ``e`` (its ``f``-th stored row) is the observation
    ``[e, f]``; the step that reaches it has action ``[f, -e]``, reward ``f`` and cost ``f % 3 == 0``.
    """

    def __init__(self, n_envs: int, episode_lengths: list[int], truncate: bool = False, dict_observations: bool = False):
        self.n_envs = n_envs
        self.episode_lengths = episode_lengths
        self.truncate = truncate
        self.dict_observations = dict_observations
        self.frame_counts = np.zeros(n_envs, dtype=int)
        self.episode_steps = np.zeros(n_envs, dtype=int)
        self.first_frames: list[set[int]] = [set() for _ in range(n_envs)]
        self.last_frames: list[set[int]] = [set() for _ in range(n_envs)]
        self.needs_reset = np.ones(n_envs, dtype=bool)
        self.last_frame_ids = np.zeros(n_envs, dtype=int)

    def _observations(self, frame_ids: np.ndarray) -> Any:
        vectors = np.stack([np.arange(self.n_envs), frame_ids], axis=1).astype(np.float32)
        if not self.dict_observations:
            return vectors
        images = np.broadcast_to((frame_ids % 256).astype(np.uint8)[:, None, None, None], (self.n_envs, 4, 4, 3))
        return {"image": np.array(images), "vector": vectors}

    def step(self, buffer: SequenceReplayBuffer) -> None:
        for reset_index in np.flatnonzero(self.needs_reset):
            # The reset observation becomes a row at the add below.
            self.last_frame_ids[reset_index] = self.frame_counts[reset_index]
            self.first_frames[reset_index].add(int(self.frame_counts[reset_index]))
            self.frame_counts[reset_index] += 1
            self.episode_steps[reset_index] = 0
        observations = self._observations(self.last_frame_ids)
        next_frame_ids = self.frame_counts.copy()
        self.frame_counts += 1
        self.episode_steps += 1
        dones = self.episode_steps == np.array(self.episode_lengths)
        infos: list[dict[str, Any]] = []
        for env_index in range(self.n_envs):
            frame_id = int(next_frame_ids[env_index])
            info: dict[str, Any] = {"cost": float(frame_id % 3 == 0)}
            if dones[env_index]:
                self.last_frames[env_index].add(frame_id)
                if self.truncate:
                    info["TimeLimit.truncated"] = True
            infos.append(info)
        actions = np.stack([next_frame_ids, -np.arange(self.n_envs)], axis=1).astype(np.float32)
        buffer.add(observations, self._observations(next_frame_ids), actions, next_frame_ids.astype(np.float32), dones, infos)
        self.last_frame_ids = next_frame_ids
        self.needs_reset = dones

    def run(self, buffer: SequenceReplayBuffer, n_steps: int) -> None:
        for _ in range(n_steps):
            self.step(buffer)


def vector_observations_tensor(samples: SequenceSamples) -> th.Tensor:
    observations = samples.observations
    if isinstance(observations, dict):
        observations = observations["vector"]
    return observations


def vector_observations(samples: SequenceSamples) -> np.ndarray:
    return vector_observations_tensor(samples).numpy()


def check_chunks(samples: SequenceSamples, simulator: StreamSimulator, capacity: int, terminal_on_end: bool) -> np.ndarray:
    """Check every invariant of sampled chunks against what the simulator wrote; return start frame ids."""
    observations = vector_observations(samples)
    batch_size, sequence_length = observations.shape[:2]
    env_indices = observations[:, :, 0].astype(int)
    frame_ids = observations[:, :, 1].astype(int)
    # One env stream per chunk, consecutive frames (so no jump across the ring's write position).
    assert (env_indices == env_indices[:, :1]).all()
    assert (frame_ids == frame_ids[:, :1] + np.arange(sequence_length)).all()
    # Only frames still held: the newest ``capacity`` of each stream.
    frame_counts = simulator.frame_counts[env_indices]
    assert (frame_ids < frame_counts).all()
    assert (frame_ids >= frame_counts - capacity).all()

    is_first = np.array(
        [
            [f in simulator.first_frames[e] for e, f in zip(es, fs, strict=True)]
            for es, fs in zip(env_indices, frame_ids, strict=True)
        ]
    )
    is_last = np.array(
        [
            [f in simulator.last_frames[e] for e, f in zip(es, fs, strict=True)]
            for es, fs in zip(env_indices, frame_ids, strict=True)
        ]
    )
    expected_first = is_first.copy()
    expected_first[:, 0] = True
    np.testing.assert_array_equal(samples.is_first.numpy(), expected_first.astype(np.float32))
    np.testing.assert_array_equal(samples.is_terminal.numpy(), (is_last & terminal_on_end).astype(np.float32))
    stepped = ~is_first
    np.testing.assert_array_equal(samples.rewards.numpy(), np.where(stepped, frame_ids, 0).astype(np.float32))
    np.testing.assert_array_equal(samples.costs.numpy(), np.where(stepped, frame_ids % 3 == 0, 0).astype(np.float32))
    expected_actions = np.stack([frame_ids, -env_indices], axis=-1) * stepped[..., None]
    np.testing.assert_array_equal(samples.actions.numpy(), expected_actions.astype(np.float32))
    for tensor in (samples.actions, samples.rewards, samples.costs, samples.is_first, samples.is_terminal):
        assert tensor.dtype == th.float32
        assert tensor.device == th.device("cpu")
    assert samples.actions.shape == (batch_size, sequence_length, 2)
    assert samples.rewards.shape == samples.is_first.shape == (batch_size, sequence_length)
    return frame_ids[:, 0] + 10_000 * env_indices[:, 0]


@pytest.mark.parametrize("n_envs", [1, 2])
@pytest.mark.parametrize("wrap", [False, True])
def test_chunks_are_contiguous_and_stay_in_one_stream(n_envs: int, wrap: bool) -> None:
    np.random.seed(0)
    capacity, sequence_length = 12, 5
    buffer = SequenceReplayBuffer(
        capacity * n_envs, VECTOR_SPACE, ACTION_SPACE, device="cpu", n_envs=n_envs, sequence_length=sequence_length
    )
    simulator = StreamSimulator(n_envs, episode_lengths=[3, 4][:n_envs])
    simulator.run(buffer, n_steps=40 if wrap else 6)
    held = np.minimum(simulator.frame_counts, capacity)
    np.testing.assert_array_equal(buffer.stored_steps, held)
    assert buffer.size() == held.sum()
    np.testing.assert_array_equal(buffer.full_streams, simulator.frame_counts >= capacity)

    starts = check_chunks(buffer.sample(600), simulator, capacity, terminal_on_end=True)
    # Every valid start is drawn: all chunks of the held frames that do not cross the write position.
    expected_starts = {
        frame_id + 10_000 * env_index
        for env_index in range(n_envs)
        for frame_id in range(
            simulator.frame_counts[env_index] - held[env_index], simulator.frame_counts[env_index] - sequence_length + 1
        )
    }
    assert set(starts.tolist()) == expected_starts


def test_streams_are_picked_in_proportion_to_their_valid_starts() -> None:
    np.random.seed(1)
    buffer = SequenceReplayBuffer(40, VECTOR_SPACE, ACTION_SPACE, device="cpu", n_envs=2, sequence_length=7)
    # Env 0 ends an episode every step (two rows per add), env 1 never: 10 and 6 rows after 5 adds.
    simulator = StreamSimulator(2, episode_lengths=[1, 1000])
    simulator.run(buffer, n_steps=5)
    np.testing.assert_array_equal(buffer.stored_steps, [10, 6])
    # Only env 0 holds 7 rows.
    samples = buffer.sample(50)
    assert (vector_observations(samples)[:, :, 0] == 0).all()
    check_chunks(samples, simulator, capacity=20, terminal_on_end=True)

    buffer.sequence_length = 5  # 6 valid starts in env 0, 2 in env 1
    env_indices = vector_observations(buffer.sample(4000))[:, 0, 0]
    assert abs((env_indices == 0).mean() - 0.75) < 0.04


@pytest.mark.parametrize("truncate", [False, True])
@pytest.mark.parametrize("handle_timeout_termination", [False, True])
def test_terminal_and_truncation_flags(truncate: bool, handle_timeout_termination: bool) -> None:
    np.random.seed(2)
    buffer = SequenceReplayBuffer(
        30, VECTOR_SPACE, ACTION_SPACE, device="cpu", handle_timeout_termination=handle_timeout_termination, sequence_length=6
    )
    simulator = StreamSimulator(1, episode_lengths=[2], truncate=truncate)
    simulator.run(buffer, n_steps=6)
    terminal_on_end = not (truncate and handle_timeout_termination)
    check_chunks(buffer.sample(30), simulator, capacity=30, terminal_on_end=terminal_on_end)
    # Rows, oldest first: episodes of 2 steps, each a first row and two stepped rows.
    np.testing.assert_array_equal(buffer.step_arrays["is_first"][:9, 0], [1, 0, 0] * 3)
    np.testing.assert_array_equal(buffer.step_arrays["is_terminal"][:9, 0], [0, 0, terminal_on_end] * 3)


def test_is_first_at_chunk_start_inside_an_episode() -> None:
    np.random.seed(3)
    buffer = SequenceReplayBuffer(20, VECTOR_SPACE, ACTION_SPACE, device="cpu", sequence_length=3)
    simulator = StreamSimulator(1, episode_lengths=[100])
    simulator.run(buffer, n_steps=10)
    samples = buffer.sample(40)
    starts = vector_observations(samples)[:, 0, 1]
    assert (starts > 0).any()
    np.testing.assert_array_equal(samples.is_first.numpy()[:, 0], 1.0)
    np.testing.assert_array_equal(samples.is_first.numpy()[:, 1:], 0.0)


def test_dict_and_image_observations() -> None:
    np.random.seed(4)
    observation_space = spaces.Dict({"image": spaces.Box(0, 255, shape=(4, 4, 3), dtype=np.uint8), "vector": VECTOR_SPACE})
    buffer = SequenceReplayBuffer(40, observation_space, ACTION_SPACE, device="cpu", n_envs=2, sequence_length=4)
    simulator = StreamSimulator(2, episode_lengths=[3, 5], dict_observations=True)
    simulator.run(buffer, n_steps=15)
    samples = buffer.sample(20)
    check_chunks(samples, simulator, capacity=20, terminal_on_end=True)
    assert isinstance(samples.observations, dict)
    images = samples.observations["image"]
    assert images.dtype == th.uint8
    assert images.shape == (20, 4, 4, 4, 3)
    assert samples.observations["vector"].dtype == th.float32
    frame_ids = samples.observations["vector"][:, :, 1].to(th.int64)
    assert th.equal(images.to(th.int64), (frame_ids % 256)[:, :, None, None, None].expand(-1, -1, 4, 4, 3))


def test_image_box_observations_are_uint8() -> None:
    image_space = spaces.Box(0, 255, shape=(4, 4, 3), dtype=np.uint8)
    buffer = SequenceReplayBuffer(10, image_space, ACTION_SPACE, device="cpu", sequence_length=2)
    frames = np.arange(3 * 48).reshape(3, 1, 4, 4, 3).astype(np.uint8)
    buffer.add(frames[0], frames[1], np.zeros((1, 2)), np.zeros(1), np.array([False]), [{"cost": 1.0}])
    buffer.add(frames[1], frames[2], np.zeros((1, 2)), np.zeros(1), np.array([False]), [{"cost": 0.0}])
    samples = buffer.sample(8)
    assert isinstance(samples.observations, th.Tensor)
    assert samples.observations.dtype == th.uint8
    assert samples.observations.shape == (8, 2, 4, 4, 3)
    firsts = samples.observations[:, 0].numpy()
    seconds = samples.observations[:, 1].numpy()
    assert all(
        np.array_equal(second, frames[int(first.flat[0] // 48) + 1, 0]) for first, second in zip(firsts, seconds, strict=True)
    )


def test_bytes_per_step_of_pixel_observations() -> None:
    image_space = spaces.Box(0, 255, shape=(64, 64, 3), dtype=np.uint8)
    buffer = SequenceReplayBuffer(1000, image_space, ACTION_SPACE, device="cpu")
    assert 12288 <= buffer.bytes_per_step <= 1.1 * 12288
    buffer.add(
        np.zeros((1, 64, 64, 3), np.uint8),
        np.zeros((1, 64, 64, 3), np.uint8),
        np.zeros((1, 2)),
        np.zeros(1),
        np.zeros(1),
        [{}],
    )
    stored = sum(array.nbytes for array in [*buffer.observation_arrays.values(), *buffer.step_arrays.values()])
    assert stored == buffer.bytes_per_step * buffer.buffer_size


def test_lazy_allocation_and_pickling_when_empty() -> None:
    image_space = spaces.Box(0, 255, shape=(64, 64, 3), dtype=np.uint8)
    buffer = SequenceReplayBuffer(10**9, image_space, ACTION_SPACE, device="cpu", n_envs=2)
    assert not buffer.is_allocated
    assert buffer.size() == 0
    assert buffer.buffer_size == 5 * 10**8
    payload = pickle.dumps(buffer)
    assert len(payload) < 100_000
    loaded = pickle.loads(payload)
    assert not loaded.is_allocated
    assert loaded.size() == 0
    assert loaded.sequence_length == buffer.sequence_length
    with pytest.raises(ValueError, match="rows stored per env"):
        loaded.sample(1)


def test_pickle_round_trip_keeps_rows_and_open_episodes() -> None:
    buffer = SequenceReplayBuffer(24, VECTOR_SPACE, ACTION_SPACE, device="cpu", n_envs=2, sequence_length=4)
    simulator = StreamSimulator(2, episode_lengths=[3, 5])
    simulator.run(buffer, n_steps=9)
    loaded = pickle.loads(pickle.dumps(buffer))
    np.testing.assert_array_equal(loaded.stored_steps, buffer.stored_steps)
    np.testing.assert_array_equal(loaded.positions, buffer.positions)
    np.testing.assert_array_equal(loaded.episode_open, buffer.episode_open)
    # Both continue the same streams in the same way.
    twin = StreamSimulator(2, episode_lengths=[3, 5])
    twin.__dict__.update(pickle.loads(pickle.dumps(simulator.__dict__)))
    simulator.run(buffer, n_steps=4)
    twin.run(loaded, n_steps=4)
    np.random.seed(5)
    original_samples = buffer.sample(16)
    np.random.seed(5)
    loaded_samples = loaded.sample(16)
    assert th.equal(vector_observations_tensor(original_samples), vector_observations_tensor(loaded_samples))
    for original, copy in zip(original_samples[1:], loaded_samples[1:], strict=True):
        assert th.equal(original, copy)
    check_chunks(loaded_samples, twin, capacity=12, terminal_on_end=True)


def test_reset_forgets_rows() -> None:
    buffer = SequenceReplayBuffer(20, VECTOR_SPACE, ACTION_SPACE, device="cpu", sequence_length=2)
    StreamSimulator(1, episode_lengths=[4]).run(buffer, n_steps=6)
    assert buffer.size() == 8
    buffer.reset()
    assert buffer.size() == 0
    assert not buffer.episode_open.any()
    simulator = StreamSimulator(1, episode_lengths=[4])
    simulator.run(buffer, n_steps=2)
    assert buffer.size() == 3
    check_chunks(buffer.sample(10), simulator, capacity=20, terminal_on_end=True)


def test_truncate_last_trajectory_starts_a_new_episode() -> None:
    buffer = SequenceReplayBuffer(20, VECTOR_SPACE, ACTION_SPACE, device="cpu", sequence_length=2)
    step = np.zeros((1, 2), np.float32)
    buffer.add(step, step + 1, step, np.zeros(1), np.array([False]), [{}])
    buffer.truncate_last_trajectory()
    buffer.add(step + 5, step + 6, step, np.zeros(1), np.array([False]), [{}])
    np.testing.assert_array_equal(buffer.observation_arrays["observation"][:4, 0, 0], [0, 1, 5, 6])
    np.testing.assert_array_equal(buffer.step_arrays["is_first"][:4, 0], [1, 0, 1, 0])


def test_constructor_errors() -> None:
    with pytest.raises(ValueError, match="sequence_length must be at least 1"):
        SequenceReplayBuffer(10, VECTOR_SPACE, ACTION_SPACE, sequence_length=0)
    with pytest.raises(ValueError, match="raise buffer_size to at least 12"):
        SequenceReplayBuffer(10, VECTOR_SPACE, ACTION_SPACE, n_envs=2, sequence_length=6)
    with pytest.raises(ValueError, match="continuous Box action"):
        SequenceReplayBuffer(10, VECTOR_SPACE, spaces.Discrete(3), sequence_length=2)
    for observation_space in [
        spaces.Discrete(3),
        spaces.Tuple([VECTOR_SPACE, VECTOR_SPACE]),
        spaces.Dict({"vector": VECTOR_SPACE, "choice": spaces.Discrete(2)}),
    ]:
        with pytest.raises(ValueError, match="Box observations or a Dict of Box"):
            SequenceReplayBuffer(10, observation_space, ACTION_SPACE, sequence_length=2)
    with pytest.raises(ValueError, match="optimize_memory_usage=False"):
        SequenceReplayBuffer(10, VECTOR_SPACE, ACTION_SPACE, optimize_memory_usage=True, handle_timeout_termination=False)


def test_sample_before_enough_rows() -> None:
    buffer = SequenceReplayBuffer(20, VECTOR_SPACE, ACTION_SPACE, device="cpu", n_envs=2, sequence_length=5)
    StreamSimulator(2, episode_lengths=[10, 10]).run(buffer, n_steps=3)
    with pytest.raises(ValueError, match=r"sequence_length=5 rows yet \(rows stored per env: \[4, 4\]\)"):
        buffer.sample(2)


@pytest.mark.parametrize("key", ["reward", "cost"])
@pytest.mark.parametrize("bad_value", [np.nan, np.inf])
def test_non_finite_reward_or_cost_is_refused(key: str, bad_value: float) -> None:
    buffer = SequenceReplayBuffer(20, VECTOR_SPACE, ACTION_SPACE, device="cpu", n_envs=2, sequence_length=2)
    observations = np.zeros((2, 2), np.float32)
    rewards = np.zeros(2)
    infos: list[dict[str, Any]] = [{"cost": 0.0}, {"cost": 0.0}]
    if key == "reward":
        rewards[1] = bad_value
    else:
        infos[1]["cost"] = bad_value
    with pytest.raises(ValueError, match=f"non-finite {key} .* env index 1"):
        buffer.add(observations, observations, np.zeros((2, 2)), rewards, np.zeros(2, bool), infos)
    # Nothing was written.
    assert buffer.size() == 0


def test_memory_warning_when_storage_exceeds_available_memory(monkeypatch: pytest.MonkeyPatch) -> None:
    class TinyMemory:
        @staticmethod
        def virtual_memory() -> Any:
            return type("Memory", (), {"available": 100})()

    monkeypatch.setattr(buffers_module, "psutil", TinyMemory)
    buffer = SequenceReplayBuffer(20, VECTOR_SPACE, ACTION_SPACE, device="cpu", sequence_length=2)
    with pytest.warns(UserWarning, match="not have apparently enough memory"):
        StreamSimulator(1, episode_lengths=[5]).run(buffer, n_steps=1)


class CountingEnv(gym.Env):
    """Observation ``[steps since reset, 1]``; episodes terminate after ``episode_length`` steps."""

    observation_space = VECTOR_SPACE
    action_space = spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32)

    def __init__(self, episode_length: int = 6):
        self.episode_length = episode_length
        self.steps = 0

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        self.steps = 0
        return np.array([0.0, 1.0], np.float32), {}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        self.steps += 1
        return (
            np.array([self.steps, 1.0], np.float32),
            0.5,
            self.steps == self.episode_length,
            False,
            {"cost": float(self.steps % 2)},
        )


def test_filled_by_sb3_off_policy_collection(tmp_path: Any) -> None:
    env = make_vec_env(CountingEnv, n_envs=2, seed=0)
    model = SAC(
        "MlpPolicy",
        env,
        learning_starts=10**6,
        replay_buffer_class=SequenceReplayBuffer,
        replay_buffer_kwargs={"sequence_length": 4},
        policy_kwargs={"net_arch": [8]},
        device="cpu",
    )
    model.learn(total_timesteps=24)
    buffer = model.replay_buffer
    assert isinstance(buffer, SequenceReplayBuffer)
    # 12 steps per env: episodes of 6 steps, each stored as 7 rows (the reset frame first).
    np.testing.assert_array_equal(buffer.stored_steps, [14, 14])
    for env_index in range(2):
        steps = buffer.observation_arrays["observation"][:14, env_index, 0]
        np.testing.assert_array_equal(steps, [0, 1, 2, 3, 4, 5, 6] * 2)
        np.testing.assert_array_equal(buffer.step_arrays["is_first"][:14, env_index], steps == 0)
        np.testing.assert_array_equal(buffer.step_arrays["is_terminal"][:14, env_index], steps == 6)
        np.testing.assert_array_equal(buffer.step_arrays["costs"][:14, env_index], steps % 2)
        np.testing.assert_array_equal(buffer.step_arrays["rewards"][:14, env_index], np.where(steps == 0, 0.0, 0.5))

    path = tmp_path / "replay_buffer.pkl"
    model.save_replay_buffer(path)
    model.replay_buffer = None
    model.load_replay_buffer(path)
    assert isinstance(model.replay_buffer, SequenceReplayBuffer)
    np.testing.assert_array_equal(model.replay_buffer.stored_steps, [14, 14])
    assert model.replay_buffer.device == model.device


def test_pickle_keeps_only_written_rows():
    import pickle

    observation_space = spaces.Box(0, 255, (3, 64, 64), np.uint8)
    action_space = spaces.Box(-1, 1, (2,), np.float32)
    buffer = SequenceReplayBuffer(100_000, observation_space, action_space, device="cpu", sequence_length=4)
    for step in range(10):
        obs = np.full((1, 3, 64, 64), step, np.uint8)
        buffer.add(obs, obs + 1, np.zeros((1, 2), np.float32), np.ones(1), np.array([False]), [{"cost": 1.0}])
    payload = pickle.dumps(buffer)
    # 11 rows of 12,288-byte frames, far below the 1.2 GB of the allocated arrays.
    assert len(payload) < 20 * buffer.bytes_per_step
    restored = pickle.loads(payload)
    assert restored.observation_arrays["observation"].shape[0] == 100_000
    frames = restored.observation_arrays["observation"]
    np.testing.assert_array_equal(frames[:11], buffer.observation_arrays["observation"][:11])
    assert restored.size() == buffer.size() == 11
    restored.add(obs, obs, np.zeros((1, 2), np.float32), np.ones(1), np.array([False]), [{"cost": 0.0}])
    assert restored.size() == 12


def fill_with_sparse_costs(buffer: SequenceReplayBuffer, n_steps: int, unsafe_every: list[int]) -> None:
    """Add ``n_steps`` steps of one never-ending episode per env; env ``e`` has cost 1 every ``unsafe_every[e]`` steps."""
    n_envs = buffer.n_envs
    observations = np.zeros((n_envs, 2), dtype=np.float32)
    for step in range(n_steps):
        costs = [float(every > 0 and step % every == every - 1) for every in unsafe_every]
        buffer.add(
            observations,
            observations,
            np.zeros((n_envs, 2), dtype=np.float32),
            np.zeros(n_envs, dtype=np.float32),
            np.zeros(n_envs, dtype=bool),
            [{"cost": cost} for cost in costs],
        )


@pytest.mark.parametrize("n_envs", [1, 2])
@pytest.mark.parametrize("n_steps", [60, 250])  # 250 wraps the 100-row streams
def test_unsafe_chunk_starts_are_the_chunks_holding_a_cost(n_envs: int, n_steps: int) -> None:
    buffer = SequenceReplayBuffer(
        100 * n_envs, VECTOR_SPACE, ACTION_SPACE, device="cpu", n_envs=n_envs, sequence_length=8, unsafe_chunk_fraction=0.5
    )
    fill_with_sparse_costs(buffer, n_steps, unsafe_every=[37, 0][:n_envs])
    all_starts = np.arange(int(buffer._valid_start_counts().sum()))
    chunk_costs = buffer._get_samples(all_starts).costs.sum(dim=1).numpy()
    expected = all_starts[chunk_costs > 0]
    assert expected.size > 0
    np.testing.assert_array_equal(buffer._unsafe_chunk_starts(), expected)


@pytest.mark.parametrize("fraction", [0.0, 0.25, 1.0])
def test_unsafe_chunk_fraction_sets_the_share_of_chunks_with_a_cost(fraction: float) -> None:
    np.random.seed(3)
    buffer = SequenceReplayBuffer(
        400, VECTOR_SPACE, ACTION_SPACE, device="cpu", n_envs=1, sequence_length=10, unsafe_chunk_fraction=fraction
    )
    fill_with_sparse_costs(buffer, 300, unsafe_every=[150])  # unsafe rows 150 and 300 (the last): 10 + 1 starts
    n_unsafe_starts, n_starts = buffer._unsafe_chunk_starts().size, int(buffer._valid_start_counts().sum())
    assert (n_unsafe_starts, n_starts) == (11, 292)
    uniform_share = n_unsafe_starts / n_starts
    shares = [(buffer.sample(40).costs.sum(dim=1) > 0).float().mean().item() for _ in range(100)]
    expected = fraction + (1 - fraction) * uniform_share
    assert abs(np.mean(shares) - expected) < 0.02


def test_unsafe_chunk_fraction_samples_uniformly_without_costs() -> None:
    buffer = SequenceReplayBuffer(
        100, VECTOR_SPACE, ACTION_SPACE, device="cpu", n_envs=1, sequence_length=5, unsafe_chunk_fraction=1.0
    )
    fill_with_sparse_costs(buffer, 50, unsafe_every=[0])
    assert buffer._unsafe_chunk_starts().size == 0
    samples = buffer.sample(200)
    assert samples.costs.shape == (200, 5)
    assert len(np.unique(samples.observations[:, 0, 0].numpy())) == 1  # all-zero observations, but sampling worked


@pytest.mark.parametrize("fraction", [-0.1, 1.5])
def test_unsafe_chunk_fraction_out_of_range(fraction: float) -> None:
    with pytest.raises(ValueError, match=r"unsafe_chunk_fraction must lie in \[0, 1\]"):
        SequenceReplayBuffer(10, VECTOR_SPACE, ACTION_SPACE, sequence_length=2, unsafe_chunk_fraction=fraction)


def test_buffers_pickled_without_unsafe_chunk_fraction_load_as_uniform() -> None:
    buffer = SequenceReplayBuffer(20, VECTOR_SPACE, ACTION_SPACE, device="cpu", sequence_length=2)
    fill_with_sparse_costs(buffer, 5, unsafe_every=[2])
    state = buffer.__getstate__()
    del state["unsafe_chunk_fraction"]
    restored = SequenceReplayBuffer.__new__(SequenceReplayBuffer)
    restored.__setstate__(state)
    assert restored.unsafe_chunk_fraction == 0.0
    assert restored.sample(4).costs.shape == (4, 2)
