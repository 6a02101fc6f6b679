"""M-DASS: AF-SfMLearner plus occlusion-mask augmentation (DA) and NMF semantic consistency (SS).

M-DASS is the AF-SfMLearner recipe with two add-ons (`selfsup_depth.recipes.addons`) in its main
phase, `MaskAugmentation` and `SemanticConsistency`:

- **DA** (paper §2.2): `OcclusionMask` pastes an H/4 x W/4 rectangle into the (augmented) target;
  DepthNet predicts the masked target; Eq. 2 compares that depth with \\(D'_s\\), each source's
  predicted depth moved into the target view with the predicted pose (detached), over the keep
  mask \\(M_t\\) and the pixels the source sees; Eq. 3 smooths the masked prediction.
- **SS** (paper §2.3): frozen VGG features of the target and both sources are factorised together
  by `NMFClusterer` (K = 4, Ding's orthogonal rule); the softmax of P is each view's segmentation,
  upsampled to full resolution; Eq. 5 warps the source segmentations into the target with the
  predicted depth and pose and takes the cross-entropy against the target's one-hot labels.

Choices the paper leaves open (each a config field, documented on the recipe page):

- DepthNet sees the masked target alone (`DepthNet` is a single-image network, as in
  AF-SfMLearner); the paper's "concatenated with the source frame" is read as the usual pairing of
  the masked target with its sources in the pose and reprojection branches;
- the unmasked and the masked target (and, for \\(D'_s\\), the source frames) go through DepthNet in
  one batch (``da_joint_forward``), so batch normalisation uses the same statistics for all;
- \\(D'_s\\) (``da_pseudo_label="warped_source"``) is the source depth at the same scale, lifted,
  moved into the target camera and sampled at the Eq. 1 correspondences of the unmasked target's
  detached depth; the two sources' terms are averaged. JDACS' pseudo-label, the unmasked target's
  own prediction, is the variant ``da_pseudo_label="unmasked"``;
- Eq. 2 is an L1 on depth in mm averaged over the keep mask and over the scales, weighted
  ``da_weight = 0.01``; ``da_scales``, ``da_normalise`` and ``da_schedule`` switch to the variants
  measured on real frames, where Eq. 2 as printed collapses (the M-DASS recipe page says why);
- VGG-19 features up to relu5_4 of the frames downsampled by ``vgg_downsample = 2`` (at 256x320 the
  NMF sees 8x10 cells per view), and Eq. 5 on the full-resolution depth (scale 0) only, weighted
  ``ss_weight = 0.01`` (JDACS' weight for the same loss);
- every encoder starts from ImageNet and the VGG is ImageNet's (``encoder_weights`` and
  ``vgg_weights`` ``"imagenet"``: AF-SfMLearner's and JDACS' initialisation).

The main phase's total is AF-SfMLearner's plus ``da_weight * mask_depth`` (Eq. 2)
``+ disparity_smoothness * mask_smoothness`` (Eq. 3) ``+ ss_weight * semantic`` (Eq. 5).
"""

from __future__ import annotations

import dataclasses
from typing import Any, ClassVar

import torch

from selfsup_depth.data.samples import FrameId
from selfsup_depth.recipes.addons import (
    MaskAugmentation,
    MaskAugmentationConfig,
    SemanticConsistency,
    SemanticConsistencyConfig,
)
from selfsup_depth.recipes.af_sfmlearner import AFSfMLearner, AFSfMLearnerConfig
from selfsup_depth.recipes.depth_network import ENDODAC
from selfsup_depth.segmentation import NMFClusterer

__all__ = ["MDASS", "PRESETS", "MDASSConfig"]


@dataclasses.dataclass
class MDASSConfig(SemanticConsistencyConfig, MaskAugmentationConfig, AFSfMLearnerConfig):
    """M-DASS settings: AF-SfMLearner's, then the DA and the SS fields (Table 2, ID 6).

    The field order is AF-SfMLearner's, then `MaskAugmentationConfig`'s, then
    `SemanticConsistencyConfig`'s (dataclasses collect the bases' fields from the last base up).
    """


PRESETS: dict[str, dict[str, Any]] = {
    "1": {"use_mask_augmentation": False, "use_semantic": False, "epochs": 20},
    "2": {"use_mask_augmentation": True, "use_semantic": False, "epochs": 20},
    "3": {"use_mask_augmentation": True, "use_semantic": False, "epochs": 30},
    "4": {"use_mask_augmentation": False, "use_semantic": True, "nmf_k": 4, "epochs": 20},
    "5": {"use_mask_augmentation": True, "use_semantic": True, "nmf_k": 3, "epochs": 20},
    "6": {"use_mask_augmentation": True, "use_semantic": True, "nmf_k": 4, "epochs": 20},
}
"""Table 2's ablation IDs as config overrides (ID 1 is the AF-SfMLearner baseline, ID 6 the default)."""


class MDASS(AFSfMLearner):
    """M-DASS: the AF-SfMLearner recipe with the DA and SS add-ons, each switchable.

    Examples:
        >>> recipe = MDASS(MDASSConfig(height=64, width=96, scales=(0,), use_semantic=False, encoder_weights="none"))
        >>> recipe.phases, "vgg" in recipe.networks, [addon.name for addon in recipe.addons]
        (('flow', 'main'), False, ['mask_augmentation'])
    """

    name = "mdass"
    config_class = MDASSConfig
    presets: ClassVar[dict[str, dict[str, Any]]] = {**PRESETS, "endodac": ENDODAC}
    addon_classes = (MaskAugmentation, SemanticConsistency)

    def __init__(self, config: MDASSConfig | None = None) -> None:
        super().__init__(config or MDASSConfig())

    @property
    def clusterer(self) -> NMFClusterer:
        """The SS add-on's `NMFClusterer` (AttributeError when ``use_semantic`` is off)."""
        semantic = self.addon(SemanticConsistency.name)
        if not isinstance(semantic, SemanticConsistency):
            raise AttributeError("clusterer: the semantic add-on is off (use_semantic=False)")
        return semantic.clusterer

    def semantic_pseudo_labels(self, batch: dict[str, Any]) -> dict[FrameId, torch.Tensor]:
        """Segmentations `{frame_id: (B, K, H, W)}` of the target and sources (`SemanticConsistency.pseudo_labels`)."""
        semantic = self.addon(SemanticConsistency.name)
        if not isinstance(semantic, SemanticConsistency):
            raise ValueError("use_semantic: expected True to compute semantic pseudo-labels, got False")
        return semantic.pseudo_labels(self, batch)
