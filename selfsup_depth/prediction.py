"""Depth (and pose) of new images with a trained checkpoint: the library side of ``selfsup-depth predict``.

::

    predictor = DepthPredictor.from_checkpoint("runs/mdass/checkpoints/latest.pt")
    depth_mm = predictor.depth(rgb)                 # (H, W) float32, the input's size
    T_prev_from_cur = predictor.relative_pose(prev_rgb, rgb)

Images are `(H, W, 3)` uint8 RGB of any size; they are resized (`cv2.INTER_AREA`, as the loaders do)
to the recipe's training resolution, and the depth is brought back to the input size through its
disparity (`selfsup_depth.evaluation.resize_depth`). An image of another aspect ratio is squeezed
(``fit="resize"``), centre-cropped (``"crop"``) or padded with black (``"pad"``) to the network's.
A training checkpoint and an export of ``selfsup-depth export`` load alike. Depth is in mm, the recipes' unit, but a
monocular self-supervised network knows depth only up to a global scale: multiply by a known
factor (e.g. the ``scale_median`` that ``selfsup-depth evaluate`` reports) for metric depth.

Inputs (:func:`find_inputs`), the image mask (:func:`detect_image_mask`) and the colour maps
(:func:`colorize_depth`) live in `selfsup_depth.prediction_io` and are re-exported here.

:func:`write_predictions` writes, per frame, ``NAME_depth.npy`` (float32 depth in mm, up to the
network's global scale, times the scale of :class:`PredictOptions`), ``NAME_depth.png`` (a colour
map of the disparity) and optionally ``NAME.ply``; with ``reconstruct`` it chains the predicted
relative poses of a folder or video and fuses its frames into ``PREFIX_reconstruction.ply`` with the
camera poses in ``PREFIX_poses.npy`` (`(N, 4, 4)` ``T_first_from_cam``). :func:`write_manifest`
lists the outputs in ``predictions.json``. Nothing is overwritten unless asked; every file is
written atomically.
"""

from __future__ import annotations

import dataclasses
import logging
import os
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch

from selfsup_depth._names import did_you_mean
from selfsup_depth.data.io import resize_image
from selfsup_depth.evaluation.depth import resize_depth
from selfsup_depth.prediction_io import (
    IMAGE_EXTENSIONS,
    VIDEO_EXTENSIONS,
    Frame,
    InputSource,
    colorize_depth,
    detect_image_mask,
    find_inputs,
    read_image_mask,
)
from selfsup_depth.prediction_writer import PredictOptions, write_manifest, write_predictions

__all__ = [
    "IMAGE_EXTENSIONS",
    "VIDEO_EXTENSIONS",
    "DepthPredictor",
    "Frame",
    "InputSource",
    "PredictOptions",
    "colorize_depth",
    "detect_image_mask",
    "estimate_learned_intrinsics",
    "find_inputs",
    "has_network",
    "load_recipe",
    "read_image_mask",
    "write_manifest",
    "write_predictions",
]

logger = logging.getLogger(__name__)


class _NotExported(torch.nn.Module):
    """Stands in for a network an export left out; calling it says how to get it."""

    def __init__(self, name: str, path: Path) -> None:
        super().__init__()
        self.network_name, self.path = name, path

    def forward(self, *args: Any, **kwargs: Any) -> Any:
        hint = " (export again with --with-pose)" if self.network_name == "pose" else ""
        raise ValueError(
            f"checkpoint {str(self.path)!r} is an export without the {self.network_name!r} network"
            f"{hint}; the training checkpoint has every network"
        )


def has_network(recipe: Any, name: str) -> bool:
    """Whether `recipe` (from :func:`load_recipe`) has the weights of network `name` (an export may lack it)."""
    networks = getattr(recipe, "networks", None)
    return networks is not None and name in networks and not isinstance(networks[name], _NotExported)


def _inference_config(config: Any, keep: Any = ()) -> tuple[Any, list[str]]:
    """`config` with its weight files (``*_weights``) set to None: the checkpoint's weights replace them.

    The settings in `keep` stay: they name the folder the frozen part of a network trained in part
    (Depth Anything with adapters) is read from, which the checkpoint does not hold.
    """
    cleared = [
        f.name
        for f in dataclasses.fields(config)
        if f.name.endswith("_weights")
        and f.name not in keep
        and isinstance(getattr(config, f.name), (str, os.PathLike))
    ]
    return (dataclasses.replace(config, **dict.fromkeys(cleared)) if cleared else config), cleared


def _partial_records(state: Mapping[str, Any]) -> dict[str, Any]:
    """The checkpoint's records of networks trained in part (their frozen entries live in a weights folder)."""
    return {n: r for n, r in (state.get("file_backed_networks") or {}).items() if "keys" in r}


