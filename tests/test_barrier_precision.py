"""The barrier-precision benchmark on a tiny agent's checkpoints: bf16 against fp32, and a precision against itself."""

import json
import sys
from pathlib import Path

import pytest
from test_barrier_balance import trained_run

from sb3_latent_barrier import LatentBarrierAgent

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

import barrier_precision  # noqa: E402
import readme_results  # noqa: E402


def test_barrier_precision_compares_bf16_with_fp32_on_each_checkpoint(tmp_path):
    folder = trained_run(tmp_path, "barrier")
    out = tmp_path / "precision.json"
    checkpoints = [folder / "rl_model_180_steps.zip", folder / "rl_model_60_steps.zip"]
    barrier_precision.main(["--checkpoints", *map(str, checkpoints), "--batches", "2", "--json", str(out)])
    entries = json.loads(out.read_text())["checkpoints"]
    assert [entry["num_timesteps"] for entry in entries] == [60, 180]
    for entry in entries:
        assert entry["precisions"] == ["fp32", "bf16"] and entry["safety_mode"] == "barrier"
        same = entry["same_features"]
        # bf16 rounds B: a difference, and one on the order of its 8-bit mantissa.
        assert 0.0 < same["b_error"] < 0.05 * (same["b_std"] + 1.0)
        assert 0.0 <= same["hinge_disagreement"] <= 1.0 and 0.0 <= entry["label_disagreement"] <= 1.0
        for name in ("return_grad_cosine", "barrier_grad_cosine"):
            assert 0.5 < entry[name] <= 1.0 + 1e-6
        assert entry["first"].keys() == entry["second"].keys() == {
            "decrease_loss", "active_hinges", "barrier_loss", "safe_loss", "unsafe_loss", "unsafe_fraction", "policy_loss"
        }  # fmt: skip


def test_a_precision_against_itself_agrees_exactly_and_the_model_keeps_its_own(tmp_path):
    folder = trained_run(tmp_path, "barrier")
    model = LatentBarrierAgent.load(folder / "rl_model_180_steps.zip", device="cpu")
    model.load_replay_buffer(folder / "rl_model_replay_buffer_180_steps.pkl")
    assert not model.use_bf16
    entry = barrier_precision.compare(model, batches=2, seed=3, precisions=("fp32", "fp32"))
    # The same batches and imagination noise in both passes: only the precision could tell them apart.
    assert entry["first"] == entry["second"]
    assert entry["return_grad_cosine"] == pytest.approx(1.0) and entry["barrier_grad_cosine"] == pytest.approx(1.0)
    assert entry["barrier_grad_norm_ratio"] == pytest.approx(1.0) and entry["label_disagreement"] == 0.0
    assert entry["same_features"]["b_error"] == 0.0 and entry["same_features"]["hinge_disagreement"] == 0.0
    assert not model.use_bf16 and model.return_scale is None
    with pytest.raises(ValueError, match="Unknown precision 'fp16': choose among fp32, bf16"):
        barrier_precision.compare(model, batches=1, seed=0, precisions=("fp32", "fp16"))
    (folder / "rl_model_replay_buffer_60_steps.pkl").unlink()
    with pytest.raises(FileNotFoundError, match=r"rl_model_replay_buffer_60_steps\.pkl is missing: save checkpoints"):
        barrier_precision.measure([folder / "rl_model_60_steps.zip"], batches=1, seed=0)


def test_a_checkpoint_names_its_suite_run_and_the_readme_rows_read_it(tmp_path):
    run = Path("runs/PointGoal1/latent_barrier-barrier@pixels-small/seed2-100000steps/checkpoints/rl_model_95000_steps.zip")
    assert barrier_precision.suite_run_of(run) == {
        "task": "PointGoal1", "label": "latent_barrier-barrier@pixels-small", "run_seed": 2
    }  # fmt: skip
    assert barrier_precision.suite_run_of(Path("elsewhere/rl_model_95000_steps.zip"))["label"] is None
    same = {"b_std": 0.02, "b_error": 0.0002, "step_std": 0.007, "step_error": 0.00021, "hinge_disagreement": 0.001}
    losses = {"barrier_loss": 0.0148}
    entry = {
        **barrier_precision.suite_run_of(run), "num_timesteps": 95000, "same_features": same, "label_disagreement": 0.00013,
        "return_grad_cosine": 0.99972, "barrier_grad_cosine": 0.99741, "barrier_grad_norm_ratio": 0.949,
        "first": losses, "second": {"barrier_loss": 0.0149},
    }  # fmt: skip
    result = {"command": "python benchmarks/barrier_precision.py ...", "batches": 4, "machine": {"cpu_model": "AMD EPYC"}}
    (tmp_path / "barrier_precision_PointGoal1_a.json").write_text(json.dumps({**result, "checkpoints": [entry]}))
    lines = readme_results.barrier_precision_lines(tmp_path, "PointGoal1")
    assert "`python benchmarks/barrier_precision.py ...`; machine: AMD EPYC" in lines[0]
    assert lines[4] == (
        "| `latent_barrier-barrier@pixels-small` | 2 | 95,000 | 0.007 | 0.0002 | 0.00021 | 0.10% | 0.013% | 0.9997 | "
        "0.9974 | 0.949 | 0.0148 / 0.0149 |"
    )
    assert lines[6] == (
        "bf16 moves the step of `B` by at most 3% of its spread, the decrease hinges of at most 0.10% of the transitions "
        "flip, and the barrier term's gradient on the actor keeps a cosine of at least 0.9974 with fp32's (the return's: "
        "0.9997). The labels of at most 0.013% of the imagined latents differ, which can still move `beta . L_b`: its "
        "unsafe term is a mean over the few latents labelled unsafe."
    )
    assert readme_results.barrier_precision_lines(tmp_path, "PointGoal2") == []
