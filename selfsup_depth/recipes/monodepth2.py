"""Monodepth2 (Godard et al., ICCV 2019) as a recipe of our building blocks.

Per-pixel minimum reprojection over the sources, auto-masking with the unwarped sources,
full-resolution multi-scale (each disparity upsampled before warping), edge-aware smoothness
weighted 1e-3 / 2^s, pose output scale 0.01, ImageNet-style input normalisation, and the pose
network fed frames in temporal order with the previous frame's prediction inverted.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from selfsup_depth.losses import edge_aware_smoothness, min_reprojection, photometric_error
from selfsup_depth.networks import DepthNet, PoseNet, disp_to_depth, load_weights
from selfsup_depth.recipes.base import Recipe, RecipeConfig
from selfsup_depth.warp import warp_frame

__all__ = ["Monodepth2", "Monodepth2Config", "upsample_to"]


@dataclasses.dataclass
class Monodepth2Config(RecipeConfig):
    """Monodepth2's published defaults, at AF-SfMLearner's SCARED resolution and depth range.

    Monodepth2 itself trains KITTI at 192x640 with depth 0.1-100 and the scheduler step at epoch 15;
    on SCARED we keep the AF-SfMLearner data settings so the three methods share one protocol.
    """

    num_layers: int = 18
    disparity_smoothness: float = 1e-3
    pose_output_scale: float = 0.01
    normalize: str | None = "monodepth2"
    automask: bool = True
    ssim_window: str = "box3"
    padding_mode: str = "border"
    encoder_weights: str | None = None


def upsample_to(x: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """Bilinear upsampling to `size` (align_corners=False, as Monodepth2's multi-scale does)."""
    if tuple(x.shape[-2:]) == tuple(size):
        return x
    return F.interpolate(x, size=size, mode="bilinear", align_corners=False)


def load_encoder_weights(networks: list[nn.Module], path: str | None) -> None:
    """Load a local ImageNet ResNet file into the encoder of every network (None: random init)."""
    if path is None:
        return
    for network in networks:
        load_weights(network.encoder, path, strict=False)


class Monodepth2(Recipe):
    """Monodepth2: depth and pose networks trained with minimum reprojection and auto-masking.

    Examples:
        >>> config = Monodepth2Config(height=64, width=96, scales=(0, 1))
        >>> recipe = Monodepth2(config)
        >>> sorted(recipe.networks.keys())
        ['depth', 'pose']
    """

    name = "monodepth2"
    config_class = Monodepth2Config
    phases = ("main",)

    def __init__(self, config: Monodepth2Config | None = None) -> None:
        config = config or Monodepth2Config()
        super().__init__(config)
        self.networks = nn.ModuleDict(
            {
                "depth": DepthNet(config.num_layers, normalize=config.normalize, scales=config.scales),
                "pose": PoseNet(config.num_layers, normalize=config.normalize, output_scale=config.pose_output_scale),
            }
        )
        load_encoder_weights([self.networks["depth"], self.networks["pose"]], config.encoder_weights)

    # -- shared pieces (used by the subclasses too) ------------------------------------------------

    def predict_disparities(self, image: torch.Tensor) -> dict[int, torch.Tensor]:
        """Sigmoid disparities per scale `{s: (B, 1, H/2^s, W/2^s)}`."""
        out = self.networks["depth"](image)
        return {s: out[f"disp_{s}"] for s in self.config.scales}

    def full_resolution_depths(self, disps: dict[int, torch.Tensor], size: tuple[int, int]) -> dict[int, torch.Tensor]:
        """Depth in mm at full resolution for every scale (each disparity upsampled first)."""
        cfg = self.config
        return {s: disp_to_depth(upsample_to(d, size), cfg.min_depth, cfg.max_depth)[1] for s, d in disps.items()}

    def predict_pose(self, batch: dict[str, Any], frame_id: int) -> torch.Tensor:
        """`T_src_from_tgt` `(B, 4, 4)` of source `frame_id`: temporal order, inverted for f < 0."""
        target, source = batch["color_aug"][0][0], batch["color_aug"][frame_id][0]
        if frame_id < 0:
            return self.networks["pose"](source, target, invert=True)["T_src_from_tgt"]
        return self.networks["pose"](target, source)["T_src_from_tgt"]

    def source_ids(self) -> list[int]:
        return [f for f in self.config.frame_ids if f != 0]

    def warp_sources(
        self, batch: dict[str, Any], depths: dict[int, torch.Tensor], poses: dict[int, torch.Tensor]
    ) -> dict[str, dict]:
        """Warp every source into the target with every scale's depth: `{"warped"|"valid": {s: {f: ...}}}`."""
        warped: dict[int, dict[int, torch.Tensor]] = {}
        valid: dict[int, dict[int, torch.Tensor]] = {}
        K = batch["K"][0]
        for s, depth in depths.items():
            warped[s], valid[s] = {}, {}
            for f in self.source_ids():
                warped[s][f], valid[s][f] = warp_frame(
                    batch["color"][f][0], depth, poses[f], K, padding_mode=self.config.padding_mode
                )
        return {"warped": warped, "valid": valid}

    # -- the recipe ----------------------------------------------------------------------------------

    def forward(self, batch: dict[str, Any], phase: str = "main") -> dict[str, Any]:
        target = batch["color_aug"][0][0]
        disps = self.predict_disparities(target)
        depths = self.full_resolution_depths(disps, tuple(target.shape[-2:]))
        poses = {f: self.predict_pose(batch, f) for f in self.source_ids()}
        return {"disp": disps, "depth": depths, "T_src_from_tgt": poses, **self.warp_sources(batch, depths, poses)}

    def losses(self, batch: dict[str, Any], outputs: dict[str, Any], phase: str = "main") -> dict[str, torch.Tensor]:
        cfg = self.config
        target = batch["color"][0][0]
        identity = [
            photometric_error(batch["color"][f][0], target, ssim_window=cfg.ssim_window) for f in self.source_ids()
        ]
        reprojection, smoothness = [], []
        for s in cfg.scales:
            errors = [
                photometric_error(outputs["warped"][s][f], target, ssim_window=cfg.ssim_window)
                for f in self.source_ids()
            ]
            loss_map, _ = min_reprojection(errors, identity if cfg.automask else None, automask=cfg.automask)
            reprojection.append(loss_map.mean())
            smoothness.append(edge_aware_smoothness(outputs["disp"][s], batch["color"][0][s]) / 2**s)
        terms = {
            "reprojection": torch.stack(reprojection).mean(),
            "smoothness": torch.stack(smoothness).mean(),
        }
        terms["total"] = terms["reprojection"] + cfg.disparity_smoothness * terms["smoothness"]
        return terms

    def phase_parameters(self, phase: str) -> list[nn.Parameter]:
        return list(self.networks.parameters())

    @torch.no_grad()
    def predict_depth(self, images: torch.Tensor) -> torch.Tensor:
        disp = self.networks["depth"](images)["disp_0"]
        return disp_to_depth(disp, self.config.min_depth, self.config.max_depth)[1]
