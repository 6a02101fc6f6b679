import dataclasses
import math

import pytest
import torch

from selfsup_depth.geometry import intrinsics_for_scale
from selfsup_depth.recipes import PRESETS, RECIPES, create_recipe, resolve_config

H, W = 64, 64
# Random initialisation on purpose: these tests must run without the ImageNet files.
TINY = {"height": H, "width": W, "scales": (0, 1), "encoder_weights": "none"}
SMALL_VGG = {"vgg_block": 3, "vgg_weights": "none"}  # a short, randomly initialised VGG for the SS add-on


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
    ("mdass", SMALL_VGG),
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
    recipe = create_recipe("mdass", overrides={**TINY, **SMALL_VGG})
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
    recipe = create_recipe("mdass", overrides={**TINY, **SMALL_VGG, "use_mask_augmentation": False})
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
    config = resolve_config("mdass", preset=preset, overrides={**TINY, **SMALL_VGG})
    assert config.epochs == (30 if preset == "3" else 20)
    recipe = create_recipe("mdass", preset=preset, overrides={**TINY, **SMALL_VGG})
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
        1e-4,
        1e-3,
        0.01,
        0.01,
    )
    assert (af.pose_output_scale, af.normalize) == (0.001, None)
    assert (mdass.use_mask_augmentation, mdass.use_semantic, mdass.nmf_k, mdass.mask_size) == (
        True,
        True,
        4,
        (0.25, 0.25),
    )


def test_predict_depth_is_in_range():
    recipe = create_recipe("monodepth2", overrides=TINY)
    recipe.eval()
    depth = recipe.predict_depth(make_batch(1)["color"][0][0])
    assert depth.shape == (1, 1, H, W)
    assert float(depth.min()) >= 0.1 - 1e-6 and float(depth.max()) <= 150.0 + 1e-3


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"name": "monodepth3"}, r"recipe: expected one of .*monodepth2_da_ss.* \(did you mean 'monodepth2'"),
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
    """Joint (one batch of 4B: target, masked target, both sources) and separate DepthNet passes agree
    where batch norm uses running statistics."""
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
    assert calls == [8]  # target, masked target and the sources whose depths make Eq. 2's D'_s: one batch
    for key in ("disp", "masked_disp", "masked_depth"):
        for s in TINY["scales"]:
            torch.testing.assert_close(outputs["joint"][key][s], outputs["separate"][key][s], rtol=1e-5, atol=1e-6)
    for f in (-1, 1):
        for s in TINY["scales"]:
            joint_depth, separate_depth = outputs["joint"]["source_depth"][f][s], outputs["separate"]["source_depth"][f][s]
            torch.testing.assert_close(joint_depth, separate_depth, rtol=1e-5, atol=1e-5)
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


