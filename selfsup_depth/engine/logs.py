"""Run-folder logs of the engine: CSV files that survive a resume, and optional TensorBoard.

:class:`CsvLog` appends one row per call and flushes it, so a crash loses nothing written; a full
disk raises `selfsup_depth.atomic.DiskFullError` and leaves no partial row. The
header is written once; a row with a new column rewrites the file with the wider header (rare: a
loss term that appears late). On resume, rows past the checkpoint's step are dropped, so that the
log of an interrupted and resumed run reads like the log of an uninterrupted one.
"""

from __future__ import annotations

import csv
import io
import logging
import math
import os
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import torch

from selfsup_depth.atomic import atomic_write_text, disk_full_errors
from selfsup_depth.engine.settings import Position

__all__ = ["CsvLog", "Interval", "open_tensorboard", "progress_span"]

logger = logging.getLogger(__name__)


class CsvLog:
    """An append-only CSV file of dict rows.

    Args:
        path: the CSV file.
        keep_until_step: `None` starts a new file (an old one is replaced); an int keeps the existing
            rows whose ``step`` column is at most that (resume), and appends after them.

    Examples:
        >>> import tempfile
        >>> path = Path(tempfile.mkdtemp()) / "log.csv"
        >>> log = CsvLog(path)
        >>> log.write({"step": 1, "loss": 0.5})
        >>> log.write({"step": 2, "loss": 0.25, "lr": 1e-4})
        >>> path.read_text().splitlines()
        ['step,loss,lr', '1,0.5,', '2,0.25,0.0001']
        >>> CsvLog(path, keep_until_step=1).rows()
        [{'step': '1', 'loss': '0.5', 'lr': ''}]
    """

    def __init__(self, path: str | os.PathLike, *, keep_until_step: int | None = None) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.columns: list[str] = []
        if keep_until_step is None or not self.path.is_file():
            self.path.unlink(missing_ok=True)
            return
        rows = self.rows()
        kept = [row for row in rows if _step_of(row) <= keep_until_step]
        with self.path.open(newline="") as handle:
            self.columns = list(csv.DictReader(handle).fieldnames or [])
        if len(kept) != len(rows):
            logger.info("%s: dropped %d rows logged after step %d", self.path, len(rows) - len(kept), keep_until_step)
            self._rewrite(kept)

    def rows(self) -> list[dict[str, str]]:
        """Every row in the file, as strings."""
        if not self.path.is_file():
            return []
        with self.path.open(newline="") as handle:
            return list(csv.DictReader(handle))

    def _rewrite(self, rows: Sequence[Mapping[str, Any]]) -> None:
        text = io.StringIO(newline="")
        writer = csv.DictWriter(text, fieldnames=self.columns, restval="")
        writer.writeheader()
        writer.writerows(rows)
        atomic_write_text(self.path, text.getvalue())

    def write(self, row: Mapping[str, Any]) -> None:
        """Append `row`; columns it lacks stay empty.

        Raises:
            selfsup_depth.atomic.DiskFullError: the disk is full; the file is left as it was
                (no partial row).
        """
        new = [key for key in row if key not in self.columns]
        columns = list(self.columns)
        try:
            if new:
                old_rows = self.rows() if self.columns else []
                self.columns.extend(new)
                self._rewrite(old_rows)
            line = io.StringIO(newline="")
            csv.DictWriter(line, fieldnames=self.columns, restval="").writerow(dict(row))
            with disk_full_errors(self.path):
                self._append(line.getvalue())
        except BaseException:
            self.columns = columns
            raise

    def _append(self, text: str) -> None:
        data = text.encode("utf-8")
        with self.path.open("ab") as handle:
            size = handle.tell()
            try:
                handle.write(data)
                handle.flush()
            except OSError:
                handle.truncate(size)  # no partial row: a resume reads every row back
                raise


def _step_of(row: Mapping[str, str]) -> float:
    try:
        return float(row.get("step", "") or "nan")
    except ValueError:
        return float("nan")


def open_tensorboard(log_dir: str | os.PathLike) -> Any:
    """A `torch.utils.tensorboard.SummaryWriter` on `log_dir`, imported only now.

    Raises:
        ImportError: the `tensorboard` package is not installed (the message says how to get it).
    """
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError as err:
        raise ImportError(
            "tensorboard=True needs the 'tensorboard' package, which is not installed: "
            "pip install tensorboard (or train with tensorboard=False; log.csv is always written)"
        ) from err
    return SummaryWriter(log_dir=str(log_dir))


def progress_span(position: Position, steps_per_epoch: int, epochs: int, max_steps: int | None) -> tuple[int, int]:
    """What the progress bar of the current epoch shows: the number of epochs the run will train
    and the steps of this epoch it will take, both cut short where `max_steps` ends the run first
    (a 150-step run of 22-step epochs shows ``epoch 1/7`` and a last bar of 18 steps, not
    ``epoch 1/20``)."""
    if max_steps is None:
        return epochs, steps_per_epoch
    left = max(0, max_steps - position.global_step)  # steps still to run in the whole job
    # from where the run stands, not max_steps / steps_per_epoch: a resumed run may have changed
    # its batch size or process count, and so its steps per epoch
    epochs_shown = min(epochs, position.epoch + max(1, math.ceil((position.step_in_epoch + left) / steps_per_epoch)))
    return epochs_shown, min(steps_per_epoch, position.step_in_epoch + left)


class Interval:
    """The logged terms summed since the last log row (tensors: one device sync per row), and the time taken."""

    def __init__(self) -> None:
        self.sums: dict[str, torch.Tensor] = {}
        self.counts: dict[str, int] = {}
        self.steps = 0
        self.start = time.perf_counter()

    def add(self, terms: dict[str, dict[str, torch.Tensor]]) -> None:
        self.steps += 1
        for phase, values in terms.items():
            for key, value in values.items():
                name = f"{phase}/{key}"
                self.sums[name] = self.sums[name] + value if name in self.sums else value
                self.counts[name] = self.counts.get(name, 0) + 1

    def means(self) -> dict[str, float]:
        return {name: float(total) / self.counts[name] for name, total in self.sums.items()}


def progress_postfix(row: Mapping[str, float], collapse: Any, gradients: Any, config: Any) -> dict[str, str]:
    """The progress bar's fields: each phase's total, a collapse's kind, and (with
    ``config.grad_monitor_in_progress``) the loss term whose gradient leads (`engine.gradients`)."""
    postfix = {k: f"{v:.4g}" for k, v in row.items() if k.endswith("/total")}
    if collapse.collapsed:
        postfix["collapse"] = collapse.events[-1].kind
    lead = gradients.leading_term(gradients.last) if config.grad_monitor_in_progress else None
    return {**postfix, **({"lead": lead} if lead else {})}
