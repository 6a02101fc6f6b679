"""``selfsup-depth fit``: one video (or folder of frames) in, its depth maps, poses and 3D model out.

The per-video workflow, self-supervised on the footage itself (no ground truth is read): measure
the footage (its image mask and its motion between frames, to pick the frame stride), train a
recipe on every frame, then write the depth of every frame, the chained camera poses, the fused
point cloud and a small export of the trained networks. In ``--output DIR``:

- ``mask.png``: the image mask used (``--mask auto`` detects the endoscope's round image);
- ``run/``: the training run (``config.json``, ``log.csv``, ``checkpoints/latest.pt``), resumable;
- ``depth/NAME_depth.npy`` and ``depth/NAME_depth.png`` for every frame (as ``predict`` writes
  them: depth up to the network's global scale, NaN outside the mask), ``depth/PREFIX_poses.npy``
  (the chained ``T_first_from_cam``) and ``depth/PREFIX_reconstruction.ply``;
- ``model.pt``: the depth and pose networks in float16 (``selfsup-depth export --with-pose --half``);
- ``fit.json``: what was measured and chosen, the timings, any depth collapse, every file written.

Running the same command again resumes: training continues from its last checkpoint, and the
outputs are rewritten only when the checkpoint is newer than them.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import shlex
import sys
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from selfsup_depth.cli._common import EXIT_FAILED, EXIT_OK, EXIT_USAGE, plain_help, positive_int, say, setup_logging
from selfsup_depth.cli._fit_plan import (
    choose_stride,
    fitted_schedule,
    footage_size,
    published_settings,
    training_size,
    write_mask,
)
from selfsup_depth.cli._resume import add_on_bad_frame_argument

__all__ = ["FIT_DEFAULTS", "add_fit_parser", "fitted_schedule", "run_fit", "training_size"]

logger = logging.getLogger(__name__)

FIT_DEFAULTS: dict[str, Any] = {
    "recipe": "monodepth2",
    "size": "128x160",
    "max_steps": 250,
    "batch_size": 4,
    "encoder_weights": "none",
}
"""The defaults of ``fit``, the per-video setting of the real-video study (see the fit guide).

