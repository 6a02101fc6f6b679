"""The contract every training recipe fulfils, so that one engine trains them all.

A recipe is one `nn.Module` that owns every sub-network of a method in one `nn.ModuleDict`,
``recipe.networks`` (so DDP wraps one object and a checkpoint holds one state dict), and a config
dataclass whose defaults are the published settings. Training is a list of *phases*: each phase has
its own optimiser and scheduler and trains its own parameters. Most methods have one phase ("main");
AF-SfMLearner end-to-end has two ("flow", then "main") in every iteration.

A recipe may take *add-ons* (`selfsup_depth.recipes.addons`): extra branches such as M-DASS' mask
augmentation (DA) and semantic consistency (SS). Each add-on registers its sub-networks in
``recipe.networks``, adds outputs to the forward pass of the phase that trains depth, and adds named
loss terms, with their weights, to that phase's total. A recipe lists the add-ons it can take in
`addon_classes`; the config switch of each decides whether it is built.

Batches are the loaders' sample dicts, collated (see `selfsup_depth.data`):

- ``batch["color"][frame_id][scale]``: `(B, 3, H/2^s, W/2^s)` images in [0, 1], frame ids 0, -1, 1;
- ``batch["color_aug"][frame_id][scale]``: the same after colour augmentation (network inputs);
- ``batch["K"][scale]``: `(B, 3, 3)` pixel intrinsics of that scale;
- ``batch["depth_gt"]``: `(B, 1, Hg, Wg)` ground-truth depth in mm, where the data has it;
- ``batch["mask"]``: optional `(B, 1, H, W)` image mask, 1 inside the endoscope's image and 0 on
  its black border (see `selfsup_depth.recipes.depth_pose`: the losses count only its pixels).

The networks start from the config's initialisation settings (``encoder_weights="imagenet"`` for
the published ResNet encoders, ``vgg_weights="imagenet"`` for M-DASS' VGG). A recipe rebuilt to
receive a checkpoint's weights (a resume) is built inside `weights_from_checkpoint()`, which skips
reading the initialisation files whose networks the checkpoint holds.
"""

from __future__ import annotations

import contextlib
import contextvars
import dataclasses
from collections.abc import Iterator, Mapping
from typing import TYPE_CHECKING, Any, ClassVar, cast

import torch
from torch import nn

if TYPE_CHECKING:
    from selfsup_depth.recipes.addons import AddOn
    from selfsup_depth.recipes.depth_pose import DepthPoseRecipe

__all__ = ["Recipe", "RecipeConfig", "initial_weights_skipped", "weighted_total", "weights_from_checkpoint"]

_FROM_CHECKPOINT: contextvars.ContextVar[bool] = contextvars.ContextVar("weights_from_checkpoint", default=False)


@contextlib.contextmanager
def weights_from_checkpoint() -> Iterator[None]:
    """Build recipes whose weights a checkpoint will replace, without reading initialisation files.

    Inside the block, recipes skip ``encoder_weights`` (every encoder is trained, so a checkpoint
    holds it) and ``vgg_weights="imagenet"`` (a frozen VGG read from a named path is left out of a
    checkpoint and re-read from that path; one resolved from ``"imagenet"`` is stored in it). A
    resume on a machine without the ImageNet files then works; the config still says what the
    networks were initialised from.

    Examples:
        >>> with weights_from_checkpoint():
        ...     initial_weights_skipped()
        True
        >>> initial_weights_skipped()
        False
    """
    token = _FROM_CHECKPOINT.set(True)
    try:
        yield
    finally:
        _FROM_CHECKPOINT.reset(token)


def initial_weights_skipped() -> bool:
    """Whether recipes are being built inside `weights_from_checkpoint()`."""
    return _FROM_CHECKPOINT.get()


