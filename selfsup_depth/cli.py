"""The `selfsup-depth` command line."""

from __future__ import annotations

import argparse
import sys

from selfsup_depth import __version__
from selfsup_depth.cli_ablate import add_ablate_parser
from selfsup_depth.cli_eval import add_evaluate_parser, add_evaluate_pose_parser
from selfsup_depth.cli_predict import add_predict_parser
from selfsup_depth.cli_render import add_render_parser
from selfsup_depth.cli_train import add_train_parser


def build_parser() -> argparse.ArgumentParser:
    """Build the argument parser of the `selfsup-depth` command."""
    parser = argparse.ArgumentParser(
        prog="selfsup-depth",
        description="Self-supervised monocular depth for endoscopy: training, evaluation and tools.",
    )
    parser.add_argument("--version", action="version", version=f"selfsup-depth {__version__}")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND")
    add_train_parser(subparsers)
    add_evaluate_parser(subparsers)
    add_evaluate_pose_parser(subparsers)
    add_predict_parser(subparsers)
    add_ablate_parser(subparsers)
    add_render_parser(subparsers)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run the command line; returns the exit status."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 0
    return int(args.func(args))


if __name__ == "__main__":
    sys.exit(main())
