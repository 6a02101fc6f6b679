"""The part Monodepth2, AF-SfMLearner and M-DASS share: a DepthNet and a PoseNet, view synthesis.

`DepthPoseRecipe` builds the two networks from the config fields ``num_layers``, ``normalize``,
``scales``, ``pose_output_scale`` and ``encoder_weights``, and the depth network's settings of
`selfsup_depth.recipes.depth_network` (the ResNet DepthNet, or Depth Anything V2 with adapters;
intrinsics given or learned by the pose network); predicts the target's multi-scale disparities
(with the images the add-ons ask for in the same DepthNet pass), full-resolution depths and the
poses of the sources; and warps every source into the target with every scale's depth. Subclasses
implement `predict_pose` (the pose network's input order) and the losses.

**Stereo.** With ``use_stereo`` the sources are the temporal ones (``frame_ids`` without 0) and the
other stereo camera's frame ``"s"``, whose ``T_src_from_tgt`` is the batch's ``stereo_T`` (the
calibration, translation in mm) rather than a prediction, as Monodepth2 does. Every term that runs
over the sources (reprojection, auto-masking, AF-SfMLearner's flow terms, M-DASS' Eq. 2 and Eq. 5)
then takes it as one more source. A known baseline in mm fixes the scale, so the depth is metric.

**Image mask.** A batch may carry ``batch["mask"]`` `(B, 1, H, W)`: 1 inside the endoscope's
image, 0 on its black border. Where it does, the recipe handles it here, once for every recipe and
add-on: before the forward pass and the losses, every image of ``batch["color"]`` and
``batch["color_aug"]`` is multiplied by the mask (resized nearest to each scale), so nothing
outside it reaches a network, a warp or an SSIM window; and every photometric, reprojection,
appearance-flow, smoothness, Eq. 2 and Eq. 5 term averages over the pixels inside it only
(`DepthPoseRecipe.image_mask`, `DepthPoseRecipe.pixel_mean`, `DepthPoseRecipe.smoothness`).
Without a mask the losses are exactly the published ones.

It also holds the helpers the losses share: `mean_over` (the mean of a term over the sources or the
scales), `masked_smoothness` and `upsample_to`.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from typing import Any, TypeVar, overload

import torch
import torch.nn.functional as F
from torch import nn

from selfsup_depth.data.samples import STEREO_ID, FrameId
from selfsup_depth.losses import edge_aware_smoothness, flow_smoothness, masked_mean
from selfsup_depth.losses._common import diff_x, diff_y
from selfsup_depth.networks import PoseNet, disp_to_depth, intrinsics_matrix, load_pretrained
from selfsup_depth.networks.resnet import Normalization
from selfsup_depth.recipes.base import Recipe, RecipeConfig, initial_weights_skipped
from selfsup_depth.recipes.depth_network import build_depth_network
from selfsup_depth.recipes.stereo import check_stereo_config, stereo_pose, warn_if_out_of_reach
from selfsup_depth.warp import warp_frame

__all__ = [
    "DepthPoseConfig",
    "DepthPoseRecipe",
    "load_encoder_weights",
    "masked_smoothness",
    "mean_over",
    "upsample_to",
]

_Key = TypeVar("_Key")


class DepthPoseConfig(RecipeConfig):
    """The settings `DepthPoseRecipe` reads, beyond `RecipeConfig`'s: the base of its recipes' configs.

    Not a dataclass itself: it declares the fields without adding any, so each recipe's config
    dataclass defines them, with its own defaults and in its own order.
    """

    num_layers: int
    normalize: str | None
    pose_output_scale: float
    padding_mode: str
    encoder_weights: str | None
    disparity_smoothness: float
    ssim_window: str
    # `selfsup_depth.recipes.depth_network.DepthNetworkConfig`'s fields
    depth_network: str
    depth_network_weights: str | None
    intrinsics: str


def _normalization(value: str | None) -> Normalization:
    """The ``normalize`` setting as the networks' `Normalization` (the same check and message as theirs)."""
    if value is None:
        return None
    if value == "monodepth2":
        return "monodepth2"
    if value == "imagenet":
        return "imagenet"
    raise ValueError(f"normalize: expected 'monodepth2', 'imagenet' or None, got {value!r}")