def test_af_leaves_out_target_pixels_whose_source_sample_falls_on_the_black_border():
    from selfsup_depth.warp import flow_warp, warp_frame

    torch.manual_seed(0)
    batch = make_batch()
    border = torch.ones(2, 1, H, W)
    border[..., :, : W // 4] = 0  # the left quarter of every frame is the endoscope's black border
    batch["mask"] = border
    recipe = create_recipe("af_sfmlearner", overrides=TINY).eval()
    with torch.no_grad():
        out = recipe(batch, "main")
    for s in recipe.config.scales:
        for f in recipe.source_ids():
            # an independent rebuild: the border warped like the image with the same depth and pose
            warped, _ = warp_frame(border, out["depth"][s], out["T_src_from_tgt"][f], batch["K"][0])
            inside = (warped > 0.999).float()
            assert torch.equal(out["source_in_image"][s][f], inside)
            assert torch.equal(recipe.reprojection_mask(out, s, f, batch), out["occlusion"][f] * inside * border)
            flow = torch.nn.functional.interpolate(out["flow"][f][s], size=(H, W), mode="bilinear")
            registered = (flow_warp(border, flow)[0] > 0.999).float()
            assert torch.equal(out["registered_in_image"][f][s], registered)
    # a pose that moves the camera sideways pulls border pixels into the target: they are left out
    shift = torch.eye(4).expand(2, 4, 4).clone()
    shift[:, 0, 3] = -0.3 * out["depth"][0].mean()
    moved, _ = warp_frame(border, out["depth"][0], shift, batch["K"][0])
    assert ((moved < 0.999) & (border > 0)).any()
    without = create_recipe("af_sfmlearner", overrides={**TINY, "mask_source_border": False}).eval()
    with torch.no_grad():
        plain = without(batch, "main")
    assert "source_in_image" not in plain and "registered_in_image" not in plain


# -- the add-on design ----------------------------------------------------------------------------------

DA_SS_TERMS = {"mask_depth", "mask_smoothness", "semantic"}
AF_MAIN_TERMS = ["reprojection", "transform_constraint", "transform_smoothness", "smoothness"]


class BatchDataset(torch.utils.data.Dataset):
    """The samples of `make_batch(n)` one by one, in the loaders' format."""

    def __init__(self, n=4):
        self.batch = make_batch(n)
        self.n = n

    def __len__(self):
        return self.n

    def __getitem__(self, i):
        pick = lambda tree: {k: pick(v) if isinstance(v, dict) else v[i] for k, v in tree.items()}  # noqa: E731
        return pick(self.batch)


def test_monodepth2_with_da_and_ss_trains_through_the_engine(tmp_path):
    from selfsup_depth.checkpoint import load_checkpoint
    from selfsup_depth.engine import TrainerConfig, train

    torch.manual_seed(0)
    recipe = create_recipe("monodepth2_da_ss", overrides={**TINY, **SMALL_VGG, "batch_size": 2})
    assert [addon.name for addon in recipe.addons] == ["mask_augmentation", "semantic_consistency"]
    assert sorted(recipe.networks) == ["depth", "pose", "vgg"]
    before = recipe.networks["depth"].encoder.conv1.weight.detach().clone()
    config = TrainerConfig(
        run_dir=str(tmp_path / "run"),
        epochs=1,
        max_steps=2,
        num_workers=0,
        progress=False,
        log_every=1,
        deterministic=True,
    )
    result = train(recipe, BatchDataset(4), config)
    assert (result.global_step, result.skipped_steps) == (2, 0)
    assert not torch.equal(before, recipe.networks["depth"].encoder.conv1.weight)

    with (tmp_path / "run" / "log.csv").open() as handle:
        header = handle.readline().strip().split(",")
    for term in ("reprojection", "smoothness", *DA_SS_TERMS, "total"):
        assert f"main/{term}" in header, header
    state = load_checkpoint(result.checkpoint, recipe="monodepth2_da_ss")
    assert state["config"]["use_mask_augmentation"] is True and state["config"]["nmf_k"] == 4
    assert any(key.startswith("networks.vgg.") for key in state["model"])

    recipe.train_phase("main")
    batch = make_batch(2)
    terms = recipe.losses(batch, recipe(batch, "main"), "main")
    assert set(terms) == {"reprojection", "smoothness", *DA_SS_TERMS, "total"}
    assert all(math.isfinite(v.item()) for v in terms.values())


def test_monodepth2_da_ss_with_both_switches_off_is_monodepth2():
    overrides = {**TINY, "use_mask_augmentation": False, "use_semantic": False}
    torch.manual_seed(0)
    bare = create_recipe("monodepth2_da_ss", overrides=overrides)
    torch.manual_seed(0)
    md2 = create_recipe("monodepth2", overrides=TINY)
    assert bare.addons == () and sorted(bare.networks) == ["depth", "pose"]
    batch = make_batch(2)
    ours = bare.losses(batch, bare(batch, "main"), "main")
    theirs = md2.losses(batch, md2(batch, "main"), "main")
    assert ours.keys() == theirs.keys()
    for key in ours:
        torch.testing.assert_close(ours[key], theirs[key], rtol=0, atol=0)


def test_monodepth2_da_ss_freezes_vgg_and_trains_depth_and_pose():
    torch.manual_seed(0)
    recipe = create_recipe("monodepth2_da_ss", overrides={**TINY, **SMALL_VGG})
    assert trainable_networks_with_grad(recipe, "main") == {"depth": True, "pose": True, "vgg": False}
    assert not recipe.networks["vgg"].training
    assert not {id(p) for p in recipe.phase_parameters("main")} & {id(p) for p in recipe.networks["vgg"].parameters()}


def to_double(tree):
    return {k: to_double(v) if isinstance(v, dict) else v.double() for k, v in tree.items()}


def compose_mdass_terms(mdass, batch):
    """M-DASS' main-phase terms rebuilt from an AF-SfMLearner recipe and the add-ons called directly."""
    from selfsup_depth.recipes import MaskAugmentation, SemanticConsistency

    cfg = mdass.config
    af = create_recipe(
        "af_sfmlearner", overrides={k: getattr(cfg, k) for k in ("height", "width", "scales", "encoder_weights")}
    )
    own = {k: v for k, v in mdass.state_dict().items() if not k.startswith("networks.vgg.")}
    af.load_state_dict(own)
    af.double().eval()
    with torch.no_grad():
        torch.manual_seed(1)
        outputs = af(batch, "main")
        terms = af.loss_terms(batch, outputs, "main")
        total = terms["reprojection"] + sum(af.loss_weights("main")[k] * terms[k] for k in AF_MAIN_TERMS[1:])
        if cfg.use_mask_augmentation:
            da = MaskAugmentation(cfg)
            torch.manual_seed(1)  # the mask placement M-DASS drew
            da.joint_depth_images(af, batch, outputs)
            outputs.update(da.forward(af, batch, outputs, None))  # a separate pass: equal in eval mode
            da_terms = da.loss_terms(af, batch, outputs)
            terms.update(da_terms)
            total = total + cfg.da_weight * da_terms["mask_depth"]
            total = total + cfg.disparity_smoothness * da_terms["mask_smoothness"]
        if cfg.use_semantic:
            ss = SemanticConsistency(cfg)
            af.networks["vgg"] = mdass.networks["vgg"]
            outputs.update(ss.forward(af, batch, outputs, None))
            terms.update(ss.loss_terms(af, batch, outputs))
            total = total + cfg.ss_weight * terms["semantic"]
    terms["total"] = total
    return terms


@pytest.mark.parametrize(
    "preset", [p if p == "6" else pytest.param(p, marks=pytest.mark.slow) for p in sorted(PRESETS)]
)
def test_mdass_losses_are_af_sfmlearner_plus_the_addons(preset):
    torch.manual_seed(0)
    # float64, so that the joint and the separate depth passes agree far below the weighted terms
    mdass = create_recipe("mdass", preset=preset, overrides={**TINY, **SMALL_VGG}).double().eval()
    batch = to_double(make_batch(2))
    torch.manual_seed(1)
    with torch.no_grad():
        ours = mdass.losses(batch, mdass(batch, "main"), "main")
    theirs = compose_mdass_terms(mdass, batch)
    assert ours.keys() == theirs.keys()
    for key in ours:
        torch.testing.assert_close(ours[key], theirs[key], rtol=1e-10, atol=0, msg=f"preset {preset}: {key}")
    expected = set(AF_MAIN_TERMS) | {"total"}
    expected |= {"mask_depth", "mask_smoothness"} if PRESETS[preset]["use_mask_augmentation"] else set()
    expected |= {"semantic"} if PRESETS[preset]["use_semantic"] else set()
    assert set(ours) == expected


def test_mdass_config_keeps_its_fields_in_order():
    from selfsup_depth.recipes import AFSfMLearnerConfig, MaskAugmentationConfig, MDASSConfig, SemanticConsistencyConfig

    names = lambda cls: [f.name for f in dataclasses.fields(cls)]  # noqa: E731
    assert names(MDASSConfig) == names(AFSfMLearnerConfig) + names(MaskAugmentationConfig) + names(
        SemanticConsistencyConfig
    )
    assert names(MaskAugmentationConfig) == [
        "use_mask_augmentation",
        "mask_size",
        "mask_count",
        "mask_fill",
        "da_weight",
        "da_pseudo_label",
        "da_normalise",
        "da_joint_forward",
        "da_schedule",
        "da_ramp",
        "da_scales",
    ]
    assert names(SemanticConsistencyConfig) == [
        "use_semantic",
        "nmf_k",
        "nmf_method",
        "nmf_iters",
        "nmf_temperature",
        "vgg_arch",
        "vgg_block",
        "vgg_downsample",
        "vgg_weights",
        "ss_weight",
    ]


def test_every_recipe_implements_predict_pose_of_the_contract():
    from selfsup_depth.recipes import Recipe, SemanticConsistencyConfig

    with pytest.raises(NotImplementedError):
        Recipe(resolve_config("monodepth2")).predict_pose(make_batch(1), -1)
    batch = make_batch(2)
    for name, cls in RECIPES.items():
        assert cls.predict_pose is not Recipe.predict_pose, name
        small_vgg = SMALL_VGG if issubclass(cls.config_class, SemanticConsistencyConfig) else {}
        recipe = create_recipe(name, overrides={**TINY, **small_vgg}).eval()
        for frame_id in (-1, 1):
            with torch.no_grad():
                pose = recipe.predict_pose(batch, frame_id)
            assert pose.shape == (2, 4, 4), name
            torch.testing.assert_close(pose[:, 3], torch.tensor([0.0, 0.0, 0.0, 1.0]).expand(2, 4))


def test_af_sfmlearner_initialises_through_the_recipe_base():
    from selfsup_depth.recipes import AFSfMLearner, DepthPoseRecipe, Monodepth2

    assert issubclass(AFSfMLearner, DepthPoseRecipe) and not issubclass(AFSfMLearner, Monodepth2)
    recipe = create_recipe("af_sfmlearner", overrides=TINY)
    assert recipe.addons == () and list(recipe.networks) == ["depth", "pose", "position", "transform"]
    assert create_recipe("mdass", preset="1", overrides=TINY).addons == ()


def test_weighted_total_and_mean_over():
    from selfsup_depth.recipes.base import weighted_total
    from selfsup_depth.recipes.depth_pose import mean_over

    terms = {"a": torch.tensor(1.0), "b": torch.tensor(3.0)}
    assert float(weighted_total(terms, {"a": 1.0, "b": 0.1})) == pytest.approx(1.3)
    with pytest.raises(ValueError, match="weights"):
        weighted_total(terms, {"a": 1.0, "c": 2.0})
    with pytest.raises(ValueError, match="weights"):
        weighted_total(terms, {})
    assert float(mean_over([0, 1, 2], lambda s: torch.tensor(float(s)))) == pytest.approx(1.0)
    with pytest.raises(ValueError, match="keys"):
        mean_over([], lambda s: torch.tensor(0.0))


def test_addons_check_the_config_they_are_given():
    from selfsup_depth.recipes import AFSfMLearner, AFSfMLearnerConfig, MaskAugmentation, SemanticConsistency

    class NoFields(AFSfMLearner):
        name = "no_fields"
        addon_classes = (MaskAugmentation,)

    with pytest.raises(TypeError, match="MaskAugmentationConfig"):
        NoFields(AFSfMLearnerConfig(**TINY))
    with pytest.raises(ValueError, match="vgg_downsample"):
        create_recipe("monodepth2_da_ss", overrides={**TINY, "vgg_downsample": 0})

    class Clash(SemanticConsistency):
        def build_networks(self):
            return {"pose": torch.nn.Identity()}

    class Clashing(RECIPES["monodepth2_da_ss"]):
        addon_classes = (Clash,)

    with pytest.raises(ValueError, match="clashes"):
        Clashing(resolve_config("monodepth2_da_ss", overrides=TINY))


# -- published initialisation: ImageNet weights from local files ------------------------------------------

RESNET18_FILE, VGG19_FILE = "resnet18-f37072fd.pth", "vgg19-dcbb9e9d.pth"


@pytest.fixture
def torch_home(tmp_path, monkeypatch):
    """An empty torch cache (and no extra weights folder): the ImageNet files are not there."""
    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "torch"))
    monkeypatch.delenv("SELFSUP_DEPTH_WEIGHTS", raising=False)
    folder = tmp_path / "torch" / "hub" / "checkpoints"
    folder.mkdir(parents=True)
    return folder


