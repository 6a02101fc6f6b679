"""Evaluation metrics: the seven Table-1 depth metrics with median scaling, and snippet pose ATE / RE.

Depth follows the Monodepth2 / AF-SfMLearner protocol (DESIGN §8): per frame, keep the pixels with
finite ground truth inside ``(min_depth, max_depth)``, optionally median-scale the prediction, clamp
it to ``[min_depth, max_depth]`` and compute the metrics; the reported figure is the mean over frames.
All arithmetic is in float64. Depth is in the dataset's unit (mm for SCARED).

RMSE is the standard ``sqrt(mean((d* - d)^2))``; the M-DASS paper's Table 1 writes a stray ``/d*``
inside the root, which none of the compared codebases computes.

Pose follows SfMLearner / Monodepth2 / AF-SfMLearner: 5-frame snippets of chained relative poses,
ATE after first-frame alignment and a least-squares scale, and the mean rotation angle error.
"""

from __future__ import annotations

import logging
import math
from numbers import Real

import numpy as np
import torch

from ._checks import check_finite, check_floating, check_same_device, check_shape, check_tensor

__all__ = [
    "DEPTH_METRIC_NAMES",
    "DepthMetricsAccumulator",
    "ate",
    "chain_relative_poses",
    "depth_metrics",
    "rotation_error",
    "snippet_pose_errors",
]

logger = logging.getLogger(__name__)

DEPTH_METRIC_NAMES: tuple[str, ...] = ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3")
"""Names of the seven Table-1 depth metrics, in the order they are usually printed."""

ArrayLike = torch.Tensor | np.ndarray


def _as_tensor(x: object, name: str) -> torch.Tensor:
    """Return `x` as a tensor (numpy arrays are wrapped, sharing memory), detached."""
    if isinstance(x, np.ndarray):
        x = torch.from_numpy(np.ascontiguousarray(x))
    return check_tensor(x, name).detach()


def _as_float64(x: object, name: str) -> torch.Tensor:
    tensor = _as_tensor(x, name)
    check_floating(tensor, name)
    return tensor.to(torch.float64)


def _check_settings(scaling: str | float, min_depth: float, max_depth: float) -> None:
    if isinstance(scaling, str):
        if scaling not in ("median", "none"):
            raise ValueError(f"scaling: expected 'median', 'none' or a positive float, got {scaling!r}")
    elif isinstance(scaling, bool) or not isinstance(scaling, Real):
        raise ValueError(f"scaling: expected 'median', 'none' or a positive float, got {scaling!r}")
    elif not (math.isfinite(scaling) and scaling > 0):
        raise ValueError(f"scaling: expected a positive finite factor, got {scaling!r}")
    if not (math.isfinite(min_depth) and min_depth >= 0):
        raise ValueError(f"min_depth: expected a finite value >= 0, got {min_depth!r}")
    if not min_depth < max_depth:
        raise ValueError(f"max_depth: expected a value > min_depth ({min_depth!r}), got {max_depth!r}")


def _depth_frames(x: torch.Tensor, name: str) -> torch.Tensor:
    """Flatten a ``(B, 1, H, W)``, ``(B, H, W)`` or ``(H, W)`` map to ``(B, H*W)``."""
    if x.dim() == 4:
        check_shape(x, "B 1 H W", name)
    elif x.dim() not in (2, 3):
        raise ValueError(f"{name}: expected shape (B, 1, H, W), (B, H, W) or (H, W), got {tuple(x.shape)}")
    return x.reshape(1 if x.dim() == 2 else x.shape[0], -1)


