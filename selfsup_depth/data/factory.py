"""Datasets by name, in the training sample format: what `selfsup-depth train --data NAME` builds.

- ``"synthetic"``: the built-in synthetic lumen, rendered on demand. No download and no root is
  needed. Each split uses its own scene seeds, so validation and test frames are never trained on.
- ``"scared"``: a SCARED folder in the AF-SfMLearner layout, with split files
  ``ROOT/splits/{split}_files.txt``.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F

from selfsup_depth.data.scared import SCAREDDataset
from selfsup_depth.data.synthetic import SyntheticLumenDataset
from selfsup_depth.geometry import intrinsics_for_scale, pixel_to_normalized_intrinsics

__all__ = ["DATASETS", "SyntheticTrainingDataset", "create_dataset"]

DATASETS = ("synthetic", "scared")
_SPLIT_SEEDS = {"train": 0, "val": 1000, "test": 2000}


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
    ) -> None:
        self.frames = SyntheticLumenDataset(num_sequences, num_frames, size, seed=seed, cache=cache)
        self.num_scales = num_scales
        self.size = size

    def __len__(self) -> int:
        return len(self.frames)

    def __getitem__(self, index: int) -> dict[str, Any]:
        raw = self.frames[index]
        height, width = self.size
        color = {
            f: _pyramid(raw[key], self.num_scales)
            for f, key in ((0, "color"), (-1, "color_prev"), (1, "color_next"))
        }
        K_norm = pixel_to_normalized_intrinsics(raw["K"].float(), height, width)
        K = {s: intrinsics_for_scale(K_norm, height, width, s) for s in range(self.num_scales)}
        return {
            "color": color,
            "color_aug": color,
            "K": K,
            "K_norm": K_norm,
            "depth_gt": raw["depth"].float(),
            "T_src_from_tgt": {-1: raw["T_prev_from_tgt"], 1: raw["T_next_from_tgt"]},
            "sequence": str(raw["sequence"]),
            "frame_index": int(raw["frame"]),
        }


def create_dataset(name: str, *, root: str | Path | None = None, split: str = "train", config: Any = None):
    """Build dataset `name` for `split` at the resolution of a recipe `config`.

    Args:
        name: one of `DATASETS`.
        root: data folder (required for real datasets; unused for ``"synthetic"``).
        split: ``"train"``, ``"val"`` or ``"test"``.
        config: a recipe config (its ``height``, ``width`` and ``scales``), or None for 256x320.
            Synthetic data also reads ``synthetic_sequences`` and ``synthetic_frames`` when present.

    Raises:
        ValueError: an unknown name or split.
        FileNotFoundError: a real dataset's root or split file is missing.
    """
    if name not in DATASETS:
        raise ValueError(f"data: expected one of {DATASETS}, got {name!r}")
    if split not in _SPLIT_SEEDS:
        raise ValueError(f"split: expected one of {tuple(_SPLIT_SEEDS)}, got {split!r}")
    values = dataclasses.asdict(config) if dataclasses.is_dataclass(config) else dict(config or {})
    height, width = values.get("height", 256), values.get("width", 320)
    num_scales = max(values.get("scales", (0, 1, 2, 3))) + 1
    if name == "synthetic":
        sequences = values.get("synthetic_sequences", 4 if split == "train" else 1)
        frames = values.get("synthetic_frames", 24)
        return SyntheticTrainingDataset(
            sequences, frames, (height, width), seed=_SPLIT_SEEDS[split], num_scales=num_scales
        )
    if root is None:
        raise FileNotFoundError(f"data_root: the {name!r} dataset needs --data-root")
    root = Path(root)
    split_file = root / "splits" / f"{split}_files.txt"
    if not root.is_dir():
        raise FileNotFoundError(f"data_root: {str(root)!r} is not a folder")
    if not split_file.is_file():
        raise FileNotFoundError(f"data_root: expected the split file {str(split_file)!r}")
    return SCAREDDataset(
        root, split_file, height=height, width=width, num_scales=num_scales, load_depth=split != "train"
    )
