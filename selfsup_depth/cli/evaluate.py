"""``selfsup-depth evaluate`` (the depth protocol) and ``evaluate-pose`` (snippet ATE / RE).

Both rebuild the recipe from the checkpoint (`selfsup_depth.prediction.load_recipe`), read the data
at the recipe's training resolution one batch at a time, and write their reports next to the
checkpoint unless told otherwise: ``evaluate`` a JSON report and a per-frame CSV, ``evaluate-pose``
a JSON report, the trajectories as CSV and a PNG plot. Existing reports are kept unless
``--overwrite`` is given.

``evaluate`` scores one of three prediction sources with the same protocol
(`selfsup_depth.evaluation.sources`): a checkpoint (``--checkpoint``), another method's maps
(``--predictions FILE.npy [--disparity]``, one map per frame in the order of the per-frame CSV) or
a constant depth map (``--baseline flat``).
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

from selfsup_depth import __version__
from selfsup_depth.cli._common import (
    EXIT_FAILED,
    EXIT_OK,
    EXIT_USAGE,
    check_free,
    choose_device,
    data_help,
    default_report,
    say,
    setup_logging,
)

__all__ = [
    "add_evaluate_parser",
    "add_evaluate_pose_parser",
    "add_protocol_arguments",
    "depth_dataset",
    "depth_protocol",
    "make_loader",
    "parse_crop",
    "parse_scaling",
    "run_evaluate",
    "run_evaluate_pose",
]

logger = logging.getLogger(__name__)


def _note_unscaled(config: Any, state: dict[str, Any]) -> None:
    """``--scaling none`` on a model whose depth is not in mm: say why its numbers mean little."""
    stored = state.get("source")
    source: dict[str, Any] = stored if isinstance(stored, dict) else {}
    if source.get("layout"):  # converted from a published folder: its own depth units
        say(
            "selfsup-depth evaluate: note: a converted published model predicts depth in the units it was "
            f"trained in ({source['layout']}: a stereo Monodepth2 model in tenths of its baseline, metres x 5.4 on "
            "KITTI), not mm; --scaling FACTOR applies its factor",
            error=True,
        )
    elif not getattr(config, "use_stereo", True):
        say(
            "selfsup-depth evaluate: note: this model trained without stereo (use_stereo false): its depth "
            "has no known scale, so --scaling none scores an arbitrary one; metric depth needs a model "
            "trained with a known stereo baseline (see the stereo guide)",
            error=True,
        )


def parse_scaling(text: str) -> str | float:
    """``--scaling``: ``"median"``, ``"none"`` or a number."""
    if text in ("median", "none"):
        return text
    try:
        return float(text)
    except ValueError:
        raise ValueError(f"--scaling: expected 'median', 'none' or a number, got {text!r}") from None


def parse_crop(text: str | None) -> tuple[int, int, int, int] | str | None:
    """``--crop``: ``"default"`` (the protocol's) for None, None for ``none``, ``"endodac"`` or a box."""
    if text is None:
        return "default"
    if text.lower() == "none":
        return None
    if text.lower() == "endodac":
        return "endodac"
    try:
        x0, y0, x1, y1 = (int(v) for v in text.split(","))
    except ValueError:
        raise ValueError(f"--crop: expected 'none', 'endodac' or x0,y0,x1,y1 in pixels, got {text!r}") from None
    return x0, y0, x1, y1


def _common_arguments(
    parser: argparse.ArgumentParser, kind: str, default_data: str = "synthetic", checkpoint_required: bool = True
) -> None:
    parser.add_argument(
        "--checkpoint", required=checkpoint_required, help="a checkpoint written by 'selfsup-depth train'"
    )
    parser.add_argument("--recipe", help="fail unless the checkpoint comes from this recipe")
    parser.add_argument("--data", default=default_data, help=data_help(kind, default_data))
    parser.add_argument("--data-root", help="dataset folder (not needed for synthetic data)")
    parser.add_argument("--batch-size", type=int, default=1, help="frames per forward pass (default: 1)")
    parser.add_argument("--num-workers", type=int, default=2, help="DataLoader workers (default: 2)")
    parser.add_argument("--device", help="cpu, cuda or cuda:N (default: CUDA when available)")
    parser.add_argument("--output", help="JSON report (default: next to the checkpoint)")
    parser.add_argument("--overwrite", action="store_true", help="replace existing reports")
    parser.add_argument("--synthetic-frames", type=int, help="frames per synthetic test sequence (default 24)")
    parser.add_argument("--synthetic-sequences", type=int, help="synthetic test sequences (default 1)")


def add_evaluate_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add ``evaluate`` to `subparsers`; the parsed namespace's ``func`` is :func:`run_evaluate`."""
    parser = subparsers.add_parser(
        "evaluate",
        help="depth metrics of a checkpoint (Table 1 protocol)",
        description="Predict at the training resolution, resize the disparity to the ground truth, invert, "
        "mask min < gt < cap, median-scale per frame, clamp, and average the seven metrics over frames, "
        "with the caps of each dataset's protocol.",
    )
    _common_arguments(parser, "depth_eval", checkpoint_required=False)
    parser.add_argument(
        "--predictions",
        help="score another method's maps instead of a checkpoint: an .npy of "
        "shape (N, H, W), one map per evaluated frame in the order of the per-frame CSV, any HxW",
    )
    parser.add_argument("--disparity", action="store_true", help="the --predictions maps are disparities")
    parser.add_argument(
        "--baseline",
        choices=("flat",),
        help="score a constant depth map (any constant gives the same numbers after median scaling)",
    )
    parser.add_argument("--height", type=int, help="network input height without a checkpoint (default 256)")
    parser.add_argument("--width", type=int, help="network input width without a checkpoint (default 320)")
    add_protocol_arguments(parser)
    parser.add_argument("--per-frame", help="per-frame CSV (default: the JSON report's name with .csv)")
    parser.add_argument("--label", help="the method name in the printed table row (default: the recipe)")
    parser.set_defaults(func=run_evaluate)
    return parser


def add_evaluate_pose_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add ``evaluate-pose`` to `subparsers`; the namespace's ``func`` is :func:`run_evaluate_pose`."""
    parser = subparsers.add_parser(
        "evaluate-pose",
        help="5-frame snippet ATE and rotation error of a checkpoint's pose network",
        description="Predict T_src_from_tgt for each consecutive pair, score every 5-frame snippet (ATE after "
        "first-frame alignment and a least-squares scale, mean rotation error) and plot the scale-aligned "
        "trajectories. SCARED's pose splits are --split sequence1 / sequence2.",
    )
    _common_arguments(parser, "pose_eval")
    parser.add_argument(
        "--split",
        default="test",
        help="split name or file (SCARED: sequence1, sequence2; sfm_clip: test = the 7 held-out frames, train, all)",
    )
    parser.add_argument("--snippet-length", type=int, default=5, help="frames per snippet (default: 5)")
    parser.add_argument("--plot", help="trajectory PNG (default: the JSON report's name with .png)")
    parser.add_argument(
        "--pose-reading",
        choices=("as_stored", "inverted", "auto"),
        help="SCARED: read camera-pose as stored, inverted, or as each keyframe folder's scene "
        "points say (default: auto)",
    )
    parser.set_defaults(func=run_evaluate_pose)
    return parser


def add_protocol_arguments(parser: argparse.ArgumentParser) -> None:
    """The depth-protocol options shared by ``evaluate`` and ``robustness``."""
    parser.add_argument(
        "--split",
        default="test",
        help="split name or file (default: test; sfm_clip: test = the last 7 frames, which training "
        "holds out, train = the frames before them, all = every frame)",
    )
    parser.add_argument("--min-depth", type=float, help="ground-truth floor (default: the dataset's protocol)")
    parser.add_argument("--max-depth", type=float, help="depth cap (default: the dataset's, e.g. 150 mm for SCARED)")
    parser.add_argument("--scaling", default="median", help="'median' (default), 'none' or a fixed factor")
    parser.add_argument(
        "--crop",
        help="'none', x0,y0,x1,y1 of the stored frames, or 'endodac' (Hamlyn: columns "
        "180:590 of sequences above 13) (default: C3VD's box for c3vd)",
    )
    parser.add_argument("--servct-mask", default="noc", choices=("noc", "all"), help="SERV-CT occlusion mask")


def depth_protocol(args: argparse.Namespace):
    """The `EvalProtocol` of ``--data`` with the command line's overrides (an injected dataset name: SCARED's)."""
    from selfsup_depth.evaluation import PROTOCOLS, get_protocol

    crop = parse_crop(args.crop)
    if crop == "endodac" and args.data != "hamlyn":
        raise ValueError(f"--crop endodac: only for --data hamlyn, got --data {args.data}")
    known = args.data if args.data in PROTOCOLS else "scared"  # an injected dataset: the SCARED protocol
    protocol = get_protocol(
        known, min_depth=args.min_depth, max_depth=args.max_depth, scaling=parse_scaling(args.scaling)
    )
    return protocol if crop == "default" else dataclasses.replace(protocol, crop=crop)


def protocol_report(args: argparse.Namespace, protocol: Any) -> dict[str, Any]:
    """The data and protocol entries every depth report carries (evaluate, robustness)."""
    return {
        "data": args.data,
        "data_root": args.data_root,
        "split": args.split,
        "min_depth": protocol.min_depth,
        "max_depth": protocol.max_depth,
        "scaling": protocol.scaling,
        "crop": protocol.crop,
        "protocol_source": protocol.source,
    }


def depth_dataset(args: argparse.Namespace, protocol: Any, config: Any, create_dataset: Callable[..., Any] | None):
    """The frames ``--data`` names at the resolution of `config` (or the injected factory's)."""
    from selfsup_depth.evaluation import depth_eval_dataset

    if create_dataset is not None:
        return create_dataset(args.data, root=args.data_root, split=args.split, config=config)
    return depth_eval_dataset(
        args.data,
        root=args.data_root,
        split=args.split,
        config=config,
        crop=protocol.crop,
        servct_mask=args.servct_mask,
        synthetic_frames=args.synthetic_frames,
        synthetic_sequences=args.synthetic_sequences,
    )


def make_loader(dataset: Any, args: argparse.Namespace):
    """A `DataLoader` in the dataset's order with ``--batch-size`` and ``--num-workers``."""
    from torch.utils.data import DataLoader

    if args.batch_size < 1 or args.num_workers < 0:
        raise ValueError(
            f"--batch-size, --num-workers: expected >= 1 and >= 0, got {args.batch_size}, {args.num_workers}"
        )
    return DataLoader(dataset, batch_size=args.batch_size, shuffle=False, num_workers=args.num_workers)


def run_evaluate(
    args: argparse.Namespace,
    *,
    recipes: Mapping[str, Any] | None = None,
    create_recipe: Callable[..., Any] | None = None,
    create_dataset: Callable[..., Any] | None = None,
) -> int:
    """Run ``selfsup-depth evaluate``; returns 0, 1 (the run failed) or 2 (a bad input).

    Args:
        args: the parsed arguments of :func:`add_evaluate_parser`.
        recipes: ``{name: recipe class}`` (default ``selfsup_depth.recipes.RECIPES``).
        create_recipe: ``create_recipe(name, config)``.
        create_dataset: ``create_dataset(name, *, root, split, config) -> Dataset`` (default
            `selfsup_depth.evaluation.depth_eval_dataset`, the registry's datasets, with the protocol's crop);
            an injected dataset is evaluated with its registered protocol, or SCARED's when it has none.
    """
    setup_logging()
    try:
        from selfsup_depth.config import write_config_json
        from selfsup_depth.data.registry import get_dataset_spec
        from selfsup_depth.engine import move_to_device
        from selfsup_depth.evaluation import (
            FlatPredictions,
            evaluate_depth,
            format_table3_row,
            load_predictions,
            write_per_frame_csv,
        )
        from selfsup_depth.prediction import load_recipe

        kind, source_path = _prediction_source(args)
        if create_dataset is None:
            get_dataset_spec(args.data, kind="depth_eval", what="--data")
        output = Path(args.output) if args.output else _default_output(args, kind, source_path)
        per_frame = Path(args.per_frame) if args.per_frame else output.with_suffix(".csv")
        protocol = depth_protocol(args)
        if kind == "flat" and protocol.scaling != "median":
            raise ValueError(f"--baseline flat: only meaningful with median scaling, got --scaling {args.scaling}")
        recipe: Any = None
        state: dict[str, Any] = {}
        if kind == "checkpoint":
            assert source_path is not None  # every source but the flat baseline has a path
            # The checkpoint (and a --recipe that does not match it) is checked before the report path.
            recipe, state = load_recipe(source_path, recipe=args.recipe, recipes=recipes, create_recipe=create_recipe)
            config = recipe.config
            if protocol.scaling == "none":
                _note_unscaled(config, state)
        else:
            if args.recipe:
                raise ValueError("--recipe: only with --checkpoint")
            config = {"height": args.height or 256, "width": args.width or 320}
        check_free([output, per_frame], args.overwrite)
        dataset = depth_dataset(args, protocol, config, create_dataset)
        device = choose_device(args.device)
        if recipe is not None:
            recipe.to(device)
            predictions: Any = recipe
        elif kind == "predictions":
            assert source_path is not None  # every source but the flat baseline has a path
            predictions = load_predictions(source_path, num_frames=len(dataset), disparity=args.disparity)
        else:
            predictions = FlatPredictions()
        rows: list[dict[str, Any]] = []
        metrics = evaluate_depth(
            predictions,
            (move_to_device(batch, device) for batch in make_loader(dataset, args)),
            device=device,
            min_depth=protocol.min_depth,
            max_depth=protocol.max_depth,
            scaling=protocol.scaling,
            on_frame=rows.append,
        )
    except (ValueError, TypeError, FileNotFoundError, FileExistsError, ImportError) as err:
        say(f"selfsup-depth evaluate: error: {err}", error=True)
        return EXIT_USAGE
    except RuntimeError as err:
        say(f"selfsup-depth evaluate: failed: {err}", error=True)
        return EXIT_FAILED
    name = state.get("recipe")
    label = (
        args.label
        or {"checkpoint": name, "predictions": source_path.stem if source_path else "", "flat": "flat baseline"}[kind]
    )
    row = format_table3_row(f"{label} ({args.data}/{Path(args.split).stem})", metrics)
    report = {
        "source": "baseline" if kind == "flat" else kind,
        "checkpoint": str(source_path) if kind == "checkpoint" else None,
        "predictions": str(source_path) if kind == "predictions" else None,
        "disparity": bool(args.disparity) if kind == "predictions" else None,
        "baseline": "flat" if kind == "flat" else None,
        "recipe": name,
        "global_step": state.get("global_step"),
        **protocol_report(args, protocol),
        "metrics": metrics,
        "per_frame_csv": str(per_frame),
        "table3_row": row.splitlines()[-1],
        "library_version": __version__,
    }
    write_per_frame_csv(rows, per_frame)
    write_config_json(report, output)
    say(row)
    say(
        f"{metrics['num_frames']} frames ({metrics['num_skipped']} without valid ground truth); median ratio "
        f"{metrics['scale_median']:.3f} (std {metrics['scale_std']:.3f}); report {output}, per frame {per_frame}"
    )
    return EXIT_OK


def _prediction_source(args: argparse.Namespace) -> tuple[str, Path | None]:
    """Which of ``--checkpoint``, ``--predictions``, ``--baseline`` was given (exactly one), and its path."""
    given = {
        "checkpoint": args.checkpoint,
        "predictions": getattr(args, "predictions", None),
        "flat": getattr(args, "baseline", None),
    }
    chosen = [key for key, value in given.items() if value]
    if len(chosen) != 1:
        names = ", ".join(f"--{'baseline' if key == 'flat' else key}" for key in chosen) or "none"
        raise ValueError(
            f"--checkpoint, --predictions, --baseline: expected exactly one prediction source, got {names}"
        )
    kind = chosen[0]
    if getattr(args, "disparity", False) and kind != "predictions":
        raise ValueError("--disparity: only with --predictions")
    if kind == "checkpoint" and (getattr(args, "height", None) or getattr(args, "width", None)):
        raise ValueError("--height, --width: only without --checkpoint (a checkpoint has its own resolution)")
    return kind, (Path(given[kind]) if kind != "flat" else None)


def _default_output(args: argparse.Namespace, kind: str, source_path: Path | None) -> Path:
    if source_path is not None:
        return default_report(source_path, "eval", args.data, args.split)
    return Path(f"flat_eval_{args.data}_{Path(args.split).stem}.json")


def run_evaluate_pose(
    args: argparse.Namespace,
    *,
    recipes: Mapping[str, Any] | None = None,
    create_recipe: Callable[..., Any] | None = None,
    create_dataset: Callable[..., Any] | None = None,
) -> int:
    """Run ``selfsup-depth evaluate-pose``; returns 0, 1 (the run failed) or 2 (a bad input).

    Factories as in :func:`run_evaluate`; the default dataset factory is
    `selfsup_depth.evaluation.pose_eval_dataset` (the registry's datasets with a ``pose_eval`` builder).
    """
    setup_logging()
    try:
        from selfsup_depth.config import write_config_json
        from selfsup_depth.data.registry import get_dataset_spec
        from selfsup_depth.engine import move_to_device
        from selfsup_depth.evaluation import (
            collect_trajectories,
            evaluate_pose,
            plot_trajectories,
            pose_eval_dataset,
            write_trajectory_csv,
        )
        from selfsup_depth.prediction import load_recipe

        if create_dataset is None:
            get_dataset_spec(args.data, kind="pose_eval", what="--data")
        checkpoint = Path(args.checkpoint)
        output = Path(args.output) if args.output else default_report(checkpoint, "pose", args.data, args.split)
        plot = Path(args.plot) if args.plot else output.with_suffix(".png")
        trajectory_csv = output.with_name(output.stem + "_trajectory.csv")
        if args.snippet_length < 2:
            raise ValueError(f"--snippet-length: expected an integer >= 2, got {args.snippet_length}")
        recipe, state = load_recipe(checkpoint, recipe=args.recipe, recipes=recipes, create_recipe=create_recipe)
        check_free([output, plot, trajectory_csv], args.overwrite)
        if create_dataset is None:
            dataset = pose_eval_dataset(
                args.data,
                root=args.data_root,
                split=args.split,
                config=recipe.config,
                synthetic_frames=args.synthetic_frames,
                synthetic_sequences=args.synthetic_sequences,
                pose_reading=getattr(args, "pose_reading", None),
            )
        else:
            reading = getattr(args, "pose_reading", None)
            dataset = create_dataset(
                args.data,
                root=args.data_root,
                split=args.split,
                config=recipe.config,
                **({"options": {"pose_reading": reading}} if reading else {}),
            )
        device = choose_device(args.device)
        recipe.to(device)
        batches = (move_to_device(batch, device) for batch in make_loader(dataset, args))
        trajectories = collect_trajectories(recipe, batches, device=device)
        metrics = evaluate_pose(trajectories, snippet_length=args.snippet_length)
    except (ValueError, TypeError, FileNotFoundError, FileExistsError, ImportError) as err:
        say(f"selfsup-depth evaluate-pose: error: {err}", error=True)
        return EXIT_USAGE
    except RuntimeError as err:
        say(f"selfsup-depth evaluate-pose: failed: {err}", error=True)
        return EXIT_FAILED
    write_trajectory_csv(trajectories, trajectory_csv)
    plot_trajectories(trajectories, plot)
    report = {
        "checkpoint": str(checkpoint),
        "recipe": state["recipe"],
        "global_step": state.get("global_step"),
        "data": args.data,
        "data_root": args.data_root,
        "split": args.split,
        "snippet_length": args.snippet_length,
        "metrics": metrics,
        "trajectories": [
            {"sequence": t.sequence, "first_frame": t.frames[0], "num_frames": len(t.frames)} for t in trajectories
        ],
        "plot": str(plot),
        "trajectory_csv": str(trajectory_csv),
        "library_version": __version__,
    }
    write_config_json(report, output)
    say(
        f"| {state['recipe']} ({args.data}/{Path(args.split).stem}) | ATE {metrics['ate_mean']:.4f} ± "
        f"{metrics['ate_std']:.4f} | RE {metrics['re_mean']:.4f} ± {metrics['re_std']:.4f} rad |"
    )
    say(
        f"{metrics['num_snippets']} snippets over {metrics['num_trajectories']} trajectories; report {output}, "
        f"plot {plot}"
    )
    return EXIT_OK
