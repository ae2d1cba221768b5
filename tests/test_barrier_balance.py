"""The barrier-balance benchmark on a tiny agent's checkpoints: its arithmetic and the replay rows it reads."""

import json
import math
import sys
from pathlib import Path

import pytest
import torch as th
from stable_baselines3.common.callbacks import CheckpointCallback
from test_agent import TINY, AlwaysUnsafeDotEnv

from sb3_latent_barrier import LatentBarrierAgent

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

import barrier_balance  # noqa: E402


def trained_run(tmp_path: Path, safety_mode: str) -> Path:
    """A tiny run checkpointed every 60 steps with its replay buffer; its checkpoints folder."""
    model = LatentBarrierAgent("MlpPolicy", AlwaysUnsafeDotEnv(), safety_mode=safety_mode, seed=0, **TINY)
    folder = tmp_path / safety_mode
    model.learn(180, callback=CheckpointCallback(60, str(folder), save_replay_buffer=True))
    return folder


@pytest.mark.parametrize("safety_mode", ["barrier", "none"])
def test_barrier_balance_measures_each_checkpoint_on_the_rows_it_had(safety_mode, tmp_path):
    folder = trained_run(tmp_path, safety_mode)
    out = tmp_path / "balance.json"
    checkpoints = sorted(folder.glob("rl_model_*_steps.zip"))
    assert len(checkpoints) == 3
    barrier_balance.main(
        [
            "--checkpoints",
            *map(str, checkpoints),
            "--replay-buffer",
            str(folder / "rl_model_replay_buffer_180_steps.pkl"),
            "--batches",
            "2",
            "--json",
            str(out),
        ]
    )
    result = json.loads(out.read_text())
    entries = result["checkpoints"]
    assert [entry["num_timesteps"] for entry in entries] == [60, 120, 180]
    for entry in entries:
        assert entry["safety_mode"] == safety_mode and entry["barrier_weight"] == 1.0
        assert entry["return_grad_norm"] > 0.0 and entry["return_spread"] >= 0.0
        assert -1.0 <= entry["cosine"] <= 1.0
        # Every real step costs (not an episode's first row): most start states' labels are unsafe.
        assert entry["unsafe_fraction"] > 0.5 / (TINY["imagination_horizon"] + 1)
    if safety_mode == "none":  # the barrier's decrease term does not reach the actor
        assert all(entry["barrier_grad_norm"] == 0.0 and entry["barrier_over_return"] == 0.0 for entry in entries)
    else:
        assert all(entry["barrier_grad_norm"] > 0.0 for entry in entries)
        for entry in entries:
            assert entry["barrier_over_return"] == pytest.approx(
                entry["barrier_grad_norm"] / entry["return_grad_norm"], rel=0.5
            )  # a mean of ratios against a ratio of means over 2 batches
    # One batch, by hand: the gradient norms of the two parts of the actor's loss.
    model = LatentBarrierAgent.load(checkpoints[-1], device="cpu")
    model.load_replay_buffer(folder / "rl_model_replay_buffer_180_steps.pkl")
    single = barrier_balance.balance(model, batches=1, seed=3)
    assert single["barrier_over_return"] == pytest.approx(single["barrier_grad_norm"] / single["return_grad_norm"])
    assert model.return_scale is None  # a measurement leaves the model's running state alone


