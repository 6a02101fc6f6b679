"""The shared machinery of the real-format loaders: split lines in, sample dicts out.

:class:`FrameSequenceDataset` does everything that does not depend on a file layout: it parses the
split (a file, a list of lines, or every frame found), checks that each line's files exist, reads the
target frame and its neighbours (``frame_ids``) from the files or from a frame cache
(:mod:`selfsup_depth.data.cache`), crops and resizes them, scales K to match, reads ground-truth depth
and poses where the format has them, draws the training augmentation
(:mod:`selfsup_depth.data.augmentation`), calls the ``transform`` hook, and handles bad data
(``on_error="raise"`` or ``"skip"``). A subclass says where the files are and how to decode its
depth; see :mod:`selfsup_depth.data.scared` for an example.

A sample is a plain dict that `torch.utils.data.default_collate` batches; its layout, in the two
forms ``output`` chooses and with ``stereo``, is in :mod:`selfsup_depth.data.samples`.

Resizing: each frame is cropped (optional ``crop``), resized to ``height x width`` with
`cv2.INTER_AREA` (box antialiasing when shrinking, `cv2.INTER_LINEAR` when enlarging) and rounded to
uint8, then each pyramid level is an `INTER_AREA` resize of the previous uint8 level (for an exact
halving: the 2x2 mean rounded half up), as Monodepth2 resizes each scale from the previous with PIL's
antialiasing filter. K follows :func:`selfsup_depth.geometry.intrinsics_for_scale`: the
normalised K times ``width // 2**s`` and ``height // 2**s``. That convention ignores the half-pixel
shift of a resize, so `cx`, `cy` are up to 0.5 px off at each level, as in Monodepth2.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import torch
from torch.utils.data import Dataset

from selfsup_depth.data.augmentation import AugmentConfig, augment_config, draw_augmentation
from selfsup_depth.data.bad_frames import SKIPPED_KEY
from selfsup_depth.data.cache import FrameCache, FrameLookup, resized_frame
from selfsup_depth.data.io import read_bgr, resize_image, uint8_to_float
from selfsup_depth.data.samples import OUTPUTS, STEREO_ID, FrameId, intrinsics_entry
from selfsup_depth.data.splits import SplitLine, describe_missing, naming_line, parse_split_lines, read_split_file

__all__ = ["OUTPUTS", "STEREO_ID", "FrameId", "FrameSequenceDataset", "Split", "resized_frame"]

logger = logging.getLogger(__name__)

Split = str | os.PathLike | Sequence[str | SplitLine] | None
Sample = dict[str, Any]


class FrameSequenceDataset(Dataset):
    """Base class of the real-format loaders (a `torch.utils.data.Dataset` of sample dicts).

    Subclasses set their own attributes, then call ``super().__init__``, and implement
    :meth:`image_path` and :meth:`pixel_intrinsics`; formats with depth also implement
    :meth:`depth_path` and :meth:`read_depth`, formats with poses :meth:`pose`, and formats that can
    list their own frames :meth:`discover`.

    Args:
        root: the data root; split folders are relative to it.
        split: a split file, a list of split lines (strings or :class:`SplitLine`), or `None` for every
            frame that :meth:`discover` finds.
        height: output height in pixels (scale 0).
        width: output width in pixels (scale 0).
        frame_ids: frame offsets to load; must contain 0, the target.
        num_scales: pyramid levels; level `s` is `(height // 2**s, width // 2**s)`.
        load_depth: read ground-truth depth (ignored by formats without it).
        load_pose: read poses (ignored by formats without them).
        crop: optional box `(x0, y0, x1, y1)` in pixels of the stored frames, applied to frames, depth
            and K before resizing (e.g. C3VD's `(200, 180, 1150, 900)`).
        transform: optional `transform(sample) -> sample`, called last; it gets `color_aug` as copies of
            `color` and must keep every scale, K and depth consistent (``output="pyramid"`` only).
        output: ``"pyramid"`` (float pyramids) or ``"uint8"`` (frames for the training engine); see
            the module docstring.
        augment: the training augmentation to draw per sample: None or False (off), True (the
            published one), an :class:`~selfsup_depth.data.augmentation.AugmentConfig` or a mapping
            of its fields. The draws are applied by `selfsup_depth.engine.batch.prepare_batch`.
        cache_dir: a frame cache built for this data and size (:mod:`selfsup_depth.data.cache`):
            frames are read from it instead of decoding the files; depth and poses still come from
            the files.
        stereo: also read the other camera's frame of each target (frame id ``"s"``) and the
            ``stereo_T`` between the two (module docs); formats with a second camera only
            (:meth:`stereo_image_path`, :meth:`stereo_transform`).
        on_error: `"raise"` (default) fails on the first missing or corrupt file; `"skip"` logs a
            warning naming the file and the split line, drops lines with missing files at
            construction, and replaces a sample that fails to load by the next one that loads
            (whose ``"skipped"`` entry holds the errors of the samples it replaced, else ``""``).
        check_files: check at construction that every file of every line exists.

    Raises:
        FileNotFoundError: a missing root, split file or data file (with `on_error="raise"`), naming the
            file and the split line.
        ValueError: a bad argument, a malformed split line, an empty split, or `stereo` for a format
            without a second camera.
        selfsup_depth.data.cache.StaleCacheError: `cache_dir` was built from other files or at another size.

    Examples:
        A format whose frames are ``<root>/<folder>/<index>.png``:

        >>> import tempfile, cv2
        >>> class NumberedPNGs(FrameSequenceDataset):
        ...     def image_path(self, line, offset):
        ...         return self.root / line.folder / f"{line.frame + offset}.png"
        ...     def pixel_intrinsics(self, line, image_size):
        ...         return np.array([[50.0, 0.0, 20.0], [0.0, 50.0, 16.0], [0.0, 0.0, 1.0]])  # at 40x32
        >>> with tempfile.TemporaryDirectory() as tmp:
        ...     (Path(tmp) / "seq").mkdir()
        ...     for i in range(3):
        ...         _ = cv2.imwrite(f"{tmp}/seq/{i}.png", np.zeros((32, 40, 3), np.uint8))
        ...     sample = NumberedPNGs(tmp, ["seq 1"], height=16, width=20, num_scales=2)[0]
        >>> sorted(sample["color"]), sample["K"][1][0].tolist()  # K of the 10x8 level
        ([-1, 0, 1], [12.5, 0.0, 5.0])
    """

    has_depth: ClassVar[bool] = False
    has_pose: ClassVar[bool] = False
    has_stereo: ClassVar[bool] = False
    """Whether the format has a second camera (`stereo=True` then reads it)."""

    def __init__(
        self,
        root: str | os.PathLike,
        split: Split = None,
        *,
        height: int = 256,
        width: int = 320,
        frame_ids: Sequence[int] = (0, -1, 1),
        num_scales: int = 4,
        load_depth: bool = True,
        load_pose: bool = False,
        crop: tuple[int, int, int, int] | None = None,
        transform: Callable[[Sample], Sample] | None = None,
        on_error: str = "raise",
        check_files: bool = True,
        output: str = "pyramid",
        augment: bool | AugmentConfig | dict[str, Any] | None = None,
        cache_dir: str | os.PathLike | None = None,
        stereo: bool = False,
    ) -> None:
        if on_error not in ("raise", "skip"):
            raise ValueError(f"on_error: expected 'raise' or 'skip', got {on_error!r}")
        if num_scales < 1 or height // 2 ** (num_scales - 1) < 1 or width // 2 ** (num_scales - 1) < 1:
            raise ValueError(f"height, width, num_scales: {height}x{width} cannot make {num_scales} scales")
        frame_ids = tuple(int(f) for f in frame_ids)
        if 0 not in frame_ids or len(set(frame_ids)) != len(frame_ids):
            raise ValueError(f"frame_ids: expected distinct offsets including 0, got {frame_ids}")
        if crop is not None and (len(crop) != 4 or not (0 <= crop[0] < crop[2] and 0 <= crop[1] < crop[3])):
            raise ValueError(f"crop: expected (x0, y0, x1, y1) with x0 < x1 and y0 < y1, got {crop}")
        if transform is not None and not callable(transform):
            raise TypeError(f"transform: expected a callable sample -> sample, got {type(transform).__name__}")
        self.root = Path(root)
        if not self.root.is_dir():
            raise FileNotFoundError(f"data root {str(self.root)!r} does not exist or is not a folder")
        self.height, self.width, self.num_scales = int(height), int(width), int(num_scales)
        self.frame_ids = frame_ids
        if not isinstance(stereo, bool):
            raise TypeError(f"stereo: expected a bool, got {type(stereo).__name__}")
        if stereo and not self.has_stereo:
            raise ValueError(f"stereo: {type(self).__name__} has no second camera to read a stereo frame from")
        self.stereo = stereo
        self.sample_frame_ids: tuple[FrameId, ...] = (*frame_ids, STEREO_ID) if stereo else frame_ids
        """The frame ids of a sample: `frame_ids`, then ``"s"`` with `stereo`."""
        self.load_depth = bool(load_depth) and self.has_depth
        self.load_pose = bool(load_pose) and self.has_pose
        self.crop = None if crop is None else (int(crop[0]), int(crop[1]), int(crop[2]), int(crop[3]))
        self.transform = transform
        self.on_error = on_error
        self.output = "pyramid"
        self.augment: AugmentConfig | None = None
        self.frame_cache: FrameLookup | None = None
        self._read_order = (0, *(f for f in self.sample_frame_ids if f != 0))  # the target first: it sets the size
        self._line_paths: dict[tuple[str, int, str], list[tuple[FrameId, Path, str]]] = {}
        self.configure(output=output, augment=augment)
        self._bad: dict[int, str] = {}  # on_error="skip": the samples that failed to load, and why
        lines = self._parse_split(split)
        self.lines: list[SplitLine] = self._check_files(lines) if check_files else lines
        if not self.lines:
            raise ValueError(f"no usable samples under {str(self.root)!r} (split {split!r})")
        if cache_dir is not None:
            self.use_frame_cache(cache_dir)

    def configure(self, *, output: str | None = None, augment: Any = False) -> None:
        """Set the sample form (``output``) and the augmentation (see the class arguments); None keeps `output`."""
        if output is not None:
            if output not in OUTPUTS:
                raise ValueError(f"output: expected one of {OUTPUTS}, got {output!r}")
            if output == "uint8" and self.transform is not None:
                raise ValueError(
                    "transform: works on float pyramids (output='pyramid'); with output='uint8' "
                    "the engine builds the pyramids (use augment for the published augmentation)"
                )
            self.output = output
        self.augment = augment_config(augment, default=False)

    def use_frame_cache(self, cache_dir: str | os.PathLike) -> None:
        """Read the frames from the cache at `cache_dir`, after checking that it holds every frame of
        this dataset at its size, built from the same, unchanged files.

        Raises:
            FileNotFoundError: no cache at `cache_dir`.
            selfsup_depth.data.cache.StaleCacheError: a stale cache, or one that does not fit (says why).
        """
        cache = FrameCache(cache_dir)
        cache.check_dataset(self)
        self.frame_cache = cache
        self._line_paths.clear()

    # -- what a subclass provides -------------------------------------------------------------------

    def image_path(self, line: SplitLine, offset: int) -> Path:
        """The colour frame at `offset` from the line's frame."""
        raise NotImplementedError

    def pixel_intrinsics(self, line: SplitLine, image_size: tuple[int, int]) -> np.ndarray:
        """`(3, 3)` pixel K of the stored frames of `line`, whose size `(H, W)` is `image_size`."""
        raise NotImplementedError

    def depth_path(self, line: SplitLine) -> Path:
        """The ground-truth file of the target frame (formats with depth)."""
        raise NotImplementedError

    def read_depth(self, path: Path, line: SplitLine) -> tuple[np.ndarray, np.ndarray | None]:
        """Decode `path`: `(H, W)` float32 depth in the dataset's unit (0 or NaN = invalid), mask or None."""
        raise NotImplementedError

    def pose(self, line: SplitLine, offset: int) -> np.ndarray:
        """`(4, 4)` float64 `T_cam_from_world` of the frame at `offset` (formats with poses)."""
        raise NotImplementedError

    def stereo_image_path(self, line: SplitLine) -> Path:
        """The other camera's frame taken with the target of `line` (formats with `has_stereo`)."""
        raise NotImplementedError

    def stereo_transform(self, line: SplitLine) -> np.ndarray:
        """`(4, 4)` float64 `T_src_from_tgt` of the other camera of `line` (target: the line's camera),
        translation in the depth unit (formats with `has_stereo`)."""
        raise NotImplementedError

    def stereo_files(self, line: SplitLine) -> list[Path]:
        """The files `stereo_transform` reads for `line` (a calibration), checked at construction with `stereo`."""
        return []

    def extra_files(self, line: SplitLine) -> list[Path]:
        """Other files a line needs (calibration, pose files), checked at construction."""
        return []

    def extra_entries(self, line: SplitLine, image_size: tuple[int, int], box: tuple[int, int, int, int]) -> Sample:
        """Format-specific sample entries (e.g. an image mask); `box` is the crop `(x0, y0, x1, y1)`."""
        return {}

    def discover(self) -> list[SplitLine]:
        """Every usable line under the root, for `split=None`."""
        raise ValueError(f"{type(self).__name__}: this format needs a split (a file or a list of lines)")

    # -- helpers for subclasses ---------------------------------------------------------------------

    def lines_for_frames(self, folder: str, frames: Sequence[int], side: str = "l") -> list[SplitLine]:
        """Split lines for the frames of `folder` whose neighbours (`frame_ids`) are all in `frames`."""
        available = set(frames)
        return [
            SplitLine(folder, frame, side, "<discovered>", number, f"{folder} {frame} {side}")
            for number, frame in enumerate(sorted(available), start=1)
            if all(frame + offset in available for offset in self.frame_ids)
        ]

    # -- the machinery --------------------------------------------------------------------------------

    def _parse_split(self, split: Split) -> list[SplitLine]:
        if split is None:
            return self.discover()
        if isinstance(split, (str, os.PathLike)):
            return read_split_file(split)
        items = list(split)
        if all(isinstance(item, SplitLine) for item in items):
            return [item for item in items if isinstance(item, SplitLine)]  # all of them, typed as SplitLine
        if all(isinstance(item, str) for item in items):
            return parse_split_lines(item for item in items if isinstance(item, str))
        raise TypeError("split: expected a file path, a list of strings or a list of SplitLine")

    def frame_path(self, line: SplitLine, frame_id: FrameId) -> Path:
        """The frame file of `frame_id` of `line`: :meth:`image_path` at an offset, or the stereo frame (``"s"``)."""
        return self.stereo_image_path(line) if frame_id == STEREO_ID else self.image_path(line, int(frame_id))

    def line_frame_paths(self, line: SplitLine) -> list[tuple[FrameId, Path]]:
        """`(frame id, file)` of every frame a sample of `line` reads (`sample_frame_ids`)."""
        return [(frame_id, self.frame_path(line, frame_id)) for frame_id in self.sample_frame_ids]

    def required_files(self, line: SplitLine) -> list[Path]:
        """Every file `line` needs: its frames, its depth when loaded, the stereo files and :meth:`extra_files`."""
        files = [path for _, path in self.line_frame_paths(line)]
        if self.load_depth:
            files.append(self.depth_path(line))
        if self.stereo:
            files += self.stereo_files(line)
        return files + self.extra_files(line)

    def _check_files(self, lines: list[SplitLine]) -> list[SplitLine]:
        listings: dict[Path, set[str]] = {}

        def exists(path: Path) -> bool:
            # One directory listing per folder instead of one stat per file.
            names = listings.get(path.parent)
            if names is None:
                names = set(os.listdir(path.parent)) if path.parent.is_dir() else set()
                listings[path.parent] = names
            return path.name in names

        kept, dropped = [], []
        for line in lines:
            with naming_line(line):
                missing = next((path for path in self.required_files(line) if not exists(path)), None)
            if missing is None:
                kept.append(line)
                continue
            message = f"{describe_missing(missing)} [split line {line.describe()}]"
            if self.on_error == "raise":
                raise FileNotFoundError(message)
            dropped.append(message)
        if dropped:
            logger.warning(
                "skipping %d of %d split lines with missing files; first: %s", len(dropped), len(lines), dropped[0]
            )
        return kept

    def __len__(self) -> int:
        return len(self.lines)

    def __getitem__(self, index: int) -> Sample:
        if self.on_error == "raise":
            return self._load(index)
        skipped: list[str] = []  # what the returned sample stands in for: the trainer counts it
        for attempt in range(len(self)):
            candidate = (index + attempt) % len(self)
            if candidate not in self._bad:
                try:
                    sample = self._load(candidate)
                    sample[SKIPPED_KEY] = "\n".join(skipped)
                    return sample
                except (OSError, ValueError) as err:
                    self._bad[candidate] = str(err)
                    logger.warning("skipping sample %d: %s", candidate, err)
            skipped.append(self._bad[candidate])
        raise RuntimeError(f"{type(self).__name__}: no sample could be loaded (all {len(self)} failed)")

    def _load(self, index: int) -> Sample:
        line = self.lines[index]
        with naming_line(line):
            sample = self._build(line)
        draws = draw_augmentation(self.augment, index)
        if draws is not None:
            sample["augment"] = draws
        return self.transform(sample) if self.transform is not None else sample

    def frame_relpath(self, path: Path) -> str:
        """`path` relative to the root, in POSIX form: the key of a frame in a frame cache."""
        text, root = str(path), str(self.root) + os.sep
        if text.startswith(root):
            return text[len(root) :].replace(os.sep, "/")
        return Path(os.path.abspath(path)).as_posix()

    def line_crop(self, line: SplitLine, image_size: tuple[int, int]) -> tuple[int, int, int, int] | None:
        """The crop box `(x0, y0, x1, y1)` of one split line's frames, or `None` for the whole frame;
        the `crop` argument by default (a format may crop some sequences only)."""
        return self.crop

    def _crop_box(self, image_size: tuple[int, int], path: Path, line: SplitLine) -> tuple[int, int, int, int]:
        height, width = image_size
        crop = self.line_crop(line, image_size)
        if crop is None:
            return 0, 0, width, height
        x0, y0, x1, y1 = crop
        if x1 > width or y1 > height:
            raise ValueError(f"{str(path)!r}: crop {crop} does not fit the {height}x{width} frame")
        return x0, y0, x1, y1

    def _pyramid(self, frame: np.ndarray) -> dict[int, torch.Tensor]:
        pyramid = {0: uint8_to_float(frame, channels_first=True)}
        level = np.ascontiguousarray(frame.transpose(1, 2, 0))
        for scale in range(1, self.num_scales):
            level = resize_image(level, self.height // 2**scale, self.width // 2**scale)
            pyramid[scale] = uint8_to_float(level)
        return pyramid

    def _read_frames(
        self, line: SplitLine
    ) -> tuple[dict[FrameId, np.ndarray], dict[FrameId, str], tuple[int, int], Any]:
        """The `(3, height, width)` uint8 frames of `line` (from the cache or the files), their paths,
        the stored frame size and the crop box."""
        frames: dict[FrameId, np.ndarray] = {}
        paths: dict[FrameId, str] = {}
        image_size, box = (0, 0), (0, 0, 0, 0)
        key = (line.folder, line.frame, line.side)
        if key not in self._line_paths:  # per process, as the files of a line never change
            self._line_paths[key] = [(f, self.frame_path(line, f), "") for f in self._read_order]
            if self.frame_cache is not None:
                self._line_paths[key] = [(o, p, self.frame_relpath(p)) for o, p, _ in self._line_paths[key]]
        target_path = self._line_paths[key][0][1]
        for offset, path, relpath in self._line_paths[key]:
            cache = self.frame_cache
            if cache is not None:
                entry, stored = cache.lookup(relpath)
                size = entry.shape
            else:
                stored = read_bgr(path)
                size = stored.shape[:2]
            if offset == 0:
                image_size, box = size, self._crop_box(size, path, line)
            elif size != image_size:
                raise ValueError(
                    f"{str(path)!r}: frame is {size[0]}x{size[1]}, but the target "
                    f"{str(target_path)!r} is {image_size[0]}x{image_size[1]}"
                )
            if cache is not None and entry.box != box:
                raise ValueError(
                    f"{str(path)!r}: the frame cache {str(cache.folder)!r} holds it cropped to "
                    f"{entry.box}, the dataset crops it to {box}: rebuild the cache"
                )
            frames[offset] = stored if cache is not None else resized_frame(stored, box, self.height, self.width)
            paths[offset] = str(path)
        return frames, paths, image_size, box

    def _build(self, line: SplitLine) -> Sample:
        frames_u8, paths, image_size, box = self._read_frames(line)
        x0, y0, x1, y1 = box
        K_stored = np.asarray(self.pixel_intrinsics(line, image_size), dtype=np.float64)
        if K_stored.shape != (3, 3) or not np.isfinite(K_stored).all():
            raise ValueError(f"intrinsics of {line.folder!r}: expected a finite (3, 3) K, got shape {K_stored.shape}")
        # In NumPy, the same float64 then float32 arithmetic as `pixel_to_normalized_intrinsics` and
        # `intrinsics_for_scale`: a few tiny torch ops per scale cost more than reading a cached frame.
        K_norm64 = K_stored.copy()
        K_norm64[:2, 2] -= (x0, y0)
        K_norm64[0] /= x1 - x0
        K_norm64[1] /= y1 - y0
        K_norm_np = K_norm64.astype(np.float32)
        K_norm = torch.from_numpy(K_norm_np)
        K_stack = np.repeat(K_norm_np[None], self.num_scales, axis=0)
        for s in range(self.num_scales):
            K_stack[s, 0] *= self.width // 2**s
            K_stack[s, 1] *= self.height // 2**s
        if self.output == "pyramid":
            frames = {f: self._pyramid(frames_u8[f]) for f in self.sample_frame_ids}
            images: Sample = {"color": frames, "color_aug": frames}
        else:
            images = {"color_uint8": {f: torch.from_numpy(frames_u8[f]) for f in self.sample_frame_ids}}
        sample: Sample = {
            **images,
            "K": intrinsics_entry(torch.from_numpy(K_stack), self.output),
            "K_norm": K_norm,
            "paths": paths,
            "sequence": line.folder,
            "frame_index": line.frame,
            "side": line.side,
        }
        if self.transform is not None:
            sample["color_aug"] = {f: {s: t.clone() for s, t in levels.items()} for f, levels in frames.items()}
        sample.update(self.extra_entries(line, image_size, box))
        if self.stereo:
            stereo_T = np.asarray(self.stereo_transform(line), dtype=np.float64)
            if stereo_T.shape != (4, 4) or not np.isfinite(stereo_T).all():
                raise ValueError(f"stereo_T of {line.folder!r}: expected a finite 4x4 transform, got {stereo_T.shape}")
            sample["stereo_T"] = torch.from_numpy(stereo_T.astype(np.float32))
        if self.load_depth:
            sample.update(self.depth_sample(line, image_size, box, K_norm))
        if self.load_pose:
            sample.update(self.pose_sample(line))
        return sample

    def depth_sample(
        self, line: SplitLine, image_size: tuple[int, int], box: tuple[int, int, int, int], K_norm: torch.Tensor
    ) -> Sample:
        """The `depth_gt` (and `depth_mask`, `depth_path`) entries of a sample, cropped like the frames."""
        path = self.depth_path(line)
        depth, mask = self.read_depth(path, line)
        if depth.shape != tuple(image_size):
            raise ValueError(
                f"{str(path)!r}: depth is {depth.shape[0]}x{depth.shape[1]}, but the frame "
                f"{str(self.image_path(line, 0))!r} is {image_size[0]}x{image_size[1]}"
            )
        depth = np.nan_to_num(depth.astype(np.float32, copy=False), nan=0.0, posinf=0.0, neginf=0.0)
        depth[depth < 0] = 0.0
        x0, y0, x1, y1 = box
        entries: Sample = {"depth_gt": torch.from_numpy(np.ascontiguousarray(depth[None, y0:y1, x0:x1]))}
        if mask is not None:
            entries["depth_mask"] = torch.from_numpy(np.ascontiguousarray(mask[None, y0:y1, x0:x1], dtype=bool))
        entries["depth_path"] = str(path)
        return entries

    def pose_sample(self, line: SplitLine) -> Sample:
        """`T_cam_from_world` of the target and `T_src_from_tgt` of each source frame."""
        poses = {offset: np.asarray(self.pose(line, offset), dtype=np.float64) for offset in self.frame_ids}
        world_from_target = np.linalg.inv(poses[0])
        entries: Sample = {"T_cam_from_world": torch.from_numpy(poses[0].astype(np.float32))}
        if len(self.frame_ids) > 1:
            entries["T_src_from_tgt"] = {
                offset: torch.from_numpy((poses[offset] @ world_from_target).astype(np.float32))
                for offset in self.frame_ids
                if offset != 0
            }
        return entries
