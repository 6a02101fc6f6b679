"""Eq. 2's gradient against the photometric term's at the depth scales the library serves.

M-DASS ID-2 (AF-SfMLearner + DA, ``da_scales="finest"``), random initialisation, on rendered lumen
frames (the demo's renderer, depths in mm): for each depth range of the recipe and each form of Eq. 2, the ratio of
Eq. 2's logit gradient to the photometric term's, measured by the engine's gradient monitor
(`selfsup_depth.engine.gradients`) on a few training batches at the start of training (median over
the batches). The depth range sets where a new network's depth sits (its sigmoid starts near 0.5):

- ``0.1-150`` (AF-SfMLearner's, every monocular run): about 0.2, whatever the footage's unit (the
  sinus clip's SfM units, the demo's mm, SCARED's mm);
- ``40-150``: about 60 mm, SCARED's working distances, as a metric (stereo-trained) network sits.

    python bench/eq2_depth_scale.py            # a few minutes on 2 CPU cores
"""

from __future__ import annotations

import argparse
import statistics
import sys
from collections.abc import Sequence

import torch


def measure(depth_range: tuple[float, float], normalise: str, batches: int, size: tuple[int, int]) -> dict:
    from selfsup_depth.data import SyntheticTrainingDataset
    from selfsup_depth.engine.batch import prepare_batch
    from selfsup_depth.engine.gradients import LossGradientMonitor
    from selfsup_depth.recipes import create_recipe

    torch.manual_seed(0)
    overrides = {
        "height": size[0], "width": size[1], "encoder_weights": "none", "min_depth": depth_range[0],
        "max_depth": depth_range[1], "da_normalise": normalise,
    }  # fmt: skip
    recipe = create_recipe("mdass", preset="2", overrides={**overrides, "da_scales": "finest"})
    data = SyntheticTrainingDataset(2, 12, size, num_scales=len(recipe.config.scales), seed=0)
    monitor, ratios, depths = LossGradientMonitor(every=1), [], []
    recipe.train_phase("main")
    for b in range(batches):
        batch = torch.utils.data.default_collate([data[(4 * b + i) % len(data)] for i in range(4)])
        batch = prepare_batch(batch, torch.device("cpu"), augment=True)
        with monitor.capture(recipe.networks["depth"]) as outputs:
            out = recipe(batch, "main")
            terms = recipe.losses(batch, out, "main")
        stats = monitor.measure(terms, recipe.total_weights("main"), outputs)
        ratios.append(stats["grad_logit/mask_depth"] / stats["grad_logit/reprojection"])
        depths.append(float(out["depth"][0].detach().median()))
    return {"ratio": statistics.median(ratios), "depth": statistics.median(depths)}


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--batches", type=int, default=3)
    parser.add_argument("--size", default="64x96", help="HEIGHTxWIDTH (default 64x96)")
    args = parser.parse_args(argv)
    size = tuple(int(v) for v in args.size.split("x"))
    print("| depth range | network's median depth | Eq. 2 form | Eq. 2 / photometric logit gradient |")
    print("| --- | ---: | --- | ---: |")
    for depth_range in ((0.1, 150.0), (40.0, 150.0)):
        for normalise in ("none", "scale_invariant"):
            m = measure(depth_range, normalise, args.batches, size)
            label = f"{depth_range[0]:g}-{depth_range[1]:g}"
            print(f"| {label} | {m['depth']:.3g} | `{normalise}` | {m['ratio']:.3g} |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