def _median(values: torch.Tensor) -> torch.Tensor:
    """Median of a non-empty 1-D tensor, averaging the two middle values as `np.median` does.

    A selection, not a sort: `np.partition` on the CPU (a 1024x1280 frame in ~20 ms instead of
    ~300 ms for `torch.sort`), `torch.kthvalue` elsewhere.
    """
    n, mid = values.numel(), values.numel() // 2
    if values.device.type == "cpu":
        kth = [mid] if n % 2 else [mid - 1, mid]
        middle = np.partition(values.numpy(), kth)[kth]
        return torch.tensor(float(middle.mean()), dtype=values.dtype)
    if n % 2:
        return torch.kthvalue(values, mid + 1).values
    return 0.5 * (torch.kthvalue(values, mid).values + torch.kthvalue(values, mid + 1).values)


def depth_metrics(
    pred: ArrayLike,
    gt: ArrayLike,
    *,
    scaling: str | float = "median",
    min_depth: float = 1e-3,
    max_depth: float = 150.0,
    mask: ArrayLike | None = None,
) -> dict[str, torch.Tensor]:
    r"""Per-frame Table-1 depth metrics (Monodepth2 protocol), in float64.

    Valid pixels are those with finite ``gt``, ``min_depth < gt < max_depth`` and ``mask``. Per frame,
    the prediction at the valid pixels is scaled (``"median"``: by ``median(gt) / median(pred)``,
    the numpy median; ``"none"``: by 1; a float: by that factor), clamped to
    ``[min_depth, max_depth]`` (in every mode, as Monodepth2 does), and compared with ``gt``:
    ``abs_rel = mean|g-p|/g``, ``sq_rel = mean (g-p)^2/g``, ``rmse = sqrt(mean (g-p)^2)``,
    ``rmse_log = sqrt(mean (log g - log p)^2)``, ``a_k = mean(max(g/p, p/g) < 1.25^k)``.
    RMSE is the standard one, not the M-DASS Table 1 formula with its stray ``/d*``.

    A frame with no valid pixel gets NaN in every metric (and in ``scale`` under median scaling)
    and ``num_valid = 0``; `DepthMetricsAccumulator` leaves such frames out of its means.

    Args:
        pred: predicted depth `(B, 1, H, W)`, `(B, H, W)` or `(H, W)`, dataset unit (mm for SCARED);
            a floating torch tensor or numpy array. Must be finite and positive at valid pixels.
        gt: ground-truth depth, same shape and unit as `pred`; NaN / inf / out-of-range pixels are
            ignored.
        scaling: ``"median"`` (per-frame median scaling), ``"none"`` or a positive float factor.
        min_depth: lower depth cap (exclusive for `gt`, clamp for `pred`), `>= 0`.
        max_depth: upper depth cap (exclusive for `gt`, clamp for `pred`), `> min_depth`.
        mask: optional boolean map of the same shape as `pred`; False pixels are ignored.

    Returns:
        Dict of float64 tensors of shape `(B,)` on the device of `pred`: ``abs_rel``, ``sq_rel``,
        ``rmse`` (dataset unit), ``rmse_log``, ``a1``, ``a2``, ``a3``, ``scale`` (the factor applied
        per frame), and ``num_valid`` (int64, valid pixels per frame).

    Raises:
        TypeError: non-tensor input, integer `pred`/`gt`, or non-boolean `mask`.
        ValueError: wrong ranks or shapes, different devices, non-finite or non-positive `pred` at
            a valid pixel, an unknown `scaling`, or `min_depth >= max_depth`.

    Examples:
        >>> gt = torch.tensor([[2.0, 4.0], [8.0, 16.0]])
        >>> out = depth_metrics(gt / 4, gt)           # a perfect prediction up to scale
        >>> out["scale"].item(), out["abs_rel"].item(), out["a1"].item(), out["num_valid"].item()
        (4.0, 0.0, 1.0, 4)
        >>> depth_metrics(gt * 2, gt, scaling="none")["abs_rel"]
        tensor([1.], dtype=torch.float64)
    """
    _check_settings(scaling, min_depth, max_depth)
    pred_t, gt_t = _as_tensor(pred, "pred"), _as_tensor(gt, "gt")
    check_floating(pred_t, "pred")
    check_floating(gt_t, "gt")
    pred_flat = _depth_frames(pred_t, "pred")
    if gt_t.shape != pred_t.shape:
        raise ValueError(f"gt: expected the shape of pred {tuple(pred_t.shape)}, got {tuple(gt_t.shape)}")
    tensors = [("pred", pred_t), ("gt", gt_t)]
    if mask is not None:
        mask_t = _as_tensor(mask, "mask")
        if mask_t.dtype != torch.bool:
            raise TypeError(f"mask: expected a boolean tensor, got dtype {mask_t.dtype}")
        if mask_t.shape != pred_t.shape:
            raise ValueError(
                f"mask: expected the shape of pred {tuple(pred_t.shape)}, got {tuple(mask_t.shape)}"
            )
        tensors.append(("mask", mask_t))
    check_same_device(tensors)

    # MPS has no float64; metrics are cheap enough to compute there on the CPU.
    device = torch.device("cpu") if pred_t.device.type == "mps" else pred_t.device
    pred_flat = pred_flat.to(device, torch.float64)
    gt_flat = gt_t.reshape(pred_flat.shape).to(device, torch.float64)
    valid = torch.isfinite(gt_flat) & (gt_flat > min_depth) & (gt_flat < max_depth)
    if mask is not None:
        valid &= mask_t.reshape(pred_flat.shape).to(device)
    pred_valid = pred_flat[valid]
    bad_pred = ~torch.isfinite(pred_valid) | (pred_valid <= 0)
    if bool(bad_pred.any()):
        raise ValueError(
            f"pred: expected finite positive depth at the valid pixels, got {int(bad_pred.sum())} "
            "NaN, infinite or non-positive values there"
        )

    num_valid = valid.sum(dim=1)
    num_frames = pred_flat.shape[0]
    if scaling == "median":
        scale = torch.full((num_frames,), math.nan, dtype=torch.float64, device=device)
        for frame, count in enumerate(num_valid.tolist()):
            if count:
                keep = valid[frame]
                pred_kept = pred_valid if num_frames == 1 else pred_flat[frame][keep]
                scale[frame] = _median(gt_flat[frame][keep]) / _median(pred_kept)
    else:
        factor = 1.0 if scaling == "none" else float(scaling)
        scale = torch.full((num_frames,), factor, dtype=torch.float64, device=device)

    # Invalid pixels are replaced by 1 so that NaN/inf there cannot leak into the masked sums.
    g = torch.where(valid, gt_flat, 1.0)
    p = torch.where(valid, pred_flat * scale[:, None], 1.0).clamp(min_depth, max_depth)
    count = num_valid.to(torch.float64)

    def masked_mean(per_pixel: torch.Tensor) -> torch.Tensor:
        return torch.where(valid, per_pixel, 0.0).sum(dim=1) / count  # 0/0 -> NaN for empty frames

    thresh = torch.maximum(g / p, p / g)
    out = {
        "abs_rel": masked_mean((g - p).abs() / g),
        "sq_rel": masked_mean((g - p) ** 2 / g),
        "rmse": masked_mean((g - p) ** 2).sqrt(),
        "rmse_log": masked_mean((g.log() - p.log()) ** 2).sqrt(),
        "a1": masked_mean((thresh < 1.25).to(torch.float64)),
        "a2": masked_mean((thresh < 1.25**2).to(torch.float64)),
        "a3": masked_mean((thresh < 1.25**3).to(torch.float64)),
    }
    out["scale"] = scale
    out["num_valid"] = num_valid
    return out


