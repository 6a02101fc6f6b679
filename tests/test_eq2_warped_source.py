"""Eq. 2 as the paper writes it: the masked-target depth against D'_s, each source depth moved into the target view.

With the synthetic lumen's ground-truth depth and pose, D'_s must reproduce the target's ground
truth; in the recipe, the Eq. 2 gradient must reach the masked-target branch only.
"""

from __future__ import annotations

import pytest
import torch

from selfsup_depth.data import SyntheticTrainingDataset
from selfsup_depth.data.synthetic import SyntheticLumenDataset
from selfsup_depth.losses import source_depth_to_target
from selfsup_depth.recipes import MaskAugmentation, MDASSConfig, create_recipe

SIZE = (64, 80)


@pytest.fixture(scope="module")
def lumen():
    """The target frame 2 of a 5-frame synthetic sequence, with both neighbours' depths and the true poses."""
    frames = SyntheticLumenDataset(1, 5, SIZE, seed=0)
    target, previous, following = frames[1], frames[0], frames[2]  # sample i holds frame i + 1
    as_map = lambda depth: depth.reshape(1, 1, *SIZE).float()  # noqa: E731
    return {
        "depth": as_map(target["depth"]),
        "K": target["K"][None].float(),
        "sources": {
            -1: (as_map(previous["depth"]), target["T_prev_from_tgt"][None]),
            1: (as_map(following["depth"]), target["T_next_from_tgt"][None]),
        },
    }


def test_the_paper_s_eq2_is_the_default():
    assert MDASSConfig().da_pseudo_label == "warped_source"
    assert set(MaskAugmentation.PSEUDO_LABELS) == {"warped_source", "unmasked"}


@pytest.mark.parametrize("source", [-1, 1])
def test_ground_truth_source_depth_moved_into_the_target_view_is_the_target_depth(lumen, source):
    source_depth, T = lumen["sources"][source]
    moved, valid = source_depth_to_target(source_depth, lumen["depth"], T, lumen["K"])
    covered = valid > 0
    assert covered.float().mean() > 0.5  # most of the target is seen from the neighbour
    relative = ((moved - lumen["depth"]).abs() / lumen["depth"])[covered]
    assert relative.median() < 0.01
    # Sampling the raw source depth instead (no change of camera) is off by the forward motion.
    raw = ((source_depth - lumen["depth"]).abs() / lumen["depth"]).median()
    assert raw > 5 * relative.median()


def eq2_outputs(lumen, masked_depth, keep=None, sources=(-1, 1)):
    """The outputs the warped-source mode reads, filled with ground truth."""
    return {
        "masked_depth": {0: masked_depth},
        "depth": {0: lumen["depth"]},
        "keep_mask": torch.ones_like(lumen["depth"]) if keep is None else keep,
        "source_depth": {f: {0: lumen["sources"][f][0]} for f in sources},
        "T_src_from_tgt": {f: lumen["sources"][f][1] for f in sources},
    }


def lumen_recipe(frame_ids=(0, -1, 1), da_normalise="none"):
    """An M-DASS recipe with Eq. 2 in depth units by default (as printed), so that costs read in mm."""
    return create_recipe(
        "mdass",
        overrides={
            "height": SIZE[0],
            "width": SIZE[1],
            "scales": (0,),
            "frame_ids": frame_ids,
            "use_semantic": False,
            "encoder_weights": "none",
            "da_normalise": da_normalise,
        },
    )


def test_the_recipe_s_eq2_with_ground_truth_is_near_zero(lumen):
    recipe = lumen_recipe()
    da = recipe.addon("mask_augmentation")
    batch = {"K": {0: lumen["K"]}, "color": {0: {0: torch.zeros(1, 3, *SIZE)}}}
    eq2 = lambda outputs: float(da._warped_source_mask_depth(recipe, batch, outputs, 0))  # noqa: E731
    depth = lumen["depth"]
    assert eq2(eq2_outputs(lumen, depth)) < 0.01 * float(depth.median())
    # A masked prediction 10 % too far costs about 10 % of the depth over the pixels counted.
    assert eq2(eq2_outputs(lumen, 1.1 * depth)) == pytest.approx(0.1 * float(depth.mean()), rel=0.1)

    # The default, scale-invariant Eq. 2: zero with the truth and with the truth 10 % too far
    # everywhere (a level it leaves free), not zero for a wrong shape.
    invariant = lumen_recipe(da_normalise="scale_invariant").addon("mask_augmentation")
    eq2_si = lambda outputs: float(invariant._warped_source_mask_depth(recipe, batch, outputs, 0))  # noqa: E731
    assert eq2_si(eq2_outputs(lumen, depth)) < 0.01 and eq2_si(eq2_outputs(lumen, 1.1 * depth)) < 0.01
    assert eq2_si(eq2_outputs(lumen, depth**1.2)) > 0.05

    # Pixels outside M_t never count: wrong values there change nothing.
    keep = torch.ones_like(depth)
    keep[..., 20:40, 30:50] = 0
    wrong = depth.clone()
    wrong[keep == 0] = 1e4
    assert eq2(eq2_outputs(lumen, wrong, keep)) == pytest.approx(eq2(eq2_outputs(lumen, depth, keep)), rel=1e-6)


