"""Input guards shared by the public functions: clear errors that name the argument.

Every public function checks its tensor arguments with these helpers, so that a wrong shape, dtype,
device or value fails at the call with a message like::

    ValueError: depth_tgt: expected shape (B, 1, H, W), got (2, 3, 8, 8)

instead of a broadcasting surprise three calls later.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

__all__ = [
    "check_choice",
    "check_finite",
    "check_floating",
    "check_same_device",
    "check_shape",
    "check_tensor",
]


def check_tensor(x: object, name: str) -> torch.Tensor:
    """Raise `TypeError` unless `x` is a `torch.Tensor`; return it."""
    if not isinstance(x, torch.Tensor):
        raise TypeError(f"{name}: expected a torch.Tensor, got {type(x).__name__}")
    return x


def check_floating(x: torch.Tensor, name: str) -> None:
    """Raise `TypeError` unless `x` has a floating-point dtype."""
    check_tensor(x, name)
    if not x.is_floating_point():
        raise TypeError(f"{name}: expected a floating-point tensor, got dtype {x.dtype}")


def check_shape(x: torch.Tensor, pattern: str, name: str, dims: dict[str, int] | None = None) -> dict[str, int]:
    """Check `x` against a shape pattern such as ``"B 1 H W"``; return the bound symbols.

    Symbols (letters) bind to sizes; digits must match exactly. `dims` carries symbols bound by an
    earlier argument, so that ``B`` of a second tensor must equal ``B`` of the first.

    Raises:
        ValueError: naming `name`, the expected pattern (with known sizes filled in) and the shape.

    Examples:
        >>> check_shape(torch.zeros(2, 1, 4, 5), "B 1 H W", "depth")
        {'B': 2, 'H': 4, 'W': 5}
    """
    check_tensor(x, name)
    given = dict(dims or {})
    bound = dict(given)
    tokens = pattern.split()

    def expected() -> str:
        return "(" + ", ".join(str(given.get(t, t)) for t in tokens) + ")"

    if x.dim() != len(tokens):
        raise ValueError(f"{name}: expected shape {expected()}, got {tuple(x.shape)}")
    new: dict[str, int] = {}
    for token, size in zip(tokens, x.shape, strict=True):
        if token.isdigit():
            if int(token) != size:
                raise ValueError(f"{name}: expected shape {expected()}, got {tuple(x.shape)}")
        elif token in bound:
            if bound[token] != size:
                raise ValueError(
                    f"{name}: expected shape {expected()} ({token}={bound[token]} from an earlier "
                    f"argument), got {tuple(x.shape)}"
                )
        else:
            bound[token] = size
            new[token] = size
    return {**(dims or {}), **new}


def check_same_device(tensors: Sequence[tuple[str, torch.Tensor]]) -> None:
    """Raise `ValueError` unless every tensor is on the same device."""
    first_name, first = tensors[0]
    for name, t in tensors[1:]:
        if t.device != first.device:
            raise ValueError(
                f"{name}: expected a tensor on the same device as {first_name} ({first.device}), "
                f"got {t.device}"
            )


def check_finite(x: torch.Tensor, name: str) -> None:
    """Raise `ValueError` if `x` holds NaN or infinity."""
    # Fast path: one reduction. A finite sum means every entry is finite; a non-finite sum can
    # also be an overflow of finite entries, so that case is settled by the exact test.
    if x.numel() == 0 or bool(torch.isfinite(x.sum())):
        return
    if not bool(torch.isfinite(x).all()):
        bad = int((~torch.isfinite(x)).sum())
        raise ValueError(f"{name}: expected finite values, got {bad} NaN or infinite entries")


def check_choice(value: object, choices: tuple[str, ...], name: str) -> None:
    """Raise `ValueError` unless `value` is one of `choices`."""
    if value not in choices:
        raise ValueError(f"{name}: expected one of {choices}, got {value!r}")
