"""The loss-term gradient monitor, the new collapse kinds and ``on_collapse``, checked against hand computations."""

from __future__ import annotations

import csv
import logging
import math
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from test_collapse import SaturatesAt
from test_recipes import TINY, BatchDataset
from torch import nn

from selfsup_depth.engine import TrainerConfig, train
from selfsup_depth.engine.collapse import CollapseMonitor, image_dependence, rim_ratio
from selfsup_depth.engine.gradients import LossGradientMonitor, term_gradient_stats
from selfsup_depth.engine.rollback import term_scales_of
from selfsup_depth.recipes import create_recipe
from selfsup_depth.recipes.schedules import da_schedule_factor


def _sigmoid_net() -> nn.Module:
    torch.manual_seed(0)
    return nn.Sequential(nn.Conv2d(3, 1, 3, padding=1), nn.Sigmoid())


def test_monitor_matches_the_analytic_gradient_of_a_mean_and_of_a_pixel_l1():
    net, monitor = _sigmoid_net(), LossGradientMonitor(every=1)
    with monitor.capture(net, lambda out: [out]) as outputs:
        disp = net(torch.rand(2, 3, 5, 6))
    n = disp.numel()
    target = torch.rand_like(disp)
    terms = {"mean": disp.mean(), "l1": (disp - target).abs().mean(), "off": disp.sum() * 0}
    stats = monitor.measure(terms, {"mean": 2.0, "l1": 0.5, "off": 0.0}, outputs)
    d = disp.detach().double().numpy()
    # d(2 mean)/dd = 2/n at every pixel: norm 2/sqrt(n); descent lowers every disparity: level -1
    assert stats["grad/mean"] == pytest.approx(2 / math.sqrt(n), rel=1e-6)
    assert stats["grad_logit/mean"] == pytest.approx(np.sqrt((((2 / n) * d * (1 - d)) ** 2).sum()), rel=1e-6)
    assert stats["level/mean"] == pytest.approx(-1.0)
    sign = np.sign(d - target.double().numpy())
    assert stats["grad/l1"] == pytest.approx(0.5 / math.sqrt(n), rel=1e-6)
    assert stats["level/l1"] == pytest.approx(-sign.sum() / n, rel=1e-6)
    assert "grad/off" not in stats  # weight 0: left out
    assert LossGradientMonitor.leading_term(stats) == "mean"


def test_monitor_keeps_the_graph_for_the_backward_pass_and_counts_every_output():
    net, monitor = _sigmoid_net(), LossGradientMonitor(every=3)
    assert [monitor.due(s) for s in (1, 3, 6)] == [False, True, True]
    with monitor.capture(net, lambda out: [out]) as outputs:
        a, b = net(torch.rand(1, 3, 4, 4)), net(torch.rand(1, 3, 4, 4))
    loss = a.mean()
    stats = monitor.measure({"a": loss}, {"a": 1.0}, outputs)
    loss.backward()  # the graph survived the monitor
    # b gets no gradient from a's term: it counts in the level's pixel count, not in the norm
    assert stats["grad/a"] == pytest.approx(1 / 4, rel=1e-6)
    assert stats["level/a"] == pytest.approx(-1 / (0.25 * math.sqrt(32)), rel=1e-6)  # sum of g is 16 x 1/16
    assert term_gradient_stats([None], [b]) == {"grad": 0.0, "grad_logit": 0.0, "level": 0.0}
    with pytest.raises(ValueError, match="every"):
        LossGradientMonitor(every=-1)


def test_trainer_logs_each_terms_gradient_for_an_mdass_recipe(tmp_path):
    torch.manual_seed(0)
    overrides = {**TINY, "batch_size": 2, "nmf_k": 2, "vgg_block": 3, "vgg_weights": "none", "nmf_iters": 5}
    recipe = create_recipe("mdass", overrides=overrides)
    config = TrainerConfig(
        run_dir=str(tmp_path / "run"), epochs=1, max_steps=2, num_workers=0, progress=False, log_every=1,
        grad_monitor_every=2,
    )  # fmt: skip
    train(recipe, BatchDataset(4), config)
    with (tmp_path / "run" / "log.csv").open(newline="") as handle:
        rows = list(csv.DictReader(handle))
    for term in ("reprojection", "smoothness", "mask_depth", "mask_smoothness", "semantic"):
        assert rows[0][f"main/grad/{term}"] == ""  # step 1 is not measured
        assert float(rows[1][f"main/grad_logit/{term}"]) > 0
        assert -1 <= float(rows[1][f"main/level/{term}"]) <= 1
    assert "flow/grad/registration" not in rows[1]  # the flow phase does not train depth
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
    import loss_gradients

    text = loss_gradients.table(rows)
    lines = text.splitlines()
    assert len(lines) == 3 and lines[2].startswith("| 2 |")  # the header, its rule, the one measured step
    assert "`mask_depth`" in lines[0] and f"{float(rows[1]['main/grad_logit/mask_depth']):.1e}" in lines[2]


