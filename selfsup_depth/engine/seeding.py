"""Seeding of the training engine: global RNGs, DataLoader workers, per-epoch generators."""

from __future__ import annotations

import random
import signal

import numpy as np
import torch

__all__ = ["epoch_seed", "seed_everything", "seed_worker"]


def seed_everything(seed: int) -> None:
    """Seed Python's `random`, NumPy's global RNG and torch (CPU and CUDA)."""
    random.seed(seed)
    np.random.seed(seed % 2**32)  # noqa: NPY002 (seeding the global state is the point)
    torch.manual_seed(seed)


def seed_worker(worker_id: int) -> None:
    """DataLoader `worker_init_fn`: seed NumPy and `random` from torch's per-worker seed; ignore stop signals.

    A terminal sends Ctrl-C to the whole process group, and cluster schedulers may send SIGTERM to
    every process of a job. A worker killed by it would make the main process fail mid-step, so the
    workers ignore both: the main process finishes its step, saves a checkpoint and shuts them down
    (they also exit when the main process dies).
    """
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    seed = torch.initial_seed() % 2**32
    np.random.seed(seed)  # noqa: NPY002
    random.seed(seed)


def epoch_seed(seed: int, epoch: int, rank: int) -> int:
    """Seed of the DataLoader generator (worker seeds) of an epoch: a fixed function of its inputs."""
    return (seed * 1_000_003 + epoch * 7919 + rank) % 2**63