def write_imagenet_files(folder):
    """Seeded torchvision-format ResNet-18 and VGG-19 files (the VGG cut after block 3, as the tests build it)."""
    from selfsup_depth.networks import ResnetEncoder, VGGFeatures

    gen = torch.Generator().manual_seed(7)
    randomised = lambda state: {  # noqa: E731
        k: torch.randn(v.shape, generator=gen) if v.is_floating_point() else v
        for k, v in state.items()
    }
    resnet = {
        **randomised(ResnetEncoder(18).state_dict()),
        "fc.weight": torch.zeros(1000, 512),
        "fc.bias": torch.zeros(1000),
    }
    vgg = randomised(VGGFeatures("vgg19", block=3).state_dict())
    torch.save(resnet, folder / RESNET18_FILE)
    torch.save(vgg, folder / VGG19_FILE)
    return resnet, vgg


PUBLISHED_SMALL = {"height": H, "width": W, "scales": (0,), "vgg_block": 3}  # published initialisation


def test_published_settings_load_imagenet_into_every_encoder_and_the_vgg(torch_home):
    resnet, vgg = write_imagenet_files(torch_home)
    assert resolve_config("mdass").encoder_weights == "imagenet" and resolve_config("mdass").vgg_weights == "imagenet"
    recipe = create_recipe("mdass", overrides=PUBLISHED_SMALL)
    conv1 = resnet["conv1.weight"]
    torch.testing.assert_close(recipe.networks["depth"].encoder.conv1.weight.detach(), conv1)
    for name in ("pose", "position", "transform"):  # two stacked frames: conv1 tiled and halved
        torch.testing.assert_close(
            recipe.networks[name].encoder.conv1.weight.detach(), torch.cat([conv1, conv1], 1) / 2
        )
        torch.testing.assert_close(
            recipe.networks[name].encoder.layer4[1].conv2.weight.detach(), resnet["layer4.1.conv2.weight"]
        )
    for key, value in vgg.items():
        torch.testing.assert_close(recipe.networks["vgg"].state_dict()[key], value)
    md2 = create_recipe("monodepth2", overrides={"height": H, "width": W, "scales": (0,)})
    torch.testing.assert_close(md2.networks["pose"].encoder.conv1.weight.detach(), torch.cat([conv1, conv1], 1) / 2)


