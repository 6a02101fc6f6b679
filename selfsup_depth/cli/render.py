"""`selfsup-depth render`: write synthetic sequences in the SCARED layout."""

from __future__ import annotations

import argparse

from selfsup_depth.cli._common import EXIT_FAILED, EXIT_OK, say
from selfsup_depth.config import parse_size

__all__ = ["add_render_parser", "run_render"]


def _size(text: str) -> tuple[int, int]:
    try:
        return parse_size(text)
    except ValueError as error:
        raise argparse.ArgumentTypeError(str(error).removeprefix("size: ")) from None


def _int_at_least(minimum: int):
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"expected an integer >= {minimum}, got {value}")
        return value

    return parse


def _positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number of mm, got {text!r}") from None
    if not 0 < value < float("inf"):
        raise argparse.ArgumentTypeError(f"expected a positive number of mm, got {text!r}")
    return value


def add_render_parser(subparsers) -> argparse.ArgumentParser:
    """Add the `render` subcommand to the `selfsup-depth` parser.

    Examples:
        >>> parser = argparse.ArgumentParser()
        >>> _ = add_render_parser(parser.add_subparsers(dest="command"))
        >>> parser.parse_args(["render", "--out", "x", "--size", "64x80"]).size
        (64, 80)
    """
    parser = subparsers.add_parser(
        "render",
        help="render synthetic endoscopy sequences in the SCARED layout",
        description="Render synthetic lumen sequences (images, exact depth, poses) and write them in "
        "the SCARED AF-SfMLearner layout, with split files, so the SCARED loader reads them.",
    )
    parser.add_argument("--out", required=True, help="folder to create (written atomically)")
    parser.add_argument("--sequences", type=_int_at_least(1), default=1, help="number of sequences (default 1)")
    parser.add_argument("--frames", type=_int_at_least(3), default=20, help="frames per sequence (default 20)")
    parser.add_argument("--size", type=_size, default=(256, 320), help="HEIGHTxWIDTH (default 256x320)")
    parser.add_argument("--seed", type=_int_at_least(0), default=0, help="non-negative seed (default 0)")
    parser.add_argument("--overwrite", action="store_true", help="replace --out if it exists")
    parser.add_argument(
        "--stereo",
        action="store_true",
        help="also render a rectified right camera (image_03, its depth, endoscope_calibration.yaml)",
    )
    parser.add_argument(
        "--stereo-baseline-mm",
        type=_positive_float,
        default=None,
        help="the right camera's baseline in mm (implies --stereo; default 4.14, SCARED dataset 1's calibration)",
    )
    parser.add_argument(
        "--threads",
        type=_int_at_least(1),
        default=None,
        help="torch threads (default: torch's; 1 is best on a busy machine)",
    )
    parser.add_argument(
        "--workers",
        type=_int_at_least(1),
        default=1,
        help="rendering processes, one thread each (default 1; the number of free cores is fastest)",
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.set_defaults(func=run_render)
    return parser


def run_render(args: argparse.Namespace) -> int:
    """Run `selfsup-depth render`; returns the exit status.

    Examples:
        >>> import tempfile
        >>> parser = argparse.ArgumentParser()
        >>> _ = add_render_parser(parser.add_subparsers(dest="command"))
        >>> out = tempfile.mkdtemp() + "/scared"
        >>> args = parser.parse_args(["render", "--out", out, "--frames", "3", "--size", "16x20", "--no-progress"])
        >>> run_render(args)  # doctest: +ELLIPSIS
        wrote 1 sequence(s) x 3 frames at 16x20 to ...
        0
    """
    import torch
    from tqdm import tqdm

    from selfsup_depth.data.scared import SCARED_BASELINE_MM
    from selfsup_depth.data.synthetic import write_scared

    baseline = args.stereo_baseline_mm
    if baseline is None and args.stereo:
        baseline = SCARED_BASELINE_MM
    if args.threads is not None:
        torch.set_num_threads(args.threads)

    total = args.sequences * args.frames
    with tqdm(total=total, unit="frame", desc="render", disable=args.no_progress) as bar:

        def progress(done: int, _total: int) -> None:
            bar.update(done - bar.n)

        try:
            root = write_scared(
                args.out,
                args.sequences,
                args.frames,
                args.size,
                args.seed,
                overwrite=args.overwrite,
                progress=progress,
                workers=args.workers,
                stereo_baseline_mm=baseline,
            )
        except FileExistsError as error:
            say(f"selfsup-depth render: error: {error}", error=True)
            return EXIT_FAILED
    stereo = "" if baseline is None else f" (stereo, baseline {baseline:g} mm)"
    say(f"wrote {args.sequences} sequence(s) x {args.frames} frames at {args.size[0]}x{args.size[1]}{stereo} to {root}")
    return EXIT_OK