def _load_exported(network: torch.nn.Module, weights: Mapping[str, Any], record: Any, where: str, key: str) -> None:
    """Load an export's weights of one network; a network trained in part lacks its folder's entries."""
    if record is None:
        network.load_state_dict(weights)
        return
    result = network.load_state_dict(weights, strict=False)
    left_out = {k[len(record["prefix"]) :] for k in record["keys"]}
    missing = [k for k in result.missing_keys if k not in left_out]
    if missing or result.unexpected_keys:
        raise ValueError(
            f"{where}: the {key!r} weights do not fit the network built from its config (missing "
            f"{missing[:3]}, unexpected {list(result.unexpected_keys)[:3]})"
        )


def load_recipe(
    checkpoint: str | os.PathLike,
    *,
    recipe: str | None = None,
    recipes: Mapping[str, Any] | None = None,
    create_recipe: Callable[..., Any] | None = None,
) -> tuple[Any, dict[str, Any]]:
    """Rebuild the recipe a training checkpoint or an export was written by, with its weights (CPU).

    The networks are built from the stored config without reading its weight files (``encoder_weights``,
    ``vgg_weights``, ...): the checkpoint's weights replace the initial ones, and the frozen feature
    networks a training checkpoint stores as a file reference are not used for depth or pose. An
    export (``selfsup-depth export``) fills the networks it holds (cast to float32) and leaves
    stand-ins for the others, which raise a `ValueError` saying so when called (see :func:`has_network`).

    Args:
        checkpoint: a checkpoint of ``selfsup-depth train`` (``RUN/checkpoints/latest.pt``) or an export.
        recipe: if given, the recipe name the checkpoint must come from.
        recipes: ``{name: recipe class}`` (default ``selfsup_depth.recipes.RECIPES``).
        create_recipe: ``create_recipe(name, config)`` (default ``selfsup_depth.recipes.create_recipe``).

    Returns:
        ``(recipe module in eval mode, checkpoint dict)``.

    Raises:
        FileNotFoundError: the file does not exist.
        ValueError: a truncated or corrupt file, not a training checkpoint or export, another recipe
            than `recipe`, an unknown recipe, or weights that do not fit the rebuilt networks; the
            message names the file.
    """
    from selfsup_depth.checkpoint import EXPORT_FORMAT, load_checkpoint, load_model_state
    from selfsup_depth.config import build_config

    if recipes is None or create_recipe is None:
        from selfsup_depth.recipes import RECIPES
        from selfsup_depth.recipes import create_recipe as default_create

        recipes = RECIPES if recipes is None else recipes
        create_recipe = default_create if create_recipe is None else create_recipe
    path = Path(checkpoint)
    if not path.is_file():
        raise FileNotFoundError(
            f"--checkpoint: {str(path)!r} does not exist"
            if not path.exists()
            else f"--checkpoint: {str(path)!r} is not a file"
        )
    state = load_checkpoint(path, allow_export=True)
    exported = state.get("format") == EXPORT_FORMAT
    weights_key = "networks" if exported else "model"
    name = state.get("recipe")
    if weights_key not in state or "config" not in state or not isinstance(name, str):
        raise ValueError(
            f"checkpoint {str(path)!r} is not a training checkpoint or an export: expected 'recipe', "
            f"'config' and {weights_key!r} entries, got {sorted(state)}"
        )
    if recipe is not None and name != recipe:
        raise ValueError(f"checkpoint {str(path)!r} was written by recipe {name!r}, but --recipe asks for {recipe!r}")
    if name not in recipes:
        raise ValueError(
            f"checkpoint {str(path)!r}: unknown recipe {name!r}{did_you_mean(name, recipes)}; "
            f"available: {', '.join(sorted(recipes))}"
        )
    config = build_config(recipes[name].config_class, state["config"], names=[f"checkpoint {str(path)!r}"])
    partial = _partial_records(state)
    keep = {record.get("config_key") for record in partial.values()}
    config, cleared = _inference_config(config, keep) if dataclasses.is_dataclass(config) else (config, [])
    if cleared:
        logger.info(
            "%s: networks built without reading %s (the checkpoint's weights replace them)", path, ", ".join(cleared)
        )
    module = create_recipe(name, config)
    where = f"checkpoint {str(path)!r}"
    if partial:  # the frozen part must come from the very folder the checkpoint was trained with
        from selfsup_depth.checkpoint import check_file_backed

        check_file_backed(module, partial, where)
    try:
        if exported:
            for key, weights in state["networks"].items():
                if key not in module.networks:
                    raise ValueError(f"{where}: the export holds a network {key!r} the {name!r} recipe does not have")
                _load_exported(module.networks[key], weights, partial.get(key), where, key)
            for key in list(module.networks):
                if key not in state["networks"]:
                    module.networks[key] = _NotExported(key, path)
        else:
            load_model_state(module, state, where, check_files=False)
    except RuntimeError as err:
        first = str(err).strip().splitlines()
        raise ValueError(
            f"{where}: its weights do not fit the {name!r} networks built from its "
            f"config ({first[1].strip() if len(first) > 1 else first[0]})"
        ) from None
    module.eval()
    return module, state


