"""Tests for reflectdepth.losses: window statistics, PASSIM, SSIM, photometric error, Dice,
smoothness and the masked reduction."""

import math

import kornia
import pytest
import torch
import torch.nn.functional as F

from reflectdepth import losses


def textured(*shape, low=0.1, high=0.9):
    """Random texture with a non-zero mean, values in [low, high]."""
    return low + (high - low) * torch.rand(*shape)


def naive_moments(x, y, k):
    """The five moments by five reflection-padded avg_pool2d calls (the slow reference)."""
    r = k // 2

    def box(t):
        return F.avg_pool2d(F.pad(t, (r, r, r, r), mode="reflect"), k, stride=1)

    return box(x), box(y), box(x * x), box(y * y), box(x * y)


# --- window statistics -------------------------------------------------------------------------


@pytest.mark.parametrize("k", [1, 3, 5, 7])
def test_local_moments_equal_five_avg_pools(k):
    x, y = torch.rand(2, 3, 20, 28), torch.rand(2, 3, 20, 28)
    fast = losses.local_moments(x, y, kernel_size=k)
    for got, want in zip(fast, naive_moments(x, y, k), strict=True):
        assert got.shape == (2, 3, 20, 28)
        torch.testing.assert_close(got, want, atol=1e-6, rtol=0)


def test_gaussian_window_weights():
    w = losses.window_1d(5, gaussian=True)
    offsets = torch.arange(5.0) - 2
    want = torch.exp(-(offsets**2) / (2 * 1.5**2))
    torch.testing.assert_close(w, want / want.sum())
    torch.testing.assert_close(losses.window_1d(5), torch.full((5,), 0.2))
    assert losses.window_1d(5, gaussian=True, sigma=3.0)[0] > w[0]  # wider sigma, flatter


@pytest.mark.parametrize("shape", [(1, 1, 1, 1), (1, 2, 1, 9), (1, 1, 6, 1), (3, 1, 2, 3)])
def test_local_moments_tiny_images_keep_shape(shape):
    x, y = torch.rand(shape), torch.rand(shape)
    mu_x, mu_y, e_xx, _, e_xy = losses.local_moments(x, y, kernel_size=5)
    assert mu_x.shape == shape and e_xy.shape == shape
    if shape[2] == shape[3] == 1:
        torch.testing.assert_close(mu_x, x)
        torch.testing.assert_close(e_xx, x * x)
    assert torch.isfinite(losses.passim(x, y)).all()


@pytest.mark.parametrize("bad", [0, -1, 2, 4, 3.0, True])
def test_kernel_size_validation(bad):
    x = torch.rand(1, 1, 8, 8)
    with pytest.raises(ValueError, match="kernel_size must be an odd integer >= 1"):
        losses.passim(x, x, kernel_size=bad)
    with pytest.raises(ValueError, match="kernel_size"):
        losses.ssim(x, x, kernel_size=bad)


def test_shape_mismatch_raises():
    with pytest.raises(ValueError, match="same shape"):
        losses.passim(torch.rand(1, 3, 8, 8), torch.rand(1, 3, 8, 9))
    with pytest.raises(ValueError, match=r"\(B, C, H, W\)"):
        losses.passim(torch.rand(3, 8, 8), torch.rand(3, 8, 8))


# --- PASSIM ------------------------------------------------------------------------------------


@pytest.mark.parametrize("gaussian", [False, True])
@pytest.mark.parametrize("k", [3, 5, 11])
def test_passim_identity(k, gaussian):
    x = textured(2, 3, 24, 32)
    torch.testing.assert_close(
        losses.passim(x, x, k, gaussian), torch.ones_like(x), atol=1e-4, rtol=0
    )


@pytest.mark.parametrize("scale", [0.3, 0.7, 2.0])
def test_passim_invariant_to_proportional_darkening(scale):
    x = textured(2, 3, 24, 32)
    for gaussian in (False, True):
        p = losses.passim(x, scale * x, kernel_size=5, gaussian=gaussian)
        torch.testing.assert_close(p, torch.ones_like(p), atol=1e-4, rtol=0)


def test_ssim_does_not_score_darkened_copy_one():
    """Why PASSIM exists: SSIM's luminance term penalises a darkened reflection."""
    x = textured(2, 3, 24, 32)
    assert losses.ssim(x, 0.4 * x, kernel_size=5).mean() < 0.8
    assert losses.passim(x, 0.4 * x, kernel_size=5).mean() > 0.9999