def test_published_settings_without_the_files_stop_with_the_file_named_and_none_trains_from_scratch(torch_home):
    with pytest.raises(FileNotFoundError, match=RESNET18_FILE) as info:
        create_recipe("af_sfmlearner", overrides={"height": H, "width": W, "scales": (0,)})
    assert "encoder_weights='none'" in str(info.value)
    write_imagenet_files(torch_home)
    (torch_home / VGG19_FILE).unlink()
    with pytest.raises(FileNotFoundError, match=VGG19_FILE):
        create_recipe("mdass", overrides=PUBLISHED_SMALL)
    torch.manual_seed(0)
    scratch = create_recipe("mdass", overrides={**PUBLISHED_SMALL, "encoder_weights": "none", "vgg_weights": "none"})
    loaded = torch.load(torch_home / RESNET18_FILE)
    assert not torch.allclose(scratch.networks["depth"].encoder.conv1.weight, loaded["conv1.weight"])


def test_a_recipe_rebuilt_for_a_checkpoint_reads_no_imagenet_file(torch_home, tmp_path):
    from selfsup_depth.recipes import initial_weights_skipped, weights_from_checkpoint

    with weights_from_checkpoint():
        assert initial_weights_skipped()
        recipe = create_recipe("mdass", overrides=PUBLISHED_SMALL)  # no file in the empty cache: nothing read
        assert recipe.config.encoder_weights == "imagenet"  # the config still says how it was initialised
        # A VGG read from a named file is not stored in checkpoints, so it is still read from that file.
        with pytest.raises(FileNotFoundError, match="vgg_weights"):
            create_recipe("mdass", overrides={**PUBLISHED_SMALL, "vgg_weights": str(tmp_path / "mine.pth")})
    assert not initial_weights_skipped()


