"""The real-video study: Monodepth2, AF-SfMLearner and M-DASS on a real endoscopic clip, several seeds.

Each run trains one recipe with one seed on the sinus SfM clip (Liu et al., TMI 2019) through the
command line, exactly as the real-data guide prints the commands, and scores it on the clip's SfM
points with per-frame median scaling (the ``sfm_clip`` protocol):

- **held-out**: ``selfsup-depth train --data sfm_clip`` (the frames before the last 7 only), then
  ``selfsup-depth evaluate --data sfm_clip`` (the last 7 frames, never trained on);
- **per-video**: ``selfsup-depth fit FRAMES --intrinsics K`` on every frame of the clip (mask and
  frame stride detected from the footage), then its ``NAME_depth.npy`` maps scored on the SfM
  points of every frame.

Both parts use the same training size, steps, batch and schedule (the published StepLR kept at
the same fraction of the run, as ``fit`` does). Two reference rows per part: the flat baseline
(a constant depth map) and each recipe's untrained network. Every finished run writes
``OUT/runs/PART_METHOD_seedS.json`` atomically; a rerun skips it, and a run stopped while
training continues from its last checkpoint (``OUT/work/``). After each run the summary is
rewritten: ``OUT/summary.md`` (means, standard deviations, the per-seed values, and the paired
differences M-DASS - AF-SfMLearner and AF-SfMLearner - Monodepth2 with t intervals) and
``OUT/summary.json``.

    python bench/real_video_study.py --clip /data/sinus-sfm-clip --out docs/guides/real_video_study
    nohup python bench/real_video_study.py --clip CLIP --out OUT > OUT.log 2>&1 &    # in the background
    python bench/real_video_study.py --clip CLIP --out OUT --summarise                # tables only
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import math
import os
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

METHODS: dict[str, tuple[str, str, str | None]] = {
    "monodepth2": ("Monodepth2", "monodepth2", None),
    "af_sfmlearner": ("AF-SfMLearner", "af_sfmlearner", None),
    "mdass": ("M-DASS (ID-6: DA + SS)", "mdass", "6"),
    "mdass_da": ("M-DASS ID-2 (DA only)", "mdass", "2"),
    "mdass_ss": ("M-DASS ID-4 (SS only)", "mdass", "4"),
}
"""Study name -> (label, recipe, preset). ``mdass_da`` and ``mdass_ss`` are the ablation that separates
M-DASS' two add-ons (``--methods mdass_da mdass_ss``); the default study runs the first three."""

DEFAULT_METHODS = ("monodepth2", "af_sfmlearner", "mdass")

PAIRS = (("mdass", "af_sfmlearner"), ("af_sfmlearner", "monodepth2"))
"""The paired differences reported (first minus second, per seed)."""

PARTS = ("held_out", "per_video")
METRICS = ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1")
T975 = {1: 12.706, 2: 4.303, 3: 3.182, 4: 2.776, 5: 2.571, 6: 2.447, 7: 2.365, 8: 2.306, 9: 2.262, 10: 2.228}
"""Two-sided 95 % Student t quantiles by degrees of freedom."""

DEFAULT_STEPS = 250
DEFAULT_SIZE = "128x160"


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--clip", type=Path, help="the SfM clip folder (default: $SELFSUP_DEPTH_SFM_CLIP)")
    parser.add_argument("--out", type=Path, default=Path("runs/real_video_study"), help="results (JSON, tables)")
    parser.add_argument("--work-dir", type=Path, help="run folders and fit outputs (default OUT/work; GBs)")
    parser.add_argument("--methods", nargs="+", default=list(DEFAULT_METHODS), choices=list(METHODS))
    parser.add_argument("--parts", nargs="+", default=list(PARTS), choices=list(PARTS))
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    parser.add_argument("--steps", type=int, default=DEFAULT_STEPS, help=f"training steps (default {DEFAULT_STEPS})")
    parser.add_argument("--size", default=DEFAULT_SIZE, help=f"HEIGHTxWIDTH (default {DEFAULT_SIZE})")
    parser.add_argument("--batch-size", type=int, default=4)
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    parser.add_argument("--summarise", action="store_true", help="rewrite the summary from the finished runs only")
    return parser.parse_args(argv)


def write_json(path: Path, data: Any) -> None:
    from selfsup_depth.atomic import atomic_write

    text = json.dumps(data, indent=2, default=float) + "\n"
    atomic_write(path, lambda handle: handle.write(text), binary=False)