class DepthMetricsAccumulator:
    """Streaming mean of the Table-1 metrics over frames, holding running sums and scale ratios only.

    Each `update` runs `depth_metrics` with the accumulator's settings. Frames without a valid pixel
    are counted in ``num_skipped``, logged with a warning naming the frame index (counted from 0 over
    all updates since the last `reset`), and left out of the means.

    Args:
        scaling: as in `depth_metrics`.
        min_depth: as in `depth_metrics`.
        max_depth: as in `depth_metrics`.
        keep_per_frame: also keep one row of Python numbers per frame in `per_frame` (for CSV export).

    Examples:
        >>> acc = DepthMetricsAccumulator(max_depth=150.0)
        >>> gt = torch.full((2, 1, 4, 4), 50.0)
        >>> acc.update(gt * 0.5, gt)
        >>> acc.update(gt * 3.0, gt)
        >>> out = acc.compute()
        >>> out["abs_rel"], out["num_frames"], round(out["scale_median"], 4), round(out["scale_std"], 4)
        (0.0, 4, 1.1667, 0.7143)
    """

    def __init__(
        self,
        *,
        scaling: str | float = "median",
        min_depth: float = 1e-3,
        max_depth: float = 150.0,
        keep_per_frame: bool = False,
    ) -> None:
        _check_settings(scaling, min_depth, max_depth)
        self.scaling = scaling
        self.min_depth = min_depth
        self.max_depth = max_depth
        self.keep_per_frame = keep_per_frame
        self.reset()

    def reset(self) -> None:
        """Forget every frame seen so far."""
        self._sums = dict.fromkeys(DEPTH_METRIC_NAMES, 0.0)
        self._ratios: list[float] = []
        self._num_seen = 0
        self._num_skipped = 0
        self._rows: list[dict[str, float | int]] = []

    def update(self, pred: ArrayLike, gt: ArrayLike, mask: ArrayLike | None = None) -> None:
        """Add a batch of frames; arguments as in `depth_metrics`."""
        self.add(
            depth_metrics(pred, gt, scaling=self.scaling, min_depth=self.min_depth, max_depth=self.max_depth, mask=mask)
        )

    def add(self, result: dict[str, torch.Tensor]) -> list[dict[str, float | int]]:
        """Add frames already scored by `depth_metrics` (with this accumulator's settings).

        Returns:
            One row per frame: ``frame`` (its position since the last `reset`), the seven metrics,
            ``scale`` and ``num_valid``, as Python numbers.
        """
        values = {key: tensor.cpu().tolist() for key, tensor in result.items()}
        rows = []
        for j, num_valid in enumerate(values["num_valid"]):
            frame = self._num_seen
            self._num_seen += 1
            row = {"frame": frame, **{key: column[j] for key, column in values.items()}}
            rows.append(row)
            if self.keep_per_frame:
                self._rows.append(row)
            if num_valid == 0:
                self._num_skipped += 1
                logger.warning(
                    "frame %d has no valid ground-truth pixel (finite, %g < gt < %g, inside mask); "
                    "left out of the depth metric means",
                    frame,
                    self.min_depth,
                    self.max_depth,
                )
                continue
            for key in DEPTH_METRIC_NAMES:
                self._sums[key] += values[key][j]
            self._ratios.append(values["scale"][j])
        return rows

    def compute(self) -> dict[str, float | int]:
        """Mean of each metric over the usable frames, with counts and scale statistics.

        Returns:
            Dict with the seven metric means (floats), ``num_frames`` (frames in the means),
            ``num_skipped`` (frames without a valid pixel), ``scale_median`` (median of the per-frame
            scale ratios) and ``scale_std`` (population std of ``ratios / scale_median``), as
            Monodepth2 prints them.

        Raises:
            ValueError: if no frame with a valid pixel has been added.
        """
        used = len(self._ratios)
        if used == 0:
            raise ValueError(
                f"DepthMetricsAccumulator.compute: no frame with a valid ground-truth pixel was added "
                f"({self._num_seen} frames seen, {self._num_skipped} skipped)"
            )
        out: dict[str, float | int] = {key: total / used for key, total in self._sums.items()}
        ratios = np.asarray(self._ratios, dtype=np.float64)
        median = float(np.median(ratios))
        out.update(
            num_frames=used,
            num_skipped=self._num_skipped,
            scale_median=median,
            scale_std=float(np.std(ratios / median)),
        )
        return out

    @property
    def per_frame(self) -> list[dict[str, float | int]]:
        """One row per frame seen (skipped ones included, with NaN), if ``keep_per_frame=True``."""
        if not self.keep_per_frame:
            raise RuntimeError(
                "per_frame: rows are kept only with DepthMetricsAccumulator(keep_per_frame=True)"
            )
        return list(self._rows)


