"""Side-by-side speed of the decoder's first layer computed as a transposed convolution and as a matmul.

The decoder's first transposed convolution sees a 1 x 1 input, so :class:`~sb3_latent_barrier.world_model.ConvDecoder`
computes it as a matmul with the same weight (same values). This script measures, in one process and alternating
the two so that load on a shared machine hits both alike:

- ``layer``: that layer alone, forward + backward, at ``--frames`` frames;
- ``update``: one whole ``train_step`` of the reference-size agent of ``benchmarks/update_throughput.py``, with the
  decoder's forward switched between the transposed convolution and the matmul.

Usage::

    python benchmarks/decoder_speed.py --json benchmarks/results/decoder_speed.json
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path

import torch as th

sys.path.insert(0, str(Path(__file__).resolve().parent))

import update_throughput
from machine import cpu_model, load_average, report
from sb3_latent_barrier.world_model import ConvDecoder


def transposed_conv_forward(self: ConvDecoder, features: th.Tensor) -> th.Tensor:
    """The decoder as plain transposed convolutions (the first one on a 1 x 1 input)."""
    return self.net(self.input_layer(features).view(-1, 32 * self.depth, 1, 1))


def _seconds(function: Callable[[], object]) -> float:
    start = time.perf_counter()
    function()
    return time.perf_counter() - start


def time_layer(frames: int, repeats: int) -> dict[str, list[float]]:
    """Forward + backward of the 1024 -> 128 (kernel 5) first layer, bf16 autocast, both ways, alternating."""
    layer = th.nn.ConvTranspose2d(1024, 128, 5, stride=2)
    assert layer.bias is not None
    bias = layer.bias
    features = th.randn(frames, 1024, requires_grad=True)

    def as_conv() -> None:
        with th.autocast("cpu", dtype=th.bfloat16):
            output = layer(features.view(-1, 1024, 1, 1))
        output.float().sum().backward()

    def as_matmul() -> None:
        with th.autocast("cpu", dtype=th.bfloat16):
            output = th.matmul(features, layer.weight.flatten(1)).view(-1, 128, 5, 5) + bias.view(1, -1, 1, 1)
        output.float().sum().backward()

    as_conv()  # warm-up
    as_matmul()
    times: dict[str, list[float]] = {"transposed_conv": [], "matmul": []}
    for _ in range(repeats):
        times["transposed_conv"].append(_seconds(as_conv))
        times["matmul"].append(_seconds(as_matmul))
    return times


def time_update(repeats: int, seed: int) -> dict[str, list[float]]:
    """One reference-size ``train_step`` with the decoder's forward switched between the two ways, alternating."""
    size = update_throughput.SIZES["reference"]
    model = update_throughput.build_agent(update_throughput.ImageEnv(), size, "auto", seed)
    samples = update_throughput.synthetic_samples(size["batch_size"], size["sequence_length"], 2, model.device, seed=seed)
    matmul_forward = ConvDecoder.forward
    model.train_step(samples)  # warm-up
    times: dict[str, list[float]] = {"transposed_conv": [], "matmul": []}
    try:
        for _ in range(repeats):
            for name, forward in (("transposed_conv", transposed_conv_forward), ("matmul", matmul_forward)):
                ConvDecoder.forward = forward  # type: ignore[method-assign]
                times[name].append(_seconds(lambda: model.train_step(samples)))
    finally:
        ConvDecoder.forward = matmul_forward  # type: ignore[method-assign]
    return times


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--json", type=Path, default=None, help="write the results here")
    parser.add_argument("--frames", type=int, default=400, help="frames for the layer alone")
    parser.add_argument("--repeats", type=int, default=2, help="timed repeats of each way")
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    parser.add_argument("--skip-update", action="store_true", help="time the layer only")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    th.set_num_threads(args.threads)
    results: dict = {"load_average_at_start": load_average(), "layer": time_layer(args.frames, args.repeats)}
    if not args.skip_update:
        results["update"] = time_update(args.repeats, args.seed)
    for part in ("layer", "update"):
        if part in results:
            medians = {name: statistics.median(values) for name, values in results[part].items()}
            results[f"{part}_speedup"] = medians["transposed_conv"] / medians["matmul"]
    results["machine"] = {"cpu_model": cpu_model(), "torch_threads": args.threads, "torch_version": th.__version__}
    results["settings"] = {"frames": args.frames, "repeats": args.repeats, "seed": args.seed}
    report(results, args.json)
    return results


if __name__ == "__main__":
    main()
