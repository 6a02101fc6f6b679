"""``selfsup-depth predict``: depth maps, colour maps and point clouds of images, folders and videos.

For each frame, in ``--output``: ``NAME_depth.npy`` (float32 depth in mm, up to the network's
global scale, times ``--scale``), ``NAME_depth.png`` (a colour map of the disparity with a colour
bar, or ``input | colour map`` with ``--side-by-side``) and, with ``--point-cloud``, ``NAME.ply``
(binary, coloured). ``--mask auto`` (or a mask image) keeps the dark border around the endoscope's
round image out of every output: NaN in the npy, black in the PNG, no points. Point clouds need the
camera's K: ``--intrinsics``, ``--normalized-intrinsics`` or, asked for explicitly,
``--dataset-intrinsics`` (the K of the frames the checkpoint was trained on, which it records).
Frames of another aspect ratio than the network's are resized (the default, with a note), cropped
or padded (``--fit``). ``--reconstruct`` chains the predicted relative poses of a folder or video
and fuses its frames into ``PREFIX_reconstruction.ply`` (voxel down-sampled) with the camera poses
in ``PREFIX_poses.npy`` (`(N, 4, 4)` ``T_first_from_cam``).
Every file written is printed; ``predictions.json`` lists them with their unit and intrinsics.

Nothing is overwritten without ``--overwrite``: a frame whose outputs exist is reported and left
alone, and the other inputs are still processed. Every file is written atomically. The writing is
`selfsup_depth.prediction.write_predictions`; this module only parses the command line.
"""

from __future__ import annotations

import argparse
import dataclasses
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from selfsup_depth.cli._common import EXIT_FAILED, EXIT_OK, EXIT_USAGE, aspect_note, plain_help, say, setup_logging
from selfsup_depth.prediction import PredictOptions, has_network, write_manifest, write_predictions

__all__ = ["add_predict_parser", "run_predict"]


def _four_numbers(text: str, flag: str) -> np.ndarray:
    try:
        fx, fy, cx, cy = (float(v) for v in text.split(","))
    except ValueError:
        raise ValueError(f"{flag}: expected four comma-separated numbers fx,fy,cx,cy, got {text!r}") from None
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def _pixel_intrinsics(text: str) -> np.ndarray:
    """``--intrinsics``: four numbers or a K file (a 3x3 K or ``fx fy cx cy``), as ``train --data frames`` reads."""
    from selfsup_depth.data.frames import read_intrinsics

    return read_intrinsics(text, "--intrinsics")


def add_predict_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add ``predict`` to `subparsers`; the namespace's ``func`` is :func:`run_predict`."""
    parser = subparsers.add_parser(
        "predict",
        help="depth maps and point clouds of images, folders and videos",
        description=plain_help(__doc__.split("\n\n")[1]),
    )
    parser.add_argument("inputs", nargs="+", metavar="INPUT", help="image files, folders of images, video files")
    parser.add_argument(
        "--checkpoint",
        required=True,
        help="a checkpoint of 'selfsup-depth train' or an export of 'selfsup-depth export'",
    )
    parser.add_argument("--output", "-o", default="predictions", help="output folder (default: predictions)")
    parser.add_argument("--recipe", help="fail unless the checkpoint comes from this recipe")
    parser.add_argument("--device", help="cpu, cuda or cuda:N (default: CUDA when available)")
    parser.add_argument("--side-by-side", action="store_true", help="PNG of input | colour map")
    parser.add_argument("--point-cloud", action="store_true", help="a coloured binary PLY per frame")
    parser.add_argument("--reconstruct", action="store_true", help="fuse each folder / video with predicted poses")
    parser.add_argument(
        "--intrinsics",
        metavar="FX,FY,CX,CY|K.txt",
        help="pixel intrinsics of the input images (or a K file, as train --data frames reads)",
    )
    parser.add_argument(
        "--normalized-intrinsics", metavar="FX,FY,CX,CY", help="intrinsics as fractions of the width / height"
    )
    parser.add_argument(
        "--dataset-intrinsics",
        action="store_true",
        help="use the normalised K of the frames the checkpoint was trained on (recorded in it by "
        "train; SCARED's 0.82,1.02,0.5,0.5, with a note, for a checkpoint that records none)",
    )
    parser.add_argument(
        "--mask",
        metavar="FILE|auto",
        help="image mask: 'auto' detects the endoscope's image inside its dark border, or a mask "
        "image (non-zero: image); outside it, no depth and no points",
    )
    parser.add_argument(
        "--fit",
        choices=("resize", "crop", "pad"),
        default="resize",
        help="frames of another aspect ratio: resize (squeeze, the default), crop or pad",
    )
    parser.add_argument("--depth-range", metavar="MIN,MAX", help="fixed depth range (mm) of the colour maps")
    parser.add_argument("--no-colour-bar", action="store_true", help="colour maps without the colour bar")
    parser.add_argument("--scale", type=float, default=1.0, help="multiply depth by this factor")
    parser.add_argument("--voxel-size", type=float, help="voxel side of --reconstruct (default: median depth / 100)")
    parser.add_argument("--point-stride", type=int, default=1, help="keep every n-th pixel in the clouds")
    parser.add_argument("--max-depth", type=float, help="leave farther points out of the clouds")
    parser.add_argument("--overwrite", action="store_true", help="replace existing outputs")
    parser.set_defaults(func=run_predict)
    return parser