@pytest.mark.parametrize("gaussian", [False, True])
@pytest.mark.parametrize("k", [3, 5, 7, 11])
def test_passim_symmetric_and_bounded(k, gaussian):
    x, y = textured(3, 3, 20, 24), textured(3, 3, 20, 24)
    y = 0.5 * y + 0.5 * (1 - x)  # partly anti-correlated, so negative values occur
    p = losses.passim(x, y, k, gaussian)
    torch.testing.assert_close(p, losses.passim(y, x, k, gaussian), atol=1e-6, rtol=0)
    assert p.min() >= -1 - 1e-6 and p.max() <= 1 + 1e-6
    assert p.min() < 0  # the range check is not vacuous


def test_passim_flat_and_dark_patches_score_one():
    flat_a = torch.full((1, 3, 16, 16), 0.83)
    flat_b = torch.full((1, 3, 16, 16), 0.21)
    torch.testing.assert_close(losses.passim(flat_a, flat_b), torch.ones(1, 3, 16, 16))
    dark = torch.zeros(1, 3, 16, 16)
    torch.testing.assert_close(
        losses.passim(dark, textured(1, 3, 16, 16, low=0, high=1e-3)),
        torch.ones(1, 3, 16, 16),
        atol=1e-3,
        rtol=0,
    )


def test_passim_flat_blocks_float32_noise_is_small():
    """Bright flat 16x16 blocks (different levels in x and y): rounding must not move PASSIM."""

    def blocks():
        levels = 0.5 + 0.5 * torch.rand(2, 3, 4, 4)
        return levels.repeat_interleave(16, 2).repeat_interleave(16, 3)

    p = losses.passim(blocks(), blocks(), kernel_size=11)
    idx = torch.arange(64) % 16
    inner = (idx >= 5) & (idx < 11)
    interior = inner[:, None] & inner[None, :]
    assert (p - 1).abs()[..., interior].max() < 5e-3


def test_passim_lower_for_unrelated_than_darkened():
    x = textured(2, 3, 32, 32)
    unrelated = textured(2, 3, 32, 32)
    darkened = 0.35 * x + 0.01 * torch.rand_like(x)
    assert losses.passim(x, darkened).mean() > 0.95
    assert losses.passim(x, unrelated).mean() < 0.2


def test_box_and_gaussian_windows_differ():
    x = textured(1, 3, 24, 24)
    y = (x + 0.1 * torch.randn_like(x)).clamp(0, 1)
    diff = (losses.passim(x, y, 5, False) - losses.passim(x, y, 5, True)).abs().max()
    assert diff > 1e-2


def _assert_finite_grads(fn, *inputs):
    inputs = [t.clone().requires_grad_(True) for t in inputs]
    fn(*inputs).sum().backward()
    for t in inputs:
        assert t.grad is not None and torch.isfinite(t.grad).all()
    return inputs


@pytest.mark.parametrize("gaussian", [False, True])
def test_passim_gradients_finite(gaussian):
    x = textured(1, 3, 16, 16)

    def fn(a, b):
        return losses.passim(a, b, 5, gaussian)

    _assert_finite_grads(fn, x, x.clone())  # x == y
    _assert_finite_grads(fn, x, textured(1, 3, 16, 16))
    flat = torch.full((1, 3, 16, 16), 0.6)
    _assert_finite_grads(fn, flat, flat * 0.5)  # constant patches
    _assert_finite_grads(fn, torch.zeros(1, 3, 16, 16), torch.zeros(1, 3, 16, 16))


def test_passim_and_ssim_gradcheck_float64():
    x = textured(1, 2, 5, 6).double().requires_grad_(True)
    y = textured(1, 2, 5, 6).double().requires_grad_(True)
    assert torch.autograd.gradcheck(lambda a, b: losses.passim(a, b, 3), (x, y), fast_mode=True)
    assert torch.autograd.gradcheck(lambda a, b: losses.ssim(a, b, 3, True), (x, y), fast_mode=True)


def test_half_precision_inputs_computed_in_float32():
    x = textured(1, 3, 16, 16)
    p = losses.passim(x.bfloat16(), (0.5 * x).bfloat16())
    assert p.dtype == torch.float32
    torch.testing.assert_close(p, torch.ones_like(p), atol=1e-3, rtol=0)


# --- SSIM --------------------------------------------------------------------------------------