def test_pixels_a_source_does_not_see_are_left_out(lumen):
    recipe = lumen_recipe(frame_ids=(0, 1))  # the next frame: the camera moves in, the border leaves its view
    da = recipe.addon("mask_augmentation")
    batch = {"K": {0: lumen["K"]}, "color": {0: {0: torch.zeros(1, 3, *SIZE)}}}
    depth = lumen["depth"]
    source_depth, T = lumen["sources"][1]
    unseen = source_depth_to_target(source_depth, depth, T, lumen["K"])[1] == 0
    assert 0.05 < unseen.float().mean() < 0.5
    wrong = depth.clone()
    wrong[unseen] = 1e4
    values = [
        float(da._warped_source_mask_depth(recipe, batch, eq2_outputs(lumen, d, sources=(1,)), 0))
        for d in (depth, wrong)
    ]
    assert values[1] == pytest.approx(values[0], rel=1e-6) and values[0] < 0.01 * float(depth.median())


def synthetic_batch(batch_size=2):
    samples = SyntheticTrainingDataset(1, 4, (64, 64), num_scales=2)
    return torch.utils.data.default_collate([samples[i] for i in range(batch_size)])


def eq2_on_a_synthetic_batch(da_scales: str):
    """A two-scale DA-only M-DASS recipe, its outputs on `synthetic_batch` and its Eq. 2 term."""
    torch.manual_seed(0)
    overrides = {"height": 64, "width": 64, "scales": (0, 1), "use_semantic": False, "encoder_weights": "none"}
    recipe = create_recipe("mdass", overrides={**overrides, "da_scales": da_scales})
    recipe.train_phase("main")
    batch = synthetic_batch()
    outputs = recipe(batch, "main")
    return recipe, outputs, recipe.addon("mask_augmentation").loss_terms(recipe, batch, outputs)["mask_depth"]


def test_the_eq2_gradient_reaches_only_the_masked_target_branch():
    # the default, stated: every scale's masked depth gets Eq. 2's gradient
    recipe, outputs, eq2 = eq2_on_a_synthetic_batch("all")
    assert eq2 > 0
    # The sources' depths are predicted without a graph; the pose and the unmasked depth get nothing.
    assert all(not d.requires_grad for scales in outputs["source_depth"].values() for d in scales.values())
    branches = {
        "pose": [outputs["T_src_from_tgt"][f] for f in recipe.source_ids()],
        "unmasked depth": [outputs["depth"][s] for s in recipe.config.scales],
        "masked depth": [outputs["masked_depth"][s] for s in recipe.config.scales],
    }
    grads = {
        name: torch.autograd.grad(eq2, tensors, retain_graph=True, allow_unused=True)
        for name, tensors in branches.items()
    }
    assert all(g is None for g in grads["pose"] + grads["unmasked depth"])
    assert all(g is not None and g.abs().sum() > 0 for g in grads["masked depth"])
    pose_grads = torch.autograd.grad(
        eq2, list(recipe.networks["pose"].parameters()), retain_graph=True, allow_unused=True
    )
    assert all(g is None or not g.any() for g in pose_grads)
    depth_grads = torch.autograd.grad(eq2, list(recipe.networks["depth"].parameters()), allow_unused=True)
    assert any(g is not None and g.abs().sum() > 0 for g in depth_grads)


def test_the_paper_s_pseudo_label_differs_from_the_unmasked_variant():
    overrides = {"height": 64, "width": 64, "scales": (0,), "use_semantic": False, "encoder_weights": "none"}
    batch = synthetic_batch()
    values = {}
    for mode in ("warped_source", "unmasked"):
        torch.manual_seed(0)
        recipe = create_recipe("mdass", overrides={**overrides, "da_pseudo_label": mode}).eval()
        torch.manual_seed(1)  # the same mask placement
        with torch.no_grad():
            outputs = recipe(batch, "main")
            values[mode] = float(recipe.losses(batch, outputs, "main")["mask_depth"])
        assert ("source_depth" in outputs) == (mode == "warped_source")
    assert values["warped_source"] != pytest.approx(values["unmasked"], rel=1e-3)


def test_eq2_with_da_scales_finest_reaches_only_the_full_resolution_depth():
    _, outputs, eq2 = eq2_on_a_synthetic_batch("finest")
    fine, coarse = torch.autograd.grad(eq2, [outputs["masked_depth"][0], outputs["masked_depth"][1]], allow_unused=True)
    assert fine is not None and fine.abs().sum() > 0 and coarse is None
