import kornia
import numpy as np
import pytest
import torch
from conftest import make_K

from selfsup_depth.geometry import axis_angle_translation_to_matrix
from selfsup_depth.losses import (
    EdgeAwareSmoothness,
    MaskedDepthL1,
    PhotometricLoss,
    SemanticConsistencyLoss,
    appearance_flow_constraint,
    appearance_flow_smoothness,
    brightness_calibrated_target,
    edge_aware_smoothness,
    flow_smoothness,
    masked_depth_l1,
    masked_mean,
    min_reprojection,
    photometric_error,
    semantic_consistency,
    semantic_consistency_from_warped,
    source_depth_to_target,
    ssim,
)
from selfsup_depth.warp import warp_frame


def rand(*shape, seed=0, dtype=torch.float64):
    return torch.rand(*shape, generator=torch.Generator().manual_seed(seed), dtype=dtype)


def pose(rotation, translation, dtype=torch.float64, requires_grad=False):
    aa = torch.tensor([rotation], dtype=dtype, requires_grad=requires_grad)
    t = torch.tensor([translation], dtype=dtype, requires_grad=requires_grad)
    return aa, t, axis_angle_translation_to_matrix(aa, t)


# ---------------------------------------------------------------- numpy reference transcriptions


def np_box3_reflect(a):
    padded = np.pad(a, ((0, 0), (0, 0), (1, 1), (1, 1)), mode="reflect")
    height, width = a.shape[-2:]
    return sum(padded[..., i : i + height, j : j + width] for i in range(3) for j in range(3)) / 9.0


def np_ssim(x, y):
    mu_x, mu_y = np_box3_reflect(x), np_box3_reflect(y)
    var_x = np_box3_reflect(x * x) - mu_x**2
    var_y = np_box3_reflect(y * y) - mu_y**2
    cov = np_box3_reflect(x * y) - mu_x * mu_y
    c1, c2 = 0.01**2, 0.03**2
    value = (2 * mu_x * mu_y + c1) * (2 * cov + c2) / ((mu_x**2 + mu_y**2 + c1) * (var_x + var_y + c2))
    return np.clip((1 - value) / 2, 0, 1)


def np_edge_smoothness(field, image):
    gx = np.abs(np.diff(field, axis=3)) * np.exp(-np.abs(np.diff(image, axis=3)).mean(1, keepdims=True))
    gy = np.abs(np.diff(field, axis=2)) * np.exp(-np.abs(np.diff(image, axis=2)).mean(1, keepdims=True))
    return gx.mean() + gy.mean()


# ---------------------------------------------------------------- SSIM and photometric error


def test_ssim_box3_matches_numpy_transcription():
    x, y = rand(2, 3, 7, 9, seed=1), rand(2, 3, 7, 9, seed=2)
    np.testing.assert_allclose(ssim(x, y).numpy(), np_ssim(x.numpy(), y.numpy()), atol=1e-12)


def test_ssim_gaussian11_matches_kornia():
    x, y = rand(2, 3, 16, 20, seed=3), rand(2, 3, 16, 20, seed=4)
    expected = kornia.losses.ssim_loss(x, y, 11, reduction="none")
    torch.testing.assert_close(ssim(x, y, window="gaussian11"), expected)
    photo = photometric_error(x, y, ssim_window="gaussian11")
    torch.testing.assert_close(
        photo, 0.85 * expected.mean(1, keepdim=True) + 0.15 * (x - y).abs().mean(1, keepdim=True)
    )


def test_identical_images_give_zero_photometric_error(device, dtype):
    image = rand(2, 3, 8, 10, dtype=dtype).to(device)
    for window in ("box3", "gaussian11"):
        error = photometric_error(image, image, ssim_window=window)
        assert error.shape == (2, 1, 8, 10) and error.dtype == dtype
        assert float(error.abs().max()) < 1e-6


def test_photometric_error_is_the_alpha_mix_of_ssim_and_l1():
    pred, target = rand(1, 3, 6, 7, seed=5), rand(1, 3, 6, 7, seed=6)
    ssim_part = np_ssim(pred.numpy(), target.numpy()).mean(1, keepdims=True)
    l1_part = np.abs(pred.numpy() - target.numpy()).mean(1, keepdims=True)
    for alpha in (0.0, 0.3, 0.85, 1.0):
        expected = alpha * ssim_part + (1 - alpha) * l1_part
        np.testing.assert_allclose(photometric_error(pred, target, alpha=alpha).numpy(), expected, atol=1e-12)


def test_ssim_in_half_precision_is_computed_in_float32():
    x, y = rand(1, 3, 8, 8, seed=7, dtype=torch.float32), rand(1, 3, 8, 8, seed=8, dtype=torch.float32)
    half = ssim(x.half(), y.half())
    assert half.dtype == torch.float16
    torch.testing.assert_close(half.float(), ssim(x.half().float(), y.half().float()), atol=1e-3, rtol=0)


