r"""Add-ons: extra training branches any depth-and-pose recipe can take (M-DASS' DA and SS).

An add-on is a plain object, not a module: its sub-networks live in the recipe's
``recipe.networks`` (so DDP and checkpoints see one object), its settings are fields of the recipe's
config (each add-on has a config mixin dataclass), and the recipe calls its hooks:

- `AddOn.build_networks` once, when the recipe is built;
- `AddOn.joint_depth_images` before the target's DepthNet pass (images to run in the same batch);
- `AddOn.forward` after the depth side of the phase that trains depth (``"main"``), for extra outputs;
- `AddOn.loss_terms` and `AddOn.loss_weights` in that phase, for named terms added to the total.

The two add-ons of M-DASS:

- `MaskAugmentation` (DA, paper §2.2): `OcclusionMask` pastes an H/4 x W/4 rectangle into the
  augmented target; DepthNet predicts the masked target; Eq. 2 (`losses.masked_depth_l1`) compares
  that depth with a pseudo-label over the keep mask \(M_t\): by default the paper's \(D'_s\),
  each source's depth moved into the target view with the predicted pose; Eq. 3 smooths the
  masked prediction.
- `SemanticConsistency` (SS, paper §2.3): frozen VGG features of the target and the sources are
  factorised together by `NMFClusterer`; the softmax of P is each view's segmentation, upsampled to
  full resolution; Eq. 5 (`losses.semantic_consistency`) warps the source segmentations into the
  target with the predicted depth and pose and takes the cross-entropy against the target's labels.

A recipe takes them by listing them in `Recipe.addon_classes` and mixing their config dataclasses
into its own (see `selfsup_depth.recipes.mdass` and `selfsup_depth.recipes.monodepth2`).

The mask placement draws its seed from torch's global generator once per batch, so training is
reproducible from the engine's seed and resumes exactly from a checkpoint. The NMF starts from a
fixed seed, so the same features always give the same pseudo-labels.
"""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING, Any, ClassVar

import torch
import torch.nn.functional as F
from torch import nn

from selfsup_depth._checks import check_choice
from selfsup_depth.augment import OcclusionMask
from selfsup_depth.data.samples import FrameId
from selfsup_depth.losses import semantic_consistency
from selfsup_depth.losses.depth import NORMALISATIONS, masked_depth_l1
from selfsup_depth.networks import VGGFeatures, load_pretrained
from selfsup_depth.recipes.base import initial_weights_skipped
from selfsup_depth.recipes.depth_pose import mean_over
from selfsup_depth.recipes.schedules import DA_SCHEDULES, da_schedule_factor
from selfsup_depth.segmentation import NMFClusterer, upsample_segmentation

if TYPE_CHECKING:
    from selfsup_depth.recipes.depth_pose import DepthPoseRecipe

__all__ = ["AddOn", "MaskAugmentation", "MaskAugmentationConfig", "SemanticConsistency", "SemanticConsistencyConfig"]


