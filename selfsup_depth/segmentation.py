"""NMF co-segmentation (paper §2.3, Eq. 4): factorise VGG features V ≈ P Q into semantic pseudo-labels.

The features of the N views of a sample are stacked into V of shape `(N·H·W, C)` (row
``view·H·W + y·W + x``), factorised with multiplicative updates into P `(N·H·W, K)` and Q `(K, C)`,
and the rows of P are turned into a segmentation S = softmax(P / τ) over the K factors.

Three update rules (see ``docs/api/segmentation.md`` for the equations):

- ``"lee_seung"``: plain Frobenius NMF (Lee & Seung 2001), step for step scikit-learn's ``solver="mu"``.
- ``"ding"`` (default): orthogonal NMF with Q Qᵀ ≈ I and Ding et al.'s square-root rule (KDD 2006).
- ``"choi"``: Choi's Stiefel natural-gradient rule (IJCNN 2008) with L2 row normalisation of Q.

Numerics: float32 or float64 (half is promoted), autocast off, no autograd. V is divided by its mean
internally, so the denominator floor `eps` is relative and nothing depends on V's unit; entries of P
and Q are floored at √(smallest normal float) so they never turn (slow) subnormal. Randomness comes
from a `torch.Generator` only; the global RNG is never used.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from numbers import Integral, Real

import torch
import torch.nn.functional as F
from torch import nn

from selfsup_depth._checks import check_choice, check_finite, check_floating, check_same_device, check_tensor

__all__ = [
    "DEFAULT_SEED",
    "METHODS",
    "NMFClusterer",
    "NMFResult",
    "SegmentationResult",
    "nmf",
    "nmf_segment",
    "one_hot_labels",
    "upsample_segmentation",
]

logger = logging.getLogger(__name__)

METHODS = ("lee_seung", "ding", "choi")
#: Seed of the generator created when ``generator=None`` (so that a call is reproducible by default).
DEFAULT_SEED = 0
#: Default denominator floor per compute dtype, in units of the mean-normalised V.
_DEFAULT_EPS = {torch.float32: 1e-7, torch.float64: 1e-10}
_MAX_RETRIES = 3


@dataclass(frozen=True)
class NMFResult:
    """The factors of V ≈ P Q and how well they fit.

    Per-matrix quantities have shape ``()`` for a single V `(n, m)` and `(B,)` for a batch.

    Attributes:
        P: `(n, k)` or `(B, n, k)`, non-negative; row i holds pixel i's weights on the k factors.
        Q: `(k, m)` or `(B, k, m)`, non-negative; row j is the j-th factor over the m channels.
        reconstruction_error: ``‖V − P Q‖_F`` per matrix, in V's unit.
        orthogonality_error: ``‖Q Qᵀ − I‖_F`` per matrix (scale-dependent for ``"lee_seung"``).
        iterations: int64, the number of update iterations each matrix used.
    """

    P: torch.Tensor
    Q: torch.Tensor
    reconstruction_error: torch.Tensor
    orthogonality_error: torch.Tensor
    iterations: torch.Tensor


@dataclass(frozen=True)
class SegmentationResult:
    """NMF pseudo-labels of N views.

    Attributes:
        segmentation: S = softmax(P / temperature) over K, `(N, K, H, W)` or `(B, N, K, H, W)`.
        labels: argmax of S over K, int64, `(N, H, W)` or `(B, N, H, W)`.
        factorization: the `NMFResult` of V `(N·H·W, C)` (or `(B, N·H·W, C)`).
    """

    segmentation: torch.Tensor
    labels: torch.Tensor
    factorization: NMFResult


def _check_int(value: object, name: str, low: int, high: int | None = None, what: str = "") -> int:
    if isinstance(value, bool) or not isinstance(value, Integral):
        raise TypeError(f"{name}: expected an int, got {type(value).__name__}")
    value = int(value)
    if value < low or (high is not None and value > high):
        bound = f"{low} <= {name} <= {high}{what}" if high is not None else f"{name} >= {low}"
        raise ValueError(f"{name}: expected {bound}, got {value}")
    return value


def _check_real(value: object, name: str, *, positive: bool) -> float:
    if isinstance(value, bool) or not isinstance(value, Real):
        raise TypeError(f"{name}: expected a real number, got {type(value).__name__}")
    value = float(value)
    if not math.isfinite(value) or value < 0 or (positive and value == 0):
        raise ValueError(f"{name}: expected a finite number {'> 0' if positive else '>= 0'}, got {value}")
    return value


def _check_nonnegative(x: torch.Tensor, name: str, hint: str = "") -> None:
    x = x.detach()
    check_finite(x, name)
    if x.numel() and (low := float(x.min())) < 0:
        raise ValueError(f"{name}: expected non-negative values, got minimum {low:.4g}{hint}")


def _compute_dtype(dtype: torch.dtype) -> torch.dtype:
    return torch.float64 if dtype == torch.float64 else torch.float32


def _random_init(
    batch: int, n: int, m: int, k: int, generator: torch.Generator, device: torch.device, dtype: torch.dtype
) -> tuple[torch.Tensor, torch.Tensor]:
    scale = math.sqrt(1.0 / k)  # scikit-learn's sqrt(mean(V) / k) for the mean-normalised V
    P = torch.randn(batch, n, k, generator=generator, device=generator.device, dtype=dtype)
    Q = torch.randn(batch, k, m, generator=generator, device=generator.device, dtype=dtype)
    return (P.abs_() * scale).to(device), (Q.abs_() * scale).to(device)


def _nndsvda(V: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """NNDSVD (Boutsidis & Gallopoulos 2008) per matrix, zeros filled with mean(V), as scikit-learn."""
    U, S, Vh = torch.linalg.svd(V, full_matrices=False)
    x, y, S = U[..., :k], Vh[:, :k, :], S[:, :k]
    xp, xn, yp, yn = x.clamp_min(0), (-x).clamp_min(0), y.clamp_min(0), (-y).clamp_min(0)
    tiny = torch.finfo(V.dtype).tiny
    xpn, xnn = xp.norm(dim=1).clamp_min(tiny), xn.norm(dim=1).clamp_min(tiny)  # (B, k)
    ypn, ynn = yp.norm(dim=2).clamp_min(tiny), yn.norm(dim=2).clamp_min(tiny)
    positive = xpn * ypn > xnn * ynn
    sigma = torch.where(positive, xpn * ypn, xnn * ynn)
    u = torch.where(positive[:, None, :], xp / xpn[:, None, :], xn / xnn[:, None, :])
    v = torch.where(positive[:, :, None], yp / ypn[:, :, None], yn / ynn[:, :, None])
    u[..., 0], v[:, 0, :], sigma[:, 0] = x[..., 0].abs(), y[:, 0, :].abs(), 1.0  # Perron vector
    lbd = (S * sigma).sqrt()
    P, Q = u * lbd[:, None, :], v * lbd[:, :, None]
    mean = V.mean(dim=(1, 2), keepdim=True)
    return torch.where(P < 1e-6, mean, P), torch.where(Q < 1e-6, mean, Q)


def _blockwise_t_mm(A: torch.Tensor, B: torch.Tensor, blocks: int) -> torch.Tensor:
    """Aᵀ B `(batch, a, b)` for A `(batch, n, a)`, B `(batch, n, b)`, as a sum over row blocks."""
    batch, n, a = A.shape
    rows = n // blocks * blocks if blocks >= 2 else 0
    if rows == 0:
        return A.mT @ B
    head_A = A[:, :rows].reshape(batch * blocks, rows // blocks, a)
    head_B = B[:, :rows].reshape(batch * blocks, rows // blocks, B.shape[2])
    out = (head_A.mT @ head_B).view(batch, blocks, a, -1).sum(1)
    return out if rows == n else out.add_(A[:, rows:].mT @ B[:, rows:])


def _pt_v(P: torch.Tensor, V: torch.Tensor) -> torch.Tensor:
    """Pᵀ V `(B, k, m)`. MKL runs this reduction on one thread, so on CPU a batch smaller than the
    thread count is split along n (about 2x faster on two cores), where that needs no copy of V."""
    batch, n, _ = P.shape
    blocks = torch.get_num_threads() // batch if V.device.type == "cpu" else 1
    if V[0].numel() < 1 << 16 or (batch > 1 and blocks > 1 and n % blocks):
        blocks = 1
    return _blockwise_t_mm(P, V, blocks)


def _gram(P: torch.Tensor) -> torch.Tensor:
    """Pᵀ P `(B, k, k)` in blocks of 256 rows: MKL's float32 sum of this long reduction into a tiny
    output is off by ~1e-6 (14x numpy's), which 50 iterations amplify to 1e-4; blocks give ~5e-8."""
    return _blockwise_t_mm(P, P, P.shape[1] // 256)


def _step(V: torch.Tensor, P: torch.Tensor, Q: torch.Tensor, method: str, eps: float, floor: float) -> None:
    """One multiplicative update, in place: P first, then Q (scikit-learn's order for W, H)."""
    P.mul_((V @ Q.mT).div_((P @ (Q @ Q.mT)).clamp_min_(eps))).clamp_min_(floor)
    PtV = _pt_v(P, V)
    if method == "lee_seung":
        Q.mul_(PtV.div_((_gram(P) @ Q).clamp_min_(eps))).clamp_min_(floor)
    elif method == "ding":
        Q.mul_(PtV.div_(((PtV @ Q.mT) @ Q).clamp_min_(eps)).sqrt_()).clamp_min_(floor)
    else:  # choi, then move the row norms of Q into P (P Q is unchanged)
        Q.mul_(PtV.div_(((Q @ PtV.mT) @ Q).clamp_min_(eps))).clamp_min_(floor)
        norms = Q.norm(dim=2, keepdim=True).clamp_min_(eps)
        Q.div_(norms)
        P.mul_(norms.mT)


def _residual(V: torch.Tensor, P: torch.Tensor, Q: torch.Tensor) -> torch.Tensor:
    """‖V − PQ‖_F per matrix `(B,)`: norms of rows, then of those in float64 (a flat float32 norm of
    millions of entries is off by ~1e-4)."""
    rows = torch.linalg.vector_norm(torch.baddbmm(V, P, Q, alpha=-1), dim=2)
    return torch.linalg.vector_norm(rows, dim=1, dtype=torch.float64).to(V.dtype)


def _iterate(V, P, Q, method: str, iters: int, tol: float, eps: float) -> torch.Tensor:
    """Run up to `iters` updates in place; return the iterations used per matrix `(B,)`.

    Every 10 iterations (10, 20, ..., as scikit-learn) a matrix stops when
    ``|err_prev − err| / err_init < tol``; a stopped matrix is frozen while the others go on, so a
    batch gives the same result as its matrices one by one.
    """
    floor = math.sqrt(torch.finfo(V.dtype).tiny)
    used = torch.full((V.shape[0],), iters, dtype=torch.int64, device=V.device)
    checking = tol > 0 and iters >= 10
    err_init = err_prev = _residual(V, P, Q) if checking else None
    active = torch.ones(V.shape[0], dtype=torch.bool, device=V.device)
    all_active = True
    for it in range(1, iters + 1):
        if not all_active:
            P_kept, Q_kept = P.clone(), Q.clone()
        _step(V, P, Q, method, eps, floor)
        if not all_active:
            P.copy_(torch.where(active[:, None, None], P, P_kept))
            Q.copy_(torch.where(active[:, None, None], Q, Q_kept))
        if checking and it % 10 == 0:
            err = _residual(V, P, Q)
            done = active & ((err_prev - err).abs() < tol * err_init)
            used[done] = it
            active &= ~done
            if not bool(active.any()):
                logger.debug("nmf: every matrix converged after %d iterations", it)
                break
            all_active = bool(active.all())
            err_prev = err
    return used


def _check_init(init, V: torch.Tensor, k: int, batched: bool) -> tuple[torch.Tensor, torch.Tensor] | str:
    if isinstance(init, str):
        if init not in ("random", "nndsvda"):
            raise ValueError(f"init: expected 'random', 'nndsvda' or a (P0, Q0) tuple, got {init!r}")
        if init == "nndsvda" and k > min(V.shape[-2:]):
            raise ValueError(f"init: 'nndsvda' needs k <= min(n, m) = {min(V.shape[-2:])}, got k={k}")
        return init
    if not isinstance(init, (tuple, list)) or len(init) != 2:
        raise TypeError(f"init: expected 'random', 'nndsvda' or a (P0, Q0) tuple, got {type(init).__name__}")
    lead = f"{V.shape[0]}, " if batched else ""
    n, m = V.shape[-2:]
    for name, x, shape in (("init[0] (P0)", init[0], (n, k)), ("init[1] (Q0)", init[1], (k, m))):
        check_floating(x, name)
        expected = (*V.shape[:-2], *shape)
        if tuple(x.shape) != expected:
            raise ValueError(f"{name}: expected shape ({lead}{shape[0]}, {shape[1]}), got {tuple(x.shape)}")
        check_same_device([("V", V), (name, x)])
        _check_nonnegative(x, name)
    return init[0], init[1]


def nmf(
    V: torch.Tensor,
    k: int,
    *,
    method: str = "ding",
    iters: int = 50,
    tol: float = 1e-4,
    eps: float | None = None,
    generator: torch.Generator | None = None,
    init: str | tuple[torch.Tensor, torch.Tensor] = "random",
) -> NMFResult:
    """Factorise non-negative V ≈ P Q with multiplicative updates (one matrix or a batch at once).

    Args:
        V: `(n, m)` or `(B, n, m)`, non-negative and finite; rows are samples (pixels), columns are
            channels. Half precision is promoted to float32; float64 stays float64.
        k: number of factors, ``1 <= k <= m``.
        method: ``"lee_seung"``, ``"ding"`` (orthogonal Q, the paper's Eq. 4) or ``"choi"``.
        iters: maximum number of iterations (each updates P, then Q).
        tol: every 10 iterations a matrix stops once ``|err_prev − err| / err_init < tol``, with
            ``err = ‖V − PQ‖_F``; ``0`` runs exactly `iters` iterations. In a batch each matrix stops
            on its own (it is frozen while the others continue).
        eps: floor of every denominator, relative to V's mean; default 1e-7 (float32) or 1e-10
            (float64).
        generator: source of the random init and of re-initialisations; ``None`` uses a fresh
            generator seeded with `DEFAULT_SEED`. A batch draws P0 `(B, n, k)` then Q0 `(B, k, m)`.
        init: ``"random"`` (``sqrt(mean(V)/k)·|N(0, 1)|``, scikit-learn's), ``"nndsvda"``
            (NNDSVD with zeros filled by the mean, per matrix) or a tuple ``(P0, Q0)`` shaped like P
            and Q.

    Returns:
        An `NMFResult`, in float32 or float64, with no autograd history. If the factors become
        non-finite, the failed matrices are restarted from a random init (at most 3 times) before a
        `RuntimeError` is raised.

    Examples:
        >>> V = torch.rand(60, 8)
        >>> out = nmf(V, 3, method="lee_seung", iters=20, tol=0)
        >>> out.P.shape, out.Q.shape, int(out.iterations)
        (torch.Size([60, 3]), torch.Size([3, 8]), 20)
        >>> bool(out.reconstruction_error < torch.linalg.norm(V))
        True
        >>> nmf(torch.rand(2, 60, 8), 3).orthogonality_error.shape
        torch.Size([2])
    """
    check_floating(V, "V")
    if V.dim() not in (2, 3) or 0 in V.shape:
        raise ValueError(f"V: expected shape (n, m) or (B, n, m) with n, m >= 1, got {tuple(V.shape)}")
    _check_nonnegative(V, "V")
    return _nmf(V, k, method=method, iters=iters, tol=tol, eps=eps, generator=generator, init=init)


def _nmf(
    V: torch.Tensor,
    k: int,
    *,
    method: str,
    iters: int,
    tol: float,
    eps: float | None,
    generator: torch.Generator | None,
    init: str | tuple[torch.Tensor, torch.Tensor],
) -> NMFResult:
    """`nmf` for a V already checked to be finite, non-negative and (n, m) or (B, n, m)."""
    batched = V.dim() == 3
    k = _check_int(k, "k", 1, V.shape[-1], " (the number of columns/channels of V)")
    check_choice(method, METHODS, "method")
    iters = _check_int(iters, "iters", 0)
    tol = _check_real(tol, "tol", positive=False)
    dtype = _compute_dtype(V.dtype)
    eps = _DEFAULT_EPS[dtype] if eps is None else _check_real(eps, "eps", positive=True)
    if generator is not None and not isinstance(generator, torch.Generator):
        raise TypeError(f"generator: expected a torch.Generator or None, got {type(generator).__name__}")
    start = _check_init(init, V, k, batched)
    generator = generator if generator is not None else torch.Generator().manual_seed(DEFAULT_SEED)

    with torch.no_grad(), torch.autocast(V.device.type, enabled=False):
        V3 = V.detach().to(dtype).reshape(-1, *V.shape[-2:])
        # Work on V / mean(V): eps and the floor are then relative, and nothing depends on V's unit.
        mean = V3.mean(dim=(1, 2), keepdim=True)
        if not bool(torch.isfinite(mean).all()):  # the sum overflowed: redo it in float64
            mean = V3.double().mean(dim=(1, 2), keepdim=True).to(dtype)
        mean = mean.clamp_min(torch.finfo(dtype).tiny)
        Vn = (V3 / mean).contiguous()
        # Lee-Seung factors scale as (√s, √s); the orthogonal rules keep Q Qᵀ ≈ I, so P takes all of s.
        if method == "lee_seung":
            scale_P = scale_Q = mean.sqrt()
        else:
            scale_P, scale_Q = mean, torch.ones_like(mean)
        if isinstance(start, tuple):
            P = start[0].detach().to(dtype).reshape(V3.shape[0], -1, k) / scale_P
            Q = start[1].detach().to(dtype).reshape(V3.shape[0], k, -1) / scale_Q
        elif start == "nndsvda":
            P, Q = _nndsvda(Vn, k)
        else:
            P, Q = _random_init(*Vn.shape, k, generator, V.device, dtype)
        used = _iterate(Vn, P, Q, method, iters, tol, eps)
        for attempt in range(_MAX_RETRIES + 1):
            bad = ~(torch.isfinite(P).all(dim=(1, 2)) & torch.isfinite(Q).all(dim=(1, 2)))
            if not bool(bad.any()):
                break
            if attempt == _MAX_RETRIES:
                raise RuntimeError(
                    f"nmf: factors of {int(bad.sum())} matrices stayed non-finite after {_MAX_RETRIES} "
                    f"random restarts (method={method!r}, eps={eps})"
                )
            logger.warning("nmf: non-finite factors for %d matrices, restart %d", int(bad.sum()), attempt + 1)
            P_new, Q_new = _random_init(int(bad.sum()), *Vn.shape[1:], k, generator, V.device, dtype)
            used[bad] = _iterate(Vn[bad], P_new, Q_new, method, iters, tol, eps)
            P[bad], Q[bad] = P_new, Q_new
        err = _residual(Vn, P, Q) * mean.view(-1)
        P, Q = P * scale_P, Q * scale_Q
        eye = torch.eye(k, dtype=dtype, device=V.device)
        orth = torch.linalg.matrix_norm(Q @ Q.mT - eye)
    if not batched:
        P, Q, err, orth, used = P[0], Q[0], err[0], orth[0], used[0]
    return NMFResult(P=P, Q=Q, reconstruction_error=err, orthogonality_error=orth, iterations=used)


def _features_to_matrix(features: torch.Tensor) -> tuple[torch.Tensor, tuple[int, ...]]:
    """(N, C, H, W) -> (N·H·W, C) and (B, N, C, H, W) -> (B, N·H·W, C), row = view·H·W + y·W + x."""
    if features.dim() == 4:
        N, C, H, W = features.shape
        return features.permute(0, 2, 3, 1).reshape(N * H * W, C), (N, H, W)
    B, N, C, H, W = features.shape
    return features.permute(0, 1, 3, 4, 2).reshape(B, N * H * W, C), (B, N, H, W)


def nmf_segment(
    features: torch.Tensor,
    k: int = 4,
    *,
    method: str = "ding",
    iters: int = 50,
    tol: float = 1e-4,
    temperature: float = 1.0,
    eps: float | None = None,
    generator: torch.Generator | None = None,
    init: str | tuple[torch.Tensor, torch.Tensor] = "random",
) -> SegmentationResult:
    """Co-segment N views into K semantic classes by NMF of their features (paper §2.3).

    Args:
        features: non-negative feature maps of the N views, `(N, C, H, W)`, or a batch of samples
            `(B, N, C, H, W)` (one factorisation per sample); e.g. VGG relu5_4 activations.
        k: number of classes K, ``1 <= k <= C``.
        method: update rule, as in `nmf`.
        iters: maximum number of iterations, as in `nmf`.
        tol: early-stopping tolerance, as in `nmf`.
        temperature: τ in S = softmax(P / τ); S depends on the scale of the features (P carries
            their unit), so a larger τ gives softer maps.
        eps: denominator floor, as in `nmf`.
        generator: source of the random init, as in `nmf`.
        init: ``"random"``, ``"nndsvda"`` or ``(P0, Q0)`` with P0 `(N·H·W, K)` (or
            `(B, N·H·W, K)`), as in `nmf`; V is `(N·H·W, C)` with row ``view·H·W + y·W + x``.

    Returns:
        A `SegmentationResult` with S `(N, K, H, W)` (or `(B, N, K, H, W)`), the argmax labels
        `(N, H, W)` (or `(B, N, H, W)`) and the factorisation. Nothing requires grad.

    Examples:
        >>> feats = torch.rand(3, 16, 6, 8)  # 3 views, 16 channels, 6x8 pixels
        >>> out = nmf_segment(feats, 4)
        >>> out.segmentation.shape, out.labels.shape
        (torch.Size([3, 4, 6, 8]), torch.Size([3, 6, 8]))
        >>> torch.allclose(out.segmentation.sum(1), torch.ones(3, 6, 8))
        True
    """
    check_floating(features, "features")
    if features.dim() not in (4, 5) or 0 in features.shape:
        raise ValueError(
            f"features: expected shape (N, C, H, W) or (B, N, C, H, W), got {tuple(features.shape)}"
        )
    _check_nonnegative(features, "features", " (apply a ReLU to the features first)")
    channels = features.shape[-3]
    k = _check_int(k, "k", 1, channels, " (C, the number of feature channels)")
    temperature = _check_real(temperature, "temperature", positive=True)
    V, lead = _features_to_matrix(features)
    result = _nmf(V, k, method=method, iters=iters, tol=tol, eps=eps, generator=generator, init=init)
    P = result.P.view(*lead, k)
    segmentation = torch.softmax(P / temperature, dim=-1).movedim(-1, -3)
    return SegmentationResult(segmentation=segmentation, labels=P.argmax(dim=-1), factorization=result)


class NMFClusterer(nn.Module):
    """Module form of `nmf_segment`: NMF pseudo-labels of N views' features, hyper-parameters stored.

    Args:
        k: number of classes K (the paper uses 3 or 4).
        method: ``"ding"`` (orthogonal, the paper's), ``"lee_seung"`` or ``"choi"``.
        iters: maximum number of iterations.
        tol: early-stopping tolerance (0 runs all `iters`).
        temperature: τ in S = softmax(P / τ).
        eps: denominator floor (default per dtype, see `nmf`).
        seed: with no `generator`, each call draws its random init from a fresh generator seeded
            with `seed`, so the same features give the same labels on every call.
        generator: a generator used (and advanced) by every call instead.
        init: ``"random"``, ``"nndsvda"`` or a ``(P0, Q0)`` tuple, as in `nmf`.

    Examples:
        Pseudo-labels for a target and two source frames, brought to the depth resolution:

        >>> clusterer = NMFClusterer(k=4)
        >>> feats = torch.relu(torch.randn(3, 32, 8, 10))  # target + 2 sources, (N, C, H, W)
        >>> out = clusterer(feats)
        >>> out.segmentation.shape, out.labels.dtype, out.segmentation.requires_grad
        (torch.Size([3, 4, 8, 10]), torch.int64, False)
        >>> S = upsample_segmentation(out.segmentation, (128, 160))  # (N, K, H, W) at depth size
        >>> target = one_hot_labels(S[:1].argmax(1), 4)  # one-hot target labels, (1, K, H, W)
        >>> S.shape, target.shape
        (torch.Size([3, 4, 128, 160]), torch.Size([1, 4, 128, 160]))
    """

    def __init__(
        self,
        k: int = 4,
        method: str = "ding",
        iters: int = 50,
        tol: float = 1e-4,
        temperature: float = 1.0,
        *,
        eps: float | None = None,
        seed: int = DEFAULT_SEED,
        generator: torch.Generator | None = None,
        init: str | tuple[torch.Tensor, torch.Tensor] = "random",
    ) -> None:
        super().__init__()
        check_choice(method, METHODS, "method")
        self.k = _check_int(k, "k", 1)
        self.method, self.iters, self.tol, self.temperature = method, iters, tol, temperature
        self.eps, self.seed, self.generator, self.init = eps, seed, generator, init

    def forward(self, features: torch.Tensor) -> SegmentationResult:
        """Segment `features` `(N, C, H, W)` or `(B, N, C, H, W)`; see `nmf_segment`."""
        generator = self.generator if self.generator is not None else torch.Generator().manual_seed(self.seed)
        return nmf_segment(
            features, self.k, method=self.method, iters=self.iters, tol=self.tol,
            temperature=self.temperature, eps=self.eps, generator=generator, init=self.init,
        )

    def extra_repr(self) -> str:
        return f"k={self.k}, method={self.method!r}, iters={self.iters}, tol={self.tol}, temperature={self.temperature}"


def upsample_segmentation(S: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """Resize a segmentation to another resolution (e.g. features' stride 16 -> the depth map).

    Bilinear with ``align_corners=False``; the classes are renormalised to sum to 1 per pixel.

    Args:
        S: class probabilities `(..., K, h, w)` (e.g. `(N, K, h, w)` or `(B, N, K, h, w)`).
        size: the output `(H, W)`.

    Returns:
        `(..., K, H, W)`, differentiable in `S`.

    Examples:
        >>> S = torch.softmax(torch.randn(2, 4, 6, 8), dim=1)
        >>> up = upsample_segmentation(S, (24, 32))
        >>> up.shape, torch.allclose(up.sum(1), torch.ones(2, 24, 32))
        (torch.Size([2, 4, 24, 32]), True)
    """
    check_floating(S, "S")
    if S.dim() < 3:
        raise ValueError(f"S: expected shape (..., K, h, w), got {tuple(S.shape)}")
    if not (isinstance(size, (tuple, list)) and len(size) == 2):
        raise TypeError(f"size: expected a (H, W) tuple of ints, got {size!r}")
    size = (_check_int(size[0], "size[0]", 1), _check_int(size[1], "size[1]", 1))
    flat = S.reshape(-1, *S.shape[-3:])
    up = F.interpolate(flat, size=size, mode="bilinear", align_corners=False)
    up = up / up.sum(dim=1, keepdim=True).clamp_min(torch.finfo(up.dtype).tiny)
    return up.view(*S.shape[:-2], *size)


def one_hot_labels(labels: torch.Tensor, k: int, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """One-hot maps of integer labels, the targets of the semantic-consistency loss (Eq. 5).

    Args:
        labels: int labels in ``[0, k)``, `(..., H, W)` (e.g. `(N, H, W)`).
        k: number of classes.
        dtype: floating dtype of the result.

    Returns:
        `(..., K, H, W)` of 0/1 values.

    Examples:
        >>> one_hot_labels(torch.tensor([[[0, 2], [1, 1]]]), 3)[0, :, 0, 1]
        tensor([0., 0., 1.])
    """
    check_tensor(labels, "labels")
    if labels.is_floating_point() or labels.is_complex() or labels.dtype == torch.bool:
        raise TypeError(f"labels: expected an integer tensor, got dtype {labels.dtype}")
    if labels.dim() < 2:
        raise ValueError(f"labels: expected shape (..., H, W), got {tuple(labels.shape)}")
    k = _check_int(k, "k", 1)
    if labels.numel() and (int(labels.min()) < 0 or int(labels.max()) >= k):
        raise ValueError(f"labels: expected values in [0, {k}), got [{int(labels.min())}, {int(labels.max())}]")
    return F.one_hot(labels.long(), k).to(dtype).movedim(-1, -3)