def cli(argv: list[str]) -> tuple[int, str]:
    """Run ``selfsup-depth ARGV`` in this process; returns the exit status and what it printed."""
    from selfsup_depth.cli import main

    buffer = io.StringIO()
    with contextlib.redirect_stdout(buffer):
        status = main(argv)
    text = buffer.getvalue()
    sys.stdout.write(text)
    return status, text


# -- scoring ------------------------------------------------------------------------------------------


def eval_dataset(clip: Path, part: str, size: tuple[int, int]):
    from selfsup_depth.data.sfm_clip import SfMClipDataset
    from selfsup_depth.data.sfm_clip_training import sfm_clip_eval_dataset

    if part == "held_out":
        return sfm_clip_eval_dataset(clip, height=size[0], width=size[1])
    return SfMClipDataset(
        clip, load_depth=True, load_pose=False, depth_resolution="stored", frame_ids=(0,), num_scales=1,
        height=size[0], width=size[1],
    )  # fmt: skip


def score(source: Any, dataset: Any) -> dict[str, Any]:
    import torch

    from selfsup_depth.evaluation import evaluate_depth, get_protocol

    protocol = get_protocol("sfm_clip")
    loader = torch.utils.data.DataLoader(dataset, batch_size=1, shuffle=False, num_workers=0)
    metrics = evaluate_depth(
        source, loader, min_depth=protocol.min_depth, max_depth=protocol.max_depth, scaling=protocol.scaling
    )
    return {k: float(metrics[k]) for k in (*METRICS, "num_frames")}


def fit_maps(depth_folder: Path, dataset: Any) -> np.ndarray:
    """`fit`'s ``NAME_depth.npy`` maps in the order of `dataset`'s frames; NaN (outside the mask) -> the map's median.

    The SfM points lie inside the endoscope's image almost everywhere; a point that falls outside
    the detected mask is scored against the map's median, as the flat baseline scores it.
    """
    maps = []
    for line in dataset.lines:
        matches = sorted(depth_folder.rglob(f"*{line.frame:08d}_depth.npy")) or sorted(
            depth_folder.rglob(f"*{line.frame}_depth.npy")
        )
        if not matches:
            raise FileNotFoundError(f"{depth_folder}: no depth map of frame {line.frame}")
        depth = np.load(matches[0]).astype(np.float32)
        depth[~np.isfinite(depth)] = float(np.nanmedian(depth))
        maps.append(depth)
    return np.stack(maps)


# -- one run ------------------------------------------------------------------------------------------


def schedule(recipe: str, preset: str | None, targets: int, batch: int, steps: int, overrides: list[str]) -> list[str]:
    """``--epochs`` and ``scheduler_step_size`` that keep the published StepLR at its fraction of `steps`."""
    from selfsup_depth.cli.fit import fitted_schedule

    epochs, step_size = fitted_schedule(recipe, preset, overrides, targets=targets, batch_size=batch, max_steps=steps)
    return ["--epochs", str(epochs), "--set", f"scheduler_step_size={step_size}"]


def run_one(args: argparse.Namespace, clip: Path, part: str, method: str, seed: int) -> dict[str, Any]:
    from selfsup_depth.data.sfm_clip_training import sfm_clip_lines
    from selfsup_depth.evaluation import ArrayPredictions

    label, recipe, preset = METHODS[method]
    size = tuple(int(v) for v in args.size.split("x"))
    work = (args.work_dir or args.out / "work") / f"{part}_{method}_seed{seed}"
    common = [
        "--recipe",
        recipe,
        "--seed",
        str(seed),
        "--batch-size",
        str(args.batch_size),
        "--encoder-weights",
        "none",
    ]
    common += ["--preset", preset] if preset else []
    common += ["--vgg-weights", "none"] if recipe in ("mdass", "monodepth2_da_ss") else []
    sets = [item for override in args.overrides for item in ("--set", override)]
    start = time.perf_counter()
    dataset = eval_dataset(clip, part, size)
    if part == "held_out":
        targets = len(sfm_clip_lines(clip, "train"))
        argv = ["train", "--data", "sfm_clip", "--data-root", str(clip), "--run-dir", str(work), "--resume", "auto",
                "--max-steps", str(args.steps), "--no-val", "--no-progress", "--num-workers", "0",
                "--set", f"height={size[0]}", "--set", f"width={size[1]}", *common, *sets,
                *schedule(recipe, preset, targets, args.batch_size, args.steps, args.overrides)]  # fmt: skip
        status, _ = cli(argv)
        checkpoint = work / "checkpoints" / "latest.pt"
        if status != 0:
            raise RuntimeError(f"train exited with {status}: {' '.join(argv)}")
        from selfsup_depth.prediction import load_recipe

        trained, _ = load_recipe(checkpoint)
        metrics = score(trained, dataset)
    else:
        argv = ["fit", str(clip / "frames"), "--intrinsics", str(clip / "camera_intrinsics_per_view"),
                "--output", str(work), "--max-steps", str(args.steps), "--size", args.size, "--no-progress",
                *common, *sets]  # fmt: skip
        status, _ = cli(argv)
        if status != 0:
            raise RuntimeError(f"fit exited with {status}: {' '.join(argv)}")
        checkpoint = work / "run" / "checkpoints" / "latest.pt"
        metrics = score(ArrayPredictions(fit_maps(work / "depth", dataset)), dataset)
    from selfsup_depth.checkpoint import load_checkpoint

    state = load_checkpoint(checkpoint)
    return {
        "part": part, "method": method, "label": label, "recipe": recipe, "preset": preset, "seed": seed,
        "steps": int(state["global_step"]), "size": list(size), "batch_size": args.batch_size,
        "minutes": (time.perf_counter() - start) / 60, "metrics": metrics,
        "collapse_events": state.get("collapse_monitor", {}).get("events", []),
        "command": "selfsup-depth " + " ".join(argv).replace(str(clip), "CLIP"),  # no machine paths
    }  # fmt: skip


