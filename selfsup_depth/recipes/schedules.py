"""Schedules of loss weights over a run: the factor on a term's weight at a fraction of the run done.

A recipe learns where its run stands from the engine (`Recipe.set_progress`, ``progress`` in [0, 1]);
an add-on's `AddOn.schedule` turns that into factors on its weights. M-DASS' DA add-on schedules
Eq. 2 with `da_schedule_factor` (``da_schedule``).
"""

from __future__ import annotations

from selfsup_depth._checks import check_choice

__all__ = ["DA_SCHEDULES", "da_schedule_factor"]

DA_SCHEDULES = ("constant", "jdacs", "ramp")
"""Eq. 2 weight schedules (`da_schedule_factor`)."""

_JDACS_MILESTONES = (0.1, 0.2, 0.3, 0.4)
"""JDACS doubles its augmentation weight at epochs 2, 4, 6 and 8; at M-DASS' 20 epochs, these fractions."""


def da_schedule_factor(schedule: str, progress: float, ramp: tuple[float, float] = (0.0, 0.5)) -> float:
    """The factor on ``da_weight`` at `progress` (the fraction of the run done, in [0, 1]).

    - ``"constant"``: 1 throughout (Eq. 2 at its full weight from the first step);
    - ``"jdacs"``: JDACS' growing weight, doubled four times: 1/16 at the start, then x2 at 10, 20,
      30 and 40 % of the run (its epochs 2, 4, 6, 8 of 20), 1 from there on;
    - ``"ramp"``: 0 until ``ramp[0]``, then linear up to 1 at ``ramp[1]`` (a warm-up).

    Examples:
        >>> [da_schedule_factor("jdacs", p) for p in (0.0, 0.15, 0.45)]
        [0.0625, 0.125, 1.0]
        >>> [round(da_schedule_factor("ramp", p, (0.2, 0.6)), 6) for p in (0.1, 0.4, 0.9)]
        [0.0, 0.5, 1.0]
    """
    check_choice(schedule, DA_SCHEDULES, "da_schedule")
    if schedule == "jdacs":
        return 2.0 ** (sum(progress >= m for m in _JDACS_MILESTONES) - len(_JDACS_MILESTONES))
    if schedule == "ramp":
        start, end = ramp
        if progress <= start:
            return 0.0
        return 1.0 if progress >= end else (progress - start) / (end - start)
    return 1.0
