"""Inputs of the metrics: torch tensors or numpy arrays, detached, in float64."""

from __future__ import annotations

import numpy as np
import torch

from selfsup_depth._checks import check_floating, check_tensor

ArrayLike = torch.Tensor | np.ndarray


def _as_tensor(x: object, name: str) -> torch.Tensor:
    """Return `x` as a tensor (numpy arrays are wrapped, sharing memory), detached."""
    if isinstance(x, np.ndarray):
        x = torch.from_numpy(np.ascontiguousarray(x))
    return check_tensor(x, name).detach()


def _as_float64(x: object, name: str) -> torch.Tensor:
    tensor = _as_tensor(x, name)
    check_floating(tensor, name)
    return tensor.to(torch.float64)