def reference_rows(args: argparse.Namespace, clip: Path, part: str) -> dict[str, Any]:
    """The flat baseline and each recipe's untrained network (seed 0) on `part`'s frames."""
    import torch

    from selfsup_depth.evaluation import FlatPredictions
    from selfsup_depth.recipes import create_recipe

    size = tuple(int(v) for v in args.size.split("x"))
    dataset = eval_dataset(clip, part, size)
    rows = {"flat": {"label": "flat baseline (constant depth)", "metrics": score(FlatPredictions(), dataset)}}
    for method in args.methods:
        label, recipe, preset = METHODS[method]
        torch.manual_seed(0)
        overrides = {"height": size[0], "width": size[1], "encoder_weights": "none"}
        if recipe in ("mdass", "monodepth2_da_ss"):
            overrides["vgg_weights"] = "none"
        network = create_recipe(recipe, preset=preset, overrides=overrides)
        rows[f"untrained_{method}"] = {"label": f"untrained {label}", "metrics": score(network, dataset)}
    return rows


# -- the summary ---------------------------------------------------------------------------------------


def t_interval(values: Sequence[float]) -> tuple[float, float, float]:
    """Mean and two-sided 95 % t interval of `values` (NaN bounds for fewer than two)."""
    data = np.asarray(values, dtype=np.float64)
    mean = float(data.mean())
    if len(data) < 2:
        return mean, math.nan, math.nan
    half = T975.get(len(data) - 1, 1.96) * float(data.std(ddof=1)) / math.sqrt(len(data))
    return mean, mean - half, mean + half


