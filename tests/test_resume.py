"""Resume: runs killed during collection, an update or a save continue from their newest checkpoint."""

from __future__ import annotations

import csv
import os
import pathlib
import pickle
import random
import signal
import subprocess
import sys
import time
import zipfile

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3.common.callbacks import BaseCallback, CheckpointCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.save_util import load_from_pkl
from stable_baselines3.common.vec_env import SubprocVecEnv

from resume_worker import CONFIG
from sb3_latent_barrier import LatentBarrierAgent, PPOLagrangian
from sb3_latent_barrier.resume import Checkpoint, ResetStateRecorder, latest_checkpoint, load_checkpoint

WORKER = pathlib.Path(__file__).with_name("resume_worker.py")
TOTAL = 200  # 8 episodes of 25 steps, checkpoints at 50, 100, 150, 200, 17 updates
TINY = {**CONFIG, "buffer_size": 500, "learning_starts": 20}  # the worker's tiny agent, updating from step 30


def run_worker(run_dir: pathlib.Path, *arguments: str, kill_after_first_checkpoint_s: float | None = None) -> int:
    """Run the worker to its end, or SIGKILL it the given seconds after its first checkpoint appears."""
    command = [sys.executable, str(WORKER), str(run_dir), "--total", str(TOTAL), *arguments]
    environment = {**os.environ, "OMP_NUM_THREADS": "1"}
    process = subprocess.Popen(command, env=environment, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    if kill_after_first_checkpoint_s is not None:
        first = run_dir / "checkpoints" / "rl_model_50_steps.zip"
        while process.poll() is None and not first.exists():
            time.sleep(0.02)
        time.sleep(kill_after_first_checkpoint_s)
        if process.poll() is None:
            process.send_signal(signal.SIGKILL)
    _, stderr = process.communicate(timeout=300)
    if process.returncode not in (0, -signal.SIGKILL):
        raise AssertionError(f"worker failed ({process.returncode}):\n{stderr}")
    return process.returncode


def logged_steps(run_dir: pathlib.Path, started_at: int) -> list[int]:
    with open(run_dir / f"log_from_{started_at}" / "progress.csv") as file:
        return [int(row["time/total_timesteps"]) for row in csv.DictReader(file)]


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """An uninterrupted run per episode length: 25 (checkpoints at episode ends) and 30 (mid-episode)."""
    runs = {}
    for episode_steps in (25, 30):
        run_dir = tmp_path_factory.mktemp(f"reference_{episode_steps}")
        assert run_worker(run_dir, "--episode-steps", str(episode_steps)) == 0
        runs[episode_steps] = (run_dir, dict(np.load(run_dir / "final.npz")))
    return runs


def assert_same_run(resumed: dict, uninterrupted: dict) -> None:
    assert resumed.keys() == uninterrupted.keys()
    different = [key for key in uninterrupted if key != "started_at" and not np.array_equal(resumed[key], uninterrupted[key])]
    assert different == [], f"resumed run differs from the uninterrupted one in {different}"


# Kill points, each drawn at random in its range with a fixed seed: the K-th env step (200 in all),
# optimizer step (3 per update, 51 in all), model save or buffer save (4 of each).
KILL_RANGES = {"collection": (1, TOTAL - 1), "update": (1, 50), "save-model": (1, 4), "save-buffer": (1, 4)}


@pytest.mark.parametrize("kind", list(KILL_RANGES))
def test_killed_run_resumes_step_for_step(tmp_path, reference, kind):
    low, high = KILL_RANGES[kind]
    at = random.Random(kind).randint(low, high)
    assert run_worker(tmp_path, "--kill", f"{kind}:{at}") == -signal.SIGKILL
    assert not (tmp_path / "final.npz").exists()
    checkpoint = latest_checkpoint(tmp_path / "checkpoints")
    started_at = 0 if checkpoint is None else checkpoint.num_timesteps
    if kind == "save-buffer":
        # Killed while writing the buffer of step 50 * at: that model has no buffer, the previous pair is used.
        assert started_at == 50 * (at - 1)
        assert (tmp_path / "checkpoints" / f"rl_model_{50 * at}_steps.zip").exists()
    if kind == "save-model":
        assert started_at == 50 * (at - 1)
        assert any(path.name.endswith(".tmp") for path in (tmp_path / "checkpoints").iterdir())
    assert run_worker(tmp_path) == 0
    resumed = dict(np.load(tmp_path / "final.npz"))
    assert int(resumed["started_at"]) == started_at
    assert int(resumed["num_timesteps"]) == TOTAL
    reference_dir, uninterrupted = reference[25]
    assert_same_run(resumed, uninterrupted)
    # The logger's step continues: the resumed process logs the uninterrupted run's later rows.
    expected = [step for step in logged_steps(reference_dir, 0) if step > started_at]
    assert logged_steps(tmp_path, started_at) == expected


def test_killed_at_a_random_moment(tmp_path, reference):
    delay = random.Random(0).uniform(0.0, 0.5)  # after the first checkpoint, with 150 steps still to go
    first = run_worker(tmp_path, kill_after_first_checkpoint_s=delay)
    if first == 0:
        pytest.skip("the run finished before it was killed")
    assert run_worker(tmp_path) == 0
    assert_same_run(dict(np.load(tmp_path / "final.npz")), reference[25][1])


def test_killed_in_the_update_after_the_last_checkpoint(tmp_path, reference):
    """The checkpoint on the budget's last step is taken before that step's update: the resumed run still owes it."""
    assert run_worker(tmp_path, "--kill", "update:49") == -signal.SIGKILL  # the 17th update's first optimizer step
    assert run_worker(tmp_path) == 0
    resumed = dict(np.load(tmp_path / "final.npz"))
    assert int(resumed["started_at"]) == TOTAL
    assert_same_run(resumed, reference[25][1])


def test_mid_episode_checkpoint_keeps_data_and_step_count(tmp_path, reference):
    """Checkpoints mid-episode: the rows up to the checkpoint and the step count survive; the episode restarts."""
    assert run_worker(tmp_path, "--episode-steps", "30", "--kill", "collection:120") == -signal.SIGKILL
    assert run_worker(tmp_path, "--episode-steps", "30") == 0
    resumed = dict(np.load(tmp_path / "final.npz"))
    uninterrupted = reference[30][1]
    assert int(resumed["started_at"]) == 100
    assert int(resumed["num_timesteps"]) == TOTAL
    saved = load_from_pkl(tmp_path / "checkpoints" / "rl_model_replay_buffer_100_steps.pkl")
    rows = int(saved.positions[0])  # the frames of the 100 steps and of each episode's first observation
    assert rows == 100 + 4  # 3 episodes of 30 steps and 10 steps of the fourth
    for name in ("observation_arrays", "step_arrays"):
        for key, stored in getattr(saved, name).items():
            np.testing.assert_array_equal(stored[:rows], uninterrupted[f"buffer_{name}_{key}"][:rows], err_msg=key)
            np.testing.assert_array_equal(resumed[f"buffer_{name}_{key}"][:rows], stored[:rows], err_msg=key)
    assert resumed["buffer_step_arrays_is_first"][rows].all()  # the interrupted episode starts again
    assert not uninterrupted["buffer_step_arrays_is_first"][rows].any()


class LastStoredReward(BaseCallback):
    """At every step, compares the step's reward with the newest reward in the replay buffer."""

    def __init__(self) -> None:
        super().__init__()
        self.matches: list[bool] = []

    def _on_step(self) -> bool:
        buffer = self.model.replay_buffer
        newest = buffer.step_arrays["rewards"][buffer.positions[0] - 1, 0]
        self.matches.append(bool(newest == np.float32(self.locals["rewards"][0])))
        return True


def test_callbacks_see_the_step_stored():
    """A checkpoint written by a callback holds the step it counts (SB3's own loop stores it after the callbacks)."""
    env = gym.make("SafetyBullet/PointGoal1-v0", obs_type="state", max_episode_steps=25)
    model = LatentBarrierAgent("MlpPolicy", env, seed=0, **TINY)
    callback = LastStoredReward()
    model.learn(40, callback=callback)
    assert len(callback.matches) == 40 and all(callback.matches)
    assert model.get_env().env_is_wrapped(ResetStateRecorder) == [True]


def test_resumed_rollout_updates_where_the_interrupted_one_would():
    env = gym.make("SafetyBullet/PointGoal1-v0", obs_type="state", max_episode_steps=25)
    model = LatentBarrierAgent("MlpPolicy", env, seed=0, **TINY)

    class StopAt(BaseCallback):
        def _on_step(self) -> bool:
            return self.model.num_timesteps != 34

    model.learn(100, callback=StopAt())
    assert model.num_timesteps == 34 and model._rollout_progress == (4, 0)
    updates = model._n_updates
    model.learn(6, reset_num_timesteps=False)  # finishes the rollout of 10 steps, then updates
    assert model.num_timesteps == 40 and model._rollout_progress == (0, 0)
    assert model._n_updates == updates + 1


def test_save_leaves_no_rng_state_behind(tmp_path):
    model = LatentBarrierAgent("MlpPolicy", gym.make("Pendulum-v1"), seed=0, **TINY)
    model.save(tmp_path / "model")
    assert model._rng_states is None
    loaded = LatentBarrierAgent.load(tmp_path / "model.zip")
    assert loaded._rng_states is not None and {"python", "numpy", "torch", "action_space"} <= loaded._rng_states.keys()


def touch(folder: pathlib.Path, *names: str) -> None:
    """Whole checkpoint files: a one-entry zip, or a pickle."""
    folder.mkdir(parents=True, exist_ok=True)
    for name in names:
        if name.endswith(".zip"):
            with zipfile.ZipFile(folder / name, "w") as archive:
                archive.writestr("data", "{}")
        else:
            (folder / name).write_bytes(pickle.dumps({"rows": list(range(10))}))


def test_latest_checkpoint(tmp_path):
    assert latest_checkpoint(tmp_path / "missing") is None
    assert latest_checkpoint(tmp_path) is None
    touch(tmp_path, "rl_model_50_steps.zip", "rl_model_replay_buffer_50_steps.pkl")
    touch(tmp_path, "rl_model_100_steps.zip", "rl_model_replay_buffer_100_steps.pkl", "rl_model_150_steps.zip")
    touch(tmp_path, ".rl_model_replay_buffer_150_steps.pkl.123.tmp", "other_200_steps.zip", "rl_model_1000_steps.zip.bak")
    found = latest_checkpoint(tmp_path)
    assert found == Checkpoint(100, tmp_path / "rl_model_100_steps.zip", tmp_path / "rl_model_replay_buffer_100_steps.pkl")
    assert latest_checkpoint(tmp_path, name_prefix="other") == Checkpoint(200, tmp_path / "other_200_steps.zip", None)
    # Files torn by a save that was not atomic are skipped: a cut zip, a pickle without its end.
    whole = (tmp_path / "rl_model_100_steps.zip").read_bytes()
    (tmp_path / "rl_model_200_steps.zip").write_bytes(whole[: len(whole) // 2])
    (tmp_path / "rl_model_replay_buffer_200_steps.pkl").write_bytes(pickle.dumps(list(range(100)))[:-5])
    assert latest_checkpoint(tmp_path) == found


def test_load_checkpoint_on_policy_and_without_buffer(tmp_path):
    env = gym.make("SafetyBullet/PointGoal1-v0", obs_type="state", max_episode_steps=25)
    model = PPOLagrangian("MlpPolicy", env, n_steps=32, batch_size=32, n_epochs=1, seed=0)
    model.learn(64, callback=CheckpointCallback(save_freq=32, save_path=str(tmp_path)))
    checkpoint = latest_checkpoint(tmp_path)
    assert checkpoint is not None and checkpoint.num_timesteps == 64 and checkpoint.replay_buffer_path is None
    resumed = load_checkpoint(PPOLagrangian, checkpoint, env=env)
    resumed.learn(32, reset_num_timesteps=False)
    assert resumed.num_timesteps == 96

    agent = LatentBarrierAgent("MlpPolicy", env, seed=0, **TINY)
    agent.save(tmp_path / "agent" / "rl_model_10_steps")
    with pytest.raises(FileNotFoundError, match="save_replay_buffer=True"):
        load_checkpoint(LatentBarrierAgent, latest_checkpoint(tmp_path / "agent"), env=env)


def test_a_seed_set_after_loading_wins(tmp_path):
    env = gym.make("SafetyBullet/PointGoal1-v0", obs_type="state", max_episode_steps=25)
    LatentBarrierAgent("MlpPolicy", env, seed=0, **TINY).save(tmp_path / "model")
    loaded = LatentBarrierAgent.load(tmp_path / "model.zip", env=env)
    assert loaded._rng_states is not None  # learn(reset_num_timesteps=False) would continue the file's streams
    loaded.set_random_seed(123)
    assert loaded._rng_states is None


def test_resume_starts_the_next_episode_cost_at_zero(tmp_path):
    env = gym.make("SafetyBullet/PointGoal1-v0", obs_type="state", max_episode_steps=25)
    model = LatentBarrierAgent("MlpPolicy", env, seed=0, **TINY)
    model.learn(30)
    model.cost_tracker.running_costs[:] = 7.0  # cost of the episode open when the run stopped
    model.save(tmp_path / "model")
    loaded = LatentBarrierAgent.load(tmp_path / "model.zip", env=env)
    loaded.learn(1, reset_num_timesteps=False)  # the env is reset: the open episode is gone
    assert loaded.cost_tracker.running_costs[0] <= 1.0  # one step's cost, not 7 + it


def test_gradient_steps_minus_one_counts_the_whole_rollout():
    env = gym.make("SafetyBullet/PointGoal1-v0", obs_type="state", max_episode_steps=25)
    model = LatentBarrierAgent("MlpPolicy", env, seed=0, **{**TINY, "gradient_steps": -1})

    class StopAt(BaseCallback):
        def _on_step(self) -> bool:
            return self.model.num_timesteps != 34

    model.learn(100, callback=StopAt())
    updates = model._n_updates
    model.learn(6, reset_num_timesteps=False)
    assert model._n_updates == updates + 10  # one update per step of the 10-step rollout, not of the last 6


def test_save_after_a_subprocess_env_was_closed(tmp_path):
    env = make_vec_env(
        lambda: gym.make("SafetyBullet/PointGoal1-v0", obs_type="state", max_episode_steps=25),
        n_envs=2,
        vec_env_cls=SubprocVecEnv,
        wrapper_class=ResetStateRecorder,
    )
    model = LatentBarrierAgent("MlpPolicy", env, seed=0, **TINY)
    model.learn(10)
    model.save(tmp_path / "open")
    assert LatentBarrierAgent.load(tmp_path / "open.zip")._rng_states["envs"] is not None
    env.close()  # as rl_zoo3 does before its final save
    model.save(tmp_path / "closed")
    assert LatentBarrierAgent.load(tmp_path / "closed.zip")._rng_states["envs"] is None


def test_seeded_reset_records_the_seeded_generator():
    env = ResetStateRecorder(gym.make("SafetyBullet/PointGoal1-v0", obs_type="state"))
    first, _ = env.reset(seed=5)
    state = env.rng_state_for_resume(at_episode_start=True)
    other = ResetStateRecorder(gym.make("SafetyBullet/PointGoal1-v0", obs_type="state"))
    other.reset(seed=99)
    other.set_next_reset_rng_state(state)
    replayed, _ = other.reset(seed=99)  # the saved state wins over the seed
    np.testing.assert_array_equal(replayed, first)
