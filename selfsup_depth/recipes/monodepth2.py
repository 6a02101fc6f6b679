"""Monodepth2 (Godard et al., ICCV 2019) as a recipe of our building blocks.

Per-pixel minimum reprojection over the sources, auto-masking with the unwarped sources,
full-resolution multi-scale (each disparity upsampled before warping), edge-aware smoothness
weighted 1e-3 / 2^s, pose output scale 0.01, ImageNet-style input normalisation, and the pose
network fed frames in temporal order with the previous frame's prediction inverted; both ResNet
encoders start from ImageNet (``encoder_weights="imagenet"``, Monodepth2's ``weights_init="pretrained"``).
"""

from __future__ import annotations

import dataclasses
from typing import Any, ClassVar

import torch

from selfsup_depth._checks import check_choice
from selfsup_depth.losses import min_reprojection, photometric_error
from selfsup_depth.recipes.addons import (
    MaskAugmentation,
    MaskAugmentationConfig,
    SemanticConsistency,
    SemanticConsistencyConfig,
)
from selfsup_depth.recipes.depth_network import ENDODAC, DepthNetworkConfig
from selfsup_depth.recipes.depth_pose import (
    DepthPoseConfig,
    DepthPoseRecipe,
    load_encoder_weights,
    mean_over,
    upsample_to,
)
from selfsup_depth.recipes.stereo import STEREO_PRESETS

__all__ = ["Monodepth2", "Monodepth2Config", "Monodepth2DASS", "Monodepth2DASSConfig", "upsample_to"]


@dataclasses.dataclass
class Monodepth2Config(DepthNetworkConfig, DepthPoseConfig):
    """Monodepth2's published defaults, at AF-SfMLearner's SCARED resolution and depth range.

    Monodepth2 itself trains KITTI at 192x640 with depth 0.1-100 and the scheduler step at epoch 15;
    on SCARED we keep the AF-SfMLearner data settings so the three methods share one protocol.
    Every setting, beside its reference value and source, is on the recipes' fidelity page.

    ``encoder_weights``: ``"imagenet"`` (published), a path to a torchvision-format ResNet file, or
    ``"none"`` to train from random initialisation on purpose. The depth network and the
    intrinsics are `DepthNetworkConfig`'s fields (the ResNet DepthNet and the data's K by default).
    """

    num_layers: int = 18
    disparity_smoothness: float = 1e-3
    pose_output_scale: float = 0.01
    normalize: str | None = "monodepth2"
    automask: bool = True
    ssim_window: str = "box3"
    padding_mode: str = "border"
    encoder_weights: str | None = "imagenet"


class Monodepth2(DepthPoseRecipe):
    """Monodepth2: depth and pose networks trained with minimum reprojection and auto-masking.

    Examples:
        >>> config = Monodepth2Config(height=64, width=96, scales=(0, 1), encoder_weights="none")  # no ImageNet file
        >>> recipe = Monodepth2(config)
        >>> sorted(recipe.networks.keys())
        ['depth', 'pose']
    """

    name = "monodepth2"
    config_class = Monodepth2Config
    phases = ("main",)
    presets: ClassVar[dict[str, dict[str, Any]]] = {"endodac": ENDODAC, **STEREO_PRESETS}
    config: Monodepth2Config

    def __init__(self, config: Monodepth2Config | None = None) -> None:
        super().__init__(config or Monodepth2Config())
        load_encoder_weights(self.resnet_networks(["depth", "pose"]), self.config.encoder_weights)

    def pose_outputs(self, batch: dict[str, Any], frame_id: int) -> dict[str, torch.Tensor]:
        """The pose network on source `frame_id`: frames in temporal order, ``T_src_from_tgt`` inverted for f < 0."""
        target, source = batch["color_aug"][0][0], batch["color_aug"][frame_id][0]
        if frame_id < 0:
            return self.networks["pose"](source, target, invert=True)
        return self.networks["pose"](target, source)

    def forward(self, batch: dict[str, Any], phase: str = "main") -> dict[str, Any]:
        check_choice(phase, self.phases, "phase")
        return self.depth_pose_outputs(batch, {})

    def loss_terms(
        self, batch: dict[str, Any], outputs: dict[str, Any], phase: str = "main"
    ) -> dict[str, torch.Tensor]:
        """The two terms, each the mean over the scales (every scale's disparity upsampled to full size first).

        - ``"reprojection"``: per pixel, the minimum over the sources of the photometric error of the
          source warped by Eq. 1 (view synthesis), auto-masked with the unwarped sources' errors;
        - ``"smoothness"``: edge-aware disparity smoothness (Eq. 3), divided by 2^s.
        """
        cfg, sources = self.config, self.source_ids()
        target = batch["color"][0][0]
        identity = [photometric_error(batch["color"][f][0], target, ssim_window=cfg.ssim_window) for f in sources]

        def reprojection(s: int) -> torch.Tensor:
            errors = [photometric_error(outputs["warped"][s][f], target, ssim_window=cfg.ssim_window) for f in sources]
            loss_map, _ = min_reprojection(errors, identity if cfg.automask else None, automask=cfg.automask)
            return self.pixel_mean(loss_map, batch)

        return {"reprojection": mean_over(cfg.scales, reprojection), "smoothness": self.smoothness_term(batch, outputs)}

    def loss_weights(self, phase: str = "main") -> dict[str, float]:
        """L = reprojection + disparity_smoothness * smoothness (min-reprojection on Eq. 1 warps + Eq. 3)."""
        return {"reprojection": 1.0, "smoothness": self.config.disparity_smoothness}


@dataclasses.dataclass
class Monodepth2DASSConfig(SemanticConsistencyConfig, MaskAugmentationConfig, Monodepth2Config):
    """Monodepth2's settings plus M-DASS' DA and SS fields (both on, with M-DASS' weights)."""


class Monodepth2DASS(Monodepth2):
    """Monodepth2 with M-DASS' mask augmentation (DA, Eq. 2-3) and semantic consistency (SS, Eq. 5).

    The total is Monodepth2's plus ``da_weight * mask_depth + disparity_smoothness * mask_smoothness
    + ss_weight * semantic``; ``use_mask_augmentation`` and ``use_semantic`` switch each branch off.

    Examples:
        >>> config = Monodepth2DASSConfig(height=64, width=64, scales=(0,), vgg_block=3,
        ...                               encoder_weights="none", vgg_weights="none")  # random initialisation
        >>> recipe = Monodepth2DASS(config)
        >>> sorted(recipe.networks.keys()), [addon.name for addon in recipe.addons]
        (['depth', 'pose', 'vgg'], ['mask_augmentation', 'semantic_consistency'])
    """

    name = "monodepth2_da_ss"
    config_class = Monodepth2DASSConfig
    addon_classes = (MaskAugmentation, SemanticConsistency)

    def __init__(self, config: Monodepth2DASSConfig | None = None) -> None:
        super().__init__(config or Monodepth2DASSConfig())