def test_eq2_in_depth_units_sends_a_gradient_that_grows_with_depth_and_the_log_form_does_not():
    """The mechanism measured on the sinus clip: the plain L1's logit gradient is about D times the log form's."""
    from selfsup_depth.losses.depth import masked_depth_l1

    def logit_gradient(depth_level: float, normalise: str) -> float:
        logit = torch.full((1, 1, 8, 8), math.log(1 / (depth_level * 10.0) / (1 - 1 / (depth_level * 10.0))))
        logit.requires_grad_(True)
        disp = torch.sigmoid(logit)
        depth = 1 / (1 / 150 + (10 - 1 / 150) * disp)
        label = depth.detach() * 1.1
        masked_depth_l1(depth, label, torch.ones_like(depth), normalise=normalise).backward()
        return float(logit.grad.abs().sum())

    near, far = logit_gradient(0.2, "none"), logit_gradient(20.0, "none")
    assert far / near > 50  # about 100x for 100x the depth
    log_near, log_far = logit_gradient(0.2, "log"), logit_gradient(20.0, "log")
    assert log_far / log_near < 2 and max(log_near, log_far) <= 1.0 + 1e-6  # at most the weight, at every depth


def test_da_schedule_factors_and_the_recipe_total_weights_follow_the_progress():
    assert [da_schedule_factor("constant", p) for p in (0, 1)] == [1.0, 1.0]
    assert [da_schedule_factor("jdacs", p) for p in (0.0, 0.1, 0.25, 0.35, 0.4)] == [1 / 16, 1 / 8, 1 / 4, 1 / 2, 1.0]
    assert da_schedule_factor("ramp", 0.45, (0.3, 0.6)) == pytest.approx(0.5)
    recipe = create_recipe(
        "mdass", overrides={**TINY, "use_semantic": False, "da_schedule": "ramp", "da_ramp": (0.2, 0.6)}
    )
    assert recipe.total_weights()["mask_depth"] == pytest.approx(0.01)  # outside training: full weight
    recipe.set_progress(40, 100)
    assert recipe.total_weights()["mask_depth"] == pytest.approx(0.005)
    recipe.term_scales = {"mask_depth": 0.1}
    assert recipe.total_weights()["mask_depth"] == pytest.approx(0.0005)
    with pytest.raises(ValueError, match="da_ramp"):
        create_recipe("mdass", overrides={**TINY, "use_semantic": False, "da_ramp": (0.6, 0.2)})
    with pytest.raises(ValueError, match="da_schedule"):
        create_recipe("mdass", overrides={**TINY, "use_semantic": False, "da_schedule": "linear"})


def test_image_dependence_is_zero_for_one_map_repeated_and_as_numpy_computes_it():
    gen = torch.Generator().manual_seed(0)
    same = (torch.rand(1, 1, 6, 7, generator=gen) + 0.5).expand(3, 1, 6, 7)
    assert image_dependence(same) == pytest.approx(0.0, abs=1e-12)
    depth = torch.rand(3, 1, 6, 7, generator=gen) + 0.5
    n = np.log(depth.double().numpy()).reshape(3, -1)
    n = n - n.mean(axis=1, keepdims=True)
    assert image_dependence(depth) == pytest.approx(((n - n.mean(0)) ** 2).sum() / (n**2).sum(), rel=1e-6)
    assert math.isnan(image_dependence(depth[:1]))  # one image: no comparison


def test_rim_ratio_is_large_for_a_far_rim_and_near_interior():
    depth = torch.full((2, 1, 32, 32), 0.2)
    depth[..., :3, :] = depth[..., -3:, :] = depth[..., :, :3] = depth[..., :, -3:] = 10.0
    assert rim_ratio(depth) == pytest.approx(50.0)
    assert rim_ratio(torch.full((2, 1, 32, 32), 3.0)) == pytest.approx(1.0)


