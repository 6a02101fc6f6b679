"""The real-video study's bookkeeping: its t intervals, its paired differences, its tables, its order."""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))

import real_video_study as study


def test_t_interval_is_the_textbook_formula():
    values = [0.10, 0.12, 0.17]
    mean, low, high = study.t_interval(values)
    half = 4.303 * np.std(values, ddof=1) / math.sqrt(3)  # t(0.975, 2 df)
    assert mean == pytest.approx(np.mean(values)) and (low, high) == pytest.approx((mean - half, mean + half))
    assert all(math.isnan(v) for v in study.t_interval([0.1])[1:])


def fake_run(out: Path, part: str, method: str, seed: int, abs_rel: float) -> None:
    metrics = {"abs_rel": abs_rel, "sq_rel": 0.0, "rmse": 0.0, "rmse_log": 0.0, "a1": 0.9, "num_frames": 7}
    run = {"part": part, "method": method, "seed": seed, "steps": 250, "minutes": 1.0, "metrics": metrics,
           "collapse_events": [{"step": 3}] if abs_rel > 0.2 else []}  # fmt: skip
    study.write_json(out / "runs" / f"{part}_{method}_seed{seed}.json", run)


def test_summary_pairs_the_seeds_both_methods_finished(tmp_path):
    flat = {"label": "flat baseline (constant depth)", "metrics": {"abs_rel": 0.125, "a1": 0.84}}
    study.write_json(tmp_path / "references.json", {"held_out": {"flat": flat}})
    for seed, (md2, af) in enumerate([(0.10, 0.13), (0.11, 0.25), (0.09, 0.12)]):
        fake_run(tmp_path, "held_out", "monodepth2", seed, md2)
        fake_run(tmp_path, "held_out", "af_sfmlearner", seed, af)
    fake_run(tmp_path, "held_out", "mdass", 0, 0.14)
    text = study.summarise(tmp_path)
    assert "| flat baseline (constant depth) | - | 0.1250 |" in text
    assert "| Monodepth2 | 3 | 0.1000 ± 0.0100 | 0: 0.1000, 1: 0.1100, 2: 0.0900 |" in text
    mean, low, high = study.t_interval([0.03, 0.14, 0.03])
    assert f"AF-SfMLearner - Monodepth2: abs_rel {mean:+.4f} over seeds [0, 1, 2]" in text
    assert f"[{low:+.4f}, {high:+.4f}]" in text
    assert "M-DASS (ID-6: DA + SS) - AF-SfMLearner: abs_rel +0.0100 over seeds [0] (one seed: no interval)" in text
    summary = json.loads((tmp_path / "summary.json").read_text())["summary"]["held_out"]
    assert summary["af_sfmlearner-monodepth2"]["seeds"] == [0, 1, 2]
    assert (tmp_path / "summary.md").read_text().strip() == text.strip()
    (af_row,) = [line for line in text.splitlines() if line.startswith("| AF-SfMLearner | 3 |")]
    assert af_row.endswith("| 1 |")  # one of its three seeds collapsed
    (md2_row,) = [line for line in text.splitlines() if line.startswith("| Monodepth2 | 3 |")]
    assert md2_row.endswith("| 0 |")


def test_every_recipe_runs_once_before_any_second_seed():
    order = study.job_order(list(study.DEFAULT_METHODS), [0, 1, 2])
    assert order[:3] == [(0, "monodepth2"), (0, "af_sfmlearner"), (0, "mdass")]
    assert order[-2:] == [(1, "mdass"), (2, "mdass")] and len(order) == 9


def test_fit_maps_follow_the_frames_and_fill_the_masked_pixels(tmp_path):
    from types import SimpleNamespace

    lines = SimpleNamespace(lines=[SimpleNamespace(frame=f) for f in (4585, 4584)])

    folder = tmp_path / "depth" / "frames"
    folder.mkdir(parents=True)
    for frame, value in ((4584, 1.0), (4585, 2.0)):
        depth = np.full((4, 5), value, np.float32)
        depth[0, 0] = np.nan  # outside the mask
        np.save(folder / f"{frame:08d}_depth.npy", depth)
    maps = study.fit_maps(tmp_path / "depth", lines)
    assert maps.shape == (2, 4, 5) and np.isfinite(maps).all()
    assert maps[0, 1, 1] == 2.0 and maps[1, 0, 0] == 1.0  # in the order of the lines, NaN -> the map's median
    with pytest.raises(FileNotFoundError, match="4586"):
        study.fit_maps(tmp_path / "depth", SimpleNamespace(lines=[SimpleNamespace(frame=4586)]))
