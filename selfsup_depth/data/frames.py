"""Your own frames: a folder of consecutive frames or a video file, with the camera's K and an optional mask.

What ``selfsup-depth train --data frames --data-root DIR --intrinsics K.txt [--mask MASK.png]``
reads, as Monodepth2 users train on their own sequences:

- **frames**: `DIR` is a folder of consecutive frames, taken in the order of their file names
  (``.png``, ``.jpg``, ``.jpeg``; name them with zero-padded numbers), all of one size; or `DIR` is
  a video file (any format OpenCV decodes: ``.mp4``, ``.avi``, ...), whose frames are decoded once,
  cropped and resized to the training size, and kept in memory (`3 x H x W` bytes per frame).
- **intrinsics** (required): the pixel K of the *original* frames (before any resize), in a text
  file of numbers separated by spaces, commas or newlines: nine numbers (a row-major 3x3 K),
  four (``fx fy cx cy``), or twelve / sixteen (a 3x4 / 4x4 matrix whose top-left 3x3 block is K);
  or the string ``"fx,fy,cx,cy"`` (four positive numbers, decimals allowed). The loaders scale it
  to every training size (:func:`selfsup_depth.geometry.intrinsics_for_scale`). A K whose principal
  point is not inside the frames (a normalised K, for example) is refused when the dataset is built.
- **mask** (optional): an image of the valid image area (grey level above 127: image; the black
  border around an endoscope's round field of view: 0), of the frames' size or of their aspect
  ratio; or ``"auto"``: the field of view detected in the footage when the dataset is built
  (:func:`~selfsup_depth.data.image_mask.detect_image_mask`, as ``selfsup-depth predict --mask auto``,
  on the per-pixel maximum of every frame of a video or of :data:`MASK_FRAMES` frames of a folder).
  Samples carry it as ``mask`` `(1, H, W)` float32 (1 inside), cropped and resized like the
  frames; the recipes leave the pixels outside it out of the photometric and smoothness terms.

Damaged footage (a truncated or corrupt frame, frames of mixed sizes, a truncated video) is found
when the dataset is built, before any training (`selfsup_depth.data.bad_frames`): an error naming
the file or the frame number, or, with ``on_bad_frame="skip"`` (``--on-bad-frame skip``), the
frames left out and counted.

Each sample is a target frame and its neighbours at ``frame_stride`` times the offsets of
``frame_ids`` (the sample's ``color[-1]`` is the frame ``frame_stride`` before the target), in the
sample format of :mod:`selfsup_depth.data.base`. There is no ground truth: training only.
"""

from __future__ import annotations

import dataclasses
import logging
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch

from selfsup_depth.data.bad_frames import check_bad_frame_choice, decode_video, scan_frame_files, settle_problems
from selfsup_depth.data.base import FrameSequenceDataset, Sample, Split, resized_frame
from selfsup_depth.data.frame_files import FRAME_EXTENSIONS, list_frame_files
from selfsup_depth.data.image_mask import detect_image_mask
from selfsup_depth.data.io import read_bgr, read_intrinsics_text, read_unchanged, resize_image
from selfsup_depth.data.splits import SplitLine

__all__ = ["FRAME_EXTENSIONS", "FramesDataset", "frames_training_dataset", "read_intrinsics", "read_mask"]

logger = logging.getLogger(__name__)


VIDEO_EXTENSIONS = (".mp4", ".avi", ".mov", ".mkv", ".m4v", ".webm", ".mpg", ".mpeg")
"""The video files read as a sequence (the same list as ``selfsup-depth predict``)."""

MASK_FRAMES = 32
"""Frames of a folder that ``mask="auto"`` reads (spread over it; a video's frames are all read)."""


def _is_auto(mask: Any) -> bool:
    return isinstance(mask, str) and mask == "auto"


