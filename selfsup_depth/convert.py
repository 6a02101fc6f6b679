"""Published models in, fine-tuning out: the library side of ``selfsup-depth convert`` and ``train --init-from``.

:func:`convert_published_model` reads a Monodepth2 or AF-SfMLearner model folder
(`selfsup_depth.networks.published.read_published_folder`), builds the recipe of the same method
(``monodepth2`` or ``af_sfmlearner``) at the folder's resolution, depth range and ResNet depth,
fills the networks the folder has and writes a model file in the export format
(`selfsup_depth.checkpoint.EXPORT_FORMAT`): ``predict``, ``evaluate``, ``robustness``, ``export`` and
`selfsup_depth.prediction.DepthPredictor` read it as they read an export. Its ``source`` entry records
where it came from: the layout, the folder, the SHA-256 of every file read, where the resolution and
the depth range were read from, and what the conversion adapted.

**The depth range is never guessed.** The files store the training resolution but not the depth
range that maps the sigmoid disparity to depth (``disp_to_depth``); it is read from the trainers'
``opt.json`` (``min_depth``, ``max_depth``) when the folder or its parent holds one, and must
otherwise be given (``min_depth=``/``max_depth=``, ``--min-depth``/``--max-depth``): Monodepth2's
KITTI models use 0.1 and 100, AF-SfMLearner's SCARED models 0.1 and 150 (mm).

:func:`init_networks_from` fills a recipe's networks from such a file (or an export, or a training
checkpoint) before training: every network the file holds is loaded, the others keep their
initialisation, and settings that change what a network computes (``num_layers``, ``normalize``,
``pose_output_scale``, ``scales``) must agree, or the call is refused naming the ``--set`` that fixes it.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from selfsup_depth import __version__
from selfsup_depth.networks.published import LAYOUTS, PublishedNetworks, read_published_folder

__all__ = ["ConversionResult", "InitReport", "convert_published_model", "init_from_command_line", "init_networks_from"]

logger = logging.getLogger(__name__)

_RECIPE = {"monodepth2": "monodepth2", "af_sfmlearner": "af_sfmlearner"}
"""The recipe each layout converts into: the method's own (its normalisation, pose scale and pose convention)."""

_PUBLISHED_RANGES = {
    "monodepth2": "Monodepth2's KITTI models: --min-depth 0.1 --max-depth 100 (its options.py defaults)",
    "af_sfmlearner": "AF-SfMLearner's SCARED models: --min-depth 0.1 --max-depth 150, in mm (its options.py defaults)",
}


@dataclass
class ConversionResult:
    """What :func:`convert_published_model` wrote.

    Attributes:
        path: the model file (None when `output` was None).
        recipe: the recipe name (``"monodepth2"`` or ``"af_sfmlearner"``).
        state: the model file's contents (the export dict).
        published: what was read from the folder.
    """

    path: Path | None
    recipe: str
    state: dict[str, Any]
    published: PublishedNetworks

    def describe(self) -> str:
        """One paragraph: the folder, the networks, the settings and where each came from."""
        source = self.state["source"]
        config = self.state["config"]
        lines = [
            f"{self.published.layout} folder {self.published.folder} -> recipe {self.recipe}, networks "
            f"{', '.join(self.state['networks'])}; ResNet-{config['num_layers']}, {config['height']}x{config['width']} "
            f"(from {source['size_from']}), depth {config['min_depth']:g}-{config['max_depth']:g} "
            f"(from {source['depth_range_from']}), scales {tuple(config['scales'])}"
        ]
        lines += [f"  note: {note}" for note in source["notes"]]
        return "\n".join(lines)


def _setting(
    name: str, given: Any, options: Mapping[str, Any] | None, options_file: Path | None, stored: Any = None
) -> tuple[Any, str | None]:
    """The value of a setting and where it came from: the argument, `encoder.pth`, or `opt.json`."""
    flag = "--" + name.replace("_", "-")
    if given is not None:
        for other, where in ((stored, "encoder.pth"), ((options or {}).get(name), str(options_file))):
            if other is not None and other != given:
                logger.warning("%s %s replaces %s's %s", flag, given, where, other)
        return given, flag
    if stored is not None:
        return stored, "encoder.pth"
    if options is not None and options.get(name) is not None:
        return options[name], str(options_file)
    return None, None


