"""The collapse detector: flat or capped training depth is reported at the step it happens."""

from __future__ import annotations

import csv
import logging

import numpy as np
import pytest
import torch
from test_recipes import TINY, BatchDataset

from selfsup_depth.engine import TrainerConfig, train
from selfsup_depth.engine.collapse import CollapseMonitor, depth_cap_fraction, depth_spread
from selfsup_depth.recipes import create_recipe


def test_depth_spread_is_std_over_mean_inside_the_mask_as_numpy_computes_it():
    gen = torch.Generator().manual_seed(0)
    depth = torch.rand(3, 1, 6, 7, generator=gen) * 20 + 5
    mask = (torch.rand(3, 1, 6, 7, generator=gen) > 0.3).float()
    got = depth_spread(depth, mask)
    for b in range(3):
        values = depth[b, 0].numpy()[mask[b, 0].numpy() > 0.5]
        assert got[b].item() == pytest.approx(values.std(ddof=1) / values.mean(), rel=1e-5)
    assert depth_spread(torch.full((2, 1, 4, 4), 7.0)).tolist() == [0.0, 0.0]
    # scale-free: the ratio has no unit
    assert torch.allclose(depth_spread(depth * 1000, mask), got, rtol=1e-5)


def test_cap_fraction_counts_pixels_within_one_percent_of_each_cap():
    depth = torch.tensor([[[[150.0, 149.0, 148.0, 0.1], [0.1005, 0.2, 50.0, 150.0]]]])
    at_max, at_min = depth_cap_fraction(depth, 0.1, 150.0)
    assert at_max.item() == pytest.approx(3 / 8)  # 150, 149 and 150 (148.5 is the 1 % line)
    assert at_min.item() == pytest.approx(2 / 8)  # 0.1 and 0.1005


def test_monitor_reports_a_collapse_once_when_it_starts_and_again_after_a_recovery():
    monitor = CollapseMonitor(0.1, 150.0)
    ramp = torch.linspace(5, 50, 64).reshape(1, 1, 8, 8)
    healthy = torch.cat([ramp, ramp.transpose(-1, -2)])  # two images, two different maps
    flat = torch.full((2, 1, 8, 8), 42.0) + 1e-6 * torch.rand(2, 1, 8, 8)
    assert monitor.update(1, healthy) is None
    event = monitor.update(2, flat)
    assert (event.step, event.kind) == (2, "flat") and event.spread < 1e-5
    assert monitor.update(3, flat) is None  # still collapsed: reported once
    assert monitor.update(4, healthy) is None and not monitor.collapsed
    capped = monitor.update(5, torch.full((2, 1, 8, 8), 149.9))
    assert (capped.step, capped.kind, capped.cap_fraction) == (5, "at_max_depth", 1.0)
    assert [e.step for e in monitor.events] == [2, 5]
    restored = CollapseMonitor(0.1, 150.0)
    restored.load_state_dict(monitor.state_dict())
    assert restored.events == monitor.events and restored.collapsed


@pytest.mark.parametrize("bad", [{"spread_threshold": -1.0}, {"cap_fraction": 0.0}, {"cap_fraction": 1.5}])
def test_monitor_refuses_bad_thresholds(bad):
    with pytest.raises(ValueError, match=next(iter(bad))):
        CollapseMonitor(0.1, 150.0, **bad)


class SaturatesAt:
    """Makes DepthNet's disparity sigmoid saturate at 0 (depth at max_depth) from the given step on."""

    def __init__(self, recipe, step):
        self.recipe, self.step, self.calls = recipe, step, 0
        recipe.register_forward_pre_hook(self)

    def __call__(self, module, args):
        self.calls += 1
        if self.calls == self.step:
            with torch.no_grad():
                for name, parameter in module.networks["depth"].named_parameters():
                    if name.startswith("decoder") and name.endswith("bias"):
                        parameter.fill_(-1e4)  # every decoder output, the disparity heads included


def test_a_model_made_to_saturate_is_reported_at_the_step_it_happens(tmp_path, caplog):
    torch.manual_seed(0)
    recipe = create_recipe("monodepth2", overrides={**TINY, "batch_size": 2, "learning_rate": 1e-6})
    SaturatesAt(recipe, step=3)
    config = TrainerConfig(
        run_dir=str(tmp_path / "run"), epochs=3, max_steps=5, num_workers=0, progress=False, log_every=1
    )
    with caplog.at_level(logging.WARNING, logger="selfsup_depth.engine.collapse"):
        result = train(recipe, BatchDataset(4), config)
    assert [(e.step, e.kind) for e in result.collapse_events] == [(3, "at_max_depth")]
    warnings = [r.getMessage() for r in caplog.records if "depth collapse" in r.getMessage()]
    assert len(warnings) == 1 and "step 3" in warnings[0] and "max_depth" in warnings[0]
    with (tmp_path / "run" / "log.csv").open(newline="") as handle:
        rows = list(csv.DictReader(handle))
    at_max = [float(r["monitor/at_max_depth"]) for r in rows]
    assert at_max[:2] == [0.0, 0.0] and all(v == 1.0 for v in at_max[2:])
    spreads = np.array([float(r["monitor/depth_spread"]) for r in rows])
    assert (spreads[:2] > 1e-3).all()  # the untrained network is not flat


def test_an_untrained_network_is_not_called_collapsed(tmp_path):
    torch.manual_seed(1)
    recipe = create_recipe("monodepth2", overrides={**TINY, "batch_size": 2})
    config = TrainerConfig(
        run_dir=str(tmp_path / "run"), epochs=1, max_steps=2, num_workers=0, progress=False, log_every=1
    )
    result = train(recipe, BatchDataset(4), config)
    assert result.collapse_events == []