@dataclasses.dataclass
class RecipeConfig:
    """Settings every recipe has. Subclasses add their own fields with published defaults.

    ``frame_ids``: the temporal frames of a sample (0 the target; Monodepth2's default ``[0, -1, 1]``).
    ``use_stereo``: Monodepth2's ``--use_stereo`` (default off): the other stereo camera's frame
    joins the sources as frame id ``"s"``, warped with the data's ``stereo_T`` instead of a predicted
    pose; with ``frame_ids=(0,)`` (Monodepth2's S) no pose network is trained, with ``(0, -1, 1)``
    (MS) both. See the stereo guide.
    """

    height: int = 256
    width: int = 320
    min_depth: float = 0.1
    max_depth: float = 150.0
    frame_ids: tuple[int, ...] = (0, -1, 1)
    use_stereo: bool = False
    scales: tuple[int, ...] = (0, 1, 2, 3)
    batch_size: int = 12
    epochs: int = 20
    learning_rate: float = 1e-4
    scheduler_step_size: int = 10
    scheduler_gamma: float = 0.1


def weighted_total(terms: Mapping[str, torch.Tensor], weights: Mapping[str, float]) -> torch.Tensor:
    """``sum(weights[name] * terms[name])`` over `weights`, in its order (the order fixes the rounding).

    Args:
        terms: named scalar loss terms.
        weights: the weight of every term that enters the total.

    Raises:
        ValueError: `weights` is empty or names a term `terms` lacks.

    Examples:
        >>> terms = {"a": torch.tensor(2.0), "b": torch.tensor(4.0)}
        >>> float(weighted_total(terms, {"a": 1.0, "b": 0.5}))
        4.0
    """
    if not weights:
        raise ValueError("weights: expected at least one weighted term, got none")
    missing = [name for name in weights if name not in terms]
    if missing:
        raise ValueError(f"weights: expected terms that exist ({sorted(terms)}), got weights for {missing}")
    products = [weight * terms[name] for name, weight in weights.items()]
    total = products[0]
    for product in products[1:]:
        total = total + product
    return total