def test_ssim_gaussian_matches_kornia():
    """kornia.metrics.ssim: Gaussian σ = 1.5, reflect padding ('same'), c1/c2 for max_val=1."""
    x = torch.rand(2, 3, 32, 40)
    y = (x + 0.2 * torch.randn_like(x)).clamp(0, 1)
    ours = losses.ssim(x, y, kernel_size=11, gaussian=True)
    theirs = kornia.metrics.ssim(x, y, 11, max_val=1.0, padding="same")
    torch.testing.assert_close(ours, theirs, atol=1e-4, rtol=0)


def test_ssim_hand_value_on_flat_patches():
    """Flat patches: only the luminance term remains, (2ab + c1)/(a² + b² + c1)."""
    a, b, c1 = 0.6, 0.3, 0.01**2
    s = losses.ssim(torch.full((1, 1, 5, 5), a), torch.full((1, 1, 5, 5), b))
    torch.testing.assert_close(s, torch.full_like(s, (2 * a * b + c1) / (a * a + b * b + c1)))
    x = textured(1, 3, 12, 12)
    torch.testing.assert_close(losses.ssim(x, x), torch.ones_like(x), atol=1e-5, rtol=0)


# --- photometric error -------------------------------------------------------------------------


@pytest.mark.parametrize("variant", losses.PHOTOMETRIC_VARIANTS)
def test_photometric_error_zero_for_identical(variant):
    x = textured(2, 3, 16, 20)
    pe = losses.photometric_error(x, x.clone(), variant)
    assert pe.shape == (2, 1, 16, 20)
    # passim+l1 keeps the documented floor alpha/2 * sqrt(SQRT_EPS) = 3.75e-4
    assert pe.max() <= 0.75 / 2 * math.sqrt(losses.SQRT_EPS) + 1e-6


def test_photometric_error_l1_constant_offset():
    x = textured(1, 3, 8, 8, low=0.1, high=0.7)
    pe = losses.photometric_error(x, x + 0.2, variant="l1")
    torch.testing.assert_close(pe, torch.full((1, 1, 8, 8), 0.2), atol=1e-6, rtol=0)
    # ssim+l1 on flat images: alpha/2 (1 - luminance) + (1 - alpha) 0.2, by hand
    a, b, c1 = 0.5, 0.7, 0.01**2
    lum = (2 * a * b + c1) / (a * a + b * b + c1)
    pe = losses.photometric_error(
        torch.full((1, 3, 8, 8), a), torch.full((1, 3, 8, 8), b), "ssim+l1"
    )
    torch.testing.assert_close(pe, torch.full_like(pe, 0.375 * (1 - lum) + 0.25 * 0.2))
    # passim+l1 on flat images: PASSIM = 1 (floored), SmoothL1(0.2) = 0.5 * 0.04
    pe = losses.photometric_error(torch.full((1, 3, 8, 8), a), torch.full((1, 3, 8, 8), b))
    want = 0.375 * math.sqrt(losses.SQRT_EPS) + 0.25 * 0.5 * 0.2**2
    torch.testing.assert_close(pe, torch.full_like(pe, want))


def test_photometric_error_variant_ordering():
    x = textured(2, 3, 32, 32)
    close = (x + 0.02 * torch.randn_like(x)).clamp(0, 1)
    far = textured(2, 3, 32, 32)
    darkened = 0.4 * x
    for variant in losses.PHOTOMETRIC_VARIANTS:
        assert (
            losses.photometric_error(x, close, variant).mean()
            < losses.photometric_error(x, far, variant).mean()
        )
    # a darkened reflection: PASSIM's structural term is ~0, SSIM's is not
    assert (
        losses.photometric_error(x, darkened, "passim+l1").mean()
        < 0.5 * losses.photometric_error(x, darkened, "ssim+l1").mean()
    )


def test_photometric_error_unknown_variant():
    x = torch.rand(1, 3, 8, 8)
    with pytest.raises(ValueError, match="valid: passim\\+l1, ssim\\+l1, l1"):
        losses.photometric_error(x, x, variant="ssim")
    with pytest.raises(ValueError, match="unknown photometric variant"):
        losses.PhotometricError(variant="mse")


def test_photometric_error_gradients_finite_at_equality():
    x = textured(1, 3, 16, 16)
    flat = torch.full((1, 3, 16, 16), 0.4)
    for target in (x, flat):
        inputs = _assert_finite_grads(
            lambda a, b: losses.photometric_error(a, b, "passim+l1"), target, target.clone()
        )
        assert inputs[1].grad.abs().max() < 1e3