# -- the image mask (the endoscope's black border) -----------------------------------------------------

# The two-phase recipes take over 10 s here: slow-marked, the single-phase ones run by default.
MASK_CASES = [
    pytest.param("monodepth2", {}, id="monodepth2"),
    pytest.param("af_sfmlearner", {"stage": "stage_one"}, id="af_sfmlearner-stage_one"),
    pytest.param("af_sfmlearner", {}, id="af_sfmlearner-end_to_end", marks=pytest.mark.slow),
    pytest.param("mdass", SMALL_VGG, id="mdass", marks=pytest.mark.slow),
]


def with_garbage(batch, mask, seed):
    """`batch` with every image outside `mask` replaced by seeded noise (inputs and loss images alike)."""
    gen = torch.Generator().manual_seed(seed)
    out = {**batch, "mask": mask}
    for key in ("color", "color_aug"):
        out[key] = {}
        for f, scales in batch[key].items():
            out[key][f] = {}
            for s, image in scales.items():
                inside = torch.nn.functional.interpolate(mask, size=image.shape[-2:], mode="nearest")
                out[key][f][s] = image * inside + torch.rand(image.shape, generator=gen) * (1 - inside)
    return out


def all_losses(recipe, batch):
    terms = {}
    for phase in recipe.phases:
        torch.manual_seed(1)  # the same occlusion-mask placement
        with torch.no_grad():
            terms.update({f"{phase}/{k}": v for k, v in recipe.losses(batch, recipe(batch, phase), phase).items()})
    return terms