def test_photometric_gradcheck():
    pred = rand(1, 2, 4, 5, seed=9).requires_grad_(True)
    target = rand(1, 2, 4, 5, seed=10)
    assert torch.autograd.gradcheck(lambda p: photometric_error(p, target), (pred,), eps=1e-6, atol=1e-5)


def test_photometric_gradient_reaches_depth_and_pose_through_the_warp():
    source, target = rand(1, 3, 8, 10, seed=11), rand(1, 3, 8, 10, seed=12)
    depth = (rand(1, 1, 8, 10, seed=13) + 4).requires_grad_(True)
    aa, t, T = pose([0.01, -0.02, 0.01], [0.05, 0.02, -0.03], requires_grad=True)
    warped, valid = warp_frame(source, depth, T, make_K(9.0, 9.0, 4.5, 3.5, dtype=torch.float64))
    masked_mean(photometric_error(warped, target), valid).backward()
    for grad in (depth.grad, aa.grad, t.grad):
        assert grad is not None and torch.isfinite(grad).all() and grad.abs().sum() > 0


# ---------------------------------------------------------------- masked mean


def test_masked_mean_divides_by_the_mask_sum_not_the_pixel_count():
    x = torch.arange(8.0).reshape(1, 2, 2, 2)
    mask = torch.tensor([[[[1.0, 0.0], [0.0, 1.0]]]])
    # Channel-broadcast mask: 2 pixels x 2 channels selected.
    assert masked_mean(x, mask) == (0 + 3 + 4 + 7) / 4
    per_channel = torch.zeros(1, 2, 2, 2)
    per_channel[0, 1, 0, 1] = 1.0
    assert masked_mean(x, per_channel) == 5.0
    assert masked_mean(x[:, :1], mask.bool()) == (0 + 3) / 2
    weights = torch.tensor([[[[0.5, 0.0], [0.0, 0.25]]]])
    torch.testing.assert_close(masked_mean(x[:, :1], weights), torch.tensor((0.5 * 0 + 0.25 * 3) / 0.75))


def test_all_zero_mask_gives_zero_and_finite_gradients():
    x = rand(2, 3, 4, 4).requires_grad_(True)
    result = masked_mean(x, torch.zeros(2, 1, 4, 4, dtype=torch.float64))
    assert result == 0 and not torch.isnan(result)
    result.backward()
    assert torch.isfinite(x.grad).all() and bool((x.grad == 0).all())


def test_masked_mean_ignores_non_finite_values_outside_the_mask_and_detaches_the_mask():
    x = torch.tensor([[[[1.0, float("inf")], [3.0, float("nan")]]]])
    mask = torch.tensor([[[[1.0, 0.0], [1.0, 0.0]]]], requires_grad=True)
    result = masked_mean(x, mask)
    assert result == 2.0
    assert not result.requires_grad


# ---------------------------------------------------------------- min reprojection and auto-mask


def test_min_reprojection_takes_the_per_pixel_minimum_and_automasks():
    warped = [torch.tensor([[[[0.1, 0.5, 0.3]]]]), torch.tensor([[[[0.4, 0.2, 0.3]]]])]
    identity = [torch.tensor([[[[0.2, 0.1, 0.3]]]]), torch.tensor([[[[0.6, 0.6, 0.6]]]])]
    loss_map, mask = min_reprojection(warped, identity)
    torch.testing.assert_close(loss_map, torch.tensor([[[[0.1, 0.1, 0.3]]]]))
    # pixel 0: warp wins; pixel 1: standing still wins; pixel 2: exact tie, left out.
    assert mask.flatten().tolist() == [1.0, 0.0, 0.0]
    stacked_map, stacked_mask = min_reprojection(torch.cat(warped, 1), torch.cat(identity, 1))
    assert torch.equal(stacked_map, loss_map) and torch.equal(stacked_mask, mask)
    plain_map, plain_mask = min_reprojection(warped)
    torch.testing.assert_close(plain_map, torch.tensor([[[[0.1, 0.2, 0.3]]]]))
    assert bool((plain_mask == 1).all())
    off_map, off_mask = min_reprojection(warped, identity, automask=False)
    assert torch.equal(off_map, plain_map) and bool((off_mask == 1).all())
    # On auto-masked pixels the returned map is the warped minimum.
    assert torch.equal(loss_map * mask, plain_map * mask)


