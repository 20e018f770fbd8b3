"""Tensor helpers shared by the feature extractors and the localizer."""

from __future__ import annotations

import torch
import torch.nn.functional as F

__all__ = ["as_batch", "normalize_channels", "parabola_vertex", "resize_image"]


def normalize_channels(x: torch.Tensor, dim: int = 1, eps: float = 1e-12) -> torch.Tensor:
    """``F.normalize(x, dim=dim)``: ``x / max(||x||_2, eps)`` along ``dim``.

    Computed as a sum of squares, a reduction torch vectorises along any axis, where
    ``torch.linalg.vector_norm`` over a non-innermost axis is slow on the CPU (a ``[1, 64,
    240, 320]`` feature map over ``dim=1``: ~2 instead of ~14 ms, 2 threads).

    Args:
        x: any float tensor. # [..., D, ...]
        dim: the axis to normalise.
        eps: smallest norm divided by.

    Returns:
        ``x`` with unit L2 norm along ``dim`` (zero vectors stay zero). # same shape
    """
    return x / x.square().sum(dim, keepdim=True).sqrt().clamp_min(eps)


def as_batch(x: torch.Tensor) -> torch.Tensor:
    """``x[None]`` with the batch stride of a dense batch. # [C, H, W] -> # [1, C, H, W]

    For a channels-last view (e.g. ``hwc.permute(2, 0, 1)``) ``x[None]`` gets batch stride
    ``C``: it passes ``is_contiguous(memory_format=torch.channels_last)``, yet oneDNN does not
    take it for channels-last and reorders it first (the scene detector on a 64 x 120 x 160
    map: ~40 % slower; a 16x16 depthwise convolution on 64 x 240 x 320: ~9 ms of copying). A
    size-1 batch's stride is never used for indexing, so this is the same tensor.
    """
    return x[None].as_strided((1, *x.shape), (x.numel(), *x.stride()))


def parabola_vertex(lo: torch.Tensor, mid: torch.Tensor, hi: torch.Tensor,
                    min_curvature: float) -> torch.Tensor:
    """Sub-sample peak of three samples at -1, 0 and 1: the vertex of the parabola through
    them, clipped to ``[-0.5, 0.5]``; 0 where they are not peaked (``lo - 2 mid + hi`` not
    below ``-min_curvature``). All # [...] (same shape)."""
    curv = lo - 2.0 * mid + hi
    peaked = curv < -min_curvature
    off = 0.5 * (lo - hi) / torch.where(peaked, curv, torch.ones_like(curv))
    return torch.where(peaked, off.clamp(-0.5, 0.5), torch.zeros_like(off))


def area_resize(x: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """Box-filter (area) resize of a channels-last map, as float32; the map itself when it
    already has that size. # [H, W, C] -> # [height, width, C]"""
    if x.shape[:2] == (height, width):
        return x
    y = F.interpolate(x.float().permute(2, 0, 1)[None], size=(height, width), mode="area")
    return y[0].permute(1, 2, 0)


def resize_image(image: torch.Tensor, width: int, height: int) -> torch.Tensor:
    """Antialiased bicubic resize of an RGB image, clamped to [0, 1]; the image itself when
    it already has that size. # [H, W, 3] -> # [height, width, 3]"""
    if image.shape[:2] == (height, width):
        return image
    x = F.interpolate(image.permute(2, 0, 1)[None], size=(height, width), mode="bicubic",
                      antialias=True, align_corners=False)
    return x[0].permute(1, 2, 0).clamp(0.0, 1.0)
