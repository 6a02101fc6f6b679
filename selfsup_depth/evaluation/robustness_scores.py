r"""Robustness scores over a corruption suite: mCE and mRR (RoboDepth) and DERS / mDERS.

All scores read *results*: ``{"clean": metrics, "corruptions": {name: {severity: metrics}}}``, where
each ``metrics`` holds the seven Table-1 means of one evaluation (``abs_rel``, ``sq_rel``, ``rmse``,
``rmse_log``, ``a1``, ``a2``, ``a3``), as :func:`selfsup_depth.evaluation.robustness.evaluate_robustness`
returns them (severity keys may be ints or their strings, as after a JSON round trip).

Definitions, with \(E_{c,s}\) the error of corruption \(c\) at severity \(s\) (one of the
\(S\) severities evaluated) and \(E_\text{clean}\) the error on clean inputs:

- **Corruption error** (RoboDepth, Kong et al. 2023, after ImageNet-C):
  \(\mathrm{CE}_c = \sum_s E_{c,s} / \sum_s E^\text{ref}_{c,s}\), the reference being another model
  evaluated on the same corrupted frames; \(\mathrm{mCE} = \operatorname{mean}_c \mathrm{CE}_c\)
  (below 1: more robust than the reference).
- **Resilience rate** (RoboDepth):
  \(\mathrm{RR}_c = \sum_s (1 - E_{c,s}) / (S\,(1 - E_\text{clean}))\);
  \(\mathrm{mRR} = \operatorname{mean}_c \mathrm{RR}_c\) (1: no loss from the corruption).
- The error \(E\) is Abs-Rel by default (``error="abs_rel"``), or RoboDepth's depth estimation
  score ``"des"`` \(= (\text{Abs-Rel} - \delta_1 + 1) / 2\), the error of its KITTI-C tables.
- **DERS** (Wang et al. 2024, "Benchmarking Robustness of Endoscopic Depth Estimation with
  Synthetically Corrupted Data", as their public ``ders.py`` computes it), per corruption:
  \(\mathrm{DERS}_c = \frac{\sum_{k} \bar e_k / e_{k,\text{clean}}}{\sum_j w_j \bar a_j}
  \exp(-\lambda R)\), with \(k\) over Abs-Rel, Sq-Rel, RMSE, RMSE-log, \(\bar e_k\) their mean over
  the severities; \(\bar a_j\) the mean of \(\delta_1, \delta_2, \delta_3\) over the clean run and the
  severities, \(w = (0.5, 0.3, 0.2)\); \(R\) the mean over the seven metrics of the standard
  deviation over severities of (corrupted − clean); \(\lambda = 1\). It grows with the errors
  (relative to clean) and falls with the accuracy; the factor \(\exp(-\lambda R)\) shrinks it when
  the metrics spread across severities. **mDERS** \(= \operatorname{mean}_c \mathrm{DERS}_c\), the EndoDepth benchmark's
  summary (Reyes-Amezcua et al. 2024).

Which is uncertain: the EndoDepth paper describes mDERS as the mean over corruptions of a score
that combines error, accuracy and robustness; its exact formula was not available to us, so the
DERS above is Wang et al.'s, which fits that description. A summary of EndoDepth reads a higher
mDERS as better, the opposite direction of this formula, and \(R\) mixes units (RMSE in mm): our
mDERS compares models evaluated by this library, not with EndoDepth's published numbers.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from selfsup_depth._names import choose
from selfsup_depth.metrics import DEPTH_METRIC_NAMES

__all__ = [
    "DERS_WEIGHTS",
    "ERROR_KINDS",
    "corruption_error",
    "depth_error",
    "ders",
    "resilience_rate",
    "robustness_summary",
]

ERROR_KINDS = ("abs_rel", "des")
"""The errors mCE and mRR can be computed on: Abs-Rel, or RoboDepth's ``(Abs-Rel - δ1 + 1) / 2``."""