def test_min_reprojection_noise_matches_monodepth2_argmin_and_leaves_the_global_rng_alone():
    warped = rand(2, 2, 5, 6, seed=20)
    identity = rand(2, 2, 5, 6, seed=21)
    identity[:, :, :2] = warped[:, :, :2]  # exact ties, broken by the noise
    state = torch.get_rng_state()
    loss_map, mask = min_reprojection(warped, identity, generator=torch.Generator().manual_seed(5))
    assert torch.equal(torch.get_rng_state(), state)
    again_map, again_mask = min_reprojection(warped, identity, generator=torch.Generator().manual_seed(5))
    assert torch.equal(loss_map, again_map) and torch.equal(mask, again_mask)
    noise = 1e-5 * torch.randn(identity.shape, generator=torch.Generator().manual_seed(5), dtype=identity.dtype)
    combined = torch.cat([identity + noise, warped], dim=1)
    torch.testing.assert_close(loss_map, combined.min(1, keepdim=True).values)
    assert torch.equal(mask, (combined.argmin(1, keepdim=True) > 1).to(mask.dtype))
    assert 0 < float(mask[:, :, :2].mean()) < 1, "random tie-break keeps some tied pixels"


# ---------------------------------------------------------------- Eq. 2 masked depth L1


def test_masked_depth_l1_is_zero_for_a_perfect_pseudo_label_and_ignores_occluded_pixels():
    pseudo_label = rand(2, 1, 6, 6) + 1
    assert masked_depth_l1(pseudo_label.clone(), pseudo_label, torch.ones(2, 1, 6, 6)) == 0
    pred = pseudo_label.clone()
    keep_mask = torch.ones(2, 1, 6, 6, dtype=torch.bool)
    pred[..., 1:3, 2:4] += 5.0
    keep_mask[..., 1:3, 2:4] = False
    assert masked_depth_l1(pred, pseudo_label, keep_mask) == 0
    pred[0, 0, 0, 0] += 3.0
    torch.testing.assert_close(masked_depth_l1(pred, pseudo_label, keep_mask), torch.tensor(3.0 / 64, dtype=pred.dtype))


def test_pseudo_label_receives_no_gradient():
    pred = (rand(1, 1, 5, 5, seed=1) + 1).requires_grad_(True)
    pseudo_label = (rand(1, 1, 5, 5, seed=2) + 1).requires_grad_(True)
    loss = masked_depth_l1(pred, pseudo_label, torch.ones(1, 1, 5, 5))
    loss.backward()
    assert pseudo_label.grad is None
    assert pred.grad is not None and pred.grad.abs().sum() > 0


def test_masked_depth_l1_with_an_empty_mask_is_zero_with_finite_gradients():
    pred = (rand(1, 1, 5, 5) + 1).requires_grad_(True)
    loss = masked_depth_l1(pred, pred.detach() + 1, torch.zeros(1, 1, 5, 5))
    loss.backward()
    assert loss == 0 and torch.isfinite(pred.grad).all()


def test_masked_depth_l1_mean_normalised_matches_numpy_and_is_scale_free():
    torch.manual_seed(0)
    pred, pseudo_label = rand(2, 1, 6, 7) * 40 + 5, rand(2, 1, 6, 7) * 40 + 5
    keep_mask = rand(2, 1, 6, 7) > 0.3
    loss = masked_depth_l1(pred, pseudo_label, keep_mask, normalise="mean")
    p, d, m = pred.double().numpy(), pseudo_label.double().numpy(), keep_mask.numpy()
    per_pixel = [np.abs(p[b] - d[b])[m[b]] / d[b][m[b]].mean() for b in range(2)]
    expected = np.concatenate(per_pixel).mean()  # each image divided by its mean pseudo-label, then one mean
    assert loss.item() == pytest.approx(expected, rel=1e-5)
    assert masked_depth_l1(pred * 1000, pseudo_label * 1000, keep_mask, normalise="mean").item() == pytest.approx(
        loss.item(), rel=1e-5
    )
    assert masked_depth_l1(pred * 1000, pseudo_label * 1000, keep_mask).item() == pytest.approx(
        1000 * masked_depth_l1(pred, pseudo_label, keep_mask).item(), rel=1e-5
    )
    with pytest.raises(ValueError, match="normalise: expected one of"):
        masked_depth_l1(pred, pseudo_label, keep_mask, normalise="median")


def plane_source_depth(Z, T_src_from_tgt, K, height, width):
    """Depth, in the source camera, of the plane z = Z of the target camera (closed form)."""
    R, t = T_src_from_tgt[0, :3, :3].numpy(), T_src_from_tgt[0, :3, 3].numpy()
    v, u = np.meshgrid(np.arange(height), np.arange(width), indexing="ij")
    rays = np.linalg.inv(K[0].numpy()) @ np.stack([u.ravel(), v.ravel(), np.ones(u.size)])
    # Target-frame z of X_s is (R^T (X_s - t))_z = Z  =>  lambda (R^T ray)_z = Z + (R^T t)_z.
    normal = R.T[2]
    lam = (Z + normal @ t) / (normal @ rays)
    return torch.from_numpy(lam.reshape(1, 1, height, width))


