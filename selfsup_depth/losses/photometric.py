r"""Photometric reconstruction error: SSIM, the SSIM + L1 mix, per-pixel minimum and auto-masking.

The error between a target image and a source image warped into the target view (Monodepth2,
AF-SfMLearner, M-DASS):

$$ pe(I_a, I_b) = \alpha\, \overline{\frac{1 - \mathrm{SSIM}(I_a, I_b)}{2}} + (1 - \alpha)\, \overline{|I_a - I_b|},
\qquad \alpha = 0.85, $$

with the bars the mean over colour channels.
"""

from __future__ import annotations

from collections.abc import Sequence

import kornia
import torch
import torch.nn.functional as F
from torch import nn

from selfsup_depth._checks import check_choice, check_floating, check_same_device, check_shape
from selfsup_depth.losses._common import check_like, check_map, check_min_size, check_positive

__all__ = ["PhotometricLoss", "min_reprojection", "photometric_error", "ssim"]

_SSIM_WINDOWS = ("box3", "gaussian11")
_SSIM_C1 = 0.01**2
_SSIM_C2 = 0.03**2


def ssim(x: torch.Tensor, y: torch.Tensor, *, window: str = "box3") -> torch.Tensor:
    r"""Per-pixel SSIM dissimilarity \(\mathrm{clamp}((1 - \mathrm{SSIM}) / 2, 0, 1)\), per channel.

    With `window="box3"` (default) this is Monodepth2's SSIM: local means, variances and covariance
    from a 3x3 box filter (average pooling, stride 1) over reflection-padded inputs, and
    \(C_1 = 0.01^2\), \(C_2 = 0.03^2\) (images in [0, 1]):

    $$ \mathrm{SSIM} = \frac{(2\mu_x\mu_y + C_1)(2\sigma_{xy} + C_2)}
                            {(\mu_x^2 + \mu_y^2 + C_1)(\sigma_x^2 + \sigma_y^2 + C_2)}. $$

    `window="gaussian11"` uses kornia's `ssim_loss(x, y, 11, reduction="none")` instead (an 11x11
    Gaussian window with sigma 1.5, reflect padding), which returns the same dissimilarity.

    Args:
        x: images `(B, C, H, W)` in [0, 1]; at least 2x2 for "box3", 6x6 for "gaussian11".
        y: images of the same shape.
        window: "box3" or "gaussian11".

    Returns:
        `(B, C, H, W)` dissimilarity in [0, 1] (0 where the images agree), in the inputs' dtype.
        "box3" computes in float32 at least (the variance is a difference of two means, which
        half precision cannot hold).

    Raises:
        TypeError: non-floating inputs.
        ValueError: shapes that differ, images too small for the window, an unknown window.

    Examples:
        >>> x = torch.rand(2, 3, 8, 8)
        >>> ssim(x, x).abs().max() < 1e-6
        tensor(True)
        >>> ssim(x, 1 - x).shape
        torch.Size([2, 3, 8, 8])
    """
    check_map(x, "x")
    check_like(y, "y", x, "x")
    check_choice(window, _SSIM_WINDOWS, "window")
    check_min_size(x, "x", 2 if window == "box3" else 6)
    out_dtype = torch.promote_types(x.dtype, y.dtype)
    if window == "gaussian11":
        return kornia.losses.ssim_loss(x, y, 11, reduction="none").to(out_dtype)
    dtype = torch.promote_types(out_dtype, torch.float32)
    with torch.autocast(x.device.type, enabled=False):
        x_pad = F.pad(x.to(dtype), (1, 1, 1, 1), mode="reflect")
        y_pad = F.pad(y.to(dtype), (1, 1, 1, 1), mode="reflect")

        def local_mean(t: torch.Tensor) -> torch.Tensor:
            return F.avg_pool2d(t, kernel_size=3, stride=1)

        mu_x, mu_y = local_mean(x_pad), local_mean(y_pad)
        var_x = local_mean(x_pad * x_pad) - mu_x * mu_x
        var_y = local_mean(y_pad * y_pad) - mu_y * mu_y
        cov_xy = local_mean(x_pad * y_pad) - mu_x * mu_y
        numerator = (2 * mu_x * mu_y + _SSIM_C1) * (2 * cov_xy + _SSIM_C2)
        denominator = (mu_x * mu_x + mu_y * mu_y + _SSIM_C1) * (var_x + var_y + _SSIM_C2)
        dissimilarity = ((1 - numerator / denominator) / 2).clamp(0, 1)
    return dissimilarity.to(out_dtype)