DERS_WEIGHTS = (0.5, 0.3, 0.2)
"""Weights of δ < 1.25, 1.25², 1.25³ in the DERS accuracy term."""

_ERRORS = ("abs_rel", "sq_rel", "rmse", "rmse_log")
_ACCURACIES = ("a1", "a2", "a3")


def depth_error(metrics: Mapping[str, float], error: str = "abs_rel") -> float:
    """The scalar error of one evaluation that mCE and mRR use.

    Examples:
        >>> depth_error({"abs_rel": 0.25, "a1": 0.75}), depth_error({"abs_rel": 0.25, "a1": 0.75}, "des")
        (0.25, 0.25)
    """
    choose(error, dict.fromkeys(ERROR_KINDS), "error")
    if error == "abs_rel":
        return float(metrics["abs_rel"])
    return (float(metrics["abs_rel"]) - float(metrics["a1"]) + 1.0) / 2.0


def corruption_error(errors: Sequence[float], reference: Sequence[float]) -> float | None:
    """``sum(errors) / sum(reference)`` over the same severities; None when the reference sums to 0.

    Examples:
        >>> corruption_error([0.1, 0.2], [0.2, 0.4])
        0.5
    """
    if len(errors) != len(reference) or not errors:
        raise ValueError(f"reference: expected {len(errors)} errors (one per severity), got {len(reference)}")
    total = float(sum(reference))
    return float(sum(errors)) / total if total > 0 else None


def resilience_rate(errors: Sequence[float], clean: float) -> float | None:
    """``mean_s (1 - E_s) / (1 - E_clean)``; None when ``E_clean >= 1``.

    Examples:
        >>> round(resilience_rate([0.2, 0.4], 0.1), 6)  # (0.8 + 0.6) / 2 / 0.9
        0.777778
    """
    if not errors:
        raise ValueError("errors: expected at least one severity")
    if clean >= 1.0:
        return None
    return float(np.mean([1.0 - e for e in errors])) / (1.0 - clean)


def ders(
    clean: Mapping[str, float],
    corrupted: Sequence[Mapping[str, float]],
    *,
    weights: Sequence[float] = DERS_WEIGHTS,
    lam: float = 1.0,
) -> float:
    """DERS of one corruption (see the module docstring): normalised error / accuracy x exp(-lam R).

    Args:
        clean: the seven metrics on clean inputs.
        corrupted: the seven metrics at each severity (usually 1..5).
        weights: weights of δ1, δ2, δ3.
        lam: the robustness weight λ.

    Returns:
        The score (lower is better); ``inf`` when every δ is 0 at every severity (no accuracy to
        divide by: say, unscaled depth far from the truth).

    Raises:
        ValueError: no severity, a clean error of 0, or a missing metric.

    Examples:
        >>> clean = {"abs_rel": 0.1, "sq_rel": 1.0, "rmse": 5.0, "rmse_log": 0.2, "a1": 0.9, "a2": 0.95, "a3": 1.0}
        >>> round(ders(clean, [clean, clean]), 6)  # no change: 4 / (0.45 + 0.285 + 0.2)
        4.278075
    """
    if not corrupted:
        raise ValueError("corrupted: expected the metrics of at least one severity")
    rows = np.array([[float(m[key]) for key in DEPTH_METRIC_NAMES] for m in (clean, *corrupted)])
    base = rows[0, :4]
    if np.any(base <= 0):
        raise ValueError(f"clean: expected positive errors {_ERRORS}, got {base.tolist()}")
    error_term = float(np.sum(rows[1:, :4].mean(axis=0) / base))
    accuracy_term = float(np.sum(rows[:, 4:].mean(axis=0) * np.asarray(weights, dtype=np.float64)))
    robustness = float(np.mean(np.std(rows[1:] - rows[0], axis=0)))
    if accuracy_term == 0:  # no pixel within 1.25**3 of the truth at any severity: unbounded, the worst score
        return math.inf
    return error_term / accuracy_term * math.exp(-lam * robustness)


