"""Monodepth2's stereo training (``use_stereo``) in the depth-and-pose recipes: the checks and the stereo pose.

With ``use_stereo`` the other stereo camera's frame ``"s"`` is one more source, warped with the
data's ``stereo_T`` (the calibration's ``T_src_from_tgt``, translation in mm) instead of a predicted
pose (Monodepth2's ``trainer.generate_images_pred``: ``T = inputs["stereo_T"]`` for frame ``"s"``).
``frame_ids=(0,)`` is Monodepth2's S (no pose network: ``use_pose_net = not (use_stereo and
frame_ids == [0])``), ``(0, -1, 1)`` its MS.
"""

from __future__ import annotations

from typing import Any

import torch

from selfsup_depth.data.samples import STEREO_ID

__all__ = ["check_stereo_config", "stereo_pose"]


def check_stereo_config(config: Any) -> None:
    """Refuse the frame and stereo settings that cannot train (a recipe config's ``frame_ids``,
    ``use_stereo``, ``intrinsics``).

    Raises:
        TypeError: ``use_stereo`` is not a bool.
        ValueError: no source at all (``frame_ids=(0,)`` without stereo), or learned intrinsics
            without a pose network to learn them.

    Examples:
        >>> from types import SimpleNamespace as Config
        >>> check_stereo_config(Config(frame_ids=(0,), use_stereo=True, intrinsics="given"))
        >>> check_stereo_config(Config(frame_ids=(0,), use_stereo=False, intrinsics="given"))  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        ValueError: frame_ids: (0,) leaves no source frame to warp; ...
    """
    if not isinstance(config.use_stereo, bool):
        raise TypeError(f"use_stereo: expected a bool, got {type(config.use_stereo).__name__}")
    temporal = [f for f in config.frame_ids if f != 0]
    if not temporal and not config.use_stereo:
        raise ValueError(
            f"frame_ids: {tuple(config.frame_ids)} leaves no source frame to warp; add neighbours "
            "(Monodepth2's [0, -1, 1]) or set use_stereo=true with stereo data (Monodepth2's S)"
        )
    if not temporal and config.intrinsics == "learn":
        raise ValueError(
            "intrinsics: 'learn' predicts K with the pose network, which frame_ids=[0] (stereo only) "
            "does not train; use the data's K (intrinsics=given) or add temporal frames"
        )


def stereo_pose(batch: dict[str, Any]) -> torch.Tensor:
    """The batch's ``stereo_T`` `(B, 4, 4)`: the ``T_src_from_tgt`` of the stereo source ``"s"``.

    Raises:
        ValueError: the batch has no ``stereo_T`` or no ``"s"`` frames (data without a second camera).
    """
    stereo_T = batch.get("stereo_T")
    if stereo_T is None or STEREO_ID not in batch.get("color", {}):
        frames = sorted(map(str, batch.get("color", {})))
        raise ValueError(
            "use_stereo: expected a batch with the stereo frame color['s'] and its 'stereo_T', got "
            f"frames {frames} and {'a' if stereo_T is not None else 'no'} stereo_T (stereo data: a "
            "SCARED-layout folder with image_03 and endoscope_calibration.yaml)"
        )
    return stereo_T
