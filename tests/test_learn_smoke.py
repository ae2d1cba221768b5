"""benchmarks/learn_smoke.py: the ``--model-size`` presets and how the JSON records the sizes of a built agent."""

import inspect
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "benchmarks"))

from learn_smoke import MODEL_SIZES, make_env, model_sizes  # noqa: E402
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
