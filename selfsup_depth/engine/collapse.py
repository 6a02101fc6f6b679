"""The collapse detector: a depth output that turns flat, or sits at a depth cap, while the loss falls.

Self-supervised depth has trivial minima. A constant depth map makes the edge-aware smoothness
(Eq. 3) exactly zero, and the masked depth L1 of M-DASS (Eq. 2) exactly zero too; a disparity
sigmoid saturated at 0 or 1 puts the depth at ``max_depth`` or ``min_depth`` everywhere, where no
gradient moves it back. Such a model scores exactly the flat baseline, while its loss looks fine.
The `CollapseMonitor` watches the depth the recipe predicts for the training targets, every step:

- **spread**: per image, the standard deviation of the depth over its mean (inside the image mask
  when the batch has one); the batch's value is the median over its images. A collapsed map has a
  spread of about 1e-6; an untrained ResNet DepthNet about 1e-2 and a trained one 0.1-0.5 (measured
  on the sinus clip at 128x160; see the training guide). Below ``spread_threshold`` (default
  1e-3) the depth is called flat.
- **at a cap**: the fraction of pixels whose depth lies within 1 % of ``max_depth`` (or of
  ``min_depth``). Above ``cap_fraction`` (default 0.95) the depth is called at the cap.
- **split**: more than ``split_fraction`` (default 0.25) of the pixels at a cap, but not all: part
  of the map saturated (AF-SfMLearner's failure on short clips: the rim of the round image far, the
  interior piled up at ``min_depth``). ``rim_ratio`` (the median depth of the mask's outer ring over
  the interior's) is measured beside it.
- **image ignored**: with two or more images in the batch, the share of the per-image log-depth
  pattern that differs between the images, `image_dependence`. A network that outputs the same
  map whatever it sees has a share of 0; on the sinus clip (similar frames, 128x160) the
  full-resolution maps of learning runs measured 0.014-0.075 (0.41 later in training). Below
  ``dependence_threshold`` (default 1e-3) the depth is called image-ignored.

The checks run on the full-resolution depth; with ``scales="all"`` (``collapse_scales``) on
every scale the recipe predicts (a dict ``{scale: depth}``), the coarsest first: the event names
the scale.

A collapse is reported once, at the step it starts (a ``WARNING`` log line and the progress bar's
``collapse`` field), and again only after the depth has recovered and collapsed anew. Every
event is kept in `CollapseMonitor.events`, saved in checkpoints, and returned by the trainer in
``TrainResult.collapse_events``.

Examples:
    >>> import torch
    >>> monitor = CollapseMonitor(min_depth=0.1, max_depth=150.0)
    >>> monitor.update(1, torch.rand(2, 1, 8, 8) + 1.0) is None
    True
    >>> event = monitor.update(2, torch.full((2, 1, 8, 8), 150.0))
    >>> event.step, event.kind
    (2, 'at_max_depth')
"""

from __future__ import annotations

import dataclasses
import logging
from typing import Any

import torch

__all__ = ["CollapseEvent", "CollapseMonitor", "depth_cap_fraction", "depth_spread", "image_dependence", "rim_ratio"]

logger = logging.getLogger(__name__)

_CAP_TOLERANCE = 0.01  # "at a cap": within 1 % of it


