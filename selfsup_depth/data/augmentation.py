"""The published training augmentation, drawn in the loader and applied on the training device.

Monodepth2 and AF-SfMLearner augment each training sample with a colour jitter (brightness,
contrast and saturation factors in [0.8, 1.2], hue in [-0.1, 0.1] of a turn) with p = 0.5 and a
horizontal flip with p = 0.5, one draw per sample shared by all its frames. Here the loaders only
*draw* (a few numbers per sample, from a seeded per-sample generator, so that the draw is cheap
and reproducible); :func:`selfsup_depth.engine.batch.prepare_batch` applies the draws to the whole
batch on the training device, after building the image pyramids there. A sample that carries
draws holds::

    sample["augment"]["flip"]    () bool: mirror every frame, the depth ground truth, K and the poses
    sample["augment"]["jitter"]  (5,) float64: apply (0 or 1), brightness, contrast, saturation, hue

``"flip"`` is present when `horizontal_flip` is on, ``"jitter"`` when `color_jitter` is on. Both
draws are always taken in the same order (flip decision, jitter decision, brightness, contrast,
saturation, hue), so switching one part off does not change the other's draws.

Examples:
    >>> config = AugmentConfig(seed=0)
    >>> draws = draw_augmentation(config, 3)
    >>> sorted(draws), draws["jitter"].shape
    (['flip', 'jitter'], torch.Size([5]))
    >>> draw_augmentation(AugmentConfig(color_jitter=False, horizontal_flip=False), 3) is None
    True
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from typing import Any

import numpy as np
import torch
from torch.utils.data import get_worker_info

from selfsup_depth._names import did_you_mean

__all__ = ["AugmentConfig", "augment_config", "draw_augmentation", "sample_seed"]

Range = tuple[float, float]


def _check_range(value: Any, name: str, low: float, high: float) -> Range:
    pair = tuple(value) if isinstance(value, (tuple, list)) else ()
    ok = len(pair) == 2 and all(
        isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in pair
    )
    if not ok or not low <= pair[0] <= pair[1] <= high:
        raise ValueError(f"{name}: expected a (min, max) pair with {low} <= min <= max <= {high}, got {value!r}")
    return float(pair[0]), float(pair[1])


def _check_probability(value: Any, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0.0 <= value <= 1.0:
        raise ValueError(f"{name}: expected a probability in [0, 1], got {value!r}")
    return float(value)


@dataclasses.dataclass(frozen=True)
class AugmentConfig:
    """The switches and ranges of the training augmentation; the defaults are the published ones.

    Attributes:
        color_jitter: draw a colour jitter per sample (applied to ``color_aug`` only, as published:
            the photometric loss compares the un-jittered ``color``).
        horizontal_flip: draw a horizontal flip per sample (frames, depth, K and poses together).
        brightness: factor range, multiplies the image.
        contrast: factor range, blends with the frame's mean grey level.
        saturation: factor range, blends with the grey image.
        hue: shift range, in turns of the HSV hue circle (within [-0.5, 0.5]).
        jitter_p: probability that a sample is jittered.
        flip_p: probability that a sample is flipped.
        seed: `None` (training): each draw is seeded from the DataLoader's per-epoch worker seed and
            the sample index, or from torch's global RNG when loading in the main process, so each
            epoch draws anew and the engine's seeding makes runs reproducible. An int: each sample's
            draw is a fixed function of `seed` and its index (the same in every epoch; for tests
            and for inspecting what the network sees).
    """

    color_jitter: bool = True
    horizontal_flip: bool = True
    brightness: Range = (0.8, 1.2)
    contrast: Range = (0.8, 1.2)
    saturation: Range = (0.8, 1.2)
    hue: Range = (-0.1, 0.1)
    jitter_p: float = 0.5
    flip_p: float = 0.5
    seed: int | None = None

    def __post_init__(self) -> None:
        for name in ("color_jitter", "horizontal_flip"):
            if not isinstance(getattr(self, name), bool):
                raise TypeError(f"{name}: expected a bool, got {type(getattr(self, name)).__name__}")
        for name in ("brightness", "contrast", "saturation"):
            object.__setattr__(self, name, _check_range(getattr(self, name), name, 0.0, math.inf))
        object.__setattr__(self, "hue", _check_range(self.hue, "hue", -0.5, 0.5))
        object.__setattr__(self, "jitter_p", _check_probability(self.jitter_p, "jitter_p"))
        object.__setattr__(self, "flip_p", _check_probability(self.flip_p, "flip_p"))
        if self.seed is not None and (isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0):
            raise ValueError(f"seed: expected None or a non-negative int, got {self.seed!r}")

    @property
    def enabled(self) -> bool:
        """Whether any part is on (otherwise samples carry no draws)."""
        return self.color_jitter or self.horizontal_flip


def augment_config(augment: bool | AugmentConfig | Mapping[str, Any] | None, *, default: bool) -> AugmentConfig | None:
    """`augment` as an :class:`AugmentConfig` (None when off).

    Args:
        augment: None (use `default`), a bool (the published augmentation on or off), an
            :class:`AugmentConfig`, or a mapping of its fields (e.g. ``{"horizontal_flip": False}``,
            the ``augment`` section of a run's settings).
        default: whether None means on.

    Raises:
        TypeError: any other type, or a mapping with a field that does not exist (named).

    Examples:
        >>> augment_config({"horizontal_flip": False}, default=True).horizontal_flip
        False
        >>> augment_config(None, default=False) is None
        True
    """
    if augment is None:
        augment = default
    if isinstance(augment, bool):
        return AugmentConfig() if augment else None
    if isinstance(augment, AugmentConfig):
        return augment if augment.enabled else None
    if isinstance(augment, Mapping):
        fields = {f.name for f in dataclasses.fields(AugmentConfig)}
        unknown = sorted(set(augment) - fields)
        if unknown:
            raise TypeError(
                f"augment: unknown field {unknown[0]!r}{did_you_mean(unknown[0], sorted(fields))}; "
                f"expected some of {sorted(fields)}"
            )
        config = AugmentConfig(**augment)
        return config if config.enabled else None
    raise TypeError(f"augment: expected None, a bool, an AugmentConfig or a mapping, got {type(augment).__name__}")


def sample_seed(seed: int | None, index: int) -> tuple[int, int]:
    """The key `(seed, index)` of sample `index`'s Philox generator; see :attr:`AugmentConfig.seed`.

    Examples:
        >>> sample_seed(3, 10)
        (3, 10)
    """
    if seed is None:
        info = get_worker_info()
        # in a worker: the DataLoader's base seed (one per epoch, shared by the workers); in the main
        # process: torch's global RNG, seeded by the engine
        seed = int(torch.randint(0, 2**62, ()).item()) if info is None else info.seed - info.id
    return int(seed) % 2**64, int(index) % 2**64


def draw_augmentation(config: AugmentConfig | None, index: int) -> dict[str, torch.Tensor] | None:
    """One sample's draw (``{"flip": () bool, "jitter": (5,) float64}``, the enabled parts), or None.

    Six uniforms from a Philox (counter-based) generator keyed by :func:`sample_seed`.

    The jitter vector is ``(apply, brightness, contrast, saturation, hue)``, each factor uniform
    in its range; `apply` is 1.0 with probability ``jitter_p``. The flip is True with probability
    ``flip_p``.
    """
    if config is None or not config.enabled:
        return None
    uniform = np.random.Generator(np.random.Philox(key=sample_seed(config.seed, index))).random(6)
    draws: dict[str, torch.Tensor] = {}
    if config.horizontal_flip:
        draws["flip"] = torch.tensor(bool(uniform[0] < config.flip_p))
    if config.color_jitter:
        jitter = uniform[1:].copy()  # (apply, brightness, contrast, saturation, hue), filled in place
        jitter[0] = float(jitter[0] < config.jitter_p)
        for i, (low, high) in enumerate((config.brightness, config.contrast, config.saturation, config.hue), 1):
            jitter[i] = low + (high - low) * jitter[i]
        draws["jitter"] = torch.from_numpy(jitter)
    return draws