def _check_alpha(alpha: float) -> None:
    if isinstance(alpha, bool) or not isinstance(alpha, (int, float)):
        raise TypeError(f"alpha: expected a number in [0, 1], got {type(alpha).__name__}")
    if not 0.0 <= alpha <= 1.0:
        raise ValueError(f"alpha: expected a weight in [0, 1], got {alpha}")


def photometric_error(
    pred: torch.Tensor, target: torch.Tensor, *, alpha: float = 0.85, ssim_window: str = "box3"
) -> torch.Tensor:
    r"""Per-pixel photometric error \(pe\): \(\alpha\) SSIM dissimilarity plus \((1 - \alpha)\) L1.

    $$ pe = \alpha \cdot \mathrm{mean}_c\, \frac{1 - \mathrm{SSIM}}{2}
          + (1 - \alpha) \cdot \mathrm{mean}_c\, |I_{pred} - I_{target}| $$

    No reduction over pixels: combine it with :func:`masked_mean` (and the warp's `valid` mask) or
    :func:`min_reprojection`. `alpha=0` skips the SSIM (Monodepth2's `--no_ssim`).

    Args:
        pred: reconstructed images `(B, C, H, W)` in [0, 1], e.g. a source warped into the target.
        target: images `(B, C, H, W)` in [0, 1].
        alpha: weight of the SSIM term, in [0, 1] (0.85 in Monodepth2 and AF-SfMLearner).
        ssim_window: "box3" (Monodepth2) or "gaussian11" (kornia); see :func:`ssim`.

    Returns:
        `(B, 1, H, W)` error, in image-intensity units (0 where the images agree).

    Raises:
        TypeError: non-floating images or a non-numeric `alpha`.
        ValueError: shapes that differ, `alpha` outside [0, 1], an unknown window.

    Examples:
        >>> target = torch.rand(1, 3, 6, 8)
        >>> photometric_error(target, target).abs().max() < 1e-6
        tensor(True)
        >>> photometric_error(torch.zeros(1, 3, 6, 8), torch.ones(1, 3, 6, 8), alpha=0.0).unique()
        tensor([1.])
    """
    check_map(pred, "pred")
    check_like(target, "target", pred, "pred")
    _check_alpha(alpha)
    check_choice(ssim_window, _SSIM_WINDOWS, "ssim_window")
    l1 = (pred - target).abs().mean(dim=1, keepdim=True)
    if alpha == 0:
        return l1
    structural = ssim(pred, target, window=ssim_window).mean(dim=1, keepdim=True)
    return alpha * structural + (1 - alpha) * l1


def _stack_errors(errors: Sequence[torch.Tensor] | torch.Tensor, name: str) -> torch.Tensor:
    """`(B, N, H, W)` from a `(B, N, H, W)` tensor or a sequence of `(B, 1, H, W)` maps."""
    if isinstance(errors, torch.Tensor):
        check_floating(errors, name)
        check_shape(errors, "B N H W", name)
        return errors
    errors = list(errors)
    if not errors:
        raise ValueError(f"{name}: expected at least one (B, 1, H, W) error map, got an empty sequence")
    dims = None
    for i, error in enumerate(errors):
        check_floating(error, f"{name}[{i}]")
        dims = check_shape(error, "B 1 H W", f"{name}[{i}]", dims)
    check_same_device([(f"{name}[{i}]", error) for i, error in enumerate(errors)])
    return torch.cat(errors, dim=1)