@dataclasses.dataclass
class MaskAugmentationConfig:
    r"""DA settings (a mixin of recipe configs): the mask, the Eq. 2 pseudo-label and weight.

    Attributes:
        use_mask_augmentation: build the add-on.
        mask_size: `(height, width)` of each rectangle as fractions of the image (the paper's quarter).
        mask_count: rectangles per image.
        mask_fill: "constant" (zeros), "mean" or "noise" (see `augment.occlusion_mask`).
        da_weight: weight of Eq. 2 (depth in mm) in the total; Eq. 3 takes the recipe's
            ``disparity_smoothness``.
        da_pseudo_label: what Eq. 2 compares the masked prediction with (`MaskAugmentation.PSEUDO_LABELS`):
            ``"warped_source"`` (the paper's Eq. 2): each source's predicted depth, moved into the
            target view with the predicted pose (\(D'_s\)), over \(M_t\) and the pixels that
            source sees, averaged over the sources; ``"unmasked"`` (JDACS' choice): the unmasked
            target's prediction at the same scale. Both are detached.
        da_normalise: how Eq. 2 compares the two depth maps (`losses.masked_depth_l1`):
            ``"none"`` (the default): the L1 of depths, as the equation is printed; ``"mean"``: each
            image's L1 over its pseudo-label's mean; ``"log"``: the L1 of log depths (a logit
            gradient at most the weight at every depth); ``"scale_invariant"``: the L1 of log depths
            with each image's mean log depth removed, blind to the depth's level and unit. Each
            measured on real frames on the M-DASS recipe page; none has yet been shown to learn there.
        da_joint_forward: run the unmasked and the masked target (and, for ``"warped_source"``, the
            source frames whose depths make \(D'_s\)) through DepthNet as one batch, so that batch
            normalisation normalises the prediction and its pseudo-label with the same statistics
            (otherwise separate passes, each normalised by its own batch: then a flat, saturated
            disparity is the cheapest way to make them agree, and on the synthetic demo the depth
            collapsed to it).
        da_schedule: the factor on ``da_weight`` over the run (`da_schedule_factor`): ``"constant"``
            (the default: the paper states no schedule), ``"jdacs"`` (JDACS' growing weight, 1/16
            doubled at 10, 20, 30 and 40 % of the run) or ``"ramp"`` (0, then linear up over
            ``da_ramp``).
        da_ramp: ``(start, end)`` fractions of the run of the ``"ramp"`` schedule.
        da_scales: the output scales Eq. 2 is averaged over: ``"all"`` (the default: every scale of
            the recipe, as its photometric term; JDACS-ms) or ``"finest"`` (the full-resolution depth
            only, as Eq. 5 and JDACS' single-scale augmentation loss). With ``"all"`` the coarse heads,
            whose receptive field covers the frame, stop following the image to agree with the
            pseudo-label and split to both depth caps on real frames (the M-DASS recipe page).
    """

    use_mask_augmentation: bool = True
    mask_size: tuple[float, float] = (0.25, 0.25)
    mask_count: int = 1
    mask_fill: str = "constant"
    da_weight: float = 0.01
    da_pseudo_label: str = "warped_source"
    da_normalise: str = "none"
    da_joint_forward: bool = True
    da_schedule: str = "constant"
    da_ramp: tuple[float, float] = (0.0, 0.5)
    da_scales: str = "all"


@dataclasses.dataclass
class SemanticConsistencyConfig:
    """SS settings (a mixin of recipe configs): the NMF, the VGG features and the Eq. 5 weight.

    Attributes:
        use_semantic: build the add-on.
        nmf_k: number of semantic classes K.
        nmf_method: NMF update rule (``"ding"``: orthogonal, the paper's).
        nmf_iters: NMF iterations.
        nmf_temperature: τ of the softmax over P.
        vgg_arch: ``"vgg19"`` or ``"vgg16"``.
        vgg_block: the last VGG block whose features are factorised (5: relu5_4 on VGG-19).
        vgg_downsample: the frames are downsampled by this integer factor (>= 1) before VGG.
        vgg_weights: ``"imagenet"`` (JDACS' ImageNet VGG, from a local torchvision file; nothing is
            downloaded), a path to such a file, or ``"none"`` (random features, on purpose).
        ss_weight: weight of Eq. 5 in the total.
    """

    use_semantic: bool = True
    nmf_k: int = 4
    nmf_method: str = "ding"
    nmf_iters: int = 50
    nmf_temperature: float = 1.0
    vgg_arch: str = "vgg19"
    vgg_block: int = 5
    vgg_downsample: int = 2
    vgg_weights: str | None = "imagenet"
    ss_weight: float = 0.01