def test_source_depth_to_target_recovers_the_target_depth_of_a_plane():
    height, width, Z = 12, 16, 10.0
    K = make_K(14.0, 14.0, 7.5, 5.5, dtype=torch.float64)
    _, _, T = pose([0.02, -0.03, 0.01], [0.3, -0.2, 0.8])
    source_depth = plane_source_depth(Z, T, K, height, width)
    depth_tgt = torch.full((1, 1, height, width), Z, dtype=torch.float64)
    depth, valid = source_depth_to_target(source_depth, depth_tgt, T, K)
    assert valid.mean() > 0.6
    np.testing.assert_allclose(depth[valid > 0].numpy(), Z, rtol=2e-3)
    # Sampling the raw source depth would be off by the motion along the optical axis.
    raw, _ = warp_frame(source_depth, depth_tgt, T, K)
    assert float((raw - depth_tgt)[valid > 0].abs().mean()) > 0.5


def test_source_depth_to_target_marks_pixels_next_to_missing_source_depth_invalid():
    K = make_K(10.0, 10.0, 4.5, 3.5, dtype=torch.float64)
    depth_tgt = torch.full((1, 1, 8, 10), 10.0, dtype=torch.float64)
    _, _, T = pose([0.0, 0.0, 0.0], [0.25, 0.0, 0.0])  # a quarter-pixel sideways: bilinear blends
    source_depth = depth_tgt.clone()
    source_depth[0, 0, 3, 4] = 0.0  # missing
    depth, valid = source_depth_to_target(source_depth, depth_tgt, T, K)
    invalid = (valid[0, 0] == 0).nonzero().tolist()
    assert [3, 3] in invalid and [3, 4] in invalid  # both target pixels that blend source pixel (3, 4)
    assert bool(((depth - depth_tgt).abs() < 1e-9)[valid > 0].all())


def test_masked_depth_l1_source_variant_is_zero_for_consistent_geometry_and_masks_out_of_view():
    height, width, Z = 8, 10, 10.0
    K = make_K(10.0, 10.0, 4.5, 3.5, dtype=torch.float64)
    depth_tgt = torch.full((1, 1, height, width), Z, dtype=torch.float64)
    keep_mask = torch.ones(1, 1, height, width)
    _, _, T_forward = pose([0.0, 0.0, 0.0], [0.0, 0.0, 2.0])
    source_depth = (torch.full_like(depth_tgt, Z + 2.0)).requires_grad_(True)
    pred = depth_tgt.clone().requires_grad_(True)
    loss = masked_depth_l1(pred, depth_tgt, keep_mask, source_depth=source_depth, T_src_from_tgt=T_forward, K_tgt=K)
    torch.testing.assert_close(loss, torch.tensor(0.0, dtype=loss.dtype), atol=1e-9, rtol=0)
    loss.backward()
    assert source_depth.grad is None  # the pseudo-label side is detached
    # A sideways move of half the image: the right half of the target is out of the source's view.
    _, _, T_side = pose([0.0, 0.0, 0.0], [Z * 0.5, 0.0, 0.0])
    wrong = depth_tgt.clone()
    wrong[..., :5] += 1.0  # only pixels in view are wrong: the loss is 1 over them
    loss = masked_depth_l1(wrong, depth_tgt, keep_mask, source_depth=depth_tgt, T_src_from_tgt=T_side, K_tgt=K)
    torch.testing.assert_close(loss, torch.tensor(1.0, dtype=loss.dtype))


# ---------------------------------------------------------------- Eq. 3 and flow smoothness


def test_constant_disparity_has_zero_smoothness():
    image = rand(2, 3, 6, 7)
    assert edge_aware_smoothness(torch.full((2, 1, 6, 7), 0.4, dtype=torch.float64), image) == 0


def test_edge_aware_smoothness_matches_numpy_and_is_scale_invariant():
    disp, image = rand(2, 1, 6, 7, seed=1) + 0.1, rand(2, 3, 6, 7, seed=2)
    normalised = disp.numpy() / (disp.numpy().mean(axis=(2, 3), keepdims=True) + 1e-7)
    np.testing.assert_allclose(float(edge_aware_smoothness(disp, image)), np_edge_smoothness(normalised, image.numpy()))
    torch.testing.assert_close(edge_aware_smoothness(disp * 7, image), edge_aware_smoothness(disp, image))


def test_unnormalised_smoothness_matches_kornia():
    disp, image = rand(2, 1, 6, 7, seed=3), rand(2, 3, 6, 7, seed=4)
    expected = kornia.losses.inverse_depth_smoothness_loss(disp, image)
    torch.testing.assert_close(edge_aware_smoothness(disp, image, normalize=False), expected)