def read_intrinsics(source: str | os.PathLike | np.ndarray | Sequence[float], what: str = "intrinsics") -> np.ndarray:
    """`(3, 3)` float64 pixel K from a K file, a ``"fx,fy,cx,cy"`` string, four numbers or a 3x3 array.

    Args:
        source: a text file (9, 4, 12 or 16 numbers, see the module docstring), the string
            ``"fx,fy,cx,cy"``, a sequence of four numbers, or a `(3, 3)` array.
        what: how errors name the argument (e.g. ``--intrinsics``).

    Raises:
        FileNotFoundError: a path that does not exist (and is not four comma-separated numbers),
            naming it and `what`.
        ValueError: a file that is not text (an image), unreadable numbers, a wrong count, a
            number of ``"fx,fy,cx,cy"`` that is not positive, a non-finite K or a focal length
            that is not positive.

    Examples:
        >>> read_intrinsics("666.214,666.214,919.521,542.141")[1].tolist()
        [0.0, 666.214, 542.141]
    """
    if isinstance(source, (str, os.PathLike)):
        text = str(source)
        path = Path(text)
        if not path.is_file() and "," in text:
            return _comma_intrinsics(text, what)
        if not path.is_file():
            raise FileNotFoundError(
                f"{what}: intrinsics file {text!r} does not exist (give a K file: a 3x3 pixel K "
                "or 'fx fy cx cy' of the original frames, or four numbers FX,FY,CX,CY)"
            )
        try:
            K = read_intrinsics_text(path)
        except ValueError as err:
            raise ValueError(f"{what}: {err}") from None
    else:
        array = np.asarray(source, dtype=np.float64)
        if array.shape == (4,):
            fx, fy, cx, cy = array
            K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
        elif array.shape == (3, 3):
            K = array.copy()
        else:
            raise ValueError(f"{what}: expected four numbers fx, fy, cx, cy or a (3, 3) K, got shape {array.shape}")
    if not np.isfinite(K).all() or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise ValueError(f"{what}: expected a finite K with positive focal lengths, got fx={K[0, 0]}, fy={K[1, 1]}")
    return K


def _comma_intrinsics(text: str, what: str) -> np.ndarray:
    """The K of ``"fx,fy,cx,cy"`` (pixels, decimals allowed): four positive numbers."""
    names = ("fx", "fy", "cx", "cy")
    parts = [part.strip() for part in text.split(",")]
    try:
        values = [float(part) for part in parts]
    except ValueError:
        raise ValueError(
            f"{what}: {text!r} is neither a K file (there is no such file) nor four numbers FX,FY,CX,CY"
        ) from None
    if len(values) != 4:
        raise ValueError(f"{what}: expected four numbers FX,FY,CX,CY (pixels), got {len(values)} in {text!r}")
    pairs = zip(names, values, strict=True)
    bad = [f"{name} {value:g}" for name, value in pairs if not (value > 0 and np.isfinite(value))]
    if bad:
        raise ValueError(
            f"{what}: expected four positive numbers FX,FY,CX,CY (pixels of the original frames), got "
            f"{', '.join(bad)} in {text!r}"
        )
    return read_intrinsics(values, what)


def _check_principal_point(K: np.ndarray, image_size: tuple[int, int], what: str) -> None:
    height, width = image_size
    normalised = K[0, 2] <= 1 and K[1, 2] <= 1 and K[0, 0] <= 4 and min(height, width) > 8
    if normalised or not (0 < K[0, 2] < width and 0 < K[1, 2] < height):
        hint = (
            " (a normalised K? multiply its first row by the width and its second by the height)"
            if (K[0, 2] <= 1 and K[1, 2] <= 1)
            else ""
        )
        raise ValueError(
            f"{what}: fx {K[0, 0]:g} and the principal point ({K[0, 2]:g}, {K[1, 2]:g}) do not fit "
            f"the {width}x{height} frames; expected pixels of the original frames{hint}"
        )