def _by_severity(table: Mapping[Any, Any]) -> dict[int, Any]:
    return {int(severity): value for severity, value in table.items()}


def _mean(values: Sequence[float | None]) -> float | None:
    kept = [v for v in values if v is not None]
    return float(np.mean(kept)) if kept and len(kept) == len(values) else None


def robustness_summary(
    results: Mapping[str, Any],
    reference: Mapping[str, Any] | None = None,
    *,
    error: str = "abs_rel",
    ders_lambda: float = 1.0,
) -> dict[str, Any]:
    """Per-corruption and overall scores of a robustness run (and of a reference run, for mCE).

    Args:
        results: ``{"clean": metrics, "corruptions": {name: {severity: metrics}}}``.
        reference: the same for the reference model, on the same corruptions and severities.
        error: ``"abs_rel"`` or ``"des"`` (:data:`ERROR_KINDS`) for CE and RR.
        ders_lambda: λ of DERS.

    Returns:
        ``severities``, ``error``, ``clean_abs_rel``, ``corruptions`` (per name: ``abs_rel`` per
        severity, ``mean_abs_rel``, ``ce`` (None without a reference), ``rr``, ``ders``, and for
        occluders ``occluded_abs_rel`` / ``visible_abs_rel`` / ``clean_occluded_abs_rel`` per
        severity), ``mean_abs_rel_per_severity``, ``mean_abs_rel``, ``mce``, ``mrr``, ``mders``.

    Raises:
        ValueError: a reference that lacks a corruption or severity of `results`, or results whose
            corruptions do not share one set of severities.
    """
    choose(error, dict.fromkeys(ERROR_KINDS), "error")
    corruptions = {name: _by_severity(table) for name, table in results["corruptions"].items()}
    severity_sets = {tuple(sorted(table)) for table in corruptions.values()}
    if len(severity_sets) > 1:
        raise ValueError(f"results: expected the same severities for every corruption, got {sorted(severity_sets)}")
    severities = list(severity_sets.pop()) if severity_sets else []
    ref_tables = None
    if reference is not None:
        ref_tables = {name: _by_severity(table) for name, table in reference["corruptions"].items()}
        for name in corruptions:
            missing = [s for s in severities if s not in ref_tables.get(name, {})]
            if missing:
                raise ValueError(f"reference: no result for {name!r} at severities {missing}")
    clean = results["clean"]
    clean_error = depth_error(clean, error)
    per: dict[str, dict[str, Any]] = {}
    for name, table in corruptions.items():
        errors = [depth_error(table[s], error) for s in severities]
        entry: dict[str, Any] = {
            "abs_rel": {s: float(table[s]["abs_rel"]) for s in severities},
            "mean_abs_rel": float(np.mean([table[s]["abs_rel"] for s in severities])),
            "ce": None
            if ref_tables is None
            else corruption_error(errors, [depth_error(ref_tables[name][s], error) for s in severities]),
            "rr": resilience_rate(errors, clean_error),
            "ders": ders(clean, [table[s] for s in severities], lam=ders_lambda),
        }
        for part in ("occluded", "visible", "clean_occluded"):
            if all(isinstance(table[s].get(part), Mapping) for s in severities):
                entry[f"{part}_abs_rel"] = {s: table[s][part].get("abs_rel") for s in severities}
        per[name] = entry
    return {
        "severities": severities,
        "error": error,
        "clean_abs_rel": float(clean["abs_rel"]),
        "corruptions": per,
        "mean_abs_rel_per_severity": {s: float(np.mean([per[name]["abs_rel"][s] for name in per])) for s in severities}
        if per
        else {},
        "mean_abs_rel": _mean([entry["mean_abs_rel"] for entry in per.values()]),
        "mce": None if ref_tables is None else _mean([entry["ce"] for entry in per.values()]),
        "mrr": _mean([entry["rr"] for entry in per.values()]),
        "mders": _mean([entry["ders"] for entry in per.values()]),
    }
