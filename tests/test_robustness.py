"""`selfsup-depth robustness` and `selfsup_depth.evaluation.robustness`: the evaluation protocol under
corrupted inputs, the occluded / visible split, and the suite's scores (mCE, mRR, DERS) by hand."""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from test_evaluation import evaluate, write_scared

from selfsup_depth.checkpoint import save_checkpoint
from selfsup_depth.cli.robustness import add_robustness_parser
from selfsup_depth.evaluation import evaluate_depth
from selfsup_depth.evaluation.robustness import corruption_transform, evaluate_robustness, plot_robustness
from selfsup_depth.evaluation.robustness_scores import corruption_error, ders, resilience_rate, robustness_summary


def robustness(*argv: str) -> int:
    parser = argparse.ArgumentParser(prog="selfsup-depth")
    add_robustness_parser(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["robustness", "--num-workers", "0", *argv])
    return args.func(args)


class Fixed:
    """Returns the given depth maps, one batch after the other."""

    def __init__(self, *depths: torch.Tensor) -> None:
        self.depths = list(depths)

    def predict_depth(self, images: torch.Tensor) -> torch.Tensor:
        return self.depths.pop(0)


# -- the occluded / visible split, by hand ------------------------------------------------------------------


def test_region_split_keeps_the_frame_scale_and_resizes_the_region_nearest():
    # gt [10, 20, 30, 40], pred [1, 2, 3, 8]: the frame's scale is median(gt) / median(pred) = 25 / 2.5 = 10,
    # so the scaled prediction is [10, 20, 30, 80]. The region [F, T] at half width becomes [F, F, T, T].
    gt = torch.tensor([[[[10.0, 20.0, 30.0, 40.0]]]])
    pred = torch.tensor([[[[1.0, 2.0, 3.0, 8.0]]]])
    regions = [torch.tensor([[[[False, True]]]]), torch.zeros(1, 1, 1, 2, dtype=torch.bool)]
    images = torch.zeros(1, 3, 1, 4)
    batches = [{"color": {0: {0: images}}, "depth_gt": gt}, {"color": {0: {0: images}}, "depth_gt": gt}]
    rows = []
    out = evaluate_depth(Fixed(pred, pred), batches, on_frame=rows.append, input_transform=lambda x, i: (x, regions[i]))
    assert out["abs_rel"] == pytest.approx(0.25) and rows[0]["scale"] == pytest.approx(10.0)
    assert out["occluded"]["abs_rel"] == pytest.approx(0.5)  # (|30 - 30| / 30 + |40 - 80| / 40) / 2
    assert out["visible"]["abs_rel"] == pytest.approx((0.0 + 0.25) / 2)  # frame 2 is visible everywhere
    assert (out["occluded"]["num_frames"], out["occluded"]["num_pixels"]) == (1, 2)  # frame 2 has no occluded pixel
    assert (out["visible"]["num_frames"], out["visible"]["num_pixels"]) == (2, 6)
    assert rows[0]["occluded_num_valid"] == 2 and math.isnan(rows[1]["occluded_abs_rel"])
    assert rows[1]["visible_a1"] == pytest.approx(0.75)  # 80 for 40 is off by a factor 2
    with pytest.raises(ValueError, match=r"input_transform: expected a region mask of shape \(1, 1, H, W\)"):
        evaluate_depth(Fixed(pred), batches[:1], input_transform=lambda x, i: (x, torch.zeros(4, dtype=torch.bool)))
    with pytest.raises(ValueError, match=r"input_transform: expected images of shape \(1, 3, 1, 4\)"):
        evaluate_depth(Fixed(pred), batches[:1], input_transform=lambda x, i: x[:, :1])


def test_corruption_transform_is_seeded_per_batch_and_can_return_the_region_alone():
    images = torch.rand(2, 3, 32, 40, generator=torch.Generator().manual_seed(0))
    fog = corruption_transform("fog", 3, seed=5)
    assert torch.equal(fog(images, 0), fog(images, 0)) and not torch.equal(fog(images, 0), fog(images, 1))
    assert not torch.equal(fog(images, 0), corruption_transform("fog", 3, seed=6)(images, 0))
    corrupted, occluded = corruption_transform("instrument", 2)(images, 0)
    clean, same = corruption_transform("instrument", 2, region_only=True)(images, 0)
    assert clean is images and torch.equal(occluded, same) and occluded.any() and not torch.equal(corrupted, images)
    with pytest.raises(ValueError, match=r"corruption: expected one of .*got 'fgo' \(did you mean 'fog'\?\)"):
        corruption_transform("fgo", 1)
    with pytest.raises(ValueError, match=r"severity: expected integers in 1\.\.5, got 6"):
        corruption_transform("fog", 6)


