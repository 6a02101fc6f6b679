"""The two forms of a training sample (``output``) and how each carries K.

See `selfsup_depth.data.base` for the whole sample layout and `selfsup_depth.engine.batch` for how
the engine turns uint8 samples into what the recipes read.
"""

from __future__ import annotations

from typing import Any

import torch

__all__ = ["OUTPUTS", "intrinsics_entry"]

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
