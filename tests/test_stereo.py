"""Stereo self-supervision (Monodepth2's S and MS): data, flip, calibration, recipes and the command line.

The rendered stereo folder is written once per module by ``write_scared(stereo_baseline_mm=...)``,
in the SCARED AF layout, so every check reads it the way a user's SCARED folder is read.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np
import pytest
import torch

from selfsup_depth.cli import main
from selfsup_depth.data import SCAREDDataset, create_dataset
from selfsup_depth.data.scared import read_scared_calibration, read_scared_depth, stereo_rectified_issue
from selfsup_depth.data.synthetic import LumenScene, write_scared
from selfsup_depth.data.synthetic.render import derive_seed
from selfsup_depth.engine.batch import prepare_batch
from selfsup_depth.recipes import create_recipe
from selfsup_depth.warp import warp_frame

SIZE = (64, 96)
BASELINE = 4.0


@pytest.fixture(scope="module")
def stereo_root(tmp_path_factory) -> Path:
    return write_scared(tmp_path_factory.mktemp("stereo") / "scared", 1, 5, SIZE, seed=3, stereo_baseline_mm=BASELINE)


def stereo_data(root: Path, lines=None, **kwargs) -> SCAREDDataset:
    split = lines if lines is not None else root / "splits" / "train_files.txt"
    options = {"height": SIZE[0], "width": SIZE[1], "num_scales": 1, "load_depth": True, "stereo": True}
    return SCAREDDataset(root, split, **{**options, **kwargs})


def photometric_gap(source: torch.Tensor, target: torch.Tensor, depth, T, K) -> float:
    """Mean |warped source - target| over the pixels the warp sees, for `(3, H, W)` frames."""
    warped, valid = warp_frame(source[None], depth[None], T[None], K[None])
    inside = valid.bool().expand_as(warped)
    return float((warped - target[None]).abs()[inside].mean())


# -- the data layer ---------------------------------------------------------------------------------------


def test_the_stereo_sample_warps_the_right_frame_into_the_left_far_better_than_the_opposite_sign(stereo_root, caplog):
    with caplog.at_level(logging.WARNING, logger="selfsup_depth.data.scared"):
        sample = stereo_data(stereo_root)[1]
    assert not caplog.records  # the rendered calibration is rectified and its K is the warp's
    assert sorted(map(str, sample["color"])) == ["-1", "0", "1", "s"]
    assert sample["paths"]["s"].endswith("image_03/data/0000000003.png")
    T = sample["stereo_T"]
    assert T.shape == (4, 4) and T.dtype == torch.float32
    assert torch.allclose(T[:3, 3], torch.tensor([-BASELINE, 0.0, 0.0]))  # SCARED's T: X_right = X_left + T
    left, right, depth, K = sample["color"][0][0], sample["color"]["s"][0], sample["depth_gt"], sample["K"][0]
    right_sign = photometric_gap(right, left, depth, T, K)
    wrong_sign = photometric_gap(right, left, depth, torch.linalg.inv(T), K)
    unwarped = float((right - left).abs().mean())
    assert right_sign < 0.4 * wrong_sign and right_sign < 0.5 * unwarped, (right_sign, wrong_sign, unwarped)


def test_a_right_target_gets_the_inverse_transform_and_the_left_frame_as_its_stereo_source(stereo_root):
    sample = stereo_data(stereo_root, ["dataset1/keyframe1\t2\tr"])[0]
    assert sample["paths"][0].endswith("image_03/data/0000000002.png")
    assert sample["paths"]["s"].endswith("image_02/data/0000000002.png")
    assert torch.allclose(sample["stereo_T"][:3, 3], torch.tensor([BASELINE, 0.0, 0.0]))
    depth = torch.from_numpy(
        read_scared_depth(
            stereo_root / "dataset1/keyframe1/image_02/data/groundtruth/scene_points000001.tiff", view="right"
        )
    )[None]
    assert torch.equal(depth, sample["depth_gt"])  # the right view's exact depth, from the bottom half
    gap = photometric_gap(sample["color"]["s"][0], sample["color"][0][0], depth, sample["stereo_T"], sample["K"][0])
    assert gap < 0.4 * photometric_gap(
        sample["color"]["s"][0], sample["color"][0][0], depth, torch.linalg.inv(sample["stereo_T"]), sample["K"][0]
    )


def test_the_flip_changes_the_sign_of_the_baseline_and_the_flipped_pair_still_warps(stereo_root):
    data = stereo_data(stereo_root, output="uint8", augment={"color_jitter": False, "flip_p": 1.0, "seed": 0})
    batch = torch.utils.data.default_collate([data[0], data[1]])
    plain = prepare_batch(batch, "cpu", augment=False)
    flipped = prepare_batch(batch, "cpu", augment=True)
    assert bool(batch["augment"]["flip"].all())
    assert torch.allclose(flipped["stereo_T"][:, 0, 3], -plain["stereo_T"][:, 0, 3])  # Monodepth2's baseline_sign
    assert torch.allclose(flipped["stereo_T"][:, 0, 3], torch.full((2,), BASELINE))
    assert torch.equal(flipped["color"]["s"][0], plain["color"]["s"][0].flip(-1))
    depth, K = flipped["depth_gt"], flipped["K"][0]
    for i in range(2):
        args = (flipped["color"]["s"][0][i], flipped["color"][0][0][i], depth[i])
        good = photometric_gap(*args, flipped["stereo_T"][i], K[i])
        unflipped_sign = photometric_gap(*args, plain["stereo_T"][i], K[i])
        assert good < 0.4 * unflipped_sign, (good, unflipped_sign)


def test_the_renderer_writes_the_right_view_exactly_and_keeps_the_left_view_as_before(stereo_root, tmp_path):
    mono = write_scared(tmp_path / "mono", 1, 5, SIZE, seed=3)
    for frame in range(1, 6):  # the left frames are those of a render without the right camera, byte for byte
        name = f"dataset1/keyframe1/image_02/data/{frame:010d}.png"
        assert (stereo_root / name).read_bytes() == (mono / name).read_bytes()
    scene = LumenScene(5, derive_seed(3, 0))
    _, right_depth = scene.render(1, *SIZE, baseline_mm=BASELINE)
    path = stereo_root / "dataset1/keyframe1/image_02/data/groundtruth/scene_points000001.tiff"
    assert np.array_equal(read_scared_depth(path, view="right"), right_depth[0].numpy())
    assert np.array_equal(read_scared_depth(path, view="left"), read_scared_depth(str(path).replace(
        str(stereo_root), str(mono)), view="left"))  # fmt: skip
    calibration = read_scared_calibration(stereo_root / "dataset1/keyframe1/endoscope_calibration.yaml")
    assert calibration["T"].tolist() == [-BASELINE, 0.0, 0.0] and np.array_equal(calibration["R"], np.eye(3))
    assert np.allclose(calibration["M1"], scene.intrinsics(*SIZE).double().numpy())
    assert stereo_rectified_issue(calibration) is None
    record = json.loads((stereo_root / "dataset1/keyframe1/image_02/data/frame_data/frame_data000001.json").read_text())
    assert record["camera-calibration"]["T"] == [-BASELINE, 0.0, 0.0]
    assert json.loads((stereo_root / "synthetic.json").read_text())["stereo_baseline_mm"] == BASELINE


def test_the_right_camera_sits_at_plus_x_of_the_left_one():
    scene = LumenScene(3, seed=1)
    left_centre = torch.linalg.inv(scene.T_cam_from_world)[:, :3, 3]
    right_centre = torch.linalg.inv(scene.stereo_poses(5.0))[:, :3, 3]
    x_axis = torch.linalg.inv(scene.T_cam_from_world)[:, :3, 0]  # the left camera's +x in the world
    assert torch.allclose(right_centre - left_centre, 5.0 * x_axis, atol=1e-9)
    with pytest.raises(ValueError, match="baseline_mm"):
        scene.stereo_poses(-1.0)


SCARED_YAML = """%YAML:1.0
---
M1: !!opencv-matrix
   rows: 3
   cols: 3
   dt: d
   data: [ 1035.30811, 0., 596.955017, 0., 1035.08765, 520.410034, 0., 0., 1. ]