def _check_depth(depth: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
    if not isinstance(depth, torch.Tensor) or depth.dim() != 4 or depth.shape[1] != 1:
        shape = tuple(depth.shape) if isinstance(depth, torch.Tensor) else type(depth).__name__
        raise ValueError(f"depth: expected a (B, 1, H, W) tensor, got {shape}")
    if mask is None:
        return torch.ones_like(depth, dtype=torch.bool)
    if mask.shape[-2:] != depth.shape[-2:]:
        mask = torch.nn.functional.interpolate(mask.float(), size=depth.shape[-2:], mode="nearest")
    if mask.shape[0] != depth.shape[0] or mask.shape[1] != 1:
        raise ValueError(f"mask: expected (B, 1, H, W) with B = {depth.shape[0]}, got {tuple(mask.shape)}")
    return mask > 0.5


@torch.no_grad()
def depth_spread(depth: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
    """`(B,)` per-image relative spread of a depth map: std / mean over the pixels inside `mask`.

    Args:
        depth: `(B, 1, H, W)` positive depth (any unit: the ratio has none).
        mask: optional `(B, 1, h, w)` image mask (> 0.5 inside), resized to the depth's size.

    Returns:
        `(B,)` float32; 0 for an image with fewer than two pixels inside the mask.
    """
    keep = _check_depth(depth, mask)
    values = depth.detach().float().flatten(1)
    keep = keep.flatten(1).to(values.dtype)
    count = keep.sum(1)
    mean = (values * keep).sum(1) / count.clamp_min(1)
    var = (((values - mean[:, None]) ** 2) * keep).sum(1) / (count - 1).clamp_min(1)
    spread = var.sqrt() / mean.abs().clamp_min(1e-12)
    return torch.where(count > 1, spread, torch.zeros_like(spread))


@torch.no_grad()
def image_dependence(depth: torch.Tensor, mask: torch.Tensor | None = None) -> float:
    """The share of a batch's log-depth pattern that differs between its images, in [0, 1].

    Each image's log depth minus its mean (inside the pixels every image's mask keeps) is its
    pattern n_i; with m the batch's mean pattern, the share is sum (n_i - m)^2 / sum n_i^2. It is 0
    when every image gets the same map (the network ignores its input) and NaN for one image or a
    batch of constant maps.

    Args:
        depth: `(B, 1, H, W)` positive depth.
        mask: optional `(B, 1, h, w)` image mask.
    """
    keep = _check_depth(depth, mask).all(dim=0, keepdim=True).expand_as(depth)
    if depth.shape[0] < 2 or int(keep[0].sum()) < 2:
        return float("nan")
    log_depth = depth.detach().double().clamp_min(1e-12).log()
    count = keep.sum(dim=(1, 2, 3), keepdim=True)
    pattern = torch.where(keep, log_depth - (log_depth * keep).sum(dim=(1, 2, 3), keepdim=True) / count, 0.0)
    total = float((pattern**2).sum())
    if total <= 0:
        return float("nan")
    return float(((pattern - pattern.mean(dim=0, keepdim=True)) ** 2).sum()) / total


@torch.no_grad()
def rim_ratio(depth: torch.Tensor, mask: torch.Tensor | None = None, width: float = 0.08) -> float:
    """Median depth of the mask's outer ring over the median of the interior (batch median).

    The ring is the pixels of the mask within `width` x the image's smaller side of its edge (of
    the image's edge with no mask). Learning runs on the sinus clip measured 1.2-1.6; a rim gone
    far over a near interior (AF-SfMLearner's split failure) raises it (2.9 in a run that split).
    """
    keep = _check_depth(depth, mask).float()
    radius = max(1, round(width * min(depth.shape[-2:])))
    padded = torch.nn.functional.pad(keep, (radius,) * 4, value=0.0)
    interior = -torch.nn.functional.max_pool2d(-padded, 2 * radius + 1, stride=1) > 0.5
    ring, inner = (keep > 0.5) & ~interior, interior
    ratios = []
    for b in range(depth.shape[0]):
        if ring[b].any() and inner[b].any():
            ratios.append(float(depth[b][ring[b]].median() / depth[b][inner[b]].median().clamp_min(1e-12)))
    return float(torch.tensor(ratios).median()) if ratios else float("nan")


@torch.no_grad()
def depth_cap_fraction(
    depth: torch.Tensor, min_depth: float, max_depth: float, mask: torch.Tensor | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """`(B,)` fractions of the pixels inside `mask` within 1 % of `max_depth`, and of `min_depth`.

    Returns:
        ``(at_max, at_min)``, each `(B,)` float32 in [0, 1].
    """
    keep = _check_depth(depth, mask).flatten(1).float()
    values = depth.detach().float().flatten(1)
    count = keep.sum(1).clamp_min(1)
    at_max = ((values >= max_depth * (1 - _CAP_TOLERANCE)).float() * keep).sum(1) / count
    at_min = ((values <= min_depth * (1 + _CAP_TOLERANCE)).float() * keep).sum(1) / count
    return at_max, at_min


@dataclasses.dataclass(frozen=True)
class CollapseEvent:
    """One collapse: the step it was seen at, its kind and the measurements that called it.

    Attributes:
        step: the global step (1-based: the step just taken).
        kind: ``"flat"`` (spread below the threshold), ``"at_max_depth"``, ``"at_min_depth"``,
            ``"split"`` (part of the map at a cap) or ``"image_ignored"`` (the same map for every image).
        spread: the batch's median per-image depth spread (std / mean) at `scale`.
        cap_fraction: the batch's mean fraction of pixels at the cap of `kind` (both caps for
            ``"split"``; 0 for ``"flat"`` and ``"image_ignored"``).
        scale: the output scale that collapsed (0: full resolution).
        dependence: `image_dependence` at `scale` (NaN for a batch of one).
    """

    step: int
    kind: str
    spread: float
    cap_fraction: float
    scale: int = 0
    dependence: float = float("nan")

    def message(self) -> str:
        """One line for the log: what collapsed, at which step, what it measured."""
        what = {
            "flat": "the predicted depth turned flat",
            "at_max_depth": "the predicted depth sits at max_depth",
            "at_min_depth": "the predicted depth sits at min_depth",
            "split": "part of the predicted depth sits at a depth cap (a split map)",
            "image_ignored": "the predicted depth no longer follows the image (the same map for every image)",
        }[self.kind]
        where = f" at scale {self.scale}" if self.scale else ""
        return (
            f"depth collapse at step {self.step}{where}: {what} (per-image spread std/mean {self.spread:.2g}, "
            f"{100 * self.cap_fraction:.0f} % of pixels at a cap, image dependence {self.dependence:.2g}); "
            "such a model scores about the flat baseline (see the training guide, 'Collapse')"
        )


class CollapseMonitor:
    """Watches the training targets' predicted depth for a collapse; see the module docstring.

    Args:
        min_depth: the recipe's depth floor (`None`: no floor check).
        max_depth: the recipe's depth cap (`None`: no cap check).
        spread_threshold: a batch's median per-image spread below this is "flat".
        cap_fraction: a batch whose mean fraction of pixels at a cap exceeds this is "at the cap".
        split_fraction: more than this fraction at the caps together (and no cap above
            `cap_fraction`) is "split"; 1 turns the check off.
        dependence_threshold: an `image_dependence` below this is "image ignored"; 0 turns it off.
        scales: ``"finest"`` (the default: the full-resolution depth, the one a model delivers) or
            ``"all"`` (every scale given to :meth:`update`, the coarsest first). A coarse head can
            lose its image dependence and recover: AF-SfMLearner's coarsest head on the sinus clip
            fell to 0.0006 at step 39 of a run that learned, so coarse-scale events are early
            warnings, not collapses of the delivered map.
    """

    def __init__(
        self,
        min_depth: float | None = None,
        max_depth: float | None = None,
        *,
        spread_threshold: float = 1e-3,
        cap_fraction: float = 0.95,
        split_fraction: float = 0.25,
        dependence_threshold: float = 1e-3,
        scales: str = "finest",
    ) -> None:
        if not spread_threshold >= 0:
            raise ValueError(f"spread_threshold: expected >= 0, got {spread_threshold!r}")
        if not 0 < cap_fraction <= 1:
            raise ValueError(f"cap_fraction: expected a fraction in (0, 1], got {cap_fraction!r}")
        if not 0 < split_fraction <= 1:
            raise ValueError(f"split_fraction: expected a fraction in (0, 1] (1: off), got {split_fraction!r}")
        if not 0 <= dependence_threshold < 1:
            raise ValueError(f"dependence_threshold: expected a share in [0, 1) (0: off), got {dependence_threshold!r}")
        self.min_depth, self.max_depth = min_depth, max_depth
        self.spread_threshold, self.cap_fraction = spread_threshold, cap_fraction
        self.split_fraction, self.dependence_threshold = split_fraction, dependence_threshold
        if scales not in ("finest", "all"):
            raise ValueError(f"scales: expected 'finest' or 'all', got {scales!r}")
        self.scales = scales
        self.events: list[CollapseEvent] = []
        self.collapsed = False
        self.last: dict[str, float] = {}
        self.actions: list[dict[str, Any]] = []
        """What training did about the collapses (`selfsup_depth.engine.rollback`), saved in checkpoints."""

    @classmethod
    def for_recipe(cls, recipe: Any, config: Any) -> CollapseMonitor:
        """The monitor of a trainer: the recipe config's depth caps, the `TrainerConfig`'s thresholds."""
        caps = getattr(recipe, "config", None)
        return cls(
            getattr(caps, "min_depth", None),
            getattr(caps, "max_depth", None),
            spread_threshold=config.collapse_spread,
            cap_fraction=config.collapse_cap_fraction,
            split_fraction=config.collapse_split_fraction,
            dependence_threshold=config.collapse_dependence,
            scales=config.collapse_scales,
        )

    def watch(self, step: int, depth: Any, mask: Any = None) -> CollapseEvent | None:
        """:meth:`update`, and a ``WARNING`` log line with the event's message when a collapse starts."""
        event = self.update(step, depth, mask if isinstance(mask, torch.Tensor) else None)
        if event is not None:
            logger.warning("%s", event.message())
        return event

    def measure(self, depth: torch.Tensor, mask: torch.Tensor | None = None) -> dict[str, float]:
        """``{"depth_spread", "at_max_depth", "at_min_depth", "image_dependence", "rim_ratio"}`` of one
        batch at one scale (logged by the trainer for scale 0)."""
        spread = float(depth_spread(depth, mask).median())
        at_max = at_min = 0.0
        if self.max_depth is not None and self.min_depth is not None:
            high, low = depth_cap_fraction(depth, self.min_depth, self.max_depth, mask)
            at_max, at_min = float(high.mean()), float(low.mean())
        return {
            "depth_spread": spread,
            "at_max_depth": at_max,
            "at_min_depth": at_min,
            "image_dependence": image_dependence(depth, mask),
            "rim_ratio": rim_ratio(depth, mask),
        }

    def _kind(self, m: dict[str, float]) -> str | None:
        if m["at_max_depth"] > self.cap_fraction:
            return "at_max_depth"
        if m["at_min_depth"] > self.cap_fraction:
            return "at_min_depth"
        if m["depth_spread"] < self.spread_threshold:
            return "flat"
        if self.split_fraction < 1 and m["at_max_depth"] + m["at_min_depth"] > self.split_fraction:
            return "split"
        if m["image_dependence"] < self.dependence_threshold:  # NaN (one image) compares False
            return "image_ignored"
        return None

    def update(self, step: int, depth: Any, mask: torch.Tensor | None = None) -> CollapseEvent | None:
        """Measure a batch's depth at `step`: one `(B, 1, H, W)` map, or ``{scale: map}`` (every scale
        is checked, scale 0 is logged); the new `CollapseEvent` when a collapse starts, else None."""
        scales = depth if isinstance(depth, dict) else {0: depth}
        if self.scales == "finest":
            scales = {min(scales): scales[min(scales)]}
        found: tuple[int, str, dict[str, float]] | None = None
        for scale in sorted(scales, reverse=True):  # the coarsest scale breaks first
            measured = self.measure(scales[scale], mask)
            if scale == min(scales):
                self.last = measured
            kind = self._kind(measured)
            if kind is not None and found is None:
                found = (scale, kind, measured)
        if found is None:
            self.collapsed = False
            return None
        if self.collapsed:
            return None
        self.collapsed = True
        scale, kind, m = found
        cap = {"flat": 0.0, "image_ignored": 0.0, "split": m["at_max_depth"] + m["at_min_depth"]}.get(kind, m.get(kind))
        event = CollapseEvent(
            step=step,
            kind=kind,
            spread=m["depth_spread"],
            cap_fraction=float(cap or 0.0),
            scale=int(scale),
            dependence=m["image_dependence"],
        )
        self.events.append(event)
        return event

    def state_dict(self) -> dict[str, Any]:
        """The events, the actions taken and the current state, for checkpoints."""
        return {
            "events": [dataclasses.asdict(e) for e in self.events],
            "collapsed": self.collapsed,
            "actions": [dict(a) for a in self.actions],
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore :meth:`state_dict`'s output (a checkpoint without it leaves the monitor fresh)."""
        self.events = [CollapseEvent(**e) for e in state.get("events", [])]
        self.collapsed = bool(state.get("collapsed", False))
        self.actions = [dict(a) for a in state.get("actions", [])]