def convert_published_model(
    folder: str | os.PathLike,
    layout: str,
    output: str | os.PathLike | None = None,
    *,
    min_depth: float | None = None,
    max_depth: float | None = None,
    height: int | None = None,
    width: int | None = None,
    overwrite: bool = False,
) -> ConversionResult:
    """Convert a published Monodepth2 / AF-SfMLearner folder into a model file our commands read.

    Args:
        folder: the published folder (``encoder.pth``, ``depth.pth``, and the other networks' files).
        layout: ``"monodepth2"`` or ``"af_sfmlearner"``.
        output: the model file to write (atomically); None to convert without writing.
        min_depth, max_depth: the depth range of ``disp_to_depth`` the model was trained with; needed
            unless the folder (or its parent) has the trainer's ``opt.json``. Given, they replace
            ``opt.json``'s (with a warning when they differ).
        height, width: the input resolution; by default the one ``encoder.pth`` stores (or ``opt.json``'s).
        overwrite: replace an existing `output`.

    Returns:
        A :class:`ConversionResult`.

    Raises:
        FileNotFoundError: the folder or a required file is missing.
        FileExistsError: `output` exists and `overwrite` is False.
        ValueError: a bad folder (`selfsup_depth.networks.published.PublishedModelError`, naming the
            file), no depth range or resolution to be found, or invalid values.
    """
    from selfsup_depth.checkpoint import CHECKPOINT_FORMAT_VERSION, EXPORT_FORMAT, save_checkpoint
    from selfsup_depth.config import config_to_dict
    from selfsup_depth.recipes import create_recipe, resolve_config, weights_from_checkpoint

    if layout not in LAYOUTS:
        raise ValueError(f"--from: expected one of {', '.join(LAYOUTS)}, got {layout!r}")
    if output is not None and Path(output).exists() and not overwrite:
        raise FileExistsError(f"--output: {str(output)!r} exists; pass --overwrite to replace it")
    published = read_published_folder(folder, layout)
    options, options_file = published.options, published.options_file

    min_value, min_from = _setting("min_depth", min_depth, options, options_file)
    max_value, max_from = _setting("max_depth", max_depth, options, options_file)
    if min_value is None or max_value is None:
        lacking = " and ".join(f for f, v in (("--min-depth", min_value), ("--max-depth", max_value)) if v is None)
        looked = f"{published.folder / 'opt.json'} or {published.folder.parent / 'opt.json'}"
        raise ValueError(
            f"{lacking}: the depth range the model was trained with is not stored in its .pth files and no "
            f"training options were found ({looked}); give it (for {_PUBLISHED_RANGES[layout]}): it maps the "
            "network's disparity to depth and is never guessed"
        )
    min_value, max_value = float(min_value), float(max_value)
    if not 0 < min_value < max_value:
        raise ValueError(f"--min-depth, --max-depth: expected 0 < min < max, got {min_value:g} and {max_value:g}")
    height_value, height_from = _setting("height", height, options, options_file, published.height)
    width_value, width_from = _setting("width", width, options, options_file, published.width)
    if height_value is None or width_value is None:
        raise ValueError(
            f"--height, --width: {published.folder / 'encoder.pth'} stores no training resolution and no training "
            "options were found; give the resolution the model was trained at"
        )
    for name, value in (("--height", height_value), ("--width", width_value)):
        if not isinstance(value, int) or value <= 0 or value % 32:
            raise ValueError(f"{name}: expected a positive multiple of 32 (the ResNet networks need it), got {value!r}")

    recipe_name = _RECIPE[layout]
    config = resolve_config(
        recipe_name,
        overrides={
            "height": height_value,
            "width": width_value,
            "min_depth": min_value,
            "max_depth": max_value,
            "num_layers": published.num_layers,
            "scales": published.scales,
            "encoder_weights": "none",  # the weights come from the folder
            **_stereo_settings(published.use_stereo, options),
        },
    )
    with weights_from_checkpoint():  # every initial weight is replaced or, for a network the folder lacks, unused
        recipe = create_recipe(recipe_name, config)
    networks: dict[str, dict[str, torch.Tensor]] = {}
    for name, weights in published.networks.items():
        recipe.networks[name].load_state_dict(weights)  # strict: the published networks fill ours exactly
        networks[name] = {k: v.detach().clone() for k, v in recipe.networks[name].state_dict().items()}
    left = [n for n in recipe.networks if n not in networks]
    notes = list(published.notes)
    if left:
        notes.append(f"the folder has no {', '.join(left)} network{'s' if len(left) > 1 else ''}")
    size_from = height_from if height_from == width_from else f"{height_from} and {width_from}"
    depth_from = min_from if min_from == max_from else f"{min_from} and {max_from}"
    state: dict[str, Any] = {
        "format": EXPORT_FORMAT,
        "format_version": CHECKPOINT_FORMAT_VERSION,
        "recipe": recipe_name,
        "config": config_to_dict(recipe.config_dict()),
        "networks": networks,
        "dtype": "float32",
        "global_step": None,
        "source_library_version": None,
        "source": {
            "layout": layout,
            "folder": str(published.folder),
            "files": dict(published.files),
            "options_file": str(options_file) if options_file is not None else None,
            "size_from": size_from,
            "depth_range_from": depth_from,
            "use_stereo": published.use_stereo,
            "notes": notes,
            "converted_with": f"selfsup_depth {__version__}",
        },
    }
    path = save_checkpoint(state, output) if output is not None else None
    result = ConversionResult(path=path, recipe=recipe_name, state=state, published=published)
    logger.info("converted %s", result.describe())
    return result


