"""A frame cache: every frame decoded once, resized, and stored as uint8 in one memory-mapped file.

Decoding a 1280x1024 PNG costs far more than the rest of a training sample, and a training run
decodes every frame once per epoch and per neighbour. :func:`build_frame_cache` (the
``selfsup-depth cache`` command) decodes each frame of one or more loaders once, crops and resizes it
exactly as the loader does (:func:`resized_frame`: `cv2.INTER_AREA` when
shrinking, `cv2.INTER_LINEAR` when enlarging), and writes::

    <cache>/frames.u8       (N, 3, H, W) uint8 RGB, row-major, read with numpy.memmap
    <cache>/manifest.json   format, library version, data root, size (H, W), and per frame its
                            path (relative to the root), file size in bytes, modification time (ns),
                            stored size and crop box

A loader given ``cache_dir`` (`FrameSequenceDataset`, so SCARED, the synthetic SCARED layout written
by ``selfsup-depth render``, the SfM clips and the other formats, and ``create_dataset(...,
cache_dir=...)``) reads the frames from the memory map. Ground-truth depth and poses are always read
from the original files (depth at its full resolution).

Validity: opening a cache for a dataset checks that it was written by this format and library
version, from the same data root, at the dataset's size, and that it holds every frame the dataset
reads, each with the file size and modification time it had when cached; anything else raises
:class:`StaleCacheError`, which says what changed and how to rebuild. A build writes into a
temporary sibling folder and renames it into place only when complete, so a build that fails or is
killed leaves nothing at the cache path (a later build removes the leftovers of killed ones).
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import errno
import json
import logging
import multiprocessing
import os
import shutil
import tempfile
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from selfsup_depth import __version__
from selfsup_depth.atomic import check_space, disk_full_errors
from selfsup_depth.data.io import read_bgr, resize_image

if TYPE_CHECKING:
    from selfsup_depth.data.base import FrameSequenceDataset

__all__ = [
    "CACHE_FORMAT",
    "CachedFrame",
    "FrameCache",
    "FrameLookup",
    "StaleCacheError",
    "build_frame_cache",
    "cache_frames",
    "resized_frame",
]

logger = logging.getLogger(__name__)

CACHE_FORMAT = 1
"""Version of the on-disk layout; a cache of another format is refused."""

_MANIFEST, _FRAMES = "manifest.json", "frames.u8"
_CHUNK = 32  # frames per job of a parallel build


class FrameLookup(Protocol):
    """Anything the loaders can read stored frames from: a :class:`FrameCache`, or frames decoded once."""

    folder: Path

    def lookup(self, relpath: str) -> tuple[Any, np.ndarray]:
        """The entry of the frame at `relpath` (with its ``shape``) and its `(3, H, W)` uint8 pixels."""
        ...


def resized_frame(image_bgr: np.ndarray, box: tuple[int, int, int, int], height: int, width: int) -> np.ndarray:
    """A stored frame as the loaders use it: cropped to `box` `(x0, y0, x1, y1)`, resized to `height x width`
    (:func:`~selfsup_depth.data.io.resize_image`), as a `(3, height, width)` uint8 RGB array.

    Examples:
        >>> resized_frame(np.zeros((32, 40, 3), np.uint8), (0, 0, 40, 32), 16, 20).shape
        (3, 16, 20)
    """
    x0, y0, x1, y1 = box
    small = resize_image(image_bgr[y0:y1, x0:x1], height, width)
    return np.ascontiguousarray(small[:, :, ::-1].transpose(2, 0, 1))


class StaleCacheError(ValueError):
    """A frame cache that does not match the data it is used for (changed files, size, version, root)."""


@dataclasses.dataclass(frozen=True)
class CachedFrame:
    """One cached frame: its source file (relative to the root) as it was when cached."""

    path: str
    bytes: int
    mtime_ns: int
    shape: tuple[int, int]
    box: tuple[int, int, int, int]


def _stat(path: Path) -> tuple[int, int]:
    info = path.stat()
    return info.st_size, info.st_mtime_ns


def _rebuild_hint(folder: Path, manifest: dict[str, Any]) -> str:
    height, width = manifest.get("size", ("H", "W"))
    stereo = " --stereo" if manifest.get("stereo") else ""
    return (
        f"rebuild it: selfsup-depth cache --data {manifest.get('data', 'NAME')} --data-root "
        f"{manifest.get('root', 'ROOT')} --size {height}x{width}{stereo} --out {folder}"
    )


class FrameCache:
    """A frame cache opened for reading (see the module docstring).

    The memory map is opened on first read in each process, so the object pickles cheaply into
    DataLoader workers.

    Args:
        folder: the cache folder (holding ``manifest.json`` and ``frames.u8``).

    Raises:
        FileNotFoundError: no complete cache at `folder`.
        StaleCacheError: a cache of another format or library version, or a frame file of the wrong size.
    """

    def __init__(self, folder: str | os.PathLike) -> None:
        self.folder = Path(folder)
        manifest_path = self.folder / _MANIFEST
        if not manifest_path.is_file():
            raise FileNotFoundError(
                f"cache_dir: no frame cache at {str(self.folder)!r} (no {_MANIFEST}; build one "
                "with selfsup-depth cache)"
            )
        try:
            manifest = json.loads(manifest_path.read_text(encoding="utf-8"))
            frames = [
                CachedFrame(f["path"], int(f["bytes"]), int(f["mtime_ns"]), tuple(f["shape"]), tuple(f["box"]))
                for f in manifest["frames"]
            ]
            height, width = (int(v) for v in manifest["size"])
        except (json.JSONDecodeError, KeyError, TypeError, ValueError) as err:
            raise StaleCacheError(f"cache_dir: {str(manifest_path)!r} is not a frame-cache manifest ({err})") from None
        hint = _rebuild_hint(self.folder, manifest)
        found = (manifest.get("format"), manifest.get("library_version"))
        if found != (CACHE_FORMAT, __version__):
            raise StaleCacheError(
                f"cache_dir: {str(self.folder)!r} was written by format {found[0]} of selfsup_depth "
                f"{found[1]}, this is format {CACHE_FORMAT} of {__version__}; {hint}"
            )
        self.manifest, self.frames, self.size = manifest, frames, (height, width)
        self.root = str(manifest["root"])
        self.rows = {frame.path: row for row, frame in enumerate(frames)}
        expected = len(frames) * 3 * height * width
        frames_file = self.folder / _FRAMES
        actual = frames_file.stat().st_size if frames_file.is_file() else -1
        if actual != expected:
            raise StaleCacheError(
                f"cache_dir: {str(frames_file)!r} holds {actual} bytes, the manifest needs {expected}; {hint}"
            )
        self._memmap: np.ndarray | None = None

    def __getstate__(self) -> dict[str, Any]:
        return {**self.__dict__, "_memmap": None}

    def __len__(self) -> int:
        return len(self.frames)

    @property
    def hint(self) -> str:
        """How to rebuild this cache (for error messages)."""
        return _rebuild_hint(self.folder, self.manifest)

    def array(self) -> np.ndarray:
        """The read-only `(N, 3, H, W)` uint8 memory map of all frames."""
        if self._memmap is None:
            shape = (len(self.frames), 3, *self.size)
            # a plain ndarray view: slicing an np.memmap subclass costs more than copying a small frame
            self._memmap = np.memmap(self.folder / _FRAMES, dtype=np.uint8, mode="r", shape=shape).view(np.ndarray)
        return self._memmap

    def lookup(self, relpath: str) -> tuple[CachedFrame, np.ndarray]:
        """The entry of the frame at `relpath` and a copy of its `(3, H, W)` uint8 pixels.

        Raises:
            StaleCacheError: the frame is not in the cache.
        """
        row = self.rows.get(relpath)
        if row is None:
            raise StaleCacheError(f"cache_dir: {str(self.folder)!r} has no frame {relpath!r}; {self.hint}")
        return self.frames[row], np.array(self.array()[row])

    def check_sources(self, paths: Sequence[str] | None = None) -> None:
        """Check that the source files of `paths` (relative; all when None) are unchanged since caching.

        Raises:
            StaleCacheError: naming the first changed or missing file and how many changed.
        """
        root = Path(self.root)
        changed: list[str] = []
        for relpath in self.rows if paths is None else paths:
            frame = self.frames[self.rows[relpath]]
            path = root / frame.path
            try:
                now = _stat(path)
            except OSError:
                changed.append(f"{str(path)!r} is missing")
                continue
            if now != (frame.bytes, frame.mtime_ns):
                changed.append(
                    f"{str(path)!r} changed (size {frame.bytes} -> {now[0]} bytes, modified "
                    f"{frame.mtime_ns} -> {now[1]} ns)"
                )
        if changed:
            raise StaleCacheError(
                f"cache_dir: {str(self.folder)!r} is stale: {len(changed)} source frame(s) "
                f"changed since it was built, first {changed[0]}; {self.hint}"
            )

    def check_dataset(self, dataset: FrameSequenceDataset) -> None:
        """Check that this cache can stand in for `dataset`'s frames (see the module docstring).

        Raises:
            StaleCacheError: another root or size, a missing frame, or a changed source file.
        """
        root = Path(os.path.abspath(dataset.root)).as_posix()
        if root != self.root:
            raise StaleCacheError(
                f"cache_dir: {str(self.folder)!r} was built from {self.root!r}, the dataset reads {root!r}; {self.hint}"
            )
        if self.size != (dataset.height, dataset.width):
            raise StaleCacheError(
                f"cache_dir: {str(self.folder)!r} holds {self.size[0]}x{self.size[1]} frames, the "
                f"dataset is {dataset.height}x{dataset.width}; build a cache at that size"
            )
        needed = list(dict.fromkeys(relpath for relpath, _ in cache_frames(dataset)))
        missing = [relpath for relpath in needed if relpath not in self.rows]
        if missing:
            stereo = getattr(dataset, "stereo", False) and not self.manifest.get("stereo")
            hint = _rebuild_hint(self.folder, {**self.manifest, "stereo": True}) if stereo else self.hint
            raise StaleCacheError(
                f"cache_dir: {str(self.folder)!r} lacks {len(missing)} of the dataset's "
                f"{len(needed)} frames, first {missing[0]!r}"
                + (" (the dataset reads the stereo view, the cache holds none)" if stereo else "")
                + f"; {hint}"
            )
        self.check_sources(needed)


def cache_frames(dataset: FrameSequenceDataset) -> list[tuple[str, Any]]:
    """`(relative path, split line)` of every frame `dataset` reads, in order, with repeats."""
    return [(dataset.frame_relpath(path), line) for line in dataset.lines for _, path in dataset.line_frame_paths(line)]


_BUILD_DATASETS: list[FrameSequenceDataset] = []  # the datasets of the build, in each worker process


def _set_build_datasets(datasets: list[FrameSequenceDataset]) -> None:
    _BUILD_DATASETS[:] = datasets


def _fill_rows(frames_file: str, shape: tuple[int, ...], jobs: list[tuple[int, str, int, int]]) -> list[tuple]:
    """Decode, crop, resize and store the frames of `jobs` `(row, path, dataset, line)` into the memory
    map; returns `(row, stored size, crop box)` of each."""
    memmap = np.memmap(frames_file, dtype=np.uint8, mode="r+", shape=shape)
    results = []
    for row, path, which, line_index in jobs:
        dataset = _BUILD_DATASETS[which]
        image = read_bgr(path)
        size = (int(image.shape[0]), int(image.shape[1]))
        box = dataset._crop_box(size, Path(path), dataset.lines[line_index])
        memmap[row] = resized_frame(image, box, shape[2], shape[3])
        results.append((row, size, box))
    memmap.flush()
    return results


def _remove_leftovers(out: Path) -> None:
    """Delete the temporary folders of builds of `out` whose process is gone (killed builds)."""
    for stale in out.parent.glob(f".{out.name}.tmp-*"):
        try:
            pid = int(stale.name.removeprefix(f".{out.name}.tmp-").split("-")[0])
            os.kill(pid, 0)
        except (ValueError, ProcessLookupError):
            logger.warning("removing %s: a frame-cache build that did not finish", stale)
            shutil.rmtree(stale, ignore_errors=True)
        except PermissionError:  # a live process of another user
            continue


def build_frame_cache(
    datasets: FrameSequenceDataset | Sequence[FrameSequenceDataset],
    out: str | os.PathLike,
    *,
    data: str = "NAME",
    overwrite: bool = False,
    workers: int = 1,
    progress: Callable[[int, int], None] | None = None,
) -> Path:
    """Cache every frame of `datasets` (one root and one size) at `out`; see the module docstring.

    An existing frame cache at `out` is replaced (only once the new one is complete); another
    folder is replaced only with `overwrite`.

    Args:
        datasets: loaders of the same root and output size (e.g. the train, val and test splits).
        out: the cache folder to create.
        data: the dataset's ``--data`` name, recorded for the rebuild hint of error messages.
        overwrite: replace `out` even if it is not a frame cache.
        workers: decoding processes (>= 1).
        progress: called as `progress(frames_done, frames_total)`.

    Returns:
        `out` as a `Path`.

    Raises:
        ValueError: no dataset, datasets of different roots or sizes, or a bad `workers`.
        FileExistsError: `out` exists, is not a frame cache, and `overwrite` is False.
        FileNotFoundError, ValueError: a frame that cannot be read (nothing is left at `out`).
        selfsup_depth.atomic.DiskFullError: the disk cannot hold the frames (refused before
            decoding when the free space is already too small); nothing is left at `out`, and a
            cache that was there is intact.
    """
    from selfsup_depth.data.base import FrameSequenceDataset

    datasets = [datasets] if isinstance(datasets, FrameSequenceDataset) else list(datasets)
    if not datasets or not all(isinstance(d, FrameSequenceDataset) for d in datasets):
        raise ValueError("datasets: expected one or more FrameSequenceDataset")
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ValueError(f"workers: expected an integer >= 1, got {workers!r}")
    roots = {Path(os.path.abspath(d.root)).as_posix() for d in datasets}
    sizes = {(d.height, d.width) for d in datasets}
    if len(roots) != 1 or len(sizes) != 1:
        raise ValueError(
            f"datasets: expected one root and one size, got roots {sorted(roots)} and sizes {sorted(sizes)}"
        )
    (root,), ((height, width),) = roots, sizes
    out = Path(out)
    if out.exists() and not (out / _MANIFEST).is_file() and any(out.iterdir()) and not overwrite:
        raise FileExistsError(f"out: {str(out)!r} exists and is not a frame cache (pass overwrite=True to replace it)")

    jobs: dict[str, tuple[int, str, int, int]] = {}
    for which, dataset in enumerate(datasets):
        for line_index, line in enumerate(dataset.lines):
            for _, path in dataset.line_frame_paths(line):
                relpath = dataset.frame_relpath(path)
                if relpath not in jobs:
                    jobs[relpath] = (len(jobs), str(Path(root) / relpath), which, line_index)
    out.parent.mkdir(parents=True, exist_ok=True)
    _remove_leftovers(out)
    size_bytes = len(jobs) * 3 * height * width
    check_space(out, size_bytes)  # refused before decoding anything; the old cache (if any) stays
    with disk_full_errors(out, needed=size_bytes):
        _build(out, root, data, jobs, datasets, (height, width), workers, progress)
    logger.info("cached %d frames at %dx%d in %s", len(jobs), height, width, out)
    return out


def _allocate(path: str, size: int) -> None:
    """Create `path` with `size` zero bytes reserved on disk (a memory map of a sparse file would die
    of SIGBUS, not raise, when the disk fills while its pages are written)."""
    with open(path, "wb") as handle:
        try:
            os.posix_fallocate(handle.fileno(), 0, max(size, 1))
        except OSError as err:
            if err.errno in (errno.ENOSPC, errno.EDQUOT):
                raise
            handle.truncate(size)  # a file system without fallocate
        except AttributeError:  # pragma: no cover (no posix_fallocate on this platform)
            handle.truncate(size)


def _build(
    out: Path,
    root: str,
    data: str,
    jobs: dict[str, tuple[int, str, int, int]],
    datasets: list[FrameSequenceDataset],
    size: tuple[int, int],
    workers: int,
    progress: Callable[[int, int], None] | None,
) -> None:
    """Write the cache into a temporary sibling of `out`, then rename it into place."""
    height, width = size
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.tmp-{os.getpid()}-", dir=out.parent))
    try:
        # stat before decoding: a file that changes during the build reads as stale afterwards
        stats = [_stat(Path(path)) for _, path, _, _ in jobs.values()]
        shape = (len(jobs), 3, height, width)
        frames_file = str(tmp / _FRAMES)
        _allocate(frames_file, int(np.prod(shape)))
        geometry = _run_jobs(frames_file, shape, list(jobs.values()), datasets, workers, progress)
        entries = [
            {
                "path": relpath,
                "bytes": stat[0],
                "mtime_ns": stat[1],
                "shape": list(geometry[row][0]),
                "box": list(geometry[row][1]),
            }
            for (relpath, (row, *_)), stat in zip(jobs.items(), stats, strict=True)
        ]
        manifest = {
            "format": CACHE_FORMAT,
            "library_version": __version__,
            "data": data,
            "root": root,
            "size": [height, width],
            "stereo": any(getattr(d, "stereo", False) for d in datasets),
            "layout": "(N, 3, H, W) uint8 RGB",
            "interpolation": "cv2.INTER_AREA when shrinking, cv2.INTER_LINEAR when enlarging",
            "frames": entries,
        }
        (tmp / _MANIFEST).write_text(json.dumps(manifest), encoding="utf-8")
        if out.exists():
            old = Path(tempfile.mkdtemp(prefix=f".{out.name}.old-", dir=out.parent))
            os.replace(out, old / out.name)
            os.replace(tmp, out)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def _run_jobs(
    frames_file: str,
    shape: tuple[int, ...],
    jobs: list,
    datasets: list,
    workers: int,
    progress: Callable[[int, int], None] | None,
) -> dict[int, tuple]:
    """Run the decoding jobs here (`workers` 1) or in `workers` processes; `{row: (size, box)}`."""
    chunks = [jobs[start : start + _CHUNK] for start in range(0, len(jobs), _CHUNK)]
    geometry: dict[int, tuple] = {}

    def collect(results: list[tuple]) -> None:
        geometry.update({row: (size, box) for row, size, box in results})
        if progress is not None:
            progress(len(geometry), len(jobs))

    if workers == 1:
        _set_build_datasets(datasets)
        try:
            for chunk in chunks:
                collect(_fill_rows(frames_file, shape, chunk))
        finally:
            _set_build_datasets([])
        return geometry
    context = multiprocessing.get_context("spawn")
    with concurrent.futures.ProcessPoolExecutor(
        max_workers=workers, mp_context=context, initializer=_set_build_datasets, initargs=(datasets,)
    ) as pool:
        for results in pool.map(_fill_rows, *zip(*[(frames_file, shape, chunk) for chunk in chunks], strict=True)):
            collect(results)
    return geometry
