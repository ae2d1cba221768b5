"""Does ``torch.compile`` pay for its compile time on the agent's update? Side by side, in one process.

For each group of functions below, this builds the agent of ``benchmarks/update_throughput.py`` (``--size``:
``reference`` or ``default``), compiles the group's functions with ``torch.compile(dynamic=False)`` (inductor,
fixed shapes), and measures, alternating eager and compiled updates so that load on a shared machine hits both
alike:

- ``compile_s``: the first compiled ``train_step`` (tracing, AOT autograd, code generation) minus the median
  eager update;
- ``s_per_update``: the median eager and compiled update of ``--repeats`` each, and their ratio;
- ``updates_to_repay``: ``compile_s`` over the time one compiled update saves (``null`` where it saves none).

Inductor keeps generated kernels in an on-disk cache (``TORCHINDUCTOR_CACHE_DIR``): point it at an empty
folder to time cold compiles; the JSON records the folder and whether it held anything at the start. In the
default order ``torch_compile`` runs after ``rssm_step``, ``heads`` and ``conv`` and finds their kernels cached, so
its ``compile_s`` is a warm one; ``--groups torch_compile`` alone times it cold.

Groups, each compiled on its own:

- ``rssm_step``: the RSSM's GRU cell, prior and posterior (one recurrent step: 3 matmuls and the gate maths),
  called once per filtered and per imagined step;
- ``actor_sample``: the actor's reparameterised sample on each imagined step;
- ``heads``: the reward, safety-predictor, continuation, critic, target-critic and barrier MLPs;
- ``conv``: the convolutional encoder and decoder;
- ``torch_compile``: what ``LatentBarrierAgent(torch_compile=True)`` compiles,
  :meth:`~sb3_latent_barrier.policies.LatentBarrierPolicy.compile_targets` (``rssm_step``, ``heads``, ``conv``).

Usage::

    TORCHINDUCTOR_CACHE_DIR=$(mktemp -d) python benchmarks/compile_speed.py --threads 2 \
        --json benchmarks/results/compile_speed.json
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
from pathlib import Path
from typing import Any

import torch as th

sys.path.insert(0, str(Path(__file__).resolve().parent))

import update_throughput
from machine import cpu_model, load_average, report
from sb3_latent_barrier import LatentBarrierAgent

GROUPS = ("rssm_step", "actor_sample", "heads", "conv", "torch_compile")


def group_targets(model: LatentBarrierAgent, group: str) -> list[tuple[Any, str]]:
    """The ``(object, attribute)`` pairs of the callables in ``group`` (see the module docstring).

    ``rssm_step``, ``heads`` and ``conv`` partition the policy's ``compile_targets()``, so the groups stay the
    pieces of what ``torch_compile=True`` compiles.

    :param model: the agent
    :param group: one of :data:`GROUPS`
    :return: the pairs; compiling sets ``object.attribute`` to the compiled callable
    """
    policy = model.policy
    world_model = policy.world_model
    targets = policy.compile_targets()
    convolutional = (world_model.encoder, world_model.decoder)
    if group == "rssm_step":
        return [(owner, name) for owner, name in targets if owner is world_model.rssm]
    if group == "actor_sample":
        return [(policy.actor, "sample")]
    if group == "heads":
        return [(owner, name) for owner, name in targets if owner is not world_model.rssm and owner not in convolutional]
    if group == "conv":
        return [(owner, name) for owner, name in targets if owner in convolutional]
    if group == "torch_compile":
        return targets
    raise ValueError(f"Unknown group {group!r}: use one of {', '.join(GROUPS)}.")


class Switch:
    """Swaps the callables of some groups between their eager and compiled versions.

    :param targets: ``(object, attribute)`` pairs
    """

    def __init__(self, targets: list[tuple[Any, str]]) -> None:
        self.targets = targets
        self.eager = [getattr(owner, name) for owner, name in targets]
        self.compiled = [th.compile(function, dynamic=False) for function in self.eager]

    def use(self, compiled: bool) -> None:
        """Install the compiled (``True``) or the eager callables."""
        for (owner, name), function in zip(self.targets, self.compiled if compiled else self.eager, strict=True):
            setattr(owner, name, function)


def measure_group(group: str, args: argparse.Namespace) -> dict[str, Any]:
    """Compile ``group`` on a fresh agent and time eager and compiled updates alternately.

    :param group: one of :data:`GROUPS`
    :param args: the command line
    :return: the entry (see the module docstring)
    """
    th._dynamo.reset()  # no compiled code carried over from the previous group
    sizes = update_throughput.TINY_SIZES if args.tiny else update_throughput.SIZES
    size = sizes[args.size]
    model = update_throughput.build_agent(update_throughput.ImageEnv(), size, "auto", args.seed)
    samples = update_throughput.synthetic_samples(size["batch_size"], size["sequence_length"], 2, model.device, args.seed)
    switch = Switch(group_targets(model, group))
    model.train_step(samples)  # eager warm-up
    switch.use(True)
    first_compiled = update_throughput._timed(lambda: model.train_step(samples), model.device)
    eager, compiled = [], []
    for _ in range(args.repeats):
        switch.use(False)
        eager.append(update_throughput._timed(lambda: model.train_step(samples), model.device))
        switch.use(True)
        compiled.append(update_throughput._timed(lambda: model.train_step(samples), model.device))
    switch.use(False)
    eager_median, compiled_median = statistics.median(eager), statistics.median(compiled)
    compile_s = max(first_compiled - eager_median, 0.0)
    saving = eager_median - compiled_median
    entry = {
        "functions": [f"{type(owner).__name__}.{attribute}" for owner, attribute in switch.targets],
        "compile_s": compile_s,
        "s_per_update": {"eager": eager_median, "compiled": compiled_median},
        "s_per_update_all": {"eager": eager, "compiled": compiled},
        "speedup": eager_median / compiled_median,
        "updates_to_repay": compile_s / saving if saving > 0 else None,
    }
    print(
        f"{group}: compile {compile_s:.1f} s, eager {eager_median:.3f} s, compiled {compiled_median:.3f} s, "
        f"speedup {entry['speedup']:.3f}",
        flush=True,
    )
    return entry


def main(argv: list[str] | None = None) -> dict[str, Any]:
    """Run the benchmark, print and optionally write the JSON.

    :param argv: arguments, ``sys.argv[1:]`` when ``None``
    :return: the results
    """
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    parser.add_argument("--json", type=Path, default=None, help="write the results here")
    parser.add_argument("--size", default="reference", choices=sorted(update_throughput.SIZES), help="agent size")
    parser.add_argument("--groups", nargs="+", default=list(GROUPS), choices=GROUPS, help="groups to compile")
    parser.add_argument("--repeats", type=int, default=5, help="timed updates per variant and group")
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--tiny", action="store_true", help="batch 2 x 8, tiny nets: for the tests")
    args = parser.parse_args(argv)
    if args.repeats < 1 or args.threads < 1:
        parser.error("--repeats and --threads must be >= 1")
    th.set_num_threads(args.threads)
    cache_dir = os.environ.get("TORCHINDUCTOR_CACHE_DIR")
    results: dict[str, Any] = {
        "load_average_at_start": load_average(),
        "inductor_cache_dir": cache_dir,
        "inductor_cache_empty_at_start": cache_dir is not None and not any(Path(cache_dir).glob("*")),
        "groups": {},
    }
    for group in args.groups:
        results["groups"][group] = measure_group(group, args)
    results["machine"] = {"cpu_model": cpu_model(), "torch_threads": args.threads, "torch_version": th.__version__}
    results["settings"] = {"size": args.size, "repeats": args.repeats, "seed": args.seed, "tiny": args.tiny}
    results["command"] = " ".join(["python", "benchmarks/compile_speed.py", *(argv if argv is not None else sys.argv[1:])])
    report(results, args.json)
    return results


if __name__ == "__main__":
    main()
