"""The frame cache: cached samples equal uncached ones, stale caches are refused, failed builds leave nothing."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from torch.utils.data import default_collate

from selfsup_depth.cli import main
from selfsup_depth.data import SCAREDDataset, SfMClipDataset, create_dataset
from selfsup_depth.data import cache as cache_module
from selfsup_depth.data.cache import FrameCache, StaleCacheError, build_frame_cache
from selfsup_depth.data.synthetic import write_scared
from selfsup_depth.engine.batch import prepare_batch

STORED = (96, 120)  # stored frame size of the hand-written SCARED folder
SIZE = {"height": 32, "width": 40, "scales": (0, 1, 2)}


def write_scared_folder(root: Path, frames: int = 5, seed: int = 0) -> Path:
    """Two keyframes of noise frames in the AF layout, with scene-point TIFFs, poses and split files."""
    rng = np.random.default_rng(seed)
    height, width = STORED
    for keyframe in (1, 2):
        data = root / f"dataset1/keyframe{keyframe}/image_02/data"
        (data / "groundtruth").mkdir(parents=True)
        (data / "frame_data").mkdir()
        for index in range(1, frames + 1):
            assert cv2.imwrite(str(data / f"{index:010d}.png"), rng.integers(0, 256, (height, width, 3), np.uint8))
            xyz = np.zeros((2 * height, width, 3), np.float32)
            xyz[:height, :, 2] = rng.uniform(20, 80, (height, width))
            assert cv2.imwrite(str(data / "groundtruth" / f"scene_points{index - 1:06d}.tiff"), xyz[..., ::-1].copy())
            pose = np.eye(4)
            pose[:3, 3] = rng.normal(size=3)
            (data / "frame_data" / f"frame_data{index - 1:06d}.json").write_text(
                json.dumps({"camera-pose": pose.tolist()})
            )
    (root / "splits").mkdir()
    lines = {
        "train": [f"dataset1/keyframe1 {i} l" for i in range(2, frames)],
        "val": ["dataset1/keyframe2 2 l"],
        "test": [f"dataset1/keyframe2 {i} l" for i in range(3, frames)],
    }
    for split, split_lines in lines.items():
        (root / "splits" / f"{split}_files.txt").write_text("\n".join(split_lines) + "\n")
    return root


@pytest.fixture
def scared(tmp_path):
    return write_scared_folder(tmp_path / "scared")


def assert_samples_equal(cached: dict, uncached: dict) -> None:
    assert set(cached) == set(uncached)
    for key, value in uncached.items():
        if isinstance(value, torch.Tensor):
            assert torch.equal(cached[key], value), key
        elif isinstance(value, dict):
            assert_samples_equal(cached[key], value)
        else:
            assert cached[key] == value, key


def test_cached_and_uncached_samples_are_equal(scared, tmp_path):
    out = build_frame_cache(
        [create_dataset("scared", root=scared, split=split, config=SIZE) for split in ("train", "val", "test")],
        tmp_path / "cache",
    )
    for split in ("train", "val", "test"):
        for output in ("uint8", "pyramid"):
            plain = create_dataset("scared", root=scared, split=split, config=SIZE, output=output, augment=False)
            cached = create_dataset(
                "scared", root=scared, split=split, config=SIZE, output=output, augment=False, cache_dir=out
            )
            assert cached.frame_cache is not None and plain.frame_cache is None
            for index in range(len(plain)):
                a, b = cached[index], plain[index]
                assert_samples_equal(a, b)  # frames, K, depth_gt (val/test) and paths exactly
                if output == "uint8":  # and the float pyramids the engine builds from them, to 1/255 and below
                    prepared = [prepare_batch(default_collate([s]), "cpu") for s in (a, b)]
                    for s in range(3):
                        diff = prepared[0]["color"][0][s] - prepared[1]["color"][0][s]
                        assert float(diff.abs().max()) <= 1 / 255
    # ground truth for evaluation still comes from the original files at full resolution
    test = create_dataset("scared", root=scared, split="test", config=SIZE, cache_dir=out)
    assert test[0]["depth_gt"].shape == (1, *STORED)


def test_a_changed_source_another_size_or_version_is_refused(scared, tmp_path):
    train = create_dataset("scared", root=scared, split="train", config=SIZE)
    out = build_frame_cache(train, tmp_path / "cache", data="scared")
    with pytest.raises(StaleCacheError, match=r"holds 32x40 frames, the dataset is 64x80"):
        create_dataset("scared", root=scared, split="train", config={**SIZE, "height": 64, "width": 80}, cache_dir=out)
    with pytest.raises(StaleCacheError, match="lacks 3 of the dataset's 3 frames"):
        create_dataset("scared", root=scared, split="val", config=SIZE, cache_dir=out)
    changed = scared / "dataset1/keyframe1/image_02/data/0000000003.png"
    assert cv2.imwrite(str(changed), np.zeros((*STORED, 3), np.uint8))
    os.utime(changed, ns=(1, 1))
    with pytest.raises(
        StaleCacheError,
        match=r"stale: 1 source frame\(s\) changed.*0000000003\.png.*rebuild it: "
        r"selfsup-depth cache --data scared --data-root .* --size 32x40",
    ):
        create_dataset("scared", root=scared, split="train", config=SIZE, cache_dir=out)
    changed.unlink()
    with pytest.raises((StaleCacheError, FileNotFoundError)):
        create_dataset("scared", root=scared, split="train", config=SIZE, cache_dir=out)
    manifest = json.loads((out / "manifest.json").read_text())
    (out / "manifest.json").write_text(json.dumps({**manifest, "library_version": "0.0.0"}))
    with pytest.raises(StaleCacheError, match=r"selfsup_depth 0\.0\.0"):
        FrameCache(out)


def test_a_failed_build_leaves_nothing_a_later_run_would_use(scared, tmp_path, monkeypatch):
    datasets = [create_dataset("scared", root=scared, split=split, config=SIZE) for split in ("train", "val")]
    out = tmp_path / "cache"
    calls = {"n": 0}
    real_read = cache_module.read_bgr

    def read_then_fail(path):
        calls["n"] += 1
        if calls["n"] > 2:
            raise OSError("simulated kill in the middle of the build")
        return real_read(path)

    monkeypatch.setattr(cache_module, "read_bgr", read_then_fail)
    with pytest.raises(OSError, match="simulated kill"):
        build_frame_cache(datasets, out)
    assert calls["n"] == 3 and not out.exists() and not list(tmp_path.glob(".cache.tmp-*"))
    with pytest.raises(FileNotFoundError, match="no frame cache"):
        create_dataset("scared", root=scared, split="train", config=SIZE, cache_dir=out)

    # a complete cache survives a failed rebuild
    monkeypatch.setattr(cache_module, "read_bgr", real_read)
    build_frame_cache(datasets, out)
    calls["n"] = 0
    monkeypatch.setattr(cache_module, "read_bgr", read_then_fail)
    with pytest.raises(OSError):
        build_frame_cache(datasets, out)
    monkeypatch.setattr(cache_module, "read_bgr", real_read)
    assert len(create_dataset("scared", root=scared, split="train", config=SIZE, cache_dir=out)) == 3

    # a build killed outright leaves its temporary folder: never read, removed by the next build
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    leftover = tmp_path / f".cache.tmp-{int(dead.stdout)}-abc"
    leftover.mkdir()
    (leftover / "manifest.json").write_text("{}")
    build_frame_cache(datasets, out)
    assert not leftover.exists() and FrameCache(out).size == (32, 40)


def test_cli_caches_the_synthetic_layout_and_rebuilds_a_stale_cache(tmp_path, capsys):
    root = write_scared(tmp_path / "synthetic", 3, 3, (24, 32))
    out = tmp_path / "frames"
    argv = [
        "cache",
        "--data",
        "scared",
        "--data-root",
        str(root),
        "--size",
        "24x32",
        "--out",
        str(out),
        "--no-progress",
    ]
    assert main(argv) == 0
    assert "cached 9 frames at 24x32" in capsys.readouterr().out
    config = {"height": 24, "width": 32, "scales": (0, 1)}
    for split in ("train", "test"):
        cached = create_dataset(
            "scared", root=root, split=split, config=config, output="uint8", augment=False, cache_dir=out
        )
        plain = create_dataset("scared", root=root, split=split, config=config, output="uint8", augment=False)
        assert_samples_equal(cached[0], plain[0])
    # poses and depth, read only from the files
    split_file = root / "splits" / "test_files.txt"
    posed = [
        SCAREDDataset(
            root,
            split_file,
            height=24,
            width=32,
            num_scales=2,
            load_pose=True,
            load_depth=True,
            output="uint8",
            cache_dir=c,
        )
        for c in (out, None)
    ]
    assert "T_src_from_tgt" in posed[1][0] and "depth_gt" in posed[1][0]
    assert_samples_equal(posed[0][0], posed[1][0])
    frame = root / "dataset1/keyframe1/image_02/data/0000000002.png"
    frame.write_bytes(frame.read_bytes())  # the same pixels, a new modification time
    os.utime(frame, ns=(10**9, 10**9))
    with pytest.raises(StaleCacheError):
        create_dataset("scared", root=root, split="train", config=config, cache_dir=out)
    assert main(argv) == 0  # running the command again rebuilds it
    assert len(create_dataset("scared", root=root, split="train", config=config, cache_dir=out)) == 1
    assert main(["cache", "--data", "synthetic", "--size", "24x32", "--no-progress"]) == 2
    assert "selfsup-depth render" in capsys.readouterr().err


def test_sfm_clip_frames_come_from_the_cache(tmp_path):
    from test_sfm_clip import write_tiny_clip

    clip = write_tiny_clip(tmp_path / "clip")
    assert (
        main(
            [
                "cache",
                "--data",
                "sfm_clip",
                "--data-root",
                str(clip),
                "--size",
                "16x20",
                "--out",
                str(tmp_path / "c"),
                "--no-progress",
            ]
        )
        == 0
    )
    cached = SfMClipDataset(clip, height=16, width=20, num_scales=2, cache_dir=tmp_path / "c")
    plain = SfMClipDataset(clip, height=16, width=20, num_scales=2)
    assert len(cached) == len(plain) > 0
    for index in range(len(plain)):
        assert_samples_equal(cached[index], plain[index])


@pytest.mark.slow
def test_parallel_build_equals_serial_build(scared, tmp_path):
    datasets = [create_dataset("scared", root=scared, split=split, config=SIZE) for split in ("train", "test")]
    serial = FrameCache(build_frame_cache(datasets, tmp_path / "serial"))
    parallel = FrameCache(build_frame_cache(datasets, tmp_path / "parallel", workers=2))
    assert np.array_equal(serial.array(), parallel.array())
    assert serial.frames == parallel.frames


def test_train_reads_uint8_frames_from_the_cache_and_refuses_a_stale_one(tmp_path, capsys, monkeypatch):
    """``train --cache-dir``: the training split comes from the cache as uint8 frames; a stale cache stops it."""
    root = write_scared(tmp_path / "synthetic", 3, 4, (64, 64))
    out = tmp_path / "frames"
    cache = ["cache", "--data", "scared", "--data-root", str(root), "--size", "64x64", "--out", str(out)]
    assert main([*cache, "--no-progress"]) == 0
    seen = []
    original = FrameCache.lookup

    def spy(self, *args, **kwargs):
        seen.append(args)
        return original(self, *args, **kwargs)

    monkeypatch.setattr(FrameCache, "lookup", spy)
    from selfsup_depth.engine import trainer as trainer_module

    forms = []
    prepare = trainer_module.prepare_batch

    def record(batch, *args, **kwargs):  # what the training loop hands to prepare_batch
        forms.append(("color_uint8" in batch, batch["color_uint8"][0].dtype if "color_uint8" in batch else None))
        return prepare(batch, *args, **kwargs)

    monkeypatch.setattr(trainer_module, "prepare_batch", record)
    train = ["train", "--recipe", "monodepth2", "--data", "scared", "--data-root", str(root)]
    settings = ["--set", "height=64", "--set", "width=64", "--set", "encoder_weights=none", "--batch-size", "2"]
    settings += ["--set", "trainer.num_workers=0"]  # in-process loading, so the spies see the reads
    run_dir = tmp_path / "run"
    argv = [*train, "--cache-dir", str(out), *settings, "--max-steps", "1", "--no-val", "--run-dir", str(run_dir)]
    assert main([*argv, "--no-progress"]) == 0, capsys.readouterr().err
    assert seen, "no frame was read from the cache"
    assert forms and all(form == (True, torch.uint8) for form in forms), forms  # uint8 frames, not pyramids
    config = {"height": 64, "width": 64, "scales": (0, 1, 2, 3)}
    assert "color_uint8" in create_dataset("scared", root=root, split="train", config=config, output="auto")[0]
    assert json.loads((run_dir / "config.json").read_text())["run"]["cache_dir"] == str(out)
    frame = root / "dataset1/keyframe1/image_02/data/0000000002.png"
    os.utime(frame, ns=(10**9, 10**9))
    assert main([*argv[:-1], str(tmp_path / "run2"), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "selfsup-depth train: error:" in err and "0000000002.png" in err, err