- ``recipe``: Monodepth2, the recipe that learned on the real sinus clip in the study;
- ``size`` 128x160 and ``max_steps`` 250 at ``batch_size`` 4: on the sinus clip (35 frames,
  1920x1080) this gave Abs-Rel 0.069 on every frame's SfM points against 0.111 for a flat map
  (38 % better); 600 steps at 128x224 (the footage's aspect ratio, ``--size auto``) ended worse
  than the flat map (0.136), the photometric loss still falling while the depth drifted;
- ``encoder_weights`` ``"none"``: random initialisation, because ``fit`` must run with nothing
  downloaded; the published setting is ImageNet (``--encoder-weights imagenet``, the file in
  torch's cache).
"""


def add_fit_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add ``fit`` to `subparsers`; the namespace's ``func`` is :func:`run_fit`."""
    from selfsup_depth.recipes import RECIPES

    parser = subparsers.add_parser(
        "fit",
        help="train on one video or folder of frames, then write its depth maps, poses and 3D model",
        description=plain_help(__doc__.split("\n\n")[1]),
    )
    parser.add_argument("input", metavar="INPUT", help="a video file or a folder of consecutive frames")
    parser.add_argument(
        "--intrinsics",
        required=True,
        metavar="K.txt|FX,FY,CX,CY|learn",
        help="pixel K of the footage's frames: a K file (a 3x3 K, or fx fy cx cy) or four numbers; "
        "'learn' when the camera was never calibrated: the pose network learns K (intrinsics=learn), "
        "and the reconstruction uses the learned K (written to fit.json)",
    )
    parser.add_argument(
        "--mask",
        default="auto",
        metavar="FILE|auto|none",
        help="image mask: 'auto' (default) detects the endoscope's image inside its dark border; "
        "a mask image (grey > 127: image); 'none' for every pixel",
    )
    parser.add_argument("--recipe", default=FIT_DEFAULTS["recipe"], help=f"{', '.join(RECIPES)} (default monodepth2)")
    parser.add_argument("--preset", help="a named set of settings of the recipe")
    parser.add_argument(
        "--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE", help="override a setting"
    )
    parser.add_argument(
        "--size",
        default=FIT_DEFAULTS["size"],
        metavar="HxW|auto",
        help=f"training size (default {FIT_DEFAULTS['size']}); 'auto': height 128, the footage's aspect ratio",
    )
    parser.add_argument(
        "--max-steps",
        type=positive_int,
        default=FIT_DEFAULTS["max_steps"],
        help=f"training steps (default {FIT_DEFAULTS['max_steps']})",
    )
    parser.add_argument(
        "--batch-size", type=positive_int, default=FIT_DEFAULTS["batch_size"], help="batch size (default 4)"
    )
    parser.add_argument(
        "--frame-stride",
        default="auto",
        metavar="auto|N",
        help="frames between a target and its neighbours: 'auto' (default) measures the footage's motion",
    )
    parser.add_argument(
        "--output", "-o", help="output folder (default: fit-NAME in the current folder, NAME the input's name)"
    )
    parser.add_argument(
        "--encoder-weights",
        default=FIT_DEFAULTS["encoder_weights"],
        metavar="none|imagenet|FILE",
        help="the ResNet encoders' initialisation (default none: random, nothing to download)",
    )
    parser.add_argument("--vgg-weights", metavar="none|imagenet|FILE", help="M-DASS' VGG (default: as the encoders)")
    parser.add_argument("--device", help="cpu, cuda or cuda:N (default: CUDA when available)")
    parser.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    add_on_bad_frame_argument(parser)
    parser.set_defaults(func=run_fit)
    return parser


# -- the stages -------------------------------------------------------------------------------------


def _train_argv(args: argparse.Namespace, source: Path, run_dir: Path, plan: Mapping[str, Any]) -> list[str]:
    argv = [
        "train", "--recipe", args.recipe, "--data", "frames", "--data-root", str(source),
        "--intrinsics", plan["intrinsics"], "--frame-stride", str(plan["stride"]),
        "--run-dir", str(run_dir), "--resume", "auto", "--no-val",
        "--max-steps", str(args.max_steps), "--epochs", str(plan["epochs"]), "--batch-size", str(args.batch_size),
        "--seed", str(args.seed), "--encoder-weights", args.encoder_weights,
        "--set", f"height={plan['size'][0]}", "--set", f"width={plan['size'][1]}",
        "--set", f"scheduler_step_size={plan['scheduler_step_size']}",
    ]  # fmt: skip
    if plan.get("mask"):
        argv += ["--mask", plan["mask"]]
    if args.preset:
        argv += ["--preset", args.preset]
    if args.recipe in _VGG_RECIPES:
        argv += ["--vgg-weights", args.vgg_weights or args.encoder_weights]
    argv += ["--num-workers", str(plan["num_workers"])]
    if args.device:
        argv += ["--device", args.device]
    if args.no_progress:
        argv += ["--no-progress"]
    if getattr(args, "on_bad_frame", None):
        argv += ["--on-bad-frame", args.on_bad_frame]
    for item in args.overrides:
        argv += ["--set", item]
    return argv


_VGG_RECIPES = ("mdass", "monodepth2_da_ss")


class _TrainHintFilter(contextlib.AbstractContextManager):
    """Pass train's printed lines through, except its hints to rerun ``train`` (fit's rerun is ``fit``)."""

    _HINTS = ("to train the remaining epochs:", "resume with: selfsup-depth train")

    def __enter__(self) -> _TrainHintFilter:
        self._stdout = sys.stdout
        sys.stdout = self
        return self

    def write(self, text: str) -> int:
        kept = "".join(line for line in text.splitlines(keepends=True) if not line.startswith(self._HINTS))
        return self._stdout.write(kept)

    def flush(self) -> None:
        self._stdout.flush()

    def __exit__(self, *exc: object) -> None:
        sys.stdout = self._stdout


def _predict(
    predictor: Any, source: Path, checkpoint: Path, folder: Path, plan: Mapping[str, Any]
) -> list[dict[str, Any]]:
    from selfsup_depth.data.frames import read_intrinsics
    from selfsup_depth.prediction import PredictOptions, find_inputs, write_manifest, write_predictions

    sources, errors = find_inputs([source])
    if errors:
        raise ValueError("; ".join(errors))
    options = PredictOptions(
        reconstruct=True,
        overwrite=True,
        K_pixels=read_intrinsics(plan["intrinsics"], "--intrinsics"),
        mask=plan.get("mask"),
        point_stride=plan["point_stride"],
    )
    entries, failures = write_predictions(predictor, sources, folder, options)
    if failures:
        raise RuntimeError("predictions failed: " + "; ".join(failures))
    write_manifest(folder, entries, str(checkpoint))
    return entries


def _learned_K(predictor: Any, frames: list[Any], stride: int, footage: tuple[int, int], mask: Any) -> Any:
    """The pixel K `(3, 3)` at the footage's size that a ``--intrinsics learn`` run's pose network predicts."""
    import numpy as np

    from selfsup_depth.prediction import estimate_learned_intrinsics

    K_norm = estimate_learned_intrinsics(predictor.recipe, frames, stride, device=predictor.device, mask=mask)
    return K_norm * np.array([[footage[1]], [footage[0]], [1.0]])


def _files(entries: list[dict[str, Any]]) -> list[str]:
    return [str(path) for entry in entries for path in entry.get("files", [])]


def _write_report(path: Path, report: Mapping[str, Any]) -> None:
    from selfsup_depth.atomic import atomic_write

    text = json.dumps(report, indent=2, default=str) + "\n"
    atomic_write(path, lambda handle: handle.write(text), binary=False)


def run_fit(args: argparse.Namespace) -> int:
    """Run ``selfsup-depth fit``: 0 when every output was written, 1 when a stage failed, 2 for bad input.

    One fit writes an output folder at a time: a second is refused (`selfsup_depth.engine.run_lock`).
    """
    from selfsup_depth.engine.run_lock import run_lock

    source = Path(args.input).resolve()
    if not source.exists():
        return _run_fit(args)  # the usage error, before any folder is made
    with run_lock(Path(args.output or f"fit-{source.stem}").resolve(), "fit"):
        return _run_fit(args)


def _run_fit(args: argparse.Namespace) -> int:
    import numpy as np

    from selfsup_depth.cli import train as train_cli
    from selfsup_depth.cli._common import lookup_recipe
    from selfsup_depth.data.frames import _check_principal_point, read_intrinsics
    from selfsup_depth.data.motion import read_footage
    from selfsup_depth.prediction_io import read_image_mask
    from selfsup_depth.recipes import RECIPES

    setup_logging()
    started = time.perf_counter()
    timings: dict[str, float] = {}
    try:
        source = Path(args.input).resolve()
        if not source.exists():
            raise FileNotFoundError(f"INPUT {args.input!r} does not exist (a video file or a folder of frames)")
        output = Path(args.output or f"fit-{source.stem}").resolve()
        output.mkdir(parents=True, exist_ok=True)
        recipe_class = lookup_recipe(RECIPES, args.recipe)
        footage = footage_size(source)
        learn = args.intrinsics == "learn"
        K = None if learn else read_intrinsics(args.intrinsics, "--intrinsics")
        if K is not None:
            _check_principal_point(K, footage, "--intrinsics")
        intrinsics = "learn" if K is None else ",".join(repr(float(v)) for v in (K[0, 0], K[1, 1], K[0, 2], K[1, 2]))
        size = training_size(args.size, footage)
        published = published_settings(recipe_class, args.preset, args.overrides)
        frame_ids = tuple(published.frame_ids)

        say(f"[1/4] measuring {source.name}: {footage[1]}x{footage[0]} frames, training at {size[1]}x{size[0]}")
        tick = time.perf_counter()
        mask_path = write_mask(args, source, output, footage)
        frames, fps = read_footage(source, *size, on_bad_frame=getattr(args, "on_bad_frame", None) or "error")
        mask = None if mask_path is None else read_image_mask(mask_path, size)
        reach = max(abs(f) for f in frame_ids) or 1
        stride = choose_stride(args, frames, mask, reach)
        targets = len(frames) - 2 * reach * stride["stride"]
        if targets < args.batch_size:
            raise ValueError(
                f"--frame-stride {stride['stride']}: {len(frames)} frames leave {max(targets, 0)} training "
                f"targets with neighbours {reach * stride['stride']} frames away, fewer than one batch of "
                f"{args.batch_size}"
            )
        fit_epochs, fit_step_size = fitted_schedule(
            args.recipe, args.preset, args.overrides, targets=targets, batch_size=args.batch_size,
            max_steps=args.max_steps,
        )  # fmt: skip
        stored = output / "run" / "config.json"
        if stored.is_file():  # a resume keeps the run's schedule (train refuses to change it); epochs may grow
            fit_step_size = int(
                json.loads(stored.read_text(encoding="utf-8")).get("scheduler_step_size", fit_step_size)
            )
        timings["measure_s"] = time.perf_counter() - tick
        seconds = f" ({stride['stride'] / fps:.2f} s at {fps:g} frames/s)" if fps else ""
        say(
            f"      {len(frames)} frames; mask: {mask_path or 'none'}"
            + (f" ({100 * float(np.mean(mask)):.0f} % of the frame)" if mask is not None else "")
        )
        say(f"      frame stride {stride['stride']}{seconds}: {stride.get('reason', 'given')}")
        plan = {
            "intrinsics": intrinsics,
            "size": size,
            "stride": stride["stride"],
            "mask": str(mask_path) if mask_path else None,
            "epochs": fit_epochs,
            "scheduler_step_size": fit_step_size,
            # DataLoader workers start again at every epoch: on one video an epoch is a few steps, and
            # starting them costs more than they save (a video's frames are in memory anyway)
            "num_workers": 0 if source.is_file() or targets // args.batch_size < 50 else 2,
            # the depth holds the training size's detail: one point per training pixel or so in the cloud
            "point_stride": max(1, footage[1] // size[1]),
        }
        run_dir = output / "run"
        argv = _train_argv(args, source, run_dir, plan)
        report: dict[str, Any] = {
            "input": str(source),
            "frames": len(frames),
            "frame_size": list(footage),
            "fps": fps,
            "intrinsics": "learn" if K is None else K.tolist(),
            "recipe": args.recipe,
            "preset": args.preset,
            "training_size": list(size),
            "frame_stride": stride,
            "mask": plan["mask"],
            "schedule": {
                "max_steps": args.max_steps,
                "epochs": fit_epochs,
                "scheduler_step_size": fit_step_size,
                "published": {"epochs": published.epochs, "scheduler_step_size": published.scheduler_step_size},
            },
            "train_command": shlex.join(["selfsup-depth", *argv]),
        }
    except (ValueError, TypeError, FileNotFoundError, ImportError) as err:
        say(f"selfsup-depth fit: error: {err}", error=True)
        return EXIT_USAGE

    say(f"[2/4] training {args.recipe} for {args.max_steps} steps: {report['train_command']}")
    tick = time.perf_counter()
    from selfsup_depth.cli import build_parser

    with _TrainHintFilter():  # train's own resume hint names train; fit resumes with the same fit command
        status = train_cli.run_train(build_parser().parse_args(argv))
    timings["train_s"] = time.perf_counter() - tick
    checkpoint = run_dir / "checkpoints" / "latest.pt"
    if status != EXIT_OK or not checkpoint.is_file():
        say(
            f"selfsup-depth fit: training stopped (exit {status}); rerun the same fit command to resume "
            "from the last checkpoint",
            error=True,
        )
        return status if status != EXIT_OK else EXIT_FAILED
    from selfsup_depth.checkpoint import export_state, load_checkpoint, save_checkpoint

    state = load_checkpoint(checkpoint)  # read once: its step, its collapse events, then the export
    step = int(state["global_step"])
    events = list(state.get("collapse_monitor", {}).get("events", []))
    actions = list(state.get("collapse_monitor", {}).get("actions", []))
    report.update(trained_steps=step, collapse_events=events, collapse_actions=actions)

    report_path = output / "fit.json"
    previous: dict[str, Any] = {}
    if report_path.is_file():
        try:
            previous = json.loads(report_path.read_text(encoding="utf-8"))
        except json.JSONDecodeError:
            previous = {}
    up_to_date = previous.get("predicted_step") == step and all(Path(p).is_file() for p in previous.get("files", []))
    from selfsup_depth.prediction import DepthPredictor

    try:
        # read once, for the learned K and the predictions (nothing to read when both are up to date)
        predictor = (
            None if up_to_date and not learn else DepthPredictor.from_checkpoint(str(checkpoint), device=args.device)
        )
        if learn:  # the reconstruction needs a K: the one the pose network learned, at the footage's size
            K_learned = _learned_K(predictor, frames, plan["stride"], footage, mask)
            plan["intrinsics"] = ",".join(repr(float(v)) for v in (*K_learned.diagonal()[:2], *K_learned[:2, 2]))
            report["learned_intrinsics"] = K_learned.tolist()
            say(f"      learned K at {footage[1]}x{footage[0]}: fx, fy, cx, cy = {plan['intrinsics']}")
        if up_to_date:
            say(f"[3/4] depth, poses and reconstruction of step {step} are up to date in {output / 'depth'}")
            report["outputs"] = previous.get("outputs", {})
            files = list(previous.get("files", []))
        else:
            say(f"[3/4] depth of every frame, chained poses and the fused reconstruction (step {step})")
            tick = time.perf_counter()
            entries = _predict(predictor, source, checkpoint, output / "depth", plan)
            timings["predict_s"] = time.perf_counter() - tick
            files = _files(entries)
            say("[4/4] exporting the depth and pose networks (float16)")
            exported = export_state(state, with_pose=True, half=True)
            files.append(str(save_checkpoint(exported, output / "model.pt")))
            if mask_path is not None and str(mask_path).startswith(str(output)):
                files.append(str(mask_path))
            report["outputs"] = {
                "depth_maps": sum(1 for f in files if f.endswith("_depth.npy")),
                "colour_maps": sum(1 for f in files if f.endswith("_depth.png")),
                "poses": [f for f in files if f.endswith("_poses.npy")],
                "reconstruction": [f for f in files if f.endswith("_reconstruction.ply")],
                "export": str(output / "model.pt"),
                "run": str(run_dir),
            }
    except (ValueError, RuntimeError, FileNotFoundError) as err:
        say(f"selfsup-depth fit: failed: {err}", error=True)
        return EXIT_FAILED
    timings["total_s"] = time.perf_counter() - started
    report.update(predicted_step=step, files=files, timings={k: round(v, 1) for k, v in timings.items()})
    _write_report(report_path, report)

    say(
        f"\nfit of {source.name}: {len(frames)} frames, {step} steps of {args.recipe}, "
        f"{timings['total_s'] / 60:.1f} min"
    )
    outputs = report["outputs"]
    say(f"  {outputs['depth_maps']} depth maps (NAME_depth.npy, NaN outside the mask) and {outputs['colour_maps']} "
        f"colour maps (NAME_depth.png) in {output / 'depth'}")  # fmt: skip
    for label in ("poses", "reconstruction"):
        for path in outputs[label]:
            say(f"  {label}: {path}")
    say(f"  export: {outputs['export']}\n  run folder: {outputs['run']}")
    if mask_path is not None:
        say(f"  mask: {mask_path}")
    say(f"  every file: {report_path}")
    for event in events:
        scale = f" at scale {event['scale']}" if event.get("scale") else ""
        say(
            f"warning: depth collapse at step {event['step']}{scale} ({event['kind']}, spread {event['spread']:.2g}): "
            "such depth maps say little about the scene; see the training guide, 'Collapse'",
            error=True,
        )
    for action in actions:
        if action.get("action") == "rollback":
            term = f"{action['term']!r} turned down x{action['factor']:g}" if action.get("term") else "no term named"
            say(f"  rolled back at step {action['step']} to step {action['restored_step']} ({term})")
        elif action.get("action") == "stop":
            say(f"  training stopped at the collapse (step {action['step']}, on_collapse=stop)")
    return EXIT_OK