class AddOn:
    """Base class of the add-ons: the hooks a `DepthPoseRecipe` calls (each a no-op here).

    Subclasses set `name` (unique per recipe), `config_class` (the config mixin whose fields they
    read) and `switch` (the boolean field that builds them).
    """

    name: ClassVar[str] = ""
    config_class: ClassVar[type] = object
    switch: ClassVar[str] = ""
    phase: ClassVar[str] = "main"
    """The phase whose forward pass and total the add-on joins (the one that trains depth)."""

    def __init__(self, config: Any) -> None:
        self.config = config

    @classmethod
    def check_config(cls, config: Any) -> None:
        """Raise TypeError unless `config` has the add-on's fields, ValueError for a bad value."""
        if not isinstance(config, cls.config_class):
            raise TypeError(
                f"config: expected a config with the {cls.config_class.__name__} fields for the {cls.name} add-on, "
                f"got {type(config).__name__}"
            )

    @classmethod
    def enabled(cls, config: Any) -> bool:
        """Whether `config` switches the add-on on."""
        return bool(getattr(config, cls.switch))

    def build_networks(self) -> dict[str, nn.Module]:
        """Sub-networks to register in ``recipe.networks`` by name."""
        return {}

    def frozen_networks(self) -> set[str]:
        """The add-on's networks that no phase trains."""
        return set()

    def joint_depth_images(
        self, recipe: DepthPoseRecipe, batch: dict[str, Any], outputs: dict[str, Any]
    ) -> torch.Tensor | None:
        """Images `(B', 3, H, W)` to run through DepthNet in the target's batch (None: none).

        Called before the target's depth pass; may add entries to `outputs`.
        """
        return None

    def forward(
        self,
        recipe: DepthPoseRecipe,
        batch: dict[str, Any],
        outputs: dict[str, Any],
        joint_disparities: dict[int, torch.Tensor] | None,
    ) -> dict[str, Any]:
        """Extra outputs, given the recipe's (``"disp"``, ``"depth"``, ``"T_src_from_tgt"``, warps).

        `joint_disparities` are those of `joint_depth_images` `{s: (B', 1, H/2^s, W/2^s)}`, or None.
        """
        return {}

    def loss_terms(self, recipe: DepthPoseRecipe, batch: dict[str, Any], outputs: dict[str, Any]) -> dict[str, Any]:
        """Named scalar loss terms."""
        return {}

    def loss_weights(self, config: Any) -> dict[str, float]:
        """The weight of each of `loss_terms` in the total."""
        return {}

    def schedule(self, config: Any, progress: float) -> dict[str, float]:
        """Factors on `loss_weights` at `progress` (the run's fraction done, in [0, 1]); {}: none."""
        return {}


def _seeded_generator() -> torch.Generator:
    seed = int(torch.randint(0, 2**62, (1,)).item())
    return torch.Generator().manual_seed(seed)


