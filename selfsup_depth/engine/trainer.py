"""The training loop: one Adam + StepLR per recipe phase, checkpoints, exact resume, logs, torchrun/DDP.

Each iteration runs the recipe's phases in order (``("main",)`` for most recipes; AF-SfMLearner
end-to-end has ``("flow", "main")``, one optimiser step on the flow net then one on the rest, as in
its ``trainer_end_to_end.py``). Per phase: ``recipe.train_phase(phase)``, zero the gradients, forward
and losses (under autocast with AMP), a finite check of the total, backward, optional clipping, the
optimiser step. Schedulers step at each epoch end, after the optimiser steps (``StepLR(10, 0.1)`` by
default, from the recipe config).

The loop is plain PyTorch on purpose: read :meth:`Trainer._train_step` and :meth:`Trainer._run`.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import math
import os
import time
import warnings
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch
import torch.distributed as dist
from torch import nn
from torch.utils.data import DataLoader, Dataset
from tqdm.auto import tqdm

from selfsup_depth._checks import NonFiniteError
from selfsup_depth.engine.batch import prepare_batch
from selfsup_depth.engine.checkpointing import CheckpointMixin, remove_stale_temporaries
from selfsup_depth.engine.collapse import CollapseMonitor
from selfsup_depth.engine.distributed import (
    ResumableSampler,
    any_rank,
    every_rank,
    init_distributed,
    shutdown,
    wrap_for_ddp,
)
from selfsup_depth.engine.faults import NonFiniteGuard, SkippedFrames, global_grad_norm, non_finite_parameters
from selfsup_depth.engine.gradients import LossGradientMonitor
from selfsup_depth.engine.interrupts import StopRequest
from selfsup_depth.engine.logs import CsvLog, Interval, open_tensorboard, progress_postfix, progress_span
from selfsup_depth.engine.rollback import CollapseResponse
from selfsup_depth.engine.run_lock import run_lock
from selfsup_depth.engine.seeding import epoch_seed, seed_everything, seed_worker
from selfsup_depth.engine.settings import Position, TrainerConfig, TrainResult, Validate

if TYPE_CHECKING:
    from selfsup_depth.recipes.base import Recipe

__all__ = ["Trainer", "Validate", "train"]

logger = logging.getLogger(__name__)


class Trainer(CheckpointMixin):
    """Trains a `Recipe` on a dataset of sample dicts; see the module docstring for the loop.

    Args:
        recipe: the recipe (an `nn.Module` with ``name``, ``phases``, ``forward(batch, phase)``,
            ``losses(batch, outputs, phase)``, ``phase_parameters(phase)``, ``learning_rate(phase)``,
            ``train_phase(phase)``, ``predict_depth(images)`` and ``config_dict()``).
        train_dataset: map-style dataset of sample dicts (`selfsup_depth.data`).
        config: engine settings (default `TrainerConfig()`).
        val_dataset: optional dataset with ``depth_gt``: `validate` runs on it at each epoch end.
        validate: the epoch-end validation (see `Validate`), normally
            `selfsup_depth.evaluation.evaluate_depth`; required with `val_dataset`.
        collate_fn: DataLoader collate function (default `torch.utils.data.default_collate`).
        data_info: plain values every checkpoint records under ``"data"`` (``train``: the dataset's
            ``name`` and ``K_normalized``, the frames' normalised K that ``predict --dataset-intrinsics`` reads).

    After :meth:`fit` starts, ``optimizers``, ``schedulers`` and ``scalers`` hold one entry per phase.
    """

    def __init__(
        self,
        recipe: Recipe,
        train_dataset: Dataset,
        config: TrainerConfig | None = None,
        *,
        val_dataset: Dataset | None = None,
        validate: Validate | None = None,
        collate_fn: Callable[[list[Any]], Any] | None = None,
        data_info: Mapping[str, Any] | None = None,
    ) -> None:
        for attribute in ("phases", "losses", "phase_parameters", "train_phase", "predict_depth", "config_dict"):
            if not hasattr(recipe, attribute):
                raise TypeError(
                    f"recipe: expected a selfsup_depth Recipe, {type(recipe).__name__} has no {attribute!r}"
                )
        if not recipe.phases:
            raise ValueError("recipe.phases: expected at least one phase")
        if not getattr(recipe, "name", ""):
            raise ValueError(f"recipe: {type(recipe).__name__}.name is empty (checkpoints record it)")
        if validate is not None and not callable(validate):
            raise TypeError(f"validate: expected a callable such as evaluate_depth, got {type(validate).__name__}")
        if val_dataset is not None and validate is None:
            raise ValueError(
                "validate: a val_dataset needs a validation function, e.g. "
                "validate=selfsup_depth.evaluation.evaluate_depth"
            )
        self.recipe = recipe
        self.train_dataset = train_dataset
        self.val_dataset, self.validate = val_dataset, validate
        self.config = config or TrainerConfig()
        self.collate_fn = collate_fn
        self.data_info = dict(data_info) if data_info is not None else None
        self.run_dir = Path(self.config.run_dir)
        self.optimizers: dict[str, torch.optim.Optimizer] = {}
        self.schedulers: dict[str, torch.optim.lr_scheduler.LRScheduler] = {}
        self.scalers: dict[str, torch.amp.GradScaler] = {}
        self.collapse_monitor = CollapseMonitor.for_recipe(recipe, self.config)
        self.grad_monitor = LossGradientMonitor(self.config.grad_monitor_every)
        self.collapse_response = CollapseResponse(self)
        self.guard, self.skipped = NonFiniteGuard(self.config, self._save), SkippedFrames()

    # -- set-up -------------------------------------------------------------------------------------

    def _amp_dtype(self, device: torch.device) -> torch.dtype | None:
        amp = self.config.amp
        if amp == "fp16" and device.type != "cuda":
            raise ValueError(f"amp='fp16' needs a CUDA device, the run is on {device} (use 'bf16' or 'off')")
        if amp == "fp16" or (amp == "auto" and device.type == "cuda"):
            return torch.float16
        return torch.bfloat16 if amp == "bf16" else None

    def _build_optimisers(self, device: torch.device) -> None:
        recipe, recipe_config = self.recipe, self.recipe.config
        self.phase_params: dict[str, list[nn.Parameter]] = {}
        for phase in recipe.phases:
            params = list(recipe.phase_parameters(phase))
            if not params:
                raise ValueError(f"recipe.phase_parameters({phase!r}) is empty: nothing to train in that phase")
            self.phase_params[phase] = params
            optimiser = torch.optim.Adam(params, lr=recipe.learning_rate(phase))
            self.optimizers[phase] = optimiser
            self.schedulers[phase] = torch.optim.lr_scheduler.StepLR(
                optimiser, step_size=recipe_config.scheduler_step_size, gamma=recipe_config.scheduler_gamma
            )
            self.scalers[phase] = torch.amp.GradScaler(device.type, enabled=self.amp_dtype == torch.float16)

    def _make_loader(self, dataset: Dataset, sampler: Any, batch_size: int, drop_last: bool) -> DataLoader:
        return DataLoader(
            dataset,
            batch_size=batch_size,
            sampler=sampler,
            shuffle=False,
            num_workers=self.config.num_workers,
            collate_fn=self.collate_fn,
            pin_memory=self.context.device.type == "cuda",
            drop_last=drop_last,
            worker_init_fn=seed_worker,
            generator=torch.Generator(),
        )

    # -- one step -----------------------------------------------------------------------------------

    def _train_step(self, batch: dict[str, Any], position: Position) -> dict[str, dict[str, torch.Tensor]]:
        """One iteration: every phase's forward, losses, finite check, backward and optimiser step."""
        recipe, device = self.recipe, self.context.device
        terms_per_phase: dict[str, dict[str, torch.Tensor]] = {}
        depth: dict[int, torch.Tensor] | None = None
        for phase in recipe.phases:
            optimiser, scaler, params = self.optimizers[phase], self.scalers[phase], self.phase_params[phase]
            recipe.train_phase(phase)
            recipe.zero_grad(set_to_none=True)  # also clears gradients another phase left on shared nets
            autocast = (
                torch.autocast(device.type, dtype=self.amp_dtype)
                if self.amp_dtype is not None
                else contextlib.nullcontext()
            )
            cause = ""
            try:
                with autocast, self.grad_monitor.watch(recipe, position.global_step + 1, self.context.is_main) as disps:
                    outputs = self.model(batch, phase)
                    terms = recipe.losses(batch, outputs, phase)
            except NonFiniteError as err:  # a non-finite network output met a geometry check: a NaN loss
                outputs, terms, cause = None, {"total": torch.tensor(float("nan"))}, str(err)
            if "total" not in terms:
                raise ValueError(f"recipe.losses(..., {phase!r}) returned no 'total' term (got {sorted(terms)})")
            if isinstance(outputs, dict) and isinstance(outputs.get("depth"), dict) and 0 in outputs["depth"]:
                depth = {s: d.detach() for s, d in outputs["depth"].items()}  # the training targets' depth per scale
            total = terms["total"]
            if total.numel() != 1:
                raise ValueError(f"recipe.losses(..., {phase!r})['total']: expected a scalar, got {tuple(total.shape)}")
            if not every_rank(bool(torch.isfinite(total).all()), self.context):
                self.guard.non_finite("network output" if cause else "loss", phase, position, terms, batch, cause=cause)
                continue
            terms = {**terms, **self.grad_monitor.measure_phase(recipe, phase, terms, disps)} if disps else terms
            scaler.scale(total).backward()
            if scaler.is_enabled():
                scaler.unscale_(optimiser)
            grad_norm = global_grad_norm(params)
            # The gradients are all-reduced by now, so every rank takes the same branch.
            if not scaler.is_enabled() and not torch.isfinite(grad_norm):
                where = f"; non-finite gradients: {non_finite_parameters(recipe, params)}"
                self.guard.non_finite("gradient norm", phase, position, terms, batch, where)
                continue
            if self.config.grad_clip is not None:
                torch.nn.utils.clip_grad_norm_(params, self.config.grad_clip)
            scaler.step(optimiser)  # skips the step itself when fp16 gradients overflowed
            scaler.update()
            terms_per_phase[phase] = {
                key: torch.as_tensor(value).detach().float().mean() for key, value in terms.items()
            }
            terms_per_phase[phase]["grad_norm"] = grad_norm.detach()
        if depth is not None and self.context.is_main:  # the collapse detector logs a collapse's start
            event = self.collapse_monitor.watch(position.global_step + 1, depth, batch.get("mask"))
            self.collapse_response.after_step(position.global_step + 1, event)  # on_collapse: warn, stop, rollback
            terms_per_phase["monitor"] = {k: torch.tensor(v) for k, v in self.collapse_monitor.last.items()}
        rates = {phase: float(scheduler.get_last_lr()[0]) for phase, scheduler in self.schedulers.items()}
        self.guard.end_step(position, rates, self.last_good, self.good_step)  # TrainingDiverged: N bad in a row
        return terms_per_phase

    # -- logging and validation -----------------------------------------------------------------------

    def _log_row(self, position: Position, interval: Interval) -> dict[str, float]:
        elapsed = time.perf_counter() - interval.start
        row: dict[str, Any] = {
            "step": position.global_step,
            "epoch": position.epoch,
            "step_in_epoch": position.step_in_epoch,
            **interval.means(),
        }
        for phase, scheduler in self.schedulers.items():
            row[f"lr/{phase}"] = scheduler.get_last_lr()[0]
        row["time_per_step"] = elapsed / max(interval.steps, 1)
        images = self.batch_size * self.context.world_size * interval.steps
        row["images_per_second"] = images / elapsed if elapsed > 0 else 0.0
        row["skipped_steps"] = position.skipped_steps
        self.csv_log.write(row)
        if self.tensorboard is not None:
            for key, value in row.items():
                if key not in ("step", "epoch", "step_in_epoch"):
                    self.tensorboard.add_scalar(f"train/{key}", value, position.global_step)
        return row

    def _validate(self, position: Position) -> dict[str, float] | None:
        """`validate` on the validation data (rank 0; the others wait at a barrier)."""
        metrics: dict[str, Any] | None = None
        # a val_loader exists only with a val_dataset, which __init__ accepts only with a validate function
        if self.context.is_main and self.val_loader is not None and self.validate is not None:
            try:
                metrics = dict(
                    self.validate(
                        self.recipe,
                        (prepare_batch(batch, self.context.device, augment=False) for batch in self.val_loader),
                        device=self.context.device,
                        min_depth=self.config.eval_min_depth,
                        max_depth=self.config.eval_max_depth,
                    )
                )
            except ValueError as err:
                logger.warning("validation after epoch %d failed: %s", position.epoch, err)
            if metrics is not None:
                logger.info(
                    "validation after epoch %d: %s",
                    position.epoch,
                    ", ".join(f"{k} {v:.4f}" for k, v in metrics.items() if isinstance(v, float)),
                )
                self.val_log.write({"step": position.global_step, "epoch": position.epoch, **metrics})
                if self.tensorboard is not None:
                    for key, value in metrics.items():
                        self.tensorboard.add_scalar(f"val/{key}", value, position.global_step)
        if self.context.distributed:
            dist.barrier()
        return metrics

    def _make_val_loader(self) -> DataLoader | None:
        if self.val_dataset is None or not self.context.is_main:
            return None
        if "depth_gt" not in self.val_dataset[0]:
            logger.warning("the validation data has no 'depth_gt': validation is off")
            return None
        return self._make_loader(self.val_dataset, None, self.batch_size, drop_last=False)

    # -- the loop -----------------------------------------------------------------------------------

    def fit(self, resume: str | os.PathLike | None = None) -> TrainResult:
        """Train until the epochs, `max_steps` or a stop signal; returns a :class:`TrainResult`.

        Args:
            resume: a checkpoint to continue from exactly (weights, optimisers, schedulers, scalers,
                RNG states and the position in the epoch), or ``"auto"`` for ``run_dir/checkpoints/latest.pt``
                when it exists (a fresh start otherwise).

        Raises:
            RuntimeError: a non-finite loss with ``on_nan="stop"`` (after saving a checkpoint), or
                `selfsup_depth.engine.faults.TrainingDiverged` (the last good checkpoint kept).
            OSError: `selfsup_depth.engine.run_lock.RunLockedError` (another process writes
                ``run_dir``: nothing is written), `selfsup_depth.atomic.DiskFullError` (nothing lost).
            ValueError: a checkpoint of another recipe, an unreadable checkpoint, bad settings.
            ImportError: ``tensorboard=True`` without the `tensorboard` package.
        """
        deterministic = (
            torch.are_deterministic_algorithms_enabled(),
            torch.is_deterministic_algorithms_warn_only_enabled(),
        )
        cudnn = (torch.backends.cudnn.deterministic, torch.backends.cudnn.benchmark)
        self.context = init_distributed(self.config.device, timeout_minutes=self.config.dist_timeout_minutes)
        self.tensorboard = None
        try:
            if self.config.deterministic:
                if self.context.device.type == "cuda":
                    os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")
                torch.use_deterministic_algorithms(True, warn_only=True)
                torch.backends.cudnn.deterministic, torch.backends.cudnn.benchmark = True, False
            lock = run_lock(self.run_dir, "train") if self.context.is_main else contextlib.nullcontext()
            with lock, StopRequest() as stop:  # one writer per run folder (engine.run_lock)
                return self._run(resume, stop)
        finally:
            if self.tensorboard is not None:
                self.tensorboard.close()
            torch.use_deterministic_algorithms(deterministic[0], warn_only=deterministic[1])
            torch.backends.cudnn.deterministic, torch.backends.cudnn.benchmark = cudnn
            shutdown(self.context)

    def _run(self, resume: str | os.PathLike | None, stop: StopRequest) -> TrainResult:
        config, recipe, context = self.config, self.recipe, self.context
        seed_everything(config.seed + context.rank)
        self.batch_size = config.batch_size or recipe.config.batch_size
        epochs = config.epochs or recipe.config.epochs
        self.amp_dtype = self._amp_dtype(context.device)
        recipe.to(context.device)
        self._build_optimisers(context.device)
        resume_path = self._resolve_resume(resume)
        if context.is_main:
            remove_stale_temporaries(self.run_dir / "checkpoints")
        self.last_checkpoint, self.last_good, self.good_step = None, None, None  # by this call; the last on disk
        position = self._load(resume_path) if resume_path is not None else Position()
        self.collapse_response.start(context)  # a resumed run's rollback factors; rollback needs one process
        self.skipped.add(getattr(self.train_dataset, "skipped_frames", None))  # left out when it was built
        self.model = wrap_for_ddp(self.recipe, self.phase_params, self.config.find_unused_parameters, context)

        sampler = ResumableSampler(
            self.train_dataset, num_replicas=context.world_size, rank=context.rank, shuffle=True, seed=config.seed
        )
        loader = self._make_loader(self.train_dataset, sampler, self.batch_size, config.drop_last)
        samples = sampler.num_samples
        steps_per_epoch = samples // self.batch_size if config.drop_last else math.ceil(samples / self.batch_size)
        if steps_per_epoch == 0:
            raise ValueError(
                f"train_dataset: {samples} samples per process make no full batch of {self.batch_size} "
                "(use a smaller batch_size or drop_last=False)"
            )
        self.val_loader = self._make_val_loader()
        planned = (
            epochs * steps_per_epoch if config.max_steps is None else min(epochs * steps_per_epoch, config.max_steps)
        )
        self.planned_steps = max(1, planned)  # what a recipe's schedules count from (`Recipe.set_progress`)
        if context.is_main:
            keep = position.global_step if resume_path is not None else None
            self.csv_log = CsvLog(self.run_dir / "log.csv", keep_until_step=keep)
            self.val_log = CsvLog(self.run_dir / "val.csv", keep_until_step=keep)
            if config.tensorboard:
                self.tensorboard = open_tensorboard(self.run_dir / "tensorboard")
            logger.info(
                "training %s: %d epochs of %d steps (batch %d x %d processes) on %s, run folder %s",
                recipe.name, epochs, steps_per_epoch, self.batch_size, context.world_size, context.device, self.run_dir,
            )  # fmt: skip

        self.last_terms: dict[str, dict[str, torch.Tensor]] = {}
        val_metrics: dict[str, float] | None = None
        stop_reason = "completed"
        if config.max_steps is not None and position.global_step >= config.max_steps:
            stop_reason = "max_steps"
        while stop_reason == "completed" and position.epoch < epochs:
            steps_before = position.global_step
            stop_reason = self._train_epoch(loader, sampler, position, steps_per_epoch, epochs, stop)
            if stop_reason != "completed":
                self._save(position)
                break
            with warnings.catch_warnings():
                if position.global_step == steps_before:
                    # a resumed epoch that had no batch left (the batch size or process count changed):
                    # its optimiser steps were taken before the checkpoint, so the schedule is right
                    warnings.filterwarnings("ignore", message=r"Detected call of `lr_scheduler\.step\(\)`")
                for scheduler in self.schedulers.values():
                    scheduler.step()
            position.epoch += 1
            position.step_in_epoch = 0
            val_metrics = self._validate(position) or val_metrics
            self._save(position)
            if config.max_steps is not None and position.global_step >= config.max_steps:
                stop_reason = "max_steps"
            elif any_rank(stop.requested, context):
                stop_reason = stop.signal_name or "SIGTERM"

        if context.is_main:
            logger.info("training stopped (%s) at step %d, epoch %d", stop_reason, position.global_step, position.epoch)
        return TrainResult(
            global_step=position.global_step,
            epochs=position.epoch,
            last_losses={phase: {k: float(v) for k, v in terms.items()} for phase, terms in self.last_terms.items()},
            interrupted=stop_reason.startswith("SIG"),
            stop_reason=stop_reason,
            skipped_steps=position.skipped_steps,
            val_metrics=val_metrics,
            checkpoint=self.last_checkpoint,
            run_dir=self.run_dir,
            total_steps=epochs * steps_per_epoch,
            collapse_events=list(self.collapse_monitor.events),
            skipped_frames=self.skipped.report() if context.is_main else [],
        )

    def _train_epoch(
        self,
        loader: DataLoader,
        sampler: ResumableSampler,
        position: Position,
        steps_per_epoch: int,
        epochs: int,
        stop: StopRequest,
    ) -> str:
        """The rest of the current epoch; returns ``"completed"``, ``"max_steps"`` or the signal name."""
        config, context = self.config, self.context
        sampler.set_epoch(position.epoch)
        sampler.set_start(position.step_in_epoch * self.batch_size)  # skip what a resumed epoch already saw
        loader.generator.manual_seed(epoch_seed(config.seed, position.epoch, context.rank))
        epochs_shown, total = progress_span(position, steps_per_epoch, epochs, config.max_steps)
        bar = tqdm(
            total=total,
            initial=position.step_in_epoch,
            desc=f"epoch {position.epoch + 1}/{epochs_shown}",
            disable=not (config.progress and context.is_main),
            dynamic_ncols=True,
        )
        interval = Interval()
        stop_reason = "completed"
        for batch in loader:
            batch = prepare_batch(batch, context.device, augment=True, non_blocking=True)
            self.skipped.add_batch(batch)  # frames a dataset with on_bad_frame="skip" skipped mid-run
            if hasattr(self.recipe, "set_progress"):  # schedules of loss weights (e.g. M-DASS' da_schedule)
                self.recipe.set_progress(position.global_step, self.planned_steps)
            terms = self._train_step(batch, position)
            self.last_terms = terms or self.last_terms
            position.step_in_epoch += 1
            position.global_step += 1
            interval.add(terms)
            bar.update(1)
            end_of_epoch = position.step_in_epoch >= steps_per_epoch
            signalled = any_rank(stop.requested, context)
            collapsed = any_rank(self.collapse_response.stop_requested, context)  # on_collapse="stop"
            at_limit = config.max_steps is not None and position.global_step >= config.max_steps
            on_schedule = position.global_step % config.log_every == 0 or end_of_epoch
            if context.is_main and (on_schedule or signalled or at_limit):
                row = self._log_row(position, interval)
                bar.set_postfix(progress_postfix(row, self.collapse_monitor, self.grad_monitor, config), refresh=False)
            if on_schedule:
                interval = Interval()
            if signalled:
                stop_reason = stop.signal_name or "SIGTERM"
                if context.is_main:
                    logger.warning("%s received: saving a checkpoint and stopping", stop_reason)
                break
            if end_of_epoch:
                break
            if at_limit or collapsed:
                stop_reason = "collapse" if collapsed else "max_steps"
                break
            if config.checkpoint_every and position.global_step % config.checkpoint_every == 0:
                self._save(position)
        bar.close()
        return stop_reason


def train(
    recipe: Recipe,
    train_dataset: Dataset,
    config: TrainerConfig | None = None,
    *,
    val_dataset: Dataset | None = None,
    validate: Validate | None = None,
    resume: str | os.PathLike | None = None,
    **settings: Any,
) -> TrainResult:
    """Train `recipe` in one call: ``Trainer(recipe, train_dataset, config, val_dataset=..., validate=...).fit()``.

    Args:
        recipe: the recipe to train.
        train_dataset: the training samples.
        config: engine settings; keyword `settings` (any `TrainerConfig` field) replace its values.
        val_dataset: optional validation samples with ground-truth depth.
        validate: the validation function, required with `val_dataset` (e.g. `evaluate_depth` of
            `selfsup_depth.evaluation`).
        resume: a checkpoint to continue from, or ``"auto"``.
        **settings: `TrainerConfig` fields, e.g. ``run_dir="runs/a", epochs=2, max_steps=100``.
    """
    config = dataclasses.replace(config or TrainerConfig(), **settings)
    return Trainer(recipe, train_dataset, config, val_dataset=val_dataset, validate=validate).fit(resume)
