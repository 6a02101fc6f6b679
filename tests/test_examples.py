import runpy
import sys
from pathlib import Path

import cv2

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
