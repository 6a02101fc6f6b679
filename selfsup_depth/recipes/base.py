"""The contract every training recipe fulfils, so that one engine trains them all.

A recipe is one `nn.Module` that owns every sub-network of a method (so DDP wraps one object) and a
config dataclass whose defaults are the published settings. Training is a list of *phases*: each
phase has its own optimiser and scheduler and trains its own parameters. Most methods have one phase
("main"); AF-SfMLearner end-to-end has two ("flow", then "main") in every iteration.

Batches are the loaders' sample dicts, collated (see `selfsup_depth.data`):

- ``batch["color"][frame_id][scale]``: `(B, 3, H/2^s, W/2^s)` images in [0, 1], frame ids 0, -1, 1;
- ``batch["color_aug"][frame_id][scale]``: the same after colour augmentation (network inputs);
- ``batch["K"][scale]``: `(B, 3, 3)` pixel intrinsics of that scale;
- ``batch["depth_gt"]``: `(B, 1, Hg, Wg)` ground-truth depth in mm, where the data has it.
"""

from __future__ import annotations

import dataclasses
from typing import Any, ClassVar

import torch
from torch import nn

__all__ = ["Recipe", "RecipeConfig"]


@dataclasses.dataclass
class RecipeConfig:
    """Settings every recipe has. Subclasses add their own fields with published defaults."""

    height: int = 256
    width: int = 320
    min_depth: float = 0.1
    max_depth: float = 150.0
    frame_ids: tuple[int, ...] = (0, -1, 1)
    scales: tuple[int, ...] = (0, 1, 2, 3)
    batch_size: int = 12
    epochs: int = 20
    learning_rate: float = 1e-4
    scheduler_step_size: int = 10
    scheduler_gamma: float = 0.1


class Recipe(nn.Module):
    """Base class of the training recipes.

    Subclasses set `name`, `config_class` and `phases`, and implement `forward`, `losses`,
    `phase_parameters` and `predict_depth`.
    """

    name: ClassVar[str] = ""
    config_class: ClassVar[type[RecipeConfig]] = RecipeConfig
    phases: tuple[str, ...] = ("main",)

    def __init__(self, config: RecipeConfig) -> None:
        super().__init__()
        self.config = config

    def forward(self, batch: dict[str, Any], phase: str = "main") -> dict[str, Any]:
        """Run the networks a phase needs on a batch; returns named outputs."""
        raise NotImplementedError

    def losses(self, batch: dict[str, Any], outputs: dict[str, Any], phase: str = "main") -> dict[str, torch.Tensor]:
        """Named scalar loss terms of a phase, and their weighted sum under ``"total"``."""
        raise NotImplementedError

    def phase_parameters(self, phase: str) -> list[nn.Parameter]:
        """The parameters the optimiser of `phase` trains (frozen networks are left out)."""
        raise NotImplementedError

    def learning_rate(self, phase: str) -> float:
        """Learning rate of the optimiser of `phase`."""
        return self.config.learning_rate

    def train_phase(self, phase: str) -> None:
        """Put the sub-networks in train or eval mode (and requires_grad) as `phase` needs."""
        self.train()

    @torch.no_grad()
    def predict_depth(self, images: torch.Tensor) -> torch.Tensor:
        """Depth `(B, 1, H, W)` in mm of images `(B, 3, H, W)` at the training resolution."""
        raise NotImplementedError

    def config_dict(self) -> dict[str, Any]:
        """The config as plain data (for checkpoints and the run folder)."""
        return dataclasses.asdict(self.config)
