"""The training engine: the loop that trains any `Recipe`, its checkpoints, logs and torchrun support.

Examples:
    >>> from selfsup_depth.engine import TrainerConfig
    >>> TrainerConfig(run_dir="runs/demo", epochs=1).on_nan
    'skip'
"""

from selfsup_depth.engine.distributed import DistributedContext, ResumableSampler, init_distributed
from selfsup_depth.engine.interrupts import StopRequest
from selfsup_depth.engine.logs import CsvLog, open_tensorboard
from selfsup_depth.engine.seeding import seed_everything
from selfsup_depth.engine.settings import TrainerConfig, TrainResult
from selfsup_depth.engine.trainer import Trainer, train
from selfsup_depth.engine.validation import evaluate_depth, move_to_device, resize_depth

__all__ = [
    "CsvLog",
    "DistributedContext",
    "ResumableSampler",
    "StopRequest",
    "TrainResult",
    "Trainer",
    "TrainerConfig",
    "evaluate_depth",
    "init_distributed",
    "move_to_device",
    "open_tensorboard",
    "resize_depth",
    "seed_everything",
    "train",
]