def _depth_range(text: str | None) -> tuple[float, float] | None:
    if text is None:
        return None
    try:
        near, far = (float(v) for v in text.split(","))
    except ValueError:
        raise ValueError(f"--depth-range: expected two comma-separated depths MIN,MAX in mm, got {text!r}") from None
    if not 0 < near < far < float("inf"):
        raise ValueError(f"--depth-range: expected 0 < MIN < MAX, got {text!r}")
    return near, far


def _intrinsics(args: argparse.Namespace) -> tuple[np.ndarray | None, np.ndarray | None]:
    """The pixel K and the normalised K the flags give (``--dataset-intrinsics``: see :func:`_training_K`)."""
    given = [
        flag
        for flag, value in (
            ("--intrinsics", args.intrinsics),
            ("--normalized-intrinsics", args.normalized_intrinsics),
            ("--dataset-intrinsics", args.dataset_intrinsics),
        )
        if value
    ]
    if len(given) > 1:
        raise ValueError(f"{given[0]} and {given[1]}: give the camera's K once")
    if not given and (args.point_cloud or args.reconstruct):
        flag = "--point-cloud" if args.point_cloud else "--reconstruct"
        raise ValueError(
            f"{flag}: the point clouds need the camera's K; give --intrinsics FX,FY,CX,CY (pixels of "
            "the input frames), --normalized-intrinsics, or --dataset-intrinsics for the training "
            "data's K"
        )
    pixels = _pixel_intrinsics(args.intrinsics) if args.intrinsics else None
    if args.normalized_intrinsics:
        return pixels, _four_numbers(args.normalized_intrinsics, "--normalized-intrinsics")
    return pixels, None


def _training_K(predictor: Any, checkpoint: str) -> tuple[np.ndarray, str | None]:
    """``--dataset-intrinsics``: the normalised K the checkpoint records of its training frames, and
    None; or, for a checkpoint that records none, SCARED's K and a note saying so."""
    from selfsup_depth.data.scared import SCARED_K_NORM

    recipe_config = getattr(getattr(predictor, "recipe", None), "config", None)
    if getattr(recipe_config, "intrinsics", "given") == "learn":
        raise ValueError(
            f"--dataset-intrinsics: {checkpoint} learned its K (intrinsics=learn) and records none of its "
            "training frames; give --intrinsics (fit --intrinsics learn writes the learned K to fit.json, "
            "selfsup_depth.prediction.estimate_learned_intrinsics predicts it for any footage)"
        )
    recorded = (getattr(predictor, "training_data", None) or {}).get("K_normalized")
    if recorded is not None:
        return np.asarray(recorded, dtype=np.float64), None
    note = (
        f"note: {checkpoint} records no K of its training frames (written before the checkpoints "
        "recorded it); --dataset-intrinsics used SCARED's 0.82,1.02,0.5,0.5: give --intrinsics if "
        "the frames come from another camera"
    )
    return SCARED_K_NORM.copy(), note


