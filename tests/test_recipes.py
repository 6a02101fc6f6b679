import math

import pytest
import torch

from selfsup_depth.geometry import intrinsics_for_scale
from selfsup_depth.recipes import PRESETS, RECIPES, create_recipe, resolve_config

H, W = 64, 64
TINY = {"height": H, "width": W, "scales": (0, 1)}


def smooth_frames(batch, seed):
    gen = torch.Generator().manual_seed(seed)
    coarse = torch.rand(batch, 3, 8, 8, generator=gen)
    return torch.nn.functional.interpolate(coarse, size=(H, W), mode="bilinear", align_corners=False)


def make_batch(batch=2):
    """A fixed batch whose sources are shifted copies of the target, so the losses have signal."""
    target = smooth_frames(batch, 0)
    frames = {0: target, -1: torch.roll(target, 1, dims=-1), 1: torch.roll(target, -1, dims=-1)}
    color = {
        f: {s: torch.nn.functional.interpolate(x, scale_factor=0.5**s, mode="area") if s else x for s in range(2)}
        for f, x in frames.items()
    }
    K_norm = torch.tensor([[0.82, 0, 0.5], [0, 1.02, 0.5], [0, 0, 1.0]])
    K = {s: intrinsics_for_scale(K_norm, H, W, s).expand(batch, 3, 3) for s in range(2)}
    return {"color": color, "color_aug": color, "K": K}


def train_steps(recipe, batch, steps, lr=1e-3):
    optimizers = {p: torch.optim.Adam(recipe.phase_parameters(p), lr=lr) for p in recipe.phases}
    history = []
    for _ in range(steps):
        for phase in recipe.phases:
            recipe.train_phase(phase)
            terms = recipe.losses(batch, recipe(batch, phase), phase)
            optimizers[phase].zero_grad(set_to_none=True)
            terms["total"].backward()
            optimizers[phase].step()
            history.append((phase, {k: v.item() for k, v in terms.items()}))
    return history


CASES = [
    ("monodepth2", {}),
    ("af_sfmlearner", {}),
    ("af_sfmlearner", {"stage": "stage_one"}),
    ("af_sfmlearner", {"stage": "stage_two"}),
    ("mdass", {"vgg_block": 3}),
]


@pytest.mark.parametrize(("name", "overrides"), CASES, ids=[f"{n}-{o.get('stage', '')}" for n, o in CASES])
def test_loss_terms_finite_and_total_falls(name, overrides):
    torch.manual_seed(0)
    recipe = create_recipe(name, overrides={**TINY, **overrides})
    batch = make_batch()
    history = train_steps(recipe, batch, steps=2)
    for _, terms in history:
        assert all(math.isfinite(v) for v in terms.values()), terms
    # Each phase's own steps lower its own total (in a two-phase recipe the other phase moves the
    # flow phase's target, the calibrated image, so the two are stepped apart here).
    for phase in recipe.phases:
        optimizer = torch.optim.Adam(recipe.phase_parameters(phase), lr=1e-4)
        totals = []
        for _ in range(4):
            recipe.train_phase(phase)
            total = recipe.losses(batch, recipe(batch, phase), phase)["total"]
            optimizer.zero_grad(set_to_none=True)
            total.backward()
            optimizer.step()
            totals.append(total.item())
        assert totals[-1] < totals[0], f"{name} {phase}: total did not fall: {totals}"


def trainable_networks_with_grad(recipe, phase):
    recipe.train_phase(phase)
    batch = make_batch(1)
    for p in recipe.parameters():
        p.grad = None
    recipe.losses(batch, recipe(batch, phase), phase)["total"].backward()
    return {
        name: any(p.grad is not None and p.grad.abs().sum() > 0 for p in net.parameters())
        for name, net in recipe.networks.items()
    }


