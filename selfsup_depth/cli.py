"""The `selfsup-depth` command line."""

from __future__ import annotations

import argparse
import sys

from selfsup_depth import __version__


def build_parser() -> argparse.ArgumentParser:
    """Build the argument parser of the `selfsup-depth` command."""
    parser = argparse.ArgumentParser(
        prog="selfsup-depth",
        description="Self-supervised monocular depth for endoscopy: training, evaluation and tools.",
    )
    parser.add_argument("--version", action="version", version=f"selfsup-depth {__version__}")
    parser.add_subparsers(dest="command", metavar="COMMAND")
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run the command line; returns the exit status."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 0
    return 0


if __name__ == "__main__":
    sys.exit(main())