def read_mask(source: str | os.PathLike | np.ndarray, image_size: tuple[int, int], what: str = "mask") -> np.ndarray:
    """The valid image area as `(H, W)` bool at `image_size`, from a mask image or an array.

    An image counts as image where its grey level is above 127 (robust to JPEG noise); an array
    where it is nonzero. A mask of another size with the same aspect ratio is resized (nearest).

    Raises:
        FileNotFoundError: a mask file that does not exist, naming it and `what`.
        ValueError: an unreadable image, another aspect ratio, or a mask without any image pixel.

    Examples:
        >>> read_mask(np.ones((4, 8)), (8, 16)).shape
        (8, 16)
    """
    if isinstance(source, (str, os.PathLike)):
        path = Path(source)
        if not path.is_file():
            raise FileNotFoundError(f"{what}: mask image {str(path)!r} does not exist")
        try:
            image = read_unchanged(path)
        except ValueError as err:
            raise ValueError(f"{what}: {err}") from None
        grey = image if image.ndim == 2 else image[..., :3].mean(axis=2)
        limit = 127 * (257 if image.dtype == np.uint16 else 1)
        mask, name = grey > limit, repr(str(path))
    else:
        array = np.asarray(source)
        if array.ndim != 2:
            raise ValueError(f"{what}: expected an (H, W) mask, got shape {array.shape}")
        mask, name = array != 0, "the mask array"
    height, width = image_size
    if mask.shape != (height, width):
        if abs(mask.shape[1] / mask.shape[0] - width / height) > 0.01 * width / height:
            raise ValueError(
                f"{what}: {name} is {mask.shape[1]}x{mask.shape[0]}, the frames are {width}x{height}; "
                "expected the frames' size or their aspect ratio"
            )
        mask = resize_image(mask.astype(np.uint8), height, width, nearest=True) > 0
    if not mask.any():
        raise ValueError(f"{what}: {name} marks no pixel as image (expected white, > 127, inside the image)")
    return mask


def _video_frame(path: str, height: int, width: int, crop: tuple[int, int, int, int] | None) -> Any:
    """What a video's decoded BGR frame becomes: `(3, height, width)` uint8 RGB, cropped and resized."""

    def keep(bgr: np.ndarray) -> np.ndarray:
        box = crop or (0, 0, bgr.shape[1], bgr.shape[0])
        if box[2] > bgr.shape[1] or box[3] > bgr.shape[0]:
            raise ValueError(f"crop: {box} does not fit the {bgr.shape[1]}x{bgr.shape[0]} frames of {path!r}")
        return resized_frame(bgr, box, height, width)

    return keep


@dataclasses.dataclass(frozen=True)
class _DecodedFrame:
    shape: tuple[int, int]
    box: tuple[int, int, int, int]


class _DecodedVideo:
    """A video's decoded frames, served to `FrameSequenceDataset` as its frame cache is."""

    def __init__(self, path: Path, frames: np.ndarray, size: tuple[int, int], box: tuple[int, int, int, int]) -> None:
        self.folder, self.frames = path, frames
        self.entry = _DecodedFrame(size, box)

    def lookup(self, relpath: str) -> tuple[_DecodedFrame, np.ndarray]:
        index = int(relpath.rpartition("#")[2])
        return self.entry, np.array(self.frames[index])