def test_evaluate_robustness_reports_every_run_and_the_occluded_part():
    gt = torch.linspace(20.0, 80.0, 32 * 40).reshape(1, 1, 32, 40)
    images = torch.rand(1, 3, 32, 40, generator=torch.Generator().manual_seed(0))

    class Brightness:  # depth from the image: a corruption of the input changes the prediction
        def predict_depth(self, x):
            return 1.0 + x.mean(1, keepdim=True)

    seen = []
    results = evaluate_robustness(
        Brightness(),
        lambda: [{"color": {0: {0: images}}, "depth_gt": gt}],
        corruptions=["darkness", "debris"],
        severities=[1, 5],
        on_run=lambda c, s, m, rows: seen.append((c, s, len(rows))),
    )
    assert seen == [(None, None, 1), ("darkness", 1, 1), ("darkness", 5, 1), ("debris", 1, 1), ("debris", 5, 1)]
    debris = results["corruptions"]["debris"][5]
    assert {"occluded", "visible", "clean_occluded", "clean_visible"} <= set(debris)
    assert "occluded" not in results["corruptions"]["darkness"][1]
    assert results["corruptions"]["darkness"][5]["abs_rel"] != results["clean"]["abs_rel"]


# -- the scores, by hand -----------------------------------------------------------------------------------


def _metrics(abs_rel, sq_rel=1.0, rmse=5.0, rmse_log=0.2, a1=0.9, a2=0.95, a3=1.0):
    return {"abs_rel": abs_rel, "sq_rel": sq_rel, "rmse": rmse, "rmse_log": rmse_log, "a1": a1, "a2": a2, "a3": a3}


def test_ders_equals_a_hand_computation():
    clean = _metrics(0.1)
    s1 = _metrics(0.2, 2.0, 6.0, 0.3, 0.8, 0.9, 0.95)
    s2 = _metrics(0.3, 3.0, 8.0, 0.4, 0.7, 0.85, 0.9)
    error = 0.25 / 0.1 + 2.5 / 1.0 + 7.0 / 5.0 + 0.35 / 0.2  # mean corrupted error / clean error: 8.15
    accuracy = 0.5 * 0.8 + 0.3 * 0.9 + 0.2 * 0.95  # means over clean and both severities: 0.86
    spread = (0.05 + 0.5 + 1.0 + 0.05 + 0.05 + 0.025 + 0.025) / 7  # std over severities of (s - clean)
    assert ders(clean, [s1, s2]) == pytest.approx(error / accuracy * math.exp(-spread))
    assert ders(clean, [s1, s2], lam=0.0) == pytest.approx(8.15 / 0.86)
    with pytest.raises(ValueError, match="corrupted: expected the metrics of at least one severity"):
        ders(clean, [])


