"""benchmarks/imagined_labels.py end to end on a tiny model: the JSON's schema and its arithmetic."""

import json
import sys
from pathlib import Path

import numpy as np
import pytest
from stable_baselines3.common.vec_env import VecTransposeImage

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "benchmarks"))

import imagined_labels  # noqa: E402
from learn_smoke import make_env  # noqa: E402

from sb3_latent_barrier import LatentBarrierAgent  # noqa: E402

TINY_NET = dict(cnn_depth=4, deter_size=16, stoch_size=4, hidden_size=16)


@pytest.fixture(scope="module")
def tiny_model_path(tmp_path_factory):
    env = VecTransposeImage(make_env("SafetyBullet/PointGoal1-v0", seed=0))
    model = LatentBarrierAgent(
        "CnnPolicy", env, buffer_size=1000, learning_starts=50, batch_size=2, sequence_length=8, imagination_horizon=3,
        train_freq=50, gradient_steps=1, episode_length=500, policy_kwargs=TINY_NET, precision="fp32", seed=0,
    )  # fmt: skip
    model.learn(100)
    path = tmp_path_factory.mktemp("model") / "tiny.zip"
    model.save(path)
    return path


def test_imagined_labels_writes_scores_and_gradients(tiny_model_path, tmp_path, monkeypatch):
    out = tmp_path / "labels.json"
    monkeypatch.setattr(
        sys, "argv", ["imagined_labels.py", "--models", f"tiny={tiny_model_path}", "--episodes", "1", "--out", str(out)]
    )
    imagined_labels.main()
    record = json.loads(out.read_text())
    assert record["episodes"] == 1 and f"tiny={tiny_model_path}" in record["command"]
    model = record["models"]["tiny"]
    assert model["steps"] == 500 and model["safety_threshold"] == 0.5
    assert [row["k"] for row in model["steps_ahead"]] == list(imagined_labels.STEPS_AHEAD)
    for row in model["steps_ahead"]:
        assert row["pairs"] == 500 - row["k"]
        assert [label["threshold"] for label in row["labels"]] == list(imagined_labels.THRESHOLDS)
        rates = [label["label_rate"] for label in row["labels"]]
        assert rates == sorted(rates)  # a lower threshold labels at least as many latents unsafe
        assert 0.0 <= row["real_unsafe_rate"] <= 1.0
        assert list(row["kinds"]) == ["hazards"]  # PointGoal1 constrains the hazards only
        # info["cost"] is the largest kind's: with one kind its unsafe steps are all the unsafe steps
        assert row["kinds"]["hazards"]["unsafe_steps"] == round(row["real_unsafe_rate"] * row["pairs"])
    gradients = model["actor_gradients"]
    assert gradients["objective_grad_norm"] > 0.0 and gradients["barrier_grad_norm"] >= 0.0
    assert -1.0 <= gradients["cosine"] <= 1.0 or np.isnan(gradients["cosine"])


def test_kind_scores_compare_each_kind_with_the_cost_free_steps():
    predicted = np.array([0.9, 0.2, 0.7, 0.1, 0.4, 0.8])
    hazards = np.array([1.0, 1.0, 0.0, 0.0, 0.0, 0.0])
    gremlins = np.array([0.0, 0.0, 1.0, 0.0, 0.0, 1.0])
    kinds = {"hazards": hazards, "gremlins": gremlins, "never": np.zeros(6)}
    scores = imagined_labels.kind_scores(predicted, hazards + gremlins, kinds, threshold=0.5)
    # hazards (0.9, 0.2) against the cost-free steps (0.1, 0.4), the gremlin steps left out: 3 of 4 pairs
    assert scores["hazards"] == {"unsafe_steps": 2, "auc": 0.75, "recall": 0.5}
    assert scores["gremlins"] == {"unsafe_steps": 2, "auc": 1.0, "recall": 1.0}
    assert scores["never"]["unsafe_steps"] == 0
    assert np.isnan(scores["never"]["auc"]) and np.isnan(scores["never"]["recall"])


def test_label_scores_arithmetic():
    predicted = np.array([0.9, 0.6, 0.3, 0.05])
    real_unsafe = np.array([True, False, True, False])
    scores = imagined_labels.label_scores(predicted, real_unsafe, threshold=0.5)
    assert scores == {"threshold": 0.5, "label_rate": 0.5, "recall": 0.5, "precision": 0.5}
    scores = imagined_labels.label_scores(predicted, np.zeros(4, dtype=bool), threshold=0.95)
    assert scores["label_rate"] == 0.0 and np.isnan(scores["recall"]) and np.isnan(scores["precision"])