def test_gradients_reach_every_trainable_network_and_no_frozen_one():
    torch.manual_seed(0)
    recipe = create_recipe("mdass", overrides={**TINY, "vgg_block": 3})
    main = trainable_networks_with_grad(recipe, "main")
    assert main == {"depth": True, "pose": True, "position": False, "transform": True, "vgg": False}
    flow = trainable_networks_with_grad(recipe, "flow")
    assert flow == {"depth": False, "pose": False, "position": True, "transform": False, "vgg": False}
    ids = {id(p) for p in recipe.phase_parameters("main")}
    assert not ids & {id(p) for p in recipe.networks["position"].parameters()}
    assert not ids & {id(p) for p in recipe.networks["vgg"].parameters()}

    stage_two = create_recipe("af_sfmlearner", overrides={**TINY, "stage": "stage_two"})
    assert stage_two.phases == ("main",)
    assert trainable_networks_with_grad(stage_two, "main")["position"] is False
    assert all(not p.requires_grad for p in stage_two.networks["position"].parameters())


def test_semantic_pseudo_labels_carry_no_gradient_but_depth_gets_one():
    torch.manual_seed(0)
    recipe = create_recipe("mdass", overrides={**TINY, "vgg_block": 3, "use_mask_augmentation": False})
    recipe.train_phase("main")
    batch = make_batch(1)
    outputs = recipe(batch, "main")
    assert all(not s.requires_grad for s in outputs["segmentation"].values())
    semantic = recipe.losses(batch, outputs, "main")["semantic"]
    grads = torch.autograd.grad(semantic, list(recipe.networks["depth"].parameters()), allow_unused=True)
    assert any(g is not None and g.abs().sum() > 0 for g in grads)


@pytest.mark.parametrize("preset", sorted(PRESETS))
def test_presets_switch_exactly_the_documented_terms(preset):
    torch.manual_seed(0)
    config = resolve_config("mdass", preset=preset, overrides={**TINY, "vgg_block": 3})
    assert config.epochs == (30 if preset == "3" else 20)
    recipe = create_recipe("mdass", preset=preset, overrides={**TINY, "vgg_block": 3})
    batch = make_batch(1)
    recipe.train_phase("main")
    terms = recipe.losses(batch, recipe(batch, "main"), "main")
    af_terms = {"reprojection", "transform_constraint", "transform_smoothness", "smoothness", "total"}
    expected = set(af_terms)
    if PRESETS[preset]["use_mask_augmentation"]:
        expected |= {"mask_depth", "mask_smoothness"}
    if PRESETS[preset]["use_semantic"]:
        expected |= {"semantic"}
        assert recipe.clusterer.k == PRESETS[preset]["nmf_k"]
    assert set(terms) == expected


def test_preset_one_is_the_af_sfmlearner_baseline():
    torch.manual_seed(0)
    baseline = create_recipe("mdass", preset="1", overrides=TINY)
    torch.manual_seed(0)
    af = create_recipe("af_sfmlearner", overrides=TINY)
    batch = make_batch(1)
    torch.manual_seed(1)
    ours = baseline.losses(batch, baseline(batch, "main"), "main")
    torch.manual_seed(1)
    theirs = af.losses(batch, af(batch, "main"), "main")
    assert ours.keys() == theirs.keys()
    for key in ours:
        torch.testing.assert_close(ours[key], theirs[key])


def test_published_defaults():
    md2, af, mdass = (RECIPES[n].config_class() for n in ("monodepth2", "af_sfmlearner", "mdass"))
    assert (md2.disparity_smoothness, md2.pose_output_scale, md2.normalize) == (1e-3, 0.01, "monodepth2")
    assert (af.height, af.width, af.min_depth, af.max_depth) == (256, 320, 0.1, 150.0)
    assert (af.learning_rate, af.scheduler_step_size, af.epochs, af.batch_size) == (1e-4, 10, 20, 12)
    assert (af.disparity_smoothness, af.position_smoothness, af.transform_constraint, af.transform_smoothness) == (
        1e-4, 1e-3, 0.01, 0.01,
    )
    assert (af.pose_output_scale, af.normalize) == (0.001, None)
    assert (mdass.use_mask_augmentation, mdass.use_semantic, mdass.nmf_k, mdass.mask_size) == (True, True, 4, (0.25, 0.25))


