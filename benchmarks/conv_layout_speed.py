"""Side-by-side speed of the encoder's and decoder's convolutions in NCHW and in channels-last layout.

:class:`~sb3_latent_barrier.world_model.ConvEncoder` and :class:`~sb3_latent_barrier.world_model.ConvDecoder` keep
their convolution weights and inputs channels-last (same values). This script measures, in one process and
alternating the two layouts so that load on a shared machine hits both alike:

- ``layers``: each convolution of the reference-size encoder and decoder alone (CNN depth 32, ``--frames`` frames
  of 64 x 64), forward + backward at ``--precision`` (bf16 autocast, or fp32; ``auto``: the agent's own choice, bf16
  where the CPU has AMX / AVX-512 BF16), with its FLOP count (``FlopCounterMode``) and the achieved GFLOP/s: what the
  convolutions reach here, beside ``peak_bf16_matmul_gflops`` / ``peak_fp32_matmul_gflops``, matmuls in the same run;
- ``update``: one whole ``train_step`` of the reference-size agent of ``benchmarks/update_throughput.py`` with both
  modules switched between the layouts.

Usage::

    python benchmarks/conv_layout_speed.py --threads 2 --json benchmarks/results/conv_layout_speed.json
    python benchmarks/conv_layout_speed.py --threads 2 --precision fp32 --json /tmp/conv_layout_speed_fp32.json
"""

from __future__ import annotations

import argparse
import functools
import statistics
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

import torch as th
from torch import nn
from torch.utils.flop_counter import FlopCounterMode

sys.path.insert(0, str(Path(__file__).resolve().parent))

import update_throughput
from machine import cpu_model, load_average, report
from sb3_latent_barrier.agent import PRECISIONS, uses_bf16
from sb3_latent_barrier.world_model import ConvDecoder, ConvEncoder, normalize_image

LAYOUTS = ("nchw", "channels_last")


def _seconds(function: Callable[[], object]) -> float:
    start = time.perf_counter()
    function()
    return time.perf_counter() - start


def _set_layout(module: nn.Module, layout: str) -> None:
    memory_format = th.channels_last if layout == "channels_last" else th.contiguous_format
    for parameter in module.parameters():
        if parameter.dim() == 4:
            parameter.data = parameter.data.contiguous(memory_format=memory_format)


def _nchw_encoder_forward(self: ConvEncoder, images: th.Tensor) -> th.Tensor:
    return self.net(normalize_image(images))


def _nchw_decoder_forward(self: ConvDecoder, features: th.Tensor) -> th.Tensor:
    hidden = self.input_layer(features)
    first = self.net[0]
    assert isinstance(first, nn.ConvTranspose2d) and first.bias is not None
    _, out_channels, kernel, _ = first.weight.shape
    spatial = th.matmul(hidden, first.weight.flatten(1)).view(-1, out_channels, kernel, kernel)
    return self.net[1:](spatial + first.bias.view(1, -1, 1, 1))


def _memory_format(tensor: th.Tensor) -> th.memory_format:
    """The layout ``tensor`` is stored in: channels-last where it is that and not plainly contiguous."""
    if not tensor.is_contiguous() and tensor.is_contiguous(memory_format=th.channels_last):
        return th.channels_last
    return th.contiguous_format


@contextmanager
def nchw_layout(modules: list[nn.Module]) -> Iterator[None]:
    """Run the encoder and decoder in plain NCHW layout inside the block; every weight's own layout again after it."""
    forwards = ConvEncoder.forward, ConvDecoder.forward
    layouts = [(parameter, _memory_format(parameter)) for module in modules for parameter in module.parameters()]
    ConvEncoder.forward, ConvDecoder.forward = _nchw_encoder_forward, _nchw_decoder_forward  # type: ignore[method-assign]
    for module in modules:
        module.zero_grad(set_to_none=True)
        _set_layout(module, "nchw")
    try:
        yield
    finally:
        ConvEncoder.forward, ConvDecoder.forward = forwards  # type: ignore[method-assign]
        for module in modules:
            module.zero_grad(set_to_none=True)
        for parameter, memory_format in layouts:
            parameter.data = parameter.data.contiguous(memory_format=memory_format)


def reference_layers(depth: int = 32) -> list[tuple[str, nn.Module, tuple[int, int, int]]]:
    """``(name, convolution, input shape)`` of the reference encoder and of the decoder after its matmul layer."""
    encoder, decoder = ConvEncoder((3, 64, 64), depth=depth), ConvDecoder(230, (3, 64, 64), depth=depth)
    layers: list[tuple[str, nn.Module, tuple[int, int, int]]] = []
    shape: tuple[int, ...] = (3, 64, 64)
    for index, conv in enumerate(module for module in encoder.net if isinstance(module, nn.Conv2d)):
        layers.append((f"encoder{index + 1}", conv, (shape[0], shape[1], shape[2])))
        shape = tuple(conv(th.zeros(1, *shape)).shape[1:])
    shape = (4 * depth, 5, 5)
    for index, deconv in enumerate(module for module in list(decoder.net)[1:] if isinstance(module, nn.ConvTranspose2d)):
        layers.append((f"decoder{index + 2}", deconv, (shape[0], shape[1], shape[2])))
        shape = tuple(deconv(th.zeros(1, *shape)).shape[1:])
    return layers


