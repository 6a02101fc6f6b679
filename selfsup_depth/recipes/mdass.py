"""M-DASS: AF-SfMLearner plus occlusion-mask augmentation (DA) and NMF semantic consistency (SS).

On top of the AF-SfMLearner main phase:

- **DA** (paper §2.2): `OcclusionMask` pastes an H/4 x W/4 rectangle into the (augmented) target;
  DepthNet predicts the masked target; Eq. 2 compares that depth with the unmasked prediction,
  detached, over the keep mask \\(M_t\\); Eq. 3 smooths the masked prediction.
- **SS** (paper §2.3): frozen VGG features of the target and both sources are factorised together
  by `NMFClusterer` (K = 4, Ding's orthogonal rule); the softmax of P is each view's segmentation,
  upsampled to full resolution; Eq. 5 warps the source segmentations into the target with the
  predicted depth and pose and takes the cross-entropy against the target's one-hot labels.

Choices the paper leaves open (each a config field, documented on the recipe page):

- DepthNet sees the masked target alone (`DepthNet` is a single-image network, as in
  AF-SfMLearner); the paper's "concatenated with the source frame" is read as the usual pairing of
  the masked target with its sources in the pose and reprojection branches;
- the unmasked and the masked target go through DepthNet in one batch (``da_joint_forward``), so
  batch normalisation uses the same statistics for both;
- the pseudo-label is the unmasked prediction at the same scale (``da_pseudo_label="unmasked"``);
- Eq. 2 is an L1 on depth in mm averaged over the keep mask, weighted ``da_weight = 0.01``;
- VGG-19 features up to relu5_4 of the frames downsampled by ``vgg_downsample = 2`` (at 256x320 the
  NMF sees 8x10 cells per view), and Eq. 5 on the full-resolution depth (scale 0) only, weighted
  ``ss_weight = 0.01`` (JDACS' weight for the same loss).

The mask placement draws its seed from torch's global generator once per batch, so training is
reproducible from the engine's seed and resumes exactly from a checkpoint. The NMF starts from a
fixed seed, so the same features always give the same pseudo-labels.
"""

from __future__ import annotations

import dataclasses
from typing import Any, ClassVar

import torch
import torch.nn.functional as F

from selfsup_depth.augment import occlusion_mask
from selfsup_depth.losses import edge_aware_smoothness, masked_depth_l1, semantic_consistency
from selfsup_depth.networks import VGGFeatures, load_weights
from selfsup_depth.recipes.af_sfmlearner import AFSfMLearner, AFSfMLearnerConfig
from selfsup_depth.segmentation import NMFClusterer, upsample_segmentation

__all__ = ["MDASS", "PRESETS", "MDASSConfig"]


@dataclasses.dataclass
class MDASSConfig(AFSfMLearnerConfig):
    """M-DASS settings: AF-SfMLearner's, plus the DA and SS switches and weights (Table 2, ID 6)."""

    use_mask_augmentation: bool = True
    mask_size: tuple[float, float] = (0.25, 0.25)
    mask_count: int = 1
    mask_fill: str = "constant"
    da_weight: float = 0.01
    da_pseudo_label: str = "unmasked"
    da_joint_forward: bool = True
    use_semantic: bool = True
    nmf_k: int = 4
    nmf_method: str = "ding"
    nmf_iters: int = 50
    nmf_temperature: float = 1.0
    vgg_arch: str = "vgg19"
    vgg_block: int = 5
    vgg_downsample: int = 2
    vgg_weights: str | None = None
    ss_weight: float = 0.01


PRESETS: dict[str, dict[str, Any]] = {
    "1": {"use_mask_augmentation": False, "use_semantic": False, "epochs": 20},
    "2": {"use_mask_augmentation": True, "use_semantic": False, "epochs": 20},
    "3": {"use_mask_augmentation": True, "use_semantic": False, "epochs": 30},
    "4": {"use_mask_augmentation": False, "use_semantic": True, "nmf_k": 4, "epochs": 20},
    "5": {"use_mask_augmentation": True, "use_semantic": True, "nmf_k": 3, "epochs": 20},
    "6": {"use_mask_augmentation": True, "use_semantic": True, "nmf_k": 4, "epochs": 20},
}
"""Table 2's ablation IDs as config overrides (ID 1 is the AF-SfMLearner baseline, ID 6 the default)."""


def _seeded_generator() -> torch.Generator:
    seed = int(torch.randint(0, 2**62, (1,)).item())
    return torch.Generator().manual_seed(seed)