def _pose_pair(
    gt: object, pred: object, pattern: str, gt_name: str, pred_name: str, min_n: int = 1, why: str = ""
) -> tuple[torch.Tensor, torch.Tensor]:
    """Float64 `gt`, `pred` of the same shape `pattern` ("N ..."), same device, finite, N >= min_n."""
    gt_t, pred_t = _as_float64(gt, gt_name), _as_float64(pred, pred_name)
    dims = check_shape(gt_t, pattern, gt_name)
    check_shape(pred_t, pattern, pred_name, dims)
    check_same_device([(gt_name, gt_t), (pred_name, pred_t)])
    if dims["N"] < min_n:
        raise ValueError(f"{gt_name}: expected N >= {min_n}{why}, got shape {tuple(gt_t.shape)}")
    for name, tensor in ((gt_name, gt_t), (pred_name, pred_t)):
        check_finite(tensor, name)
        if pattern == "N 4 4":
            _check_rigid(tensor, name)
    return gt_t, pred_t


def _check_rigid(poses: torch.Tensor, name: str) -> None:
    bottom = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=poses.dtype, device=poses.device)
    if poses.numel() and not torch.allclose(poses[:, 3, :], bottom.expand(poses.shape[0], 4), atol=1e-6):
        raise ValueError(
            f"{name}: expected homogeneous 4x4 transforms with last row (0, 0, 0, 1) (column-vector "
            "convention), got another last row"
        )


