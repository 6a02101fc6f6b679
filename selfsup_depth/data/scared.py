"""SCARED (MICCAI EndoVis 2019) in the AF-SfMLearner layout and the EndoDAC layout.

Two layouts of the same extracted data (both described on the datasets page of the docs):

- ``layout="af"`` (AF-SfMLearner, IID-SfMLearner, DARES, ...)::

      <root>/datasetX/keyframeY/image_02/data/{frame:010d}.png              left frames (image_03: right)
      <root>/datasetX/keyframeY/image_02/data/groundtruth/scene_points{frame-1:06d}.tiff
      <root>/datasetX/keyframeY/image_02/data/frame_data/frame_data{frame-1:06d}.json

  ffmpeg numbers the PNGs from 1, SCARED's TIFF and JSON files from 0: image index = split frame,
  ground-truth index = split frame - 1.
- ``layout="endodac"``::

      <root>/{train|test}/datasetX/keyframeY/data/{left|right}/frame_data{frame-1:06d}.png
      <root>/{train|test}/datasetX/keyframeY/data/scene_points/scene_points{frame-1:06d}.tiff
      <root>/{train|test}/datasetX/keyframeY/data/frame_data/frame_data{frame-1:06d}.json

  ``train`` for datasets 1-7, ``test`` for 8 and 9; image and ground-truth index = split frame - 1.

The offsets are explicit (``image_index_offset``, ``gt_index_offset``) because projects disagree:
IID-SfMLearner reads ``scene_points{frame:06d}`` for frame ``frame`` with the same split files
(``gt_index_offset=0``). Depth is Z of the scene-points TIFF in mm (:func:`read_scared_depth`);
intrinsics are AF-SfMLearner's fixed normalised K for every keyframe.

Stereo (``stereo=True``): the other view of each target (``image_03`` beside ``image_02``, ``right``
beside ``left``) and the keyframe's ``endoscope_calibration.yaml`` (SCARED's OpenCV file, in the
keyframe folder: ``R``, ``T`` with ``X_right = R X_left + T``, ``T`` in mm;
:func:`read_scared_calibration`). The stereo warp treats the two views as rectified, with one K:
SCARED's released videos are not rectified (dataset 1: right cx - left cx = 91 px), so rectify them
first (``cv2.stereoRectify``) and write the rectified calibration (``R`` = I, ``T`` = (-baseline, 0, 0),
``M1`` = ``M2``); the loader warns, once per folder, when a calibration does not look rectified.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import os
import re
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from selfsup_depth._names import choose
from selfsup_depth.data.base import FrameSequenceDataset, Sample, Split
from selfsup_depth.data.io import read_unchanged
from selfsup_depth.data.splits import SplitLine

__all__ = [
    "CALIBRATION_FILE",
    "POSE_READINGS",
    "SCARED_BASELINE_MM",
    "SCARED_K_NORM",
    "SCAREDDataset",
    "read_scared_calibration",
    "read_scared_depth",
    "read_scared_pose",
    "read_scene_points_view",
]

POSE_READINGS = ("as_stored", "inverted", "auto")
"""The ``pose_reading`` values of :class:`SCAREDDataset` (``"auto"``: told from each folder's scene points)."""

SCARED_K_NORM = np.array([[0.82, 0.0, 0.5], [0.0, 1.02, 0.5], [0.0, 0.0, 1.0]])
"""AF-SfMLearner's normalised intrinsics for all of SCARED (about 1050 x 1044 px at 1280x1024)."""

_LAYOUT_OFFSETS = {"af": (0, -1), "endodac": (-1, -1)}  # (image, ground truth) index offsets

SCARED_BASELINE_MM = 4.14339018
"""SCARED's stereo baseline, mm: ``-T[0]`` of dataset 1's ``endoscope_calibration.yaml`` (T = (-4.14339018,
-0.0238197, -0.0019069) mm)."""

CALIBRATION_FILE = "endoscope_calibration.yaml"
"""SCARED's per-keyframe stereo calibration (OpenCV FileStorage YAML), in the keyframe folder."""

logger = logging.getLogger(__name__)


def read_scared_calibration(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """The stereo calibration of a SCARED keyframe, from its ``endoscope_calibration.yaml``.

    SCARED's file is an OpenCV FileStorage YAML with ``M1``, ``D1`` (left K and distortion),
    ``M2``, ``D2`` (right) and ``R``, ``T``: the left-to-right rotation and translation in mm,
    ``X_right = R X_left + T`` (so a right camera to the left camera's +x has ``T[0] < 0``).

    Args:
        path: the calibration file.

    Returns:
        ``{"R": (3, 3), "T": (3,)}`` float64, with ``"M1"``, ``"M2"`` `(3, 3)` and ``"D1"``, ``"D2"``
        (flattened) where the file has them.

    Raises:
        FileNotFoundError: the file does not exist.
        ValueError: it is not an OpenCV YAML, or its ``R`` or ``T`` is missing, mis-shaped or not
            finite (naming the file and the entry).

    Examples:
        >>> import tempfile
        >>> text = ("%YAML:1.0\\n---\\nR: !!opencv-matrix\\n   rows: 3\\n   cols: 3\\n   dt: d\\n"
        ...         "   data: [ 1., 0., 0., 0., 1., 0., 0., 0., 1. ]\\nT: !!opencv-matrix\\n   rows: 3\\n"
        ...         "   cols: 1\\n   dt: d\\n   data: [ -4.14, -0.02, 0. ]\\n")
        >>> with tempfile.TemporaryDirectory() as tmp:
        ...     _ = (Path(tmp) / "c.yaml").write_text(text)
        ...     calibration = read_scared_calibration(Path(tmp) / "c.yaml")
        >>> calibration["T"].tolist(), sorted(calibration)
        ([-4.14, -0.02, 0.0], ['R', 'T'])
    """
    import cv2

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{str(path)!r}: stereo calibration not found (SCARED's {CALIBRATION_FILE})")
    try:
        storage = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ | cv2.FILE_STORAGE_FORMAT_YAML)
    except (cv2.error, SystemError) as err:  # OpenCV's parser error (a SystemError from some builds)
        reason = str(err.__cause__ or err).strip().splitlines()[-1]
        raise ValueError(f"{str(path)!r}: not an OpenCV YAML calibration ({reason})") from None
    try:
        if not storage.isOpened():
            raise ValueError(f"{str(path)!r}: not an OpenCV YAML calibration")
        entries: dict[str, np.ndarray] = {}
        for name, shape in (("R", (3, 3)), ("T", (3,)), ("M1", (3, 3)), ("M2", (3, 3)), ("D1", None), ("D2", None)):
            node = storage.getNode(name)
            matrix = None if node.empty() else node.mat()
            if matrix is None:
                if name in ("R", "T"):
                    raise ValueError(f"{str(path)!r}: expected a {name} matrix (left-to-right {name}), found none")
                continue
            value = np.asarray(matrix, dtype=np.float64)
            value = value.reshape(-1) if shape is None or shape == (3,) else value
            if (shape is not None and value.shape != shape) or not np.isfinite(value).all():
                raise ValueError(f"{str(path)!r}: {name} must be a finite {shape} matrix, got {value.tolist()}")
            entries[name] = value
    finally:
        storage.release()
    return entries


def stereo_rectified_issue(calibration: dict[str, np.ndarray]) -> str | None:
    """Why `calibration` does not look rectified (``R`` far from I, ``M1`` != ``M2``), or None.

    Examples:
        >>> K = np.diag([1000.0, 1000.0, 1.0]); right = K.copy(); right[0, 2] = 91.0
        >>> stereo_rectified_issue({"R": np.eye(3), "T": np.zeros(3), "M1": K, "M2": right})
        'M1 and M2 differ by up to 91.0 px'
    """
    issues = []
    angle = math.degrees(math.acos(max(-1.0, min(1.0, (float(np.trace(calibration["R"])) - 1.0) / 2.0))))
    if angle > 0.1:
        issues.append(f"R rotates {angle:.2f} degrees")
    if "M1" in calibration and "M2" in calibration:
        gap = float(np.abs(calibration["M1"] - calibration["M2"]).max())
        if gap > 1.0:
            issues.append(f"M1 and M2 differ by up to {gap:.1f} px")
    return "; ".join(issues) or None


def read_scared_depth(path: str | os.PathLike, *, view: str = "left", doubled: bool = True) -> np.ndarray:
    """Depth (Z, mm) from a SCARED scene-points TIFF: float32 `(H, W, 3)` = X, Y, Z in file order.

    The sequence TIFFs stack both views (2048 x 1280: left rows 0-1023, right rows 1024-2047); the
    keyframe ``left_depth_map.tiff`` holds one view (``doubled=False``). OpenCV returns a
    3-channel TIFF in **reversed (BGR) channel order**: a file whose samples are X, Y, Z reads as
    Z, Y, X, so Z is channel 0 here (``tifffile`` would give it as channel 2). Tested against a
    hand-built TIFF, see ``tests/test_data_loaders.py``. Unknown pixels (NaN in keyframe files, a
    zero vector in the interpolated sequences) and non-positive Z become 0.

    Args:
        path: ``scene_points%06d.tiff`` (or a keyframe ``*_depth_map.tiff`` with ``doubled=False``).
        view: ``"left"`` (top half) or ``"right"`` (bottom half) of a doubled TIFF.
        doubled: whether the TIFF stacks the two views vertically.

    Returns:
        `(H, W)` float32 depth in mm, 0 where unknown (`H` = 1024 for SCARED).

    Raises:
        FileNotFoundError: if the file does not exist.
        ValueError: if it is not a float 3-channel image, or a doubled TIFF has an odd height.

    Examples:
        >>> import tempfile, cv2
        >>> xyz = np.zeros((4, 3, 3), np.float32); xyz[..., 2] = 50.0; xyz[0, 0, 2] = np.nan
        >>> with tempfile.TemporaryDirectory() as tmp:
        ...     _ = cv2.imwrite(f"{tmp}/p.tiff", xyz[..., ::-1])  # cv2 reverses on write: file order X, Y, Z
        ...     read_scared_depth(f"{tmp}/p.tiff").tolist()
        [[0.0, 50.0, 50.0], [50.0, 50.0, 50.0]]
    """
    z = read_scene_points_view(path, view=view, doubled=doubled)[:, :, 2].astype(np.float32)
    z[~(np.isfinite(z) & (z > 0))] = 0.0
    return z


def read_scene_points_view(path: str | os.PathLike, *, view: str = "left", doubled: bool = True) -> np.ndarray:
    """One view of a SCARED scene-points TIFF, `(H, W, 3)` X, Y, Z in mm in file order (OpenCV's
    reversed channels put back; see :func:`read_scared_depth`), unknown pixels as stored (NaN or 0).

    Raises:
        FileNotFoundError: if the file does not exist.
        ValueError: a bad `view`, a file that is not a float 3- or 4-channel image, or a doubled TIFF
            with an odd height.
    """
    if view not in ("left", "right"):
        raise ValueError(f"view: expected 'left' or 'right', got {view!r}")
    points = read_unchanged(path)
    if points.ndim != 3 or points.shape[2] not in (3, 4) or points.dtype.kind != "f":
        raise ValueError(f"{str(path)!r}: expected a float X, Y, Z image, got {points.dtype} of shape {points.shape}")
    if doubled:
        height = points.shape[0]
        if height % 2:
            raise ValueError(f"{str(path)!r}: a two-view scene-points image needs an even height, got {height}")
        half = height // 2
        points = points[:half] if view == "left" else points[half:]
    return points[:, :, 2::-1]  # OpenCV reads X, Y, Z (, A) as Z, Y, X (, A)


def read_scared_pose(path: str | os.PathLike) -> np.ndarray:
    """`T_cam_from_world` `(4, 4)` float64 from a ``frame_data%06d.json``: its ``camera-pose`` as stored.

    We read ``camera-pose`` as mapping world (keyframe) points into the frame's camera, so that
    ``pose[f] @ inv(pose[f-1])`` is the relative pose, as in AF-SfMLearner's ``export_gt_pose.py``.
    The synthetic writer uses the same convention, and a round-trip test checks it. EndoDAC's loader
    inverts ``camera-pose`` instead. Which reading a folder was written with can be told from its own
    scene points (:mod:`selfsup_depth.data.scared_pose_check`); :class:`SCAREDDataset` does that per
    keyframe folder with ``pose_reading="auto"``.

    Raises:
        FileNotFoundError: if the file does not exist.
        ValueError: if it is not JSON with a 4x4 ``camera-pose``, naming the file.

    Examples:
        >>> import tempfile
        >>> pose = np.eye(4); pose[2, 3] = 5.0
        >>> with tempfile.TemporaryDirectory() as tmp:
        ...     _ = (Path(tmp) / "f.json").write_text(json.dumps({"camera-pose": pose.tolist()}))
        ...     float(read_scared_pose(Path(tmp) / "f.json")[2, 3])
        5.0
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{str(path)!r}: frame_data file not found")
    try:
        pose = np.asarray(json.loads(path.read_text(encoding="utf-8"))["camera-pose"], dtype=np.float64)
    except (json.JSONDecodeError, KeyError, TypeError, ValueError) as err:
        raise ValueError(
            f"{str(path)!r}: expected JSON with a 4x4 'camera-pose' ({type(err).__name__}: {err})"
        ) from None
    if pose.shape != (4, 4) or not np.isfinite(pose).all():
        raise ValueError(f"{str(path)!r}: 'camera-pose' must be a finite 4x4 matrix, got shape {pose.shape}")
    return pose


class SCAREDDataset(FrameSequenceDataset):
    """SCARED frames, with depth (Z, mm) and kinematic poses when asked, in the AF or EndoDAC layout.

    Args:
        root: the data root of the layout (``<data_path>`` of AF-SfMLearner, the folder holding
            ``train/`` and ``test/`` for EndoDAC).
        split: split file (``splits/endovis/test_files.txt``), lines ``"datasetX/keyframeY frame side"``,
            or `None` for every frame found (left views).
        layout: ``"af"`` or ``"endodac"``.
        gt_index_offset: added to the split frame to get the TIFF and JSON index; default -1 for both
            layouts (SCARED's files are 0-based). Use 0 for IID-SfMLearner's convention.
        image_index_offset: added to the split frame to get the image index; default 0 (``af``) or -1
            (``endodac``).
        img_ext: image extension.
        K_norm: normalised `(3, 3)` intrinsics; default :data:`SCARED_K_NORM`.
        load_depth: read ground truth (off by default: AF-SfMLearner trains without it).
        load_pose: read ``T_cam_from_world`` from ``frame_data`` (off by default).
        pose_reading: how ``camera-pose`` gives ``T_cam_from_world``: ``"as_stored"`` (it is
            `T_cam_from_keyframe`, AF-SfMLearner's reading), ``"inverted"`` (it is `T_keyframe_from_cam`,
            EndoDAC's) or ``"auto"`` (default): the first time a pose of a keyframe folder is read, its
            scene points tell (:func:`~selfsup_depth.data.scared_pose_check.folder_pose_reading`, logged;
            a ValueError when the two readings score within 10 % of each other; read as stored, with a
            warning, when the folder has no scene points to check with). :meth:`pose_reading_of` says
            which is used. Without `load_pose` nothing is checked until :meth:`pose_reading_of` is called.
        **kwargs: `height`, `width`, `frame_ids`, `num_scales`, `crop`, `transform`, `on_error`,
            `check_files` and `stereo` of :class:`~selfsup_depth.data.base.FrameSequenceDataset`;
            with ``stereo=True`` the other view (frame id ``"s"``) and ``stereo_T`` from the
            keyframe's calibration (module docs; SCARED's ``T`` is in mm, like its depth).

    Examples:
        >>> import tempfile, cv2
        >>> tmp = tempfile.TemporaryDirectory()
        >>> frames = Path(tmp.name) / "dataset1/keyframe1/image_02/data"; frames.mkdir(parents=True)
        >>> for i in (1, 2, 3):
        ...     _ = cv2.imwrite(str(frames / f"{i:010d}.png"), np.full((32, 40, 3), 10 * i, np.uint8))
        >>> data = SCAREDDataset(tmp.name, ["dataset1/keyframe1\\t2\\tl"], height=16, width=20, num_scales=2)
        >>> sample = data[0]
        >>> sample["color"][1][1].shape, sample["paths"][-1].endswith("0000000001.png")
        (torch.Size([3, 8, 10]), True)
        >>> sample["K"][0][0].tolist()  # 0.82 * 20, 0, 0.5 * 20
        [16.399999618530273, 0.0, 10.0]
        >>> tmp.cleanup()
    """

    has_depth = True
    has_pose = True
    has_stereo = True

    def __init__(
        self,
        root: str | os.PathLike,
        split: Split = None,
        *,
        layout: str = "af",
        gt_index_offset: int | None = None,
        image_index_offset: int | None = None,
        img_ext: str = ".png",
        K_norm: np.ndarray | Sequence[Sequence[float]] | None = None,
        load_depth: bool = False,
        load_pose: bool = False,
        pose_reading: str = "auto",
        transform: Callable[[Sample], Sample] | None = None,
        **kwargs: Any,
    ) -> None:
        if layout not in _LAYOUT_OFFSETS:
            raise ValueError(f"layout: expected one of {sorted(_LAYOUT_OFFSETS)}, got {layout!r}")
        default_image, default_gt = _LAYOUT_OFFSETS[layout]
        self.layout = layout
        self.image_index_offset = default_image if image_index_offset is None else int(image_index_offset)
        self.gt_index_offset = default_gt if gt_index_offset is None else int(gt_index_offset)
        self.img_ext = img_ext
        self.K_norm_stored = np.asarray(SCARED_K_NORM if K_norm is None else K_norm, dtype=np.float64)
        if self.K_norm_stored.shape != (3, 3):
            raise ValueError(f"K_norm: expected shape (3, 3), got {self.K_norm_stored.shape}")
        self.pose_reading = choose(pose_reading, {name: name for name in POSE_READINGS}, "pose_reading")
        self._folder_readings: dict[str, str] = {}  # each folder's reading, filled lazily (checked for "auto")
        self._calibrations: dict[str, dict[str, np.ndarray]] = {}  # each folder's calibration, read once
        self._K_checked: set[str] = set()  # the folders whose calibrated K was compared with K_norm
        super().__init__(root, split, load_depth=load_depth, load_pose=load_pose, transform=transform, **kwargs)

    def _data_folder(self, line: SplitLine) -> Path:
        if self.layout == "af":
            return self.root / line.folder
        match = re.match(r"dataset(\d+)", line.folder)
        if match is None:
            raise ValueError(f"EndoDAC layout: folder {line.folder!r} does not start with 'datasetN'")
        return self.root / ("train" if int(match.group(1)) < 8 else "test") / line.folder / "data"

    def image_path(self, line: SplitLine, offset: int) -> Path:
        index = line.frame + offset + self.image_index_offset
        if self.layout == "af":
            return (
                self._data_folder(line)
                / ("image_02" if line.side == "l" else "image_03")
                / "data"
                / (f"{index:010d}{self.img_ext}")
            )
        side = "left" if line.side == "l" else "right"
        return self._data_folder(line) / side / f"frame_data{index:06d}{self.img_ext}"

    def stereo_image_path(self, line: SplitLine) -> Path:
        """The other view's frame of the target: ``image_03`` for a left line, ``image_02`` for a right one."""
        return self.image_path(dataclasses.replace(line, side="r" if line.side == "l" else "l"), 0)

    def calibration_path(self, line: SplitLine) -> Path:
        """The keyframe's ``endoscope_calibration.yaml``."""
        folder = self._data_folder(line)
        return (folder if self.layout == "af" else folder.parent) / CALIBRATION_FILE

    def stereo_files(self, line: SplitLine) -> list[Path]:
        return [self.calibration_path(line)]

    def calibration(self, line: SplitLine) -> dict[str, np.ndarray]:
        """The keyframe's calibration (:func:`read_scared_calibration`), read once per folder; the first
        read warns when it does not look rectified (:func:`stereo_rectified_issue`)."""
        if line.folder not in self._calibrations:
            path = self.calibration_path(line)
            calibration = read_scared_calibration(path)
            issue = stereo_rectified_issue(calibration)
            if issue is not None:
                logger.warning(
                    "%s: the calibration does not look rectified (%s); the stereo warp treats the views as "
                    "rectified with one K: rectify the frames (cv2.stereoRectify) and write their calibration",
                    path,
                    issue,
                )
            self._calibrations[line.folder] = calibration
        return self._calibrations[line.folder]

    def stereo_transform(self, line: SplitLine) -> np.ndarray:
        """`T_src_from_tgt` of the other view: `[R | T]` (right from left) for a left target, else its inverse."""
        calibration = self.calibration(line)
        right_from_left = np.eye(4)
        right_from_left[:3, :3], right_from_left[:3, 3] = calibration["R"], calibration["T"]
        return right_from_left if line.side == "l" else np.linalg.inv(right_from_left)

    def _gt_folder(self, line: SplitLine, kind: str) -> Path:
        if self.layout == "af":
            return self._data_folder(line) / "image_02" / "data" / ("groundtruth" if kind == "depth" else kind)
        return self._data_folder(line) / ("scene_points" if kind == "depth" else kind)

    def depth_path(self, line: SplitLine) -> Path:
        return self._gt_folder(line, "depth") / f"scene_points{line.frame + self.gt_index_offset:06d}.tiff"

    def pose_path(self, line: SplitLine, offset: int = 0) -> Path:
        """The ``frame_data*.json`` (K and ``camera-pose``) of frame ``line.frame + offset``."""
        return self._gt_folder(line, "frame_data") / f"frame_data{line.frame + offset + self.gt_index_offset:06d}.json"

    def read_depth(self, path: Path, line: SplitLine) -> tuple[np.ndarray, None]:
        return read_scared_depth(path, view="left" if line.side == "l" else "right"), None

    def pose(self, line: SplitLine, offset: int) -> np.ndarray:
        pose = read_scared_pose(self.pose_path(line, offset))
        return np.linalg.inv(pose) if self.pose_reading_of(line.folder) == "inverted" else pose

    def pose_reading_of(self, folder: str) -> str:
        """The reading of ``camera-pose`` used for keyframe folder `folder`: ``"as_stored"`` or ``"inverted"``.

        With ``pose_reading="auto"`` the folder's scene points are checked the first time (see the
        class arguments) and the answer is kept for the dataset's life.

        Raises:
            ValueError: `folder` is not one of the dataset's folders, or the check cannot tell.
        """
        if folder not in self._folder_readings:
            from selfsup_depth.data.scared_pose_check import folder_pose_reading

            folder = choose(folder, {line.folder: line.folder for line in self.lines}, "folder")
            reading = folder_pose_reading(self, folder) if self.pose_reading == "auto" else self.pose_reading
            self._folder_readings[folder] = reading
        return self._folder_readings[folder]

    def extra_files(self, line: SplitLine) -> list[Path]:
        return [self.pose_path(line, offset) for offset in self.frame_ids] if self.load_pose else []

    def pixel_intrinsics(self, line: SplitLine, image_size: tuple[int, int]) -> np.ndarray:
        height, width = image_size
        K = self.K_norm_stored * np.array([[width], [height], [1.0]])
        if self.stereo and line.folder not in self._K_checked:
            self._K_checked.add(line.folder)
            calibrated = self.calibration(line).get("M1" if line.side == "l" else "M2")
            if calibrated is not None and abs(K[0, 0] / calibrated[0, 0] - 1) > 0.01:
                logger.warning(
                    "%s: the warp's K (fx %.1f px, from K_norm) and the calibration's (fx %.1f px) differ by "
                    "%+.1f %%: stereo depth is fx * baseline / disparity, so its millimetres are off by as much; "
                    "pass K_norm = the calibrated K divided by the image size",
                    self.calibration_path(line),
                    K[0, 0],
                    calibrated[0, 0],
                    100 * (K[0, 0] / calibrated[0, 0] - 1),
                )
        return K

    def discover(self) -> list[SplitLine]:
        """Left frames of every ``datasetX/keyframeY`` under the root."""
        if self.layout == "af":
            pattern, folders = re.compile(r"(\d{10})" + re.escape(self.img_ext) + "$"), []
            for keyframe in sorted(self.root.glob("dataset*/keyframe*")):
                folders.append((f"{keyframe.parent.name}/{keyframe.name}", keyframe / "image_02" / "data"))
        else:
            pattern, folders = re.compile(r"frame_data(\d{6})" + re.escape(self.img_ext) + "$"), []
            for keyframe in sorted(self.root.glob("*/dataset*/keyframe*")):
                folders.append((f"{keyframe.parent.name}/{keyframe.name}", keyframe / "data" / "left"))
        lines = []
        for folder, images in folders:
            names = os.listdir(images) if images.is_dir() else []
            frames = [int(m.group(1)) - self.image_index_offset for m in map(pattern.match, names) if m]
            lines += self.lines_for_frames(folder, frames)
        return lines
