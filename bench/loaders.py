"""Benchmark: training-loader throughput at 256x320 from 1280x1024 PNGs, uncached, cached, and the memmap floor.

A SCARED AF-layout folder of full-size frames (1280x1024 PNG by default, smooth and lightly textured so
they compress like endoscopy) is written to a temporary folder. Every contender delivers the same
samples (frame ids 0, -1, 1) through a `DataLoader` with the same settings (batch 12, 2 workers,
persistent):

- today's loader: `SCAREDDataset` with ``output="pyramid"``, decoding the PNGs (decode, resize,
  4-level float pyramid, K per scale, collate of ``color`` and ``color_aug``);
- uncached uint8: the same decoding, but uint8 frames out (``output="uint8"``, the published
  augmentation drawn);
- cached loader: ``output="uint8"`` with the augmentation draws, frames read from the frame cache
  (`selfsup_depth.data.cache`, built first and timed);
- floor: a `Dataset` that only copies the three frames' rows out of the uint8 memory map.

Also printed: a plain one-process loop over the memory map, and `prepare_batch` (pyramids + flip +
jitter of a batch) on this machine's CPU, which a GPU does in a small fraction of that time.

Samples per second are the median of `--repeats` timed rounds after one warm-up round; a round is
as many epochs as make about `--round-seconds` seconds. The fixture's epoch is only 3 batches, so
the cached loader and the floor cycle through it for `--fast-epoch` batches (default 40) per epoch:
otherwise each round would mostly time the start of an epoch (workers handed new indices, the first
batch's latency), which a training epoch of thousands of samples pays once. The decoding contenders
cycle for a whole number of batches per worker (4 with 2 workers), so that no worker waits idle
at an epoch's end. Decoding dominates the uncached contenders,
so their numbers scale with free cores: say what else ran on the machine.

    python bench/loaders.py                      # 1280x1024 PNG, 38 frames
    python bench/loaders.py --frames 60 --workers 4
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset, default_collate

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _machine import cpu_model

from selfsup_depth.data.cache import FrameCache, build_frame_cache
from selfsup_depth.data.scared import SCAREDDataset
from selfsup_depth.engine.batch import prepare_batch


def write_fixture(root: Path, frames: int, height: int, width: int, ext: str) -> None:
    """Smooth, lightly textured frames (compress like real endoscopy, unlike noise)."""
    folder = root / "dataset1" / "keyframe1" / "image_02" / "data"
    folder.mkdir(parents=True)
    rng = np.random.default_rng(0)
    yy, xx = np.mgrid[0:height, 0:width].astype(np.float32)
    for frame in range(1, frames + 1):
        base = 120 + 60 * np.sin(xx / 97.0 + frame / 5.0) * np.cos(yy / 71.0)
        texture = rng.normal(0, 6, (height, width)).astype(np.float32)
        image = np.stack([base + texture, 0.6 * base + texture, 0.5 * base], axis=2).clip(0, 255).astype(np.uint8)
        cv2.imwrite(str(folder / f"{frame:010d}{ext}"), image)


class MemmapFloor(Dataset):
    """The three frames of each sample copied out of the cache's memory map, nothing else."""

    def __init__(self, cache: FrameCache, rows: list[list[int]]) -> None:
        self.cache, self.rows = cache, rows

    def __len__(self) -> int:
        return len(self.rows)

    def __getitem__(self, index: int) -> list[torch.Tensor]:
        frames = self.cache.array()
        return [torch.from_numpy(np.array(frames[row])) for row in self.rows[index]]