def _chain(T_rel: torch.Tensor) -> torch.Tensor:
    """`(S, M, 4, 4)` relative transforms -> `(S, M + 1, 4, 4)` poses in the first camera's frame."""
    poses = [torch.eye(4, dtype=T_rel.dtype, device=T_rel.device).expand(T_rel.shape[0], 4, 4)]
    for k in range(T_rel.shape[1]):
        poses.append(poses[-1] @ T_rel[:, k])
    return torch.stack(poses, dim=1)


def _ate(gt_xyz: torch.Tensor, pred_xyz: torch.Tensor) -> torch.Tensor:
    """Batched snippet ATE: `(S, N, 3)` each -> `(S,)`."""
    pred_xyz = pred_xyz + (gt_xyz[:, :1] - pred_xyz[:, :1])
    denom = (pred_xyz**2).sum(dim=(1, 2))
    # A snippet predicted as standing still: any scale fits equally badly; take 0, not NaN.
    scale = torch.where(denom > 0, (gt_xyz * pred_xyz).sum(dim=(1, 2)) / denom.clamp_min(1e-300), 0.0)
    residual = scale[:, None, None] * pred_xyz - gt_xyz
    return residual.pow(2).sum(dim=(1, 2)).sqrt() / gt_xyz.shape[1]


def _rotation_error(gt_R: torch.Tensor, pred_R: torch.Tensor) -> torch.Tensor:
    """Batched mean rotation angle: `(S, N, 3, 3)` each -> `(S,)` radians."""
    R = gt_R @ torch.linalg.inv(pred_R)
    skew = torch.stack(
        (R[..., 0, 1] - R[..., 1, 0], R[..., 1, 2] - R[..., 2, 1], R[..., 0, 2] - R[..., 2, 0]), dim=-1
    )
    trace = R.diagonal(dim1=-2, dim2=-1).sum(-1)
    return torch.atan2(torch.linalg.vector_norm(skew, dim=-1), trace - 1).mean(dim=1)