def test_detector_reports_a_split_map_and_an_image_ignoring_one_at_their_scale():
    monitor = CollapseMonitor(0.1, 150.0, scales="all")
    ramp = torch.linspace(0.5, 5, 64).reshape(1, 1, 8, 8)
    healthy = torch.cat([ramp, ramp.transpose(-1, -2)])
    split = healthy.clone()
    split[:, :, :3] = 0.1  # 3/8 of the rows piled at min_depth: the split failure
    assert CollapseMonitor(0.1, 150.0).update(7, {0: healthy, 3: split}) is None  # the default: scale 0 only
    event = monitor.update(7, {0: healthy, 3: split})
    assert (event.step, event.kind, event.scale) == (7, "split", 3)
    assert event.cap_fraction == pytest.approx(3 / 8) and "scale 3" in event.message()
    assert monitor.update(8, {0: healthy, 3: healthy}) is None  # recovered
    ignored = monitor.update(9, {0: ramp.expand(2, 1, 8, 8).clone()})
    assert (ignored.kind, ignored.dependence) == ("image_ignored", pytest.approx(0.0, abs=1e-12))
    assert CollapseMonitor(0.1, 150.0).update(1, ramp) is None  # a batch of one is never "image ignored"


def _collapsing_monodepth2(tmp_path, on_collapse: str, steps: int = 16):
    torch.manual_seed(0)
    recipe = create_recipe("monodepth2", overrides={**TINY, "batch_size": 2, "learning_rate": 1e-6})
    SaturatesAt(recipe, step=13)
    config = TrainerConfig(
        run_dir=str(tmp_path / on_collapse), epochs=1, max_steps=steps, num_workers=0, progress=False,
        log_every=1, grad_monitor_every=1, on_collapse=on_collapse, rollback_every=5, collapse_dependence=0.0,
    )  # fmt: skip
    return recipe, train(recipe, BatchDataset(2 * steps), config)  # one epoch: one checkpoint


def test_on_collapse_stop_ends_the_run_at_the_collapse(tmp_path):
    _, result = _collapsing_monodepth2(tmp_path, "stop")
    assert result.stop_reason == "collapse" and result.global_step == 13
    assert [(e.step, e.kind) for e in result.collapse_events] == [(13, "at_max_depth")]


def test_on_collapse_rollback_restores_a_model_made_to_collapse_and_turns_the_named_term_down(tmp_path, caplog):
    with caplog.at_level(logging.WARNING, logger="selfsup_depth.engine.rollback"):
        recipe, result = _collapsing_monodepth2(tmp_path, "rollback")
    assert result.global_step == 16 and [e.step for e in result.collapse_events] == [13]
    from selfsup_depth.checkpoint import load_checkpoint

    actions = load_checkpoint(result.checkpoint)["collapse_monitor"]["actions"]
    assert [(a["action"], a["step"], a["restored_step"], a["term"]) for a in actions] == [
        ("rollback", 13, 5, "smoothness")  # the older of the snapshots at 5 and 10; Monodepth2's only other term
    ]
    assert recipe.term_scales == {"smoothness": pytest.approx(0.1)}
    assert any("restored the networks and optimisers of step 5" in r.getMessage() for r in caplog.records)
    recipe.eval()
    with torch.no_grad():
        depth = recipe.predict_depth(torch.rand(2, 3, TINY["height"], TINY["width"]))
    assert torch.isfinite(depth).all() and float(depth.std() / depth.mean()) > 1e-3  # finite and not flat
    assert float((depth > 0.99 * recipe.config.max_depth).float().mean()) < 0.5  # not at the cap
    assert term_scales_of(actions) == {"smoothness": pytest.approx(0.1)}


def test_on_collapse_refuses_unknown_choices():
    with pytest.raises(ValueError, match="on_collapse"):
        TrainerConfig(on_collapse="ignore")
    with pytest.raises(ValueError, match="rollback_factor"):
        TrainerConfig(rollback_factor=1.5)


class SplitsAt:
    """From the given call on, DepthNet's full-resolution disparity is 1 (depth at min_depth) in its top half."""

    def __init__(self, network, step):
        self.step, self.calls = step, 0
        network.register_forward_hook(self)

    def __call__(self, module, args, output):
        self.calls += 1
        if self.calls < self.step:
            return output
        disp = output["disp_0"].clone()
        disp[..., : disp.shape[-2] // 2, :] = 1.0
        return {**output, "disp_0": disp}


def test_the_detector_reports_a_run_made_to_split_with_its_step(tmp_path):
    torch.manual_seed(0)
    recipe = create_recipe("monodepth2", overrides={**TINY, "batch_size": 2, "learning_rate": 1e-6})
    SplitsAt(recipe.networks["depth"], step=4)
    config = TrainerConfig(
        run_dir=str(tmp_path / "run"), epochs=3, max_steps=6, num_workers=0, progress=False, log_every=1,
        collapse_dependence=0.0,
    )  # fmt: skip
    result = train(recipe, BatchDataset(4), config)
    assert [(e.step, e.kind, e.scale) for e in result.collapse_events] == [(4, "split", 0)]
    assert result.collapse_events[0].cap_fraction == pytest.approx(0.5)