@pytest.mark.parametrize("predicted_cost", [0.0, 1.0])
def test_barrier_balance_splits_the_decrease_term_at_safe_to_safe_transitions(predicted_cost, tmp_path, monkeypatch):
    folder = trained_run(tmp_path, "barrier")
    model = LatentBarrierAgent.load(folder / "rl_model_180_steps.zip", device="cpu")
    model.load_replay_buffer(folder / "rl_model_replay_buffer_180_steps.pkl")
    # Every label from a predictor that calls all latents safe (0) or unsafe (1); a margin every transition misses.
    model.barrier_start_labels, model.barrier_margin = "predicted", 1.0
    monkeypatch.setattr(model, "predict_cost", lambda features: th.full(features.shape[:-1], predicted_cost))
    entry = barrier_balance.balance(model, batches=1, seed=3)
    assert entry["barrier_grad_norm"] > 0.0
    if predicted_cost == 0.0:  # the whole decrease term is on safe-to-safe transitions
        assert entry["safe_violation_rate"] == 1.0 and entry["safe_decrease_share"] == pytest.approx(1.0)
        assert entry["expected_safe_violation_rate"] == 1.0
        assert entry["safe_grad_share"] == pytest.approx(1.0, rel=1e-4)
        assert entry["safe_cosine"] == pytest.approx(entry["cosine"], abs=1e-4)
    else:  # no safe-to-safe transition: none of the push comes from one
        assert math.isnan(entry["safe_violation_rate"]) and math.isnan(entry["expected_safe_violation_rate"])
        assert entry["safe_decrease_share"] == 0.0 and entry["safe_grad_share"] == 0.0 and entry["safe_cosine"] == 0.0


def test_barrier_balance_reads_the_expected_next_latent_as_the_model_does(tmp_path, monkeypatch):
    folder = trained_run(tmp_path, "barrier")
    model = LatentBarrierAgent.load(folder / "rl_model_180_steps.zip", device="cpu")
    model.load_replay_buffer(folder / "rl_model_replay_buffer_180_steps.pkl")
    model.barrier_start_labels = "predicted"
    monkeypatch.setattr(model, "predict_cost", lambda features: th.zeros(features.shape[:-1]))
    sampled = barrier_balance.balance(model, batches=1, seed=3)
    model.barrier_next_state = "expected"
    expected = barrier_balance.balance(model, batches=1, seed=3)
    # Trained at the expectation, the hinge the model uses is the one the extra column reads.
    assert expected["safe_violation_rate"] == expected["expected_safe_violation_rate"]
    assert 0.0 <= sampled["expected_safe_violation_rate"] <= 1.0
    assert sampled["safe_violation_rate"] != sampled["expected_safe_violation_rate"]


def test_buffer_as_of_keeps_the_rows_stored_by_a_checkpoint(tmp_path):
    folder = trained_run(tmp_path, "barrier")
    model = LatentBarrierAgent.load(folder / "rl_model_60_steps.zip", device="cpu")
    model.load_replay_buffer(folder / "rl_model_replay_buffer_60_steps.pkl")
    at_60 = model.replay_buffer.positions.tolist()
    model.load_replay_buffer(folder / "rl_model_replay_buffer_180_steps.pkl")
    # Each 20-step episode adds a first-observation row: 180 steps and 9 episodes.
    assert model.replay_buffer.positions.tolist() == [180 + 9]
    barrier_balance.buffer_as_of(model.replay_buffer, 60)
    assert model.replay_buffer.positions.tolist() == at_60 and model.replay_buffer.pos == at_60[0]
    # Chunks start only where they end by then: the sampler never reads a later row.
    assert model.replay_buffer._valid_start_counts().tolist() == [at_60[0] - TINY["sequence_length"] + 1]
    with pytest.raises(ValueError, match=r"env 0 holds 60 steps, fewer than the 120 per env of a checkpoint at 120"):
        barrier_balance.buffer_as_of(model.replay_buffer, 120)
    model.replay_buffer.full_streams[:] = True
    with pytest.raises(ValueError, match="The replay buffer has wrapped"):
        barrier_balance.buffer_as_of(model.replay_buffer, 60)
    with pytest.raises(ValueError, match=r"not named as SB3's CheckpointCallback names models"):
        barrier_balance.checkpoint_steps(Path("agent.zip"))


def test_batch_means_leave_out_the_batches_where_a_ratio_is_undefined():
    assert barrier_balance.mean_over_defined([1.0, float("nan"), 3.0]) == 2.0
    assert barrier_balance.mean_over_defined([0.5]) == 0.5
    assert math.isnan(barrier_balance.mean_over_defined([float("nan"), float("nan")]))