class MDASS(AFSfMLearner):
    """M-DASS: the AF-SfMLearner recipe with the DA and SS branches, each switchable.

    Examples:
        >>> recipe = MDASS(MDASSConfig(height=64, width=96, scales=(0,), use_semantic=False))
        >>> recipe.phases, "vgg" in recipe.networks
        (('flow', 'main'), False)
    """

    name = "mdass"
    config_class = MDASSConfig
    presets: ClassVar[dict[str, dict[str, Any]]] = PRESETS

    def __init__(self, config: MDASSConfig | None = None) -> None:
        config = config or MDASSConfig()
        if config.da_pseudo_label != "unmasked":
            raise ValueError(f"da_pseudo_label: expected 'unmasked', got {config.da_pseudo_label!r}")
        if config.vgg_downsample < 1:
            raise ValueError(f"vgg_downsample: expected an integer >= 1, got {config.vgg_downsample}")
        super().__init__(config)
        if config.use_semantic:
            self.networks["vgg"] = VGGFeatures(config.vgg_arch, block=config.vgg_block)
            if config.vgg_weights is not None:
                load_weights(self.networks["vgg"], config.vgg_weights, strict=False)
            self.clusterer = NMFClusterer(
                k=config.nmf_k, method=config.nmf_method, iters=config.nmf_iters, temperature=config.nmf_temperature
            )

    def frozen_networks(self) -> set[str]:
        """The AF frozen networks, plus the VGG feature extractor (always frozen, in eval mode)."""
        return super().frozen_networks() | {"vgg"}

    # -- the two branches ----------------------------------------------------------------------------

    @torch.no_grad()
    def semantic_pseudo_labels(self, batch: dict[str, Any]) -> dict[int, torch.Tensor]:
        """Segmentations `{frame_id: (B, K, H, W)}` of the target and sources, from one joint NMF."""
        cfg = self.config
        frame_ids = [0, *self.source_ids()]
        images = torch.stack([batch["color"][f][0] for f in frame_ids], dim=1)  # (B, N, 3, H, W)
        B, N, _, H, W = images.shape
        flat = images.flatten(0, 1)
        if cfg.vgg_downsample > 1:
            flat = F.interpolate(flat, scale_factor=1 / cfg.vgg_downsample, mode="bilinear", align_corners=False)
        features = self.networks["vgg"](flat)
        features = features.reshape(B, N, *features.shape[1:])
        segmentation = self.clusterer(features).segmentation  # (B, N, K, h, w)
        full = upsample_segmentation(segmentation.flatten(0, 1), (H, W)).reshape(B, N, -1, H, W)
        return {f: full[:, i] for i, f in enumerate(frame_ids)}

    def target_disparities(self, batch: dict[str, Any], out: dict[str, Any]) -> dict[int, torch.Tensor]:
        """The target's disparities; with DA on, also the masked target's (stored in `out`).

        With ``da_joint_forward`` the unmasked and masked targets go through DepthNet as one batch,
        so that batch normalisation sees both in the same statistics; otherwise two passes.
        """
        cfg = self.config
        target = batch["color_aug"][0][0]
        if not cfg.use_mask_augmentation:
            return self.predict_disparities(target)
        masked, keep = occlusion_mask(
            target, size=cfg.mask_size, count=cfg.mask_count, fill=cfg.mask_fill, generator=_seeded_generator()
        )
        if cfg.da_joint_forward:
            joint = self.predict_disparities(torch.cat([target, masked]))
            disps = {s: d[: len(target)] for s, d in joint.items()}
            masked_disps = {s: d[len(target) :] for s, d in joint.items()}
        else:
            disps, masked_disps = self.predict_disparities(target), self.predict_disparities(masked)
        out["masked_target"], out["keep_mask"], out["masked_disp"] = masked, keep, masked_disps
        out["masked_depth"] = self.full_resolution_depths(masked_disps, tuple(masked.shape[-2:]))
        return disps

    def forward(self, batch: dict[str, Any], phase: str = "main") -> dict[str, Any]:
        out = super().forward(batch, phase)
        if phase != "main":
            return out
        cfg = self.config
        if cfg.use_semantic:
            out["segmentation"] = self.semantic_pseudo_labels(batch)
        return out

    def _main_losses(self, batch: dict[str, Any], outputs: dict[str, Any]) -> dict[str, torch.Tensor]:
        cfg = self.config
        terms = super()._main_losses(batch, outputs)
        if cfg.use_mask_augmentation:
            depth_terms, smooth_terms = [], []
            for s in cfg.scales:
                pseudo_label = outputs["depth"][s].detach()
                depth_terms.append(masked_depth_l1(outputs["masked_depth"][s], pseudo_label, outputs["keep_mask"]))
                masked_image = F.interpolate(
                    outputs["masked_target"], size=outputs["masked_disp"][s].shape[-2:], mode="area"
                )
                smooth_terms.append(edge_aware_smoothness(outputs["masked_disp"][s], masked_image) / 2**s)
            terms["mask_depth"] = torch.stack(depth_terms).mean()
            terms["mask_smoothness"] = torch.stack(smooth_terms).mean()
            terms["total"] = (
                terms["total"]
                + cfg.da_weight * terms["mask_depth"]
                + cfg.disparity_smoothness * terms["mask_smoothness"]
            )
        if cfg.use_semantic:
            seg = outputs["segmentation"]
            sources = self.source_ids()
            terms["semantic"] = semantic_consistency(
                [seg[f] for f in sources],
                seg[0],
                outputs["depth"][0],
                [outputs["T_src_from_tgt"][f] for f in sources],
                batch["K"][0],
            )
            terms["total"] = terms["total"] + cfg.ss_weight * terms["semantic"]
        return terms