class FramesDataset(FrameSequenceDataset):
    """Training samples from a folder of consecutive frames or a video (see the module docstring).

    Args:
        root: a folder of frames (sorted by name) or a video file.
        intrinsics: the pixel K of the original frames: a K file, ``"fx,fy,cx,cy"`` or an array
            (:func:`read_intrinsics`); ``"learn"`` when none is known and the recipe learns it
            (the samples then carry a placeholder K: `learn_intrinsics`).
        split: None (every frame whose neighbours exist) or split lines ``<name> <index>`` with
            `name` the folder's (or the video file's) name and `index` the 0-based position.
        mask: None, or the valid image area: a mask image or an `(H, W)` array (:func:`read_mask`),
            or ``"auto"`` (detected in the footage, see the module docstring).
        frame_stride: the frames between a target and its neighbour at offset 1 (>= 1).
        on_bad_frame: ``"error"`` (default): a damaged frame (`selfsup_depth.data.bad_frames`: a
            truncated or corrupt file, a frame of another size, an undecodable frame of a video, a
            truncated video) is an error naming it, when the dataset is built or, for damage only
            decoding finds, when the sample is loaded; ``"skip"``: damaged frames are left out with
            the samples that need them, counted in ``skipped_frames`` (built) or under the samples'
            ``"skipped"`` entry (loaded).
        **kwargs: the options of `FrameSequenceDataset` (``height``, ``width``, ``frame_ids``,
            ``num_scales``, ``crop``, ``output``, ``augment``, ...); there is no depth or pose.

    Raises:
        FileNotFoundError: a missing root, K file or mask file.
        ValueError: a folder without frames, a video OpenCV cannot read, a damaged frame (with
            ``on_bad_frame="error"``), a bad K (one whose principal point is outside the stored
            frames included) or mask, or too few frames for one sample at these offsets.

    Examples:
        >>> import tempfile
        >>> with tempfile.TemporaryDirectory() as tmp:
        ...     for i in range(4):
        ...         _ = cv2.imwrite(f"{tmp}/{i:03d}.png", np.full((40, 60, 3), 40 * i, np.uint8))
        ...     ds = FramesDataset(tmp, "30,30,30,20", height=32, width=48, num_scales=1)
        ...     sample = ds[0]
        >>> len(ds), sample["frame_index"], sample["K"][0][0].tolist()  # K scaled from 60 to 48 columns
        (2, 1, [24.0, 0.0, 24.0])
    """

    def __init__(
        self,
        root: str | os.PathLike,
        intrinsics: Any,
        split: Split = None,
        *,
        mask: Any = None,
        frame_stride: int = 1,
        on_bad_frame: str = "error",
        **kwargs: Any,
    ) -> None:
        source = Path(root)
        if not source.exists():
            raise FileNotFoundError(
                f"data_root: {str(source)!r} does not exist (expected a folder of frames or a video file)"
            )
        if isinstance(frame_stride, bool) or not isinstance(frame_stride, int) or frame_stride < 1:
            raise ValueError(f"frame_stride: expected an integer >= 1, got {frame_stride!r}")
        self.source, self.frame_stride = Path(os.path.abspath(source)), frame_stride
        self.learn_intrinsics = isinstance(intrinsics, str) and intrinsics == "learn"
        """No K is known (``intrinsics="learn"``): the samples carry the learned head's starting K (f = 1,
        the image centre), which the recipes' warps do not use (`selfsup_depth.networks.intrinsics`)."""
        self.K_stored = np.eye(3) if self.learn_intrinsics else read_intrinsics(intrinsics, "intrinsics")
        self._intrinsics_name = str(intrinsics) if isinstance(intrinsics, (str, os.PathLike)) else "intrinsics"
        self._mask_source = mask
        self._masks: dict[Any, Any] = {}
        self.video: _DecodedVideo | None = None
        self.on_bad_frame = check_bad_frame_choice(on_bad_frame)
        kwargs.setdefault("on_error", "skip" if on_bad_frame == "skip" else "raise")  # damage found mid-run
        self._bad_frames: set[int] = set()
        if self.source.is_dir():
            files = list_frame_files(self.source)[0]  # a mask beside the frames is left out
            self.names = [p.name for p in files]
            if not self.names:
                raise ValueError(f"data_root: {str(self.source)!r} holds no frames ({', '.join(FRAME_EXTENSIONS)})")
            scan = scan_frame_files(files)  # header and end of every file: damage is found before training
            self.skipped_frames = settle_problems(list(scan.problems.values()), on_bad_frame)
            self._bad_frames = set(scan.problems)
            if scan.size is None:
                raise ValueError(f"data_root: no frame of {str(self.source)!r} can be read")
            size = scan.size
        elif self.source.suffix.lower() in VIDEO_EXTENSIONS:
            height, width, crop = kwargs.get("height", 256), kwargs.get("width", 320), kwargs.get("crop")
            crop_box: tuple[int, int, int, int] | None = None
            if crop is not None:
                x0, y0, x1, y1 = (int(c) for c in crop)
                crop_box = (x0, y0, x1, y1)
            probe = cv2.VideoCapture(str(self.source))  # the size from the header: a bad K fails before decoding
            header = (int(probe.get(cv2.CAP_PROP_FRAME_HEIGHT)), int(probe.get(cv2.CAP_PROP_FRAME_WIDTH)))
            probe.release()
            if min(header) > 0 and not self.learn_intrinsics:
                _check_principal_point(self.K_stored, header, f"intrinsics ({self._intrinsics_name})")
            decoded, size, peak, problems = decode_video(
                str(self.source), _video_frame(str(self.source), int(height), int(width), crop_box),
                brightest=_is_auto(mask),
            )  # fmt: skip
            self.skipped_frames = settle_problems(problems, on_bad_frame)
            self._bad_frames = {index for index, image in enumerate(decoded) if image is None}
            blank = np.zeros((3, int(height), int(width)), np.uint8)
            frames = np.stack([blank if image is None else image for image in decoded])
            box = crop_box if crop_box is not None else (0, 0, size[1], size[0])
            self.video = _DecodedVideo(self.source, frames, size, box)
            self.names = [f"{self.source.name}#{index:06d}" for index in range(len(frames))]
        else:
            raise ValueError(
                f"data_root: expected a folder of frames or a video ({', '.join(VIDEO_EXTENSIONS)}), "
                f"got {str(self.source)!r}"
            )
        if self.video is None and _is_auto(mask):
            peak = self._folder_peak()
        self.stored_size = size
        # A K that does not fit the frames (a normalised one) is refused here, before any training
        # (and in `train --dry-run`), not at the first sample.
        if self.learn_intrinsics:  # the learned head's starting point: f = 1 (normalised), the centre
            self.K_stored = np.array([[size[1], 0.0, size[1] / 2], [0.0, size[0], size[0] / 2], [0.0, 0.0, 1.0]])
        _check_principal_point(self.K_stored, size, f"intrinsics ({self._intrinsics_name})")
        if _is_auto(mask):
            assert peak is not None  # asked for with brightest=True
            self._mask_source = detect_image_mask([peak])
            logger.info(
                "mask auto: %.1f %% of the %dx%d frames of %s is image",
                100 * self._mask_source.mean(), size[1], size[0], self.source,
            )  # fmt: skip
        super().__init__(
            self.source.parent, split, load_depth=False, load_pose=False, check_files=self.video is None, **kwargs
        )
        if self._bad_frames:  # split lines given by the caller: none takes a damaged frame
            self.lines = [line for line in self.lines if not self._touches_bad(line.frame)]
            if not self.lines:
                raise ValueError(f"data_root: every sample of {str(self.source)!r} needs a damaged frame")
        if self.video is not None:
            reach = [offset * self.frame_stride for offset in self.frame_ids]
            for line in self.lines:
                if not all(0 <= line.frame + r < len(self.names) for r in reach):
                    raise ValueError(
                        f"split line {line.describe()}: frame {line.frame} at offsets {tuple(reach)} "
                        f"leaves the {len(self.names)} frames of {str(self.source)!r}"
                    )
            self.frame_cache = self.video

    def _folder_peak(self) -> np.ndarray:
        """The per-pixel maximum of up to :data:`MASK_FRAMES` undamaged frames spread over the folder."""
        good = [index for index in range(len(self.names)) if index not in self._bad_frames]
        picks = sorted({good[round(i)] for i in np.linspace(0, len(good) - 1, min(len(good), MASK_FRAMES))})
        peak: np.ndarray | None = None
        for index in picks:
            try:
                bgr = read_bgr(self.source / self.names[index])
            except ValueError as err:
                if self.on_bad_frame == "error":
                    raise ValueError(f"data_root: {err}; --on-bad-frame skip leaves damaged frames out") from None
                self._bad_frames.add(index)
                self.skipped_frames.append(str(err))
                continue
            peak = bgr.copy() if peak is None else np.maximum(peak, bgr, out=peak)
        if peak is None:
            raise ValueError(f"data_root: no frame of {str(self.source)!r} can be decoded")
        return peak

    def _touches_bad(self, frame: int) -> bool:
        return any(frame + offset * self.frame_stride in self._bad_frames for offset in self.frame_ids)

    def __getitem__(self, index: int) -> Sample:
        try:
            return super().__getitem__(index)
        except (OSError, ValueError) as err:  # on_error="raise": damage found mid-run
            if type(err) not in (OSError, ValueError, FileNotFoundError):
                raise
            raise type(err)(f"{err}; --on-bad-frame skip (on_bad_frame='skip') skips damaged frames") from err

    def use_frame_cache(self, cache_dir: str | os.PathLike) -> None:
        if self.video is not None:
            raise ValueError("cache_dir: a video's frames are decoded into memory once already; no cache is needed")
        super().use_frame_cache(cache_dir)

    def image_path(self, line: SplitLine, offset: int) -> Path:
        index = line.frame + offset * self.frame_stride
        name = self.names[index] if 0 <= index < len(self.names) else f"<frame {index} of {len(self.names)}>"
        return self.root / line.folder / name if self.video is None else self.root / name

    def pixel_intrinsics(self, line: SplitLine, image_size: tuple[int, int]) -> np.ndarray:
        if tuple(image_size) != tuple(self.stored_size):
            _check_principal_point(self.K_stored, image_size, f"intrinsics ({self._intrinsics_name})")
        return self.K_stored

    def discover(self) -> list[SplitLine]:
        folder = self.source.name
        reach = [offset * self.frame_stride for offset in self.frame_ids]
        lines = [
            SplitLine(folder, i, "l", "<discovered>", i + 1, f"{folder} {i}")
            for i in range(len(self.names))
            if all(0 <= i + r < len(self.names) for r in reach) and not self._touches_bad(i)
        ]
        if not lines:
            damaged = f", {len(self._bad_frames)} of them damaged," if self._bad_frames else ""
            raise ValueError(
                f"data_root: {len(self.names)} frames{damaged} in {str(self.source)!r} are too few for one "
                f"sample at offsets {tuple(reach)} (frame_ids {self.frame_ids} x frame_stride "
                f"{self.frame_stride})"
            )
        return lines

    def extra_entries(self, line: SplitLine, image_size: tuple[int, int], box: tuple[int, int, int, int]) -> Sample:
        """``mask`` `(1, H, W)` float32, 1 inside the image area, cropped and resized like the frames."""
        if self._mask_source is None:
            return {}
        key = (tuple(image_size), tuple(box))
        if key not in self._masks:
            stored = read_mask(self._mask_source, image_size, "mask")
            x0, y0, x1, y1 = box
            small = resize_image(stored[y0:y1, x0:x1].astype(np.float32), self.height, self.width) > 0.5
            self._masks[key] = torch.from_numpy(small[None].astype(np.float32))
        return {"mask": self._masks[key].clone()}