def _stereo_settings(use_stereo: bool | None, options: dict[str, Any] | None) -> dict[str, Any]:
    """``use_stereo`` and ``frame_ids`` of a published model trained with stereo (Monodepth2's S or MS):
    its temporal frame ids from the training options (without Monodepth2's appended ``"s"``)."""
    if not use_stereo:
        return {}
    settings: dict[str, Any] = {"use_stereo": True}
    frame_ids = (options or {}).get("frame_ids")
    if isinstance(frame_ids, list) and all(isinstance(f, (int, str)) for f in frame_ids):
        temporal = tuple(f for f in frame_ids if isinstance(f, int) and not isinstance(f, bool))
        if 0 in temporal:
            settings["frame_ids"] = temporal
    return settings


# -- starting a training run from a model file ----------------------------------------------------------

_STRUCTURE = ("num_layers", "normalize", "scales", "depth_network", "adapter", "adapter_rank", "adapter_targets",
              "adapter_layers", "intrinsics")  # fmt: skip
"""Settings that change what every network computes from the same weights (or which weights it has)."""


@dataclass
class InitReport:
    """What :func:`init_networks_from` did: the networks loaded, those left as built, those the file had in excess."""

    path: Path
    loaded: list[str] = field(default_factory=list)
    kept: list[str] = field(default_factory=list)
    ignored: list[str] = field(default_factory=list)
    source: dict[str, Any] | None = None

    def describe(self) -> str:
        """One line for the command line."""
        origin = f" (converted from {self.source['layout']} {self.source['folder']})" if self.source else ""
        parts = [f"networks {', '.join(self.loaded)} initialised from {self.path}{origin}"]
        if self.kept:
            parts.append(f"{', '.join(self.kept)} keep their initialisation (the file has none)")
        if self.ignored:
            parts.append(f"the file's {', '.join(self.ignored)} not used (the recipe has no such network)")
        return "; ".join(parts)


def _file_networks(state: Mapping[str, Any], path: Path) -> dict[str, dict[str, torch.Tensor]]:
    from selfsup_depth.checkpoint import EXPORT_FORMAT

    if state.get("format") == EXPORT_FORMAT:
        networks = state.get("networks")
        if not isinstance(networks, Mapping):
            raise ValueError(f"--init-from: {str(path)!r} is an export without networks")
        return {str(k): dict(v) for k, v in networks.items()}
    model = state.get("model")
    if not isinstance(model, Mapping):
        raise ValueError(f"--init-from: {str(path)!r} has no 'model' weights")
    out: dict[str, dict[str, torch.Tensor]] = {}
    for key, value in model.items():
        parts = str(key).split(".", 2)
        if len(parts) == 3 and parts[0] == "networks":
            out.setdefault(parts[1], {})[parts[2]] = value
    return out


def _normalised(value: Any) -> Any:
    return tuple(value) if isinstance(value, list) else value