def test_mce_and_mrr_equal_a_hand_computation():
    model = {
        "clean": _metrics(0.1),
        "corruptions": {
            "fog": {1: _metrics(0.2, a1=0.8), 2: _metrics(0.4, a1=0.6)},
            "debris": {1: _metrics(0.1), 2: _metrics(0.3)},
        },
    }
    reference = {
        "clean": _metrics(0.2),
        "corruptions": {
            "fog": {"1": _metrics(0.3), "2": _metrics(0.5)},  # string keys, as read back from JSON
            "debris": {"1": _metrics(0.2), "2": _metrics(0.2)},
        },
    }
    summary = robustness_summary(model, reference)
    assert summary["corruptions"]["fog"]["ce"] == pytest.approx(0.6 / 0.8)
    assert summary["corruptions"]["debris"]["ce"] == pytest.approx(0.4 / 0.4)
    assert summary["mce"] == pytest.approx((0.75 + 1.0) / 2)
    rr_fog = (0.8 + 0.6) / 2 / 0.9
    rr_debris = (0.9 + 0.7) / 2 / 0.9
    assert summary["corruptions"]["fog"]["rr"] == pytest.approx(rr_fog)
    assert summary["mrr"] == pytest.approx((rr_fog + rr_debris) / 2)
    assert summary["mean_abs_rel"] == pytest.approx((0.3 + 0.2) / 2)
    assert summary["mean_abs_rel_per_severity"] == pytest.approx({1: 0.15, 2: 0.35})
    des = robustness_summary(model, reference, error="des")  # RoboDepth's (abs_rel - a1 + 1) / 2
    assert des["corruptions"]["fog"]["ce"] == pytest.approx(
        ((0.2 - 0.8 + 1) / 2 + (0.4 - 0.6 + 1) / 2) / ((0.3 - 0.9 + 1) / 2 + (0.5 - 0.9 + 1) / 2)
    )
    assert robustness_summary(model)["mce"] is None
    assert corruption_error([0.1], [0.0]) is None and resilience_rate([0.5], 1.0) is None
    with pytest.raises(ValueError, match=r"reference: no result for 'fog' at severities \[2\]"):
        robustness_summary(model, {"clean": _metrics(0.2), "corruptions": {"fog": {1: _metrics(0.3)}}})
    with pytest.raises(ValueError, match="error: expected one of 'abs_rel', 'des', got 'rmse'"):
        robustness_summary(model, error="rmse")


def test_plot_needs_matplotlib_and_says_so(tmp_path, monkeypatch):
    summary = robustness_summary({"clean": _metrics(0.1), "corruptions": {"fog": {1: _metrics(0.2)}}})
    monkeypatch.setitem(sys.modules, "matplotlib", None)
    with pytest.raises(ImportError, match="the Abs-Rel plot needs matplotlib, which is not installed"):
        plot_robustness(summary, tmp_path / "p.png")
    assert not (tmp_path / "p.png").exists()


# -- the command line ----------------------------------------------------------------------------------------


def test_cli_on_a_scared_folder_uses_the_protocol_of_evaluate(tmp_path, checkpoint, capsys, monkeypatch):
    write_scared(tmp_path / "scared")
    data = ["--data", "scared", "--data-root", str(tmp_path / "scared")]
    assert evaluate("--checkpoint", str(checkpoint), *data, "--output", str(tmp_path / "eval.json")) == 0
    expected = json.loads((tmp_path / "eval.json").read_text())["metrics"]
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # the plot is optional
    out = tmp_path / "robust"
    assert (
        robustness(
            "--checkpoint",
            str(checkpoint),
            *data,
            "--corruptions",
            "bubbles",
            "--severities",
            "4",
            "--output-dir",
            str(out),
        )
        == 0
    )
    captured = capsys.readouterr()
    assert "plot skipped: the Abs-Rel plot needs matplotlib" in captured.err
    assert "| bubbles: occluded |" in captured.out and "| mean over corruptions |" in captured.out
    clean = json.loads((out / "clean.json").read_text())
    assert clean["metrics"]["abs_rel"] == pytest.approx(expected["abs_rel"], rel=1e-9)  # same frames, same protocol
    assert clean["max_depth"] == 150.0 and clean["corruption"] is None
    run = json.loads((out / "bubbles_s4.json").read_text())
    assert run["severity"] == 4 and run["metrics"]["occluded"]["num_pixels"] > 0
    assert run["metrics"]["visible"]["num_pixels"] + run["metrics"]["occluded"]["num_pixels"] == 2 * 28 * 40
    rows = list(csv.DictReader((out / "bubbles_s4.csv").open()))
    assert [r["frame_index"] for r in rows] == ["2", "3"] and all(int(r["occluded_num_valid"]) > 0 for r in rows)
    summary = json.loads((out / "summary.json").read_text())["summary"]
    assert summary["corruptions"]["bubbles"]["abs_rel"]["4"] == pytest.approx(run["metrics"]["abs_rel"])
    assert summary["mce"] is None and not (out / "abs_rel_vs_severity.png").exists()
    assert [r["corruption"] for r in csv.DictReader((out / "summary.csv").open())] == ["clean", "bubbles"]
    # existing reports are kept unless --overwrite
    before = (out / "summary.json").read_bytes()
    assert (
        robustness(
            "--checkpoint",
            str(checkpoint),
            *data,
            "--corruptions",
            "bubbles",
            "--severities",
            "4",
            "--output-dir",
            str(out),
        )
        == 2
    )
    assert "exists; pass --overwrite" in capsys.readouterr().err and (out / "summary.json").read_bytes() == before