@pytest.mark.parametrize(("name", "overrides"), MASK_CASES)
def test_the_loss_ignores_whatever_lies_outside_the_image_mask(name, overrides):
    torch.manual_seed(0)
    recipe = create_recipe(name, overrides={**TINY, **overrides}).eval()
    batch = make_batch(2)
    mask = torch.ones(2, 1, H, W)
    mask[..., W // 2 :] = 0  # the right half is the black border
    first, second = all_losses(recipe, with_garbage(batch, mask, 1)), all_losses(recipe, with_garbage(batch, mask, 2))
    assert first.keys() == second.keys()
    for key in first:
        torch.testing.assert_close(first[key], second[key], rtol=0, atol=0, msg=key)
    # Without the mask the same garbage changes the photometric terms; with an all-ones mask nothing changes.
    unmasked = {k: v for k, v in with_garbage(batch, mask, 1).items() if k != "mask"}
    other = {k: v for k, v in with_garbage(batch, mask, 2).items() if k != "mask"}
    photometric = f"{recipe.phases[-1]}/reprojection" if "main" in recipe.phases else "flow/registration"
    assert all_losses(recipe, unmasked)[photometric] != all_losses(recipe, other)[photometric]
    plain, ones = all_losses(recipe, batch), all_losses(recipe, {**batch, "mask": torch.ones(2, 1, H, W)})
    for key in plain:
        torch.testing.assert_close(ones[key], plain[key], rtol=1e-6, atol=1e-7, msg=key)


def test_a_malformed_image_mask_is_refused():
    recipe = create_recipe("monodepth2", overrides=TINY).eval()
    with pytest.raises(ValueError, match=r"batch\['mask'\]: expected shape \(2, 1, H, W\)"):
        recipe({**make_batch(2), "mask": torch.ones(2, 3, H, W)})


def test_ssim_window_sets_the_flow_phase_too():
    values = {}
    for window in ("box3", "gaussian11"):
        torch.manual_seed(0)
        recipe = create_recipe("af_sfmlearner", overrides={**TINY, "ssim_window": window}).eval()
        values[window] = all_losses(recipe, make_batch(2))
    for key in ("flow/registration", "main/reprojection"):
        assert float(values["box3"][key]) != pytest.approx(float(values["gaussian11"][key]), rel=1e-4), key


@pytest.mark.slow
def test_a_resume_needs_no_imagenet_file(torch_home, tmp_path, monkeypatch):
    """Trained from ImageNet weights, resumed where the files are gone: the weights come from the checkpoint."""
    from selfsup_depth.checkpoint import load_checkpoint
    from selfsup_depth.cli import main

    write_imagenet_files(torch_home)
    run = tmp_path / "run"
    argv = ["train", "--run-dir", str(run), "--num-workers", "0", "--no-progress", "--no-val"]
    assert (
        main(
            [
                *argv,
                "--recipe",
                "monodepth2",
                "--data",
                "synthetic",
                "--set",
                "height=64",
                "--set",
                "width=64",
                "--set",
                "scales=0",
                "--batch-size",
                "2",
                "--max-steps",
                "1",
            ]
        )
        == 0
    )
    for name in (RESNET18_FILE, VGG19_FILE):
        (torch_home / name).unlink()
    assert main([*argv, "--resume", "auto", "--max-steps", "2"]) == 0
    state = load_checkpoint(run / "checkpoints" / "latest.pt")
    assert state["global_step"] == 2 and state["config"]["encoder_weights"] == "imagenet"


def test_smoothness_needs_an_image_for_a_disparity_but_not_for_a_flow():
    recipe = create_recipe("monodepth2", overrides=TINY)
    field, image = torch.rand(2, 1, 8, 8) + 0.1, torch.rand(2, 3, 8, 8)
    for batch in ({}, {"color": {0: {0: image}}, "mask": torch.ones(2, 1, 8, 8)}):
        with pytest.raises(ValueError, match="image: expected"):
            recipe.smoothness(field, None, batch)
        assert recipe.smoothness(field, image, batch) > 0
        assert recipe.smoothness(torch.rand(2, 2, 8, 8), None, batch, flow=True) > 0


def test_normalize_setting_is_checked_before_the_networks_are_built():
    with pytest.raises(ValueError, match="normalize: expected 'monodepth2', 'imagenet' or None, got 'mean'"):
        create_recipe("monodepth2", overrides={**TINY, "normalize": "mean"})
    assert create_recipe("af_sfmlearner", overrides=TINY).networks["depth"].encoder.normalize is None
