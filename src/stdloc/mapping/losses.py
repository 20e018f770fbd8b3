"""Training losses and image metrics of Feature Gaussian training.

The paper's loss (Sec. 3.1)::

    L = alpha * [(1 - lambda) L1(I, I_hat) + lambda D-SSIM(I, I_hat)] + beta * L1(F_t, F_s)

with ``lambda = 0.2``, ``alpha = beta = 1``. D-SSIM is ``1 - SSIM`` as in the 3DGS code
(11x11 Gaussian window, sigma 1.5, zero padding, ``C1 = 0.01^2``, ``C2 = 0.03^2``).

Feature maps are compared at the extractor's output resolution. The feature map is rendered at
the working resolution (the images'); for a stride-1 extractor (ALIKE) that already is the
target's resolution. For ``stride > 1``
:func:`~stdloc.features.base.match_feature_resolution` averages the rendered map over each
feature pixel's ``stride x stride`` footprint (the exact footprint
:class:`stdloc.features.DenseFeatures` defines; partial cells at the bottom/right edge average
the pixels they hold) and L2-renormalises it. A box average rather than bilinear sampling
because bilinear sampling at stride 8 would look at only 4 of each cell's 64 pixels, so most
rendered pixels would get no gradient; rendering a second time at the feature resolution
would double the rendering cost.

Images here are channel-last, as :class:`stdloc.render.RenderOutput` holds them:
``[H, W, C]`` (or ``[B, H, W, C]``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F

__all__ = [
    "LossTerms",
    "dssim_loss",
    "feature_cosine",
    "feature_gs_loss",
    "gaussian_window",
    "l1_loss",
    "psnr",
    "ssim",
]

_C1 = 0.01**2
_C2 = 0.03**2


class _L1Mean(torch.autograd.Function):
    """``mean(|pred - target|)`` in one temporary: the backward is ``sign(pred - target) g / n``
    from the saved difference, without autograd's chain of sub, abs and sgn buffers."""

    @staticmethod
    def forward(ctx, pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        diff = pred - target
        ctx.save_for_backward(diff)
        return diff.abs().mean()

    @staticmethod
    def backward(ctx, g: torch.Tensor):
        (diff,) = ctx.saved_tensors
        grad = diff.sign().mul_(g / diff.numel())
        return grad, (-grad if ctx.needs_input_grad[1] else None)


def l1_loss(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Mean absolute difference over all elements (scalar); shapes must match.

    Differentiable w.r.t. both (a subgradient of 0 where they are equal, as ``abs``)."""
    _check_same_shape(pred, target, "l1_loss")
    return _L1Mean.apply(pred, target)


def _gaussian_1d(size: int, sigma: float, dtype: torch.dtype,
                 device: torch.device | str | None) -> torch.Tensor:
    """Normalised 1D Gaussian of ``size`` taps. # [size]"""
    if size < 1 or size % 2 == 0:
        raise ValueError(f"SSIM window size must be odd and positive, got {size}")
    x = torch.arange(size, dtype=torch.float64) - size // 2
    g = torch.exp(-(x**2) / (2.0 * sigma**2))
    return (g / g.sum()).to(dtype=dtype, device=device)


def gaussian_window(size: int = 11, sigma: float = 1.5, *, dtype: torch.dtype = torch.float32,
                    device: torch.device | str | None = None) -> torch.Tensor:
    """Normalised 2D Gaussian window (outer product of 1D ones, as 3DGS). # [size, size]"""
    g = _gaussian_1d(size, sigma, torch.float64, None)
    return torch.outer(g, g).to(dtype=dtype, device=device)


def ssim(pred: torch.Tensor, target: torch.Tensor, window_size: int = 11,
         sigma: float = 1.5) -> torch.Tensor:
    """Mean structural similarity of two images (3DGS's ``ssim``), differentiable.

    Local statistics use a Gaussian window applied per channel with ``conv2d`` and zero
    padding of ``window_size // 2`` (as 3DGS); the SSIM map is averaged over every pixel and
    channel (and batch element). The 2D window is separable, so it is applied as a vertical
    then a horizontal 1D convolution (same result up to float rounding, 2k instead of k^2
    taps), to all five statistics in one call.

    Args:
        pred: image(s), channel-last, values nominally in [0, 1]. # [H, W, C] or [B, H, W, C]
        target: same shape as ``pred``.
        window_size: odd side of the Gaussian window.
        sigma: standard deviation of the window in pixels.

    Returns:
        Scalar SSIM (1 for identical images).
    """
    _check_same_shape(pred, target, "ssim")
    x, y = _to_nchw(pred), _to_nchw(target)
    c = x.shape[1]
    g = _gaussian_1d(window_size, sigma, x.dtype, x.device)  # [k]
    stats = torch.cat([x, y, x * x, y * y, x * y], dim=1)  # [B, 5C, H, W]
    pad = window_size // 2
    blurred = F.conv2d(stats, g.view(1, 1, -1, 1).expand(5 * c, 1, -1, 1), padding=(pad, 0),
                       groups=5 * c)
    blurred = F.conv2d(blurred, g.view(1, 1, 1, -1).expand(5 * c, 1, 1, -1),
                       padding=(0, pad), groups=5 * c)
    mu_x, mu_y, e_xx, e_yy, e_xy = blurred.split(c, dim=1)
    mu_xx, mu_yy, mu_xy = mu_x * mu_x, mu_y * mu_y, mu_x * mu_y
    num = (2.0 * mu_xy + _C1) * (2.0 * (e_xy - mu_xy) + _C2)
    den = (mu_xx + mu_yy + _C1) * ((e_xx - mu_xx) + (e_yy - mu_yy) + _C2)
    return (num / den).mean()


def dssim_loss(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """D-SSIM as 3DGS uses it: ``1 - ssim(pred, target)`` (scalar, 0 for identical images)."""
    return 1.0 - ssim(pred, target)


def psnr(pred: torch.Tensor, target: torch.Tensor, max_value: float = 1.0) -> torch.Tensor:
    """Peak signal-to-noise ratio in dB over all elements (``inf`` for identical inputs).

    Args:
        pred: image, any shape. # [H, W, 3]
        target: same shape.
        max_value: the peak value (1 for images in [0, 1]).

    Returns:
        Scalar ``10 log10(max_value^2 / MSE)``.
    """
    _check_same_shape(pred, target, "psnr")
    mse = torch.mean((pred.detach().double() - target.detach().double()) ** 2)
    if float(mse) == 0.0:
        return torch.tensor(math.inf, dtype=torch.float64)
    return 10.0 * torch.log10(max_value**2 / mse)


@dataclass(frozen=True)
class LossTerms:
    """The loss of one step and its parts (scalars; ``total`` carries the graph).

    Attributes:
        total: ``rgb_weight * rgb + feature_weight * feature``.
        rgb: ``(1 - lambda) l1 + lambda dssim``.
        l1: RGB L1.
        dssim: RGB ``1 - SSIM``.
        feature: feature-map L1.
    """

    total: torch.Tensor
    rgb: torch.Tensor
    l1: torch.Tensor
    dssim: torch.Tensor
    feature: torch.Tensor


def feature_gs_loss(
    rgb: torch.Tensor,
    target_rgb: torch.Tensor,
    features: torch.Tensor | None,
    target_features: torch.Tensor | None,
    *,
    lambda_dssim: float = 0.2,
    rgb_weight: float = 1.0,
    feature_weight: float = 1.0,
) -> LossTerms:
    """The paper's Feature Gaussian loss ``alpha L_rgb + beta L_f``.

    Args:
        rgb: rendered colour. # [H, W, 3]
        target_rgb: training image in [0, 1]. # [H, W, 3]
        features: rendered features at the target's resolution (None: no feature term).
            # [h, w, D]
        target_features: extracted features (L2-normalised). # [h, w, D]
        lambda_dssim: D-SSIM weight inside the RGB loss.
        rgb_weight: alpha.
        feature_weight: beta.

    Returns:
        The :class:`LossTerms`.
    """
    l1 = l1_loss(rgb, target_rgb)
    dssim = dssim_loss(rgb, target_rgb)
    rgb_loss = (1.0 - lambda_dssim) * l1 + lambda_dssim * dssim
    if features is None or target_features is None:
        feat = torch.zeros((), dtype=rgb.dtype, device=rgb.device)
    else:
        feat = l1_loss(features, target_features.to(features.dtype))
    total = rgb_weight * rgb_loss + feature_weight * feat
    return LossTerms(total, rgb_loss, l1, dssim, feat)


def feature_cosine(rendered: torch.Tensor, target: torch.Tensor,
                   mask: torch.Tensor | None = None) -> float:
    """Mean cosine similarity of two feature maps over pixels (all, or where ``mask``).

    Args:
        rendered: feature map. # [h, w, D]
        target: feature map of the same shape. # [h, w, D]
        mask: pixels to average over (None: all); NaN if it selects none. # [h, w] bool

    Returns:
        The mean per-pixel cosine similarity.
    """
    _check_same_shape(rendered, target, "feature_cosine")
    cos = F.cosine_similarity(rendered.detach().float(), target.detach().float(), dim=-1)
    if mask is not None:
        cos = cos[mask]
    return float(cos.mean()) if cos.numel() else math.nan


def _to_nchw(img: torch.Tensor) -> torch.Tensor:
    """Channel-last image(s) # [H, W, C] or [B, H, W, C] -> # [B, C, H, W]."""
    if img.dim() == 3:
        img = img[None]
    if img.dim() != 4:
        raise ValueError(f"expected an image [H, W, C] or [B, H, W, C], got {tuple(img.shape)}")
    return img.permute(0, 3, 1, 2)


def _check_same_shape(a: torch.Tensor, b: torch.Tensor, what: str) -> None:
    if a.shape != b.shape:
        raise ValueError(f"{what}: shapes differ, {tuple(a.shape)} vs {tuple(b.shape)}")
