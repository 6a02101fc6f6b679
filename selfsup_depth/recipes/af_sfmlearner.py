"""AF-SfMLearner (Shao et al., MedIA 2022) as a recipe: appearance flow for brightness changes.

Four networks: DepthNet, PoseNet (source first, no inversion, output scale 0.001), PositionNet
(optical flow) and TransformNet (appearance flow). Per source f and scale s:

    flow_f      = PositionNet(I_f, I_t)               target grid -> source
    flow_rev_f  = PositionNet(I_t, I_f)               source grid -> target
    I_reg_f,s   = flow_warp(I_f, up(flow_f,s))        source registered to the target
    M_f         = forward_splat_occupancy(up(flow_rev_f,0))
    C_f,s       = up(TransformNet(I_reg_f,0, I_t), s)
    I_ref_f,s   = clamp(I_t + C_f,s * M_f, 0, 1)      brightness-calibrated target
    I_f->t,s    = warp_frame(I_f, D_s, T_f, K)

Stages are configurations of one recipe (``stage``):

- ``"end_to_end"``: two phases per iteration, "flow" (PositionNet only) then "main" (the rest);
- ``"stage_one"``: the "flow" phase alone, with the stage-one loss (per-pixel min, plain smoothness);
- ``"stage_two"``: the "main" phase alone, PositionNet frozen (load it with ``position_weights``).

With an image mask in the batch (real endoscope footage: the black border around the round field
of view), ``mask_source_border`` (our extension, on by default; the published code reads frames
without a border) also leaves out the target pixels whose sample in the source falls on the
source's border, through the flow (registration) and through Eq. 1 (reprojection). Without it the
black border pulled in by the warp is a large photometric error at the rim that a far depth (no
parallax) avoids, and on the sinus clip the depth then splits into a far rim and a flat interior
at ``min_depth`` (see the real-data guide).

All four ResNet encoders start from ImageNet (``encoder_weights="imagenet"``, AF-SfMLearner's
``weights_init="pretrained"``); ``ssim_window`` sets the SSIM of both phases' photometric errors.
"""

from __future__ import annotations

import dataclasses
from typing import Any, ClassVar

import torch
from torch import nn

from selfsup_depth._checks import check_choice
from selfsup_depth.data.samples import FrameId
from selfsup_depth.losses import (
    appearance_flow_constraint,
    appearance_flow_smoothness,
    brightness_calibrated_target,
    masked_mean,
    photometric_error,
)
from selfsup_depth.networks import PositionNet, TransformNet, load_weights
from selfsup_depth.recipes.depth_network import ENDODAC, DepthNetworkConfig
from selfsup_depth.recipes.depth_pose import (
    DepthPoseConfig,
    DepthPoseRecipe,
    load_encoder_weights,
    mean_over,
    upsample_to,
)
from selfsup_depth.warp import flow_warp, forward_splat_occupancy, warp_frame

__all__ = ["AFSfMLearner", "AFSfMLearnerConfig"]

_STAGES = ("end_to_end", "stage_one", "stage_two")
_OWN_NETWORKS = ("depth", "pose", "position", "transform")


@dataclasses.dataclass
class AFSfMLearnerConfig(DepthNetworkConfig, DepthPoseConfig):
    """AF-SfMLearner's published settings (SCARED, 256x320, depth 0.1-150 mm, lr 1e-4 step 10 of 20).

    Every setting, beside its reference value and source, is on the recipes' fidelity page.
    ``encoder_weights``: ``"imagenet"`` (published, for the depth, pose, position and transform
    encoders), a path to a torchvision-format ResNet file, or ``"none"`` (random initialisation).
    The depth network and the intrinsics are `DepthNetworkConfig`'s fields (the ResNet DepthNet and
    the data's K by default; EndoDAC, built on this recipe, is the preset ``"endodac"``).
    """

    stage: str = "end_to_end"
    num_layers: int = 18
    disparity_smoothness: float = 1e-4
    position_smoothness: float = 1e-3
    transform_constraint: float = 0.01
    transform_smoothness: float = 0.01
    pose_output_scale: float = 0.001
    normalize: str | None = None
    occlusion_threshold: float = 0.95
    ssim_window: str = "box3"
    padding_mode: str = "border"
    flow_learning_rate: float = 1e-4
    mask_out_of_view: bool = False
    encoder_weights: str | None = "imagenet"
    position_weights: str | None = None
    mask_source_border: bool = True
    automask: bool = False


