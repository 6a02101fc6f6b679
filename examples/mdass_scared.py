"""Train and evaluate M-DASS: on a SCARED folder when given one, else on the built-in synthetic lumen.

    python examples/mdass_scared.py                       # synthetic default, a few minutes on a CPU
    python examples/mdass_scared.py --data-root SCARED    # published settings on a SCARED folder

The synthetic default renders held-out test sequences from their own seeds, prints the Table 1
metrics of the untrained network, trains for `--steps` steps at a small size, prints the metrics
again, and saves pictures (input | prediction | ground truth) in the run folder. `--baselines` trains
Monodepth2 and AF-SfMLearner with the same budget and prints them beside it.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import cv2
import numpy as np
import torch

from selfsup_depth._atomic import atomic_write_bytes
from selfsup_depth.data import create_dataset
from selfsup_depth.engine import TrainerConfig, evaluate_depth, train
from selfsup_depth.metrics import DEPTH_METRIC_NAMES
from selfsup_depth.recipes import create_recipe, resolve_config

DEMO_SETTINGS = {"height": 96, "width": 128, "batch_size": 4, "learning_rate": 2e-4, "scheduler_step_size": 1000}


def parse_args() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data-root", type=Path, help="SCARED folder in the AF layout (default: synthetic data)")
    parser.add_argument("--run-dir", type=Path, default=Path("runs/mdass_demo"))
    parser.add_argument("--steps", type=int, default=100, help="training steps on the synthetic default")
    parser.add_argument("--preset", default="6", help="Table 2 ablation ID (6 = full M-DASS)")
    parser.add_argument("--baselines", action="store_true", help="also train Monodepth2 and AF-SfMLearner")
    parser.add_argument("--seed", type=int, default=0)
    return parser.parse_args()


def loader(dataset, batch_size: int):
    return torch.utils.data.DataLoader(dataset, batch_size=batch_size, shuffle=False, num_workers=0)


def row(name: str, metrics: dict) -> str:
    values = " | ".join(f"{metrics[k]:.4f}" for k in DEPTH_METRIC_NAMES)
    return f"| {name} | {values} | {metrics['num_frames']} |"


def write_png_atomic(path: Path, image_bgr: np.ndarray) -> None:
    """Encode a PNG and write it atomically, so an interrupted run leaves no half-written file."""
    ok, encoded = cv2.imencode(".png", image_bgr)
    if not ok:
        raise OSError(f"could not encode {path}")
    atomic_write_bytes(path, encoded.tobytes())


def save_pictures(recipe, dataset, out_dir: Path, count: int = 4) -> Path:
    """Input | prediction | ground truth, depth colour-mapped with one range per frame (median-scaled)."""
    rows = []
    recipe.eval()
    for index in np.linspace(0, len(dataset) - 1, count).astype(int):
        sample = dataset[int(index)]
        image, gt = sample["color"][0][0], sample["depth_gt"][0]
        pred = recipe.predict_depth(image[None])[0, 0]
        valid = gt > 0
        pred = pred * (gt[valid].median() / pred[valid].median())
        low, high = float(gt[valid].min()), float(gt[valid].max())

        def colour(depth: torch.Tensor, low: float = low, high: float = high) -> np.ndarray:
            scaled = ((depth - low) / max(high - low, 1e-6)).clamp(0, 1).numpy()
            return cv2.applyColorMap((255 * (1 - scaled)).astype(np.uint8), cv2.COLORMAP_MAGMA)

        rgb = (image.permute(1, 2, 0).numpy()[..., ::-1] * 255).astype(np.uint8)
        rows.append(np.concatenate([rgb, colour(pred), colour(gt)], axis=1))
    path = out_dir / "predictions.png"
    write_png_atomic(path, np.concatenate(rows, axis=0))
    return path


def run(name: str, preset: str | None, settings: dict, args, train_data, test_data) -> tuple[dict, dict]:
    torch.manual_seed(args.seed)
    recipe = create_recipe(name, preset=preset, overrides=settings)
    before = evaluate_depth(recipe, loader(test_data, 4))
    run_dir = args.run_dir / (name if preset is None else f"{name}-{preset}")
    trainer = TrainerConfig(
        run_dir=str(run_dir), max_steps=None if args.data_root else args.steps, num_workers=0,
        seed=args.seed, checkpoint_every=0, progress=True, log_every=20,
    )
    train(recipe, train_data, trainer)
    after = evaluate_depth(recipe, loader(test_data, 4))
    print(f"saved {save_pictures(recipe, test_data, run_dir)}")
    return before, after


def main() -> None:
    args = parse_args()
    args.run_dir.mkdir(parents=True, exist_ok=True)
    if args.data_root is None:
        settings, data, root = dict(DEMO_SETTINGS), "synthetic", None
        print(f"synthetic lumen at {settings['height']}x{settings['width']}, {args.steps} steps of batch "
              f"{settings['batch_size']} (held-out test sequences use their own seeds)")
    else:
        settings, data, root = {}, "scared", args.data_root
        print(f"SCARED at {args.data_root} with the published settings")
    config = resolve_config("mdass", preset=args.preset, overrides=settings)
    train_data = create_dataset(data, root=root, split="train", config=config)
    test_data = create_dataset(data, root=root, split="test", config=config)

    runs = [("mdass", args.preset)]
    if args.baselines:
        runs += [("af_sfmlearner", None), ("monodepth2", None)]
    results = {}
    for name, preset in runs:
        before, after = run(name, preset, settings, args, train_data, test_data)
        results[name] = {"untrained": before, "trained": after}

    header = "| model | " + " | ".join(DEPTH_METRIC_NAMES) + " | frames |"
    print("\nTable 1 metrics on held-out frames (median scaling, cap 150 mm):\n")
    print(header)
    print("| --- " * (len(DEPTH_METRIC_NAMES) + 2) + "|")
    print(row("M-DASS untrained", results["mdass"]["untrained"]))
    for name, result in results.items():
        print(row(f"{name} trained", result["trained"]))
    summary = args.run_dir / "results.json"
    summary.write_text(json.dumps(results, indent=2))
    print(f"\nwrote {summary}")


if __name__ == "__main__":
    main()