class DepthPredictor:
    """Depth and relative pose of images with a recipe at its training resolution.

    Args:
        recipe: a recipe module (its ``config.height``, ``config.width``, ``predict_depth`` and, for
            poses, ``predict_pose``).
        device: where to run it.

    Examples:
        >>> class Flat(torch.nn.Module):  # a stand-in recipe: 40 mm everywhere
        ...     config = type("C", (), {"height": 32, "width": 32})()
        ...     def predict_depth(self, images):
        ...         return torch.full_like(images[:, :1], 40.0)
        >>> depth = DepthPredictor(Flat()).depth(np.zeros((48, 64, 3), np.uint8))
        >>> depth.shape, float(depth.mean())
        ((48, 64), 40.0)
    """

    FITS = ("resize", "crop", "pad")
    """How an image of another aspect ratio than the network's is fitted (see `fit`)."""

    def __init__(self, recipe: Any, *, device: torch.device | str = "cpu", fit: str = "resize") -> None:
        if fit not in self.FITS:
            raise ValueError(f"fit: expected one of {self.FITS}, got {fit!r}")
        self.device = torch.device(device)
        self.recipe: Any = recipe.to(self.device) if isinstance(recipe, torch.nn.Module) else recipe
        if isinstance(self.recipe, torch.nn.Module):
            self.recipe.eval()
        self.height, self.width = int(recipe.config.height), int(recipe.config.width)
        self.fit = fit
        self.training_data: dict[str, Any] | None = None
        """What the checkpoint records of its training data (:meth:`from_checkpoint`): ``name`` and
        ``K_normalized`` (the training frames' normalised K); None when it records nothing."""

    @classmethod
    def from_checkpoint(
        cls,
        checkpoint: str | os.PathLike,
        *,
        recipe: str | None = None,
        device: torch.device | str | None = None,
        fit: str = "resize",
        **factories: Any,
    ) -> DepthPredictor:
        """Load a training checkpoint or an export (:func:`load_recipe`) on `device` (default CUDA when
        available), with what it records of its training data in ``training_data``."""
        module, state = load_recipe(checkpoint, recipe=recipe, **factories)
        predictor = cls(module, device=device or ("cuda" if torch.cuda.is_available() else "cpu"), fit=fit)
        data = state.get("data")
        predictor.training_data = dict(data) if isinstance(data, Mapping) else None
        return predictor

    def fitted_box(self, height: int, width: int) -> tuple[int, int, int, int]:
        """``(top, left, box_height, box_width)``: the part of an input of `height x width` the network sees
        with ``fit="crop"`` (the centred box of the network's aspect ratio), or, with ``"pad"``, the
        padded canvas around the input (negative offsets); the whole input with ``"resize"``."""
        if self.fit == "resize":
            return 0, 0, height, width
        ratio = self.width / self.height
        if (self.fit == "crop") == (width / height > ratio):  # crop the width, or pad the height
            box_w, box_h = round(height * ratio), height
        else:
            box_w, box_h = width, round(width / ratio)
        return (height - box_h) // 2, (width - box_w) // 2, box_h, box_w

    def to_tensor(self, rgb: np.ndarray) -> torch.Tensor:
        """`(H, W, 3)` uint8 RGB -> `(1, 3, height, width)` float in [0, 1] on the device."""
        if not isinstance(rgb, np.ndarray) or rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
            got = f"{rgb.dtype} {rgb.shape}" if isinstance(rgb, np.ndarray) else type(rgb).__name__
            raise ValueError(f"rgb: expected a uint8 (H, W, 3) image, got {got}")
        small = resize_image(rgb, self.height, self.width)
        chw = torch.from_numpy(np.ascontiguousarray(small.transpose(2, 0, 1)))
        return chw.float().div_(255.0)[None].to(self.device)

    @torch.no_grad()
    def depth(self, rgb: np.ndarray, *, size: tuple[int, int] | None = None) -> np.ndarray:
        """Depth `(H, W)` float32 in mm (up to a global scale) of `rgb`, at `size` (default: the input's).

        ``fit="resize"`` squeezes the image to the network's size (and the depth back); ``"crop"``
        predicts the centred box of the network's aspect ratio (NaN outside it); ``"pad"`` pads the
        image with black to that aspect ratio and crops the depth back.
        """
        height, width = rgb.shape[:2] if isinstance(rgb, np.ndarray) and rgb.ndim == 3 else (0, 0)
        if self.fit == "resize" or not height:
            depth = self.recipe.predict_depth(self.to_tensor(rgb))
            return resize_depth(depth, size or rgb.shape[:2])[0, 0].float().cpu().numpy()
        top, left, box_h, box_w = self.fitted_box(height, width)
        canvas = np.zeros((max(box_h, height), max(box_w, width), 3), np.uint8)  # pad: black, like the border
        y0, x0 = max(0, -top), max(0, -left)
        canvas[y0 : y0 + height, x0 : x0 + width] = rgb
        view = canvas[max(0, top) : max(0, top) + box_h, max(0, left) : max(0, left) + box_w]
        depth = resize_depth(self.recipe.predict_depth(self.to_tensor(np.ascontiguousarray(view))), (box_h, box_w))
        depth = depth[0, 0].float().cpu().numpy()
        full = np.full((height, width), np.nan, np.float32)  # crop: no depth outside the box
        if self.fit == "crop":
            full[top : top + box_h, left : left + box_w] = depth
        else:
            full[:] = depth[y0 : y0 + height, x0 : x0 + width]
        return full if size is None else cv2.resize(full, (size[1], size[0]), interpolation=cv2.INTER_NEAREST)

    @torch.no_grad()
    def relative_pose(self, prev_rgb: np.ndarray, rgb: np.ndarray) -> np.ndarray:
        """`(4, 4)` float64 ``T_prev_from_cur``: maps points of the current camera into the previous one."""
        images = {0: {0: self.to_tensor(rgb)}, -1: {0: self.to_tensor(prev_rgb)}}
        pose = self.recipe.predict_pose({"color": images, "color_aug": images}, -1)
        return pose[0].double().cpu().numpy()