class AFSfMLearner(DepthPoseRecipe):
    """AF-SfMLearner: depth, pose, optical flow and appearance flow trained jointly or in stages.

    Examples:
        >>> recipe = AFSfMLearner(AFSfMLearnerConfig(height=64, width=96, scales=(0,), encoder_weights="none"))
        >>> recipe.phases, sorted(recipe.networks.keys())
        (('flow', 'main'), ['depth', 'pose', 'position', 'transform'])
    """

    name = "af_sfmlearner"
    config_class = AFSfMLearnerConfig
    presets: ClassVar[dict[str, dict[str, Any]]] = {"endodac": ENDODAC}
    config: AFSfMLearnerConfig

    def __init__(self, config: AFSfMLearnerConfig | None = None) -> None:
        config = config or AFSfMLearnerConfig()
        check_choice(config.stage, _STAGES, "stage")
        super().__init__(config)
        self.phases = {"end_to_end": ("flow", "main"), "stage_one": ("flow",), "stage_two": ("main",)}[config.stage]
        load_encoder_weights(self.resnet_networks(_OWN_NETWORKS), config.encoder_weights)
        if config.position_weights is not None:
            load_weights(self.networks["position"], config.position_weights)
        if config.stage == "stage_two":
            self.networks["position"].requires_grad_(False)

    def build_networks(self) -> dict[str, nn.Module]:
        cfg = self.config
        return {
            **super().build_networks(),
            "position": PositionNet(cfg.num_layers, scales=cfg.scales),
            "transform": TransformNet(cfg.num_layers, scales=cfg.scales),
        }

    # -- phases ----------------------------------------------------------------------------------

    def phase_networks(self, phase: str) -> list[str]:
        """ "flow": PositionNet; "main": every other network (the add-ons' too)."""
        if phase == "flow":
            return ["position"]
        return [n for n in self.networks if n != "position"]

    def frozen_networks(self) -> set[str]:
        """Networks no phase trains: PositionNet in stage two, and the add-ons' frozen networks."""
        return super().frozen_networks() | ({"position"} if self.config.stage == "stage_two" else set())

    def learning_rate(self, phase: str) -> float:
        return self.config.flow_learning_rate if phase == "flow" else self.config.learning_rate

    def pose_outputs(self, batch: dict[str, Any], frame_id: int) -> dict[str, torch.Tensor]:
        """The pose network on `[I_src, I_tgt]`, ``T_src_from_tgt`` never inverted (AF-SfMLearner's convention)."""
        return self.networks["pose"](batch["color_aug"][frame_id][0], batch["color_aug"][0][0])

    # -- the appearance side (flow, registration, occlusion, calibrated target) ---------------------

    def appearance(self, batch: dict[str, Any]) -> dict[str, Any]:
        """Optical flow per scale, sources registered to the target, and occlusion masks."""
        target_aug = batch["color_aug"][0][0]
        size = tuple(target_aug.shape[-2:])
        out: dict[str, Any] = {"flow": {}, "registered": {}, "occlusion": {}}
        for f in self.source_ids():
            flows = self.networks["position"](batch["color_aug"][f][0], target_aug)
            # AF-SfMLearner upsamples every scale's flow to full resolution without rescaling it.
            out["flow"][f] = {s: flows[f"flow_{s}"] for s in self.config.scales}
            out["registered"][f] = {
                s: flow_warp(batch["color"][f][0], upsample_to(out["flow"][f][s], size), padding_mode="border")[0]
                for s in self.config.scales
            }
            border = self._source_image_mask(batch)
            if border is not None:  # the registered pixels whose source sample lies inside the source's image
                out.setdefault("registered_in_image", {})[f] = {
                    s: (flow_warp(border, upsample_to(out["flow"][f][s], size).detach())[0] > 0.999).to(border.dtype)
                    for s in self.config.scales
                }
            with torch.no_grad():
                reverse = self.networks["position"](target_aug, batch["color_aug"][f][0])["flow_0"]
                out["occlusion"][f] = forward_splat_occupancy(
                    upsample_to(reverse, size), self.config.occlusion_threshold
                )
        return out

    def forward(self, batch: dict[str, Any], phase: str = "main") -> dict[str, Any]:
        check_choice(phase, self.phases, "phase")
        if phase == "flow":
            out = self.appearance(batch)
            if self.config.stage != "stage_one":
                # The flow step compares with the calibrated target, which carries no gradient.
                with torch.no_grad():
                    out.update(self._transform_side(batch, out))
            return out
        with torch.no_grad():  # PositionNet is not trained in this phase
            out = self.appearance(batch)
        out.update(self._transform_side(batch, out))
        out = self.depth_pose_outputs(batch, out)
        border = self._source_image_mask(batch)
        if border is not None:  # the target pixels whose Eq. 1 sample lies inside the source's image
            K = self.camera_K(batch, out)
            out["source_in_image"] = {
                s: {
                    f: (warp_frame(border, depth.detach(), out["T_src_from_tgt"][f].detach(), K)[0] > 0.999).to(
                        border.dtype
                    )
                    for f in self.source_ids()
                }
                for s, depth in out["depth"].items()
            }
        return out

    def _source_image_mask(self, batch: dict[str, Any]) -> torch.Tensor | None:
        """The image mask of the source frames at full size (the endoscope's, the target's), or None."""
        if not self.config.mask_source_border or batch.get("mask") is None:
            return None
        return self.image_mask(batch, tuple(batch["color"][0][0].shape[-2:]))

    def _transform_side(self, batch: dict[str, Any], flow_side: dict[str, Any]) -> dict[str, Any]:
        target = batch["color"][0][0]
        size = tuple(target.shape[-2:])
        appearance_flow, calibrated = {}, {}
        for f in self.source_ids():
            transforms = self.networks["transform"](flow_side["registered"][f][0], target)
            appearance_flow[f] = {s: upsample_to(transforms[f"transform_{s}"], size) for s in self.config.scales}
            calibrated[f] = {
                s: brightness_calibrated_target(target, appearance_flow[f][s], flow_side["occlusion"][f])
                for s in self.config.scales
            }
        return {"appearance_flow": appearance_flow, "calibrated": calibrated}

    # -- losses ------------------------------------------------------------------------------------

    def loss_terms(
        self, batch: dict[str, Any], outputs: dict[str, Any], phase: str = "main"
    ) -> dict[str, torch.Tensor]:
        """The phase's terms, each the mean over the scales of the mean over the sources (see `loss_weights`)."""
        check_choice(phase, self.phases, "phase")
        return self._flow_terms(batch, outputs) if phase == "flow" else self._main_terms(batch, outputs)

    def loss_weights(self, phase: str = "main") -> dict[str, float]:
        """The totals of the two phases, in AF-SfMLearner's notation (per source f and scale s).

        - "flow": ``registration`` (pe of the registered source against the calibrated target over
          the occlusion mask M; in stage one the per-pixel minimum over the sources against I_t)
          ``+ position_smoothness * flow_smoothness`` (edge-aware flow smoothness / 2^s);
        - "main": ``reprojection`` (pe of the source warped by Eq. 1 against the calibrated target,
          over M) ``+ transform_constraint * transform_constraint`` (|I_ref - I_reg| over M)
          ``+ transform_smoothness * transform_smoothness`` (appearance-flow smoothness)
          ``+ disparity_smoothness * smoothness`` (edge-aware disparity smoothness, Eq. 3, / 2^s).
        """
        cfg = self.config
        if phase == "flow":
            return {"registration": 1.0, "flow_smoothness": cfg.position_smoothness}
        return {
            "reprojection": 1.0,
            "transform_constraint": cfg.transform_constraint,
            "transform_smoothness": cfg.transform_smoothness,
            "smoothness": cfg.disparity_smoothness,
        }

    def _flow_terms(self, batch: dict[str, Any], outputs: dict[str, Any]) -> dict[str, torch.Tensor]:
        cfg, sources = self.config, self.source_ids()
        target = batch["color"][0][0]

        def pe(image: torch.Tensor, reference: torch.Tensor) -> torch.Tensor:
            return photometric_error(image, reference, ssim_window=cfg.ssim_window)

        def registration(s: int) -> torch.Tensor:
            if cfg.stage == "stage_one":
                errors = torch.stack([pe(outputs["registered"][f][s], target) for f in sources])
                return self.pixel_mean(errors.min(dim=0).values, batch)

            def occlusion(f: FrameId) -> torch.Tensor:
                inside = outputs.get("registered_in_image", {}).get(f)
                return outputs["occlusion"][f] if inside is None else outputs["occlusion"][f] * inside[s]

            return mean_over(
                sources,
                lambda f: self.pixel_mean(
                    pe(outputs["registered"][f][s], outputs["calibrated"][f][s]), batch, occlusion(f)
                ),
            )

        def smoothness(s: int) -> torch.Tensor:
            image = None if cfg.stage == "stage_one" else batch["color"][0][s]
            return mean_over(sources, lambda f: self.smoothness(outputs["flow"][f][s], image, batch, flow=True)) / 2**s

        return {
            "registration": mean_over(cfg.scales, registration),
            "flow_smoothness": mean_over(cfg.scales, smoothness),
        }

    def reprojection_mask(
        self, outputs: dict[str, Any], scale: int, source: int, batch: dict[str, Any] | None = None
    ) -> torch.Tensor:
        """The pixels the reprojection term averages over: the flow occlusion mask, with
        ``mask_out_of_view`` also the depth warp's in-view mask (the source pixel lies inside it),
        and the image mask of `batch` when it has one."""
        mask = outputs["occlusion"][source]
        if "source_in_image" in outputs:
            mask = mask * outputs["source_in_image"][scale][source]
        if self.config.mask_out_of_view:
            mask = mask * outputs["valid"][scale][source].to(mask.dtype)
        if batch is not None:
            mask = self.image_mask(batch, tuple(mask.shape[-2:]), mask)
        return mask

    def _main_terms(self, batch: dict[str, Any], outputs: dict[str, Any]) -> dict[str, torch.Tensor]:
        cfg, sources = self.config, self.source_ids()
        target = batch["color"][0][0]

        def reprojection(s: int, f: int) -> torch.Tensor:
            error = photometric_error(outputs["warped"][s][f], outputs["calibrated"][f][s], ssim_window=cfg.ssim_window)
            mask = self.reprojection_mask(outputs, s, f, batch)
            if cfg.automask:  # Monodepth2's auto-mask, per source: leave out what standing still explains better
                with torch.no_grad():
                    still = photometric_error(
                        batch["color"][f][0], outputs["calibrated"][f][s], ssim_window=cfg.ssim_window
                    )
                mask = mask * (error.detach() < still).to(mask.dtype)
            return masked_mean(error, mask)

        def occlusion(f: int) -> torch.Tensor:  # the flow occlusion mask inside the image mask
            return self.image_mask(batch, tuple(target.shape[-2:]), outputs["occlusion"][f])

        def constraint(s: int, f: int) -> torch.Tensor:
            return appearance_flow_constraint(
                outputs["calibrated"][f][s], outputs["registered"][f][0].detach(), occlusion(f)
            )

        def transform_smoothness(s: int, f: int) -> torch.Tensor:
            return appearance_flow_smoothness(
                outputs["appearance_flow"][f][s], target, outputs["registered"][f][s].detach(), occlusion(f)
            )

        def over_scales_and_sources(term) -> torch.Tensor:
            return mean_over(cfg.scales, lambda s: mean_over(sources, lambda f: term(s, f)))

        return {
            "reprojection": over_scales_and_sources(reprojection),
            "transform_constraint": over_scales_and_sources(constraint),
            "transform_smoothness": over_scales_and_sources(transform_smoothness),
            "smoothness": self.smoothness_term(batch, outputs),
        }