class Recipe(nn.Module):
    """Base class of the training recipes.

    Subclasses set `name`, `config_class`, `phases` (and `addon_classes` for the add-ons they take),
    and implement `forward`, `loss_terms` and `loss_weights` (or `losses` itself),
    `phase_parameters`, `predict_depth` and `predict_pose`. `build_networks` returns the recipe's
    own sub-networks; the base class puts them, and the add-ons', into ``self.networks``.
    """

    name: ClassVar[str] = ""
    config_class: ClassVar[type[RecipeConfig]] = RecipeConfig
    phases: tuple[str, ...] = ("main",)
    addon_classes: ClassVar[tuple[type[AddOn], ...]] = ()
    """The add-ons this recipe can take; each is built when its config switch is on."""

    def __init__(self, config: RecipeConfig) -> None:
        super().__init__()
        self.config = config
        self.progress = 1.0
        """Where training stands, in [0, 1] (`set_progress`); 1 outside training, so schedules end at full weight."""
        self.term_scales: dict[str, float] = {}
        """Factors on named terms' weights (a collapse rollback's; saved in the trainer's checkpoints)."""
        for addon_class in self.addon_classes:
            addon_class.check_config(config)
        self.addons: tuple[AddOn, ...] = tuple(cls(config) for cls in self.addon_classes if cls.enabled(config))
        self.networks = nn.ModuleDict(self.build_networks())
        for addon in self.addons:
            for key, network in addon.build_networks().items():
                if key in self.networks:
                    raise ValueError(f"{addon.name}: network {key!r} clashes with the recipe's {sorted(self.networks)}")
                self.networks[key] = network

    def build_networks(self) -> dict[str, nn.Module]:
        """The recipe's own sub-networks by name (the add-ons' are added after them)."""
        return {}

    def addon(self, name: str) -> AddOn | None:
        """The built add-on called `name` (e.g. ``"mask_augmentation"``), or None when it is off."""
        return next((a for a in self.addons if a.name == name), None)

    def forward(self, batch: dict[str, Any], phase: str = "main") -> dict[str, Any]:
        """Run the networks a phase needs on a batch; returns named outputs."""
        raise NotImplementedError

    def loss_terms(
        self, batch: dict[str, Any], outputs: dict[str, Any], phase: str = "main"
    ) -> dict[str, torch.Tensor]:
        """The recipe's own named scalar loss terms of a phase (without the add-ons' and the total)."""
        raise NotImplementedError

    def loss_weights(self, phase: str = "main") -> dict[str, float]:
        """The weight of each of the recipe's own terms in the total of `phase`, in summation order."""
        raise NotImplementedError

    def losses(self, batch: dict[str, Any], outputs: dict[str, Any], phase: str = "main") -> dict[str, torch.Tensor]:
        """Named scalar loss terms of a phase, and their weighted sum under ``"total"``.

        The recipe's own terms come first, then every add-on's in the phase the add-on joins; the total
        is `weighted_total` of all of them with `loss_weights` and the add-ons' weights.
        """
        terms = self.loss_terms(batch, outputs, phase)
        for addon in self.addons:
            if phase == addon.phase:
                # The add-ons' hooks are written for a DepthPoseRecipe: the recipes that take add-ons are one.
                terms.update(addon.loss_terms(cast("DepthPoseRecipe", self), batch, outputs))
        terms["total"] = weighted_total(terms, self.total_weights(phase))
        return terms

    def total_weights(self, phase: str = "main") -> dict[str, float]:
        """The weight of every term in the total of `phase` at the current `progress`.

        `loss_weights`, then the add-ons' (in that phase), each add-on's weights times its schedule
        (`AddOn.schedule`, e.g. M-DASS' ``da_schedule``), then times `term_scales` (the weights a
        collapse rollback turned down; 1 for every other term).
        """
        weights = dict(self.loss_weights(phase))
        for addon in self.addons:
            if phase == addon.phase:
                factors = addon.schedule(self.config, self.progress)
                weights.update({k: w * factors.get(k, 1.0) for k, w in addon.loss_weights(self.config).items()})
        return {k: w * self.term_scales.get(k, 1.0) for k, w in weights.items()}

    def set_progress(self, step: int, total: int) -> None:
        """Tell the recipe where training stands: `progress` = ``step / total`` in [0, 1] (the
        `Trainer` calls it before every step, with the run's planned number of steps)."""
        self.progress = min(max(step / max(total, 1), 0.0), 1.0)

    def phase_parameters(self, phase: str) -> list[nn.Parameter]:
        """The parameters the optimiser of `phase` trains (frozen networks are left out)."""
        raise NotImplementedError

    def learning_rate(self, phase: str) -> float:
        """Learning rate of the optimiser of `phase`."""
        return self.config.learning_rate

    def train_phase(self, phase: str) -> None:
        """Put the sub-networks in train or eval mode (and requires_grad) as `phase` needs."""
        self.train()

    @torch.no_grad()
    def predict_depth(self, images: torch.Tensor) -> torch.Tensor:
        """Depth `(B, 1, H, W)` in mm of images `(B, 3, H, W)` at the training resolution."""
        raise NotImplementedError

    def predict_pose(self, batch: dict[str, Any], frame_id: int) -> torch.Tensor:
        """The relative pose of source `frame_id` with respect to the target (frame 0).

        Prediction (`selfsup_depth.prediction`) and pose evaluation (`selfsup_depth.pose_evaluation`)
        call this with a batch that holds only the two frames' full-resolution images.

        Args:
            batch: reads ``batch["color_aug"][0][0]`` (the target) and ``batch["color_aug"][frame_id][0]``
                (the source), each `(B, 3, H, W)` in [0, 1] at the training resolution.
            frame_id: the source's frame id (-1: the previous frame, 1: the next one).

        Returns:
            `T_src_from_tgt` `(B, 4, 4)`: maps points from the target camera's frame to the source
            camera's, translation in the depth unit (mm), whatever order the pose network reads
            its two frames in.
        """
        raise NotImplementedError

    def config_dict(self) -> dict[str, Any]:
        """The config as plain data (for checkpoints and the run folder)."""
        return dataclasses.asdict(self.config)