def frames_training_dataset(root: Path | str | None, split: str, config: dict[str, Any]) -> FramesDataset:
    """The ``frames`` entry of the dataset registry: `FramesDataset` at the size of a recipe `config`.

    `config` holds the recipe's ``height``, ``width``, ``scales`` and ``frame_ids``, and the data's
    ``intrinsics`` (required), ``mask`` (optional: a mask image or ``"auto"``), ``frame_stride``
    (default 1) and ``on_bad_frame`` (default ``"error"``), which ``selfsup-depth train`` fills from
    ``--intrinsics``, ``--mask``, ``--frame-stride`` and ``--on-bad-frame``. The frames have no ground
    truth: the ``val`` and ``test`` splits are the same frames, single, without depth (the engine
    then turns validation off).

    Raises:
        ValueError: no ``intrinsics`` in `config`, or `split` not one of train, val, test.

    ``intrinsics="learn"`` (``train --intrinsics learn``) needs the recipe to learn K too
    (``intrinsics=learn``, which ``--intrinsics learn`` sets).
    """
    if root is None:
        raise FileNotFoundError("--data-root: the 'frames' data needs a folder of frames or a video file")
    if split not in ("train", "val", "test"):
        raise ValueError(f"split: expected 'train', 'val' or 'test', got {split!r}")
    if config.get("intrinsics") is None:
        raise ValueError(
            "--intrinsics: the 'frames' data needs the pixel K of the original frames (a K file with a "
            "3x3 K or 'fx fy cx cy', or FX,FY,CX,CY)"
        )
    num_scales = max(config.get("scales", (0, 1, 2, 3))) + 1
    frame_ids = tuple(config.get("frame_ids", (0, -1, 1))) if split == "train" else (0,)
    if split != "train":
        logger.info("frames: no ground-truth depth in %s; the %r split is its frames without depth", root, split)
    dataset = FramesDataset(
        root,
        config["intrinsics"],
        mask=config.get("mask"),
        frame_stride=config.get("frame_stride") or 1,
        on_bad_frame=config.get("on_bad_frame") or "error",
        height=config.get("height", 256),
        width=config.get("width", 320),
        num_scales=num_scales,
        frame_ids=frame_ids,
    )
    if split == "train":
        logger.info(
            "frames: %d training targets, neighbours %d frames apart, in %s", len(dataset), dataset.frame_stride, root
        )
    return dataset