@pytest.mark.slow
def test_cli_on_synthetic_data_with_a_reference(tmp_path, checkpoint, capsys):
    pytest.importorskip("matplotlib")
    out = tmp_path / "robust"
    assert (
        robustness(
            "--checkpoint",
            str(checkpoint),
            "--synthetic-frames",
            "4",
            "--corruptions",
            "fog,instrument",
            "--severities",
            "1",
            "3",
            "--reference",
            str(checkpoint),
            "--output-dir",
            str(out),
        )
        == 0
    )
    names = {p.name for p in out.iterdir()}
    assert {f"{c}_s{s}.{e}" for c in ("fog", "instrument") for s in (1, 3) for e in ("json", "csv")} <= names
    assert {"clean.json", "clean.csv", "summary.json", "summary.csv", "abs_rel_vs_severity.png"} <= names
    report = json.loads((out / "summary.json").read_text())
    summary = report["summary"]
    assert summary["mce"] == pytest.approx(1.0)  # against itself, on the same corrupted frames
    fog = report["results"]["corruptions"]["fog"]
    clean = report["results"]["clean"]["abs_rel"]
    assert summary["corruptions"]["fog"]["rr"] == pytest.approx(
        ((1 - fog["1"]["abs_rel"]) + (1 - fog["3"]["abs_rel"])) / 2 / (1 - clean)
    )
    assert summary["mders"] == pytest.approx(
        np.mean([summary["corruptions"][c]["ders"] for c in ("fog", "instrument")])
    )
    assert "clean_occluded" in report["results"]["corruptions"]["instrument"]["3"]
    assert "| fog |" in capsys.readouterr().out


@pytest.fixture(scope="module")
def small_checkpoint(tmp_path_factory) -> Path:
    """A 32x32 Monodepth2 checkpoint: another resolution than the `checkpoint` fixture's 64x64."""
    from selfsup_depth.config import config_to_dict
    from selfsup_depth.recipes import create_recipe

    recipe = create_recipe(
        "monodepth2", overrides={"height": 32, "width": 32, "scales": (0,), "encoder_weights": "none"}
    )
    state = {"recipe": "monodepth2", "config": config_to_dict(recipe.config_dict()), "model": recipe.state_dict()}
    return save_checkpoint(state, tmp_path_factory.mktemp("small") / "small.pt")


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--corruptions", "fgo"], "--corruptions: expected one of 'bleeding', "),
        (["--corruptions", "fog,smokey"], "got 'smokey' (did you mean 'smoke'?)"),
        (["--severities", "0"], "--severities: expected integers in 1..5, got 0"),
        (["--severities", "2", "6"], "--severities: expected integers in 1..5, got 6"),
        (["--checkpoint", "MISSING"], "--checkpoint: 'MISSING' does not exist"),
        (["--reference", "MISSING"], "--reference: 'MISSING' does not exist"),
        (["--reference", "SMALL"], "predicts at 32x32, the checkpoint at 64x64"),
        (["--data", "kitti"], "--data: expected one of"),
        (["--data", "scared", "--data-root", "/no/such/folder"], "'/no/such/folder' is not a folder"),
    ],
)
def test_cli_bad_inputs_say_what_and_write_nothing(tmp_path, checkpoint, small_checkpoint, capsys, extra, message):
    extra = [{"MISSING": str(tmp_path / "missing.pt"), "SMALL": str(small_checkpoint)}.get(a, a) for a in extra]
    message = message.replace("MISSING", str(tmp_path / "missing.pt"))
    out = tmp_path / "robust"
    assert (
        robustness(
            "--checkpoint",
            str(checkpoint),
            "--synthetic-frames",
            "4",
            "--corruptions",
            "fog",
            "--output-dir",
            str(out),
            *extra,
        )
        == 2
    )
    assert message in capsys.readouterr().err
    assert not out.exists()


def test_ders_of_a_model_with_no_accurate_pixel_is_infinite_not_a_division_by_zero():
    import math

    from selfsup_depth.evaluation.robustness_scores import ders

    far = {"abs_rel": 0.99, "sq_rel": 35.0, "rmse": 40.0, "rmse_log": 5.3, "a1": 0.0, "a2": 0.0, "a3": 0.0}
    assert ders(far, [far, far]) == math.inf
