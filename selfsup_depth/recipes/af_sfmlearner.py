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
"""

from __future__ import annotations

import dataclasses
from typing import Any

import torch
from torch import nn

from selfsup_depth._checks import check_choice
from selfsup_depth.losses import (
    appearance_flow_constraint,
    appearance_flow_smoothness,
    brightness_calibrated_target,
    edge_aware_smoothness,
    flow_smoothness,
    masked_mean,
    photometric_error,
)
from selfsup_depth.networks import DepthNet, PoseNet, PositionNet, TransformNet, load_weights
from selfsup_depth.recipes.base import RecipeConfig
from selfsup_depth.recipes.monodepth2 import Monodepth2, load_encoder_weights, upsample_to
from selfsup_depth.warp import flow_warp, forward_splat_occupancy

__all__ = ["AFSfMLearner", "AFSfMLearnerConfig"]

_STAGES = ("end_to_end", "stage_one", "stage_two")


@dataclasses.dataclass
class AFSfMLearnerConfig(RecipeConfig):
    """AF-SfMLearner's published settings (SCARED, 256x320, depth 0.1-150 mm, lr 1e-4 step 10 of 20)."""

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
    encoder_weights: str | None = None
    position_weights: str | None = None


class AFSfMLearner(Monodepth2):
    """AF-SfMLearner: depth, pose, optical flow and appearance flow trained jointly or in stages.

    Examples:
        >>> recipe = AFSfMLearner(AFSfMLearnerConfig(height=64, width=96, scales=(0,)))
        >>> recipe.phases, sorted(recipe.networks.keys())
        (('flow', 'main'), ['depth', 'pose', 'position', 'transform'])
    """

    name = "af_sfmlearner"
    config_class = AFSfMLearnerConfig

    def __init__(self, config: AFSfMLearnerConfig | None = None) -> None:
        config = config or AFSfMLearnerConfig()
        check_choice(config.stage, _STAGES, "stage")
        nn.Module.__init__(self)
        self.config = config
        self.phases = {"end_to_end": ("flow", "main"), "stage_one": ("flow",), "stage_two": ("main",)}[config.stage]
        self.networks = nn.ModuleDict(
            {
                "depth": DepthNet(config.num_layers, normalize=config.normalize, scales=config.scales),
                "pose": PoseNet(config.num_layers, normalize=config.normalize, output_scale=config.pose_output_scale),
                "position": PositionNet(config.num_layers, scales=config.scales),
                "transform": TransformNet(config.num_layers, scales=config.scales),
            }
        )
        load_encoder_weights(list(self.networks.values()), config.encoder_weights)
        if config.position_weights is not None:
            load_weights(self.networks["position"], config.position_weights)
        if config.stage == "stage_two":
            self.networks["position"].requires_grad_(False)

    # -- phases ----------------------------------------------------------------------------------

    def phase_networks(self, phase: str) -> list[str]:
        if phase == "flow":
            return ["position"]
        names = list(self.networks.keys())
        return [n for n in names if n != "position"]

    def frozen_networks(self) -> set[str]:
        """Networks no phase trains: PositionNet in stage two."""
        return {"position"} if self.config.stage == "stage_two" else set()

    def phase_parameters(self, phase: str) -> list[nn.Parameter]:
        frozen = self.frozen_networks()
        return [p for n in self.phase_networks(phase) if n not in frozen for p in self.networks[n].parameters()]

    def learning_rate(self, phase: str) -> float:
        return self.config.flow_learning_rate if phase == "flow" else self.config.learning_rate

    def train_phase(self, phase: str) -> None:
        """Train the phase's networks; the others run in eval mode without gradients."""
        trainable = set(self.phase_networks(phase)) - self.frozen_networks()
        for name, network in self.networks.items():
            network.train(name in trainable)
            network.requires_grad_(name in trainable)

    def predict_pose(self, batch: dict[str, Any], frame_id: int) -> torch.Tensor:
        """`T_src_from_tgt` from `[I_src, I_tgt]`, never inverted (AF-SfMLearner's convention)."""
        return self.networks["pose"](batch["color_aug"][frame_id][0], batch["color_aug"][0][0])["T_src_from_tgt"]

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
        target = batch["color_aug"][0][0]
        disps = self.target_disparities(batch, out)
        depths = self.full_resolution_depths(disps, tuple(target.shape[-2:]))
        poses = {f: self.predict_pose(batch, f) for f in self.source_ids()}
        out.update({"disp": disps, "depth": depths, "T_src_from_tgt": poses, **self.warp_sources(batch, depths, poses)})
        return out

    def target_disparities(self, batch: dict[str, Any], out: dict[str, Any]) -> dict[int, torch.Tensor]:
        """The target's disparities per scale (a hook: M-DASS adds the masked target to the same pass)."""
        return self.predict_disparities(batch["color_aug"][0][0])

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

    def losses(self, batch: dict[str, Any], outputs: dict[str, Any], phase: str = "main") -> dict[str, torch.Tensor]:
        check_choice(phase, self.phases, "phase")
        return self._flow_losses(batch, outputs) if phase == "flow" else self._main_losses(batch, outputs)

    def _flow_losses(self, batch: dict[str, Any], outputs: dict[str, Any]) -> dict[str, torch.Tensor]:
        cfg, sources = self.config, self.source_ids()
        target = batch["color"][0][0]
        registration, smoothness = [], []
        for s in cfg.scales:
            if cfg.stage == "stage_one":
                errors = torch.stack([photometric_error(outputs["registered"][f][s], target) for f in sources])
                registration.append(errors.min(dim=0).values.mean())
                smooth = [flow_smoothness(outputs["flow"][f][s]) for f in sources]
            else:
                registration.append(
                    sum(
                        masked_mean(
                            photometric_error(outputs["registered"][f][s], outputs["calibrated"][f][s]),
                            outputs["occlusion"][f],
                        )
                        for f in sources
                    )
                    / len(sources)
                )
                smooth = [flow_smoothness(outputs["flow"][f][s], batch["color"][0][s]) for f in sources]
            smoothness.append(sum(smooth) / len(sources) / 2**s)
        terms = {"registration": torch.stack(registration).mean(), "flow_smoothness": torch.stack(smoothness).mean()}
        terms["total"] = terms["registration"] + cfg.position_smoothness * terms["flow_smoothness"]
        return terms

    def reprojection_mask(self, outputs: dict[str, Any], scale: int, source: int) -> torch.Tensor:
        """The pixels the reprojection term averages over: the flow occlusion mask, and with
        ``mask_out_of_view`` also the depth warp's in-view mask (the source pixel lies inside it)."""
        mask = outputs["occlusion"][source]
        if self.config.mask_out_of_view:
            mask = mask * outputs["valid"][scale][source].to(mask.dtype)
        return mask

    def _main_losses(self, batch: dict[str, Any], outputs: dict[str, Any]) -> dict[str, torch.Tensor]:
        cfg, sources = self.config, self.source_ids()
        target = batch["color"][0][0]
        n = len(sources)
        reprojection, constraint, af_smooth, smoothness = [], [], [], []
        for s in cfg.scales:
            reprojection.append(
                sum(
                    masked_mean(
                        photometric_error(
                            outputs["warped"][s][f], outputs["calibrated"][f][s], ssim_window=cfg.ssim_window
                        ),
                        self.reprojection_mask(outputs, s, f),
                    )
                    for f in sources
                )
                / n
            )
            constraint.append(
                sum(
                    appearance_flow_constraint(
                        outputs["calibrated"][f][s], outputs["registered"][f][0].detach(), outputs["occlusion"][f]
                    )
                    for f in sources
                )
                / n
            )
            af_smooth.append(
                sum(
                    appearance_flow_smoothness(
                        outputs["appearance_flow"][f][s],
                        target,
                        outputs["registered"][f][s].detach(),
                        outputs["occlusion"][f],
                    )
                    for f in sources
                )
                / n
            )
            smoothness.append(edge_aware_smoothness(outputs["disp"][s], batch["color"][0][s]) / 2**s)
        terms = {
            "reprojection": torch.stack(reprojection).mean(),
            "transform_constraint": torch.stack(constraint).mean(),
            "transform_smoothness": torch.stack(af_smooth).mean(),
            "smoothness": torch.stack(smoothness).mean(),
        }
        terms["total"] = (
            terms["reprojection"]
            + cfg.transform_constraint * terms["transform_constraint"]
            + cfg.transform_smoothness * terms["transform_smoothness"]
            + cfg.disparity_smoothness * terms["smoothness"]
        )
        return terms
