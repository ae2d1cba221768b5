"""The update-throughput benchmark end to end at ``--tiny`` sizes: its JSON schema and arithmetic, not its speed."""

import copy
import json
import math
import os
import pickle
import shutil
import statistics
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch as th

import torch.nn.functional as F
from test_agent import TINY, DotEnv

from sb3_latent_barrier import LatentBarrierAgent
from sb3_latent_barrier.agent import bf16_supported
from sb3_latent_barrier.world_model import ConvDecoder, ConvEncoder, normalize_image

BENCHMARK = Path(__file__).resolve().parents[1] / "benchmarks" / "update_throughput.py"

TOP_LEVEL_NUMBERS = (
    "s_per_update",
    "s_per_update_fp32",
    "gflop_per_update",
    "achieved_gflops",
    "peak_bf16_matmul_gflops",
    "peak_fp32_matmul_gflops",
    "policy_step_ms",
    "policy_step_mflop",
    "policy_step_gflops",
    "learn_env_steps_per_s",
    "replay_bytes_per_step",
)
SIZE_NUMBERS = (
    "s_per_update",
    "s_per_update_fp32",
    "gflop_per_update",
    "achieved_gflops",
    "achieved_gflops_fp32",
    "policy_step_ms",
    "policy_step_mflop",
    "policy_step_gflops",
    "replay_bytes_per_step",
    "speedup_vs_reference",
    "speedup_fp32_vs_reference",
    "gflop_over_reference",
)


def _positive_finite(value: object) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value) and value > 0


