r"""Smoothness priors: edge-aware disparity smoothness (Eq. 3) and optical-flow smoothness.

Both penalise first-order forward differences; the edge-aware forms weight them by
\(e^{-|\partial I|}\) so that the field may jump where the image has an edge.
"""

from __future__ import annotations

import torch
from torch import nn

from selfsup_depth._checks import check_same_device
from selfsup_depth.losses._common import check_map, check_min_size, check_positive, diff_x, diff_y

__all__ = ["EdgeAwareSmoothness", "edge_aware_smoothness", "flow_smoothness"]


def _gradient_smoothness(field: torch.Tensor, image: torch.Tensor | None) -> torch.Tensor:
    """`mean|∂x f| w_x + mean|∂y f| w_y`, `w = exp(-mean_c|∂I|)` (or 1 without an image)."""
    grad_x, grad_y = diff_x(field).abs(), diff_y(field).abs()
    if image is not None:
        grad_x = grad_x * torch.exp(-diff_x(image).abs().mean(dim=1, keepdim=True))
        grad_y = grad_y * torch.exp(-diff_y(image).abs().mean(dim=1, keepdim=True))
    return grad_x.mean() + grad_y.mean()


def _check_field_and_image(field, field_name, pattern, image) -> None:
    dims = check_map(field, field_name, pattern)
    check_min_size(field, field_name, 2)
    if image is not None:
        check_map(image, "image", "B C H W", {"B": dims["B"], "H": dims["H"], "W": dims["W"]})
        check_same_device([(field_name, field), ("image", image)])


def edge_aware_smoothness(
    disp: torch.Tensor, image: torch.Tensor, *, normalize: bool = True, eps: float = 1e-7
) -> torch.Tensor:
    r"""Edge-aware smoothness of a disparity map (the paper's Eq. 3, Monodepth2's form).

    $$ L_{smooth} = \overline{|\partial_x d^*|\, e^{-|\partial_x I|}}
                  + \overline{|\partial_y d^*|\, e^{-|\partial_y I|}},
       \qquad d^* = d / \bar d, $$

    with forward differences, the image gradient averaged over colour channels, the bars the means
    over all differences of the batch, and \(\bar d\) the mean disparity of each sample (which makes
    the term invariant to the scale of the disparity; `normalize=False` uses `d` as it is, like
    kornia's `inverse_depth_smoothness_loss`).

    The paper writes the weight as \(e^{-\nabla |I'(p)|}\), the gradient of the absolute image; that
    is a slip for \(e^{-|\nabla I|}\), the exponential of minus the absolute image gradient, which is
    what Monodepth2 and AF-SfMLearner compute and what is computed here. The paper's
    \(\nabla D\) is, as in those methods, taken on the disparity (the depth network's sigmoid
    output), not on the depth. The per-scale weight \(1/2^s\) belongs to the recipe, not here.

    Args:
        disp: disparity (inverse depth) `(B, 1, H, W)`, positive, at least 2x2.
        image: the target image at the same resolution `(B, C, H, W)`, in [0, 1].
        normalize: divide each sample's disparity by its mean first.
        eps: added to the mean disparity before dividing.

    Returns:
        Scalar tensor (0 for a constant disparity).

    Raises:
        TypeError: non-floating inputs.
        ValueError: shapes that differ in B, H or W, a map smaller than 2x2.

    Examples:
        >>> image = torch.rand(2, 3, 8, 8)
        >>> edge_aware_smoothness(torch.full((2, 1, 8, 8), 0.3), image)
        tensor(0.)
        >>> edge_aware_smoothness(torch.rand(2, 1, 8, 8) + 0.1, image) > 0
        tensor(True)
    """
    _check_field_and_image(disp, "disp", "B 1 H W", image)
    check_positive(eps, "eps")
    if normalize:
        disp = disp / (disp.mean(dim=(2, 3), keepdim=True) + eps)
    return _gradient_smoothness(disp, image)


def flow_smoothness(flow: torch.Tensor, image: torch.Tensor | None = None) -> torch.Tensor:
    r"""First-order smoothness of an optical flow (or any dense field), edge-aware when given an image.

    With `image` (AF-SfMLearner's optical-flow step, Monodepth2's smoothness on the raw flow):

    $$ L = \overline{|\partial_x F|\, e^{-|\partial_x I|}} + \overline{|\partial_y F|\, e^{-|\partial_y I|}}; $$

    without (AF-SfMLearner's stage one, `get_smooth_registration`):
    \(L = \overline{|\partial_x F|} + \overline{|\partial_y F|}\). The means run over both flow
    channels and all differences; the flow is not normalised. The \(1/2^s\) weight is the recipe's.

    Args:
        flow: `(B, C, H, W)` field, for optical flow `(B, 2, H, W)` in pixels; at least 2x2.
        image: `(B, C_img, H, W)` image in [0, 1] for the edge-aware form, or `None`.

    Returns:
        Scalar tensor, in the flow's unit per pixel (0 for a constant flow).

    Raises:
        TypeError: non-floating inputs.
        ValueError: shapes that differ in B, H or W, a map smaller than 2x2.

    Examples:
        >>> flow_smoothness(torch.zeros(1, 2, 4, 5))
        tensor(0.)
        >>> flow = torch.arange(5.0).expand(1, 2, 4, 5)  # u = v = column index: slope 1 along x
        >>> flow_smoothness(flow)
        tensor(1.)
    """
    _check_field_and_image(flow, "flow", "B C H W", image)
    return _gradient_smoothness(flow, image)


class EdgeAwareSmoothness(nn.Module):
    """Module form of :func:`edge_aware_smoothness`, storing `normalize` and `eps`.

    Args:
        normalize: divide each sample's disparity by its mean first.
        eps: added to the mean disparity before dividing.

    Examples:
        >>> smooth = EdgeAwareSmoothness()
        >>> smooth(torch.ones(1, 1, 4, 4), torch.rand(1, 3, 4, 4))
        tensor(0.)
    """

    def __init__(self, normalize: bool = True, eps: float = 1e-7) -> None:
        super().__init__()
        check_positive(eps, "eps")
        self.normalize, self.eps = normalize, eps

    def forward(self, disp: torch.Tensor, image: torch.Tensor) -> torch.Tensor:
        """Scalar smoothness of `disp` `(B, 1, H, W)` guided by `image`; see :func:`edge_aware_smoothness`."""
        return edge_aware_smoothness(disp, image, normalize=self.normalize, eps=self.eps)

    def extra_repr(self) -> str:
        return f"normalize={self.normalize}, eps={self.eps}"
