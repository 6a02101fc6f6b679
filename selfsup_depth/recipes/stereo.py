"""Monodepth2's stereo training (``use_stereo``) in the depth-and-pose recipes: the checks and the stereo pose.

With ``use_stereo`` the other stereo camera's frame ``"s"`` is one more source, warped with the
data's ``stereo_T`` (the calibration's ``T_src_from_tgt``, translation in mm) instead of a predicted
pose (Monodepth2's ``trainer.generate_images_pred``: ``T = inputs["stereo_T"]`` for frame ``"s"``).
``frame_ids=(0,)`` is Monodepth2's S (no pose network: ``use_pose_net = not (use_stereo and
frame_ids == [0])``), ``(0, -1, 1)`` its MS.
"""

from __future__ import annotations

import logging
from typing import Any

import torch

from selfsup_depth.data.samples import STEREO_ID
from selfsup_depth.data.scared import SCARED_BASELINE_MM

__all__ = ["STEREO_PRESETS", "check_stereo_config", "starting_disparity", "stereo_pose", "warn_if_out_of_reach"]

logger = logging.getLogger(__name__)


STEREO_PRESETS: dict[str, dict[str, Any]] = {
    name: {
        "use_stereo": True,
        "frame_ids": frame_ids,
        "min_depth": SCARED_BASELINE_MM,
        "max_depth": 1000 * SCARED_BASELINE_MM,
    }
    for name, frame_ids in (("S", (0,)), ("MS", (0, -1, 1)))
}
"""Monodepth2's stereo settings (``--use_stereo``; S: ``--frame_ids 0``, MS: the default frame ids) with
its depth range, 0.1-100 in units of its nominal 0.1 baseline, in mm for SCARED's 4.14 mm baseline:
``min_depth`` = 1 baseline, ``max_depth`` = 1000 baselines. For another baseline, scale both."""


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


def starting_disparity(config: Any, fx: float, baseline: float) -> float:
    """The stereo shift in pixels, ``fx * baseline / depth``, at the depth of a sigmoid of 0.5 (a new network).

    Examples:
        >>> from types import SimpleNamespace as Config
        >>> round(starting_disparity(Config(min_depth=0.1, max_depth=150.0), 78.72, 4.14), 1)  # about 0.2 mm
        1630.6
    """
    scaled = 1.0 / config.max_depth + (1.0 / config.min_depth - 1.0 / config.max_depth) * 0.5
    return fx * baseline * scaled


def warn_if_out_of_reach(config: Any, K: torch.Tensor, stereo_T: torch.Tensor, width: int) -> bool:
    """Warn when a new network's depth puts the stereo view more than half the image away; returns whether.

    Then the stereo warp samples outside the other image (clamped to its border) and gives the depth
    no gradient toward the scene: the stereo term cannot set the scale (the stereo guide measures it).
    """
    fx, baseline = float(K[..., 0, 0].mean()), float(stereo_T[..., :3, 3].norm(dim=-1).mean())
    shift = starting_disparity(config, fx, baseline)
    if shift <= width / 2:
        return False
    logger.warning(
        "use_stereo: at a new network's depth (a sigmoid of 0.5 between min_depth %g and max_depth %g) the "
        "stereo view is %.0f px away, more than half of the %d px image: the stereo warp samples outside it "
        "and gives the depth no gradient. Monodepth2 trains stereo with its depth range in baselines: "
        "min_depth = the baseline (%.3g here), max_depth = 1000 baselines (presets S and MS for SCARED's 4.14 mm)",
        config.min_depth,
        config.max_depth,
        shift,
        width,
        baseline,
    )
    return True