def samples_per_second(runs: dict, samples: dict, repeats: int, round_seconds: float) -> dict[str, float]:
    """Median throughput of `repeats` rounds of each `runs[name]` (one epoch of `samples[name]`), after a
    warm-up round each; the contenders take turns, so that a change in the machine's load hits all of them."""
    epochs = {}
    for name, run in runs.items():
        start = time.perf_counter()
        run()  # warm-up: worker start, page cache; sizes the round
        epochs[name] = max(1, round(round_seconds / max(time.perf_counter() - start, 1e-6)))
    times: dict[str, list[float]] = {name: [] for name in runs}
    for _ in range(repeats):
        for name, run in runs.items():
            start = time.perf_counter()
            for _ in range(epochs[name]):
                run()
            times[name].append((time.perf_counter() - start) / epochs[name])
    return {name: samples[name] / statistics.median(values) for name, values in times.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=38, help="frames written (samples = frames - 2)")
    parser.add_argument("--ext", default=".png", choices=(".png", ".jpg"))
    parser.add_argument("--stored", default="1024x1280", help="stored frame size HxW")
    parser.add_argument("--size", default="256x320", help="training size HxW")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--batch", type=int, default=12)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--round-seconds", type=float, default=2.0)
    parser.add_argument(
        "--fast-epoch",
        type=int,
        default=40,
        help="batches per epoch of the cached loader and the floor (cycling through the fixture)",
    )
    args = parser.parse_args()
    stored_h, stored_w = (int(v) for v in args.stored.split("x"))
    height, width = (int(v) for v in args.size.split("x"))
    cv2.setNumThreads(1)  # each worker decodes one image at a time, as in training
    torch.set_num_threads(1)
    print(
        f"cpu: {cpu_model()}, {torch.get_num_threads()} torch thread(s) here, torch {torch.__version__}, "
        f"cv2 {cv2.__version__}"
    )
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "scared"
        write_fixture(root, args.frames, stored_h, stored_w, args.ext)
        common = {"img_ext": args.ext, "height": height, "width": width, "num_scales": 4}
        today = SCAREDDataset(root, None, **common)
        uint8 = SCAREDDataset(root, None, output="uint8", augment=True, **common)
        start = time.perf_counter()
        cache_dir = build_frame_cache(today, Path(tmp) / "cache", workers=args.workers)
        build_seconds = time.perf_counter() - start
        cached = SCAREDDataset(root, None, output="uint8", augment=True, cache_dir=cache_dir, **common)
        cache = FrameCache(cache_dir)
        rows = [
            [cache.rows[today.frame_relpath(today.image_path(line, f))] for f in today.frame_ids]
            for line in today.lines
        ]
        loader_args = {"batch_size": args.batch, "num_workers": args.workers, "persistent_workers": args.workers > 0}
        contenders = {
            "today's loader: PNG decode, float pyramids": today,
            "uncached uint8: PNG decode, uint8 frames": uint8,
            "cached loader: frame cache, uint8 frames": cached,
            "floor: memmap rows only": MemmapFloor(cache, rows),
        }
        n = len(today)
        # epochs that cycle through the fixture (see the module docstring)
        fast = ("cached loader: frame cache, uint8 frames", "floor: memmap rows only")
        cycled = [i % n for i in range(args.fast_epoch * args.batch)]
        workers = max(1, args.workers)
        slow = [i % n for i in range(workers * math.ceil(n / args.batch / workers) * args.batch)]
        loaders = {
            name: DataLoader(dataset, sampler=cycled if name in fast else slow, **loader_args)
            for name, dataset in contenders.items()
        }
        runs = {name: (lambda loader=loader: [None for _ in loader]) for name, loader in loaders.items()}

        def memmap_loop() -> None:
            frames = cache.array()
            for sample_rows in rows:
                for row in sample_rows:
                    np.array(frames[row])

        batch = default_collate([cached[i % n] for i in range(args.batch)])
        runs["loop"] = memmap_loop
        runs["prepare"] = lambda: prepare_batch(batch, "cpu", augment=True)
        samples = {
            **dict.fromkeys(runs, len(slow)),
            **dict.fromkeys(fast, len(cycled)),
            "loop": n,
            "prepare": args.batch,
        }
        results = samples_per_second(runs, samples, args.repeats, args.round_seconds)
        loop, prepare = results.pop("loop"), results.pop("prepare")
        del loaders, runs
    print(
        f"{n} samples of 3 frames, stored {stored_h}x{stored_w} {args.ext}, output {height}x{width}, 4 scales, "
        f"batch {args.batch}, {args.workers} workers; cache of {args.frames} frames built in {build_seconds:.1f} s"
    )
    print()
    base, floor = results["today's loader: PNG decode, float pyramids"], results["floor: memmap rows only"]
    print("| contender | samples/s | / today's | / floor |")
    print("| --- | --- | --- | --- |")
    for name, value in results.items():
        print(f"| {name} ({args.workers} workers) | {value:.1f} | {value / base:.2f} | {value / floor:.2f} |")
    print(f"| memmap rows, plain loop, 1 process | {loop:.1f} | {loop / base:.2f} | {loop / floor:.2f} |")
    print(f"| prepare_batch on this CPU, 1 thread (pyramids, flip, jitter) | {prepare:.1f} | | |")


if __name__ == "__main__":
    main()
