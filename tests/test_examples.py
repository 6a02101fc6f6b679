import json
import os
import re
import runpy
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def test_warp_demo_runs_and_truth_wins(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(sys, "argv", ["warp_demo.py", "--out", str(tmp_path)])
    runpy.run_path(str(EXAMPLES / "warp_demo.py"), run_name="__main__")
    out = capsys.readouterr().out
    errors = {}
    for line in out.splitlines():
        if "depth x" in line:
            scale, value = line.split("depth x")[1].split(":")
            errors[float(scale)] = float(value.split()[0])
    assert min(errors, key=errors.get) == 1.0, "the true depth must give the smallest photometric error"
    image = cv2.imread(str(tmp_path / "warp_demo.png"))
    assert image is not None and image.shape == (256, 4 * 320, 3)
    assert not list(tmp_path.glob("*.png.tmp*")) and len(list(tmp_path.iterdir())) == 1


def _run(script: str, *args: str, cwd: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(EXAMPLES.parent)}
    return subprocess.run(
        [sys.executable, str(EXAMPLES / script), *args], capture_output=True, text=True, cwd=cwd, env=env, timeout=600
    )


TINY = ("--steps", "1", "--size", "64x64", "--sequences", "3", "--frames", "4", "--batch-size", "2")


# The baselines' scripts are the same code path with another recipe: slow-marked to keep the default run short.
@pytest.mark.parametrize(
    "script",
    [
        "mdass_scared.py",
        *(pytest.param(s, marks=pytest.mark.slow) for s in ("monodepth2_scared.py", "af_sfmlearner_scared.py")),
    ],
)
def test_scared_examples_render_a_cached_scared_layout_train_and_report(tmp_path, script):
    cache, run_dir = tmp_path / "cache", tmp_path / "run"
    result = _run(script, *TINY, "--cache-dir", str(cache), "--run-dir", str(run_dir), cwd=tmp_path)
    assert result.returncode == 0, result.stderr[-3000:]
    assert "rendering 3 synthetic sequences" in result.stdout
    # The SCARED loader read the rendered layout: the held-out split is the last sequence.
    (layout,) = cache.iterdir()
    assert (layout / "splits" / "test_files.txt").read_text().startswith("dataset3/keyframe1\t2")
    results = json.loads((run_dir / "results.json").read_text())
    assert len(results) == 3 and all(np.isfinite(m["abs_rel"]) and m["num_frames"] == 2 for m in results.values())
    assert "flat baseline (constant depth)" in results
    assert [line for line in result.stdout.splitlines() if line.startswith("| ") and "trained" in line]
    picture = cv2.imread(str(run_dir / "predictions.png"))
    assert picture is not None and picture.shape == (4 * 64, 3 * 64, 3)  # input | prediction | ground truth
    assert not list(run_dir.rglob("*.tmp*"))
    again = _run(script, *TINY, "--cache-dir", str(cache), "--run-dir", str(tmp_path / "run2"), cwd=tmp_path)
    assert again.returncode == 0 and "rendering" not in again.stdout  # the cache is reused


def test_scared_example_refuses_bad_flags(tmp_path):
    result = _run("mdass_scared.py", "--steps", "0", cwd=tmp_path)
    assert result.returncode == 2 and "--steps: expected an integer >= 1, got 0" in result.stderr
    result = _run("mdass_scared.py", "--size", "64by64", cwd=tmp_path)
    assert result.returncode == 2 and "--size: expected HEIGHTxWIDTH" in result.stderr
    result = _run("mdass_scared.py", "--set", "da_wieght=0.05", cwd=tmp_path)
    assert result.returncode == 2 and "--set da_wieght: not a setting of mdass" in result.stderr
    result = _run("mdass_scared.py", "--set", "da_weight=heavy", cwd=tmp_path)
    assert result.returncode == 2 and "--set da_weight" in result.stderr, result.stderr
    assert not list(tmp_path.iterdir())  # refused before anything is rendered or written


def test_scared_example_set_gives_typed_settings():
    sys.path.insert(0, str(EXAMPLES))
    try:
        from scared_example import parse_args
    finally:
        sys.path.remove(str(EXAMPLES))
    args = parse_args("mdass", 150, ["--set", "da_joint_forward=false", "--set", "da_weight=0.05"])
    assert args.overrides == {"da_joint_forward": False, "da_weight": 0.05}


def test_plug_into_your_model_trains_a_foreign_network(tmp_path):
    result = _run("plug_into_your_model.py", "--steps", "2", "--size", "64", "64", cwd=tmp_path)
    assert result.returncode == 0, result.stderr[-3000:]
    (line,) = [line for line in result.stdout.splitlines() if line.startswith("held-out abs_rel")]
    before, after = (float(v) for v in re.findall(r"(\d+\.\d+)", line))
    assert np.isfinite(before) and np.isfinite(after)
    assert "step 2: reprojection" in result.stdout and "semantic" in result.stdout