def _spatial_size(x: torch.Tensor) -> tuple[int, int]:
    """`(H, W)` of a `(..., H, W)` tensor."""
    height, width = x.shape[-2:]
    return height, width


def upsample_to(x: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """Bilinear upsampling of `(B, C, h, w)` to `size` (align_corners=False, as Monodepth2's multi-scale does)."""
    if tuple(x.shape[-2:]) == tuple(size):
        return x
    return F.interpolate(x, size=size, mode="bilinear", align_corners=False)


def load_encoder_weights(networks: list[nn.Module], spec: str | None) -> None:
    """Initialise the ResNet encoder of every network from the ``encoder_weights`` setting `spec`.

    `spec` is ``"imagenet"`` (torchvision's ImageNet file for the encoder's depth, found locally by
    `selfsup_depth.networks.resolve_weights`; a multi-frame encoder gets its ``conv1`` tiled over
    the frames, as Monodepth2 does), a path to such a file, or ``"none"`` / None for random
    initialisation on purpose. Nothing is downloaded. Inside
    `selfsup_depth.recipes.base.weights_from_checkpoint` nothing is read.

    Raises:
        FileNotFoundError: the file is not there; the message names it and how to get it.
    """
    if initial_weights_skipped():
        return
    for network in networks:
        load_pretrained(network, spec, setting="encoder_weights")


def masked_smoothness(
    field: torch.Tensor, image: torch.Tensor | None, mask: torch.Tensor, *, normalize: bool, eps: float = 1e-7
) -> torch.Tensor:
    r"""First-order smoothness over the pixels inside `mask`, edge-aware when given an image.

    The same as `losses.edge_aware_smoothness` (``normalize=True``, a disparity) or
    `losses.flow_smoothness` (``normalize=False``, a flow) with every mean taken over the
    differences whose two pixels lie inside the mask, and the disparity normalised by its mean
    inside the mask of each sample. An all-ones mask gives exactly their values.

    Args:
        field: `(B, C, H, W)` disparity or flow.
        image: `(B, 3, H, W)` image in [0, 1] for the weights \(e^{-|\partial I|}\), or None.
        mask: `(B, 1, H, W)` 0/1 mask, detached.
        normalize: divide each sample's field by its mean inside the mask first.
        eps: added to that mean.

    Examples:
        >>> disp, image = torch.rand(1, 1, 6, 6) + 0.1, torch.rand(1, 3, 6, 6)
        >>> ones = torch.ones(1, 1, 6, 6)
        >>> torch.allclose(masked_smoothness(disp, image, ones, normalize=True), edge_aware_smoothness(disp, image))
        True
    """
    mask = mask.detach().to(field.dtype)
    if normalize:
        count = mask.sum(dim=(2, 3), keepdim=True).clamp_min(1.0)
        field = field / ((field * mask).sum(dim=(2, 3), keepdim=True) / count + eps)
    grad_x, grad_y = diff_x(field).abs(), diff_y(field).abs()
    if image is not None:
        grad_x = grad_x * torch.exp(-diff_x(image).abs().mean(dim=1, keepdim=True))
        grad_y = grad_y * torch.exp(-diff_y(image).abs().mean(dim=1, keepdim=True))
    # A difference counts when both of its pixels lie inside the mask.
    mask_x, mask_y = mask[..., :, 1:] * mask[..., :, :-1], mask[..., 1:, :] * mask[..., :-1, :]
    return masked_mean(grad_x, mask_x) + masked_mean(grad_y, mask_y)


def _resize_mask(mask: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    if tuple(mask.shape[-2:]) == tuple(size):
        return mask
    return F.interpolate(mask, size=size, mode="nearest")


def _check_image_mask(mask: Any, batch: dict[str, Any]) -> torch.Tensor:
    if not isinstance(mask, torch.Tensor):
        raise TypeError(f"batch['mask']: expected a (B, 1, H, W) tensor, got {type(mask).__name__}")
    target = batch["color"][0][0]
    if mask.dim() != 4 or mask.shape[1] != 1 or mask.shape[0] != target.shape[0]:
        raise ValueError(
            f"batch['mask']: expected shape ({target.shape[0]}, 1, H, W) like the target, got {tuple(mask.shape)}"
        )
    return (mask > 0.5).to(target.dtype)


def mask_images(batch: dict[str, Any]) -> dict[str, Any]:
    """`batch` with ``color`` and ``color_aug`` multiplied by ``batch["mask"]`` at each scale (nearest).

    Returns `batch` itself when it has no mask; otherwise a shallow copy whose ``"mask"`` is the
    0/1 float mask and whose image pyramids are new (the caller's batch is left as it is). Masking
    twice gives the same images.
    """
    if batch.get("mask") is None:
        return batch
    mask = _check_image_mask(batch["mask"], batch)
    out = {**batch, "mask": mask}

    def masked(image: torch.Tensor) -> torch.Tensor:
        return image * _resize_mask(mask, _spatial_size(image)).to(image.dtype)

    for key in ("color", "color_aug"):
        if key in batch:
            out[key] = {f: {s: masked(image) for s, image in scales.items()} for f, scales in batch[key].items()}
    return out


def _mask_batch_hook(module: nn.Module, args: tuple, kwargs: dict) -> tuple[tuple, dict]:
    """Forward pre-hook: the batch (first argument or ``batch=``) with its images masked (`mask_images`)."""
    if args:
        return (mask_images(args[0]), *args[1:]), kwargs
    if "batch" in kwargs:
        return args, {**kwargs, "batch": mask_images(kwargs["batch"])}
    return args, kwargs


def mean_over(keys: Iterable[_Key], term: Callable[[_Key], torch.Tensor]) -> torch.Tensor:
    """The mean of a loss term over the sources or the scales: ``mean([term(k) for k in keys])``.

    Args:
        keys: the source frame ids or the scales, at least one.
        term: the loss of one key (a scalar, or the same shape for every key).

    Raises:
        ValueError: `keys` is empty.

    Examples:
        >>> float(mean_over([-1, 1], lambda f: torch.tensor(float(f + 2))))
        2.0
    """
    keys = list(keys)
    if not keys:
        raise ValueError("keys: expected at least one source or scale, got none")
    return torch.stack([term(k) for k in keys]).mean(0)


class DepthPoseRecipe(Recipe):
    """A recipe with a depth network (the ResNet `DepthNet` or Depth Anything) and a `PoseNet` (see the module doc).

    Networks ``"depth"`` and ``"pose"`` come first in ``self.networks``; subclasses add theirs in
    `build_networks`. `phase_networks` and `frozen_networks` say which networks each phase trains.
    A batch's image mask (module docs) is applied by a forward pre-hook and by `losses`.
    """

    config: DepthPoseConfig

    def __init__(self, config: DepthPoseConfig) -> None:
        check_stereo_config(config)
        super().__init__(config)
        self.register_forward_pre_hook(_mask_batch_hook, with_kwargs=True)

    def losses(self, batch: dict[str, Any], outputs: dict[str, Any], phase: str = "main") -> dict[str, torch.Tensor]:
        return super().losses(mask_images(batch), outputs, phase)

    # -- the image mask ----------------------------------------------------------------------------------

    @overload
    def image_mask(self, batch: dict[str, Any], size: tuple[int, int], mask: torch.Tensor) -> torch.Tensor: ...

    @overload
    def image_mask(self, batch: dict[str, Any], size: tuple[int, int], mask: None = None) -> torch.Tensor | None: ...

    def image_mask(
        self, batch: dict[str, Any], size: tuple[int, int], mask: torch.Tensor | None = None
    ) -> torch.Tensor | None:
        """The batch's image mask at `size` (nearest), times `mask` when given; None when neither exists.

        Args:
            batch: the batch (its optional ``"mask"`` `(B, 1, H, W)`).
            size: `(h, w)` of the loss map the mask is for.
            mask: another `(B, 1, h, w)` mask of that term (e.g. AF-SfMLearner's occlusion mask).
        """
        image = batch.get("mask")
        if image is None:
            return mask
        image = _resize_mask(_check_image_mask(image, batch), size)
        return image if mask is None else mask * image.to(mask.dtype)

    def pixel_mean(self, loss_map: torch.Tensor, batch: dict[str, Any], mask: torch.Tensor | None = None):
        """The mean of a `(B, C, h, w)` loss map over `mask` and the image mask (the plain mean without either)."""
        weights = self.image_mask(batch, _spatial_size(loss_map), mask)
        return loss_map.mean() if weights is None else masked_mean(loss_map, weights)

    def smoothness(
        self, field: torch.Tensor, image: torch.Tensor | None, batch: dict[str, Any], *, flow: bool = False
    ) -> torch.Tensor:
        """Disparity (`losses.edge_aware_smoothness`) or, with `flow`, flow smoothness, inside the image mask.

        Raises:
            ValueError: a disparity (``flow=False``) without an image; the edge-aware form needs one.
        """
        mask = self.image_mask(batch, _spatial_size(field))
        if flow:
            if mask is None:
                return flow_smoothness(field, image)
            return masked_smoothness(field, image, mask, normalize=False)
        if image is None:
            raise ValueError("image: expected a (B, 3, H, W) image for the edge-aware disparity smoothness, got None")
        if mask is None:
            return edge_aware_smoothness(field, image)
        return masked_smoothness(field, image, mask, normalize=True)

    def build_networks(self) -> dict[str, nn.Module]:
        cfg = self.config
        normalize = _normalization(cfg.normalize)
        return {
            "depth": build_depth_network(cfg, normalize),
            "pose": PoseNet(
                cfg.num_layers,
                normalize=normalize,
                output_scale=cfg.pose_output_scale,
                learn_intrinsics=cfg.intrinsics == "learn",
            ),
        }

    def resnet_networks(self, names: Iterable[str]) -> list[nn.Module]:
        """The networks of `names` whose encoders ``encoder_weights`` initialises (not Depth Anything)."""
        return [self.networks[n] for n in names if not (n == "depth" and self.config.depth_network != "resnet")]

    def weight_parts(self) -> dict[str, tuple[str, str, list[str]]]:
        """Depth Anything's frozen entries, read from ``depth_network_weights`` (`checkpoint.file_backed_parts`)."""
        depth = self.networks["depth"]
        source, keys = getattr(depth, "weights_source", None), getattr(depth, "file_backed_keys", None)
        if source is None or not callable(keys):
            return {}
        return {"depth": ("depth_network_weights", source, keys())}

    # -- which networks each phase trains --------------------------------------------------------------

    def phase_networks(self, phase: str) -> list[str]:
        """The networks `phase` runs in train mode (all of them here), frozen ones included."""
        return list(self.networks.keys())

    def frozen_networks(self) -> set[str]:
        """Networks no phase trains: the add-ons' frozen feature extractors, and the pose network when
        no temporal frame needs it (stereo only, Monodepth2's ``use_pose_net = False``)."""
        unused = set() if self.uses_pose_network else {"pose"}
        return unused.union(*(addon.frozen_networks() for addon in self.addons))

    def phase_parameters(self, phase: str) -> list[nn.Parameter]:
        """The trainable parameters of the phase's networks (a network's `trainable_parameters` when it has them:
        Depth Anything's adapters, neck and heads, not its frozen backbone)."""
        frozen = self.frozen_networks()
        params: list[nn.Parameter] = []
        for name in self.phase_networks(phase):
            if name not in frozen:
                hook = getattr(self.networks[name], "trainable_parameters", None)
                params += list(hook() if callable(hook) else self.networks[name].parameters())
        return params

    def train_phase(self, phase: str) -> None:
        """Train the phase's networks; the others run in eval mode without gradients.

        A network with a step schedule (DV-LoRA's warm-up, `advance_adapter_schedule`) counts a step
        in every phase that trains it.
        """
        trainable = set(self.phase_networks(phase)) - self.frozen_networks()
        for name, network in self.networks.items():
            network.train(name in trainable)
            network.requires_grad_(name in trainable)
            advance = getattr(network, "advance_adapter_schedule", None)
            if name in trainable and callable(advance):
                advance()

    # -- depth, pose and view synthesis ----------------------------------------------------------------

    def temporal_source_ids(self) -> list[int]:
        """The temporal sources, whose poses the pose network predicts (every frame id but the target's 0)."""
        return [f for f in self.config.frame_ids if f != 0]

    def source_ids(self) -> list[FrameId]:
        """Every source the losses warp: the temporal ones, then ``"s"`` with ``use_stereo``."""
        return [*self.temporal_source_ids(), *([STEREO_ID] if self.config.use_stereo else [])]

    @property
    def uses_pose_network(self) -> bool:
        """Whether training runs the pose network (some temporal source; not in Monodepth2's stereo-only S)."""
        return bool(self.temporal_source_ids())

    def predict_disparities(self, image: torch.Tensor) -> dict[int, torch.Tensor]:
        """Sigmoid disparities per scale `{s: (B, 1, H/2^s, W/2^s)}` of images `(B, 3, H, W)`."""
        out = self.networks["depth"](image)
        return {s: out[f"disp_{s}"] for s in self.config.scales}

    def full_resolution_depths(self, disps: dict[int, torch.Tensor], size: tuple[int, int]) -> dict[int, torch.Tensor]:
        """Depth `{s: (B, 1, H, W)}` in mm at full resolution for every scale (each disparity upsampled first)."""
        cfg = self.config
        return {s: disp_to_depth(upsample_to(d, size), cfg.min_depth, cfg.max_depth)[1] for s, d in disps.items()}

    def predict_depths(self, image: torch.Tensor) -> dict[int, torch.Tensor]:
        """Full-resolution depth `{s: (B, 1, H, W)}` in mm of images `(B, 3, H, W)` (e.g. a source frame)."""
        return self.full_resolution_depths(self.predict_disparities(image), _spatial_size(image))

    def target_disparities(self, batch: dict[str, Any], out: dict[str, Any]) -> dict[int, torch.Tensor]:
        """The target's disparities per scale, from one DepthNet pass that also runs the add-ons' images.

        Each add-on may return images from `AddOn.joint_depth_images` (M-DASS' masked target): they
        are concatenated to the target along the batch, so that batch normalisation normalises all
        of them with the same statistics, and their disparities go to `AddOn.forward`, through
        ``out["joint_disp"][addon.name]``.
        """
        target = batch["color_aug"][0][0]
        extra: list[tuple[str, torch.Tensor]] = []
        for addon in self.addons:
            images = addon.joint_depth_images(self, batch, out)
            if images is not None:
                extra.append((addon.name, images))
        if not extra:
            return self.predict_disparities(target)
        joint = self.predict_disparities(torch.cat([target, *(images for _, images in extra)]))
        bounds = [0, len(target)]
        for _, images in extra:
            bounds.append(bounds[-1] + len(images))
        out["joint_disp"] = {
            name: {s: d[bounds[i + 1] : bounds[i + 2]] for s, d in joint.items()} for i, (name, _) in enumerate(extra)
        }
        return {s: d[: len(target)] for s, d in joint.items()}

    def pose_outputs(self, batch: dict[str, Any], frame_id: int) -> dict[str, torch.Tensor]:
        """The pose network's outputs for source `frame_id` (``"T_src_from_tgt"``, with learned intrinsics
        ``"intrinsics"``), in the recipe's input order; subclasses implement it."""
        raise NotImplementedError

    def predict_pose(self, batch: dict[str, Any], frame_id: int) -> torch.Tensor:
        if not self.uses_pose_network:
            raise ValueError(
                "predict_pose: this model trained from stereo pairs only (use_stereo with frame_ids=[0], "
                "Monodepth2's S): its pose network was never trained"
            )
        return self.pose_outputs(batch, frame_id)["T_src_from_tgt"]

    def camera_K(self, batch: dict[str, Any], outputs: dict[str, Any]) -> torch.Tensor:
        """The pixel K `(B, 3, 3)` of view synthesis: the learned ``outputs["K"]`` with ``intrinsics="learn"``,
        else the batch's full-resolution ``K``."""
        return outputs["K"] if self.config.intrinsics == "learn" else batch["K"][0]

    @torch.no_grad()
    def predict_intrinsics(self, batch: dict[str, Any]) -> torch.Tensor:
        """The learned pixel K `(B, 3, 3)` of the target at the training size: the mean over the sources.

        Raises:
            ValueError: the recipe does not learn its intrinsics (``intrinsics="given"``).
        """
        if self.config.intrinsics != "learn":
            raise ValueError("intrinsics: expected 'learn' to predict the intrinsics, got 'given'")
        target = batch["color_aug"][0][0]
        params = torch.stack([self.pose_outputs(batch, f)["intrinsics"] for f in self.temporal_source_ids()]).mean(0)
        return intrinsics_matrix(params, *_spatial_size(target))

    def warp_sources(
        self,
        batch: dict[str, Any],
        depths: dict[int, torch.Tensor],
        poses: dict[FrameId, torch.Tensor],
        K: torch.Tensor | None = None,
    ) -> dict[str, dict]:
        """Warp every source into the target with every scale's depth: `{"warped"|"valid": {s: {f: ...}}}`.

        `K`: the pixel intrinsics (default: the batch's full-resolution ``K``).
        """
        warped: dict[int, dict[FrameId, torch.Tensor]] = {}
        valid: dict[int, dict[FrameId, torch.Tensor]] = {}
        K = batch["K"][0] if K is None else K
        for s, depth in depths.items():
            warped[s], valid[s] = {}, {}
            for f in self.source_ids():
                warped[s][f], valid[s][f] = warp_frame(
                    batch["color"][f][0], depth, poses[f], K, padding_mode=self.config.padding_mode
                )
        return {"warped": warped, "valid": valid}

    def depth_pose_outputs(self, batch: dict[str, Any], out: dict[str, Any]) -> dict[str, Any]:
        """Add the depth side to `out`, then the add-ons' outputs; returns `out`.

        Adds ``"disp"`` `{s: (B, 1, H/2^s, W/2^s)}`, ``"depth"`` `{s: (B, 1, H, W)}` mm,
        ``"T_src_from_tgt"`` `{f: (B, 4, 4)}`, with learned intrinsics ``"intrinsics"`` `(B, 4)`
        (``fx/W, fy/H, cx/W, cy/H``, the mean over the sources) and ``"K"`` `(B, 3, 3)` in pixels,
        and the warps of `warp_sources`; then each add-on's `AddOn.forward` outputs (which may read
        all of these).
        """
        target = batch["color_aug"][0][0]
        disps = self.target_disparities(batch, out)
        depths = self.full_resolution_depths(disps, tuple(target.shape[-2:]))
        pose_out = {f: self.pose_outputs(batch, f) for f in self.temporal_source_ids()}
        poses: dict[FrameId, torch.Tensor] = {f: o["T_src_from_tgt"] for f, o in pose_out.items()}
        if self.config.use_stereo:
            poses[STEREO_ID] = stereo_pose(batch).to(target.dtype)
            if self.training and not getattr(self, "_stereo_reach_checked", False):
                self._stereo_reach_checked = True
                warn_if_out_of_reach(self.config, batch["K"][0], poses[STEREO_ID], target.shape[-1])
        if self.config.intrinsics == "learn":
            out["intrinsics"] = torch.stack([o["intrinsics"] for o in pose_out.values()]).mean(0)
            out["K"] = intrinsics_matrix(out["intrinsics"], *_spatial_size(target))
        warps = self.warp_sources(batch, depths, poses, self.camera_K(batch, out))
        out.update({"disp": disps, "depth": depths, "T_src_from_tgt": poses, **warps})
        joint = out.pop("joint_disp", {})
        for addon in self.addons:
            out.update(addon.forward(self, batch, out, joint.get(addon.name)))
        return out

    def smoothness_term(self, batch: dict[str, Any], outputs: dict[str, Any]) -> torch.Tensor:
        """Edge-aware disparity smoothness, each scale against its own image and divided by 2^s, mean over scales."""
        return mean_over(
            self.config.scales, lambda s: self.smoothness(outputs["disp"][s], batch["color"][0][s], batch) / 2**s
        )

    @torch.no_grad()
    def predict_depth(self, images: torch.Tensor) -> torch.Tensor:
        disp = self.networks["depth"](images)["disp_0"]
        return disp_to_depth(disp, self.config.min_depth, self.config.max_depth)[1]