class MaskAugmentation(AddOn):
    r"""DA: the occlusion-mask augmentation with the Eq. 2 depth loss and the Eq. 3 smoothness.

    Outputs: ``"masked_target"`` `(B, 3, H, W)`, ``"keep_mask"`` `(B, 1, H, W)` (\(M_t\), 1 where the
    image is left alone), ``"masked_disp"`` `{s: (B, 1, H/2^s, W/2^s)}` and ``"masked_depth"``
    `{s: (B, 1, H, W)}` in mm. Terms: ``"mask_depth"`` (Eq. 2, weight ``da_weight``) and
    ``"mask_smoothness"`` (Eq. 3 on the masked prediction, weight ``disparity_smoothness``).

    Each Eq. 2 pseudo-label mode is a method named in `PSEUDO_LABELS`, called per scale with the
    recipe, the batch (frames, ``K``) and the outputs (the target's depths, the ``T_src_from_tgt``
    poses, and for the modes in `SOURCE_DEPTH_MODES` the sources' depths ``"source_depth"``
    `{f: {s: (B, 1, H, W)}}` in mm, detached: predicted in the joint DepthNet batch with
    ``da_joint_forward``, else in no-grad passes of their own).

    ``"warped_source"`` (the paper's Eq. 2): for each source f, DepthNet's depth of the source frame
    at scale s is moved into the target view with the predicted pose by
    `losses.source_depth_to_target` (each source pixel is lifted with its depth, moved into the
    target camera, its z kept, and sampled at the target pixel's Eq. 1 correspondence). The target
    depth that locates the correspondences is the *unmasked* target's prediction at the same
    scale, detached: it is DepthNet's estimate of the whole target, not corrupted by the rectangle
    that Eq. 2 is teaching it to see through, and it carries no gradient, so the pseudo-label is a
    fixed target. Eq. 2 is then the mean of \(|D_t^{mask} - D'_s|\) over \(M_t\) times the pixels
    that source sees (in its view, in front of it, from four source pixels with depth), and the two
    sources' means are averaged (AF-SfMLearner's ½Σ_f). No gradient reaches the source depth or the
    pose from this term.

    Examples:
        >>> from selfsup_depth.recipes import create_recipe
        >>> recipe = create_recipe("mdass", overrides={"height": 64, "width": 64, "scales": (0,),
        ...                                            "use_semantic": False, "encoder_weights": "none"})
        >>> recipe.addon("mask_augmentation").loss_weights(recipe.config)
        {'mask_depth': 0.01, 'mask_smoothness': 0.0001}
    """

    name = "mask_augmentation"
    config_class = MaskAugmentationConfig
    switch = "use_mask_augmentation"
    PSEUDO_LABELS: ClassVar[dict[str, str]] = {
        "warped_source": "_warped_source_mask_depth",
        "unmasked": "_unmasked_mask_depth",
    }
    """Eq. 2 pseudo-label modes: the method computing Eq. 2 at one scale with that pseudo-label."""
    SOURCE_DEPTH_MODES: ClassVar[frozenset[str]] = frozenset({"warped_source"})
    """The modes whose forward pass also predicts the sources' depths (``outputs["source_depth"]``)."""

    def __init__(self, config: MaskAugmentationConfig) -> None:
        super().__init__(config)
        self.occlude = OcclusionMask(size=config.mask_size, count=config.mask_count, fill=config.mask_fill)

    @classmethod
    def check_config(cls, config: Any) -> None:
        super().check_config(config)
        check_choice(config.da_pseudo_label, tuple(cls.PSEUDO_LABELS), "da_pseudo_label")
        check_choice(config.da_normalise, NORMALISATIONS, "da_normalise")
        check_choice(config.da_schedule, DA_SCHEDULES, "da_schedule")
        check_choice(config.da_scales, ("all", "finest"), "da_scales")
        start, end = config.da_ramp
        if not 0 <= start < end <= 1:
            raise ValueError(f"da_ramp: expected (start, end) with 0 <= start < end <= 1, got {tuple(config.da_ramp)}")

    def joint_depth_images(
        self, recipe: DepthPoseRecipe, batch: dict[str, Any], outputs: dict[str, Any]
    ) -> torch.Tensor | None:
        """Mask the augmented target (``outputs["masked_target"]``, ``["keep_mask"]``); joint: return it,
        followed by the source frames for the modes that predict source depths (`SOURCE_DEPTH_MODES`)."""
        masked, keep = self.occlude(batch["color_aug"][0][0], generator=_seeded_generator())
        outputs["masked_target"], outputs["keep_mask"] = masked, keep
        if not self.config.da_joint_forward:
            return None
        if self.config.da_pseudo_label in self.SOURCE_DEPTH_MODES:
            return torch.cat([masked, *(batch["color_aug"][f][0] for f in recipe.source_ids())])
        return masked

    def forward(
        self,
        recipe: DepthPoseRecipe,
        batch: dict[str, Any],
        outputs: dict[str, Any],
        joint_disparities: dict[int, torch.Tensor] | None,
    ) -> dict[str, Any]:
        masked = outputs["masked_target"]
        size, n = tuple(masked.shape[-2:]), len(masked)
        with_sources = self.config.da_pseudo_label in self.SOURCE_DEPTH_MODES
        if joint_disparities is None:
            disps = recipe.predict_disparities(masked)
            source_depth = self.source_depths(recipe, batch) if with_sources else None
        else:  # joint: the masked target, then (with sources) each source, in `joint_depth_images`' order
            disps = {s: d[:n] for s, d in joint_disparities.items()}
            source_depth = None
            if with_sources:
                source_depth = {
                    f: recipe.full_resolution_depths(
                        {s: d[n * (i + 1) : n * (i + 2)].detach() for s, d in joint_disparities.items()}, size
                    )
                    for i, f in enumerate(recipe.source_ids())
                }
        out: dict[str, Any] = {"masked_disp": disps, "masked_depth": recipe.full_resolution_depths(disps, size)}
        if source_depth is not None:
            out["source_depth"] = source_depth
        return out

    @torch.no_grad()
    def source_depths(self, recipe: DepthPoseRecipe, batch: dict[str, Any]) -> dict[FrameId, dict[int, torch.Tensor]]:
        """DepthNet's full-resolution depth `{f: {s: (B, 1, H, W)}}` in mm of every source (augmented) frame.

        Predicted without gradient, with the networks in the phase's mode, one pass per source (used
        with ``da_joint_forward=False``; joint, the sources are in the target's DepthNet batch).
        """
        return {f: recipe.predict_depths(batch["color_aug"][f][0]) for f in recipe.source_ids()}

    def _keep_mask(self, recipe: DepthPoseRecipe, batch: dict[str, Any], outputs: dict[str, Any]) -> torch.Tensor:
        r"""\(M_t\) inside the batch's image mask (`DepthPoseRecipe.image_mask`)."""
        keep = outputs["keep_mask"]
        return recipe.image_mask(batch, tuple(keep.shape[-2:]), keep)

    def _warped_source_mask_depth(
        self, recipe: DepthPoseRecipe, batch: dict[str, Any], outputs: dict[str, Any], scale: int
    ) -> torch.Tensor:
        r"""Eq. 2 at `scale` against each source's depth moved into the target view (\(D'_s\)), mean over sources."""
        keep = self._keep_mask(recipe, batch, outputs)

        def per_source(f: FrameId) -> torch.Tensor:
            return masked_depth_l1(
                outputs["masked_depth"][scale],
                outputs["depth"][scale],  # locates the correspondences; detached there
                keep,
                source_depth=outputs["source_depth"][f][scale],
                T_src_from_tgt=outputs["T_src_from_tgt"][f].detach(),
                K_tgt=recipe.camera_K(batch, outputs).detach(),
                normalise=self.config.da_normalise,
            )

        return mean_over(recipe.source_ids(), per_source)

    def _unmasked_mask_depth(
        self, recipe: DepthPoseRecipe, batch: dict[str, Any], outputs: dict[str, Any], scale: int
    ) -> torch.Tensor:
        """Eq. 2 at `scale` against the unmasked target's depth at the same scale, detached (JDACS' pseudo-label)."""
        pseudo_label = outputs["depth"][scale].detach()
        keep = self._keep_mask(recipe, batch, outputs)
        return masked_depth_l1(outputs["masked_depth"][scale], pseudo_label, keep, normalise=self.config.da_normalise)

    def loss_terms(
        self, recipe: DepthPoseRecipe, batch: dict[str, Any], outputs: dict[str, Any]
    ) -> dict[str, torch.Tensor]:
        """Eq. 2 (mean over ``da_scales``: every scale by default) and Eq. 3 (each scale against the
        area-resized masked image, / 2^s)."""
        scales = recipe.config.scales
        eq2 = getattr(self, self.PSEUDO_LABELS[self.config.da_pseudo_label])

        def eq3(s: int) -> torch.Tensor:
            disp = outputs["masked_disp"][s]
            image = F.interpolate(outputs["masked_target"], size=disp.shape[-2:], mode="area")
            return recipe.smoothness(disp, image, batch) / 2**s

        eq2_scales = scales if self.config.da_scales == "all" else (min(scales),)
        return {
            "mask_depth": mean_over(eq2_scales, lambda s: eq2(recipe, batch, outputs, s)),
            "mask_smoothness": mean_over(scales, eq3),
        }

    def loss_weights(self, config: Any) -> dict[str, float]:
        return {"mask_depth": config.da_weight, "mask_smoothness": config.disparity_smoothness}

    def schedule(self, config: Any, progress: float) -> dict[str, float]:
        """Eq. 2's weight factor at `progress` (`da_schedule_factor`); Eq. 3's weight is not scheduled."""
        return {"mask_depth": da_schedule_factor(config.da_schedule, progress, config.da_ramp)}