def test_module_forms_match_functions():
    x, y = textured(1, 3, 12, 12), textured(1, 3, 12, 12)
    torch.testing.assert_close(losses.PASSIM(7, True)(x, y), losses.passim(x, y, 7, True))
    torch.testing.assert_close(
        losses.PhotometricError("ssim+l1", 0.85, 3)(x, y),
        losses.photometric_error(x, y, "ssim+l1", 0.85, 3),
    )


# --- reduction, Dice, smoothness ---------------------------------------------------------------


def test_masked_mean():
    values = torch.tensor([[[[1.0, 2.0], [3.0, float("nan")]]]])
    valid = torch.tensor([[[[1.0, 0.0], [1.0, 0.0]]]])
    assert losses.masked_mean(values, valid).item() == pytest.approx(2.0)
    assert losses.masked_mean(values, valid.bool()).item() == pytest.approx(2.0)
    nothing = losses.masked_mean(values.nan_to_num().requires_grad_(), torch.zeros_like(valid))
    assert nothing.item() == 0.0 and nothing.requires_grad
    two_channel = torch.arange(8.0).view(1, 2, 2, 2)  # mask (B,1,H,W) broadcasts over channels
    mask = torch.tensor([[[[1.0, 0.0], [0.0, 0.0]]]])
    assert losses.masked_mean(two_channel, mask).item() == pytest.approx((0 + 4) / 2)


def test_dice_loss_values():
    target = (torch.rand(2, 1, 8, 8) > 0.5).float()
    assert losses.dice_loss(target, target).item() == pytest.approx(0.0, abs=1e-7)
    big = torch.zeros(1, 1, 32, 32)
    big[..., :16] = 1
    disjoint = losses.dice_loss(big, 1 - big).item()
    assert disjoint == pytest.approx(1 - 1 / (512 + 512 + 1))
    p = torch.tensor([0.5, 1.0, 0.0, 0.2]).view(1, 1, 2, 2)
    g = torch.tensor([1.0, 1.0, 0.0, 0.0]).view(1, 1, 2, 2)
    # 2*sum(pg) = 3, sum(p^2) = 1.29, sum(g^2) = 2
    assert losses.dice_loss(p, g).item() == pytest.approx(1 - 4 / 4.29, abs=1e-6)
    # per image then averaged: perfect image (0) and the one above
    both = losses.dice_loss(torch.cat([g, p]), torch.cat([g, g])).item()
    assert both == pytest.approx((1 - 4 / 4.29) / 2, abs=1e-6)
    assert losses.DiceLoss()(p, g).item() == pytest.approx(1 - 4 / 4.29, abs=1e-6)


def test_smoothness_values():
    image = torch.rand(2, 3, 8, 8)
    assert losses.edge_aware_smoothness(torch.full((2, 1, 8, 8), 0.3), image).item() == 0.0
    disp = torch.tensor([[1.0, 2.0], [3.0, 4.0]]).view(1, 1, 2, 2)  # mean 2.5
    flat = torch.zeros(1, 3, 2, 2)
    # normalised [[.4, .8], [1.2, 1.6]]: |dx| = .4, .4 ; |dy| = .8, .8
    assert losses.edge_aware_smoothness(disp, flat).item() == pytest.approx(1.2, abs=1e-6)
    ramp = torch.tensor([[0.0, 1.0], [0.0, 1.0]]).expand(1, 3, 2, 2)  # |dI/dx| = 1, |dI/dy| = 0
    want = 0.4 * math.exp(-1.0) + 0.8
    assert losses.edge_aware_smoothness(disp, ramp).item() == pytest.approx(want, abs=1e-6)
    # width 1: no horizontal term; column [1, 3] -> normalised [.5, 1.5]
    col = torch.tensor([1.0, 3.0]).view(1, 1, 2, 1)
    assert losses.edge_aware_smoothness(col, torch.zeros(1, 3, 2, 1)).item() == pytest.approx(1.0)
    # scale-free: multiplying disparity by a constant changes nothing
    d = torch.rand(2, 1, 8, 8) + 0.1
    torch.testing.assert_close(
        losses.edge_aware_smoothness(5 * d, image), losses.edge_aware_smoothness(d, image)
    )
