"""The library's datasets in the registry (`selfsup_depth.data.registry`): one `register_dataset` call each.

- ``synthetic``: the built-in lumen, rendered on demand (train, depth and pose evaluation; no root).
- ``scared``: SCARED in the AF-SfMLearner layout (train with ``ROOT/splits/{split}_files.txt``,
  depth evaluation, pose evaluation on ``sequence1`` / ``sequence2``).
- ``servct``, ``hamlyn``: depth test sets. ``c3vd``: depth and pose test set.
- ``sfm_clip``: a short sinus endoscopy clip with SfM poses (pose evaluation, and depth evaluation on
  its sparse SfM points; no root needed when the clip is found through ``find_sfm_clip``); training
  on its first frames (`selfsup_depth.data.sfm_clip_training`).
- ``frames``: your own folder of consecutive frames or video file, training only
  (`selfsup_depth.data.frames`).

The depth-protocol numbers per dataset are the caps and crops that the papers evaluating on each
dataset use (their source is in each protocol's ``source``). The loaders are imported when a
builder runs, so importing the registry does not import every loader.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from selfsup_depth.data.registry import DatasetSpec, EvalProtocol, register_dataset, resolve_split

__all__: list[str] = []

SPLIT_SEEDS = {"train": 0, "val": 1000, "test": 2000}
"""Scene seed of the first synthetic sequence of each split: the splits never share a scene."""


def _common(size: tuple[int, int], frame_ids: tuple[int, ...]) -> dict[str, Any]:
    return {"height": size[0], "width": size[1], "num_scales": 1, "frame_ids": frame_ids}


# -- synthetic ------------------------------------------------------------------------------------------


def _synthetic_train(*, root: Path | None, split: str, config: dict[str, Any]):
    from selfsup_depth.data.factory import SyntheticTrainingDataset

    if split not in SPLIT_SEEDS:
        raise ValueError(f"split: expected one of {tuple(SPLIT_SEEDS)}, got {split!r}")
    height, width = config.get("height", 256), config.get("width", 320)
    num_scales = max(config.get("scales", (0, 1, 2, 3))) + 1
    sequences = config.get("synthetic_sequences", 4 if split == "train" else 1)
    frames = config.get("synthetic_frames", 24)
    return SyntheticTrainingDataset(sequences, frames, (height, width), seed=SPLIT_SEEDS[split], num_scales=num_scales)


def _synthetic_eval(*, root: Path | None, split: str, size: tuple[int, int], options: dict[str, Any], **_: Any):
    """The synthetic split at one scale; ``synthetic_frames`` / ``synthetic_sequences`` of None keep the defaults."""
    values: dict[str, Any] = {"height": size[0], "width": size[1], "scales": (0,)}
    for key in ("synthetic_frames", "synthetic_sequences"):
        if options.get(key) is not None:
            values[key] = options[key]
    return _synthetic_train(root=root, split=split, config=values)


register_dataset(
    DatasetSpec(
        "synthetic",
        train=_synthetic_train,
        depth_eval=_synthetic_eval,
        pose_eval=_synthetic_eval,
        protocol=EvalProtocol(1e-3, 150.0, source="the SCARED protocol, on the built-in lumen (mm)"),
        needs_root=False,
        reads_root=False,
        description="the built-in synthetic lumen (no download)",
    )
)


# -- SCARED -----------------------------------------------------------------------------------------------


def _scared_train(*, root: Path, split: str, config: dict[str, Any]):
    from selfsup_depth.data.scared import SCAREDDataset

    split_file = root / "splits" / f"{split}_files.txt"
    if not root.is_dir():
        raise FileNotFoundError(f"data_root: {str(root)!r} is not a folder")
    if not split_file.is_file():
        raise FileNotFoundError(f"data_root: expected the split file {str(split_file)!r}")
    num_scales = max(config.get("scales", (0, 1, 2, 3))) + 1
    return SCAREDDataset(
        root,
        split_file,
        height=config.get("height", 256),
        width=config.get("width", 320),
        num_scales=num_scales,
        frame_ids=tuple(config.get("frame_ids", (0, -1, 1))),
        # a stereo recipe's "s" frame and stereo_T, for training (validation scores depth alone)
        stereo=bool(config.get("use_stereo", False)) and split == "train",
        load_depth=split != "train",
        pose_reading=config.get("pose_reading") or "auto",
        on_error="skip" if config.get("on_bad_frame") == "skip" else "raise",  # --on-bad-frame
    )


def _scared_depth(*, root: Path, split: str, size: tuple[int, int], crop: Any, options: dict[str, Any]):
    from selfsup_depth.data.scared import SCAREDDataset

    return SCAREDDataset(root, resolve_split("scared", root, split), load_depth=True, crop=crop, **_common(size, (0,)))


def _scared_pose(*, root: Path, split: str, size: tuple[int, int], options: dict[str, Any]):
    from selfsup_depth.data.scared import SCAREDDataset

    data = SCAREDDataset(
        root,
        resolve_split("scared", root, split),
        load_pose=True,
        load_depth=False,
        pose_reading=options.get("pose_reading") or "auto",
        **_common(size, (0, -1)),
    )
    for folder in sorted({line.folder for line in data.lines}):  # checked here once, not in every loader worker
        data.pose_reading_of(folder)
    return data


register_dataset(
    DatasetSpec(
        "scared",
        train=_scared_train,
        depth_eval=_scared_depth,
        pose_eval=_scared_pose,
        protocol=EvalProtocol(1e-3, 150.0, source="AF-SfMLearner evaluate_depth.py: 1e-3 < gt < 150 mm"),
        description="SCARED in the AF-SfMLearner layout",
    )
)


# -- test sets --------------------------------------------------------------------------------------------


def _servct_depth(*, root: Path, split: str, size: tuple[int, int], crop: Any, options: dict[str, Any]):
    from selfsup_depth.data import SERVCTDataset

    return SERVCTDataset(
        root,
        resolve_split("servct", root, split),
        mask_mode=options.get("servct_mask") or "noc",
        crop=crop,
        **_common(size, (0,)),
    )


def _hamlyn_depth(*, root: Path, split: str, size: tuple[int, int], crop: Any, options: dict[str, Any]):
    from selfsup_depth.data import HamlynDataset

    return HamlynDataset(root, resolve_split("hamlyn", root, split), crop=crop, **_common(size, (0,)))


def _c3vd_depth(*, root: Path, split: str, size: tuple[int, int], crop: Any, options: dict[str, Any]):
    from selfsup_depth.data import C3VDDataset

    return C3VDDataset(root, resolve_split("c3vd", root, split), crop=crop, **_common(size, (0,)))


def _c3vd_pose(*, root: Path, split: str, size: tuple[int, int], options: dict[str, Any]):
    from selfsup_depth.data import C3VDDataset

    return C3VDDataset(
        root, resolve_split("c3vd", root, split), load_pose=True, load_depth=False, **_common(size, (0, -1))
    )


def _sfm_clip_pose(*, root: Path | None, split: str, size: tuple[int, int], options: dict[str, Any]):
    """Consecutive pairs of the `split` frames (``sfm_clip_split``: the held-out frames by default)."""
    from selfsup_depth.data import SfMClipDataset
    from selfsup_depth.data.sfm_clip_training import sfm_clip_split

    return SfMClipDataset(root, sfm_clip_split(root, split), load_depth=False, **_common(size, (0, -1)))


def _sfm_clip_depth(*, root: Path | None, split: str, size: tuple[int, int], crop: Any, options: dict[str, Any]):
    """Sparse SfM depth of the `split` frames (``sfm_clip_split``: the held-out frames by default) at the
    stored frame size (each point at its own pixel), points outside the mask dropped."""
    from selfsup_depth.data import SfMClipDataset
    from selfsup_depth.data.sfm_clip_training import sfm_clip_split

    return SfMClipDataset(
        root,
        sfm_clip_split(root, split),
        load_depth=True,
        load_pose=False,
        depth_resolution="stored",
        crop=crop,
        **_common(size, (0,)),
    )


def _sfm_clip_train(*, root: Path | None, split: str, config: dict[str, Any]):
    """The clip's first frames (the last 7 held out for val / test), neighbours 3 frames apart, with ``mask``."""
    from selfsup_depth.data.sfm_clip_training import sfm_clip_training_dataset

    return sfm_clip_training_dataset(root, split, config)


