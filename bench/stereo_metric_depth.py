"""Metric depth from stereo: Monodepth2 M, S and MS at the demo's budget on rendered stereo sequences.

    python bench/stereo_metric_depth.py --out docs/guides/stereo_study      # about 10 min on 2 cores

The demo's data (8 synthetic sequences of 24 frames at 64x96, the last 3 held out; camera speed
0.75-1.5 mm per frame) is rendered with a rectified right camera (baseline 4.14 mm, SCARED dataset
1's) into the SCARED AF layout, and each model trains with the demo's settings (150 steps of batch
4, lr 2e-4 decayed 10x after 3 epochs, pose output scale 0.01, random initialisation):

- M: Monodepth2 monocular (``frame_ids=[0, -1, 1]``), the demo's own Monodepth2;
- S: ``use_stereo=true``, ``frame_ids=[0]`` (Monodepth2's stereo-only mode, no pose network);
- MS: ``use_stereo=true``, ``frame_ids=[0, -1, 1]`` (Monodepth2's best published setting).

Each with AF-SfMLearner's depth range 0.1-150 mm (the recipes' default), and with Monodepth2's
stereo range, 0.1-100 in units of its nominal 0.1 baseline, in mm: ``min_depth`` = 1 baseline,
``max_depth`` = 1000 baselines (4.14-4143 mm); M and MS also with Monodepth2's pose output scale
in those units (0.01 x 10 baselines = 0.414 mm per unit of the pose network's output, against the
demo's 0.01 mm). The network starts at a sigmoid of
about 0.5, a depth of about 2 ``min_depth``: 0.2 mm with the first range, so far from the scene
that the stereo warp samples outside the right image and gives the depth no gradient.

Each is scored on the held-out frames against the exact rendered depth twice: without any
scaling (``--scaling none``: depth in mm as predicted) and with per-frame median scaling (the
monocular protocol). The table also carries the flat baseline (a constant depth: exactly 1 after
median scaling; without scaling, its constant is the median depth of the validation sequence, a
constant one could know without a model) and the untrained network.

Resumable: each finished model's row is written to ``OUT/results.json`` at once and skipped on
the next run; ``OUT/table.md`` is rewritten after each row.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch

from selfsup_depth.atomic import atomic_write_bytes
from selfsup_depth.data import create_dataset
from selfsup_depth.data.scared import SCARED_BASELINE_MM
from selfsup_depth.data.synthetic import LumenConfig, write_scared
from selfsup_depth.engine import TrainerConfig, train
from selfsup_depth.evaluation import FlatPredictions, evaluate_depth
from selfsup_depth.recipes import create_recipe

# examples/scared_example.py's DEMO_SETTINGS and DEMO_DATA (the demo's budget), restated here so
# that the bench does not import an example.
DEMO_SETTINGS = {
    "height": 64, "width": 96, "batch_size": 4, "learning_rate": 2e-4, "scheduler_step_size": 3,
    "pose_output_scale": 0.01, "encoder_weights": "none",
}  # fmt: skip
DEMO_DATA = {"sequences": 8, "frames": 24, "seed": 0, "test_sequences": 3, "speed_mm": (0.75, 1.5)}
MODELS = {
    "M": {"use_stereo": False, "frame_ids": (0, -1, 1)},
    "S": {"use_stereo": True, "frame_ids": (0,)},
    "MS": {"use_stereo": True, "frame_ids": (0, -1, 1)},
}
BASELINE_RANGE = " (depth range in baselines)"
"""The suffix of the runs whose depth range is Monodepth2's 0.1-100 in units of its nominal 0.1 baseline:
``min_depth`` = 1 baseline, ``max_depth`` = 1000 baselines, in mm (the others keep AF-SfMLearner's 0.1-150 mm)."""
BASELINE_UNITS = " (depth range and pose scale in baselines)"
"""The suffix of the runs that also take Monodepth2's pose output scale in those units: 0.01 x 10 baselines."""
METRICS = ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1")


def render(root: Path, baseline: float) -> Path:
    if (root / "splits" / "test_files.txt").is_file():
        return root
    print(f"rendering the demo's sequences with a {baseline:g} mm stereo camera into {root}", flush=True)
    return write_scared(
        root,
        DEMO_DATA["sequences"],
        DEMO_DATA["frames"],
        (DEMO_SETTINGS["height"], DEMO_SETTINGS["width"]),
        seed=DEMO_DATA["seed"],
        config=LumenConfig(speed_mm=DEMO_DATA["speed_mm"]),
        test_sequences=DEMO_DATA["test_sequences"],
        overwrite=root.exists(),
        stereo_baseline_mm=baseline,
    )


def validation_median_depth(root: Path, config) -> float:
    """The median ground-truth depth of the validation frames (mm): the flat baseline's constant without scaling."""
    data = create_dataset("scared", root=root, split="val", config=config)  # never tested on
    values = torch.cat([data[i]["depth_gt"][data[i]["depth_gt"] > 0] for i in range(len(data))])
    return float(values.median())


def score(model, loader, scaling: str) -> dict:
    result = evaluate_depth(model, loader, scaling=scaling)
    return {k: float(result[k]) for k in (*METRICS, "num_frames", "scale_median")}


def write_table(out: Path, results: dict) -> None:
    lines = [
        "| model | scaling | " + " | ".join(METRICS) + " | median ratio gt/pred | collapse detector |",
        "|---|---|" + "---|" * (len(METRICS) + 2),
    ]
    order = ["flat baseline"]
    for suffix in ("", BASELINE_RANGE, BASELINE_UNITS):
        order += [f"untrained network{suffix}", *(f"{label}{suffix} trained" for label in MODELS)]
    for label in [name for name in order if name in results]:
        row = results[label]
        for scaling in ("none", "median"):
            m = row[scaling]
            values = " | ".join(f"{m[k]:.4f}" for k in METRICS)
            collapse = row.get("collapse", "") if scaling == "none" else ""
            lines.append(f"| {label} | {scaling} | {values} | {m['scale_median']:.3f} | {collapse} |")
    atomic_write_bytes(out / "table.md", ("\n".join(lines) + "\n").encode())


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, required=True, help="results folder (results.json, table.md)")
    parser.add_argument("--work-dir", type=Path, default=Path("runs/stereo_study"), help="rendered data and runs")
    parser.add_argument("--steps", type=int, default=150, help="training steps per model (default: the demo's 150)")
    parser.add_argument("--baseline-mm", type=float, default=SCARED_BASELINE_MM)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=None)
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    args.out.mkdir(parents=True, exist_ok=True)
    results_file = args.out / "results.json"
    results = json.loads(results_file.read_text()) if results_file.is_file() else {}
    root = render(args.work_dir / "data", args.baseline_mm)
    results["_settings"] = {
        "demo_settings": DEMO_SETTINGS, "demo_data": DEMO_DATA, "steps": args.steps,
        "baseline_mm": args.baseline_mm, "seed": args.seed,
        "command": "python bench/stereo_metric_depth.py --out " + args.out.as_posix(),
    }  # fmt: skip

    def save() -> None:
        atomic_write_bytes(results_file, (json.dumps(results, indent=2) + "\n").encode())
        write_table(args.out, results)

    in_baselines = {"min_depth": args.baseline_mm, "max_depth": 1000 * args.baseline_mm}
    units = {**in_baselines, "pose_output_scale": 0.01 * args.baseline_mm / 0.1}
    runs = {
        **MODELS,
        **{label + BASELINE_RANGE: {**model, **in_baselines} for label, model in MODELS.items()},
        # S has no pose network: its run with the pose scale in baselines would repeat the one above
        **{label + BASELINE_UNITS: {**model, **units} for label, model in MODELS.items() if label != "S"},
    }
    for label, stereo in runs.items():
        suffix = next((x for x in (BASELINE_RANGE, BASELINE_UNITS) if label.endswith(x)), "")
        untrained = "untrained network" + suffix
        if f"{label} trained" in results and untrained in results:
            print(f"{label}: done, skipped")
            continue
        torch.manual_seed(args.seed)
        recipe = create_recipe("monodepth2", overrides={**DEMO_SETTINGS, **stereo})
        train_data = create_dataset("scared", root=root, split="train", config=recipe.config)
        test_data = create_dataset("scared", root=root, split="test", config=recipe.config)
        loader = torch.utils.data.DataLoader(test_data, batch_size=8, shuffle=False, num_workers=0)
        if "flat baseline" not in results:
            constant = validation_median_depth(root, recipe.config)
            results["flat baseline"] = {
                "none": score(FlatPredictions(constant), loader, "none"),
                "median": score(FlatPredictions(constant), loader, "median"),
                "constant_mm": constant,
            }
            save()
        if untrained not in results:  # the network before training, at this run's depth range
            results[untrained] = {s: score(recipe, loader, s) for s in ("none", "median")}
            save()
        if f"{label} trained" in results:
            continue
        start = time.perf_counter()
        trainer = TrainerConfig(
            run_dir=str(args.work_dir / "runs" / label),
            max_steps=args.steps,
            num_workers=0,
            seed=args.seed,
            checkpoint_every=0,
            progress=True,
            log_every=25,
        )
        outcome = train(recipe, train_data, trainer)
        if outcome.interrupted:
            print(f"{label}: interrupted at step {outcome.global_step}; rerun to redo it", file=sys.stderr)
            return 1
        row = {s: score(recipe, loader, s) for s in ("none", "median")}
        row["minutes"] = (time.perf_counter() - start) / 60
        row["steps"] = outcome.global_step
        events = list(outcome.collapse_events)  # the engine's collapse detector (flat, or at a depth bound)
        row["collapse"] = f"{events[0].kind} from step {events[0].step}" if events else "none"
        results[f"{label} trained"] = row
        save()
        print(f"{label}: abs_rel {row['none']['abs_rel']:.4f} unscaled, {row['median']['abs_rel']:.4f} median-scaled")
    print((args.out / "table.md").read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
