"""Datasets by name, in the training sample format: what `selfsup-depth train --data NAME` builds.

The names are those of `selfsup_depth.data.registry` with a ``train`` builder:

- ``"synthetic"``: the built-in synthetic lumen, rendered on demand. No download and no root is
  needed. Each split uses its own scene seeds, so validation and test frames are never trained on.
- ``"scared"``: a SCARED folder in the AF-SfMLearner layout, with split files
  ``ROOT/splits/{split}_files.txt``.

`create_dataset` also sets what every training dataset shares: the sample form (``output``:
float pyramids, or the uint8 frames that `selfsup_depth.engine.batch.prepare_batch` turns into
pyramids on the training device), the published augmentation (on by default for the training
split, never on validation or test; :mod:`selfsup_depth.data.augmentation`), and a frame cache
(``cache_dir``, :mod:`selfsup_depth.data.cache`).
"""

from __future__ import annotations

import dataclasses
import logging
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F

from selfsup_depth.data.augmentation import AugmentConfig, augment_config, draw_augmentation
from selfsup_depth.data.base import FrameSequenceDataset
from selfsup_depth.data.registry import DatasetNames, get_dataset_spec
from selfsup_depth.data.samples import OUTPUTS, intrinsics_entry
from selfsup_depth.data.synthetic import SyntheticLumenDataset
from selfsup_depth.geometry import intrinsics_for_scale, pixel_to_normalized_intrinsics

__all__ = ["DATASETS", "TRAIN_SPLITS", "SyntheticTrainingDataset", "create_dataset"]

DATASETS = DatasetNames("train")
"""The names `create_dataset` accepts: a live view of the registry (compares equal to a tuple)."""

TRAIN_SPLITS = ("train", "val", "test")

CREATE_OUTPUTS = (*OUTPUTS, "auto")
"""`create_dataset`'s ``output`` choices: the loaders' forms, and ``"auto"`` (uint8 where the dataset can)."""

logger = logging.getLogger(__name__)


def _pyramid(image: torch.Tensor, num_scales: int) -> dict[int, torch.Tensor]:
    levels = {0: image}
    for s in range(1, num_scales):
        levels[s] = F.interpolate(levels[s - 1][None], scale_factor=0.5, mode="area")[0]
    return levels


class SyntheticTrainingDataset(torch.utils.data.Dataset):
    """The synthetic lumen in the loaders' sample format (``sample["color"][frame_id][scale]``, ...).

    Args:
        num_sequences: number of rendered sequences.
        num_frames: frames per sequence (each sample is a triplet t-1, t, t+1).
        size: `(height, width)`, multiples of 32 for the networks.
        seed: scene seed of the first sequence.
        num_scales: pyramid levels.
        cache: keep rendered frames in memory (rendering dominates the cost of a sample).
        output: ``"pyramid"`` (float pyramids) or ``"uint8"`` (the frames rounded to uint8, as
            ``selfsup-depth render`` writes them, for `selfsup_depth.engine.batch.prepare_batch`).
        augment: the augmentation to draw per sample (see `FrameSequenceDataset`); off by default.

    Examples:
        >>> ds = SyntheticTrainingDataset(1, 3, (32, 32), num_scales=2)
        >>> sample = ds[0]
        >>> sample["color"][-1][1].shape, sample["K"][1][0, 0].item() == sample["K"][0][0, 0].item() / 2
        (torch.Size([3, 16, 16]), True)
    """

    def __init__(
        self,
        num_sequences: int,
        num_frames: int,
        size: tuple[int, int],
        *,
        seed: int = 0,
        num_scales: int = 4,
        cache: bool = True,
        output: str = "pyramid",
        augment: bool | AugmentConfig | dict[str, Any] | None = None,
    ) -> None:
        self.frames = SyntheticLumenDataset(num_sequences, num_frames, size, seed=seed, cache=cache)
        self.num_scales = num_scales
        self.size = size
        self.output = "pyramid"
        self.augment: AugmentConfig | None = None
        self.configure(output=output, augment=augment)

    def configure(self, *, output: str | None = None, augment: Any = False) -> None:
        """Set the sample form and the augmentation (see the class arguments); None keeps `output`."""
        if output is not None:
            if output not in OUTPUTS:
                raise ValueError(f"output: expected one of {OUTPUTS}, got {output!r}")
            self.output = output
        self.augment = augment_config(augment, default=False)

    def __len__(self) -> int:
        return len(self.frames)

    def __getitem__(self, index: int) -> dict[str, Any]:
        raw: dict[str, Any] = self.frames[index]  # tensors, with ints under "sequence" and "frame"
        height, width = self.size
        keys = ((0, "color"), (-1, "color_prev"), (1, "color_next"))
        if self.output == "pyramid":
            color = {f: _pyramid(raw[key], self.num_scales) for f, key in keys}
            images: dict[str, Any] = {"color": color, "color_aug": color}
        else:
            images = {"color_uint8": {f: (raw[key].clamp(0, 1) * 255).round().to(torch.uint8) for f, key in keys}}
        K_norm = pixel_to_normalized_intrinsics(raw["K"].float(), height, width)
        K_levels = torch.stack([intrinsics_for_scale(K_norm, height, width, s) for s in range(self.num_scales)])
        draws = draw_augmentation(self.augment, index)
        return {
            **images,
            **({} if draws is None else {"augment": draws}),
            "K": intrinsics_entry(K_levels, self.output),
            "K_norm": K_norm,
            "depth_gt": raw["depth"].float(),
            "T_src_from_tgt": {-1: raw["T_prev_from_tgt"], 1: raw["T_next_from_tgt"]},
            "sequence": str(raw["sequence"]),
            "frame_index": int(raw["frame"]),
        }


