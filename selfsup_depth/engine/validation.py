"""Depth evaluation over batches: predict at the training resolution, resize, median-scale, Table 1.

The protocol (Monodepth2 / AF-SfMLearner, DESIGN §8) resizes the *disparity* to the ground-truth
size and inverts it. `Recipe.predict_depth` returns depth, so :func:`resize_depth` inverts it,
resizes the disparity bilinearly and inverts back. ``align_corners=False`` is passed on purpose:
it is `cv2.resize`'s pixel-centre convention, which the reference evaluation scripts use (this is
an image resize, not a sampling of warp coordinates).
"""

from __future__ import annotations

import logging
from collections.abc import Iterable, Mapping
from typing import Any

import torch
import torch.nn.functional as F

from selfsup_depth.metrics import DepthMetricsAccumulator

__all__ = ["evaluate_depth", "move_to_device", "resize_depth"]

logger = logging.getLogger(__name__)


def move_to_device(batch: Any, device: torch.device, non_blocking: bool = False) -> Any:
    """Every tensor in a nested dict / list / tuple batch moved to `device`; other values kept."""
    if isinstance(batch, torch.Tensor):
        return batch.to(device, non_blocking=non_blocking)
    if isinstance(batch, Mapping):
        return {key: move_to_device(value, device, non_blocking) for key, value in batch.items()}
    if isinstance(batch, (list, tuple)):
        return type(batch)(move_to_device(value, device, non_blocking) for value in batch)
    return batch


def resize_depth(depth: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """Resize depth through its disparity, as the evaluation protocol does.

    Args:
        depth: predicted depth `(B, 1, H, W)`, positive.
        size: the target `(height, width)` (the ground truth's).

    Returns:
        `1 / resize(1 / depth)`, `(B, 1, height, width)`; `depth` itself when the size already matches.

    Examples:
        >>> resize_depth(torch.full((1, 1, 2, 2), 4.0), (4, 6)).shape
        torch.Size([1, 1, 4, 6])
    """
    if depth.dim() != 4 or depth.shape[1] != 1:
        raise ValueError(f"depth: expected shape (B, 1, H, W), got {tuple(depth.shape)}")
    if tuple(depth.shape[-2:]) == tuple(size):
        return depth
    disparity = 1.0 / depth.float().clamp_min(torch.finfo(torch.float32).tiny)
    return 1.0 / F.interpolate(disparity, size=tuple(size), mode="bilinear", align_corners=False)


@torch.no_grad()
def evaluate_depth(
    recipe: Any,
    batches: Iterable[Mapping[str, Any]],
    *,
    device: torch.device | str = "cpu",
    min_depth: float = 1e-3,
    max_depth: float = 150.0,
    scaling: str | float = "median",
) -> dict[str, float | int]:
    """The Table-1 metrics of `recipe.predict_depth` over batches with ground truth.

    Args:
        recipe: anything with ``predict_depth(images (B, 3, H, W)) -> depth (B, 1, H, W)``.
        batches: collated samples with ``color[0][0]`` and ``depth_gt`` (and optionally ``depth_mask``).
        device: where to predict.
        min_depth: ground-truth validity floor and clamp (protocol: 1e-3).
        max_depth: cap (150 mm for SCARED).
        scaling: ``"median"`` (per-frame median scaling), ``"none"`` or a fixed factor.

    Returns:
        `DepthMetricsAccumulator.compute()` of every frame. An `nn.Module` recipe is left in eval mode.

    Raises:
        ValueError: a batch without ``depth_gt``, or no frame with a valid ground-truth pixel.
    """
    accumulator = DepthMetricsAccumulator(scaling=scaling, min_depth=min_depth, max_depth=max_depth)
    device = torch.device(device)
    if isinstance(recipe, torch.nn.Module):
        recipe.eval()
    for index, batch in enumerate(batches):
        if "depth_gt" not in batch:
            raise ValueError(f"batch {index} has no 'depth_gt': the evaluation data needs ground-truth depth")
        images = batch["color"][0][0].to(device)
        gt = batch["depth_gt"]
        depth = recipe.predict_depth(images)
        depth = resize_depth(depth, tuple(gt.shape[-2:]))
        accumulator.update(depth.cpu(), gt.cpu(), batch.get("depth_mask"))
    return accumulator.compute()
