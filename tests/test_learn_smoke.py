"""benchmarks/learn_smoke.py: the ``--model-size`` presets and how the JSON records the sizes of a built agent."""

import inspect
import json
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "benchmarks"))

from learn_smoke import MODEL_SIZES, main, make_env, model_sizes  # noqa: E402
from stable_baselines3.common.vec_env import VecTransposeImage  # noqa: E402

from sb3_latent_barrier import LatentBarrierAgent  # noqa: E402
from sb3_latent_barrier.policies import LatentBarrierPolicy  # noqa: E402


def test_paper_model_size_is_the_agents_default():
    defaults = inspect.signature(LatentBarrierPolicy.__init__).parameters
    assert MODEL_SIZES["paper"] == {name: defaults[name].default for name in MODEL_SIZES["paper"]}
    assert MODEL_SIZES["small"] != MODEL_SIZES["paper"]


@pytest.mark.parametrize("size", sorted(MODEL_SIZES))
def test_model_sizes_reads_the_built_policy(size):
    env = VecTransposeImage(make_env("SafetyBullet/PointGoal1-v0", seed=0))
    model = LatentBarrierAgent("CnnPolicy", env, policy_kwargs=dict(MODEL_SIZES[size]), buffer_size=100, device="cpu")
    assert model_sizes(model) == MODEL_SIZES[size]
    env.close()


def test_training_refuses_to_overwrite_a_finished_run(tmp_path, monkeypatch, capsys):
    (tmp_path / "learn_smoke.json").write_text(json.dumps({"safety_predictor_auc": 0.95}))
    monkeypatch.setattr(sys, "argv", ["learn_smoke.py", "--out", str(tmp_path)])
    with pytest.raises(SystemExit):
        main()
    error = capsys.readouterr().err
    assert "already holds a finished run" in error and "--evaluate-only" in error
    assert json.loads((tmp_path / "learn_smoke.json").read_text()) == {"safety_predictor_auc": 0.95}
