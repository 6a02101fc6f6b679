"""``--intrinsics learn`` as a user types it: `train` and `fit` on footage whose K is unknown.

The frames are `footage`'s 16:9 folder with a black round border; no K file is given anywhere.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from footage import write_frames_folder

from selfsup_depth.cli import main
from selfsup_depth.prediction import DepthPredictor, estimate_learned_intrinsics
from selfsup_depth.recipes import create_recipe

SMALL = [
    "--recipe", "monodepth2", "--batch-size", "2", "--no-progress", "--encoder-weights", "none",
    "--set", "height=64", "--set", "width=96", "--set", "scales=[0]", "--set", "trainer.num_workers=0",
]  # fmt: skip


@pytest.fixture
def lab(tmp_path, monkeypatch) -> Path:
    monkeypatch.chdir(tmp_path)
    write_frames_folder(tmp_path / "frames")
    return tmp_path


def test_train_intrinsics_learn_sets_the_recipe_resumes_and_predict_asks_for_a_k(lab, capsys):
    argv = ["train", "--data", "frames", "--data-root", "frames", "--run-dir", "run", "--intrinsics", "learn",
            "--mask", "auto", "--max-steps", "2", *SMALL]  # fmt: skip
    assert main(argv) == 0, capsys.readouterr().err
    config = json.loads(Path("run/config.json").read_text())
    assert config["intrinsics"] == "learn" and config["run"]["intrinsics"] == "learn"
    state = torch.load("run/checkpoints/latest.pt", weights_only=False)
    assert "K_normalized" not in (state.get("data") or {})  # a placeholder K is never recorded as the camera's
    assert main(["train", "--run-dir", "run", "--resume", "auto", "--dry-run"]) == 0, capsys.readouterr().err
    capsys.readouterr()
    predict = ["predict", "--checkpoint", "run/checkpoints/latest.pt", "frames", "--output", "pred", "--point-cloud"]
    assert main([*predict, "--dataset-intrinsics"]) == 2
    assert "learned its K (intrinsics=learn)" in capsys.readouterr().err
    predictor = DepthPredictor.from_checkpoint("run/checkpoints/latest.pt", device="cpu")
    frames = [np.full((64, 96, 3), 40 * i, np.uint8) for i in range(5)]
    K = estimate_learned_intrinsics(predictor.recipe, frames)
    assert K.shape == (3, 3) and 0.2 <= K[0, 0] <= 5.0 and 0.25 <= K[0, 2] <= 0.75 and K[2].tolist() == [0, 0, 1]


def test_intrinsics_learn_on_data_with_its_own_k_only_sets_the_recipe(tmp_path, capsys):
    argv = ["train", "--data", "synthetic", "--run-dir", str(tmp_path / "run"), "--intrinsics", "learn", *SMALL,
            "--dry-run"]  # fmt: skip
    assert main(argv) == 0, capsys.readouterr().err


def test_fit_intrinsics_learn_reconstructs_with_the_learned_k(lab, capsys):
    argv = ["fit", "frames", "--intrinsics", "learn", "--output", "out", "--size", "64x96", "--max-steps", "2",
            "--batch-size", "2", "--no-progress", "--device", "cpu", "--encoder-weights", "none"]  # fmt: skip
    assert main(argv) == 0, capsys.readouterr().err
    report = json.loads(Path("out/fit.json").read_text())
    assert report["intrinsics"] == "learn"
    K = np.asarray(report["learned_intrinsics"])
    height, width = report["frame_size"]
    assert 0.2 * width <= K[0, 0] <= 5 * width and 0.25 * width <= K[0, 2] <= 0.75 * width
    assert 0.2 * height <= K[1, 1] <= 5 * height and 0.25 * height <= K[1, 2] <= 0.75 * height
    assert "--intrinsics learn" in report["train_command"]
    assert report["outputs"]["reconstruction"] and Path(report["outputs"]["reconstruction"][0]).is_file()


def test_a_recipe_with_given_k_has_no_learned_k_to_estimate():
    recipe = create_recipe("monodepth2", overrides={"height": 64, "width": 96, "encoder_weights": "none"})
    with pytest.raises(ValueError, match="intrinsics='learn'"):
        estimate_learned_intrinsics(recipe, [np.zeros((64, 96, 3), np.uint8)] * 3)
