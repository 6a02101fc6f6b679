"""Benchmark: what the loss-term gradient monitor adds to a training step, as a ratio.

One M-DASS main-phase iteration (forward, losses, backward, Adam step) is timed with and without
`LossGradientMonitor.measure` (one ``torch.autograd.grad`` per weighted term on the loss graph), in
interleaved rounds so that load from other jobs hits both alike; the medians, their ratio, and the
amortised cost at the default ``grad_monitor_every = 10`` are printed.

    python bench/grad_monitor_cost.py                  # the fit size, 128x160, batch 4
    python bench/grad_monitor_cost.py --recipe monodepth2 --size 64x96 --batch 8
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from collections.abc import Sequence

import torch
from _machine import cpu_model

from selfsup_depth.config import parse_size
from selfsup_depth.data import SyntheticTrainingDataset
from selfsup_depth.engine.batch import prepare_batch
from selfsup_depth.engine.gradients import LossGradientMonitor
from selfsup_depth.recipes import create_recipe


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--recipe", default="mdass")
    parser.add_argument("--size", default="128x160")
    parser.add_argument("--batch", type=int, default=4)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args(argv)
    height, width = parse_size(args.size)
    torch.manual_seed(0)
    overrides = {"height": height, "width": width, "encoder_weights": "none"}
    if args.recipe == "mdass":
        overrides["vgg_weights"] = "none"
    recipe = create_recipe(args.recipe, overrides=overrides)
    data = SyntheticTrainingDataset(1, args.batch + 2, (height, width), num_scales=len(recipe.config.scales))
    batch = prepare_batch(
        torch.utils.data.default_collate([data[i] for i in range(args.batch)]), torch.device("cpu"), augment=True
    )
    phase = recipe.phases[-1]
    optimiser = torch.optim.Adam(recipe.phase_parameters(phase), lr=1e-6)
    monitor = LossGradientMonitor(every=1)

    def step(measure: bool) -> float:
        start = time.perf_counter()
        recipe.train_phase(phase)
        optimiser.zero_grad(set_to_none=True)
        with monitor.watch(recipe, 1, measure) as outputs:
            out = recipe(batch, phase)
            terms = recipe.losses(batch, out, phase)
        if outputs:
            monitor.measure_phase(recipe, phase, terms, outputs)
        terms["total"].backward()
        optimiser.step()
        return time.perf_counter() - start

    step(False), step(True)  # warm-up
    times: dict[bool, list[float]] = {False: [], True: []}
    for _ in range(args.repeats):
        for measure in (False, True):
            times[measure].append(step(measure))
    plain, measured = statistics.median(times[False]), statistics.median(times[True])
    ratio = measured / plain
    print(f"{args.recipe} {height}x{width} batch {args.batch}, {torch.get_num_threads()} threads, {cpu_model()}")
    print(f"step without the monitor: {plain:.2f} s (median of {args.repeats}); with it: {measured:.2f} s")
    print(f"ratio {ratio:.3f}; every 10 steps (the default) that is {100 * (ratio - 1) / 10:.1f} % of the run")
    return 0


if __name__ == "__main__":
    sys.exit(main())
