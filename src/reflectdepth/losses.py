"""Loss terms for water segmentation and reflection-supervised depth (DESIGN §3).

Pure, batched functions on ``(B, C, H, W)`` float tensors: PASSIM (the paper's photometric
adaptive SSIM), SSIM, L1 / SmoothL1, the photometric re-projection error that combines them,
edge-aware smoothness and Dice. Image losses return **per-pixel maps**; the one reduction over
valid pixels is :func:`masked_mean`, so callers decide what counts (:func:`photometric_term`
builds the training's truncated photometric term on it). All window statistics come from
:func:`local_moments`, one separable depthwise convolution over five stacked maps with
reflection padding, so every map keeps the input's ``H × W``. Images are expected in ``[0, 1]``
(the default epsilons assume that range). Half-precision inputs are evaluated in float32 with
autocast disabled, because second moments cancel catastrophically in 16 bits.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from reflectdepth.constants import (  # noqa: F401 - re-exported: losses.SQRT_EPS etc.
    DEFAULT_SIGMA,
    PASSIM_EPS,
    PHOTOMETRIC_VARIANTS,
    SQRT_EPS,
)


def _check_kernel_size(kernel_size: int) -> None:
    if isinstance(kernel_size, bool) or not isinstance(kernel_size, int):
        raise ValueError(f"kernel_size must be an odd integer >= 1, got {kernel_size!r}")
    if kernel_size < 1 or kernel_size % 2 == 0:
        raise ValueError(f"kernel_size must be an odd integer >= 1, got {kernel_size}")


def _check_pair(x: torch.Tensor, y: torch.Tensor) -> None:
    if x.ndim != 4:
        raise ValueError(f"expected images of shape (B, C, H, W), got {tuple(x.shape)}")
    if x.shape != y.shape:
        raise ValueError(
            f"images must have the same shape, got {tuple(x.shape)} and {tuple(y.shape)}"
        )


def _check_variant(variant: str) -> None:
    if variant not in PHOTOMETRIC_VARIANTS:
        valid = ", ".join(PHOTOMETRIC_VARIANTS)
        raise ValueError(f"unknown photometric variant {variant!r}; valid: {valid}")


def _compute_dtype(*tensors: torch.Tensor) -> torch.dtype:
    dtype = torch.promote_types(tensors[0].dtype, tensors[-1].dtype)
    return torch.float32 if dtype in (torch.float16, torch.bfloat16) else dtype


def _reflect_index(size: int, radius: int, device: torch.device) -> torch.Tensor:
    """Indices of a reflect-101 padding of ``radius`` on an axis of ``size`` (any size >= 1)."""
    idx = torch.arange(-radius, size + radius, device=device)
    if size == 1:
        return torch.zeros_like(idx)
    period = 2 * size - 2
    idx = idx.remainder(period)
    return torch.minimum(idx, period - idx)


def _reflect_pad(t: torch.Tensor, radius: int) -> torch.Tensor:
    """Reflection padding (``'reflect'``: edge not repeated) that also works for tiny images."""
    h, w = t.shape[-2:]
    if radius < h and radius < w:
        return F.pad(t, (radius, radius, radius, radius), mode="reflect")
    # torch's reflect mode needs pad < size; extend the reflection periodically instead.
    t = t.index_select(-2, _reflect_index(h, radius, t.device))
    return t.index_select(-1, _reflect_index(w, radius, t.device))


def window_1d(
    kernel_size: int,
    gaussian: bool = False,
    sigma: float | None = None,
    dtype: torch.dtype = torch.float32,
    device: torch.device | str | None = None,
) -> torch.Tensor:
    """1-D window weights ``(kernel_size,)`` summing to 1: uniform (box) or sampled Gaussian.

    The Gaussian samples ``exp(-n² / 2σ²)`` at integer offsets ``n`` from the centre; ``sigma``
    defaults to :data:`DEFAULT_SIGMA` = 1.5 px whatever the kernel size (the paper does not
    state its σ; 1.5 is SSIM's), so the size then only sets the truncation.
    """
    _check_kernel_size(kernel_size)
    if not gaussian:
        return torch.full((kernel_size,), 1.0 / kernel_size, dtype=dtype, device=device)
    sigma = DEFAULT_SIGMA if sigma is None else float(sigma)
    if sigma <= 0:
        raise ValueError(f"sigma must be > 0, got {sigma}")
    offsets = torch.arange(kernel_size, dtype=torch.float64) - kernel_size // 2
    weights = torch.exp(-(offsets**2) / (2.0 * sigma**2))
    return (weights / weights.sum()).to(dtype=dtype, device=device)


def local_moments(
    x: torch.Tensor,
    y: torch.Tensor,
    kernel_size: int = 5,
    gaussian: bool = False,
    sigma: float | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Weighted local moments ``(E[x], E[y], E[x²], E[y²], E[xy])``, each ``(B, C, H, W)``.

    The five maps are stacked along channels and filtered by ONE separable depthwise
    convolution (a horizontal and a vertical 1-D pass, ``groups = 5C``) of the window from
    :func:`window_1d`, after reflection padding by ``kernel_size // 2``. Inputs are
    ``(B, C, H, W)`` of equal shape; 16-bit inputs are computed (and returned) in float32.
    """
    _check_pair(x, y)
    _check_kernel_size(kernel_size)
    dtype = _compute_dtype(x, y)
    with torch.autocast(device_type=x.device.type, enabled=False):
        x, y = x.to(dtype), y.to(dtype)
        channels = 5 * x.shape[1]
        stacked = _reflect_pad(torch.cat([x, y, x * x, y * y, x * y], dim=1), kernel_size // 2)
        win = window_1d(kernel_size, gaussian, sigma, dtype=dtype, device=x.device)
        weight_x = win.view(1, 1, 1, -1).repeat(channels, 1, 1, 1)
        weight_y = win.view(1, 1, -1, 1).repeat(channels, 1, 1, 1)
        out = F.conv2d(F.conv2d(stacked, weight_x, groups=channels), weight_y, groups=channels)
    return tuple(out.split(x.shape[1], dim=1))


def _local_statistics(
    x: torch.Tensor, y: torch.Tensor, kernel_size: int, gaussian: bool, sigma: float | None
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """``(μx, μy, σx², σy², σxy)``; variances clamped at 0.

    The moments are taken of the images minus their (detached) per-image, per-channel mean:
    variance and covariance are exactly shift-invariant, and the shift makes ``E[x²] − μ²``
    cancel about 5-10x less in float32 on bright flat patches.
    """
    _check_pair(x, y)
    dtype = _compute_dtype(x, y)
    x, y = x.to(dtype), y.to(dtype)
    shift_x = x.detach().mean(dim=(2, 3), keepdim=True)
    shift_y = y.detach().mean(dim=(2, 3), keepdim=True)
    mu_x, mu_y, e_xx, e_yy, e_xy = local_moments(
        x - shift_x, y - shift_y, kernel_size, gaussian, sigma
    )
    var_x = (e_xx - mu_x * mu_x).clamp_min(0.0)
    var_y = (e_yy - mu_y * mu_y).clamp_min(0.0)
    cov_xy = e_xy - mu_x * mu_y
    return mu_x + shift_x, mu_y + shift_y, var_x, var_y, cov_xy


def passim(
    x: torch.Tensor,
    y: torch.Tensor,
    kernel_size: int = 5,
    gaussian: bool = False,
    eps: float = PASSIM_EPS,
    sigma: float | None = None,
) -> torch.Tensor:
    r"""Photometric adaptive SSIM map (paper eqs. 6-8), ``(B, C, H, W)`` in ``[-1, 1]``.

    PASSIM keeps SSIM's contrast and structure terms (β = γ = 1) but on mean-normalised
    statistics ``σ̂ = σ/μ``, ``σ̂xy = σxy/(μx μy)``, and drops the luminance term, so a
    reflection that is a proportionally darkened copy ``y = k·x`` (k > 0) scores 1::

        c·s = 2σ̂xσ̂y/(σ̂x² + σ̂y²) · σ̂xy/(σ̂xσ̂y) = 2σ̂xy/(σ̂x² + σ̂y²)
            = 2 μx μy σxy / (σx² μy² + σy² μx²)          (multiply by μx² μy²)

    We implement ``(2·μx·μy·σxy + ε) / (σx²·μy² + σy²·μx² + ε)``. The paper's printed
    "simplified" form drops the factor 2 (identical patches would then score 0.5); this is the
    corrected form. It is symmetric, ``|PASSIM| ≤ 1`` (AM-GM), and exactly 1 for ``y = k·x``.

    Numerics: window statistics come from :func:`local_moments` (box weights by default,
    Gaussian with ``gaussian=True``; reflection padding). Variances are clamped at 0, and the
    numerator's ``2μxμyσxy`` is clamped to ``±(σx²μy² + σy²μx²)`` -- the AM-GM bound, a no-op in
    exact arithmetic -- so float32 rounding on flat patches cannot leave ``[-1, 1]``.
    ``ε`` (default :data:`PASSIM_EPS` = 1e-5, for images in [0, 1]) makes flat or dark
    (μ ≈ 0) patches score ``ε/ε = 1`` and keeps the denominator ≥ ε, so gradients are finite;
    it is ~300x above the residual float32 noise of ``μ²σ²`` on bright flat patches (window 11;
    flat pairs then score 1 within 3e-3) and below the ``μ²σ²`` of visible texture (≈ 1.4e-4
    for μ = 0.4, σ = 0.03). Being absolute, ε weighs dark, low-contrast patches towards 1.

    Args:
        x, y: images ``(B, C, H, W)``, values in [0, 1].
        kernel_size: odd window size (paper: 5 box on WRS, 11 for real photos).
        gaussian: Gaussian instead of box window weights.
        eps: stabiliser ε (see above).
        sigma: Gaussian σ in pixels (default 1.5); ignored for the box window.
    """
    mu_x, mu_y, var_x, var_y, cov_xy = _local_statistics(x, y, kernel_size, gaussian, sigma)
    bound = var_x * mu_y * mu_y + var_y * mu_x * mu_x
    num = torch.minimum(torch.maximum(2.0 * mu_x * mu_y * cov_xy, -bound), bound)
    return (num + eps) / (bound + eps)


def ssim(
    x: torch.Tensor,
    y: torch.Tensor,
    kernel_size: int = 3,
    gaussian: bool = False,
    c1: float = 0.01**2,
    c2: float = 0.03**2,
    sigma: float | None = None,
) -> torch.Tensor:
    """SSIM map (Wang et al. 2004) ``(B, C, H, W)``, for images in [0, 1].

    ``((2μxμy + c1)(2σxy + c2)) / ((μx² + μy² + c1)(σx² + σy² + c2))`` with local statistics
    from :func:`local_moments` (reflection padding). The defaults -- a 3x3 box window -- are the
    usual self-supervised-depth choice (Monodepth2); ``kernel_size=11, gaussian=True`` is the
    original SSIM (σ = 1.5) and matches ``kornia.metrics.ssim(x, y, 11)``.
    """
    mu_x, mu_y, var_x, var_y, cov_xy = _local_statistics(x, y, kernel_size, gaussian, sigma)
    num = (2.0 * mu_x * mu_y + c1) * (2.0 * cov_xy + c2)
    den = (mu_x * mu_x + mu_y * mu_y + c1) * (var_x + var_y + c2)
    return num / den


def l1(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Per-pixel absolute difference ``|x − y|``, same shape as the inputs."""
    return (x - y).abs()


def smooth_l1(x: torch.Tensor, y: torch.Tensor, beta: float = 1.0) -> torch.Tensor:
    """Per-pixel SmoothL1 (Huber / Fast R-CNN): ``0.5·d²/β`` if ``|d| < β`` else ``|d| − 0.5·β``.

    ``beta`` defaults to 1.0, torch's and Fast R-CNN's value (the paper cites Fast R-CNN and
    gives none); note that for images in [0, 1] that is ``0.5·d²`` everywhere.
    """
    return F.smooth_l1_loss(x, y, reduction="none", beta=beta)


def photometric_error(
    target: torch.Tensor,
    pred: torch.Tensor,
    variant: str = "passim+l1",
    alpha: float = 0.75,
    kernel_size: int = 5,
    gaussian: bool = False,
    beta: float = 1.0,
) -> torch.Tensor:
    """Per-pixel photometric re-projection error ``(B, 1, H, W)`` (paper eq. 5), channel mean.

    ``target`` is the real image, ``pred`` the view synthesised from the reflection, both
    ``(B, C, H, W)`` in [0, 1]. Variants (the paper's ablation):

    - ``"passim+l1"`` (paper): ``α/2·sqrt(max(1 − PASSIM, SQRT_EPS)) + (1 − α)·SmoothL1``;
      the floor keeps the square root's gradient finite (zero where the images match).
    - ``"ssim+l1"``: ``α/2·(1 − SSIM) + (1 − α)·L1``. Monodepth2's classic form is the same
      with α = 0.85; we keep α = 0.75 for a like-for-like ablation unless the caller passes
      another.
    - ``"l1"``: ``L1`` only (``alpha`` unused).

    ``kernel_size``/``gaussian`` set the PASSIM/SSIM window; ``beta`` is SmoothL1's β.
    Unknown variants raise ``ValueError``.
    """
    _check_variant(variant)
    _check_pair(target, pred)
    if variant == "l1":
        error = l1(target, pred)
    elif variant == "ssim+l1":
        structure = 1.0 - ssim(target, pred, kernel_size, gaussian)
        error = alpha / 2.0 * structure + (1.0 - alpha) * l1(target, pred)
    else:
        structure = (1.0 - passim(target, pred, kernel_size, gaussian)).clamp_min(SQRT_EPS).sqrt()
        error = alpha / 2.0 * structure + (1.0 - alpha) * smooth_l1(target, pred, beta)
    return error.mean(dim=1, keepdim=True)


def masked_mean(values: torch.Tensor, valid: torch.Tensor | None = None) -> torch.Tensor:
    """Mean of ``values`` over valid pixels -> scalar; THE reduction for per-pixel loss maps.

    ``valid`` (bool or float weights, broadcastable to ``values``; ``None`` = all valid) selects
    pixels; float weights are honoured as weights. Invalid pixels are excluded with
    ``torch.where``, so NaN/inf there does not leak into the value. With no valid pixel the
    result is 0 (still attached to the graph), never NaN.
    """
    if valid is None:
        return values.mean()
    weights = valid.to(values.dtype).expand_as(values)
    selected = torch.where(weights > 0, values, torch.zeros_like(values))
    return (selected * weights).sum() / weights.sum().clamp_min(torch.finfo(values.dtype).tiny)


def photometric_term(
    pe: torch.Tensor,
    valid: torch.Tensor,
    keep: torch.Tensor,
    pe_cap: float | torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Reduce a photometric error map to the training term -> ``(loss, capped_frac)``.

    Args:
        pe: ``(B, 1, H, W)`` per-pixel photometric error.
        valid: ``(B, 1, H, W)`` 1 where the reflection sample exists (``reflection_warp``).
        keep: ``(B, 1, H, W)`` 1 on non-water pixels (the pixels the loss is about).
        pe_cap: ``None``: the mean of ``pe`` over ``valid·keep`` (paper; ``capped_frac`` is
            ``None``). A number τ (float or 0-d tensor, no gradient): the truncated loss
            ``cost = min(pe, τ)`` on valid pixels and ``cost = τ`` on invalid ones, averaged
            over **all** ``keep`` pixels — a fixed cost, not a smaller denominator, so moving a
            pixel out of the valid set or onto a no-correspondence match cannot lower the loss.

    Returns:
        The scalar loss, and for a cap the fraction of ``keep`` pixels that cost τ (invalid or
        ``pe ≥ τ``; detached).
    """
    if pe_cap is None:
        return masked_mean(pe, valid * keep), None
    cap = torch.as_tensor(pe_cap, dtype=pe.dtype, device=pe.device).detach()
    ok = (valid * keep) > 0.5
    cost = torch.where(ok, torch.minimum(pe, cap), cap.expand_as(pe))
    loss = masked_mean(cost, keep)
    capped = (~ok | (pe >= cap)) & (keep > 0.5)
    frac = capped.sum().to(pe.dtype) / (keep > 0.5).sum().clamp_min(1).to(pe.dtype)
    return loss, frac.detach()


def _mean_or_zero(t: torch.Tensor) -> torch.Tensor:
    # An image of width (height) 1 has no horizontal (vertical) gradient: that term is 0.
    return t.mean() if t.numel() > 0 else t.sum()


def edge_aware_smoothness(disp: torch.Tensor, image: torch.Tensor) -> torch.Tensor:
    """Edge-aware smoothness (paper, after Monodepth) -> scalar.

    ``mean|∂x d*|·exp(−|∂x I|) + mean|∂y d*|·exp(−|∂y I|)`` where ``d* = disp / mean(disp)`` per
    image (mean over H, W; scale-free) and ``|∂I|`` is the absolute forward difference averaged
    over colour channels. ``disp`` is ``(B, 1, H, W)`` inverse depth (or disparity), ``image``
    ``(B, C, H, W)`` with the same ``H, W``. Means run over all gradient positions.
    """
    if disp.ndim != 4 or image.ndim != 4 or disp.shape[-2:] != image.shape[-2:]:
        raise ValueError(
            "disp (B,1,H,W) and image (B,C,H,W) must share H, W; "
            f"got {tuple(disp.shape)} and {tuple(image.shape)}"
        )
    norm = disp / (disp.mean(dim=(2, 3), keepdim=True) + 1e-7)
    grad_disp_x = (norm[..., :, 1:] - norm[..., :, :-1]).abs()
    grad_disp_y = (norm[..., 1:, :] - norm[..., :-1, :]).abs()
    grad_img_x = (image[..., :, 1:] - image[..., :, :-1]).abs().mean(dim=1, keepdim=True)
    grad_img_y = (image[..., 1:, :] - image[..., :-1, :]).abs().mean(dim=1, keepdim=True)
    return _mean_or_zero(grad_disp_x * torch.exp(-grad_img_x)) + _mean_or_zero(
        grad_disp_y * torch.exp(-grad_img_y)
    )


def dice_loss(prob: torch.Tensor, target: torch.Tensor, eps: float = 1.0) -> torch.Tensor:
    """Soft binary Dice loss -> scalar: ``1 − (2Σpg + ε)/(Σp² + Σg² + ε)``.

    Sums run over all non-batch dimensions of each image, the loss is computed per image and
    then averaged over the batch (so every image counts equally, whatever its water area).
    ``prob`` are probabilities in [0, 1] (after the sigmoid), ``target`` the {0, 1} mask, same
    shape with a leading batch dimension. ``ε = 1`` makes an empty mask predicted empty score 0.
    """
    if prob.shape != target.shape:
        raise ValueError(
            "prob and target must have the same shape, "
            f"got {tuple(prob.shape)} and {tuple(target.shape)}"
        )
    p = prob.flatten(1)
    g = target.to(p.dtype).flatten(1)
    dice = (2.0 * (p * g).sum(dim=1) + eps) / ((p * p).sum(dim=1) + (g * g).sum(dim=1) + eps)
    return (1.0 - dice).mean()


class PASSIM(nn.Module):
    """Module form of :func:`passim`: ``PASSIM(kernel_size, gaussian)(x, y)`` -> map."""

    def __init__(
        self, kernel_size: int = 5, gaussian: bool = False, eps: float = PASSIM_EPS
    ) -> None:
        super().__init__()
        _check_kernel_size(kernel_size)
        self.kernel_size, self.gaussian, self.eps = kernel_size, gaussian, eps

    def forward(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        return passim(x, y, self.kernel_size, self.gaussian, self.eps)


class PhotometricError(nn.Module):
    """Module form of :func:`photometric_error`: ``(target, pred)`` -> ``(B, 1, H, W)`` map."""

    def __init__(
        self,
        variant: str = "passim+l1",
        alpha: float = 0.75,
        kernel_size: int = 5,
        gaussian: bool = False,
    ) -> None:
        super().__init__()
        _check_variant(variant)
        _check_kernel_size(kernel_size)
        self.variant, self.alpha, self.kernel_size, self.gaussian = (
            variant,
            alpha,
            kernel_size,
            gaussian,
        )

    def forward(self, target: torch.Tensor, pred: torch.Tensor) -> torch.Tensor:
        return photometric_error(
            target, pred, self.variant, self.alpha, self.kernel_size, self.gaussian
        )


class DiceLoss(nn.Module):
    """Module form of :func:`dice_loss`: ``(prob, target)`` -> scalar."""

    def __init__(self, eps: float = 1.0) -> None:
        super().__init__()
        self.eps = eps

    def forward(self, prob: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        return dice_loss(prob, target, self.eps)