M2: !!opencv-matrix
   rows: 3
   cols: 3
   dt: d
   data: [ 1035.30811, 0., 688.361877, 0., 1035.08765, 521.070801, 0., 0., 1. ]
R: !!opencv-matrix
   rows: 3
   cols: 3
   dt: d
   data: [ 1., 0., 0., 0., 1., 0., 0., 0., 1. ]
T: !!opencv-matrix
   rows: 3
   cols: 1
   dt: d
   data: [ -4.14339018, -0.0238197, -0.0019069 ]
"""


def test_the_calibration_file_is_read_as_scared_writes_it_and_bad_files_are_refused(tmp_path):
    good = tmp_path / "endoscope_calibration.yaml"
    good.write_text(SCARED_YAML)
    calibration = read_scared_calibration(good)
    assert calibration["T"].tolist() == [-4.14339018, -0.0238197, -0.0019069]
    assert calibration["M2"][0, 2] == 688.361877 and "D1" not in calibration
    assert "M1 and M2 differ by up to 91.4 px" in stereo_rectified_issue(calibration)
    with pytest.raises(FileNotFoundError, match=r"missing\.yaml.*stereo calibration not found"):
        read_scared_calibration(tmp_path / "missing.yaml")
    no_T = tmp_path / "no_T.yaml"
    no_T.write_text(SCARED_YAML.split("T: !!")[0])
    with pytest.raises(ValueError, match=r"no_T\.yaml.*expected a T matrix"):
        read_scared_calibration(no_T)
    short_R = tmp_path / "short_R.yaml"
    short_R.write_text(SCARED_YAML.replace("rows: 3\n   cols: 3\n   dt: d\n   data: [ 1., 0., 0., 0., 1., 0., 0., 0., 1. ]",
                                           "rows: 1\n   cols: 3\n   dt: d\n   data: [ 1., 0., 0. ]"))  # fmt: skip
    with pytest.raises(ValueError, match=r"short_R.yaml.*R must be a finite \(3, 3\)"):
        read_scared_calibration(short_R)
    not_yaml = tmp_path / "not.yaml"
    not_yaml.write_text("this is: [not, an opencv file\n")
    with pytest.raises(ValueError, match=r"not\.yaml.*not an OpenCV YAML"):
        read_scared_calibration(not_yaml)


def test_a_rotated_calibration_is_flagged_and_an_unrectified_folder_warns_once(stereo_root, tmp_path, caplog):
    angle = np.radians(0.5)
    R = np.array([[np.cos(angle), 0, np.sin(angle)], [0, 1, 0], [-np.sin(angle), 0, np.cos(angle)]])
    assert stereo_rectified_issue({"R": R, "T": np.zeros(3)}) == "R rotates 0.50 degrees"
    import shutil

    root = tmp_path / "copy"
    shutil.copytree(stereo_root, root)
    (root / "dataset1/keyframe1/endoscope_calibration.yaml").write_text(SCARED_YAML)
    data = stereo_data(root)
    with caplog.at_level(logging.WARNING, logger="selfsup_depth.data.scared"):
        data[0], data[1]
    warnings = [r.getMessage() for r in caplog.records if "does not look rectified" in r.getMessage()]
    assert len(warnings) == 1 and "M1 and M2 differ" in warnings[0]
    # the warp's K (AF-SfMLearner's, at the 96 px frames) is not the 1280 px calibration's: said once
    K_warnings = [r.getMessage() for r in caplog.records if "the warp's K" in r.getMessage()]
    assert len(K_warnings) == 1 and "fx 1035.3 px" in K_warnings[0], K_warnings
    assert torch.allclose(data[0]["stereo_T"][:3, 3], torch.tensor([-4.14339018, -0.0238197, -0.0019069]))


def test_a_folder_without_right_frames_or_calibration_is_refused_naming_what_is_missing(stereo_root, tmp_path):
    import shutil

    no_right = tmp_path / "no_right"
    shutil.copytree(stereo_root, no_right)
    shutil.rmtree(no_right / "dataset1/keyframe1/image_03")
    with pytest.raises(FileNotFoundError, match="image_03"):
        stereo_data(no_right)
    stereo_data(no_right, stereo=False)  # the left frames alone still load
    no_calibration = tmp_path / "no_calibration"
    shutil.copytree(stereo_root, no_calibration)
    (no_calibration / "dataset1/keyframe1/endoscope_calibration.yaml").unlink()
    with pytest.raises(FileNotFoundError, match=r"endoscope_calibration\.yaml"):
        stereo_data(no_calibration)


def test_stereo_is_refused_for_data_without_a_second_camera(tmp_path):
    from selfsup_depth.data.base import FrameSequenceDataset

    class OneCamera(FrameSequenceDataset):
        def image_path(self, line, offset):
            return self.root / f"{line.frame + offset}.png"

    with pytest.raises(ValueError, match="stereo: OneCamera has no second camera"):
        OneCamera(tmp_path, ["seq 1"], stereo=True)
    with pytest.raises(ValueError, match="use_stereo: the 'synthetic' data gives no stereo frames"):
        create_dataset("synthetic", config={"height": 32, "width": 32, "scales": (0,), "use_stereo": True})


def test_the_frame_cache_holds_the_stereo_frames(stereo_root, tmp_path):
    from selfsup_depth.data.cache import build_frame_cache

    data = stereo_data(stereo_root, load_depth=False)
    build_frame_cache([data], tmp_path / "cache", workers=1)
    cached = stereo_data(stereo_root, load_depth=False, cache_dir=tmp_path / "cache")
    assert torch.equal(cached[0]["color"]["s"][0], data[0]["color"]["s"][0])


# -- the recipes ---------------------------------------------------------------------------------------------


def recipe_for(name: str, **overrides):
    small = {"height": SIZE[0], "width": SIZE[1], "scales": (0,), "encoder_weights": "none"}
    if name == "mdass":
        small.update({"vgg_weights": "none", "vgg_block": 3, "nmf_k": 3})
    return create_recipe(name, overrides={**small, **overrides})


def stereo_batch(root: Path, frame_ids=(0, -1, 1)) -> dict:
    data = stereo_data(root, frame_ids=frame_ids, load_depth=False, output="uint8")
    return prepare_batch(torch.utils.data.default_collate([data[0], data[1]]), "cpu")


def test_monodepth2_s_trains_depth_from_the_stereo_pair_alone_and_leaves_the_pose_network_out(stereo_root):
    recipe = recipe_for("monodepth2", use_stereo=True, frame_ids=(0,))
    assert recipe.source_ids() == ["s"] and not recipe.uses_pose_network
    assert "pose" in recipe.frozen_networks()
    pose_params = {id(p) for p in recipe.networks["pose"].parameters()}
    assert not pose_params & {id(p) for p in recipe.phase_parameters("main")}
    batch = stereo_batch(stereo_root, frame_ids=(0,))
    recipe.train_phase("main")
    outputs = recipe(batch)
    assert list(outputs["warped"][0]) == ["s"] and torch.equal(outputs["T_src_from_tgt"]["s"], batch["stereo_T"])
    loss = recipe.losses(batch, outputs)["total"]
    loss.backward()
    assert torch.isfinite(loss) and all(p.grad is None for p in recipe.networks["pose"].parameters())
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in recipe.networks["depth"].parameters())
    with pytest.raises(ValueError, match="pose network was never trained"):
        recipe.predict_pose(batch, -1)


@pytest.mark.parametrize("name", ["monodepth2", "af_sfmlearner", "mdass"])
def test_ms_adds_the_stereo_view_to_the_temporal_sources_of_every_recipe(stereo_root, name):
    recipe = recipe_for(name, use_stereo=True)
    assert recipe.source_ids() == [-1, 1, "s"] and recipe.uses_pose_network
    batch = stereo_batch(stereo_root)
    for phase in recipe.phases:
        recipe.train_phase(phase)
        outputs = recipe(batch, phase)
        terms = recipe.losses(batch, outputs, phase)
        assert torch.isfinite(terms["total"]), (phase, terms)
    assert sorted(map(str, outputs["warped"][0])) == ["-1", "1", "s"]
    assert torch.equal(outputs["T_src_from_tgt"]["s"], batch["stereo_T"])
    if name == "mdass":  # Eq. 2 and Eq. 5 take the stereo view as one more source
        assert "s" in outputs["source_depth"] and "s" in outputs["segmentation"]


def test_stereo_settings_that_cannot_work_are_refused(stereo_root):
    with pytest.raises(ValueError, match=r"frame_ids: \(0,\) leaves no source frame"):
        recipe_for("monodepth2", frame_ids=(0,))
    with pytest.raises(ValueError, match="intrinsics: 'learn'"):
        recipe_for("monodepth2", frame_ids=(0,), use_stereo=True, intrinsics="learn")
    recipe = recipe_for("monodepth2", use_stereo=True)
    data = SCAREDDataset(stereo_root, stereo_root / "splits/train_files.txt", height=SIZE[0], width=SIZE[1],
                         num_scales=1)  # fmt: skip
    mono_batch = prepare_batch(torch.utils.data.default_collate([data[0]]), "cpu")
    with pytest.raises(ValueError, match=r"use_stereo: expected a batch with the stereo frame color\['s'\]"):
        recipe(mono_batch)


# -- the command line, as the stereo guide prints it ---------------------------------------------------------------

SMALL = ["--encoder-weights", "none", "--batch-size", "2", "--max-steps", "2", "--no-progress",
         "--set", f"height={SIZE[0]}", "--set", f"width={SIZE[1]}", "--set", "scales=[0]",
         "--set", "trainer.num_workers=0"]  # fmt: skip


def test_train_s_and_ms_on_a_scared_layout_stereo_folder_then_evaluate_without_median_scaling(
    stereo_root, tmp_path, capsys
):
    common = ["train", "--recipe", "monodepth2", "--data", "scared", "--data-root", str(stereo_root), *SMALL]
    s_run, ms_run = tmp_path / "s", tmp_path / "ms"
    assert main([*common, "--set", "use_stereo=true", "--set", "frame_ids=[0]", "--run-dir", str(s_run)]) == 0
    assert main([*common, "--set", "use_stereo=true", "--run-dir", str(ms_run)]) == 0
    config = json.loads((s_run / "config.json").read_text())
    assert config["use_stereo"] is True and config["frame_ids"] == [0]
    capsys.readouterr()
    report = tmp_path / "report.json"
    evaluate = ["evaluate", "--checkpoint", str(ms_run / "checkpoints/latest.pt"), "--data", "scared",
                "--data-root", str(stereo_root), "--scaling", "none", "--output", str(report)]  # fmt: skip
    assert main(evaluate) == 0
    assert "note:" not in capsys.readouterr().err  # a stereo model's depth is in mm
    result = json.loads(report.read_text())
    assert result["scaling"] == "none" and result["metrics"]["scale_median"] == 1.0  # no per-frame ratio
    robustness = ["robustness", "--checkpoint", str(ms_run / "checkpoints/latest.pt"), "--data", "scared",
                  "--data-root", str(stereo_root), "--scaling", "none", "--corruptions", "gaussian_noise",
                  "--severities", "1", "--no-plot", "--output-dir", str(tmp_path / "robust")]  # fmt: skip
    assert main(robustness) == 0, capsys.readouterr().err
    reports = list((tmp_path / "robust").rglob("*.json"))
    assert reports and all(json.loads(r.read_text()).get("scaling", "none") == "none" for r in reports)
    mono_run = tmp_path / "mono"
    assert main([*common, "--run-dir", str(mono_run)]) == 0
    capsys.readouterr()
    evaluate[2] = str(mono_run / "checkpoints/latest.pt")
    assert main([*evaluate, "--overwrite"]) == 0
    assert "this model trained without stereo (use_stereo false)" in capsys.readouterr().err


def test_a_depth_range_that_puts_the_stereo_view_out_of_reach_warns_once_and_the_presets_do_not(stereo_root, caplog):
    from selfsup_depth.recipes.stereo import STEREO_PRESETS, starting_disparity

    batch = stereo_batch(stereo_root, frame_ids=(0,))
    fx = float(batch["K"][0][0, 0, 0])
    with caplog.at_level(logging.WARNING, logger="selfsup_depth.recipes.stereo"):
        recipe = recipe_for("monodepth2", use_stereo=True, frame_ids=(0,))  # AF-SfMLearner's 0.1-150 mm
        recipe.train_phase("main")
        recipe(batch), recipe(batch)
    warnings = [r.getMessage() for r in caplog.records if "stereo view is" in r.getMessage()]
    shift = starting_disparity(recipe.config, fx, BASELINE)
    assert len(warnings) == 1 and f"{shift:.0f} px away" in warnings[0] and shift > SIZE[1], warnings
    caplog.clear()
    for name, frame_ids in (("S", (0,)), ("MS", (0, -1, 1))):
        preset = STEREO_PRESETS[name]
        assert preset["use_stereo"] and preset["frame_ids"] == frame_ids
        assert preset["max_depth"] == pytest.approx(1000 * preset["min_depth"])  # 0.1-100 in 0.1 baselines
        recipe = create_recipe("monodepth2", preset=name, overrides={"height": SIZE[0], "width": SIZE[1],
                                                                     "scales": (0,), "encoder_weights": "none"})  # fmt: skip
        assert recipe.config.use_stereo and recipe.config.frame_ids == frame_ids
        with caplog.at_level(logging.WARNING, logger="selfsup_depth.recipes.stereo"):
            recipe.train_phase("main")
            recipe(stereo_batch(stereo_root, frame_ids=frame_ids))
        assert not [r for r in caplog.records if "stereo view is" in r.getMessage()]
        assert starting_disparity(recipe.config, fx, BASELINE) < SIZE[1] / 2


def test_stereo_only_training_runs_under_torchrun_with_its_unused_pose_network(stereo_root, tmp_path):
    """DDP waits for a gradient of every parameter that requires one: the S pose network must not."""
    import os
    import subprocess
    import sys

    torchrun = Path(sys.executable).parent / "torchrun"
    if not torchrun.exists():
        pytest.skip("torchrun is not installed next to the interpreter")
    command = [str(torchrun), "--standalone", "--nproc_per_node=2", "-m", "selfsup_depth.cli", "train",
               "--recipe", "monodepth2", "--preset", "S", "--data", "scared", "--data-root", str(stereo_root),
               "--run-dir", str(tmp_path / "run"), "--device", "cpu", *SMALL, "--batch-size", "1"]  # fmt: skip
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONWARNINGS": "ignore"}
    done = subprocess.run(command, capture_output=True, text=True, env=env, timeout=180)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    assert "max_steps: 2 steps" in done.stdout
    assert (tmp_path / "run" / "checkpoints" / "latest.pt").is_file()


def test_a_stereo_cache_is_built_with_cache_stereo_and_a_mono_cache_names_the_flag(stereo_root, tmp_path, capsys):
    import shutil

    root = tmp_path / "data"
    shutil.copytree(stereo_root, root)
    size = f"{SIZE[0]}x{SIZE[1]}"
    train = ["train", "--recipe", "monodepth2", "--preset", "S", "--data", "scared", "--data-root", str(root),
             *SMALL, "--dry-run"]  # fmt: skip
    assert main(["cache", "--data", "scared", "--data-root", str(root), "--size", size, "--no-progress",
                 "--out", str(tmp_path / "mono")]) == 0  # fmt: skip
    capsys.readouterr()
    assert main([*train, "--cache-dir", str(tmp_path / "mono"), "--run-dir", str(tmp_path / "r1")]) == 2
    error = capsys.readouterr().err
    assert "the dataset reads the stereo view, the cache holds none" in error and "--stereo --out" in error
    assert main(["cache", "--data", "scared", "--data-root", str(root), "--size", size, "--no-progress", "--stereo",
                 "--out", str(tmp_path / "stereo")]) == 0  # fmt: skip
    assert main([*train, "--cache-dir", str(tmp_path / "stereo"), "--run-dir", str(tmp_path / "r2")]) == 0


def test_scaling_none_notes_a_converted_model_and_a_monocular_one_but_not_a_stereo_one(capsys):
    from types import SimpleNamespace

    from selfsup_depth.cli.evaluate import _note_unscaled

    _note_unscaled(SimpleNamespace(use_stereo=True), {"source": {"layout": "monodepth2"}})
    assert "converted published model predicts depth in the units it was trained in" in capsys.readouterr().err
    _note_unscaled(SimpleNamespace(use_stereo=False), {})
    assert "trained without stereo" in capsys.readouterr().err
    _note_unscaled(SimpleNamespace(use_stereo=True), {})
    assert capsys.readouterr().err == ""


def test_the_endodac_layout_reads_the_right_folder_and_the_keyframe_calibration(tmp_path):
    import cv2

    keyframe = tmp_path / "train" / "dataset1" / "keyframe1"
    for side, value in (("left", 60), ("right", 120)):
        (keyframe / "data" / side).mkdir(parents=True)
        for index in range(3):
            cv2.imwrite(str(keyframe / "data" / side / f"frame_data{index:06d}.png"), np.full((32, 48, 3), value, np.uint8))
    (keyframe / "endoscope_calibration.yaml").write_text(SCARED_YAML)
    data = SCAREDDataset(tmp_path, ["dataset1/keyframe1\t2\tl"], layout="endodac", height=16, width=24,
                         num_scales=1, stereo=True)  # fmt: skip
    sample = data[0]
    assert sample["paths"]["s"].endswith("data/right/frame_data000001.png")
    assert float(sample["color"]["s"][0].mean()) == pytest.approx(120 / 255, abs=1e-6)
    assert sample["stereo_T"][0, 3].item() == pytest.approx(-4.14339018)


def test_a_converted_stereo_model_keeps_its_temporal_frame_ids_without_monodepth2s_appended_s():
    from selfsup_depth.convert import _stereo_settings

    assert _stereo_settings(None, {"frame_ids": [0, -1, 1]}) == {}
    assert _stereo_settings(True, {"frame_ids": [0, "s"]}) == {"use_stereo": True, "frame_ids": (0,)}
    assert _stereo_settings(True, {"frame_ids": [0, -1, 1, "s"]}) == {"use_stereo": True, "frame_ids": (0, -1, 1)}
    assert _stereo_settings(True, None) == {"use_stereo": True}
