"""The gradient monitor's table of a run: each loss term's logit gradient and level, step by step.

Reads ``RUN/log.csv`` of a run trained with the gradient monitor on (``trainer.grad_monitor_every``,
default 10) and prints a Markdown table: per logged step, the collapse detector's spread and cap
fractions and, per term, ``grad_logit`` with ``level`` in brackets (see the training guide, 'Which
loss term is in charge'). The tables of the M-DASS recipe page were made with it:

    python bench/loss_gradients.py RUN --steps 5 25 45 65
    python bench/loss_gradients.py RUN --phase main --every 10
"""

from __future__ import annotations

import argparse
import csv
import sys
from collections.abc import Sequence
from pathlib import Path


def table(rows: list[dict[str, str]], phase: str = "main") -> str:
    """The Markdown table of `rows` (``log.csv`` rows) for `phase`'s terms, in their logged order."""
    terms: list[str] = []
    for row in rows:
        for key, value in row.items():
            prefix = f"{phase}/grad_logit/"
            if key.startswith(prefix) and value and key[len(prefix) :] not in terms:
                terms.append(key[len(prefix) :])
    lines = [
        "| step | spread | at max / min | " + " | ".join(f"`{t}`" for t in terms) + " |",
        "| ---: | ---: | ---: | " + " | ".join("---:" for _ in terms) + " |",
    ]

    def cell(row: dict[str, str], term: str) -> str:
        grad, level = row.get(f"{phase}/grad_logit/{term}"), row.get(f"{phase}/level/{term}")
        return f"{float(grad):.1e} ({float(level):+.2f})" if grad and level else "-"

    for row in rows:
        if not any(row.get(f"{phase}/grad_logit/{t}") for t in terms):
            continue
        monitor = [row.get(f"monitor/{k}") or "nan" for k in ("depth_spread", "at_max_depth", "at_min_depth")]
        lines.append(
            f"| {row['step']} | {float(monitor[0]):.3g} | {float(monitor[1]):.2f} / {float(monitor[2]):.2f} | "
            + " | ".join(cell(row, t) for t in terms)
            + " |"
        )
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("run", type=Path, help="a run folder (with log.csv)")
    parser.add_argument("--phase", default="main", help="the phase whose terms to show (default main)")
    parser.add_argument("--steps", nargs="+", type=int, help="only these steps")
    parser.add_argument("--every", type=int, default=1, help="only every N-th measured row")
    args = parser.parse_args(argv)
    log = args.run / "log.csv"
    if not log.is_file():
        parser.error(f"run: expected a run folder with log.csv, got {args.run}")
    with log.open(newline="") as handle:
        rows = list(csv.DictReader(handle))
    if args.steps:
        rows = [r for r in rows if int(r["step"]) in set(args.steps)]
    measured = [r for r in rows if any(k.startswith(f"{args.phase}/grad_logit/") and v for k, v in r.items())]
    print(table(measured[:: max(1, args.every)], args.phase))
    return 0


if __name__ == "__main__":
    sys.exit(main())
