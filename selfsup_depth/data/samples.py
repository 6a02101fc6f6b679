"""The layout of a loader sample, its two forms (``output``) and how each carries K.

A sample is a plain dict that `torch.utils.data.default_collate` batches (no tuple keys). Its
frames come in one of two forms (``output``):

- ``output="pyramid"`` (default): float pyramids, ready for a recipe or an evaluation::

    sample["color"][frame_id][scale]      (3, H / 2**s, W / 2**s) float32 RGB in [0, 1]
    sample["color_aug"][frame_id][scale]  the same after `transform` (the same tensors when None)

- ``output="uint8"`` (training): one uint8 frame per id at the output size, a quarter of the bytes
  of one float level; `selfsup_depth.engine.batch.prepare_batch` builds ``color`` and ``color_aug``
  from them on the training device, bit for bit the pyramid above::

    sample["color_uint8"][frame_id]       (3, H, W) uint8 RGB
    sample["K"]                           (S, 3, 3) float32, every scale's K (`data.samples.intrinsics_entry`)

and the rest is the same in both::

    sample["augment"]                     the augmentation draws, when `augment` is on
    sample["K"][scale]                    (3, 3) float32 pixel intrinsics of that scale (pyramids)
    sample["K_norm"]                      (3, 3) float32 intrinsics normalised by the image size
    sample["depth_gt"]                    (1, Hg, Wg) float32 depth in the dataset's unit, 0 = invalid
    sample["depth_mask"]                  (1, Hg, Wg) bool, where the format has validity masks
    sample["depth_path"]                  str, with depth_gt
    sample["T_cam_from_world"]            (4, 4) float32 pose of the target frame, where known
    sample["T_src_from_tgt"][frame_id]    (4, 4) float32 for each source frame, with the pose
    sample["paths"][frame_id]             str
    sample["sequence"], sample["frame_index"], sample["side"]

With ``stereo=True`` (formats with a second camera, such as SCARED), the other camera's frame taken
at the same time as the target joins every frame entry as frame id ``"s"`` (``color["s"][scale]``,
``color_aug["s"][scale]``, ``color_uint8["s"]``, ``paths["s"]``, Monodepth2's name), and::

    sample["stereo_T"]                    (4, 4) float32 T_src_from_tgt of the other camera (translation
                                          in the depth unit, mm): X_other = R X_target + t

See `selfsup_depth.data.base` for how the loaders build samples and `selfsup_depth.engine.batch` for
how the engine turns uint8 samples into what the recipes read.
"""

from __future__ import annotations

from typing import Any

import torch

__all__ = ["OUTPUTS", "STEREO_ID", "FrameId", "intrinsics_entry"]

FrameId = int | str
"""A frame id of a sample: a temporal offset (0 the target, -1 the previous frame, ...) or ``"s"``."""

STEREO_ID = "s"
"""The frame id of the other stereo camera's frame (Monodepth2's name)."""

OUTPUTS = ("pyramid", "uint8")
"""The sample forms of the loaders (``output``): float pyramids, or uint8 frames for the training engine."""


def intrinsics_entry(K_levels: torch.Tensor, output: str) -> Any:
    """A sample's ``K`` from every scale's K `(S, 3, 3)`: the dict ``{scale: (3, 3)}`` of pyramid
    samples, or the `(S, 3, 3)` tensor itself for uint8 samples (one tensor for the workers to send;
    `selfsup_depth.engine.batch.prepare_batch` unstacks it on the device).

    Examples:
        >>> levels = torch.eye(3).expand(2, 3, 3)
        >>> sorted(intrinsics_entry(levels, "pyramid")), intrinsics_entry(levels, "uint8").shape
        ([0, 1], torch.Size([2, 3, 3]))
    """
    return dict(enumerate(K_levels)) if output == "pyramid" else K_levels
