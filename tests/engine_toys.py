"""Toy recipes and data that follow the `Recipe` contract, for the engine and CLI tests.

Also imported by the torchrun script of the DDP test, so it lives outside the test modules.
"""

from __future__ import annotations

import dataclasses
import os
import signal

import torch
import torch.nn.functional as F
from torch import nn
from torch.utils.data import Dataset

from selfsup_depth.recipes.base import Recipe, RecipeConfig


@dataclasses.dataclass
class ToyConfig(RecipeConfig):
    height: int = 8
    width: int = 8
    batch_size: int = 2
    epochs: int = 2
    learning_rate: float = 1e-2
    scheduler_step_size: int = 1
    scheduler_gamma: float = 0.5
    noise: float = 0.0  # input noise from the global RNG: resume must restore it
    nan_at_call: int = -1  # the losses() call (counted from 1) whose total is NaN
    nan_rank: int = -1  # under DDP: only this rank's loss is NaN (-1: every rank)
    nan_grad_at_call: int = -1  # the losses() call whose total is finite but whose gradient is NaN
    sigterm_at_call: int = -1  # the losses() call during which the process sends itself SIGTERM
    sigterm_group: bool = False  # send it to the whole process group instead (DataLoader workers too)


def _depth_net(in_channels: int = 3) -> nn.Module:
    return nn.Sequential(nn.Conv2d(in_channels, 4, 3, padding=1), nn.ReLU(), nn.Conv2d(4, 1, 3, padding=1))


class ToyRecipe(Recipe):
    """Depth from the target image, trained with an L1 to a function of the source image."""

    name = "toy"
    config_class = ToyConfig

    def __init__(self, config: ToyConfig | None = None) -> None:
        super().__init__(config or ToyConfig())
        self.nets = nn.ModuleDict({"depth": _depth_net()})
        self.calls = 0

    def _depth(self, images: torch.Tensor) -> torch.Tensor:
        return F.softplus(self.nets["depth"](images)) + 0.1

    def _inputs(self, batch):
        images = batch["color_aug"][0][0]
        if self.config.noise:
            images = images + self.config.noise * torch.randn_like(images)
        return images

    def forward(self, batch, phase="main"):
        return {"depth": self._depth(self._inputs(batch))}

    def _maybe_fault(self, total: torch.Tensor) -> torch.Tensor:
        self.calls += 1
        if self.calls == self.config.sigterm_at_call:
            if self.config.sigterm_group:
                os.killpg(os.getpgid(0), signal.SIGTERM)
            else:
                os.kill(os.getpid(), signal.SIGTERM)
        rank = int(os.environ.get("RANK", "0"))
        if self.calls == self.config.nan_at_call and self.config.nan_rank in (-1, rank):
            total = total * float("nan")
        if self.calls == self.config.nan_grad_at_call:
            # sqrt at 0: the value gains 0, the gradient 0 * inf = NaN.
            anchor = sum(p.sum() for p in self.parameters() if p.requires_grad)
            total = total + (0.0 * anchor).clamp_min(0.0).sqrt()
        return total

    def losses(self, batch, outputs, phase="main"):
        target = 1.0 + 3.0 * batch["color"][-1][0].mean(1, keepdim=True)
        l1 = (outputs["depth"] - target).abs().mean()
        return {"l1": l1, "total": self._maybe_fault(l1)}

    def phase_parameters(self, phase):
        return list(self.nets["depth"].parameters())

    @torch.no_grad()
    def predict_depth(self, images):
        return self._depth(images)


class TwoPhaseToy(ToyRecipe):
    """AF-SfMLearner's shape: a "flow" phase trains one net, then "main" trains the other with it frozen."""

    name = "toy_two_phase"
    phases = ("flow", "main")

    def __init__(self, config: ToyConfig | None = None) -> None:
        super().__init__(config)
        self.nets["flow"] = nn.Conv2d(6, 1, 3, padding=1)

    def train_phase(self, phase):
        trains_flow = phase == "flow"
        self.nets["flow"].train(trains_flow).requires_grad_(trains_flow)
        self.nets["depth"].train(not trains_flow).requires_grad_(not trains_flow)

    def forward(self, batch, phase="main"):
        images = self._inputs(batch)
        flow = self.nets["flow"](torch.cat([images, batch["color_aug"][-1][0]], 1))
        if phase == "flow":
            return {"flow": flow}
        return {"flow": flow, "depth": self._depth(images)}

    def losses(self, batch, outputs, phase="main"):
        if phase == "flow":
            flow_l1 = (outputs["flow"] - batch["color"][1][0].mean(1, keepdim=True)).abs().mean()
            return {"flow_l1": flow_l1, "total": self._maybe_fault(flow_l1)}
        target = 1.0 + 3.0 * batch["color"][-1][0].mean(1, keepdim=True) + 0.1 * outputs["flow"].detach()
        l1 = (outputs["depth"] - target).abs().mean()
        return {"l1": l1, "total": self._maybe_fault(l1)}

    def phase_parameters(self, phase):
        return list(self.nets["flow" if phase == "flow" else "depth"].parameters())


class ToyDataset(Dataset):
    """`n` samples in the loaders' format at one scale, with ground truth at twice the resolution."""

    def __init__(self, n: int = 8, size: int = 8, with_gt: bool = True, seed: int = 0, gt_scale: float = 2.0) -> None:
        generator = torch.Generator().manual_seed(seed)
        self.frames = torch.rand(n, 3, 3, size, size, generator=generator)
        self.with_gt = with_gt
        self.gt_scale = gt_scale

    def __len__(self) -> int:
        return len(self.frames)

    def __getitem__(self, index: int):
        color = {frame_id: {0: self.frames[index, k]} for k, frame_id in enumerate((0, -1, 1))}
        sample = {
            "color": color,
            "color_aug": {f: {0: images[0].clone()} for f, images in color.items()},
            "K": {0: torch.eye(3)},
        }
        if self.with_gt:
            target = 1.0 + 3.0 * color[0][0].mean(0, keepdim=True)
            sample["depth_gt"] = F.interpolate(target[None], scale_factor=self.gt_scale, mode="nearest")[0]
        return sample


def flat_params(module: nn.Module) -> torch.Tensor:
    return torch.cat([p.detach().flatten() for p in module.parameters()])


def make_recipe(cls=ToyRecipe, seed: int = 0, **config) -> Recipe:
    torch.manual_seed(seed)
    return cls(ToyConfig(**config))
