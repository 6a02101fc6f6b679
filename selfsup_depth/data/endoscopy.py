"""Loaders for SERV-CT, Hamlyn (rectified), EndoSLAM UnityCam and C3VD (``datasets_protocols.md`` §1.3-1.6).

Depth is returned in mm, 0 where invalid:

| format | depth file | decoding | invalid |
| --- | --- | --- | --- |
| SERV-CT | ``Ground_truth_CT/DepthL/NNN.png`` uint16 | value / 256 | 0, occlusion colours |
| Hamlyn | ``depth01/<10 digits>.png`` uint16 | value (mm, stereo pseudo-GT) | 0 |
| EndoSLAM UnityCam | ``Pixelwise Depths/aov_image_NNNN.png`` 8-bit RGBA | R channel x `depth_scale` | 0 |
| C3VD | ``NNNN_depth.tiff`` uint16 | value / 65535 x 100 | 0 and 65535 |

Evaluation caps are not applied here (they belong to the protocol): SERV-CT 1-300 mm in EndoOmni,
200 mm in Endo-GeDE, 180 mm in the M-DASS paper; Hamlyn 1-300 mm; C3VD 100 mm.
"""

from __future__ import annotations

import json
import logging
import os
import re
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from selfsup_depth.data.base import FrameSequenceDataset, Split
from selfsup_depth.data.io import read_intrinsics_text, read_uint16, read_unchanged
from selfsup_depth.data.splits import SplitLine

__all__ = [
    "C3VD_EVAL_CROP",
    "C3VD_PINHOLE_K",
    "HAMLYN_ENDODAC_COLUMNS",
    "HAMLYN_RECTIFIED01_K",
    "C3VDDataset",
    "EndoSLAMUnityDataset",
    "HamlynDataset",
    "SERVCTDataset",
    "read_servct_calibration",
    "servct_valid_mask",
]

logger = logging.getLogger(__name__)

HAMLYN_RECTIFIED01_K = np.array([[383.19, 0.0, 155.97], [0.0, 383.19, 124.33], [0.0, 0.0, 1.0]])
"""Pixel K of Hamlyn ``rectified01`` as quoted by third-party code; the fallback when none is given."""

HAMLYN_ENDODAC_COLUMNS = (180, 590)
"""Columns `[x0, x1)` that EndoDAC keeps of Hamlyn sequences numbered above 13 (every row is kept):
``HamlynDataset(crop="endodac")``."""

C3VD_PINHOLE_K = np.array([[769.244, 0.0, 678.545], [0.0, 769.244, 542.976], [0.0, 0.0, 1.0]])
"""Paraxial pinhole approximation of C3VD's omnidirectional model at 1350x1080 (f = a0, centre cx, cy)."""

C3VD_EVAL_CROP = (200, 180, 1150, 900)
"""EndoDAC's C3VD evaluation box `(x0, y0, x1, y1)`, 950x720."""

_SERVCT_CODES = {  # occlusion colours as (B, G, R) bits, OpenCV order
    "no_reference": (1, 0, 0),  # blue
    "outside_other_view": (0, 1, 1),  # yellow
    "not_in_right": (0, 0, 1),  # red
    "occluded_left": (0, 1, 0),  # green
}


def _as_matrix(value: object, name: str, path: Path) -> np.ndarray:
    if isinstance(value, dict) and "data" in value:  # OpenCV FileStorage JSON
        value = np.asarray(value["data"], dtype=np.float64).reshape(int(value["rows"]), int(value["cols"]))
    matrix = np.asarray(value, dtype=np.float64)
    if matrix.ndim == 1 and matrix.size in (12, 16):
        matrix = matrix.reshape(-1, 4)
    if matrix.shape not in ((3, 4), (4, 4)):
        raise ValueError(f"{str(path)!r}: {name} must be 3x4 or 4x4, got shape {matrix.shape}")
    return matrix