def test_tiny_benchmark_writes_complete_consistent_json(tmp_path: Path) -> None:
    """Every documented figure is present, finite and positive, and the derived ones follow from the measured ones."""
    out, policy_profile = tmp_path / "update_throughput.json", tmp_path / "policy_profile.txt"
    completed = subprocess.run(
        [sys.executable, str(BENCHMARK), "--tiny", "--json", str(out), "--policy-profile", str(policy_profile)],
        capture_output=True,
        text=True,
        timeout=900,  # a guard against a hang, not a speed check: alone it takes about a minute, on a loaded machine several
    )
    assert completed.returncode == 0, completed.stderr[-3000:]
    results = json.loads(out.read_text())

    for key in TOP_LEVEL_NUMBERS:
        assert _positive_finite(results[key]), (key, results[key])
    assert math.isclose(results["achieved_gflops"], results["gflop_per_update"] / results["s_per_update"], rel_tol=1e-9)
    assert math.isclose(
        results["achieved_over_peak_bf16"], results["achieved_gflops"] / results["peak_bf16_matmul_gflops"], rel_tol=1e-9
    )
    peak = results["peak_bf16_matmul_gflops" if results["machine"]["bf16_autocast"] else "peak_fp32_matmul_gflops"]
    assert math.isclose(results["achieved_over_peak"], results["achieved_gflops"] / peak, rel_tol=1e-9)
    assert results["tiny"] is True
    # bf16 is timed on a smaller matmul where the CPU has no fast bf16 (one 2048^3 takes minutes there)
    assert results["peak_bf16_matmul_size"] == (2048 if bf16_supported(th.device("cpu")) else 512)
    for key in ("minor_page_faults_per_update", "kernel_s_per_update"):
        assert math.isfinite(results[key]) and results[key] >= 0, (key, results[key])
    assert set(results["sizes"]) == {"reference", "default"}
    assert results["headline_size"] == "reference"

    for name, entry in results["sizes"].items():
        for key in SIZE_NUMBERS:
            assert _positive_finite(entry[key]), (name, key, entry[key])
        assert math.isclose(entry["achieved_gflops"], entry["gflop_per_update"] / entry["s_per_update"], rel_tol=1e-9)
        assert math.isclose(
            entry["achieved_gflops_fp32"], entry["gflop_per_update"] / entry["s_per_update_fp32"], rel_tol=1e-9
        )
        assert math.isclose(entry["policy_step_gflops"], entry["policy_step_mflop"] / entry["policy_step_ms"], rel_tol=1e-9)
        reference = entry["reference"]
        assert (reference["s_per_update"], reference["gflop_per_update"]) == (9.05, 564.0)
        assert math.isclose(entry["speedup_vs_reference"], 9.05 / entry["s_per_update"], rel_tol=1e-9)
        assert math.isclose(entry["gflop_over_reference"], entry["gflop_per_update"] / 564.0, rel_tol=1e-9)
        assert entry["s_per_update"] == sorted(entry["s_per_update_all"])[len(entry["s_per_update_all"]) // 2]
        assert entry["config"]["batch_size"] == 2 and entry["config"]["sequence_length"] == 8
        assert entry["retain_cpu_memory"] is True
    # The longer horizon of the reference sizes is more work on the same nets and batch.
    assert results["sizes"]["reference"]["gflop_per_update"] > results["sizes"]["default"]["gflop_per_update"]
    for key in ("s_per_update", "gflop_per_update", "policy_step_ms", "policy_step_mflop", "policy_step_gflops"):
        assert results[key] == results["sizes"]["reference"][key]
    # acting is the same nets at both sizes (they differ in the update's horizon only)
    assert math.isclose(results["sizes"]["default"]["policy_step_mflop"], results["policy_step_mflop"], rel_tol=1e-9)
    # the profile of the headline size's acting: its 20 calls (--tiny) and the encoder's convolutions
    table = policy_profile.read_text()
    assert table.startswith("20 calls of policy.step at batch 1") and "convolution" in table

    learn = results["learn_config"]
    assert learn["env_id"] == "SafetyBullet/PointGoal1-v0"
    assert learn["updates_in_timed_steps"] >= 1
    assert math.isclose(results["learn_env_steps_per_s"], learn["timed_agent_steps"] / learn["seconds"], rel_tol=1e-9)

    machine = results["machine"]
    for key in ("cpu_model", "torch_threads", "torch_version", "bf16_autocast"):
        assert key in machine, key
    assert machine["torch_threads"] == results["settings"]["threads"]
    assert isinstance(machine["bf16_autocast"], bool)


def test_decoder_first_layer_as_matmul_is_the_transposed_convolution():
    """The decoder computes its 1 x 1-input transposed convolution as a matmul: same values, same gradients."""
    th.manual_seed(0)
    decoder = ConvDecoder(40, (3, 64, 64), depth=4)
    features = th.randn(5, 40, requires_grad=True)
    fast = decoder(features)
    (fast_grad,) = th.autograd.grad(fast.square().sum(), features)
    plain = decoder.net(decoder.input_layer(features).view(-1, 32 * 4, 1, 1))
    (plain_grad,) = th.autograd.grad(plain.square().sum(), features)
    th.testing.assert_close(fast, plain)
    th.testing.assert_close(fast_grad, plain_grad)


def _plain_encoder(encoder: ConvEncoder, images: th.Tensor) -> th.Tensor:
    hidden = normalize_image(images)
    for conv in encoder.net[::2][:4]:
        hidden = F.relu(F.conv2d(hidden, conv.weight.contiguous(), conv.bias, stride=2))
    return hidden.flatten(1)


def _plain_decoder(decoder: ConvDecoder, features: th.Tensor) -> th.Tensor:
    hidden = decoder.input_layer(features).view(features.shape[0], -1, 1, 1)
    layers = decoder.net[::2]
    for index, deconv in enumerate(layers):
        hidden = F.conv_transpose2d(hidden, deconv.weight.contiguous(), deconv.bias, stride=2)
        hidden = F.relu(hidden) if index < len(layers) - 1 else hidden
    return hidden


def test_channels_last_convolutions_compute_the_plain_nchw_ones():
    """Encoder and decoder keep their convolutions channels-last for speed: the same values and gradients as
    plain NCHW convolutions, outputs in the usual NCHW order, and state dicts interchangeable with NCHW ones."""
    th.manual_seed(0)
    encoder, decoder = ConvEncoder((3, 64, 64), depth=4), ConvDecoder(40, (3, 64, 64), depth=4)
    assert all(conv.weight.is_contiguous(memory_format=th.channels_last) for conv in encoder.net[::2][:4])
    images = th.randint(0, 256, (3, 3, 64, 64), dtype=th.uint8)
    features = th.randn(3, 40)
    for module, output, plain in (
        (encoder, encoder(images), _plain_encoder(encoder, images)),
        (decoder, decoder(features), _plain_decoder(decoder, features)),
    ):
        assert output.is_contiguous()
        th.testing.assert_close(output, plain)
        grads = th.autograd.grad(output.square().sum(), list(module.parameters()))
        plain_grads = th.autograd.grad(plain.square().sum(), list(module.parameters()))
        for grad, plain_grad in zip(grads, plain_grads, strict=True):
            th.testing.assert_close(grad, plain_grad)
    # A state dict of NCHW tensors (as saved before) loads into the channels-last modules unchanged.
    nchw = {key: value.contiguous() for key, value in encoder.state_dict().items()}
    fresh = ConvEncoder((3, 64, 64), depth=4)
    fresh.load_state_dict(nchw)
    th.testing.assert_close(fresh(images), encoder(images), rtol=0, atol=0)
    assert fresh.net[0].weight.is_contiguous(memory_format=th.channels_last)


def test_decoder_speed_benchmark_writes_its_json(tmp_path):
    """benchmarks/decoder_speed.py end to end on the layer alone (schema and arithmetic, not speed)."""
    out = tmp_path / "decoder_speed.json"
    script = Path(__file__).resolve().parents[1] / "benchmarks" / "decoder_speed.py"
    arguments = ["--skip-update", "--frames", "4", "--repeats", "2", "--json", str(out)]
    subprocess.run([sys.executable, str(script), *arguments], check=True, capture_output=True)
    results = json.loads(out.read_text())
    assert set(results["layer"]) == {"transposed_conv", "matmul"} and all(len(v) == 2 for v in results["layer"].values())
    medians = {name: sorted(values)[0] / 2 + sorted(values)[1] / 2 for name, values in results["layer"].items()}
    assert math.isclose(results["layer_speedup"], medians["transposed_conv"] / medians["matmul"])
    assert "update" not in results


@pytest.mark.parametrize("precision", ["bf16", "fp32"])
def test_conv_layout_speed_benchmark_writes_its_json(tmp_path, precision):
    """benchmarks/conv_layout_speed.py on the layers alone (schema and arithmetic, not speed)."""
    sys.path.insert(0, str(BENCHMARK.parent))
    import conv_layout_speed

    out = tmp_path / "conv_layout_speed.json"
    argv = ["--frames", "2", "--repeats", "2", "--skip-update", "--precision", precision, "--json", str(out)]
    results = conv_layout_speed.main(argv)
    assert json.loads(out.read_text()) == json.loads(json.dumps(results))
    assert results["bf16_autocast"] is (precision == "bf16") and results["settings"]["precision"] == precision
    assert list(results["layers"]) == ["encoder1", "encoder2", "encoder3", "encoder4", "decoder2", "decoder3", "decoder4"]
    # encoder1 at 2 frames: a 3 -> 32 channel 4 x 4 convolution onto 31 x 31, forward and weight gradient only
    assert math.isclose(results["layers"]["encoder1"]["gflop_forward_backward"], 2 * 2 * 2 * 31 * 31 * 32 * 3 * 16 / 1e9)
    for row in results["layers"].values():
        medians = {layout: statistics.median(row["seconds"][layout]) for layout in ("nchw", "channels_last")}
        assert all(len(values) == 2 for values in row["seconds"].values())
        assert math.isclose(row["speedup"], medians["nchw"] / medians["channels_last"])
        for layout, seconds in medians.items():
            assert math.isclose(row["gflops"][layout], row["gflop_forward_backward"] / seconds)
    assert "update" not in results and results["peak_bf16_matmul_gflops"] > 0 and results["peak_fp32_matmul_gflops"] > 0


def test_conv_layout_switch_computes_the_same_and_restores_channels_last():
    sys.path.insert(0, str(BENCHMARK.parent))
    from conv_layout_speed import nchw_layout

    th.manual_seed(0)
    encoder, decoder = ConvEncoder((3, 64, 64), depth=4), ConvDecoder(40, (3, 64, 64), depth=4)
    images, features = th.randint(0, 256, (2, 3, 64, 64), dtype=th.uint8), th.randn(2, 40)
    fast = encoder(images), decoder(features)
    with nchw_layout([encoder, decoder]):
        weight = encoder.net[0].weight
        assert weight.is_contiguous() and not weight.is_contiguous(memory_format=th.channels_last)
        plain = encoder(images), decoder(features)
    for fast_output, plain_output in zip(fast, plain, strict=True):
        th.testing.assert_close(fast_output, plain_output)
    assert encoder.net[0].weight.is_contiguous(memory_format=th.channels_last)
    assert decoder.net[2].weight.is_contiguous(memory_format=th.channels_last)
    assert decoder.net[0].weight.is_contiguous()  # the matmul layer keeps its plain layout


needs_cxx = pytest.mark.skipif(
    shutil.which(os.environ.get("CXX", "g++")) is None, reason="torch.compile on CPU needs $CXX or g++"
)


@needs_cxx
def test_compile_speed_benchmark_writes_its_json(tmp_path):
    """benchmarks/compile_speed.py on a tiny agent, its one-function group (schema and arithmetic, not speed; the
    other groups split what ``torch_compile=True`` compiles, which the test after the next one compiles)."""
    sys.path.insert(0, str(BENCHMARK.parent))
    import compile_speed

    out = tmp_path / "compile_speed.json"
    threads = th.get_num_threads()
    try:
        results = compile_speed.main(["--tiny", "--groups", "actor_sample", "--repeats", "2", "--json", str(out)])
    finally:
        th.set_num_threads(threads)
    assert json.loads(out.read_text()) == json.loads(json.dumps(results))
    assert list(results["groups"]) == ["actor_sample"]
    entry = results["groups"]["actor_sample"]
    assert entry["functions"] == ["Actor.sample"]
    medians = {variant: statistics.median(values) for variant, values in entry["s_per_update_all"].items()}
    assert all(len(values) == 2 for values in entry["s_per_update_all"].values())
    assert medians == entry["s_per_update"]
    assert math.isclose(entry["speedup"], medians["eager"] / medians["compiled"])
    saving = medians["eager"] - medians["compiled"]
    if saving > 0:
        assert math.isclose(entry["updates_to_repay"], entry["compile_s"] / saving)
    else:
        assert entry["updates_to_repay"] is None


def test_compile_speed_groups_partition_what_torch_compile_compiles():
    sys.path.insert(0, str(BENCHMARK.parent))
    import compile_speed

    model = LatentBarrierAgent("CnnPolicy", DotEnv(), seed=0, **TINY)
    names = {group: compile_speed.group_targets(model, group) for group in compile_speed.GROUPS}
    keys = {group: [(id(owner), name) for owner, name in targets] for group, targets in names.items()}
    parts = keys["rssm_step"] + keys["heads"] + keys["conv"]
    assert sorted(parts) == sorted(keys["torch_compile"])
    assert len(set(parts)) == len(parts) == len(model.policy.compile_targets())
    heads = [f"{type(owner).__name__}.{name}" for owner, name in names["heads"]]
    assert heads == ["Sequential.forward"] * 3 + ["Critic.forward"] * 4 + ["BarrierNetwork.forward"]
    assert [name for _, name in names["rssm_step"]] == ["recurrent", "prior", "posterior"]
    assert names["actor_sample"] == [(model.policy.actor, "sample")]
    with pytest.raises(ValueError, match="Unknown group 'all': use one of rssm_step"):
        compile_speed.group_targets(model, "all")


@needs_cxx
def test_torch_compile_trains_like_eager_and_leaves_plain_modules(tmp_path):
    """``torch_compile=True``: the same weights as eager after a few updates (fp32), compiled graphs actually run,
    compiled functions installed only inside the updates, and a save / load that acts the same."""
    settings = {**TINY, "learning_starts": 40, "train_freq": 20, "gradient_steps": 1}
    models = {}
    th._dynamo.utils.counters.clear()
    for compiled in (False, True):
        model = LatentBarrierAgent("CnnPolicy", DotEnv(), seed=0, torch_compile=compiled, **settings)
        model.learn(80)
        models[compiled] = model
        graphs = th._dynamo.utils.counters["stats"]["unique_graphs"]
        assert graphs > 0 if compiled else graphs == 0
    eager, compiled_model = models[False], models[True]
    assert compiled_model._compiled_functions is not None
    assert len(compiled_model._compiled_functions) == len(compiled_model.policy.compile_targets()) == 13
    for owner, name in compiled_model.policy.compile_targets():
        assert name not in vars(owner)  # back to the plain methods outside the updates
    assert eager._n_updates == compiled_model._n_updates == 2
    for (name, value), (_, compiled_value) in zip(
        eager.policy.state_dict().items(), compiled_model.policy.state_dict().items(), strict=True
    ):
        th.testing.assert_close(compiled_value, value, rtol=1e-4, atol=1e-5, msg=name)

    path = tmp_path / "compiled.zip"
    compiled_model.save(path)
    loaded = LatentBarrierAgent.load(path)
    assert loaded.torch_compile and loaded._compiled_functions is None
    observation = DotEnv().reset(seed=1)[0]
    action, _ = compiled_model.predict(observation, deterministic=True)
    loaded_action, _ = loaded.predict(observation, deterministic=True)
    np.testing.assert_allclose(loaded_action, action)


@needs_cxx
def test_torch_compile_copies_compile_their_own_and_a_failed_update_restores_the_modules():
    settings = {**TINY, "learning_starts": 40, "train_freq": 20, "gradient_steps": 1}
    model = LatentBarrierAgent("CnnPolicy", DotEnv(), seed=0, torch_compile=True, **settings)
    model.learn(60)
    assert model._compiled_functions is not None
    model.env = None  # an SB3 agent deep-copies without its env
    copied = copy.deepcopy(model)
    assert copied._compiled_functions is None and model._compiled_functions is not None
    assert pickle.loads(pickle.dumps(model))._compiled_functions is None

    def failing_step(samples):
        for owner, name in copied.policy.compile_targets():
            assert callable(vars(owner)[name])  # installed for the update
        raise RuntimeError("update failed")

    copied.train_step = failing_step
    with pytest.raises(RuntimeError, match="update failed"):
        copied.train(1, settings["batch_size"])
    # compiled for the copy's own modules, and removed again although the update raised
    for (owner, _, _), (target, name) in zip(copied._compiled_functions, copied.policy.compile_targets(), strict=True):
        assert owner is target and name not in vars(owner)


def test_torch_compile_without_a_cpu_compiler_is_refused(monkeypatch):
    monkeypatch.setenv("CXX", "/nonexistent/c++")
    with pytest.raises(ValueError, match=r"torch_compile=True on the CPU needs the C\+\+ compiler .*torch_compile=False"):
        LatentBarrierAgent("CnnPolicy", DotEnv(), torch_compile=True, device="cpu", **TINY)
    LatentBarrierAgent("CnnPolicy", DotEnv(), torch_compile=False, device="cpu", **TINY)


def test_decoder_precision_benchmark_writes_its_json_and_restores_the_decoder(tmp_path):
    """benchmarks/decoder_precision.py on a tiny agent (schema and arithmetic, not speed), and its fp32 wrapper."""
    sys.path.insert(0, str(BENCHMARK.parent))
    import decoder_precision

    out = tmp_path / "decoder_precision.json"
    threads = th.get_num_threads()
    try:
        results = decoder_precision.main(["--tiny", "--layers", "2", "2,6", "--repeats", "2", "--json", str(out)])
        with pytest.raises(SystemExit, match="transposed convolutions are at \\[2, 4, 6\\]"):
            decoder_precision.main(["--tiny", "--layers", "3"])
        with pytest.raises(SystemExit, match="give comma-separated layer indices"):
            decoder_precision.main(["--tiny", "--layers", "two"])
    finally:
        th.set_num_threads(threads)
    assert json.loads(out.read_text()) == json.loads(json.dumps(results))
    variants = results["variants"]
    assert list(variants) == ["all bf16", "fp32 net[2]", "fp32 net[2],net[6]"]
    assert [entry["fp32_layers"] for entry in variants.values()] == [[], [2], [2, 6]]
    for entry in variants.values():
        assert len(entry["s_per_update_all"]) == 2
        assert entry["s_per_update"] == statistics.median(entry["s_per_update_all"])
        assert math.isclose(entry["ratio"], entry["s_per_update"] / variants["all bf16"]["s_per_update"])

    # The wrapper runs its layer in fp32 under autocast, and unwrapping gives back the very same layer.
    decoder = ConvDecoder(16, (3, 64, 64), depth=4)
    layer = decoder.net[2]
    decoder_precision.use_fp32(SimpleNamespace(policy=decoder), (2,))
    assert isinstance(decoder.net[2], decoder_precision.Fp32Layer) and decoder.net[2].layer is layer
    assert decoder_precision.transposed_layers(decoder) == [2, 4, 6]  # a wrapped layer is still one of them
    with th.autocast("cpu", dtype=th.bfloat16):
        assert decoder.net[2](th.zeros(1, 16, 5, 5, dtype=th.bfloat16)).dtype == th.float32
        assert layer(th.zeros(1, 16, 5, 5)).dtype == th.bfloat16
    decoder_precision.use_fp32(SimpleNamespace(policy=decoder), ())
    assert decoder.net[2] is layer
