"""Plug our components into your own depth network: a tiny U-Net trained with M-DASS's losses.

Nothing here uses our recipes or networks: the model is your own (`TinyDepth`), and from the
library it takes only the building blocks, each usable alone:

- `warp.warp_frame` (Eq. 1) and `losses.photometric_error` / `min_reprojection` (Monodepth2);
- `augment.occlusion_mask` with `losses.masked_depth_l1` (Eq. 2) and `edge_aware_smoothness` (Eq. 3);
- `segmentation.NMFClusterer` on your own network's (detached) features with
  `losses.semantic_consistency` (Eq. 5).

Poses are the synthetic data's ground truth, so no pose network is needed. It prints the held-out
Abs-Rel before and after training (about a minute on a CPU).

    python examples/plug_into_your_model.py --steps 300
"""

import argparse

import torch
from torch import nn
from torch.nn import functional as F

from selfsup_depth.augment import occlusion_mask
from selfsup_depth.data import SyntheticTrainingDataset
from selfsup_depth.evaluation import evaluate_depth
from selfsup_depth.losses import (
    edge_aware_smoothness,
    masked_depth_l1,
    min_reprojection,
    photometric_error,
    semantic_consistency,
)
from selfsup_depth.segmentation import NMFClusterer, upsample_segmentation
from selfsup_depth.warp import warp_frame


def block(c_in: int, c_out: int) -> nn.Module:
    return nn.Sequential(nn.Conv2d(c_in, c_out, 3, padding=1), nn.BatchNorm2d(c_out), nn.ELU(),
                         nn.Conv2d(c_out, c_out, 3, padding=1), nn.ELU())


class TinyDepth(nn.Module):
    """Your model: a 3-level U-Net returning depth in mm (B, 1, H, W) and its bottleneck features."""

    def __init__(self, min_depth: float = 5.0, max_depth: float = 100.0, init_depth: float = 25.0) -> None:
        super().__init__()
        self.down = nn.ModuleList([block(3, 16), block(16, 32), block(32, 64)])
        self.up = nn.ModuleList([block(64 + 32, 32), block(32 + 16, 16)])
        self.head = nn.Conv2d(16, 1, 3, padding=1)
        self.min_disp, self.max_disp = 1 / max_depth, 1 / min_depth
        # The poses are metric, so start near a plausible depth (mm) rather than at the range's middle.
        start = (1 / init_depth - self.min_disp) / (self.max_disp - self.min_disp)
        nn.init.zeros_(self.head.weight)
        nn.init.constant_(self.head.bias, float(torch.logit(torch.tensor(start))))

    def forward(self, image: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        skips, x = [], image
        for i, down in enumerate(self.down):
            x = down(x if i == 0 else F.max_pool2d(x, 2))
            skips.append(x)
        features = x
        for up, skip in zip(self.up, reversed(skips[:-1]), strict=True):
            x = up(torch.cat([F.interpolate(x, size=skip.shape[-2:]), skip], 1))
        disp = self.min_disp + (self.max_disp - self.min_disp) * torch.sigmoid(self.head(x))
        return 1.0 / disp, features

    @torch.no_grad()
    def predict_depth(self, images: torch.Tensor) -> torch.Tensor:  # what evaluate_depth calls
        return self(images)[0]


def loss_terms(model: nn.Module, batch: dict, clusterer: NMFClusterer) -> dict[str, torch.Tensor]:
    target, K = batch["color"][0][0], batch["K"][0]
    sources, poses = [batch["color"][f][0] for f in (-1, 1)], [batch["T_src_from_tgt"][f] for f in (-1, 1)]
    # One pass over the target and its masked copy, so batch norm sees both in the same statistics.
    masked, keep = occlusion_mask(target, size=(0.25, 0.25))
    both, both_features = model(torch.cat([target, masked]))
    (depth, masked_depth), features = both.chunk(2), both_features.chunk(2)[0]
    # Eq. 1 + the photometric loss: per-pixel minimum over the sources, auto-masked.
    warped = [warp_frame(src, depth, T, K, padding_mode="border")[0] for src, T in zip(sources, poses, strict=True)]
    reprojection, _ = min_reprojection([photometric_error(w, target) for w in warped],
                                       [photometric_error(src, target) for src in sources])
    # Eq. 3 (edge-aware smoothness) and Eq. 2 (masked depth against the detached unmasked prediction).
    scale = depth.detach().mean(dim=(1, 2, 3), keepdim=True)
    terms = {
        "reprojection": reprojection.mean(),
        "smoothness": edge_aware_smoothness(1 / depth, target),
        # Eq. 2 on depth relative to the frame's mean (metric depth in mm would weigh far pixels most).
        "mask_depth": masked_depth_l1(masked_depth / scale, depth.detach() / scale, keep),
    }
    # Eq. 5: NMF of the three views' features (detached) gives segmentations; warp and compare.
    with torch.no_grad():
        views = torch.stack([features, *(model(src)[1] for src in sources)], dim=1)  # (B, 3, C, h, w)
        seg = clusterer(views.clamp_min(0)).segmentation  # (B, 3, K, h, w)
        seg = upsample_segmentation(seg.flatten(0, 1), target.shape[-2:]).unflatten(0, seg.shape[:2])
    terms["semantic"] = semantic_consistency([seg[:, 1], seg[:, 2]], seg[:, 0], depth, poses, K)
    terms["total"] = (terms["reprojection"] + 1e-3 * terms["smoothness"] + 0.1 * terms["mask_depth"]
                      + 0.01 * terms["semantic"])
    return terms


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--size", type=int, nargs=2, default=(64, 80), metavar=("H", "W"))
    args = parser.parse_args()
    torch.manual_seed(0)
    train = SyntheticTrainingDataset(4, 24, tuple(args.size), seed=0, num_scales=1)
    test = SyntheticTrainingDataset(1, 24, tuple(args.size), seed=2000, num_scales=1)
    loader = torch.utils.data.DataLoader(train, batch_size=8, shuffle=True, drop_last=True)
    model, clusterer = TinyDepth(), NMFClusterer(k=4)
    optimiser = torch.optim.Adam(model.parameters(), lr=1e-3)
    before = evaluate_depth(model, torch.utils.data.DataLoader(test, batch_size=8))["abs_rel"]
    step = 0
    while step < args.steps:
        for batch in loader:
            model.train()
            terms = loss_terms(model, batch, clusterer)
            optimiser.zero_grad()
            terms["total"].backward()
            optimiser.step()
            step += 1
            if step % 50 == 0 or step == args.steps:
                print(f"step {step}: " + ", ".join(f"{k} {v.item():.4f}" for k, v in terms.items()))
            if step == args.steps:
                break
    after = evaluate_depth(model, torch.utils.data.DataLoader(test, batch_size=8))["abs_rel"]
    print(f"held-out abs_rel (median scaling): untrained {before:.4f} -> trained {after:.4f}")


if __name__ == "__main__":
    main()