def read_servct_calibration(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Read a SERV-CT ``Rectified_calibration/NNN.json``: top-level ``P1``, ``P2`` (3x4) and ``Q`` (4x4).

    Matrices may be nested lists, flat lists or OpenCV ``{"rows", "cols", "data"}`` objects.

    Raises:
        FileNotFoundError: if the file does not exist.
        ValueError: if it is not JSON, lacks a key, or a matrix has the wrong size, naming the file.

    Examples:
        >>> import tempfile
        >>> P1 = [[500.0, 0, 360, 0], [0, 500.0, 288, 0], [0, 0, 1, 0]]
        >>> P2 = [[500.0, 0, 360, -2750.0], [0, 500.0, 288, 0], [0, 0, 1, 0]]
        >>> with tempfile.TemporaryDirectory() as tmp:
        ...     _ = (Path(tmp) / "001.json").write_text(json.dumps({"P1": P1, "P2": P2, "Q": [0.0] * 16}))
        ...     calibration = read_servct_calibration(Path(tmp) / "001.json")
        >>> float(-calibration["P2"][0, 3] / calibration["P2"][0, 0])  # baseline, mm
        5.5
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{str(path)!r}: calibration file not found")
    try:
        content = json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as err:
        raise ValueError(f"{str(path)!r}: not valid JSON ({err})") from None
    missing = [key for key in ("P1", "P2") if not isinstance(content, dict) or key not in content]
    if missing:
        found = sorted(content) if isinstance(content, dict) else type(content).__name__
        raise ValueError(f"{str(path)!r}: expected top-level keys P1, P2 (and Q); missing {missing}, found {found}")
    return {key: _as_matrix(content[key], key, path) for key in ("P1", "P2", "Q") if key in content}


def servct_valid_mask(occlusion_bgr: np.ndarray, mode: str = "noc") -> np.ndarray:
    """Validity from a SERV-CT colour-coded occlusion image (as OpenCV reads it, BGR).

    Blue (255, 0, 0): no reference; yellow (0, 255, 255): outside the other view; red (0, 0, 255):
    not visible in the right image; green (0, 255, 0): occluded in the left image. Channels are
    thresholded at 127.

    Args:
        occlusion_bgr: `(H, W, 3)` or `(H, W, 4)` uint8, BGR(A).
        mode: ``"noc"`` excludes all four colours (the "non-occluded" evaluation); ``"all"`` excludes
            only blue (every pixel with a CT reference).

    Returns:
        `(H, W)` bool, True = valid.

    Examples:
        >>> colours = np.array([[[0, 0, 0], [255, 0, 0], [0, 255, 255], [0, 0, 255], [0, 255, 0]]], np.uint8)
        >>> servct_valid_mask(colours).tolist(), servct_valid_mask(colours, "all").tolist()
        ([[True, False, False, False, False]], [[True, False, True, True, True]])
    """
    if mode not in ("noc", "all"):
        raise ValueError(f"mode: expected 'noc' or 'all', got {mode!r}")
    if occlusion_bgr.ndim != 3 or occlusion_bgr.shape[2] < 3:
        raise ValueError(f"occlusion_bgr: expected a colour image (H, W, 3), got shape {occlusion_bgr.shape}")
    bits = occlusion_bgr[:, :, :3] > 127
    codes = list(_SERVCT_CODES.values()) if mode == "noc" else [_SERVCT_CODES["no_reference"]]
    invalid = np.zeros(bits.shape[:2], dtype=bool)
    for code in codes:
        invalid |= np.all(bits == np.array(code, dtype=bool), axis=2)
    return ~invalid


def _numbered(directory: Path, pattern: re.Pattern[str]) -> dict[int, str]:
    """`{index: file name}` of the files in `directory` whose name matches `pattern` (group 1 = index)."""
    names = os.listdir(directory) if directory.is_dir() else []
    return {int(match.group(1)): match.group(0) for match in map(pattern.fullmatch, names) if match}


class SERVCTDataset(FrameSequenceDataset):
    """SERV-CT rectified frames with CT depth (mm) and occlusion masks; single frames, no neighbours.

    Layout: ``<root>/Experiment_{1,2}/{Left,Right}_rectified/NNN.png``,
    ``Ground_truth_CT/{DepthL,DepthR}/NNN.png`` (uint16, mm x 256),
    ``Ground_truth_CT/{OcclusionL,OcclusionR}/NNN.png`` and ``Rectified_calibration/NNN.json``
    (K = the left 3x3 of ``P1``, or of ``P2`` for the right view). Split lines: ``Experiment_1 1 l``.
    ``depth_mask`` combines the occlusion mask (`mask_mode`, see :func:`servct_valid_mask`) and
    depth > 0.

    Examples:
        >>> import tempfile, cv2
        >>> tmp = tempfile.TemporaryDirectory(); exp = Path(tmp.name) / "Experiment_1"
        >>> for sub in ("Left_rectified", "Rectified_calibration", "Ground_truth_CT/DepthL",
        ...             "Ground_truth_CT/OcclusionL"):
        ...     (exp / sub).mkdir(parents=True)
        >>> _ = cv2.imwrite(str(exp / "Left_rectified/001.png"), np.zeros((8, 10, 3), np.uint8))
        >>> _ = cv2.imwrite(str(exp / "Ground_truth_CT/DepthL/001.png"), np.full((8, 10), 256 * 80, np.uint16))
        >>> _ = cv2.imwrite(str(exp / "Ground_truth_CT/OcclusionL/001.png"), np.zeros((8, 10, 3), np.uint8))
        >>> P = [[500.0, 0, 5, 0], [0, 500.0, 4, 0], [0, 0, 1, 0]]
        >>> _ = (exp / "Rectified_calibration/001.json").write_text(json.dumps({"P1": P, "P2": P}))
        >>> sample = SERVCTDataset(tmp.name, height=8, width=10, num_scales=1)[0]
        >>> float(sample["depth_gt"].max()), bool(sample["depth_mask"].all())
        (80.0, True)
        >>> tmp.cleanup()
    """

    has_depth = True

    def __init__(
        self, root: str | os.PathLike, split: Split = None, *, mask_mode: str = "noc",
        frame_ids: Sequence[int] = (0,), **kwargs: Any,
    ) -> None:
        if tuple(frame_ids) != (0,):
            raise ValueError(f"frame_ids: SERV-CT frames are separate views, not a video; expected (0,), "
                             f"got {frame_ids}")
        if mask_mode not in ("noc", "all"):
            raise ValueError(f"mask_mode: expected 'noc' or 'all', got {mask_mode!r}")
        self.mask_mode = mask_mode
        super().__init__(root, split, frame_ids=(0,), **kwargs)

    def _file(self, line: SplitLine, left: str, right: str) -> Path:
        return self.root / line.folder / (left if line.side == "l" else right) / f"{line.frame:03d}.png"

    def image_path(self, line: SplitLine, offset: int) -> Path:
        return self._file(line, "Left_rectified", "Right_rectified")

    def depth_path(self, line: SplitLine) -> Path:
        return self._file(line, "Ground_truth_CT/DepthL", "Ground_truth_CT/DepthR")

    def _occlusion_path(self, line: SplitLine) -> Path:
        return self._file(line, "Ground_truth_CT/OcclusionL", "Ground_truth_CT/OcclusionR")

    def _calibration_path(self, line: SplitLine) -> Path:
        return self.root / line.folder / "Rectified_calibration" / f"{line.frame:03d}.json"

    def extra_files(self, line: SplitLine) -> list[Path]:
        return [self._calibration_path(line)] + ([self._occlusion_path(line)] if self.load_depth else [])

    def read_depth(self, path: Path, line: SplitLine) -> tuple[np.ndarray, np.ndarray]:
        depth = read_uint16(path).astype(np.float32) / 256.0
        occlusion_path = self._occlusion_path(line)
        occlusion = read_unchanged(occlusion_path)
        if occlusion.shape[:2] != depth.shape:
            raise ValueError(f"{str(occlusion_path)!r}: occlusion image is {occlusion.shape[:2]}, depth {depth.shape}")
        try:
            valid = servct_valid_mask(occlusion, self.mask_mode)
        except ValueError as err:
            raise ValueError(f"{str(occlusion_path)!r}: {err}") from None
        return depth, valid & (depth > 0)

    def pixel_intrinsics(self, line: SplitLine, image_size: tuple[int, int]) -> np.ndarray:
        projection = read_servct_calibration(self._calibration_path(line))["P1" if line.side == "l" else "P2"]
        K = projection[:3, :3].copy()
        K[2] = (0.0, 0.0, 1.0)
        return K

    def discover(self) -> list[SplitLine]:
        """Left views of every ``Experiment_*`` folder."""
        lines = []
        for experiment in sorted(self.root.glob("Experiment_*")):
            frames = _numbered(experiment / "Left_rectified", re.compile(r"(\d{3})\.png"))
            lines += self.lines_for_frames(experiment.name, list(frames))
        return lines


class HamlynDataset(FrameSequenceDataset):
    """Hamlyn rectified sequences (``hamlyn_data``) with stereo pseudo-ground-truth depth in mm.

    Layout: ``<root>/rectifiedNN/image01/<10 digits>.jpg`` (left; ``image02`` right) and
    ``depth01/<same>.png`` (uint16 mm). Split lines: ``rectified01 123 l``. K: `K` if given, else
    ``rectifiedNN/intrinsics.txt`` if present (see :func:`~selfsup_depth.data.io.read_intrinsics_text`),
    else :data:`HAMLYN_RECTIFIED01_K` with a logged warning. `split=None` lists every sequence
    except `exclude` (``rectified09`` by convention). ``crop="endodac"`` crops as EndoDAC does:
    columns :data:`HAMLYN_ENDODAC_COLUMNS` (180:590) and every row, of sequences numbered above 13
    only; a box crops every sequence.

    Examples:
        >>> import tempfile, cv2
        >>> tmp = tempfile.TemporaryDirectory(); seq = Path(tmp.name) / "rectified01"
        >>> (seq / "image01").mkdir(parents=True); (seq / "depth01").mkdir()
        >>> for i in range(3):
        ...     _ = cv2.imwrite(str(seq / f"image01/{i:010d}.jpg"), np.zeros((24, 32, 3), np.uint8))
        ...     _ = cv2.imwrite(str(seq / f"depth01/{i:010d}.png"), np.full((24, 32), 45, np.uint16))
        >>> data = HamlynDataset(tmp.name, K=HAMLYN_RECTIFIED01_K, height=12, width=16, num_scales=1)
        >>> len(data), data[0]["frame_index"], float(data[0]["depth_gt"].mean())
        (1, 1, 45.0)
        >>> tmp.cleanup()
    """

    has_depth = True

    def __init__(
        self, root: str | os.PathLike, split: Split = None, *, K: np.ndarray | None = None,
        exclude: Sequence[str] = ("rectified09",), img_ext: str = ".jpg",
        crop: tuple[int, int, int, int] | str | None = None, **kwargs: Any,
    ) -> None:
        self.endodac_crop = isinstance(crop, str)
        if self.endodac_crop and crop != "endodac":
            raise ValueError(f"crop: expected 'endodac', a box (x0, y0, x1, y1) or None, got {crop!r}")
        kwargs["crop"] = None if self.endodac_crop else crop
        self.K = None if K is None else np.asarray(K, dtype=np.float64)
        self.exclude = tuple(exclude)
        self.img_ext = img_ext
        self._K_cache: dict[str, np.ndarray] = {}
        super().__init__(root, split, **kwargs)

    def line_crop(self, line: SplitLine, image_size: tuple[int, int]) -> tuple[int, int, int, int] | None:
        if not self.endodac_crop:
            return self.crop
        number = re.search(r"(\d+)$", line.folder)
        if number is None or int(number.group(1)) <= 13:
            return None
        x0, x1 = HAMLYN_ENDODAC_COLUMNS
        return x0, 0, x1, image_size[0]

    def image_path(self, line: SplitLine, offset: int) -> Path:
        folder = "image01" if line.side == "l" else "image02"
        return self.root / line.folder / folder / f"{line.frame + offset:010d}{self.img_ext}"

    def depth_path(self, line: SplitLine) -> Path:
        return self.root / line.folder / ("depth01" if line.side == "l" else "depth02") / f"{line.frame:010d}.png"

    def read_depth(self, path: Path, line: SplitLine) -> tuple[np.ndarray, None]:
        return read_uint16(path).astype(np.float32), None

    def pixel_intrinsics(self, line: SplitLine, image_size: tuple[int, int]) -> np.ndarray:
        if self.K is not None:
            return self.K
        if line.folder not in self._K_cache:
            path = self.root / line.folder / "intrinsics.txt"
            if path.is_file():
                self._K_cache[line.folder] = read_intrinsics_text(path)
            else:
                logger.warning("Hamlyn %s: no K given and no %s; using rectified01's K", line.folder, path)
                self._K_cache[line.folder] = HAMLYN_RECTIFIED01_K
        return self._K_cache[line.folder]

    def discover(self) -> list[SplitLine]:
        lines = []
        pattern = re.compile(r"(\d{10})" + re.escape(self.img_ext))
        for sequence in sorted(self.root.glob("rectified*")):
            if sequence.name not in self.exclude:
                lines += self.lines_for_frames(sequence.name, list(_numbered(sequence / "image01", pattern)))
        return lines


class EndoSLAMUnityDataset(FrameSequenceDataset):
    """EndoSLAM's synthetic UnityCam sequences: 320x320 frames with 8-bit depth in the R channel.

    Layout: ``<root>/<organ>/Frames/image_NNNN.png`` and
    ``<root>/<organ>/Pixelwise Depths/aov_image_NNNN.png`` (RGBA, depth = R), K from
    ``<root>/Calibration/cam.txt`` (nine comma-separated numbers) unless `K` is given; `root` is the
    ``UnityCam`` folder. The unit of R is not documented by the dataset's owners; third-party loaders
    read it as cm, so `depth_scale` defaults to 10 (mm per unit). Depth is coarse (integer steps):
    evaluate with median scaling. Organ folders with spaces (``Small Intestine``) cannot be written
    in a whitespace-separated split file; use `split=None` or :class:`SplitLine` objects.

    Examples:
        >>> import tempfile, cv2
        >>> tmp = tempfile.TemporaryDirectory(); colon = Path(tmp.name) / "Colon"
        >>> (colon / "Frames").mkdir(parents=True); (colon / "Pixelwise Depths").mkdir()
        >>> aov = np.zeros((16, 16, 4), np.uint8); aov[..., 2] = 7  # R = 7 (OpenCV stores BGRA)
        >>> for i in range(3):
        ...     _ = cv2.imwrite(str(colon / f"Frames/image_{i:04d}.png"), np.zeros((16, 16, 3), np.uint8))
        ...     _ = cv2.imwrite(str(colon / f"Pixelwise Depths/aov_image_{i:04d}.png"), aov)
        >>> data = EndoSLAMUnityDataset(tmp.name, K=np.eye(3), height=16, width=16, num_scales=1)
        >>> float(data[0]["depth_gt"].max())  # 7 cm
        70.0
        >>> tmp.cleanup()
    """

    has_depth = True
    _pattern = re.compile(r"image_(\d+)\.png")

    def __init__(
        self, root: str | os.PathLike, split: Split = None, *, K: np.ndarray | None = None,
        depth_scale: float = 10.0, **kwargs: Any,
    ) -> None:
        self.K = None if K is None else np.asarray(K, dtype=np.float64)
        self.depth_scale = float(depth_scale)
        self._K_file: np.ndarray | None = None
        self._names: dict[str, dict[int, str]] = {}
        super().__init__(root, split, **kwargs)

    def _name(self, line: SplitLine, index: int) -> str:
        if line.folder not in self._names:
            self._names[line.folder] = _numbered(self.root / line.folder / "Frames", self._pattern)
        return self._names[line.folder].get(index, f"image_{index:04d}.png")

    def image_path(self, line: SplitLine, offset: int) -> Path:
        return self.root / line.folder / "Frames" / self._name(line, line.frame + offset)

    def depth_path(self, line: SplitLine) -> Path:
        return self.root / line.folder / "Pixelwise Depths" / ("aov_" + self._name(line, line.frame))

    def extra_files(self, line: SplitLine) -> list[Path]:
        return [self.root / "Calibration" / "cam.txt"] if self.K is None else []

    def read_depth(self, path: Path, line: SplitLine) -> tuple[np.ndarray, None]:
        image = read_unchanged(path)
        if image.dtype != np.uint8:
            raise ValueError(f"{str(path)!r}: expected an 8-bit depth image, got dtype {image.dtype}")
        red = image if image.ndim == 2 else image[:, :, 2]  # OpenCV order is B, G, R(, A)
        return red.astype(np.float32) * self.depth_scale, None

    def pixel_intrinsics(self, line: SplitLine, image_size: tuple[int, int]) -> np.ndarray:
        if self.K is not None:
            return self.K
        if self._K_file is None:
            self._K_file = read_intrinsics_text(self.root / "Calibration" / "cam.txt")
        return self._K_file

    def discover(self) -> list[SplitLine]:
        lines = []
        for organ in sorted(p for p in self.root.iterdir() if (p / "Frames").is_dir()):
            lines += self.lines_for_frames(organ.name, list(_numbered(organ / "Frames", self._pattern)))
        return lines


class C3VDDataset(FrameSequenceDataset):
    """C3VD phantom colonoscopy sequences with rendered depth (mm) and camera poses.

    Layout: ``<root>/<sequence>/NNNN_color.png``, ``NNNN_depth.tiff`` (uint16, mm = value / 65535 x
    100; 0 and 65535 invalid) and ``pose.txt`` (line i = frame i: 16 comma-separated numbers, the
    camera-to-world matrix stored column-major, translation in values 13-15). Split lines:
    ``cecum_t1_a 12``. The camera is omnidirectional; K defaults to :data:`C3VD_PINHOLE_K`, the
    paraxial approximation at 1350x1080 (scaled if the stored frames have another size). Pass
    ``crop=C3VD_EVAL_CROP`` for EndoDAC's evaluation box.

    Examples:
        >>> import tempfile, cv2
        >>> tmp = tempfile.TemporaryDirectory(); seq = Path(tmp.name) / "cecum_t1_a"; seq.mkdir()
        >>> depth = np.array([[0, 65535, 32768, 13107]], np.uint16).repeat(4, 0)
        >>> for i in range(3):
        ...     _ = cv2.imwrite(str(seq / f"{i:04d}_color.png"), np.zeros((4, 4, 3), np.uint8))
        ...     _ = cv2.imwrite(str(seq / f"{i:04d}_depth.tiff"), depth)
        >>> data = C3VDDataset(tmp.name, height=4, width=4, num_scales=1)
        >>> [round(v, 3) for v in data[0]["depth_gt"][0, 0].tolist()]  # 0 and 65535 invalid
        [0.0, 0.0, 50.001, 20.0]
        >>> tmp.cleanup()
    """

    has_depth = True
    has_pose = True
    _pattern = re.compile(r"(\d+)_color\.png")

    def __init__(
        self, root: str | os.PathLike, split: Split = None, *, K: np.ndarray | None = None, **kwargs: Any
    ) -> None:
        self.K = None if K is None else np.asarray(K, dtype=np.float64)
        self._names: dict[str, dict[int, str]] = {}
        self._poses: dict[str, np.ndarray] = {}
        super().__init__(root, split, **kwargs)

    def _stem(self, line: SplitLine, index: int) -> str:
        if line.folder not in self._names:
            self._names[line.folder] = _numbered(self.root / line.folder, self._pattern)
        return self._names[line.folder].get(index, f"{index:04d}_color.png")[: -len("_color.png")]

    def image_path(self, line: SplitLine, offset: int) -> Path:
        return self.root / line.folder / f"{self._stem(line, line.frame + offset)}_color.png"

    def depth_path(self, line: SplitLine) -> Path:
        return self.root / line.folder / f"{self._stem(line, line.frame)}_depth.tiff"

    def extra_files(self, line: SplitLine) -> list[Path]:
        return [self.root / line.folder / "pose.txt"] if self.load_pose else []

    def read_depth(self, path: Path, line: SplitLine) -> tuple[np.ndarray, None]:
        raw = read_uint16(path)
        depth = raw.astype(np.float32) * np.float32(100.0 / 65535.0)
        depth[(raw == 0) | (raw == 65535)] = 0.0
        return depth, None

    def pixel_intrinsics(self, line: SplitLine, image_size: tuple[int, int]) -> np.ndarray:
        if self.K is not None:
            return self.K
        height, width = image_size
        return C3VD_PINHOLE_K * np.array([[width / 1350.0], [height / 1080.0], [1.0]])

    def pose(self, line: SplitLine, offset: int) -> np.ndarray:
        if line.folder not in self._poses:
            self._poses[line.folder] = self._read_poses(self.root / line.folder / "pose.txt")
        poses, index = self._poses[line.folder], line.frame + offset
        if not 0 <= index < len(poses):
            raise ValueError(f"{str(self.root / line.folder / 'pose.txt')!r}: no pose for frame {index} "
                             f"({len(poses)} lines)")
        return poses[index]

    @staticmethod
    def _read_poses(path: Path) -> np.ndarray:
        """`(N, 4, 4)` T_cam_from_world from ``pose.txt``."""
        rows = [row for row in path.read_text(encoding="utf-8").splitlines() if row.strip()]
        poses = []
        for number, row in enumerate(rows, start=1):
            try:
                values = np.array([float(v) for v in row.replace(",", " ").split()], dtype=np.float64)
            except ValueError:
                values = np.empty(0)
            if values.size != 16:
                raise ValueError(f"{str(path)!r}:{number}: expected 16 numbers, got {row!r}")
            matrix = values.reshape(4, 4)
            if np.allclose(matrix[:, 3], (0, 0, 0, 1)) and not np.allclose(matrix[3], (0, 0, 0, 1)):
                matrix = matrix.T  # column-major storage: translation in the last row as read
            poses.append(np.linalg.inv(matrix))
        return np.stack(poses) if poses else np.zeros((0, 4, 4))

    def discover(self) -> list[SplitLine]:
        lines = []
        for sequence in sorted(p for p in self.root.iterdir() if p.is_dir()):
            lines += self.lines_for_frames(sequence.name, list(_numbered(sequence, self._pattern)))
        return lines