class SemanticConsistency(AddOn):
    """SS: NMF semantic pseudo-labels of frozen VGG features and the Eq. 5 consistency loss.

    Network: ``"vgg"`` (`VGGFeatures`, frozen). Output: ``"segmentation"`` `{frame_id: (B, K, H, W)}`
    (no gradient). Term: ``"semantic"`` (Eq. 5 with the scale-0 depth, weight ``ss_weight``).

    Examples:
        >>> from selfsup_depth.recipes import create_recipe
        >>> recipe = create_recipe("monodepth2_da_ss", overrides={"height": 64, "width": 64, "scales": (0,),
        ...                                                       "vgg_block": 3, "nmf_k": 3,
        ...                                                       "encoder_weights": "none", "vgg_weights": "none"})
        >>> recipe.addon("semantic_consistency").clusterer.k, "vgg" in recipe.networks
        (3, True)
    """

    name = "semantic_consistency"
    config_class = SemanticConsistencyConfig
    switch = "use_semantic"

    def __init__(self, config: SemanticConsistencyConfig) -> None:
        super().__init__(config)
        self.clusterer = NMFClusterer(
            k=config.nmf_k, method=config.nmf_method, iters=config.nmf_iters, temperature=config.nmf_temperature
        )

    @classmethod
    def check_config(cls, config: Any) -> None:
        super().check_config(config)
        if config.vgg_downsample < 1:
            raise ValueError(f"vgg_downsample: expected an integer >= 1, got {config.vgg_downsample}")

    def build_networks(self) -> dict[str, nn.Module]:
        vgg = VGGFeatures(self.config.vgg_arch, block=self.config.vgg_block)
        spec = self.config.vgg_weights
        from_checkpoint = isinstance(spec, str) and spec.strip().lower() == "imagenet" and initial_weights_skipped()
        if not from_checkpoint:  # a checkpoint holds a VGG read from "imagenet"; one from a path is re-read
            load_pretrained(vgg, spec, setting="vgg_weights")
        return {"vgg": vgg}

    def frozen_networks(self) -> set[str]:
        return {"vgg"}

    @torch.no_grad()
    def pseudo_labels(self, recipe: DepthPoseRecipe, batch: dict[str, Any]) -> dict[FrameId, torch.Tensor]:
        """Segmentations `{frame_id: (B, K, H, W)}` of the target and sources, from one joint NMF."""
        cfg = self.config
        frame_ids: list[FrameId] = [0, *recipe.source_ids()]
        images = torch.stack([batch["color"][f][0] for f in frame_ids], dim=1)  # (B, N, 3, H, W)
        B, N, _, H, W = images.shape
        flat = images.flatten(0, 1)
        if cfg.vgg_downsample > 1:
            flat = F.interpolate(flat, scale_factor=1 / cfg.vgg_downsample, mode="bilinear", align_corners=False)
        features = recipe.networks["vgg"](flat)
        features = features.reshape(B, N, *features.shape[1:])
        segmentation = self.clusterer(features).segmentation  # (B, N, K, h, w)
        full = upsample_segmentation(segmentation.flatten(0, 1), (H, W)).reshape(B, N, -1, H, W)
        return {f: full[:, i] for i, f in enumerate(frame_ids)}

    def forward(
        self,
        recipe: DepthPoseRecipe,
        batch: dict[str, Any],
        outputs: dict[str, Any],
        joint_disparities: dict[int, torch.Tensor] | None,
    ) -> dict[str, Any]:
        return {"segmentation": self.pseudo_labels(recipe, batch)}

    def loss_terms(
        self, recipe: DepthPoseRecipe, batch: dict[str, Any], outputs: dict[str, Any]
    ) -> dict[str, torch.Tensor]:
        """Eq. 5: the sources' segmentations warped with the scale-0 depth and poses, against the target's."""
        seg, sources = outputs["segmentation"], recipe.source_ids()
        image_mask = recipe.image_mask(batch, tuple(outputs["depth"][0].shape[-2:]))
        semantic = semantic_consistency(
            [seg[f] for f in sources],
            seg[0],
            outputs["depth"][0],
            [outputs["T_src_from_tgt"][f] for f in sources],
            recipe.camera_K(batch, outputs),
            valid_masks=None if image_mask is None else [image_mask] * len(sources),
        )
        return {"semantic": semantic}

    def loss_weights(self, config: Any) -> dict[str, float]:
        return {"semantic": config.ss_weight}
