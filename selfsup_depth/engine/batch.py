r"""Batch preparation on the training device: image pyramids and the published augmentation.

The loaders send uint8 frames (``color_uint8[frame_id]``, `(B, 3, H, W)`), every scale's K in one
tensor (``K``, `(B, S, 3, 3)`, turned into the dict ``K[scale]`` of `(B, 3, 3)`) and per-sample
augmentation draws (``augment``, see :mod:`selfsup_depth.data.augmentation`); :func:`prepare_batch`
moves them to the device and builds what the recipes read (`selfsup_depth.recipes.base`), batched:

1. ``color[frame_id][scale]``: float pyramids in [0, 1]. Level 0 is the uint8 frame / 255; level
   `s` is an area resize of the uint8-valued level `s - 1` to `(H // 2**s, W // 2**s)`, rounded half
   up. That is what the loaders computed with `cv2.INTER_AREA` on uint8 images: for an exact halving
   (every level when `H` and `W` are multiples of `2**(num_scales - 1)`, as the networks need) it is
   the 2x2 mean rounded half up, bit for bit; otherwise the fractional-area box filter, within one
   grey level of OpenCV's fixed-point result.
2. With ``augment=True``, the horizontal flip of the samples whose draw says so: every level of
   ``color`` (and ``color_aug``), K of every scale (:func:`selfsup_depth.augment.hflip_with_intrinsics`:
   `cx -> W_s - 1 - cx` with the integer pixel centres of :mod:`selfsup_depth.geometry`), ``K_norm``,
   ``depth_gt``, ``depth_mask`` and ``image_mask`` (mirrored columns), and the poses
   ``T_src_from_tgt``, ``T_cam_from_world`` and ``stereo_T``, conjugated by `F = diag(-1, 1, 1, 1)`:
   the flipped frames are what mirrored cameras see in a mirrored scene, so `T' = F T F`. For a
   rectified ``stereo_T`` (translation along x) that is Monodepth2's sign change of the baseline.
3. With ``augment=True``, ``color_aug``: the colour jitter of the samples whose draw says so (the
   functional core of :func:`selfsup_depth.augment.color_jitter`: brightness, contrast, saturation,
   hue in that order, each clamped to [0, 1]), one draw per sample applied to all its frames and
   scales; elsewhere ``color_aug`` is ``color``.

Batches without ``color_uint8`` (float pyramids from ``output="pyramid"`` loaders, or any other
dict) are moved to the device, and their draws, if any, are applied the same way. Validation and
test batches use ``augment=False``: the draws are dropped.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch
import torch.nn.functional as F

from selfsup_depth.augment import apply_color_jitter, hflip_with_intrinsics
from selfsup_depth.engine.devices import move_to_device

__all__ = ["SPATIAL_KEYS", "image_pyramid", "prepare_batch"]

SPATIAL_KEYS = ("depth_gt", "depth_mask", "image_mask", "mask")
"""Per-pixel entries `(B, C, H, W)` of a sample that a flip mirrors with the frames."""


def _area_weights(size_in: int, size_out: int, like: torch.Tensor) -> torch.Tensor:
    """`(size_out, size_in)` weights of the box filter: each output pixel averages its footprint."""
    scale = size_in / size_out
    starts = torch.arange(size_out, dtype=torch.float64) * scale
    edges = torch.arange(size_in + 1, dtype=torch.float64)
    ends = starts + scale
    overlap = torch.minimum(edges[1:][None], ends[:, None]) - torch.maximum(edges[:-1][None], starts[:, None])
    return (overlap.clamp(min=0.0) / scale).to(device=like.device, dtype=like.dtype)


def _area_shrink(levels: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """`cv2.INTER_AREA` of uint8-valued `(B, C, h, w)` float levels to `height x width`, rounded half up."""
    h, w = levels.shape[-2:]
    if (h, w) == (2 * height, 2 * width):
        return torch.floor(F.avg_pool2d(levels, 2) + 0.5)
    rows, cols = _area_weights(h, height, levels), _area_weights(w, width, levels)
    return torch.floor(rows @ levels @ cols.T + 0.5)


def image_pyramid(frames: torch.Tensor, num_scales: int) -> dict[int, torch.Tensor]:
    """Float pyramid `{s: (B, 3, H // 2**s, W // 2**s)}` in [0, 1] of uint8 `frames` `(B, 3, H, W)`.

    Equal to the pyramids the loaders build with `output="pyramid"` (see the module docstring).

    Raises:
        TypeError: `frames` is not a uint8 tensor.
        ValueError: `frames` is not 4-D, or the sizes cannot make `num_scales` levels.

    Examples:
        >>> frames = torch.tensor([[[[0, 255], [255, 255]]]], dtype=torch.uint8).expand(1, 3, 2, 2)
        >>> image_pyramid(frames, 2)[1].flatten().tolist()  # (0 + 3 * 255) / 4 = 191.25 -> 191
        [0.7490196228027344, 0.7490196228027344, 0.7490196228027344]
    """
    if not isinstance(frames, torch.Tensor) or frames.dtype != torch.uint8:
        raise TypeError(f"frames: expected a uint8 tensor, got {getattr(frames, 'dtype', type(frames).__name__)}")
    if frames.dim() != 4:
        raise ValueError(f"frames: expected (B, 3, H, W), got shape {tuple(frames.shape)}")
    height, width = frames.shape[-2:]
    if num_scales < 1 or height // 2 ** (num_scales - 1) < 1 or width // 2 ** (num_scales - 1) < 1:
        raise ValueError(f"num_scales: {height}x{width} frames cannot make {num_scales} levels")
    level = frames.float()
    pyramid = {0: level / 255.0}
    for scale in range(1, num_scales):
        level = _area_shrink(level, height // 2**scale, width // 2**scale)
        pyramid[scale] = level / 255.0
    return pyramid


def _mirror_pose(T: torch.Tensor, flags: torch.Tensor) -> torch.Tensor:
    mirror = torch.diag(torch.tensor([-1.0, 1.0, 1.0, 1.0], dtype=T.dtype, device=T.device))
    return torch.where(flags.view(-1, 1, 1), mirror @ T @ mirror, T)


def _flip(batch: dict[str, Any], flags: torch.Tensor) -> None:
    """Mirror the samples of `batch` where `flags` `(B,)` is True (see the module docstring), in place."""
    pyramids = [batch["color"]] + ([batch["color_aug"]] if batch["color_aug"] is not batch["color"] else [])
    flipped_K: dict[int, torch.Tensor] = {}
    for pyramid in pyramids:
        for scale in next(iter(pyramid.values())):
            images, K = hflip_with_intrinsics(
                {f: levels[scale] for f, levels in pyramid.items()}, batch["K"][scale], flags=flags
            )
            assert isinstance(images, Mapping)  # a dict of frames in, a dict of frames out
            for frame_id, image in images.items():
                pyramid[frame_id][scale] = image
            flipped_K[scale] = K
    width = batch["color"][0][0].shape[-1]
    for scale in set(batch["K"]) - set(flipped_K):  # K of scales without images: the width is W // 2**s
        placeholder = torch.zeros(flags.shape[0], 1, 1, width // 2**scale, device=flags.device)
        flipped_K[scale] = hflip_with_intrinsics(placeholder, batch["K"][scale], flags=flags)[1]
    for scale, K in flipped_K.items():
        batch["K"][scale] = K
    if "K_norm" in batch:
        height, width = batch["color"][0][0].shape[-2:]
        size = torch.tensor([[width], [height], [1.0]], dtype=flipped_K[0].dtype, device=flipped_K[0].device)
        batch["K_norm"] = torch.where(flags.view(-1, 1, 1), flipped_K[0] / size, batch["K_norm"])
    for key in SPATIAL_KEYS:
        if key in batch:
            batch[key] = torch.where(flags.view(-1, 1, 1, 1), batch[key].flip(-1), batch[key])
    if "T_src_from_tgt" in batch:
        batch["T_src_from_tgt"] = {f: _mirror_pose(T, flags) for f, T in batch["T_src_from_tgt"].items()}
    for key in ("T_cam_from_world", "stereo_T"):
        if key in batch:
            batch[key] = _mirror_pose(batch[key], flags)


def _jitter_pyramids(pyramid: dict[int, dict[int, torch.Tensor]], draws: torch.Tensor) -> dict:
    """`pyramid` with each sample's jitter `(apply, brightness, contrast, saturation, hue)` applied to all its
    frames and levels (one `apply_color_jitter` call per level over every frame of the batch)."""
    apply = (draws[:, 0] > 0.5).view(-1, 1, 1, 1)
    frame_ids = list(pyramid)
    out: dict[int, dict[int, torch.Tensor]] = {f: {} for f in frame_ids}
    for scale in pyramid[frame_ids[0]]:
        levels = [pyramid[f][scale] for f in frame_ids]
        factors: list[torch.Tensor | None] = [draws[:, i].repeat(len(frame_ids)) for i in range(1, 5)]
        jittered = apply_color_jitter(torch.cat(levels), factors).split(levels[0].shape[0])
        for frame_id, level, result in zip(frame_ids, levels, jittered, strict=True):
            out[frame_id][scale] = torch.where(apply, result, level)
    return out


def prepare_batch(
    batch: Any,
    device: torch.device | str,
    *,
    num_scales: int | None = None,
    augment: bool = False,
    non_blocking: bool = False,
) -> Any:
    """A collated batch on `device`, ready for a recipe: pyramids built, augmentation applied.

    Args:
        batch: a collated batch of sample dicts (uint8 ``color_uint8`` or float ``color``).
        device: the training device.
        num_scales: pyramid levels to build from ``color_uint8``; None takes one per ``K`` scale
            of the batch (what the loader was built for: ``K`` is `(B, S, 3, 3)` with uint8 frames,
            or a dict of scales).
        augment: apply the ``augment`` draws (training); False drops them (validation, test).
        non_blocking: passed to the copy (pinned memory to CUDA).

    Returns:
        The batch with ``color[frame_id][scale]`` and ``color_aug[frame_id][scale]`` (float32, on
        `device`), K, depth and poses flipped with the frames where drawn, and no ``color_uint8``
        or ``augment`` entries. A batch that is not a dict is only moved.

    Raises:
        ValueError: a batch with both ``color_uint8`` and ``color``, or malformed draws.

    Examples:
        >>> batch = {"color_uint8": {0: torch.zeros(2, 3, 8, 8, dtype=torch.uint8)},
        ...          "K": torch.eye(3).expand(2, 2, 3, 3)}  # two scales
        >>> ready = prepare_batch(batch, "cpu")
        >>> ready["color"][0][1].shape, ready["color_aug"] is ready["color"], sorted(ready["K"])
        (torch.Size([2, 3, 4, 4]), True, [0, 1])
    """
    batch = move_to_device(batch, torch.device(device), non_blocking)
    if not isinstance(batch, Mapping):
        return batch
    batch = dict(batch)
    frames = batch.pop("color_uint8", None)
    draws = batch.pop("augment", None)
    if frames is not None:
        if "color" in batch:
            raise ValueError("batch: expected either 'color_uint8' (uint8 frames) or 'color' (pyramids), got both")
        stacked = batch.get("K")
        if isinstance(stacked, torch.Tensor) and stacked.dim() == 4:  # (B, S, 3, 3): one tensor from the workers
            batch["K"] = {s: stacked[:, s] for s in range(stacked.shape[1])}
        if num_scales is None:
            num_scales = len(batch["K"]) if isinstance(batch.get("K"), Mapping) else 1
        batch["color"] = {f: image_pyramid(x, num_scales) for f, x in frames.items()}
        batch["color_aug"] = batch["color"]
    if not augment or not draws or "color" not in batch:
        return batch
    batch.setdefault("color_aug", batch["color"])  # move_to_device made new dicts: changing them is safe
    flags, jitter = draws.get("flip"), draws.get("jitter")
    if flags is not None:
        if flags.dtype != torch.bool or flags.dim() != 1:
            raise ValueError(f"batch['augment']['flip']: expected (B,) bool, got {flags.dtype} {tuple(flags.shape)}")
        _flip(batch, flags)
    if jitter is not None:
        if jitter.dim() != 2 or jitter.shape[1] != 5:
            raise ValueError(f"batch['augment']['jitter']: expected (B, 5), got {tuple(jitter.shape)}")
        batch["color_aug"] = _jitter_pyramids(batch["color_aug"], jitter)
    return batch
