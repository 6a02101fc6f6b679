"""NMF co-segmentation (paper §2.3, Eq. 4): factorise VGG features V ≈ P Q into semantic pseudo-labels.

The features of the N views of a sample are stacked into V of shape `(N·H·W, C)` (row
``view·H·W + y·W + x``), factorised with multiplicative updates into P `(N·H·W, K)` and Q `(K, C)`,
and the rows of P are turned into a segmentation S = softmax(P / τ) over the K factors.

Three update rules (see ``docs/api/segmentation.md`` for the equations):

- ``"lee_seung"``: plain Frobenius NMF (Lee & Seung 2001), step for step scikit-learn's ``solver="mu"``.
- ``"ding"`` (default): orthogonal NMF with Q Qᵀ ≈ I and Ding et al.'s square-root rule (KDD 2006).
- ``"choi"``: Choi's Stiefel natural-gradient rule (IJCNN 2008) with L2 row normalisation of Q.

Numerics: float32 or float64 (half is promoted), autocast off, no autograd. The factors are those of
V / mean(V), so the denominator floor `eps` is relative and nothing depends on V's unit; entries of
P and Q are floored at √(smallest normal float) so they never turn (slow) subnormal. Randomness
comes from a `torch.Generator` only; the global RNG is never used.

The factorisation lives in `selfsup_depth.segmentation.factorization`, the pseudo-labels built on it
in `selfsup_depth.segmentation.clusterer`; everything public is importable from here.
"""

from __future__ import annotations

from selfsup_depth.segmentation.clusterer import (
    NMFClusterer,
    SegmentationResult,
    nmf_segment,
    one_hot_labels,
    upsample_segmentation,
)
from selfsup_depth.segmentation.factorization import DEFAULT_SEED, METHODS, NMFResult, nmf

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
