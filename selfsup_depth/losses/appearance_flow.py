r"""AF-SfMLearner's appearance-flow terms: brightness calibration, its L1 constraint and its smoothness.

AF-SfMLearner (Shao et al., MedIA 2022) registers each source to the target with an optical flow
(`I_reg`, see :func:`~selfsup_depth.warp.flow_warp`), predicts an appearance flow \(C\) (a per-pixel
additive brightness change in [-1, 1]) from `I_reg` and the target, and compares the warped source
with the brightness-calibrated target \(I_{ref} = \mathrm{clamp}(I_t + C \cdot \mathrm{sg}(M), 0, 1)\),
\(M\) the occlusion mask of :func:`~selfsup_depth.warp.forward_splat_occupancy`. Notation:
\(\langle x \rangle_M = \sum x M / \sum M\) with \(M\) detached (:func:`masked_mean`), sg = stop-gradient.
These are functions of tensors only; the networks live in `selfsup_depth.networks`.
"""

from __future__ import annotations

import torch

from selfsup_depth.losses._common import (
    check_like,
    check_map,
    check_mask,
    check_min_size,
    check_positive,
    diff_x,
    diff_y,
    masked_mean,
)

__all__ = ["appearance_flow_constraint", "appearance_flow_smoothness", "brightness_calibrated_target"]


def brightness_calibrated_target(
    target: torch.Tensor, appearance_flow: torch.Tensor, mask: torch.Tensor
) -> torch.Tensor:
    r"""The brightness-calibrated target \(I_{ref} = \mathrm{clamp}(I_t + C \cdot \mathrm{sg}(M), 0, 1)\).

    Args:
        target: target image `(B, C, H, W)` in [0, 1].
        appearance_flow: \(C\), additive brightness change `(B, C, H, W)` in [-1, 1] (TransformNet's
            tanh output at this scale, upsampled to the image size).
        mask: occlusion mask \(M\) `(B, 1, H, W)` (1 where the target pixel is seen in the source);
            detached.

    Returns:
        `(B, C, H, W)` image in [0, 1], differentiable in `target` and `appearance_flow`.

    Examples:
        >>> target = torch.full((1, 3, 2, 2), 0.5)
        >>> mask = torch.tensor([[[[1.0, 0.0], [1.0, 1.0]]]])
        >>> brightness_calibrated_target(target, torch.full((1, 3, 2, 2), 0.75), mask)[0, 0]
        tensor([[1.0000, 0.5000],
                [1.0000, 1.0000]])
    """
    check_map(target, "target")
    check_like(appearance_flow, "appearance_flow", target, "target")
    weights = check_mask(mask, "mask", target, "target")
    return (target + appearance_flow * weights).clamp(0, 1)


def appearance_flow_constraint(
    calibrated_target: torch.Tensor, registered_source: torch.Tensor, mask: torch.Tensor, *, eps: float = 1e-7
) -> torch.Tensor:
    r"""AF-SfMLearner's appearance-flow constraint: calibrated target close to the registered source.

    $$ L_{t} = \big\langle \mathrm{mean}_c\, |I_{ref} - \mathrm{sg}(I_{reg})| \big\rangle_M $$

    (weight \(\lambda_t = 0.01\) and the average over the two sources are the recipe's). In
    AF-SfMLearner `registered_source` is the full-resolution \(I_{reg,0}\) for every scale's
    \(I_{ref,s}\). Its gradient is stopped here, so the term trains the appearance flow only.

    Args:
        calibrated_target: \(I_{ref}\) `(B, C, H, W)` in [0, 1], see :func:`brightness_calibrated_target`.
        registered_source: \(I_{reg}\), the source registered to the target by optical flow,
            `(B, C, H, W)` in [0, 1]; detached.
        mask: occlusion mask `(B, 1, H, W)`; detached.
        eps: floor of the mask sum.

    Returns:
        Scalar tensor in image-intensity units.

    Examples:
        >>> image = torch.rand(1, 3, 4, 4)
        >>> appearance_flow_constraint(image, image, torch.ones(1, 1, 4, 4))
        tensor(0.)
    """
    check_map(calibrated_target, "calibrated_target")
    check_like(registered_source, "registered_source", calibrated_target, "calibrated_target")
    check_mask(mask, "mask", calibrated_target, "calibrated_target")
    check_positive(eps, "eps")
    error = (calibrated_target - registered_source.detach()).abs().mean(dim=1, keepdim=True)
    return masked_mean(error, mask, eps=eps)


def appearance_flow_smoothness(
    appearance_flow: torch.Tensor,
    target: torch.Tensor,
    registered_source: torch.Tensor,
    mask: torch.Tensor,
    *,
    eps: float = 1e-7,
) -> torch.Tensor:
    r"""AF-SfMLearner's residual-guided appearance-flow smoothness \(S_{AF}\) (`get_smooth_bright`).

    $$ S_{AF} = \sum_{\partial \in \{\partial_x, \partial_y\}}
       \frac{\sum \mathrm{mean}_c|\partial C| \; e^{-\mathrm{mean}_c|\partial R|}\; M}{\sum M},
       \qquad R = I_t - \mathrm{sg}(I_{reg}), $$

    the smoothness of \(C\) weighted by the gradients of the *residual* image (where the residual
    has an edge, the brightness change may jump), restricted to the occlusion mask. Forward
    differences; each difference takes the mask of its first pixel (\(M[\ldots, :-1]\) along the
    difference's axis). Weight \(\lambda_{ts} = 0.01\) and the source average are the recipe's.

    Args:
        appearance_flow: \(C\) `(B, C, H, W)`, in [-1, 1]; at least 2x2.
        target: target image `(B, C, H, W)` in [0, 1].
        registered_source: \(I_{reg}\) `(B, C, H, W)` in [0, 1] at this scale; detached.
        mask: occlusion mask `(B, 1, H, W)`; detached.
        eps: floor of the mask sums.

    Returns:
        Scalar tensor (0 for a constant appearance flow).

    Examples:
        >>> image = torch.rand(1, 3, 4, 4)
        >>> appearance_flow_smoothness(torch.full((1, 3, 4, 4), 0.2), image, image, torch.ones(1, 1, 4, 4))
        tensor(0.)
    """
    check_map(appearance_flow, "appearance_flow")
    check_min_size(appearance_flow, "appearance_flow", 2)
    check_like(target, "target", appearance_flow, "appearance_flow")
    check_like(registered_source, "registered_source", appearance_flow, "appearance_flow")
    weights = check_mask(mask, "mask", appearance_flow, "appearance_flow")
    if weights.shape[1] != 1:
        batch, _, height, width = weights.shape
        raise ValueError(f"mask: expected shape ({batch}, 1, {height}, {width}), got {tuple(mask.shape)}")
    check_positive(eps, "eps")
    residual = target - registered_source.detach()
    total = appearance_flow.new_zeros(())
    for diff, crop in ((diff_x, (..., slice(None), slice(None, -1))), (diff_y, (..., slice(None, -1), slice(None)))):
        smooth = diff(appearance_flow).abs().mean(dim=1, keepdim=True)
        edge = torch.exp(-diff(residual).abs().mean(dim=1, keepdim=True))
        total = total + masked_mean(smooth * edge, weights[crop], eps=eps)
    return total
