"""Which of the decoder's transposed convolutions run faster in fp32 than in bf16 autocast? Side by side, in one process.

The agent of ``benchmarks/update_throughput.py`` (``--size``) updates with bf16 autocast where the hardware has fast
bf16. On some CPUs oneDNN's bf16 transposed convolution is slower than its fp32 one for some layer shapes. This
builds the agent once and times whole ``train_step`` updates with every variant in turn, each update in a round
running one variant, so that load on a shared machine hits all alike. A variant runs the listed layers of
:class:`~sb3_latent_barrier.world_model.ConvDecoder` (indices into its ``net``) with autocast off, on fp32 inputs and
the fp32 master weights; the others stay in autocast. The package itself is not changed.

- ``s_per_update``: the median of each variant's ``--repeats`` updates, and ``ratio``: that over the median of
  ``all bf16`` (the package's update).

Usage::

    python benchmarks/decoder_precision.py --threads 2 --layers 2 2,6 \\
        --json benchmarks/results/decoder_precision_amd_family26.json
"""

from __future__ import annotations

import argparse
import statistics
import sys
from pathlib import Path
from typing import Any

import torch as th
from torch import nn

sys.path.insert(0, str(Path(__file__).resolve().parent))

import update_throughput
from machine import load_average, report
from sb3_latent_barrier.world_model import ConvDecoder

#: The variant that leaves every layer in autocast: the package's update.
BASELINE = "all bf16"


class Fp32Layer(nn.Module):
    """Runs ``layer`` with autocast off, on its input cast to fp32 (the layer's own weights are fp32 already).

    :param layer: the wrapped layer
    """

    def __init__(self, layer: nn.Module) -> None:
        super().__init__()
        self.layer = layer

    def forward(self, inputs: th.Tensor) -> th.Tensor:
        with th.autocast(device_type=inputs.device.type, enabled=False):
            return self.layer(inputs.float())


def decoders(model: Any) -> list[ConvDecoder]:
    """:return: the agent's convolutional decoders (one per image key)"""
    return [module for module in model.policy.modules() if isinstance(module, ConvDecoder)]


def transposed_layers(decoder: ConvDecoder) -> list[int]:
    """:return: the indices in ``decoder.net`` of the transposed convolutions its forward runs as convolutions (the
    first one runs as a matmul)"""
    plain = [layer.layer if isinstance(layer, Fp32Layer) else layer for layer in decoder.net]
    return [index for index, layer in enumerate(plain) if isinstance(layer, nn.ConvTranspose2d) and index > 0]


def use_fp32(model: Any, layers: tuple[int, ...]) -> None:
    """Run ``layers`` of every decoder of ``model`` in fp32 and the others as built (wrapping or unwrapping them)."""
    for decoder in decoders(model):
        for index in transposed_layers(decoder):
            current = decoder.net[index]
            plain = current.layer if isinstance(current, Fp32Layer) else current
            decoder.net[index] = Fp32Layer(plain) if index in layers else plain


def parse_layers(text: str, allowed: list[int]) -> tuple[int, ...]:
    """``"2,6"`` -> ``(2, 6)``, checked against the decoder's transposed convolutions ``allowed``."""
    try:
        layers = tuple(sorted({int(part) for part in text.split(",")}))
    except ValueError:
        raise SystemExit(f"--layers {text}: give comma-separated layer indices, e.g. 2,6") from None
    if not set(layers) <= set(allowed):
        raise SystemExit(f"--layers {text}: the decoder's transposed convolutions are at {allowed}; pick among them")
    return layers


def main(argv: list[str] | None = None) -> dict[str, Any]:
    """Run the benchmark, print and optionally write the JSON.

    :param argv: arguments, ``sys.argv[1:]`` when ``None``
    :return: the results
    """
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    parser.add_argument("--json", type=Path, default=None, help="write the results here")
    parser.add_argument("--size", default="reference", choices=sorted(update_throughput.SIZES), help="agent size")
    parser.add_argument("--layers", nargs="+", required=True, help="variants: comma-separated ConvDecoder.net indices")
    parser.add_argument("--repeats", type=int, default=3, help="timed updates per variant")
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--tiny", action="store_true", help="batch 2 x 8, tiny nets: for the tests")
    args = parser.parse_args(argv)
    if args.repeats < 1 or args.threads < 1:
        parser.error("--repeats and --threads must be >= 1")
    th.set_num_threads(args.threads)
    load_at_start = load_average()
    size = (update_throughput.TINY_SIZES if args.tiny else update_throughput.SIZES)[args.size]
    model = update_throughput.build_agent(update_throughput.ImageEnv(), size, "auto", args.seed)
    samples = update_throughput.synthetic_samples(size["batch_size"], size["sequence_length"], 2, model.device, args.seed)
    allowed = transposed_layers(decoders(model)[0])
    variants: dict[str, tuple[int, ...]] = {BASELINE: ()}
    for text in args.layers:
        layers = parse_layers(text, allowed)
        variants["fp32 " + ",".join(f"net[{index}]" for index in layers)] = layers
    for layers in variants.values():  # a warm-up update per variant
        use_fp32(model, layers)
        model.train_step(samples)
    times: dict[str, list[float]] = {name: [] for name in variants}
    for _ in range(args.repeats):
        for name, layers in variants.items():
            use_fp32(model, layers)
            times[name].append(update_throughput._timed(lambda: model.train_step(samples), model.device))
    use_fp32(model, ())
    baseline = statistics.median(times[BASELINE])
    results: dict[str, Any] = {"variants": {}}
    for name, layers in variants.items():
        median = statistics.median(times[name])
        results["variants"][name] = {
            "fp32_layers": list(layers),
            "s_per_update": median,
            "s_per_update_all": times[name],
            "ratio": median / baseline,
        }
        print(f"{name}: {median:.3f} s per update ({median / baseline:.3f} x {BASELINE})", flush=True)
    results["machine"] = {**update_throughput.machine_info(bool(model.use_bf16)), "load_average_at_start": load_at_start}
    results["settings"] = {"size": args.size, "repeats": args.repeats, "seed": args.seed, "tiny": args.tiny}
    results["command"] = " ".join(["python", "benchmarks/decoder_precision.py", *(argv if argv is not None else sys.argv[1:])])
    report(results, args.json)
    return results


if __name__ == "__main__":
    main()
