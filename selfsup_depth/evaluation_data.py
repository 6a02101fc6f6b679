"""The datasets ``selfsup-depth evaluate`` and ``evaluate-pose`` read, by name, at a recipe's resolution.

Depth evaluation reads single frames (``frame_ids=(0,)``, one pyramid level) with ground truth;
pose evaluation reads pairs (``frame_ids=(0, -1)``) with the ground-truth ``T_src_from_tgt[-1]``,
which maps points of frame ``t`` into frame ``t - 1``.

Splits: ``split`` is a split file, or a name looked up as ``ROOT/splits/{split}_files.txt`` and then
``ROOT/splits/test_files_{split}.txt`` (so ``--split sequence1`` finds AF-SfMLearner's pose split).
SERV-CT, Hamlyn, C3VD and the SfM clip are test sets: without a split file every frame found is used.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

from selfsup_depth.data import (
    C3VDDataset,
    HamlynDataset,
    SCAREDDataset,
    SERVCTDataset,
    SfMClipDataset,
    create_dataset,
)

__all__ = ["DEPTH_EVAL_DATASETS", "POSE_EVAL_DATASETS", "depth_eval_dataset", "pose_eval_dataset", "resolve_split"]

logger = logging.getLogger(__name__)

DEPTH_EVAL_DATASETS = ("scared", "synthetic", "servct", "hamlyn", "c3vd")
"""Names ``selfsup-depth evaluate --data`` accepts."""

POSE_EVAL_DATASETS = ("scared", "synthetic", "sfm_clip", "c3vd")
"""Names ``selfsup-depth evaluate-pose --data`` accepts."""

_DISCOVERING = ("servct", "hamlyn", "c3vd", "sfm_clip")


def _size(config: Any) -> tuple[int, int]:
    height = getattr(config, "height", None) if not isinstance(config, dict) else config.get("height")
    width = getattr(config, "width", None) if not isinstance(config, dict) else config.get("width")
    return int(height or 256), int(width or 320)


def resolve_split(name: str, root: str | Path, split: str) -> Path | None:
    """The split file of `split` under `root`, or None where the dataset lists its own frames.

    Raises:
        FileNotFoundError: `root` is not a folder, or SCARED has no such split file (naming both
            places looked at).
    """
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"--data-root: {str(root)!r} is not a folder")
    as_path = Path(split)
    if as_path.suffix == ".txt" or as_path.is_file():
        if not as_path.is_file():
            raise FileNotFoundError(f"--split: split file {str(as_path)!r} does not exist")
        return as_path
    candidates = [root / "splits" / f"{split}_files.txt", root / "splits" / f"test_files_{split}.txt"]
    for candidate in candidates:
        if candidate.is_file():
            return candidate
    if name in _DISCOVERING:
        logger.info("%s: no split file %s; using every frame under %s", name, candidates[0], root)
        return None
    raise FileNotFoundError(
        f"--split: expected the split file {str(candidates[0])!r} (or {str(candidates[1])!r}), found neither"
    )


def _check(name: str, allowed: tuple[str, ...], root: str | Path | None) -> None:
    if name not in allowed:
        raise ValueError(f"--data: expected one of {', '.join(allowed)}, got {name!r}")
    if name not in ("synthetic", "sfm_clip") and root is None:
        raise FileNotFoundError(f"--data-root: the {name!r} dataset needs its folder")


def _synthetic(split: str, height: int, width: int, frames: int | None, sequences: int | None):
    """The synthetic split at one scale; `frames` / `sequences` of None keep the factory's defaults."""
    values: dict[str, Any] = {"height": height, "width": width, "scales": (0,)}
    if frames is not None:
        values["synthetic_frames"] = frames
    if sequences is not None:
        values["synthetic_sequences"] = sequences
    return create_dataset("synthetic", split=split, config=values)


def depth_eval_dataset(
    name: str,
    *,
    root: str | Path | None,
    split: str = "test",
    config: Any = None,
    crop: tuple[int, int, int, int] | str | None = None,
    servct_mask: str = "noc",
    synthetic_frames: int | None = None,
    synthetic_sequences: int | None = None,
):
    """Single frames with ground-truth depth (mm) for the depth protocol.

    Args:
        name: one of :data:`DEPTH_EVAL_DATASETS`.
        root: the data folder (unused for ``"synthetic"``).
        split: a split name or file (see the module docstring).
        config: a recipe config (its ``height`` and ``width`` are the network's input size).
        crop: box `(x0, y0, x1, y1)` of the stored frames to evaluate (C3VD: EndoDAC's box), or
            ``"endodac"`` for Hamlyn (see :class:`~selfsup_depth.data.endoscopy.HamlynDataset`).
        servct_mask: ``"noc"`` (leave out every occlusion class) or ``"all"``.
        synthetic_frames: frames per synthetic sequence (default 24).
        synthetic_sequences: synthetic test sequences (default 1).

    Raises:
        ValueError: an unknown name.
        FileNotFoundError: a missing root or split file.
    """
    _check(name, DEPTH_EVAL_DATASETS, root)
    height, width = _size(config)
    if name == "synthetic":
        return _synthetic(split, height, width, synthetic_frames, synthetic_sequences)
    split_file = resolve_split(name, root, split)
    common: dict[str, Any] = {"height": height, "width": width, "num_scales": 1, "frame_ids": (0,), "crop": crop}
    if name == "scared":
        return SCAREDDataset(root, split_file, load_depth=True, **common)
    if name == "servct":
        return SERVCTDataset(root, split_file, mask_mode=servct_mask, **common)
    if name == "hamlyn":
        return HamlynDataset(root, split_file, **common)
    return C3VDDataset(root, split_file, **common)


def pose_eval_dataset(
    name: str,
    *,
    root: str | Path | None,
    split: str = "test",
    config: Any = None,
    synthetic_frames: int | None = None,
    synthetic_sequences: int | None = None,
):
    """Frame pairs `(t - 1, t)` with the ground-truth ``T_src_from_tgt[-1]`` for the pose protocol.

    Args:
        name: one of :data:`POSE_EVAL_DATASETS` (``"sfm_clip"`` without a root finds the project's clip).
        root: the data folder.
        split: a split name or file; SCARED's pose splits are ``sequence1`` and ``sequence2``.
        config: a recipe config (``height``, ``width``).
        synthetic_frames: frames per synthetic sequence (default 24).
        synthetic_sequences: synthetic test sequences (default 1).
    """
    _check(name, POSE_EVAL_DATASETS, root)
    height, width = _size(config)
    if name == "synthetic":
        return _synthetic(split, height, width, synthetic_frames, synthetic_sequences)
    common: dict[str, Any] = {"height": height, "width": width, "num_scales": 1, "frame_ids": (0, -1)}
    if name == "sfm_clip":
        split_file = None if root is None else resolve_split(name, root, split)
        return SfMClipDataset(root, split_file, load_depth=False, **common)
    split_file = resolve_split(name, root, split)
    if name == "scared":
        return SCAREDDataset(root, split_file, load_pose=True, load_depth=False, **common)
    return C3VDDataset(root, split_file, load_pose=True, load_depth=False, **common)