def min_reprojection(
    errors: Sequence[torch.Tensor] | torch.Tensor,
    identity_errors: Sequence[torch.Tensor] | torch.Tensor | None = None,
    *,
    automask: bool = True,
    generator: torch.Generator | None = None,
    noise_std: float = 1e-5,
) -> tuple[torch.Tensor, torch.Tensor]:
    r"""Monodepth2's per-pixel minimum reprojection error over the sources, with auto-masking.

    $$ L_p = \min_s pe(I_t, I_{s \to t}), \qquad
       \mu = \Big[\min_s pe(I_t, I_{s \to t}) < \min_s \big(pe(I_t, I_s) + n_s\big)\Big] $$

    Without identity errors (or with `automask=False`) the result is the per-pixel minimum over the
    warped errors and an all-ones mask. With identity errors (the photometric errors of the *unwarped*
    sources against the target), the auto-mask \(\mu\) is 1 where warping explains the pixel better
    than standing still, and the returned map is the minimum over identity and warped errors
    together, as Monodepth2 computes it. On the auto-masked pixels the two minima agree, so both

    - `loss_map.mean()`: Monodepth2's value (identity errors carry no gradient to depth or pose),
    - `masked_mean(loss_map, automask)`: the mean over auto-masked pixels only,

    give the same gradient direction; they differ by the factor \(HW / \sum \mu\).

    Tie-breaking: with a `generator`, the identity errors get `noise_std * N(0, 1)` noise drawn from
    it, as Monodepth2 adds `1e-5 * randn` (the global RNG is never used). Without one there is no
    noise and the comparison is strict, so a pixel where warped and identity errors tie exactly
    (a static or textureless pixel) is left out of the auto-mask: deterministic, and the same choice
    Monodepth2's `argmin` makes for exact ties (it lists the identity errors first).

    Args:
        errors: warped-source errors, a sequence of `(B, 1, H, W)` maps (one per source) or a
            `(B, N, H, W)` tensor.
        identity_errors: errors of the unwarped sources against the target, in the same forms and
            shape `(B, ·, H, W)`; `None` switches auto-masking off.
        automask: `False` ignores `identity_errors`.
        generator: source of the tie-break noise; its device must be that of the errors.
        noise_std: standard deviation of the noise (1e-5 in Monodepth2), >= 0.

    Returns:
        `(loss_map, automask)`, both `(B, 1, H, W)` in the errors' dtype; `automask` is 0 or 1 and
        carries no gradient.

    Raises:
        TypeError: non-floating errors.
        ValueError: shapes that differ, an empty sequence, a negative `noise_std`.

    Examples:
        >>> warped = [torch.tensor([[[[0.125, 0.5]]]]), torch.tensor([[[[0.375, 0.25]]]])]
        >>> identity = [torch.tensor([[[[0.25, 0.25]]]]), torch.tensor([[[[0.75, 0.75]]]])]
        >>> loss_map, mask = min_reprojection(warped, identity)  # pixel 2 ties: left out
        >>> loss_map.flatten().tolist(), mask.flatten().tolist()
        ([0.125, 0.25], [1.0, 0.0])
    """
    warped = _stack_errors(errors, "errors")
    check_positive(noise_std, "noise_std", allow_zero=True)
    warped_min = warped.min(dim=1, keepdim=True).values
    if identity_errors is None or not automask:
        return warped_min, torch.ones_like(warped_min).detach()
    identity = _stack_errors(identity_errors, "identity_errors")
    batch, _, height, width = warped.shape
    check_shape(identity, "B N H W", "identity_errors", {"B": batch, "H": height, "W": width})
    check_same_device([("errors", warped), ("identity_errors", identity)])
    if generator is not None and noise_std > 0:
        noise = torch.randn(identity.shape, generator=generator, device=identity.device, dtype=identity.dtype)
        identity = identity + noise_std * noise
    identity_min = identity.min(dim=1, keepdim=True).values
    mask = (warped_min < identity_min).to(warped_min.dtype).detach()
    return torch.minimum(warped_min, identity_min), mask


class PhotometricLoss(nn.Module):
    """Module form of :func:`photometric_error`, storing `alpha` and the SSIM window.

    Args:
        alpha: weight of the SSIM term, in [0, 1].
        ssim_window: "box3" or "gaussian11".

    Examples:
        >>> loss = PhotometricLoss(alpha=0.85)
        >>> loss(torch.rand(2, 3, 8, 8), torch.rand(2, 3, 8, 8)).shape
        torch.Size([2, 1, 8, 8])
    """

    def __init__(self, alpha: float = 0.85, ssim_window: str = "box3") -> None:
        super().__init__()
        _check_alpha(alpha)
        check_choice(ssim_window, _SSIM_WINDOWS, "ssim_window")
        self.alpha, self.ssim_window = alpha, ssim_window

    def forward(self, pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        """`(B, 1, H, W)` photometric error of `pred` against `target`; see :func:`photometric_error`."""
        return photometric_error(pred, target, alpha=self.alpha, ssim_window=self.ssim_window)

    def extra_repr(self) -> str:
        return f"alpha={self.alpha}, ssim_window={self.ssim_window!r}"