def init_networks_from(recipe: Any, path: str | os.PathLike) -> InitReport:
    """Fill `recipe`'s networks from a model file before training (``selfsup-depth train --init-from``).

    The file is a converted published model (:func:`convert_published_model`), an export or a
    training checkpoint. Every network of the recipe that the file holds is loaded (strictly: every
    key, every shape, except the entries a network trained in part leaves to its weights folder:
    Depth Anything's, whose folder the recipe read); the others keep the initialisation the recipe
    was built with (logged).
    The file's float16 weights (``export --half``) are cast to the network's dtype.

    Args:
        recipe: a built recipe (``recipe.networks``, ``recipe.config``).
        path: the model file.

    Returns:
        An :class:`InitReport`.

    Raises:
        FileNotFoundError: no such file.
        ValueError: not a selfsup_depth file, no network in common, settings that change what the
            networks compute (``num_layers``, ``normalize``, ``scales``; ``pose_output_scale`` when
            the pose network is loaded) differ from the file's (the message names the ``--set`` to
            use), or weights that do not fit.
    """
    from selfsup_depth.checkpoint import load_checkpoint

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"--init-from: {str(path)!r} does not exist")
    state = load_checkpoint(path, allow_export=True)
    networks = _file_networks(state, path)
    common = [name for name in recipe.networks if name in networks]
    if not common:
        raise ValueError(
            f"--init-from: {str(path)!r} holds networks {sorted(networks)}, none of which the "
            f"{getattr(recipe, 'name', 'recipe')!r} recipe has ({', '.join(recipe.networks)})"
        )
    stored = state.get("config")
    file_config: Mapping[str, Any] = stored if isinstance(stored, Mapping) else {}
    keys = [*_STRUCTURE, *(["pose_output_scale"] if "pose" in common else [])]
    differ = []
    for key in keys:
        if key in file_config and hasattr(recipe.config, key):
            ours, theirs = _normalised(getattr(recipe.config, key)), _normalised(file_config[key])
            if ours != theirs:
                differ.append((key, ours, theirs))
    if differ:
        fixes = " ".join(f"--set {k}={_as_setting(v)}" for k, _, v in differ)
        rows = ", ".join(f"{k} {theirs!r} in the file, {ours!r} in the recipe" for k, ours, theirs in differ)
        raise ValueError(
            f"--init-from: {str(path)!r} was trained with other network settings ({rows}): the same weights "
            f"would compute something else; train with the file's settings: {fixes}"
        )
    for key in ("min_depth", "max_depth"):
        if (
            key in file_config
            and hasattr(recipe.config, key)
            and float(file_config[key]) != float(getattr(recipe.config, key))
        ):
            logger.warning(
                "--init-from: %s is %g in %s and %g in this run: the disparity maps to another depth range",
                key,
                float(file_config[key]),
                path,
                float(getattr(recipe.config, key)),
            )
    where = f"--init-from {str(path)!r}"
    # a network trained in part (Depth Anything with adapters) lacks the entries its weights folder holds
    partial = {n: r for n, r in (state.get("file_backed_networks") or {}).items() if "keys" in r}
    for name in common:
        network = recipe.networks[name]
        reference = next((v for v in network.state_dict().values() if v.is_floating_point()), None)
        weights = {
            k: v.to(reference.dtype) if reference is not None and v.is_floating_point() else v
            for k, v in networks[name].items()
        }
        try:
            if name in partial:
                result = network.load_state_dict(weights, strict=False)
                left_out = {k[len(partial[name]["prefix"]) :] for k in partial[name]["keys"]}
                if [k for k in result.missing_keys if k not in left_out] or result.unexpected_keys:
                    raise RuntimeError(f"missing or unexpected keys:\n{result}")
            else:
                network.load_state_dict(weights)
        except RuntimeError as error:
            first = str(error).strip().splitlines()
            detail = first[1].strip() if len(first) > 1 else first[0]
            raise ValueError(f"{where}: the {name!r} weights do not fit the recipe's network ({detail})") from None
    report = InitReport(
        path=path,
        loaded=common,
        kept=[n for n in recipe.networks if n not in networks],
        ignored=[n for n in networks if n not in recipe.networks],
        source=dict(state["source"]) if isinstance(state.get("source"), Mapping) else None,
    )
    logger.info(report.describe())
    return report


def init_from_command_line(recipe: Any, path: str | os.PathLike, *, resumed: bool = False) -> str:
    """``train --init-from FILE``: :func:`init_networks_from`, refused for a resumed run; returns the line to print.

    Raises:
        ValueError: a resumed run (it continues from its own checkpoint), or see :func:`init_networks_from`.
    """
    if resumed:
        raise ValueError("--init-from: a resumed run continues from its checkpoint; leave --init-from out")
    return init_networks_from(recipe, path).describe()


def _as_setting(value: Any) -> str:
    """A value as `--set` parses it back (JSON-ish: None -> null, tuples -> [..])."""
    if value is None:
        return "null"
    if isinstance(value, (tuple, list)):
        return "[" + ",".join(str(v) for v in value) + "]"
    return str(value)