def test_edges_in_the_image_lower_the_smoothness_penalty():
    disp = torch.zeros(1, 1, 4, 6, dtype=torch.float64)
    disp[..., 3:] = 1.0  # a depth step between columns 2 and 3
    flat_image = torch.zeros(1, 3, 4, 6, dtype=torch.float64)
    edge_image = flat_image.clone()
    edge_image[..., 3:] = 1.0
    flat = edge_aware_smoothness(disp, flat_image, normalize=False)
    edge = edge_aware_smoothness(disp, edge_image, normalize=False)
    torch.testing.assert_close(flat, torch.tensor(4 / 20, dtype=torch.float64))
    torch.testing.assert_close(edge, flat * np.exp(-1.0))


def test_flow_smoothness_plain_and_edge_aware():
    assert flow_smoothness(torch.zeros(2, 2, 5, 6)) == 0
    assert flow_smoothness(torch.full((2, 2, 5, 6), 3.0), rand(2, 3, 5, 6, dtype=torch.float32)) == 0
    flow, image = rand(2, 2, 5, 6, seed=5), rand(2, 3, 5, 6, seed=6)
    np.testing.assert_allclose(float(flow_smoothness(flow, image)), np_edge_smoothness(flow.numpy(), image.numpy()))
    plain = np.abs(np.diff(flow.numpy(), axis=3)).mean() + np.abs(np.diff(flow.numpy(), axis=2)).mean()
    np.testing.assert_allclose(float(flow_smoothness(flow)), plain)


# ---------------------------------------------------------------- Eq. 5 semantic consistency


def test_semantic_consistency_matches_a_hand_computation():
    # (B, K, H, W) = (1, 2, 2, 3), identity pose: the warped sources are the sources themselves.
    target = np.array([[[0.9, 0.2, 0.6], [0.3, 0.5, 0.1]]])
    target = np.stack([target[0], 1 - target[0]])[None]  # class 0 and class 1 probabilities
    source_a = np.stack([np.array([[0.7, 0.4, 0.8], [0.2, 0.6, 0.3]]), np.zeros((2, 3))])
    source_a[1] = 1 - source_a[0]
    source_b = np.stack([np.array([[0.5, 0.1, 0.9], [0.6, 0.5, 0.05]]), np.zeros((2, 3))])
    source_b[1] = 1 - source_b[0]
    labels = target[0].argmax(0)  # ties (0.5, 0.5) go to class 0
    assert labels.tolist() == [[0, 1, 0], [1, 0, 1]]
    rows, cols = np.indices((2, 3))
    ce_a = -np.log(source_a[labels, rows, cols])
    ce_b = -np.log(source_b[labels, rows, cols])
    to_t = lambda a: torch.from_numpy(np.asarray(a, dtype=np.float64)).reshape(1, 2, 2, 3)  # noqa: E731
    K = make_K(3.0, 3.0, 1.0, 0.5, dtype=torch.float64)
    identity = torch.eye(4, dtype=torch.float64)[None]
    depth = torch.full((1, 1, 2, 3), 2.0, dtype=torch.float64)
    loss = semantic_consistency([to_t(source_a), to_t(source_b)], to_t(target), depth, [identity, identity], K)
    np.testing.assert_allclose(float(loss), ce_a.mean() + ce_b.mean(), rtol=1e-9)
    joint = semantic_consistency(
        [to_t(source_a), to_t(source_b)], to_t(target), depth, [identity, identity], K, normalize="joint"
    )
    np.testing.assert_allclose(float(joint), (ce_a.sum() + ce_b.sum()) / 12, rtol=1e-9)
    # An extra mask on source b: drop its first row.
    mask_b = torch.ones(1, 1, 2, 3, dtype=torch.float64)
    mask_b[..., 0, :] = 0
    masked = semantic_consistency(
        [to_t(source_a), to_t(source_b)],
        to_t(target),
        depth,
        [identity, identity],
        K,
        valid_masks=[torch.ones_like(mask_b), mask_b],
    )
    np.testing.assert_allclose(float(masked), ce_a.mean() + ce_b[1].mean(), rtol=1e-9)


def test_consistent_segmentations_give_minus_log_of_the_max_probability():
    labels = torch.randint(0, 3, (2, 6, 8), generator=torch.Generator().manual_seed(0))
    one_hot = torch.nn.functional.one_hot(labels, 3).permute(0, 3, 1, 2).double()
    K = make_K(8.0, 8.0, 3.5, 2.5, batch=2, dtype=torch.float64)
    identity = torch.eye(4, dtype=torch.float64).repeat(2, 1, 1)
    depth = torch.full((2, 1, 6, 8), 3.0, dtype=torch.float64)
    loss = semantic_consistency([one_hot, one_hot], one_hot, depth, [identity, identity], K)
    assert float(loss) < 1e-9
    soft = 0.05 + 0.85 * one_hot  # probabilities (0.9, 0.05, 0.05)
    loss = semantic_consistency([soft, soft], soft, depth, [identity, identity], K)
    torch.testing.assert_close(loss, torch.tensor(-2 * np.log(0.9), dtype=torch.float64))  # two sources


