r"""Write synthetic sequences in the SCARED layout of AF-SfMLearner, so the SCARED loader reads them.

The layout is the one AF-SfMLearner's SCARED tools produce from the released videos (see
`docs/data/datasets.md`): for sequence `s = 0..N-1`, written as `dataset{s+1}/keyframe1`, with frames
numbered from 1 as `ffmpeg` numbers them:

```
root/
  dataset1/keyframe1/image_02/data/0000000001.png                        left RGB, 8-bit
  dataset1/keyframe1/image_02/data/groundtruth/scene_points000000.tiff   float32 X, Y, Z (mm)
  dataset1/keyframe1/image_02/data/frame_data/frame_data000000.json      {"camera-pose": 4x4, ...}
  ...
  splits/train_files.txt, val_files.txt, test_files.txt                  "datasetX/keyframe1<TAB>frame<TAB>l"
  synthetic.json                                                          seed, size, config, conventions
```

- **Index offset.** Image `%010d.png` of frame `k` (1-based) goes with `scene_points%06d.tiff` and
  `frame_data%06d.json` of index `k - 1`, exactly as in the AF layout.
- **Scene points.** A float32 3-channel TIFF of shape `(2H, W, 3)`: rows `0..H-1` hold the left
  view's points `(X, Y, Z)` in mm in the left camera frame; rows `H..2H-1` hold the right view's
  in the right camera frame with a stereo camera, and are zeros (unknown, the convention of
  SCARED's interpolated sequences) without one. The channels are X, Y, Z **in file order**: OpenCV
  swaps the first and third channels on write and on read, so the array is handed to `cv2.imwrite`
  as (Z, Y, X) and `cv2.imread(path, cv2.IMREAD_UNCHANGED)` (or flag 3) returns (Z, Y, X) again,
  `[:, :, 0]` being Z as in AF-SfMLearner's `export_gt_depth.py`, while `tifffile` returns (X, Y, Z).
- **Stereo** (``stereo_baseline_mm``). A rectified right camera, `stereo_baseline_mm` along the
  left camera's +x with its orientation and K: frames in ``image_03/data/`` (same names), its
  exact depth in the scene points' bottom half, and the keyframe's ``endoscope_calibration.yaml``
  (OpenCV YAML as SCARED writes it: ``M1 = M2 = K``, ``D1 = D2 = 0``, ``R = I``,
  ``T = (-stereo_baseline_mm, 0, 0)``, so ``X_right = R X_left + T``); ``camera-calibration`` of
  each ``frame_data`` holds the same. The right camera's noise has its own seed.
- **Camera pose.** `camera-pose` is `T_cam_from_keyframe = T_cam_from_world[k] @
  inv(T_cam_from_world[0])` (float64, mm): it maps points of the first frame's camera (the
  keyframe) into frame `k`'s camera, as scared_toolkit applies it to the keyframe point cloud.
  So `pose[k] @ inv(pose[k-1])` (AF-SfMLearner's `export_gt_pose.py`) is `T_src_from_tgt` with
  source `k` and target `k-1`. `camera-calibration` holds `KL = KR` (pixels of the written
  images), zero distortion and `R = I`, `T = 0` (the stereo `T` with a right camera).
- **Splits.** Every frame with both neighbours (`2..M-1`), side `l`, tab-separated. With one
  sequence all three splits use it; with two, train uses the first and val = test the second;
  with more, test is the last sequence (the last `test_sequences`), val the one before, train the others.
- **Atomic.** Everything is written into a temporary folder next to `root`, which is renamed to
  `root` at the end; on any error it is removed, so a failure leaves nothing half-written.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import logging
import os
import shutil
import tempfile
from collections.abc import Callable
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from pathlib import Path

import cv2
import numpy as np
import torch

from selfsup_depth import __version__
from selfsup_depth.data.scared import CALIBRATION_FILE, SCARED_BASELINE_MM
from selfsup_depth.data.synthetic.config import LumenConfig, check_config, check_int, check_size
from selfsup_depth.data.synthetic.render import LumenScene, derive_seed
from selfsup_depth.geometry import invert_transform, normalized_to_pixel_intrinsics

__all__ = ["SCARED_BASELINE_MM", "calibration_yaml", "scared_camera_pose", "scene_points", "write_scared"]

logger = logging.getLogger(__name__)


def scared_camera_pose(T_cam_from_world: torch.Tensor) -> torch.Tensor:
    """SCARED's `camera-pose` of every frame: `T_cam_from_world[k] @ inv(T_cam_from_world[0])`.

    Args:
        T_cam_from_world: `(N, 4, 4)` camera poses, mm.

    Returns:
        `(N, 4, 4)` float64; the first is the identity.

    Examples:
        >>> T = torch.eye(4, dtype=torch.float64).repeat(2, 1, 1)
        >>> T[:, 2, 3] = torch.tensor([5.0, 3.0])
        >>> scared_camera_pose(T)[1, 2, 3].item()
        -2.0
    """
    T = T_cam_from_world.to(torch.float64)
    poses = T @ invert_transform(T[:1])[0]
    poses[0] = torch.eye(4, dtype=torch.float64)  # exactly, not up to rounding
    return poses


def _points(depth: torch.Tensor, K: torch.Tensor) -> np.ndarray:
    """`(H, W, 3)` float32 X, Y, Z in mm of a z-depth `(1, H, W)` seen with pixel K `(3, 3)`."""
    _, height, width = depth.shape
    z = depth[0].double().cpu().numpy()
    Kd = K.double().cpu().numpy()
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    points = np.zeros((height, width, 3), np.float32)
    points[:, :, 0] = (u - Kd[0, 2]) / Kd[0, 0] * z
    points[:, :, 1] = (v - Kd[1, 2]) / Kd[1, 1] * z
    points[:, :, 2] = depth[0].float().cpu().numpy()  # exactly the rendered float32 depth
    return points


def scene_points(depth: torch.Tensor, K: torch.Tensor, right_depth: torch.Tensor | None = None) -> np.ndarray:
    """The SCARED scene-points image of one frame: `(2H, W, 3)` float32 X, Y, Z in mm, the left view
    on top (left camera frame), the right view below (right camera frame; zeros, unknown, without one).

    Args:
        depth: z-depth `(1, H, W)`, mm.
        K: pixel intrinsics `(3, 3)` (of both cameras).
        right_depth: the right camera's z-depth `(1, H, W)`, mm, or None.

    Examples:
        >>> K = torch.tensor([[2.0, 0.0, 1.0], [0.0, 2.0, 1.0], [0.0, 0.0, 1.0]])
        >>> points = scene_points(torch.full((1, 2, 3), 4.0), K)
        >>> points.shape, points[0, 0].tolist(), points[2:].max().item()
        ((4, 3, 3), [-2.0, -2.0, 4.0], 0.0)
    """
    height = depth.shape[1]
    points = np.zeros((2 * height, depth.shape[2], 3), np.float32)
    points[:height] = _points(depth, K)
    if right_depth is not None:
        points[height:] = _points(right_depth, K)
    return points


def calibration_yaml(K: torch.Tensor, baseline_mm: float) -> str:
    """SCARED's ``endoscope_calibration.yaml`` of a rectified pair: `M1 = M2 = K`, no distortion,
    `R = I`, `T = (-baseline_mm, 0, 0)` mm (OpenCV FileStorage YAML, as SCARED's files are).

    Examples:
        >>> text = calibration_yaml(torch.eye(3), 4.0)
        >>> text.splitlines()[0], "data: [ -4.0, 0.0, 0.0 ]" in text
        ('%YAML:1.0', True)
    """

    def matrix(name: str, values: np.ndarray) -> str:
        rows, cols = values.shape
        data = ", ".join(repr(float(v)) for v in values.reshape(-1))
        return f"{name}: !!opencv-matrix\n   rows: {rows}\n   cols: {cols}\n   dt: d\n   data: [ {data} ]\n"

    Kd = K.double().cpu().numpy()
    T = np.array([[-float(baseline_mm)], [0.0], [0.0]])
    parts = [("M1", Kd), ("D1", np.zeros((1, 5))), ("M2", Kd), ("D2", np.zeros((1, 5))), ("R", np.eye(3)), ("T", T)]
    return "%YAML:1.0\n---\n" + "".join(matrix(name, values) for name, values in parts)


def _split_lines(num_sequences: int, num_frames: int, test_sequences: int = 1) -> dict[str, list[str]]:
    folders = [f"dataset{s + 1}/keyframe1" for s in range(num_sequences)]
    if num_sequences == 1:
        parts = {"train": folders, "val": folders, "test": folders}
    elif num_sequences == 2:
        parts = {"train": folders[:1], "val": folders[1:], "test": folders[1:]}
    else:
        n = test_sequences
        parts = {"train": folders[: -n - 1], "val": folders[-n - 1 : -n], "test": folders[-n:]}
    return {
        name: [f"{folder}\t{frame}\tl" for folder in chosen for frame in range(2, num_frames)]
        for name, chosen in parts.items()
    }


def _write_image(path: Path, image: torch.Tensor) -> None:
    rgb = (image.clamp(0, 1) * 255).round().to(torch.uint8).permute(1, 2, 0).cpu().numpy()
    if not cv2.imwrite(str(path), np.ascontiguousarray(rgb[:, :, ::-1])):
        raise OSError(f"could not write {path}")


def _write_frame(
    data: Path,
    frame: int,
    image: torch.Tensor,
    depth: torch.Tensor,
    K: torch.Tensor,
    pose,
    right: tuple[torch.Tensor, torch.Tensor, float] | None = None,
) -> None:
    """Write frame `frame` of the left camera (and with `right` = (image, depth, baseline) the right's)."""
    _write_image(data / f"{frame + 1:010d}.png", image)
    if right is not None:
        _write_image(data.parent.parent / "image_03" / "data" / f"{frame + 1:010d}.png", right[0])
    points = scene_points(depth, K, None if right is None else right[1])
    path = data / "groundtruth" / f"scene_points{frame:06d}.tiff"
    # OpenCV writes channel 2 first: hand it (Z, Y, X) so that the file holds X, Y, Z.
    if not cv2.imwrite(str(path), np.ascontiguousarray(points[:, :, ::-1])):
        raise OSError(f"could not write {path}")
    K_list = K.double().tolist()
    record = {
        "camera-pose": pose.tolist(),
        "camera-calibration": {
            "KL": K_list, "KR": K_list, "DL": [0.0] * 5, "DR": [0.0] * 5,
            "R": np.eye(3).tolist(), "T": [0.0 if right is None else -right[2], 0.0, 0.0],
        },
    }  # fmt: skip
    (data / "frame_data" / f"frame_data{frame:06d}.json").write_text(json.dumps(record))


_worker_scenes: dict[tuple, LumenScene] = {}


def _init_worker() -> None:
    torch.set_num_threads(1)  # one process per core: the renderer's ops are too small to share a core


def _render_and_write(
    data: Path,
    scene: LumenScene,
    size: tuple[int, int],
    frames: range,
    after_frame: Callable[[], None] | None = None,
    baseline_mm: float | None = None,
) -> int:
    """Render `frames` of `scene` (with `baseline_mm`, the right camera's too) and write them under
    `data`, calling `after_frame()` after each; returns how many were written."""
    K = scene.intrinsics(*size)
    poses = scared_camera_pose(scene.T_cam_from_world)
    for frame in frames:
        image, depth = scene.render(frame, *size)
        right = None
        if baseline_mm is not None:
            right = (*scene.render(frame, *size, baseline_mm=baseline_mm), baseline_mm)
        _write_frame(data, frame, image, depth, K, poses[frame], right)
        if after_frame is not None:
            after_frame()
    return len(frames)


def _worker_job(
    data: Path,
    num_frames: int,
    scene_seed: int,
    config: LumenConfig,
    size: tuple[int, int],
    frames: range,
    baseline_mm: float | None = None,
) -> int:
    """A pool worker's job: the frames of one scene, built once per worker and kept for its next chunk."""
    key = (num_frames, scene_seed, repr(config))
    if key not in _worker_scenes:
        _worker_scenes.clear()
        _worker_scenes[key] = LumenScene(num_frames, scene_seed, config)
    return _render_and_write(data, _worker_scenes[key], size, frames, baseline_mm=baseline_mm)


def _run_in_pool(jobs: list[tuple], workers: int, progress, total: int) -> int:
    """Run the render jobs in `workers` processes; the first error cancels the rest and is raised."""
    import multiprocessing

    done = 0
    # fork shares the parent's modules at no cost; where a platform has no fork, spawn (every job's
    # arguments pickle).
    method = "fork" if "fork" in multiprocessing.get_all_start_methods() else "spawn"
    with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context(method), initializer=_init_worker) as pool:
        pending = {pool.submit(_worker_job, *job) for job in jobs}
        try:
            while pending:
                finished, pending = wait(pending, return_when=FIRST_COMPLETED)
                for future in finished:
                    done += future.result()  # re-raises a worker's error here
                    if progress is not None:
                        progress(done, total)
        except BaseException:
            for future in pending:
                future.cancel()
            raise
    return done


def write_scared(
    root: str | os.PathLike,
    num_sequences: int = 1,
    num_frames: int = 20,
    size: tuple[int, int] = (256, 320),
    seed: int = 0,
    config: LumenConfig | None = None,
    *,
    overwrite: bool = False,
    progress: Callable[[int, int], None] | None = None,
    test_sequences: int = 1,
    workers: int = 1,
    stereo_baseline_mm: float | None = None,
) -> Path:
    """Render `num_sequences` synthetic sequences and write them in the SCARED AF layout at `root`.

    Sequence `s` is the scene of seed `derive_seed(seed, s)`, the same as sequence `s` of
    :class:`~selfsup_depth.data.synthetic.SyntheticLumenDataset`. Frames are rendered and written one
    at a time, so memory does not grow with the sequence length.

    Args:
        root: the folder to create.
        num_sequences: number of sequences (>= 1).
        num_frames: frames per sequence (>= 3: a split line needs frames t-1 and t+1).
        size: `(height, width)` of the images and of the ground truth.
        seed: non-negative int.
        config: :class:`~selfsup_depth.data.synthetic.LumenConfig`; `None` for the defaults.
        overwrite: replace an existing `root` (only once the new one is complete).
        progress: called as `progress(frames_done, frames_total)` after each frame.
        test_sequences: with 3 or more sequences, how many of the last ones form the test split
            (the one before them is validation, the rest train); at most ``num_sequences - 2``.
        workers: processes that render at once, one torch thread each (>= 1). With 1 the frames
            are rendered here with the current thread setting. The files are the same either way;
            more workers pay off only on otherwise unused cores.
        stereo_baseline_mm: also render a rectified right camera this far along +x (module docs;
            SCARED's is about 4.1 mm, :data:`SCARED_BASELINE_MM`); None (default): the left camera only.

    Returns:
        `root` as a `Path`.

    Raises:
        FileExistsError: `root` exists and `overwrite` is False.

    Examples:
        >>> import tempfile, pathlib
        >>> out = write_scared(pathlib.Path(tempfile.mkdtemp()) / "scared", 1, 3, (16, 20))
        >>> sorted(p.name for p in (out / "dataset1/keyframe1/image_02/data").iterdir())
        ['0000000001.png', '0000000002.png', '0000000003.png', 'frame_data', 'groundtruth']
        >>> (out / "splits/test_files.txt").read_text()
        'dataset1/keyframe1\\t2\\tl\\n'
    """
    if not isinstance(root, str | os.PathLike):
        raise TypeError(f"root: expected a path, got {type(root).__name__}")
    num_sequences = check_int(num_sequences, "num_sequences", 1)
    num_frames = check_int(num_frames, "num_frames", 3)
    height, width = check_size(size)
    seed = check_int(seed, "seed", 0)
    test_sequences = check_int(test_sequences, "test_sequences", 1)
    workers = check_int(workers, "workers", 1)
    if num_sequences >= 3 and test_sequences > num_sequences - 2:
        raise ValueError(
            f"test_sequences: expected at most num_sequences - 2 = {num_sequences - 2} (one sequence each "
            f"for train and val), got {test_sequences}"
        )
    config = check_config(config)
    if stereo_baseline_mm is not None:
        baseline = stereo_baseline_mm
        if isinstance(baseline, bool) or not isinstance(baseline, (int, float)) or not 0 < baseline < float("inf"):
            raise ValueError(f"stereo_baseline_mm: expected None or a positive number of mm, got {baseline!r}")
        stereo_baseline_mm = float(baseline)
    if progress is not None and not callable(progress):
        raise TypeError(f"progress: expected a callable or None, got {type(progress).__name__}")
    root = Path(root)
    if root.exists() and not overwrite:
        raise FileExistsError(f"root: {root} exists (pass overwrite=True to replace it)")
    root.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{root.name}.tmp-", dir=root.parent))
    try:
        total, done, jobs = num_sequences * num_frames, 0, []
        for s in range(num_sequences):
            data = tmp / f"dataset{s + 1}" / "keyframe1" / "image_02" / "data"
            (data / "groundtruth").mkdir(parents=True)
            (data / "frame_data").mkdir()
            if stereo_baseline_mm is not None:
                (data.parent.parent / "image_03" / "data").mkdir(parents=True)
                K = normalized_to_pixel_intrinsics(torch.tensor(config.K_normalized), height, width)
                (data.parent.parent / CALIBRATION_FILE).write_text(calibration_yaml(K, stereo_baseline_mm))
            if workers > 1:  # chunks of 4 frames keep both the workers and the progress bar busy
                jobs += [(data, num_frames, derive_seed(seed, s), config, (height, width),
                          range(start, min(start + 4, num_frames)), stereo_baseline_mm)
                         for start in range(0, num_frames, 4)]  # fmt: skip
                continue
            scene = LumenScene(num_frames, derive_seed(seed, s), config)
            counter = itertools.count(done + 1)
            after_frame = None if progress is None else lambda c=counter: progress(next(c), total)
            done += _render_and_write(
                data, scene, (height, width), range(num_frames), after_frame, baseline_mm=stereo_baseline_mm
            )
        if jobs:
            _run_in_pool(jobs, workers, progress, total)
        (tmp / "splits").mkdir()
        for name, lines in _split_lines(num_sequences, num_frames, test_sequences).items():
            (tmp / "splits" / f"{name}_files.txt").write_text("".join(line + "\n" for line in lines))
        info = {
            "generator": f"selfsup_depth {__version__} synthetic lumen",
            "seed": seed,
            "sequence_seeds": [derive_seed(seed, s) for s in range(num_sequences)],
            "num_sequences": num_sequences,
            "num_frames": num_frames,
            "height": height,
            "width": width,
            "K_normalized": [list(row) for row in config.K_normalized],
            "depth_unit": "mm",
            "camera_pose": "T_cam_from_keyframe (keyframe = frame 1 of the sequence)",
            "scene_points_bottom_half": "zeros (no right view)"
            if stereo_baseline_mm is None
            else "the right view's points (right camera frame)",
            "stereo_baseline_mm": stereo_baseline_mm,
            "config": dataclasses.asdict(config),
        }
        (tmp / "synthetic.json").write_text(json.dumps(info, indent=2))
        if root.exists():
            old = Path(tempfile.mkdtemp(prefix=f".{root.name}.old-", dir=root.parent))
            os.replace(root, old / root.name)
            os.replace(tmp, root)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, root)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    logger.info("wrote %d synthetic sequences of %d frames to %s", num_sequences, num_frames, root)
    return root
