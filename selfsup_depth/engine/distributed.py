"""torchrun / DDP plumbing of the engine: process group, ranks, flag reductions, a resumable sampler.

Under ``torchrun`` (``WORLD_SIZE > 1`` in the environment) :func:`init_distributed` starts the
process group (NCCL on CUDA, gloo on the CPU) and picks ``cuda:LOCAL_RANK``; alone, it starts
nothing. :class:`ResumableSampler` is a `DistributedSampler` (also used with one process, so the
data order is the same function of the seed and the epoch everywhere) that can start mid-epoch.
"""

from __future__ import annotations

import dataclasses
import datetime
import itertools
import logging
import os
from collections.abc import Iterator

import torch
import torch.distributed as dist
from torch import nn
from torch.nn.parallel import DistributedDataParallel
from torch.utils.data import Dataset, DistributedSampler

__all__ = [
    "DistributedContext",
    "ResumableSampler",
    "any_rank",
    "every_rank",
    "init_distributed",
    "shutdown",
    "wrap_for_ddp",
]

logger = logging.getLogger(__name__)


@dataclasses.dataclass(frozen=True)
class DistributedContext:
    """Where this process sits: rank, world size, device, and whether it started the process group."""

    rank: int = 0
    local_rank: int = 0
    world_size: int = 1
    device: torch.device = dataclasses.field(default_factory=lambda: torch.device("cpu"))
    started_group: bool = False

    @property
    def is_main(self) -> bool:
        """Rank 0: the process that writes logs, checkpoints and the progress bar."""
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        """More than one process."""
        return self.world_size > 1


def _pick_device(device: str | torch.device | None, local_rank: int) -> torch.device:
    if device is None:
        return torch.device("cuda", local_rank) if torch.cuda.is_available() else torch.device("cpu")
    device = torch.device(device)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device: {str(device)!r} was asked for but CUDA is not available")
    if device.type == "cuda" and device.index is None:
        device = torch.device("cuda", local_rank)
    return device


def init_distributed(device: str | torch.device | None = None, *, timeout_minutes: float = 60.0) -> DistributedContext:
    """Read the torchrun environment; start the process group when ``WORLD_SIZE > 1``.

    Args:
        device: `None` for ``cuda:LOCAL_RANK`` when CUDA is available, else the CPU; ``"cuda"`` means
            ``cuda:LOCAL_RANK``.
        timeout_minutes: collective timeout (rank 0 validates while the others wait at a barrier).

    Examples:
        >>> init_distributed("cpu").world_size  # outside torchrun
        1
    """
    world_size = int(os.environ.get("WORLD_SIZE", "1"))
    if world_size <= 1:
        return DistributedContext(device=_pick_device(device, 0))
    rank = int(os.environ["RANK"])
    local_rank = int(os.environ.get("LOCAL_RANK", rank))
    device = _pick_device(device, local_rank)
    if device.type == "cuda":
        torch.cuda.set_device(device)
    started = False
    if not dist.is_initialized():
        backend = "nccl" if device.type == "cuda" else "gloo"
        dist.init_process_group(backend, timeout=datetime.timedelta(minutes=timeout_minutes))
        started = True
        logger.info("process group started: backend %s, rank %d of %d, device %s", backend, rank, world_size, device)
    return DistributedContext(rank, local_rank, world_size, device, started)


def shutdown(context: DistributedContext) -> None:
    """Destroy the process group if :func:`init_distributed` started it."""
    if context.started_group and dist.is_initialized():
        dist.destroy_process_group()


def _reduce_flag(flag: bool, context: DistributedContext, op: dist.ReduceOp.RedOpType) -> bool:
    if not context.distributed:
        return bool(flag)
    device = context.device if dist.get_backend() == "nccl" else torch.device("cpu")
    value = torch.tensor([1 if flag else 0], dtype=torch.int32, device=device)
    dist.all_reduce(value, op=op)
    return bool(value.item())


def every_rank(flag: bool, context: DistributedContext) -> bool:
    """True when `flag` is true on every rank (so that all ranks take the same branch)."""
    return _reduce_flag(flag, context, dist.ReduceOp.MIN)


def any_rank(flag: bool, context: DistributedContext) -> bool:
    """True when `flag` is true on at least one rank."""
    return _reduce_flag(flag, context, dist.ReduceOp.MAX)


class ResumableSampler(DistributedSampler):
    """`DistributedSampler` that can skip the first samples of an epoch (to resume mid-epoch).

    The order of an epoch is a function of ``seed`` and the epoch (`set_epoch`) only, as in
    `DistributedSampler`; `set_start` skips that many of this rank's indices, for one pass.

    Examples:
        >>> sampler = ResumableSampler(list(range(6)), num_replicas=1, rank=0, seed=0)
        >>> sampler.set_epoch(1)
        >>> full = list(sampler)
        >>> sampler.set_start(4)
        >>> list(sampler) == full[4:], len(sampler)
        (True, 2)
    """

    def __init__(self, dataset: Dataset, *, num_replicas: int, rank: int, shuffle: bool = True, seed: int = 0) -> None:
        super().__init__(dataset, num_replicas=num_replicas, rank=rank, shuffle=shuffle, seed=seed, drop_last=False)
        self.start = 0

    def set_start(self, start: int) -> None:
        """Skip the first `start` indices of this rank in the coming passes."""
        if start < 0:
            raise ValueError(f"start: expected >= 0, got {start}")
        self.start = int(start)

    def __iter__(self) -> Iterator[int]:
        return itertools.islice(super().__iter__(), self.start, None)

    def __len__(self) -> int:
        return max(0, self.num_samples - self.start)


def wrap_for_ddp(
    recipe: nn.Module,
    phase_params: dict[str, list[nn.Parameter]],
    find_unused: bool | None,
    context: DistributedContext,
) -> nn.Module:
    """The recipe itself on one process; under torchrun, the recipe in `DistributedDataParallel`.

    DDP registers the parameters that require grad when it is built: every trained one (even if the
    current phase froze it) and no other (an untrained network, such as stereo-only training's pose
    network, would otherwise wait for gradients that never come). `find_unused` None means True for
    recipes with several phases (each phase leaves the other's networks out of its graph).
    """
    if not context.distributed:
        return recipe
    trained = {id(param) for params in phase_params.values() for param in params}
    for param in recipe.parameters():
        param.requires_grad_(id(param) in trained)
    if find_unused is None:
        find_unused = len(getattr(recipe, "phases", ())) > 1
    device_ids = [context.device.index] if context.device.type == "cuda" else None
    return DistributedDataParallel(recipe, device_ids=device_ids, find_unused_parameters=find_unused)