@torch.no_grad()
def estimate_learned_intrinsics(
    recipe: Any,
    frames: list[np.ndarray],
    frame_stride: int = 1,
    *,
    max_targets: int = 32,
    device: torch.device | str = "cpu",
    mask: np.ndarray | None = None,
) -> np.ndarray:
    """The normalised K `(3, 3)` a recipe trained with ``intrinsics="learn"`` predicts for some footage.

    The pose network predicts K for each target and source pair (`DepthPoseRecipe.predict_intrinsics`,
    the mean over the sources); this is the per-entry median over up to `max_targets` targets spread
    over the footage, each with its neighbours at the recipe's ``frame_ids`` times `frame_stride`.
    Multiply rows 0 and 1 by a frame's width and height for its pixel K (the learned K is
    normalised by the image size, so it holds at any size of the same field of view).

    Args:
        recipe: a depth-and-pose recipe with ``intrinsics="learn"``.
        frames: consecutive frames `(H, W, 3)` uint8 RGB at the recipe's training size.
        frame_stride: frames per unit of ``frame_ids`` (the stride it trained with).
        max_targets: at most this many targets.
        device: where to run the pose network.
        mask: the image mask `(H, W)` (1 inside the endoscope's image) the recipe trained with: the
            frames are multiplied by it, as training showed them to the pose network.

    Raises:
        ValueError: the recipe does not learn K, or the footage is too short for one target.
    """
    if getattr(recipe.config, "intrinsics", "given") != "learn":
        raise ValueError("recipe: expected one trained with intrinsics='learn' (it predicts no K otherwise)")
    offsets = [f * frame_stride for f in recipe.temporal_source_ids()]
    first, last = -min(0, *offsets), len(frames) - 1 - max(0, *offsets)
    if last < first:
        raise ValueError(f"frames: {len(frames)} frames hold no target with neighbours at {offsets}")
    targets = np.unique(np.linspace(first, last, min(max_targets, last - first + 1)).round().astype(int))
    recipe = recipe.to(device).eval()

    keep = None if mask is None else torch.as_tensor(np.asarray(mask, dtype=np.float32)).to(device)

    def images(indices: np.ndarray) -> torch.Tensor:
        stacked = np.stack([frames[int(i)] for i in indices]).astype(np.float32) / 255.0
        batch = torch.from_numpy(stacked).permute(0, 3, 1, 2).to(device)
        return batch if keep is None else batch * keep

    color = {0: {0: images(targets)}}
    for f, offset in zip(recipe.temporal_source_ids(), offsets, strict=True):
        color[f] = {0: images(targets + offset)}
    K = recipe.predict_intrinsics({"color": color, "color_aug": color}).double().cpu()
    height, width = color[0][0].shape[-2:]
    normalised = K / torch.tensor([[width], [height], [1.0]], dtype=torch.float64)
    return normalised.median(dim=0).values.numpy()
