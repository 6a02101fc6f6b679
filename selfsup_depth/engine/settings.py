"""Settings and results of the training engine: `TrainerConfig`, `TrainResult`, the `Validate` signature."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

__all__ = ["TrainResult", "TrainerConfig", "Validate"]

Validate = Callable[..., Mapping[str, Any]]
"""The epoch-end validation the `Trainer` is given: ``validate(recipe, batches, *, device, min_depth,
max_depth) -> metrics``, with `batches` an iterable of collated validation batches already on `device`
and the depth bounds from ``TrainerConfig.eval_min_depth`` / ``eval_max_depth`` (mm). The float
values of the metrics are logged to ``val.csv``. `selfsup_depth.evaluation.evaluate_depth` fits."""

_AMP_CHOICES = ("auto", "fp16", "bf16", "off")
_NAN_CHOICES = ("skip", "stop")
_ON_COLLAPSE_CHOICES = ("warn", "stop", "rollback")
_COLLAPSE_SCALES = ("finest", "all")


@dataclasses.dataclass
class TrainerConfig:
    """Settings of the engine (the recipe's own settings live in its `RecipeConfig`).

    Attributes:
        run_dir: the run folder: ``config.json``, ``log.csv``, ``val.csv``, ``checkpoints/``, ``tensorboard/``.
        epochs: epochs to train; `None` takes the recipe config's ``epochs``.
        batch_size: batch size *per process*; `None` takes the recipe config's ``batch_size``.
        max_steps: stop after this many steps in total (counted from the start of training, across
            resumes), with a checkpoint; `None` for no limit.
        num_workers: DataLoader worker processes.
        seed: seeds Python, NumPy and torch (plus the rank), the sampler order and the workers.
        deterministic: ``torch.use_deterministic_algorithms(True, warn_only=True)`` and deterministic
            cuDNN for the run (restored afterwards).
        device: `None` for ``cuda:LOCAL_RANK`` when CUDA is available, else the CPU.
        amp: ``"off"`` (the default: float32 on every device, as both reference trainers train;
            TF32 only where PyTorch's own defaults allow it), ``"fp16"`` (float16 autocast with a GradScaler,
            CUDA only), ``"bf16"`` (any device, no scaler) or ``"auto"`` (``"fp16"`` on CUDA, off
            elsewhere). Mixed precision is an option, never the default.
        grad_clip: clip each phase's gradient to this global L2 norm; `None` for no clipping.
        checkpoint_every: also checkpoint every this many steps (0: at epoch ends only).
        keep_step_checkpoints: keep ``step_XXXXXXXX.pt`` next to ``latest.pt`` at every checkpoint.
        log_every: a ``log.csv`` row (means over the interval) every this many steps.
        progress: show a tqdm bar (rank 0 only).
        tensorboard: also log to TensorBoard in ``run_dir/tensorboard`` (needs the `tensorboard` package).
        on_nan: a non-finite loss (or gradient norm): ``"skip"`` the optimiser step with a warning,
            or ``"stop"``: save a checkpoint and raise `RuntimeError`.
        max_nonfinite_steps: with ``on_nan="skip"``, stop the run with
            `selfsup_depth.engine.faults.TrainingDiverged` after this many steps in a row were
            skipped (the loss diverged), keeping the last good checkpoint; 0: never stop.
        find_unused_parameters: passed to DDP; `None` means `True` for recipes with several phases
            (each phase leaves the other's networks out of its graph), `False` otherwise.
        drop_last: drop the last incomplete batch of each epoch (Monodepth2 does).
        eval_min_depth: validation ground-truth floor passed to the ``validate`` function (protocol: 1e-3).
        eval_max_depth: validation depth cap passed to the ``validate`` function (150 mm for SCARED).
        dist_timeout_minutes: timeout of collectives (rank 0 validates while the others wait).
        collapse_spread: the collapse detector (`selfsup_depth.engine.collapse`) calls the training
            depth flat when the batch's median per-image std / mean falls below this (0: off).
        collapse_cap_fraction: ... and at a depth cap when more than this fraction of its pixels lie
            within 1 % of the recipe's ``max_depth`` (or ``min_depth``).
        collapse_split_fraction: ... split when more than this fraction lies at the caps together (1: off).
        collapse_dependence: ... image-ignored when the batch's `image_dependence` falls below this (0: off).
        collapse_scales: ``"finest"`` (check the full-resolution depth) or ``"all"`` (every output
            scale, the coarsest first: earlier warnings, some of which a learning run recovers from).
        on_collapse: what training does when the detector fires (`selfsup_depth.engine.rollback`):
            ``"warn"`` (log it), ``"stop"`` (checkpoint and stop) or ``"rollback"`` (restore the state
            before the collapse and turn the gradient monitor's leading term down; one process only).
        rollback_every: with ``on_collapse="rollback"``, snapshot the state every this many healthy steps.
        rollback_factor: ... the factor on the named term's weight at each rollback.
        max_rollbacks: ... rollbacks at most; later collapses are only warned about.
        grad_monitor_every: every this many steps, log each weighted loss term's gradient on the depth
            network's disparity output (`selfsup_depth.engine.gradients`: ``grad/``, ``grad_logit/``
            and ``level/`` columns per term in ``log.csv``); 0: off. The default, 10, is ``log_every``'s,
            so that every log row carries one measurement (a measured M-DASS step costs about 15 %
            more, 1.5 % of the run: ``bench/grad_monitor_cost.py``).
        grad_monitor_in_progress: show the term with the largest logit gradient in the progress bar.
    """

    run_dir: str = "runs/train"
    epochs: int | None = None
    batch_size: int | None = None
    max_steps: int | None = None
    num_workers: int = 2
    seed: int = 0
    deterministic: bool = False
    device: str | None = None
    amp: str = "off"
    grad_clip: float | None = None
    checkpoint_every: int = 0
    keep_step_checkpoints: bool = False
    log_every: int = 10
    progress: bool = True
    tensorboard: bool = False
    on_nan: str = "skip"
    max_nonfinite_steps: int = 10
    find_unused_parameters: bool | None = None
    drop_last: bool = True
    eval_min_depth: float = 1e-3
    eval_max_depth: float = 150.0
    dist_timeout_minutes: float = 60.0
    collapse_spread: float = 1e-3
    collapse_cap_fraction: float = 0.95
    collapse_split_fraction: float = 0.25
    collapse_dependence: float = 1e-3
    collapse_scales: str = "finest"
    on_collapse: str = "warn"
    rollback_every: int = 10
    rollback_factor: float = 0.1
    max_rollbacks: int = 3
    grad_monitor_every: int = 10
    grad_monitor_in_progress: bool = False

    def __post_init__(self) -> None:
        if self.amp not in _AMP_CHOICES:
            raise ValueError(f"amp: expected one of {_AMP_CHOICES}, got {self.amp!r}")
        if self.on_nan not in _NAN_CHOICES:
            raise ValueError(f"on_nan: expected one of {_NAN_CHOICES}, got {self.on_nan!r}")
        for name in ("epochs", "batch_size", "max_steps"):
            value = getattr(self, name)
            if value is not None and value < 1:
                raise ValueError(f"{name}: expected a positive int or None, got {value!r}")
        if self.log_every < 1:
            raise ValueError(f"log_every: expected >= 1, got {self.log_every!r}")
        if self.collapse_scales not in _COLLAPSE_SCALES:
            raise ValueError(f"collapse_scales: expected one of {_COLLAPSE_SCALES}, got {self.collapse_scales!r}")
        if self.on_collapse not in _ON_COLLAPSE_CHOICES:
            raise ValueError(f"on_collapse: expected one of {_ON_COLLAPSE_CHOICES}, got {self.on_collapse!r}")
        if self.rollback_every < 1 or self.max_rollbacks < 0 or not 0 < self.rollback_factor < 1:
            raise ValueError(
                "rollback_every, max_rollbacks, rollback_factor: expected >= 1, >= 0 and a factor in (0, 1), got "
                f"{self.rollback_every!r}, {self.max_rollbacks!r}, {self.rollback_factor!r}"
            )
        if not 0 < self.collapse_split_fraction <= 1 or not 0 <= self.collapse_dependence < 1:
            raise ValueError(
                "collapse_split_fraction, collapse_dependence: expected a fraction in (0, 1] and a share in [0, 1), "
                f"got {self.collapse_split_fraction!r}, {self.collapse_dependence!r}"
            )
        if self.grad_monitor_every < 0:
            raise ValueError(f"grad_monitor_every: expected >= 0 (0: off), got {self.grad_monitor_every!r}")
        if self.checkpoint_every < 0 or self.num_workers < 0 or self.max_nonfinite_steps < 0:
            raise ValueError("checkpoint_every, num_workers and max_nonfinite_steps: expected >= 0")
        if self.grad_clip is not None and not self.grad_clip > 0:
            raise ValueError(f"grad_clip: expected a positive norm or None, got {self.grad_clip!r}")
        if not self.collapse_spread >= 0:
            raise ValueError(f"collapse_spread: expected >= 0 (0: no flat-depth check), got {self.collapse_spread!r}")
        if not 0 < self.collapse_cap_fraction <= 1:
            raise ValueError(
                f"collapse_cap_fraction: expected a fraction in (0, 1], got {self.collapse_cap_fraction!r}"
            )


@dataclasses.dataclass
class TrainResult:
    """What a call of :meth:`Trainer.fit` did.

    Attributes:
        global_step: steps done in total (across resumes).
        epochs: epochs completed.
        last_losses: the last step's loss terms, ``{phase: {term: value}}``.
        interrupted: stopped early by SIGTERM / Ctrl-C (a checkpoint was saved).
        stop_reason: ``"completed"``, ``"max_steps"`` or the signal name (``"SIGTERM"``, ``"SIGINT"``).
        skipped_steps: optimiser steps skipped for a non-finite loss or gradient (across resumes).
        val_metrics: the last validation's metrics, or `None`.
        checkpoint: the last checkpoint written (rank 0), or `None`.
        run_dir: the run folder.
        total_steps: the steps of the whole run (epochs x steps per epoch), what ``max_steps`` must
            reach for the run to train every epoch; `None` when unknown.
        collapse_events: the depth collapses the detector saw (`selfsup_depth.engine.collapse.CollapseEvent`),
            across resumes; empty when the depth never collapsed.
        skipped_frames: the damaged frames the training data left out (``on_bad_frame="skip"``),
            one message each naming the frame, across resumes; empty when none was.
    """

    global_step: int
    epochs: int
    last_losses: dict[str, dict[str, float]]
    interrupted: bool
    stop_reason: str
    skipped_steps: int
    val_metrics: dict[str, float] | None
    checkpoint: Path | None
    run_dir: Path
    total_steps: int | None = None
    collapse_events: list[Any] = dataclasses.field(default_factory=list)
    skipped_frames: list[str] = dataclasses.field(default_factory=list)


@dataclasses.dataclass
class Position:
    """Where training is: epochs completed, steps into the current epoch, steps in total, steps skipped."""

    epoch: int = 0
    step_in_epoch: int = 0
    global_step: int = 0
    skipped_steps: int = 0
