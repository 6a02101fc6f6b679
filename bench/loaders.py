"""Benchmark: `SCAREDDataset` throughput at 256x320 against a plain `cv2.imread` loop of the same files.

A SCARED AF-layout folder of full-size frames (1280x1024 PNG by default) is written to a temporary
folder, then three contenders read the same target + neighbour frames (frame ids 0, -1, 1):

- ours: `SCAREDDataset` in a `DataLoader` with 2 workers (decode, resize, 4-level pyramid, K per
  scale, collate), batch 12;
- peer, loop: `cv2.imread` of the same three files per sample, one process, nothing else;
- peer, 2 workers: the same `cv2.imread` calls in a `Dataset` under the same `DataLoader` settings,
  plus the resize to 320x256 (the floor of what any loader must do).

Samples per second, the median of `--repeats` epochs after one warm-up epoch (workers persist), and
the ratios. Decoding dominates, so numbers scale with cores; run it on an otherwise idle machine.

    python bench/loaders.py                    # 1280x1024 PNG, 38 frames
    python bench/loaders.py --ext .jpg --frames 120
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset

from selfsup_depth.data.scared import SCAREDDataset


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


class ImreadPeer(Dataset):
    """cv2.imread + resize of the same three frames; returns uint8 tensors."""

    def __init__(self, paths: list[list[str]], height: int, width: int) -> None:
        self.paths, self.height, self.width = paths, height, width

    def __len__(self) -> int:
        return len(self.paths)

    def __getitem__(self, index: int) -> list[torch.Tensor]:
        return [torch.from_numpy(cv2.resize(cv2.imread(p), (self.width, self.height), interpolation=cv2.INTER_AREA))
                for p in self.paths[index]]


def epochs_per_second(run, samples: int, repeats: int) -> float:
    run()  # warm-up: worker start, page cache
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        run()
        times.append(time.perf_counter() - start)
    return samples / statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=38, help="frames written (samples = frames - 2)")
    parser.add_argument("--ext", default=".png", choices=(".png", ".jpg"))
    parser.add_argument("--stored", default="1024x1280", help="stored frame size HxW")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--batch", type=int, default=12)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    stored_h, stored_w = (int(v) for v in args.stored.split("x"))
    cv2.setNumThreads(1)  # each worker decodes one image at a time, as in training
    print(f"cpu: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, torch {torch.__version__}, "
          f"cv2 {cv2.__version__}")
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        write_fixture(root, args.frames, stored_h, stored_w, args.ext)
        data = SCAREDDataset(root, None, img_ext=args.ext, height=256, width=320)
        paths = [[str(data.image_path(line, offset)) for offset in data.frame_ids] for line in data.lines]
        loader_args = {"batch_size": args.batch, "num_workers": args.workers, "persistent_workers": args.workers > 0}
        ours_loader = DataLoader(data, **loader_args)
        peer_loader = DataLoader(ImreadPeer(paths, 256, 320), **loader_args)

        def run_ours() -> None:
            for _ in ours_loader:
                pass

        def run_peer_loop() -> None:
            for sample in paths:
                for path in sample:
                    cv2.imread(path)

        def run_peer_loader() -> None:
            for _ in peer_loader:
                pass

        n = len(data)
        ours = epochs_per_second(run_ours, n, args.repeats)
        loop = epochs_per_second(run_peer_loop, n, args.repeats)
        floor = epochs_per_second(run_peer_loader, n, args.repeats)
    print(f"{n} samples of 3 frames, stored {stored_h}x{stored_w} {args.ext}, output 256x320, 4 scales, "
          f"batch {args.batch}, {args.workers} workers")
    print()
    print("| contender | samples/s | ours / contender |")
    print("| --- | --- | --- |")
    print(f"| ours: SCAREDDataset + DataLoader ({args.workers} workers) | {ours:.1f} | 1.00 |")
    print(f"| peer: cv2.imread loop, 1 process | {loop:.1f} | {ours / loop:.2f} |")
    print(f"| peer: cv2.imread + resize, DataLoader ({args.workers} workers) | {floor:.1f} | {ours / floor:.2f} |")


if __name__ == "__main__":
    main()
