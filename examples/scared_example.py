"""What the three SCARED examples share: data, training, the before/after table and the pictures.

`mdass_scared.py`, `monodepth2_scared.py` and `af_sfmlearner_scared.py` call :func:`main` with
their recipe. Without `--data-root`, a small synthetic dataset in the SCARED AF layout is rendered
once into a cache folder (``$XDG_CACHE_HOME/selfsup_depth``, else ``~/.cache/selfsup_depth``) and
read back with the SCARED loader, exactly as a real SCARED folder would be: the last three of its
eight sequences are the held-out test set, the one before them validation, the first four train.
With `--data-root` the recipe's published settings are used unchanged.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import torch

from selfsup_depth import __version__
from selfsup_depth.atomic import atomic_write_bytes, atomic_write_png
from selfsup_depth.config import coerce_value, config_fields, parse_overrides, parse_size
from selfsup_depth.data import create_dataset
from selfsup_depth.data.synthetic import LumenConfig, write_scared
from selfsup_depth.engine import TrainerConfig, train
from selfsup_depth.evaluation import FlatPredictions, evaluate_depth, resize_depth
from selfsup_depth.metrics import DEPTH_METRIC_NAMES
from selfsup_depth.recipes import RECIPES, create_recipe

# The synthetic default: small enough that M-DASS trains in a few minutes on 2 CPU cores. Each
# recipe keeps its published losses and weights; the demo changes the optimisation budget (lr 2e-4,
# and the flow network's 1e-4, decayed 10x after 3 epochs: 66 steps with this data and batch) and
# the pose output scale (0.01, Monodepth2's, for all three: the synthetic camera moves about 1 mm
# per frame through a 12-18 mm lumen, a larger translation-to-depth ratio than AF-SfMLearner's
# 0.001 starts from). See docs/benchmarks.md. It also trains from random initialisation on purpose
# (encoder_weights="none", and vgg_weights="none" for M-DASS), so it needs no ImageNet files; with
# --data-root the published ImageNet initialisation is used (the files must be in torch's cache).
DEMO_SETTINGS = {
    "height": 64, "width": 96, "batch_size": 4, "learning_rate": 2e-4, "scheduler_step_size": 3,
    "pose_output_scale": 0.01, "encoder_weights": "none",
}  # fmt: skip
# train 4, val 1, test 3; the camera moves 0.75-1.5 mm per frame (half the renderer's default speed)
DEMO_DATA = {"sequences": 8, "frames": 24, "seed": 0, "test_sequences": 3, "speed_mm": (0.75, 1.5)}
NAMES = {"mdass": "M-DASS", "af_sfmlearner": "AF-SfMLearner", "monodepth2": "Monodepth2"}


def parse_args(recipe: str, default_steps: int, argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=f"Train and evaluate {NAMES[recipe]} on SCARED or synthetic data.")
    parser.add_argument("--data-root", type=Path, help="SCARED folder in the AF layout (default: synthetic data)")
    parser.add_argument("--run-dir", type=Path, default=Path(f"runs/{recipe}_demo"))
    parser.add_argument("--steps", type=int, default=default_steps, help="training steps on the synthetic default")
    parser.add_argument("--size", default=None, help="HEIGHTxWIDTH on the synthetic default (default 64x96)")
    parser.add_argument("--cache-dir", type=Path, help="where the synthetic SCARED layout is rendered")
    parser.add_argument(
        "--sequences",
        type=int,
        default=DEMO_DATA["sequences"],
        help="synthetic sequences (the last 3, or fewer, are the test set, the one before validation)",
    )
    parser.add_argument("--frames", type=int, default=DEMO_DATA["frames"], help="frames per synthetic sequence")
    parser.add_argument(
        "--batch-size", type=int, default=DEMO_SETTINGS["batch_size"], help="batch size on the synthetic default"
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=None, help="CPU threads (default: torch's choice)")
    parser.add_argument(
        "--pose-reading",
        choices=("as_stored", "inverted", "auto"),
        default="auto",
        help="how SCARED's camera-pose is read where poses are loaded (default: auto, from each "
        "keyframe folder's scene points; these examples evaluate depth only)",
    )
    parser.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="a setting of this script's recipe (repeatable; not of --baselines), e.g. --set da_normalise=mean",
    )
    if recipe == "mdass":
        parser.add_argument("--preset", default="6", help="Table 2 ablation ID (6 = full M-DASS)")
        parser.add_argument("--baselines", action="store_true", help="also train Monodepth2 and AF-SfMLearner")
    args = parser.parse_args(argv)
    for flag, value, low in (
        ("--steps", args.steps, 1),
        ("--sequences", args.sequences, 3),
        ("--frames", args.frames, 3),
        ("--batch-size", args.batch_size, 1),
    ):
        if value < low:
            parser.error(f"{flag}: expected an integer >= {low}, got {value}")
    if args.size is not None:
        try:
            args.size = parse_size(args.size)
        except ValueError as error:
            parser.error(f"--{error}")
    fields = config_fields(RECIPES[recipe].config_class)
    try:
        overrides = parse_overrides(args.overrides)
        for key in overrides:
            if key not in fields:
                raise ValueError(f"--set {key}: not a setting of {recipe} (see docs/recipes/fidelity.md)")
        args.overrides = {key: coerce_value(value, fields[key], f"--set {key}") for key, value in overrides.items()}
    except ValueError as error:
        parser.error(str(error))
    return args


def cache_root(args: argparse.Namespace) -> Path:
    if args.cache_dir is not None:
        return args.cache_dir
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "selfsup_depth"


def synthetic_scared(args: argparse.Namespace, size: tuple[int, int]) -> Path:
    """The synthetic SCARED-layout folder for `size`, rendered on first use (atomically)."""
    n, m, seed = args.sequences, args.frames, DEMO_DATA["seed"]
    n_test = max(1, min(DEMO_DATA["test_sequences"], n - 2))
    config = LumenConfig(speed_mm=DEMO_DATA["speed_mm"])
    # The renderer's settings and the library version are part of the name: a change renders anew.
    tag = hashlib.sha1(f"{config!r} {__version__}".encode()).hexdigest()[:8]
    root = cache_root(args) / f"synthetic_scared_{size[0]}x{size[1]}_{n}x{m}_test{n_test}_seed{seed}_{tag}"
    if not (root / "splits" / "test_files.txt").is_file():
        print(f"rendering {n} synthetic sequences of {m} frames into {root}")
        root.parent.mkdir(parents=True, exist_ok=True)
        write_scared(root, n, m, size, seed=seed, config=config, overwrite=root.exists(),
                     test_sequences=n_test, workers=min(2, os.cpu_count() or 1))  # fmt: skip
    return root


def colour(depth: torch.Tensor, low: float, high: float) -> np.ndarray:
    scaled = ((depth - low) / max(high - low, 1e-6)).clamp(0, 1).numpy()
    return cv2.applyColorMap((255 * (1 - scaled)).astype(np.uint8), cv2.COLORMAP_MAGMA)


def save_pictures(recipes: dict[str, torch.nn.Module], dataset, path: Path, count: int = 4) -> Path:
    """Rows of input | one median-scaled prediction per recipe | ground truth, one colour range per row."""
    rows = []
    for index in np.linspace(0, len(dataset) - 1, count).astype(int):
        sample = dataset[int(index)]
        image, gt = sample["color"][0][0], sample["depth_gt"][0]
        valid = gt > 0
        low, high = float(gt[valid].min()), float(gt[valid].max())
        tiles = [(image.permute(1, 2, 0).numpy()[..., ::-1] * 255).astype(np.uint8)]
        for recipe in recipes.values():
            recipe.eval()
            pred = resize_depth(recipe.predict_depth(image[None]), tuple(gt.shape))[0, 0]  # the protocol's resize
            tiles.append(colour(pred * (gt[valid].median() / pred[valid].median()), low, high))
        tiles.append(colour(gt, low, high))
        tiles = [cv2.resize(t, (gt.shape[1], gt.shape[0])) for t in tiles]
        rows.append(np.concatenate(tiles, axis=1))
    atomic_write_png(path, np.concatenate(rows, axis=0))
    return path


def table(results: dict[str, dict]) -> str:
    lines = ["| model | " + " | ".join(DEPTH_METRIC_NAMES) + " | frames |"]
    lines.append("| --- " * (len(DEPTH_METRIC_NAMES) + 2) + "|")
    for label, metrics in results.items():
        values = " | ".join(f"{metrics[k]:.4f}" for k in DEPTH_METRIC_NAMES)
        lines.append(f"| {label} | {values} | {metrics['num_frames']} |")
    return "\n".join(lines)


def main(recipe_name: str, default_steps: int, argv: list[str] | None = None) -> dict[str, dict]:
    args = parse_args(recipe_name, default_steps, argv)
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    preset = getattr(args, "preset", None)
    runs = [(recipe_name, preset)]
    if getattr(args, "baselines", False):
        runs += [("af_sfmlearner", None), ("monodepth2", None)]
    if args.data_root is None:
        settings = {**DEMO_SETTINGS, "batch_size": args.batch_size}
        if args.size is not None:
            settings["height"], settings["width"] = args.size
        root, max_steps = synthetic_scared(args, (settings["height"], settings["width"])), args.steps
        print(
            f"synthetic lumen at {settings['height']}x{settings['width']}: {args.steps} steps of batch "
            f"{settings['batch_size']}; the last sequences are held out for testing"
        )
        print(
            "networks start from random weights (encoder_weights=none, vgg_weights=none), not the published "
            "ImageNet initialisation: the demo needs no weight files"
        )
    else:
        settings, root, max_steps = {}, args.data_root, None
        print(f"SCARED at {root} with the published settings (ImageNet-initialised encoders, read from torch's cache)")

    args.run_dir.mkdir(parents=True, exist_ok=True)
    results: dict[str, dict] = {}
    trained: dict[str, torch.nn.Module] = {}
    datasets: dict[tuple, tuple] = {}  # the recipes share one size, so the data is built once
    for name, run_preset in runs:
        torch.manual_seed(args.seed)
        from_scratch = {"vgg_weights": "none"} if args.data_root is None and name == "mdass" else {}
        own = args.overrides if name == recipe_name else {}
        recipe = create_recipe(name, preset=run_preset, overrides={**settings, **from_scratch, **own})
        cfg = recipe.config
        key = (cfg.height, cfg.width, tuple(cfg.scales))
        if key not in datasets:
            options = {"pose_reading": args.pose_reading}
            datasets[key] = tuple(
                create_dataset("scared", root=root, split=sp, config=cfg, options=options) for sp in ("train", "test")
            )
        train_data, test_data = datasets[key]
        test_loader = torch.utils.data.DataLoader(test_data, batch_size=8, shuffle=False, num_workers=0)
        label = NAMES[name] if run_preset is None or name != "mdass" else f"M-DASS (preset {run_preset})"
        if not results:  # the trivial baseline (a constant depth map) and the untrained network
            results["flat baseline (constant depth)"] = evaluate_depth(FlatPredictions(), test_loader)
            results[f"{label} untrained"] = evaluate_depth(recipe, test_loader)
        start = time.perf_counter()
        trainer = TrainerConfig(
            run_dir=str(args.run_dir / name),
            max_steps=max_steps,
            num_workers=0,
            seed=args.seed,
            checkpoint_every=0,
            progress=True,
            log_every=10,
        )
        outcome = train(recipe, train_data, trainer)
        if outcome.interrupted:  # SIGTERM or Ctrl-C: the engine saved a checkpoint; stop here
            sys.exit(
                f"{label}: interrupted by {outcome.stop_reason} at step {outcome.global_step}; "
                f"checkpoint {outcome.checkpoint}"
            )
        minutes = (time.perf_counter() - start) / 60
        results[f"{label} trained"] = evaluate_depth(recipe, test_loader)
        print(f"{label}: trained in {minutes:.1f} min, held-out abs_rel {results[f'{label} trained']['abs_rel']:.4f}")
        trained[label] = recipe

    print("\nTable 1 metrics on held-out frames (median scaling, cap 150 mm):\n")
    print(table(results))
    picture = save_pictures(trained, test_data, args.run_dir / "predictions.png")
    print(f"\nsaved {picture} (input | " + " | ".join(trained) + " | ground truth)")
    summary = args.run_dir / "results.json"
    atomic_write_bytes(summary, json.dumps(results, indent=2).encode())
    print(f"wrote {summary}")
    return results


if __name__ == "__main__":
    sys.exit("run mdass_scared.py, monodepth2_scared.py or af_sfmlearner_scared.py")