def time_layers(frames: int, repeats: int, bf16: bool = True) -> dict[str, dict]:
    """Forward + backward of each convolution, under bf16 autocast or in fp32, in both layouts, alternating."""
    results: dict[str, dict] = {}
    for name, conv, shape in reference_layers():
        inputs = {layout: th.randn(frames, *shape) for layout in LAYOUTS}
        inputs["channels_last"] = inputs["channels_last"].contiguous(memory_format=th.channels_last)
        needs_input_grad = name != "encoder1"  # the first layer's input is the image
        for tensor in inputs.values():
            tensor.requires_grad_(needs_input_grad)

        def step(layout: str, conv: nn.Module = conv, inputs: dict = inputs) -> None:
            _set_layout(conv, layout)
            conv.zero_grad(set_to_none=True)  # a gradient of the other layout would be accumulated into
            with th.autocast("cpu", dtype=th.bfloat16, enabled=bf16):
                output = conv(inputs[layout])
            output.backward(th.ones_like(output))

        with FlopCounterMode(display=False) as counter:
            step("nchw")
        gflop = counter.get_total_flops() / 1e9
        for layout in LAYOUTS:
            step(layout)  # warm-up
        times: dict[str, list[float]] = {layout: [] for layout in LAYOUTS}
        for _ in range(repeats):
            for layout in LAYOUTS:
                times[layout].append(_seconds(functools.partial(step, layout)))
        medians = {layout: statistics.median(values) for layout, values in times.items()}
        results[name] = {
            "input_shape": [frames, *shape],
            "gflop_forward_backward": gflop,
            "seconds": times,
            "gflops": {layout: gflop / seconds for layout, seconds in medians.items()},
            "speedup": medians["nchw"] / medians["channels_last"],
        }
    return results


def time_update(repeats: int, seed: int, precision: str = "auto") -> dict[str, list[float]]:
    """One reference-size ``train_step`` with the encoder and decoder in each layout, alternating."""
    size = update_throughput.SIZES["reference"]
    model = update_throughput.build_agent(update_throughput.ImageEnv(), size, precision, seed)
    samples = update_throughput.synthetic_samples(size["batch_size"], size["sequence_length"], 2, model.device, seed=seed)
    world_model = model.policy.world_model
    modules: list[nn.Module] = [world_model.encoder, world_model.decoder]
    model.train_step(samples)  # warm-up
    times: dict[str, list[float]] = {layout: [] for layout in LAYOUTS}
    for _ in range(repeats):
        with nchw_layout(modules):
            times["nchw"].append(_seconds(lambda: model.train_step(samples)))
        times["channels_last"].append(_seconds(lambda: model.train_step(samples)))
    return times


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--json", type=Path, default=None, help="write the results here")
    parser.add_argument("--frames", type=int, default=1600, help="frames per layer call (32 x 50, the reference batch)")
    parser.add_argument("--repeats", type=int, default=3, help="timed repeats of each layout")
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    parser.add_argument("--precision", choices=PRECISIONS, default="auto", help="as the agent's precision argument")
    parser.add_argument("--skip-update", action="store_true", help="time the layers only")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    if args.frames < 1 or args.repeats < 1 or args.threads < 1:
        parser.error("--frames, --repeats and --threads must be >= 1")
    th.set_num_threads(args.threads)
    bf16 = uses_bf16(args.precision, th.device("cpu"))
    results: dict = {
        "load_average_at_start": load_average(),
        "bf16_autocast": bf16,
        "layers": time_layers(args.frames, args.repeats, bf16),
    }
    if not args.skip_update:
        results["update"] = time_update(args.repeats, args.seed, args.precision)
        medians = {layout: statistics.median(values) for layout, values in results["update"].items()}
        results["update_speedup"] = medians["nchw"] / medians["channels_last"]
    results.update(update_throughput.peak_bf16_entries(th.device("cpu"), args.repeats))
    results["peak_fp32_matmul_gflops"] = update_throughput.peak_matmul_gflops(th.float32, th.device("cpu"), args.repeats)
    results["machine"] = {"cpu_model": cpu_model(), "torch_threads": args.threads, "torch_version": th.__version__}
    results["settings"] = {"frames": args.frames, "repeats": args.repeats, "seed": args.seed, "precision": args.precision}
    results["command"] = " ".join(["python", "benchmarks/conv_layout_speed.py", *(argv if argv is not None else sys.argv[1:])])
    report(results, args.json)
    return results


if __name__ == "__main__":
    main()