def summarise(out: Path) -> str:
    runs = [json.loads(p.read_text()) for p in sorted((out / "runs").glob("*.json"))]
    references = json.loads((out / "references.json").read_text()) if (out / "references.json").is_file() else {}
    lines = ["# Real-video study: results as the runner wrote them", ""]
    summary: dict[str, Any] = {}
    for part in PARTS:
        part_runs = [r for r in runs if r["part"] == part]
        refs = references.get(part, {})
        if not part_runs and not refs:
            continue
        title = "Held-out frames (last 7, never trained on)" if part == "held_out" else "Per-video (fit on every frame)"
        lines += [
            f"## {title}",
            "",
            "| model | seeds | abs_rel mean ± sd | per seed | a1 | steps | minutes | collapses |",
            "| --- | ---: | --- | --- | ---: | ---: | ---: | ---: |",
        ]
        for ref in refs.values():
            m = ref["metrics"]
            lines.append(f"| {ref['label']} | - | {m['abs_rel']:.4f} | - | {m['a1']:.3f} | 0 | - | - |")
        for method, (label, _, _) in METHODS.items():
            rows = sorted((r for r in part_runs if r["method"] == method), key=lambda r: r["seed"])
            if not rows:
                continue
            values = [r["metrics"]["abs_rel"] for r in rows]
            sd = float(np.std(values, ddof=1)) if len(values) > 1 else math.nan
            seeds = ", ".join(f"{r['seed']}: {r['metrics']['abs_rel']:.4f}" for r in rows)
            a1 = np.mean([r["metrics"]["a1"] for r in rows])
            minutes = np.mean([r["minutes"] for r in rows])
            collapses = sum(bool(r["collapse_events"]) for r in rows)
            lines.append(
                f"| {label} | {len(rows)} | {np.mean(values):.4f} ± {sd:.4f} | {seeds} | {a1:.3f} | "
                f"{rows[0]['steps']} | {minutes:.1f} | {collapses} |"
            )
            summary.setdefault(part, {})[method] = {"abs_rel": values, "seeds": [r["seed"] for r in rows]}
        lines.append("")
        for first, second in PAIRS:
            a = {r["seed"]: r["metrics"]["abs_rel"] for r in part_runs if r["method"] == first}
            b = {r["seed"]: r["metrics"]["abs_rel"] for r in part_runs if r["method"] == second}
            common = sorted(set(a) & set(b))
            if not common:
                lines.append(f"- {METHODS[first][0]} - {METHODS[second][0]}: no seed finished for both yet")
                continue
            mean, low, high = t_interval([a[s] - b[s] for s in common])
            interval = f"95 % t interval [{low:+.4f}, {high:+.4f}]" if len(common) > 1 else "one seed: no interval"
            lines.append(
                f"- {METHODS[first][0]} - {METHODS[second][0]}: abs_rel {mean:+.4f} over seeds {common} ({interval})"
            )
            summary.setdefault(part, {})[f"{first}-{second}"] = {
                "mean": mean,
                "low": low,
                "high": high,
                "seeds": common,
            }
        lines.append("")
    text = "\n".join(lines)
    write_json(out / "summary.json", {"runs": len(runs), "summary": summary, "references": references})
    from selfsup_depth.atomic import atomic_write

    atomic_write(out / "summary.md", lambda handle: handle.write(text + "\n"), binary=False)
    return text


def job_order(methods: Sequence[str], seeds: Sequence[int]) -> list[tuple[int, str]]:
    """``(seed, method)`` in running order: the first seed of every recipe, then the cheap recipes'
    other seeds, then M-DASS' other seeds.

    M-DASS costs several times the others per step. An interrupted study then has every recipe
    once, and the AF-SfMLearner - Monodepth2 difference over every seed, before M-DASS' second seed.

    Examples:
        >>> job_order(["monodepth2", "mdass"], [0, 1, 2])
        [(0, 'monodepth2'), (0, 'mdass'), (1, 'monodepth2'), (2, 'monodepth2'), (1, 'mdass'), (2, 'mdass')]
    """
    first, rest = list(seeds[:1]), list(seeds[1:])
    jobs = [(seed, m) for seed in first for m in methods]
    costly = [m for m in methods if METHODS[m][1] == "mdass"]
    jobs += [(seed, m) for seed in rest for m in methods if m not in costly]
    return jobs + [(seed, m) for seed in rest for m in costly]


def run_study(args: argparse.Namespace, clip: Path) -> None:
    """The reference rows, then every unfinished run in :func:`job_order`, the summary after each."""
    references_path = args.out / "references.json"
    references = json.loads(references_path.read_text()) if references_path.is_file() else {}
    for part in args.parts:
        if part not in references:
            references[part] = reference_rows(args, clip, part)
            write_json(references_path, references)
    summarise(args.out)
    for seed, method in job_order(args.methods, args.seeds):
        for part in args.parts:
            path = args.out / "runs" / f"{part}_{method}_seed{seed}.json"
            if path.is_file():
                continue
            print(f"== {part} {method} seed {seed}", flush=True)
            result = run_one(args, clip, part, method, seed)
            write_json(path, result)
            print(
                f"== {part} {method} seed {seed}: abs_rel {result['metrics']['abs_rel']:.4f} "
                f"({result['minutes']:.1f} min, {len(result['collapse_events'])} collapse events)",
                flush=True,
            )
            summarise(args.out)


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    os.environ.setdefault("SELFSUP_DEPTH_QUIET_TQDM", "1")
    from selfsup_depth.data import find_sfm_clip

    clip = Path(find_sfm_clip(args.clip, required=True)).resolve()
    args.out.mkdir(parents=True, exist_ok=True)
    if args.summarise:
        print(summarise(args.out))
        return 0
    from selfsup_depth.engine import run_lock

    with run_lock(args.out, "real-video study"):  # one study writes into OUT at a time
        run_study(args, clip)
    print(summarise(args.out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