def _frames_train(*, root: Path | None, split: str, config: dict[str, Any]):
    """Your own folder of frames or video, with ``intrinsics`` (and ``mask``) from ``--intrinsics`` / ``--mask``."""
    from selfsup_depth.data.frames import frames_training_dataset

    return frames_training_dataset(root, split, config)


register_dataset(
    DatasetSpec(
        "servct",
        depth_eval=_servct_depth,
        lists_own_frames=True,
        description="SERV-CT (CT ground truth)",
        protocol=EvalProtocol(
            1e-3, 180.0, source="M-DASS paper's 180 mm cap (EndoOmni uses 1-300 mm, Endo-GeDE 200 mm); noc masks"
        ),
    )
)
register_dataset(
    DatasetSpec(
        "hamlyn",
        depth_eval=_hamlyn_depth,
        lists_own_frames=True,
        description="Hamlyn (stereo pseudo ground truth)",
        protocol=EvalProtocol(1.0, 300.0, source="EDaM / EndoDAC: 1 < gt < 300 mm, stereo pseudo ground truth"),
    )
)
register_dataset(
    DatasetSpec(
        "c3vd",
        depth_eval=_c3vd_depth,
        pose_eval=_c3vd_pose,
        lists_own_frames=True,
        description="C3VD (colon phantom)",
        protocol=EvalProtocol(1e-3, 100.0, crop=(200, 180, 1150, 900), source="EndoDAC: 100 mm cap, crop 950x720"),
    )
)
register_dataset(
    DatasetSpec(
        "sfm_clip",
        train=_sfm_clip_train,
        pose_eval=_sfm_clip_pose,
        needs_root=False,
        lists_own_frames=True,
        depth_eval=_sfm_clip_depth,
        protocol=EvalProtocol(
            1e-3,
            1e3,
            source=(
                "Liu et al., TMI 2019: the SfM points visible in each frame, per-frame median scaling; SfM units, "
                "the caps only leave out empty pixels"
            ),
        ),
        description="a sinus endoscopy clip with SfM poses",
    )
)
register_dataset(
    DatasetSpec(
        "frames", train=_frames_train, description="your own frames: a folder of consecutive frames or a video file"
    )
)