def _options(args: argparse.Namespace) -> PredictOptions:
    if not (args.scale > 0 and np.isfinite(args.scale)):
        raise ValueError(f"--scale: expected a positive number, got {args.scale}")
    if args.point_stride < 1:
        raise ValueError(f"--point-stride: expected an integer >= 1, got {args.point_stride}")
    if args.voxel_size is not None and not args.voxel_size > 0:
        raise ValueError(f"--voxel-size: expected a positive size, got {args.voxel_size}")
    if args.mask is not None and args.mask != "auto" and not Path(args.mask).is_file():
        raise FileNotFoundError(f"--mask: {args.mask!r} does not exist (give a mask image or 'auto')")
    K_pixels, K_normalized = _intrinsics(args)
    return PredictOptions(
        side_by_side=args.side_by_side,
        point_cloud=args.point_cloud,
        reconstruct=args.reconstruct,
        overwrite=args.overwrite,
        K_pixels=K_pixels,
        K_normalized=K_normalized,
        scale=args.scale,
        voxel_size=args.voxel_size,
        point_stride=args.point_stride,
        max_depth=args.max_depth,
        mask=args.mask,
        depth_range=_depth_range(args.depth_range),
        colour_bar=not args.no_colour_bar,
    )


def _plural(count: int, noun: str) -> str:
    return f"{count} {noun}{'' if count == 1 else 's'}"


def _aspect_note(entries: list[dict[str, Any]], predictor: Any) -> str | None:
    shapes = {tuple(e["shape"]) for e in entries if "shape" in e}
    network = (predictor.height, predictor.width)
    odd = sorted(s for s in shapes if aspect_note((s[0], s[1]), network, "predict"))
    if not odd or predictor.fit != "resize":
        return None
    return aspect_note((odd[0][0], odd[0][1]), network, "predict")


def run_predict(
    args: argparse.Namespace,
    *,
    recipes: Mapping[str, Any] | None = None,
    create_recipe: Callable[..., Any] | None = None,
) -> int:
    """Run ``selfsup-depth predict``: 0 when every input was written, 1 when some failed, 2 for bad usage."""
    from selfsup_depth.prediction import DepthPredictor, find_inputs

    setup_logging()
    try:
        options = _options(args)
        sources, errors = find_inputs(args.inputs)
        for message in errors:
            say(f"selfsup-depth predict: error: {message}", error=True)
        if not sources:
            say("selfsup-depth predict: error: no usable INPUT", error=True)
            return EXIT_USAGE
        predictor = DepthPredictor.from_checkpoint(
            args.checkpoint,
            recipe=args.recipe,
            device=args.device,
            fit=args.fit,
            recipes=recipes,
            create_recipe=create_recipe,
        )
        if (
            args.reconstruct
            and getattr(predictor.recipe, "networks", None) is not None
            and not has_network(predictor.recipe, "pose")
        ):
            raise ValueError(
                f"--reconstruct: {args.checkpoint!r} is an export without the pose network "
                "(export it with --with-pose, or use the training checkpoint)"
            )
        K_note = None
        if args.dataset_intrinsics:
            K_training, K_note = _training_K(predictor, args.checkpoint)
            options = dataclasses.replace(options, K_normalized=K_training)
    except (ValueError, TypeError, FileNotFoundError) as err:
        say(f"selfsup-depth predict: error: {err}", error=True)
        return EXIT_USAGE
    if K_note:
        say(K_note)
    entries, failures = write_predictions(predictor, sources, args.output, options)
    for message in failures:
        say(f"selfsup-depth predict: error: {message}", error=True)
    if entries:
        manifest = write_manifest(Path(args.output), entries, str(args.checkpoint))
        for entry in entries:
            for path in entry.get("files", []):
                say(f"wrote {path}")
        maps = sum("depth" in e for e in entries)
        clouds = sum("point_cloud" in e for e in entries)
        parts = [_plural(maps, "depth map")] + ([_plural(clouds, "point cloud")] if clouds else [])
        say(f"{' and '.join(parts)} written to {args.output} ({manifest} lists them)")
        if args.mask is not None:
            say(f"pixels outside the image mask ({args.mask}) are NaN in the .npy files and black in the PNGs")
        note = _aspect_note(entries, predictor)
        if note:
            say(note)
    return EXIT_FAILED if (errors or failures) else EXIT_OK