def chain_relative_poses(T_rel: ArrayLike) -> torch.Tensor:
    """Chain relative transforms into the poses of every camera in the first camera's frame.

    Args:
        T_rel: `(N, 4, 4)` rigid transforms; ``T_rel[i]`` maps points in camera ``i + 1`` coordinates
            into camera ``i`` coordinates (translation in the dataset unit).

    Returns:
        `(N + 1, 4, 4)` float64 poses ``P`` with ``P[0] = I`` and ``P[k] = P[k - 1] @ T_rel[k - 1]``;
        ``P[k]`` maps camera-``k`` points into camera 0, so ``P[k][:3, 3]`` is camera ``k``'s position.

    Raises:
        TypeError: non-tensor or integer input.
        ValueError: a shape other than `(N, 4, 4)`, a last row other than (0, 0, 0, 1), or NaN/inf.

    Examples:
        >>> step = torch.eye(4); step[2, 3] = 1.5      # camera i + 1 sits 1.5 mm ahead of camera i
        >>> chain_relative_poses(step.expand(3, 4, 4))[:, 2, 3]
        tensor([0.0000, 1.5000, 3.0000, 4.5000], dtype=torch.float64)
    """
    T = _as_float64(T_rel, "T_rel")
    check_shape(T, "N 4 4", "T_rel")
    check_finite(T, "T_rel")
    _check_rigid(T, "T_rel")
    return _chain(T[None])[0]


def ate(gt_xyz: ArrayLike, pred_xyz: ArrayLike) -> float:
    r"""Absolute trajectory error of one snippet, SfMLearner / Monodepth2 style.

    The prediction is shifted so that its first position is the ground truth's, scaled by the least
    squares factor ``s = sum(gt * pred) / sum(pred ** 2)``, and the error is
    ``sqrt(sum_i ||s * pred_i - gt_i||^2) / N``: the division by ``N`` is *outside* the square root.
    This is not an RMSE (that would be ``sqrt(sum / N)``), but it is what the published SCARED and
    KITTI numbers were computed with, so we keep it to stay comparable. A prediction that is all at
    the first position (``sum(pred ** 2) = 0``) gets ``s = 0``.

    Args:
        gt_xyz: `(N, 3)` ground-truth camera positions, dataset unit (mm for SCARED).
        pred_xyz: `(N, 3)` predicted positions, any scale.

    Returns:
        The snippet ATE in the unit of `gt_xyz`.

    Raises:
        TypeError: non-tensor or integer input.
        ValueError: shapes other than `(N, 3)` with the same `N >= 1`, different devices, NaN/inf.

    Examples:
        >>> gt = torch.tensor([[0.0, 0, 0], [0, 0, 1], [0, 0, 2]])
        >>> ate(gt, 0.1 * gt)                          # right up to scale
        0.0
        >>> ate(gt, torch.tensor([[0.0, 0, 0], [0, 1, 0], [0, 2, 0]]))  # orthogonal: s = 0, sqrt(5) / 3
        0.7453559924999299
    """
    gt, pred = _pose_pair(gt_xyz, pred_xyz, "N 3", "gt_xyz", "pred_xyz")
    return float(_ate(gt[None], pred[None])[0])