def test_predict_depth_is_in_range():
    recipe = create_recipe("monodepth2", overrides=TINY)
    recipe.eval()
    depth = recipe.predict_depth(make_batch(1)["color"][0][0])
    assert depth.shape == (1, 1, H, W)
    assert float(depth.min()) >= 0.1 - 1e-6 and float(depth.max()) <= 150.0 + 1e-3


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"name": "monodepth3"}, r"recipe: expected one of .* did you mean 'monodepth2'"),
        ({"name": "mdass", "preset": "7"}, "preset of mdass"),
        ({"name": "af_sfmlearner", "preset": "1"}, "preset of af_sfmlearner"),
        ({"name": "mdass", "overrides": {"nmf_kk": 3}}, "did you mean 'nmf_k'"),
        ({"name": "af_sfmlearner", "overrides": {"stage": "stage_three"}}, "stage"),
        ({"name": "mdass", "overrides": {"da_pseudo_label": "warped"}}, "da_pseudo_label"),
    ],
)
def test_bad_recipe_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        create_recipe(**kwargs)


def test_da_joint_forward_is_one_depth_pass_with_the_same_outputs_as_two():
    """Joint (one batch of 2B) and separate DepthNet passes agree where batch norm uses running statistics."""
    overrides = {**TINY, "use_semantic": False}
    torch.manual_seed(0)
    joint = create_recipe("mdass", overrides={**overrides, "da_joint_forward": True})
    separate = create_recipe("mdass", overrides={**overrides, "da_joint_forward": False})
    separate.load_state_dict(joint.state_dict())
    batch = make_batch(2)
    calls = []
    joint.networks["depth"].register_forward_hook(lambda module, args, out: calls.append(args[0].shape[0]))
    outputs = {}
    for name, recipe in (("joint", joint), ("separate", separate)):
        recipe.eval()  # running statistics: the two ways must then compute the same thing
        torch.manual_seed(3)  # the same mask placement
        with torch.no_grad():
            outputs[name] = recipe(batch, "main")
    assert calls == [4]  # target and masked target together
    for key in ("disp", "masked_disp", "masked_depth"):
        for s in TINY["scales"]:
            torch.testing.assert_close(outputs["joint"][key][s], outputs["separate"][key][s], rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(outputs["joint"]["keep_mask"], outputs["separate"]["keep_mask"])
    assert outputs["joint"]["keep_mask"].min() == 0  # a rectangle was masked


def test_mask_out_of_view_restricts_the_reprojection_mean_to_in_view_pixels():
    torch.manual_seed(0)
    batch = make_batch()
    recipe = create_recipe("af_sfmlearner", overrides={**TINY, "mask_out_of_view": True}).eval()
    with torch.no_grad():
        out = recipe(batch, "main")
    # A pose that moves the camera sideways pushes the left columns out of the source's view.
    shift = torch.eye(4).expand(2, 4, 4).clone()
    shift[:, 0, 3] = 0.5 * out["depth"][0].mean()
    out["T_src_from_tgt"] = dict.fromkeys(recipe.source_ids(), shift)
    out.update(recipe.warp_sources(batch, out["depth"], out["T_src_from_tgt"]))
    for s in recipe.config.scales:
        for f in recipe.source_ids():
            valid = out["valid"][s][f]
            assert 0 < valid.mean() < 1
            assert torch.equal(recipe.reprojection_mask(out, s, f), out["occlusion"][f] * valid)
    recipe.config.mask_out_of_view = False  # the published default: the flow occlusion mask alone
    assert torch.equal(recipe.reprojection_mask(out, 0, 1), out["occlusion"][1])