def test_semantic_gradient_reaches_depth_and_pose_but_not_the_target_labels():
    seg_source = torch.softmax(4 * rand(1, 3, 8, 10, seed=1), dim=1)
    seg_target = torch.softmax(4 * rand(1, 3, 8, 10, seed=2), dim=1).requires_grad_(True)
    depth = (rand(1, 1, 8, 10, seed=3) + 4).requires_grad_(True)
    aa, t, T = pose([0.01, 0.02, -0.01], [0.1, -0.05, 0.05], requires_grad=True)
    K = make_K(9.0, 9.0, 4.5, 3.5, dtype=torch.float64)
    loss = semantic_consistency([seg_source], seg_target, depth, [T], K)
    loss.backward()
    for grad in (depth.grad, aa.grad, t.grad):
        assert grad is not None and torch.isfinite(grad).all() and grad.abs().sum() > 0
    assert seg_target.grad is None


def test_semantic_consistency_is_the_warped_variant_and_excludes_out_of_view_pixels():
    seg_sources = [torch.softmax(3 * rand(2, 4, 6, 7, seed=s), dim=1) for s in (1, 2)]
    seg_target = torch.softmax(3 * rand(2, 4, 6, 7, seed=3), dim=1)
    depth = rand(2, 1, 6, 7, seed=4) + 3
    K = make_K(7.0, 7.0, 3.0, 2.5, batch=2, dtype=torch.float64)
    poses = [pose([0.0, 0.05 * s, 0.0], [0.2 * s, 0.0, 0.1])[2].repeat(2, 1, 1) for s in (-1, 1)]
    warps = [warp_frame(seg, depth, T, K) for seg, T in zip(seg_sources, poses, strict=True)]
    assert 0 < float(warps[0][1].mean()) < 1
    expected = semantic_consistency_from_warped([w for w, _ in warps], [v for _, v in warps], seg_target)
    torch.testing.assert_close(semantic_consistency(seg_sources, seg_target, depth, poses, K), expected)
    far = [pose([0.0, 0.0, 0.0], [100.0, 0.0, 0.0])[2].repeat(2, 1, 1)]
    depth = depth.clone().requires_grad_(True)
    loss = semantic_consistency(seg_sources[:1], seg_target, depth, far, K)
    loss.backward()
    assert loss == 0 and torch.isfinite(depth.grad).all()


# ---------------------------------------------------------------- AF-SfMLearner terms


def test_brightness_calibration_applies_the_flow_inside_the_mask_only():
    target = torch.full((1, 3, 2, 2), 0.5, dtype=torch.float64, requires_grad=True)
    flow = torch.tensor([0.25, -0.75, 0.1], dtype=torch.float64).reshape(1, 3, 1, 1).expand(1, 3, 2, 2)
    mask = torch.tensor([[[[1.0, 0.0], [1.0, 1.0]]]], dtype=torch.float64, requires_grad=True)
    calibrated = brightness_calibrated_target(target, flow, mask)
    torch.testing.assert_close(calibrated[0, :, 0, 0], torch.tensor([0.75, 0.0, 0.6], dtype=torch.float64))
    assert bool((calibrated[0, :, 0, 1] == 0.5).all())
    calibrated.sum().backward()
    assert mask.grad is None and target.grad is not None


def test_appearance_flow_constraint_value_and_gradients():
    registered = rand(1, 3, 4, 5, seed=1).requires_grad_(True)
    calibrated = rand(1, 3, 4, 5, seed=2).requires_grad_(True)
    mask = torch.ones(1, 1, 4, 5, dtype=torch.float64)
    mask[..., 0] = 0
    assert appearance_flow_constraint(registered.detach(), registered, mask) == 0
    loss = appearance_flow_constraint(calibrated, registered, mask)
    expected = (calibrated - registered).abs().mean(1)[..., 1:].mean()
    torch.testing.assert_close(loss, expected)
    loss.backward()
    assert registered.grad is None and calibrated.grad.abs().sum() > 0


def test_appearance_flow_smoothness_matches_numpy_and_is_zero_for_constant_flow():
    target, registered = rand(1, 3, 5, 6, seed=1), rand(1, 3, 5, 6, seed=2).requires_grad_(True)
    mask = (rand(1, 1, 5, 6, seed=3) > 0.3).double()
    assert appearance_flow_smoothness(torch.full((1, 3, 5, 6), 0.3, dtype=torch.float64), target, registered, mask) == 0
    flow = (rand(1, 3, 5, 6, seed=4) * 2 - 1).requires_grad_(True)
    loss = appearance_flow_smoothness(flow, target, registered, mask)
    c, r, m = flow.detach().numpy(), (target - registered).detach().numpy(), mask.numpy()
    expected = 0.0
    for axis, crop in ((3, m[..., :, :-1]), (2, m[..., :-1, :])):
        term = np.abs(np.diff(c, axis=axis)).mean(1, keepdims=True) * np.exp(
            -np.abs(np.diff(r, axis=axis)).mean(1, keepdims=True)
        )
        expected += (term * crop).sum() / crop.sum()
    np.testing.assert_allclose(float(loss.detach()), expected, rtol=1e-12)
    loss.backward()
    assert registered.grad is None and flow.grad.abs().sum() > 0


