r"""The pseudo-label depth loss of M-DASS (Eq. 2), and a source depth map carried into the target view.

M-DASS runs the depth network on the occlusion-masked target and compares that prediction with a
pseudo-label, over the pixels the occlusion mask kept:

$$ L_{depth} = \frac{\sum_p |D_t(p) - D'(p)|\, M_t(p)}{\sum_p M_t(p)}. $$
"""

from __future__ import annotations

import torch
from torch import nn

from selfsup_depth._checks import (
    check_choice,
    check_finite,
    check_floating,
    check_matching_size,
    check_same_device,
    check_shape,
)
from selfsup_depth.geometry import backproject, geometry_dtype, invert_transform
from selfsup_depth.losses._common import check_like, check_map, check_mask, check_positive, masked_mean
from selfsup_depth.warp import warp_frame

__all__ = ["NORMALISATIONS", "MaskedDepthL1", "masked_depth_l1", "source_depth_to_target"]

NORMALISATIONS = ("none", "mean", "log", "scale_invariant")
"""`masked_depth_l1`'s ``normalise`` choices: the L1 in the depth unit, or divided by each image's mean pseudo-label."""


def source_depth_to_target(
    source_depth: torch.Tensor,
    depth_tgt: torch.Tensor,
    T_src_from_tgt: torch.Tensor,
    K_tgt: torch.Tensor,
    K_src: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    r"""The source depth map seen from the target camera: the paper's \(D'_s\) of Eq. 2.

    Warping a depth map is not warping an image: a depth value is the z of a point *in its own
    camera*. So each source pixel is lifted to a 3D point \(X_s = D_s K_s^{-1} h(p_s)\), moved into
    the target camera, \(X_t = (M^{t \to s})^{-1} X_s\), and its target-camera z is kept; that z map
    is then sampled at each target pixel's correspondence (Eq. 1, from `depth_tgt`) with
    :func:`~selfsup_depth.warp.warp_frame`. Where depth and pose are consistent the result equals
    `depth_tgt`. (Sampling the raw source depth instead would be off by the motion along the optical
    axis: for a forward move of 2 mm, every value by 2 mm.)

    Args:
        source_depth: z-depth of the source view `(B, 1, H_s, W_s)`, in the unit of the translation.
        depth_tgt: z-depth of the target view `(B, 1, H, W)`, which locates the correspondences.
        T_src_from_tgt: `(B, 4, 4)`, target-camera points to source-camera points.
        K_tgt: pixel intrinsics of the target `(B, 3, 3)` or `(3, 3)`.
        K_src: pixel intrinsics of the source; `None` means `K_tgt`.

    Raises:
        TypeError: a non-tensor or non-floating argument.
        ValueError: as :func:`~selfsup_depth.warp.warp_frame` (batch sizes that differ name the odd
            one out; NaN depth; intrinsics that look normalised; a pose that is not rigid).

    Returns:
        `(depth, valid)`, both `(B, 1, H, W)` in `source_depth`'s dtype: the source surface's depth in
        the target camera, and 1 where it is usable: the warp's `valid` (in view, in front of the
        source camera), all four sampled source pixels with positive depth, and a positive result.
        Differentiable in all tensor inputs; :func:`masked_depth_l1` detaches it.

    Examples:
        >>> K = torch.tensor([[10.0, 0.0, 4.5], [0.0, 10.0, 3.5], [0.0, 0.0, 1.0]])
        >>> T = torch.eye(4)[None].clone()
        >>> T[0, 2, 3] = 2.0  # the source camera is 2 mm farther from the wall
        >>> source_depth, depth_tgt = torch.full((1, 1, 8, 10), 12.0), torch.full((1, 1, 8, 10), 10.0)
        >>> depth, valid = source_depth_to_target(source_depth, depth_tgt, T, K)
        >>> torch.allclose(depth, depth_tgt), bool(valid.all())
        (True, True)
    """
    check_floating(source_depth, "source_depth")
    check_floating(depth_tgt, "depth_tgt")
    check_shape(source_depth, "B 1 Hs Ws", "source_depth")
    check_shape(depth_tgt, "B 1 H W", "depth_tgt")
    check_floating(T_src_from_tgt, "T_src_from_tgt")
    check_shape(T_src_from_tgt, "B 4 4", "T_src_from_tgt")
    named = [("source_depth", source_depth), ("depth_tgt", depth_tgt), ("T_src_from_tgt", T_src_from_tgt)]
    check_matching_size([(name, t.shape[0]) for name, t in named])
    check_same_device([("depth_tgt", depth_tgt), ("source_depth", source_depth), ("T_src_from_tgt", T_src_from_tgt)])
    check_finite(source_depth, "source_depth")
    batch, _, src_h, src_w = source_depth.shape
    dtype = geometry_dtype(source_depth, T_src_from_tgt)
    with torch.autocast(source_depth.device.type, enabled=False):
        points_src = backproject(source_depth, K_tgt if K_src is None else K_src).reshape(batch, 3, -1)
        T_tgt_from_src = invert_transform(T_src_from_tgt.to(dtype))
        z_tgt = T_tgt_from_src[:, 2:3, :3] @ points_src.to(dtype) + T_tgt_from_src[:, 2:3, 3:]
        has_depth = (source_depth > 0).to(dtype).reshape(batch, 1, -1)
        stacked = torch.cat([z_tgt, has_depth], dim=1).reshape(batch, 2, src_h, src_w)
        warped, valid = warp_frame(stacked, depth_tgt, T_src_from_tgt, K_tgt, K_src)
    depth = warped[:, :1]
    with torch.no_grad():
        # Bilinear sampling blends the four neighbours: all of them must carry depth.
        valid = valid * (warped[:, 1:] > 1 - 1e-6) * (depth > 0)
    return depth.to(source_depth.dtype), valid.to(source_depth.dtype)


def masked_depth_l1(
    depth_pred: torch.Tensor,
    pseudo_label: torch.Tensor,
    keep_mask: torch.Tensor,
    *,
    source_depth: torch.Tensor | None = None,
    T_src_from_tgt: torch.Tensor | None = None,
    K_tgt: torch.Tensor | None = None,
    K_src: torch.Tensor | None = None,
    normalise: str = "none",
    eps: float = 1e-7,
) -> torch.Tensor:
    r"""M-DASS's masked pseudo-label depth L1 (Eq. 2), mean over the kept (non-occluded) pixels.

    $$ L_{depth} = \frac{\sum_p |D_t(p) - \mathrm{sg}(D'(p))|\, M(p)}{\max(\sum_p M(p), \epsilon)} $$

    where \(\mathrm{sg}\) stops the gradient: the pseudo-label is a target, never trained.

    - Default: \(D' =\) `pseudo_label` (the depth predicted from the *unmasked* target) and
      \(M = M_t =\) `keep_mask`.
    - With `source_depth`, `T_src_from_tgt` and `K_tgt` (the text's \(D'_s\), "a spatial transformation
      applied to the source frame depth map"): \(D' =\) :func:`source_depth_to_target` of the source
      depth, with `pseudo_label` as the target depth that locates the correspondences, and
      \(M = M_t \cdot valid\).

    The paper writes a plain sum; the mean over the mask keeps the weight independent of the image
    size and of the mask's area (the sum is the mean times \(\sum M_t\)).

    With ``normalise="mean"`` each image's differences are divided by the mean of its pseudo-label
    over the counted pixels, \(\bar D'_b = \langle D'_b \rangle_{M_b}\) (no gradient):
    \(|D_t(p) - D'(p)| / \bar D'_b\), a scale-free L1. Self-supervised depth has no fixed scale, and
    in absolute units the term grows with whatever scale the network settles on.

    With ``normalise="log"`` the L1 is taken between log depths, \(|\log D_t(p) - \log D'(p)|\)
    (unitless; about the relative error \(|D_t - D'| / D'\) for small differences). Its gradient on
    a sigmoid disparity's logit is at most the weight per pixel at *every* depth, where the plain
    L1's is about \(D\) times that (\(\partial D / \partial x \approx -D(1 - \sigma)\)): far
    pixels, and a depth scale in mm, then dominate it (see the M-DASS recipe page).

    With ``normalise="scale_invariant"`` each image's mean log depth over the counted pixels is
    removed from both maps before the log L1 (the shift-invariant log error of Eigen et al., NeurIPS
    2014, as an L1): the term compares the *shape* of the two maps and cannot move the level of
    the prediction. Its gradient on the log depth sums to zero over each image, so a pseudo-label
    that is nearer or farther overall (monocular depth has no fixed scale) no longer drags the whole
    map towards a depth cap.

    Args:
        depth_pred: depth predicted from the masked target `(B, 1, H, W)`, in the dataset's unit.
        pseudo_label: depth predicted from the unmasked target `(B, 1, H, W)`, same unit; detached here.
        keep_mask: `M_t` `(B, 1, H, W)`, 1 where the occlusion mask left the image alone: bool,
            integer 0/1, or floating point (weights).
        source_depth: optional source-view depth `(B, 1, H_s, W_s)`, for the \(D'_s\) variant.
        T_src_from_tgt: `(B, 4, 4)` pose, required with `source_depth`.
        K_tgt: target pixel intrinsics `(B, 3, 3)` or `(3, 3)`, required with `source_depth`.
        K_src: source pixel intrinsics; `None` means `K_tgt`.
        normalise: ``"none"`` (the L1 in the depth unit), ``"mean"`` (each image's L1 divided by
            the mean of its pseudo-label over the counted pixels: unitless), ``"log"`` (the L1
            of log depths: unitless, scale-free per pixel) or ``"scale_invariant"`` (the L1 of log
            depths, each image's mean log depth removed: unitless, blind to the level).
        eps: floor of the mask sum.

    Returns:
        Scalar tensor in the depth unit, or unitless with ``normalise="mean"`` (0 for an all-zero mask).

    Raises:
        TypeError: non-floating depths or a complex mask.
        ValueError: shapes that differ (naming the argument that disagrees with the others), an
            integer mask holding values other than 0 and 1, a missing pose or intrinsics for the
            \(D'_s\) variant, a pose given without `source_depth`, or an unknown `normalise`.

    Examples:
        >>> pseudo_label = torch.full((1, 1, 4, 4), 5.0)
        >>> depth_pred = pseudo_label.clone()
        >>> depth_pred[..., :2, :2] = 9.0  # wrong inside the occluded square
        >>> keep_mask = torch.ones(1, 1, 4, 4)
        >>> keep_mask[..., :2, :2] = 0.0
        >>> masked_depth_l1(depth_pred, pseudo_label, keep_mask)
        tensor(0.)
    """
    check_map(depth_pred, "depth_pred", "B 1 H W")
    check_map(pseudo_label, "pseudo_label", "B 1 H W")
    if isinstance(keep_mask, torch.Tensor) and keep_mask.dim() == 4:
        # Three maps that must agree: name the one that differs from the other two.
        named = [("depth_pred", depth_pred), ("pseudo_label", pseudo_label), ("keep_mask", keep_mask)]
        check_matching_size([(name, t.shape[0]) for name, t in named])
        check_matching_size([(name, "x".join(map(str, t.shape[-2:]))) for name, t in named], "spatial size")
    check_like(pseudo_label, "pseudo_label", depth_pred, "depth_pred")
    mask = check_mask(keep_mask, "keep_mask", depth_pred, "depth_pred")
    check_positive(eps, "eps")
    check_choice(normalise, NORMALISATIONS, "normalise")
    if source_depth is None:
        for name, value in (("T_src_from_tgt", T_src_from_tgt), ("K_tgt", K_tgt), ("K_src", K_src)):
            if value is not None:
                raise ValueError(f"{name}: only used with source_depth (the D'_s variant), got a tensor")
        target = pseudo_label.detach()
    else:
        if T_src_from_tgt is None or K_tgt is None:
            name = "T_src_from_tgt" if T_src_from_tgt is None else "K_tgt"
            raise ValueError(f"{name}: required with source_depth (the D'_s variant), got None")
        with torch.no_grad():
            target, valid = source_depth_to_target(source_depth, pseudo_label, T_src_from_tgt, K_tgt, K_src)
        target, mask = target.to(depth_pred.dtype), mask * valid.to(mask.dtype)
    if normalise in ("log", "scale_invariant"):  # masked-out pixels may hold 0: floored before the log
        log_pred, log_target = depth_pred.clamp_min(eps).log(), target.clamp_min(eps).log()
        if normalise == "scale_invariant":  # each image's mean log depth over the counted pixels removed
            weights = mask.to(log_pred.dtype).expand_as(log_pred)
            counted = weights.sum(dim=(1, 2, 3), keepdim=True).clamp_min(eps)
            log_pred = log_pred - (log_pred * weights).sum(dim=(1, 2, 3), keepdim=True) / counted
            log_target = (
                log_target
                - (torch.where(weights > 0, log_target, 0.0) * weights).sum(dim=(1, 2, 3), keepdim=True) / counted
            )
        error = (log_pred - log_target).abs()
    else:
        error = (depth_pred - target).abs()
    if normalise == "mean":
        weights = mask.to(target.dtype).expand_as(target)
        counted = weights.sum(dim=(1, 2, 3), keepdim=True)
        scale = (torch.where(weights > 0, target, 0.0) * weights).sum(dim=(1, 2, 3), keepdim=True)
        error = error / (scale / counted.clamp_min(eps)).clamp_min(eps)
    return masked_mean(error, mask, eps=eps)


class MaskedDepthL1(nn.Module):
    """Module form of :func:`masked_depth_l1` (Eq. 2), storing `eps`.

    Args:
        eps: floor of the mask sum.
        normalise: ``"none"``, ``"mean"``, ``"log"`` or ``"scale_invariant"`` (see
            :func:`masked_depth_l1`), keyword only.

    Examples:
        >>> loss = MaskedDepthL1()
        >>> depth = torch.full((2, 1, 8, 8), 2.0)
        >>> loss(depth, depth + 1, torch.ones(2, 1, 8, 8))
        tensor(1.)
    """

    def __init__(self, eps: float = 1e-7, *, normalise: str = "none") -> None:
        super().__init__()
        check_positive(eps, "eps")
        check_choice(normalise, NORMALISATIONS, "normalise")
        self.normalise = normalise
        self.eps = eps

    def forward(
        self,
        depth_pred: torch.Tensor,
        pseudo_label: torch.Tensor,
        keep_mask: torch.Tensor,
        *,
        source_depth: torch.Tensor | None = None,
        T_src_from_tgt: torch.Tensor | None = None,
        K_tgt: torch.Tensor | None = None,
        K_src: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Scalar Eq. 2 loss; see :func:`masked_depth_l1`."""
        return masked_depth_l1(
            depth_pred,
            pseudo_label,
            keep_mask,
            source_depth=source_depth,
            T_src_from_tgt=T_src_from_tgt,
            K_tgt=K_tgt,
            K_src=K_src,
            normalise=self.normalise,
            eps=self.eps,
        )

    def extra_repr(self) -> str:
        return f"normalise={self.normalise!r}, eps={self.eps}"
