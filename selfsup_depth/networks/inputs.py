"""Network inputs: frame stacking, input checks, and pad/crop helpers for sizes a network cannot take.

The ResNet-based networks halve the resolution five times and their decoders concatenate skips at
every level, so the height and the width must be multiples of 32. `pad_to_multiple` pads the bottom
and the right edges only. The original pixels then keep their coordinates, so the intrinsics `K`
stay valid for the padded image, and the outputs are cropped back with `out[..., :H, :W]` (or
`[..., :H // 2**s, :W // 2**s]` at scale `s` when `H` and `W` are multiples of `2**s`).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F

from selfsup_depth._checks import check_floating, check_shape, check_tensor

__all__ = ["crop_to_multiple", "pad_to_multiple", "padded_size"]

_PAD_MODES = ("replicate", "reflect", "constant")


def _round_up(size: int, multiple: int) -> int:
    return -(-size // multiple) * multiple


def padded_size(height: int, width: int, multiple: int = 32) -> tuple[int, int]:
    """The smallest size at or above `height x width` whose sides are multiples of `multiple`.

    Examples:
        >>> padded_size(250, 320)
        (256, 320)
    """
    if multiple < 1:
        raise ValueError(f"multiple: expected a positive integer, got {multiple}")
    return _round_up(height, multiple), _round_up(width, multiple)


def pad_to_multiple(images: torch.Tensor, multiple: int = 32, mode: str = "replicate") -> torch.Tensor:
    """Pad `(B, C, H, W)` images at the bottom and the right up to multiples of `multiple`.

    Only the bottom and right edges grow, so every original pixel keeps its coordinates (and `K`
    stays valid). Undo it on an output at the input resolution with `out[..., :H, :W]`.

    Args:
        images: `(B, C, H, W)` floating-point tensor.
        multiple: the size both sides are rounded up to (32 for the ResNet networks).
        mode: "replicate" (default), "reflect" or "constant" (zeros).

    Returns:
        `(B, C, H', W')` with `(H', W') = padded_size(H, W, multiple)`; `images` itself when no
        padding is needed.

    Examples:
        >>> pad_to_multiple(torch.rand(1, 3, 250, 300)).shape
        torch.Size([1, 3, 256, 320])
    """
    check_floating(images, "images")
    dims = check_shape(images, "B C H W", "images")
    if mode not in _PAD_MODES:
        raise ValueError(f"mode: expected one of {_PAD_MODES}, got {mode!r}")
    height, width = padded_size(dims["H"], dims["W"], multiple)
    pad_bottom, pad_right = height - dims["H"], width - dims["W"]
    if pad_bottom == 0 and pad_right == 0:
        return images
    return F.pad(images, (0, pad_right, 0, pad_bottom), mode=mode)


def crop_to_multiple(images: torch.Tensor, multiple: int = 32) -> torch.Tensor:
    """Crop `(B, C, H, W)` images at the bottom and the right down to multiples of `multiple`.

    The alternative to padding when losing a few border rows is acceptable; `K` stays valid.

    Examples:
        >>> crop_to_multiple(torch.rand(1, 3, 250, 330)).shape
        torch.Size([1, 3, 224, 320])
    """
    check_tensor(images, "images")
    dims = check_shape(images, "B C H W", "images")
    if multiple < 1:
        raise ValueError(f"multiple: expected a positive integer, got {multiple}")
    height, width = dims["H"] // multiple * multiple, dims["W"] // multiple * multiple
    if height == 0 or width == 0:
        raise ValueError(f"images: {dims['H']}x{dims['W']} is smaller than one {multiple}x{multiple} block")
    return images[..., :height, :width]


def stack_frames(images: Sequence[torch.Tensor], num_input_images: int, name: str = "images") -> torch.Tensor:
    """Concatenate `num_input_images` RGB frames along channels, or pass an already stacked tensor.

    `images` is either one `(B, 3 * num_input_images, H, W)` tensor or `num_input_images` tensors
    `(B, 3, H, W)` (concatenated in the given order).
    """
    if len(images) == 1:
        return check_tensor(images[0], name)
    if len(images) != num_input_images:
        raise TypeError(
            f"{name}: expected {num_input_images} frames (B, 3, H, W) or one stacked tensor "
            f"(B, {3 * num_input_images}, H, W), got {len(images)} tensors"
        )
    dims: dict[str, int] = {}
    for i, frame in enumerate(images):
        _check_image_dtype(frame, f"{name}[{i}]")
        dims = check_shape(frame, "B 3 H W", f"{name}[{i}]", dims)
    return torch.cat(list(images), dim=1)


def _check_image_dtype(images: torch.Tensor, name: str) -> None:
    check_tensor(images, name)
    if not images.is_floating_point():
        raise TypeError(
            f"{name}: expected a floating-point tensor in [0, 1], got dtype {images.dtype} "
            "(convert 8-bit images with images.float() / 255)"
        )


def check_network_input(images: torch.Tensor, channels: int, name: str = "images", multiple: int = 32) -> None:
    """Raise a clear error unless `images` is a floating `(B, channels, H, W)` tensor with `H, W % multiple == 0`.

    The size error names the padded size and the helper that produces it.
    """
    _check_image_dtype(images, name)
    if images.dim() != 4 or images.shape[1] != channels:
        frames = f" ({channels // 3} stacked RGB frames)" if channels % 3 == 0 and channels > 3 else ""
        raise ValueError(f"{name}: expected shape (B, {channels}, H, W){frames}, got {tuple(images.shape)}")
    height, width = images.shape[-2:]
    if height % multiple or width % multiple:
        new_height, new_width = padded_size(height, width, multiple)
        raise ValueError(
            f"{name}: height and width must be multiples of {multiple}, got {height}x{width}; "
            f"pad to {new_height}x{new_width} with selfsup_depth.networks.pad_to_multiple(images, {multiple}) "
            f"(or crop with crop_to_multiple)"
        )
