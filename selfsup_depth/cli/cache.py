"""`selfsup-depth cache`: decode a dataset's frames once into a memory-mapped uint8 frame cache."""

from __future__ import annotations

import argparse
import functools
from collections.abc import Callable
from pathlib import Path
from typing import Any

from selfsup_depth.cli._common import EXIT_FAILED, EXIT_OK, EXIT_USAGE, say
from selfsup_depth.config import parse_size

__all__ = ["add_cache_parser", "cache_datasets", "run_cache"]


def _size(text: str) -> tuple[int, int]:
    try:
        return parse_size(text)
    except ValueError as error:
        raise argparse.ArgumentTypeError(str(error).removeprefix("size: ")) from None


def _workers(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {value}")
    return value


def add_cache_parser(subparsers) -> argparse.ArgumentParser:
    """Add the `cache` subcommand to the `selfsup-depth` parser.

    Examples:
        >>> parser = argparse.ArgumentParser()
        >>> _ = add_cache_parser(parser.add_subparsers(dest="command"))
        >>> parser.parse_args(["cache", "--data", "scared", "--data-root", "R", "--size", "256x320"]).size
        (256, 320)
    """
    parser = subparsers.add_parser(
        "cache",
        help="decode a dataset's frames once into a uint8 frame cache",
        description="Decode every frame of a dataset once, crop and resize it as the loader does, and store "
        "the uint8 frames in a memory-mapped file with a manifest (source paths, sizes, modification times, "
        "size, library version). Loaders given the cache folder (cache_dir) read from it; a changed source "
        "or another size is refused with a message. The frames of the dataset's train, val and test splits "
        "and of its depth- and pose-evaluation test data are cached, each where it exists.",
    )
    from selfsup_depth.data.registry import dataset_names

    parser.add_argument("--data", required=True, help=f"dataset name: {', '.join(dataset_names())}")
    parser.add_argument("--data-root", default=None, help="the dataset folder (--data frames: the frames' folder)")
    parser.add_argument(
        "--intrinsics",
        metavar="K.txt|FX,FY,CX,CY",
        help="--data frames: the pixel K of the original frames, as train takes it (required there)",
    )
    parser.add_argument(
        "--mask", metavar="MASK.png|auto", help="--data frames: the image mask, as train takes it (checked here)"
    )
    parser.add_argument("--size", type=_size, required=True, help="HEIGHTxWIDTH of the cached frames, e.g. 256x320")
    parser.add_argument(
        "--stereo",
        action="store_true",
        help="also cache the other stereo view of the training frames (for use_stereo; SCARED layout)",
    )
    parser.add_argument("--out", default=None, help="the cache folder (default DATA_ROOT/.frame_cache/HxW)")
    parser.add_argument("--workers", type=_workers, default=1, help="decoding processes (default 1)")
    parser.add_argument("--overwrite", action="store_true", help="replace --out even if it is not a frame cache")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.set_defaults(func=run_cache)
    return parser


def cache_datasets(
    name: str, root: str | None, size: tuple[int, int], options: dict[str, Any] | None = None, *, stereo: bool = False
) -> tuple[list[Any], list[str]]:
    """The loaders whose frames ``selfsup-depth cache --data NAME`` stores, and why others were left out.

    Those are the train, val and test splits of the dataset's training data and the test split of its
    depth- and pose-evaluation data, each where the dataset has it and it loads. `options` are the
    training builder's data options (``intrinsics`` and ``mask`` of ``--data frames``). With
    `stereo` the training split also holds the other stereo view of each target (``use_stereo``).

    Raises:
        ValueError: an unknown name, data that is not read from frame files (the rendered lumen), a
            video (its frames are decoded into memory, never cached), options for data that reads
            none, or no loader at all (the message gives each one's reason).
        FileNotFoundError: no root where one is needed.
    """
    from selfsup_depth.data import create_dataset
    from selfsup_depth.data.base import FrameSequenceDataset
    from selfsup_depth.data.factory import TRAIN_SPLITS
    from selfsup_depth.data.registry import get_dataset_spec, require_root

    spec = get_dataset_spec(name, what="--data")
    path = require_root(spec, root)
    options = {k: v for k, v in (options or {}).items() if v is not None}
    if options and name != "frames":
        raise ValueError(f"--{', --'.join(options)}: only --data frames reads them, not {name!r}")
    if name == "frames" and path is not None and path.is_file():
        raise ValueError(
            f"--data-root {str(path)!r}: a video's frames are decoded into memory once when training "
            "starts, so there is nothing to cache; cache a folder of frames"
        )
    config = {"height": size[0], "width": size[1], "scales": (0,), "use_stereo": bool(stereo)}
    builders: list[tuple[str, Callable[[], Any]]] = []
    if spec.train is not None:
        builders += [
            (
                f"{split} split",
                functools.partial(
                    create_dataset, name, root=path, split=split, config=config, augment=False, options=options
                ),
            )
            for split in TRAIN_SPLITS
        ]
    # An SfM clip's 'test' split is the frames training holds out; the cache holds all of them.
    eval_split = "all" if name == "sfm_clip" else "test"
    if spec.depth_eval is not None:
        crop = spec.protocol.crop if spec.protocol is not None and not isinstance(spec.protocol.crop, str) else None
        builders.append(
            (
                "depth evaluation",
                functools.partial(
                    spec.builder("depth_eval"), root=path, split=eval_split, size=size, crop=crop, options={}
                ),
            )
        )
    if spec.pose_eval is not None:
        builders.append(
            (
                "pose evaluation",
                functools.partial(spec.builder("pose_eval"), root=path, split=eval_split, size=size, options={}),
            )
        )
    datasets, skipped = [], []
    for what, build in builders:
        try:
            dataset = build()
        except (FileNotFoundError, ValueError) as err:
            skipped.append(f"{what}: {err}")
            continue
        if not isinstance(dataset, FrameSequenceDataset):
            raise ValueError(
                f"--data {name}: its {what} data ({type(dataset).__name__}) is not read from frame "
                "files; to cache the synthetic lumen, write it with selfsup-depth render --out DIR, "
                "then cache DIR with --data scared"
            )
        datasets.append(dataset)
    if not datasets:
        raise ValueError(f"--data {name}: nothing to cache ({'; '.join(skipped)})")
    return datasets, skipped


def run_cache(args: argparse.Namespace) -> int:
    """Run `selfsup-depth cache`; returns the exit status.

    Examples:
        >>> import tempfile
        >>> from selfsup_depth.data.synthetic import write_scared
        >>> root = write_scared(tempfile.mkdtemp() + "/scared", 1, 3, (16, 20))
        >>> parser = argparse.ArgumentParser()
        >>> _ = add_cache_parser(parser.add_subparsers(dest="command"))
        >>> args = parser.parse_args(["cache", "--data", "scared", "--data-root", str(root), "--size", "16x20",
        ...                           "--no-progress"])
        >>> run_cache(args)  # doctest: +ELLIPSIS
        cached 3 frames at 16x20 in .../.frame_cache/16x20 ...
        0
    """
    from tqdm import tqdm

    from selfsup_depth.data.cache import build_frame_cache

    try:
        options = {"intrinsics": getattr(args, "intrinsics", None), "mask": getattr(args, "mask", None)}
        datasets, skipped = cache_datasets(
            args.data, args.data_root, args.size, options, stereo=getattr(args, "stereo", False)
        )
    except (ValueError, FileNotFoundError) as err:
        say(f"selfsup-depth cache: error: {err}", error=True)
        return EXIT_USAGE
    for reason in skipped:
        say(f"selfsup-depth cache: not cached, {reason}")
    height, width = args.size
    root = Path(args.data_root) if args.data_root else Path(datasets[0].root)
    out = Path(args.out) if args.out else root / ".frame_cache" / f"{height}x{width}"
    with tqdm(unit="frame", desc="cache", disable=args.no_progress) as bar:

        def progress(done: int, total: int) -> None:
            bar.total = total
            bar.update(done - bar.n)

        try:
            build_frame_cache(
                datasets, out, data=args.data, overwrite=args.overwrite, workers=args.workers, progress=progress
            )
        except FileExistsError as err:
            say(f"selfsup-depth cache: error: {err}", error=True)
            return EXIT_USAGE
        except (OSError, ValueError) as err:
            say(f"selfsup-depth cache: failed: {err}", error=True)
            return EXIT_FAILED
    frames = len({d.frame_relpath(path) for d in datasets for line in d.lines for _, path in d.line_frame_paths(line)})
    say(f"cached {frames} frames at {height}x{width} in {out} (read it with create_dataset(..., cache_dir=...))")
    return EXIT_OK