# ---------------------------------------------------------------- modules equal functions


def test_modules_equal_functions():
    pred, target = rand(2, 3, 8, 9, seed=1), rand(2, 3, 8, 9, seed=2)
    module = PhotometricLoss(alpha=0.6, ssim_window="gaussian11")
    torch.testing.assert_close(
        module(pred, target), photometric_error(pred, target, alpha=0.6, ssim_window="gaussian11")
    )
    assert "alpha=0.6" in repr(module)
    disp = rand(2, 1, 8, 9, seed=3) + 0.1
    torch.testing.assert_close(
        EdgeAwareSmoothness(normalize=False)(disp, pred), edge_aware_smoothness(disp, pred, normalize=False)
    )
    depth, pseudo = rand(2, 1, 8, 9, seed=4) + 1, rand(2, 1, 8, 9, seed=5) + 1
    keep = (rand(2, 1, 8, 9, seed=6) > 0.2).double()
    torch.testing.assert_close(MaskedDepthL1()(depth, pseudo, keep), masked_depth_l1(depth, pseudo, keep))
    seg = [torch.softmax(rand(2, 3, 8, 9, seed=s), 1) for s in (7, 8)]
    K = make_K(9.0, 9.0, 4.0, 3.5, batch=2, dtype=torch.float64)
    poses = [pose([0.0, 0.01, 0.0], [0.1, 0.0, 0.0])[2].repeat(2, 1, 1)] * 2
    torch.testing.assert_close(
        SemanticConsistencyLoss(normalize="joint")(seg, seg[0], depth + 2, poses, K),
        semantic_consistency(seg, seg[0], depth + 2, poses, K, normalize="joint"),
    )


# ---------------------------------------------------------------- bad input

_IMG = torch.rand(1, 3, 4, 4)
_DEPTH = torch.ones(1, 1, 4, 4)
_K = make_K(4.0, 4.0, 1.5, 1.5)