def rotation_error(gt_R: ArrayLike, pred_R: ArrayLike) -> float:
    """Mean rotation angle between ground-truth and predicted orientations of one snippet (AF-SfMLearner).

    For each ``i``, ``R = gt_R[i] @ inv(pred_R[i])`` and its angle is
    ``arctan2(||(R01 - R10, R12 - R21, R02 - R20)||, trace(R) - 1)``; the result is the mean over ``i``.

    Args:
        gt_R: `(N, 3, 3)` ground-truth rotation matrices.
        pred_R: `(N, 3, 3)` predicted rotation matrices.

    Returns:
        The mean angle in radians, in ``[0, pi]``.

    Raises:
        TypeError: non-tensor or integer input.
        ValueError: shapes other than `(N, 3, 3)` with the same `N >= 1`, different devices, NaN/inf.

    Examples:
        >>> import math
        >>> c, s = math.cos(0.3), math.sin(0.3)
        >>> rot_z = torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        >>> round(rotation_error(torch.stack([torch.eye(3), rot_z]), torch.eye(3).expand(2, 3, 3)), 6)
        0.15
    """
    gt, pred = _pose_pair(gt_R, pred_R, "N 3 3", "gt_R", "pred_R")
    return float(_rotation_error(gt[None], pred[None])[0])


def snippet_pose_errors(gt_rel: ArrayLike, pred_rel: ArrayLike, snippet_length: int = 5) -> dict[str, float]:
    """ATE and rotation error over every full snippet of a trajectory of relative poses.

    Every window of ``snippet_length - 1`` consecutive relative transforms (starts
    ``0 .. N - snippet_length + 1``) is chained with `chain_relative_poses`; `ate` runs on the
    ``snippet_length`` positions and `rotation_error` on the ``snippet_length`` rotations (the
    first, identity for both, included, as in AF-SfMLearner). Monodepth2 and AF-SfMLearner also score
    shorter windows at the end of the sequence; we score full windows only.

    Args:
        gt_rel: `(N, 4, 4)` ground-truth relative transforms, ``gt_rel[i]`` mapping camera ``i + 1``
            points into camera ``i``; translation in the dataset unit (mm for SCARED).
        pred_rel: `(N, 4, 4)` predicted relative transforms, same convention, any scale.
        snippet_length: frames per snippet (5 in the published protocols), `>= 2`.

    Returns:
        Dict with ``ate_mean``, ``ate_std`` (dataset unit), ``re_mean``, ``re_std`` (radians; std is
        the population std, as ``np.std``) and ``num_snippets``.

    Raises:
        TypeError: non-tensor or integer input.
        ValueError: shapes other than `(N, 4, 4)`, different `N`, `N < snippet_length - 1`,
            `snippet_length < 2`, non-rigid last rows or NaN/inf.

    Examples:
        >>> gt_step = torch.eye(4); gt_step[2, 3] = 2.0      # 2 mm forward per frame
        >>> pred_step = torch.eye(4); pred_step[2, 3] = 0.5  # right direction, wrong scale
        >>> out = snippet_pose_errors(gt_step.expand(6, 4, 4), pred_step.expand(6, 4, 4))
        >>> out["num_snippets"], out["ate_mean"], out["re_mean"]
        (3, 0.0, 0.0)
    """
    if isinstance(snippet_length, bool) or not isinstance(snippet_length, int) or snippet_length < 2:
        raise ValueError(f"snippet_length: expected an integer >= 2, got {snippet_length!r}")
    window = snippet_length - 1
    why = " (snippet_length - 1 relative poses)"
    gt, pred = _pose_pair(gt_rel, pred_rel, "N 4 4", "gt_rel", "pred_rel", min_n=window, why=why)
    # (S, window, 4, 4) views of every full window.
    gt_poses = _chain(gt.unfold(0, window, 1).permute(0, 3, 1, 2))
    pred_poses = _chain(pred.unfold(0, window, 1).permute(0, 3, 1, 2))
    ates = _ate(gt_poses[..., :3, 3], pred_poses[..., :3, 3]).cpu().numpy()
    res = _rotation_error(gt_poses[..., :3, :3], pred_poses[..., :3, :3]).cpu().numpy()
    return {
        "ate_mean": float(np.mean(ates)),
        "ate_std": float(np.std(ates)),
        "re_mean": float(np.mean(res)),
        "re_std": float(np.std(res)),
        "num_snippets": len(ates),
    }