def create_dataset(
    name: str,
    *,
    root: str | Path | None = None,
    split: str = "train",
    config: Any = None,
    output: str = "pyramid",
    augment: bool | AugmentConfig | dict[str, Any] | None = None,
    cache_dir: str | Path | None = None,
    options: dict[str, Any] | None = None,
):
    """Build the training samples of dataset `name` for `split` at the resolution of a recipe `config`.

    The name is looked up in `selfsup_depth.data.registry` (the specs with a ``train`` builder).

    Args:
        name: one of `DATASETS`.
        root: data folder (required for real datasets; unused for ``"synthetic"``).
        split: ``"train"``, ``"val"`` or ``"test"``.
        config: a recipe config (its ``height``, ``width``, ``scales``, ``frame_ids`` and
            ``use_stereo``), or None for 256x320.
            Synthetic data also reads ``synthetic_sequences`` and ``synthetic_frames`` when present.
        output: ``"pyramid"`` (float pyramids, usable as they are), ``"uint8"`` (uint8 frames for
            the training engine, which builds the pyramids on its device: a quarter of the bytes
            per level to decode, collate and move), or ``"auto"`` (``"uint8"`` where the dataset can
            give it, the frame datasets and the synthetic lumen; pyramids from any other builder:
            what ``selfsup-depth train`` asks for).
        augment: the published augmentation (:class:`~selfsup_depth.data.augmentation.AugmentConfig`,
            a mapping of its fields such as ``{"horizontal_flip": False}``, or a bool). None: on for
            ``"train"``, off for ``"val"`` and ``"test"``, where it can never be turned on.
        cache_dir: a frame cache of this data at this size (``selfsup-depth cache``); real datasets only.
        options: dataset options handed to the builder with the config values, e.g.
            ``{"pose_reading": "inverted"}`` for SCARED (`selfsup_depth.data.SCAREDDataset`).

    Raises:
        ValueError: an unknown name or split, augmentation asked for on ``"val"`` / ``"test"``, a
            cache for data without files, ``use_stereo`` for data without a second camera, or a
            builder whose dataset cannot take these options.
        FileNotFoundError: a real dataset's root or split file is missing, or no cache at `cache_dir`.
        selfsup_depth.data.cache.StaleCacheError: `cache_dir` does not match the data (says why).
    """
    spec = get_dataset_spec(name, kind="train", what="data")
    if split not in TRAIN_SPLITS:
        raise ValueError(f"split: expected one of {TRAIN_SPLITS}, got {split!r}")
    if output not in CREATE_OUTPUTS:
        raise ValueError(f"output: expected one of {CREATE_OUTPUTS}, got {output!r}")
    augmentation = augment_config(augment, default=split == "train")
    if augmentation is not None and split != "train":
        raise ValueError(f"augment: the training augmentation is for the 'train' split only, not {split!r}")
    is_instance = dataclasses.is_dataclass(config) and not isinstance(config, type)  # a config class is no config
    values = dataclasses.asdict(config) if is_instance else dict(config or {})
    values.update(options or {})
    if root is None and spec.needs_root:
        raise FileNotFoundError(f"data_root: the {name!r} dataset needs --data-root")
    dataset = spec.builder("train")(root=None if root is None else Path(root), split=split, config=values)
    if values.get("use_stereo") and split == "train" and not getattr(dataset, "stereo", False):
        raise ValueError(
            f"use_stereo: the {name!r} data gives no stereo frames ({type(dataset).__name__}); stereo "
            "training reads a SCARED-layout folder with right frames (image_03) and each keyframe's "
            "endoscope_calibration.yaml (--data scared; selfsup-depth render --stereo writes one)"
        )
    if cache_dir is not None and not isinstance(dataset, FrameSequenceDataset):
        raise ValueError(
            f"cache_dir: the {name!r} dataset does not read frame files ({type(dataset).__name__}); "
            "a frame cache is for data on disk (e.g. the synthetic lumen written by selfsup-depth "
            "render, read with --data scared)"
        )
    if isinstance(dataset, (FrameSequenceDataset, SyntheticTrainingDataset)):
        dataset.configure(output="uint8" if output == "auto" else output, augment=augmentation)
    elif output not in ("pyramid", "auto") or augment not in (None, False):
        raise ValueError(
            f"output, augment: the {name!r} builder returned a {type(dataset).__name__}, which has no "
            "sample options; use output='pyramid', augment=False"
        )
    elif augmentation is not None:
        logger.warning(
            "the %r builder returned a %s, which draws no augmentation: its training samples are not augmented",
            name,
            type(dataset).__name__,
        )
    if cache_dir is not None:
        dataset.use_frame_cache(cache_dir)
    return dataset