@pytest.mark.parametrize(
    ("fn", "error", "match"),
    [
        (lambda: photometric_error(_IMG, torch.rand(1, 3, 4, 5)), ValueError, r"target: .*shape of pred"),
        (lambda: photometric_error(_IMG, _IMG, alpha=1.5), ValueError, r"alpha: expected a weight in \[0, 1\]"),
        (lambda: photometric_error(_IMG, _IMG, alpha=-0.1), ValueError, "alpha"),
        (lambda: PhotometricLoss(alpha=2.0), ValueError, "alpha"),
        (lambda: photometric_error(_IMG, _IMG, ssim_window="box5"), ValueError, "ssim_window"),
        (lambda: photometric_error((_IMG * 255).long(), _IMG), TypeError, "pred: expected a floating"),
        (lambda: ssim(_IMG, _IMG, window="gaussian11"), ValueError, "at least 6x6"),
        (lambda: masked_mean(_IMG, torch.ones(1, 1, 4, 5)), ValueError, r"mask: .*shape of x"),
        (
            lambda: masked_mean(_IMG, torch.full((1, 1, 4, 4), 2, dtype=torch.int64)),
            ValueError,
            "mask: expected a bool mask or one holding only 0 and 1",
        ),
        (lambda: masked_mean(_IMG, torch.ones(1, 1, 4, 4, dtype=torch.complex64)), TypeError, "mask: .*bool"),
        (lambda: masked_depth_l1(_DEPTH, _DEPTH, torch.ones(1, 1, 3, 4)), ValueError, r"keep_mask: .*depth_pred"),
        (lambda: masked_depth_l1(_DEPTH, torch.ones(1, 1, 4, 3), _DEPTH), ValueError, r"pseudo_label: .*depth_pred"),
        (lambda: masked_depth_l1(_DEPTH.long(), _DEPTH, _DEPTH), TypeError, "depth_pred"),
        (
            lambda: masked_depth_l1(_DEPTH, _DEPTH, torch.full((1, 1, 4, 4), 3, dtype=torch.uint8)),
            ValueError,
            "keep_mask: expected a bool mask or one holding only 0 and 1",
        ),
        (
            lambda: masked_depth_l1(torch.ones(2, 1, 4, 4), _DEPTH, _DEPTH),
            ValueError,
            r"depth_pred: batch 2 does not match pseudo_label and keep_mask \(batch 1\)",
        ),
        (lambda: masked_depth_l1(_DEPTH, _DEPTH, _DEPTH, source_depth=_DEPTH), ValueError, "T_src_from_tgt: required"),
        (lambda: masked_depth_l1(_DEPTH, _DEPTH, _DEPTH, K_tgt=_K), ValueError, "K_tgt: only used with source_depth"),
        (lambda: edge_aware_smoothness(_IMG, _IMG), ValueError, r"disp: expected shape \(B, 1, H, W\)"),
        (lambda: edge_aware_smoothness(_DEPTH, torch.rand(1, 3, 4, 5)), ValueError, "image: expected shape"),
        (lambda: flow_smoothness(torch.zeros(1, 2, 4, 4, dtype=torch.int32)), TypeError, "flow"),
        (lambda: min_reprojection([_DEPTH, torch.ones(1, 1, 4, 5)]), ValueError, r"errors\[1\]"),
        (lambda: min_reprojection([]), ValueError, "errors: .*empty"),
        (lambda: min_reprojection([_DEPTH], [torch.ones(1, 1, 5, 4)]), ValueError, "identity_errors"),
        (lambda: min_reprojection([_DEPTH], noise_std=-1.0), ValueError, "noise_std"),
        (
            lambda: semantic_consistency_from_warped([_IMG], [_DEPTH, _DEPTH], _IMG),
            ValueError,
            "valid_list: .*one mask",
        ),
        (lambda: semantic_consistency_from_warped(_IMG, [_DEPTH], _IMG), TypeError, "warped_list: expected a sequence"),
        (
            lambda: semantic_consistency_from_warped([torch.rand(1, 2, 4, 4)], [_DEPTH], _IMG),
            ValueError,
            r"warped_list\[0\]: .*seg_target",
        ),
        (lambda: semantic_consistency_from_warped([_IMG], [_DEPTH], _IMG, normalize="mean"), ValueError, "normalize"),
        (
            lambda: semantic_consistency([_IMG], _IMG, _DEPTH, [torch.eye(4)[None]] * 2, _K),
            ValueError,
            "T_src_from_tgt_list",
        ),
        (
            lambda: semantic_consistency([torch.rand(1, 2, 4, 4)], _IMG, _DEPTH, [torch.eye(4)[None]], _K),
            ValueError,
            r"seg_sources\[0\]",
        ),
        (
            lambda: semantic_consistency([_IMG], _IMG, torch.ones(1, 1, 4, 5), [torch.eye(4)[None]], _K),
            ValueError,
            r"seg_target: spatial size 4x4 does not match depth_tgt \(4x5\).*upsample_segmentation",
        ),
        (lambda: appearance_flow_smoothness(_IMG, _IMG, _IMG, torch.ones(1, 3, 4, 4)), ValueError, "mask"),
        (lambda: appearance_flow_constraint(_IMG, torch.rand(1, 3, 4, 5), _DEPTH), ValueError, "registered_source"),
    ],
)
def test_exception(fn, error, match):
    with pytest.raises(error, match=match):
        fn()


# ---------------------------------------------------------------- the docs page's snippet


def test_docs_snippet_runs():
    import doctest
    from pathlib import Path

    page = Path(__file__).resolve().parents[1] / "docs" / "api" / "losses.md"
    result = doctest.testfile(str(page), module_relative=False, verbose=False)
    assert result.attempted > 10 and result.failed == 0


# ---- mask types: bool, 0/1 integer and 0/1 float masks are the same mask --------------------------


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64, torch.uint8, torch.int32, torch.int64])
def test_a_0_1_mask_of_any_dtype_gives_the_loss_of_the_bool_mask(dtype):
    gen = torch.Generator().manual_seed(5)
    pred, label = torch.rand(2, 1, 6, 7, generator=gen) + 1, torch.rand(2, 1, 6, 7, generator=gen) + 1
    keep = torch.rand(2, 1, 6, 7, generator=gen) < 0.6
    with_bool = masked_depth_l1(pred, label, keep)
    torch.testing.assert_close(masked_depth_l1(pred, label, keep.to(dtype)), with_bool, rtol=0, atol=0)
    torch.testing.assert_close(masked_mean(pred, keep.to(dtype)), masked_mean(pred, keep), rtol=0, atol=0)
    # The mask matters here: all-ones gives another value, so the equality is not vacuous.
    assert not torch.equal(masked_depth_l1(pred, label, torch.ones_like(keep)), with_bool)


def test_float_mask_weights_still_weight_the_loss():
    x = torch.tensor([[[[1.0, 3.0]]]])
    weights = torch.tensor([[[[0.25, 0.75]]]])
    torch.testing.assert_close(masked_mean(x, weights), torch.tensor((0.25 + 2.25) / 1.0))
