"""Tensor helpers shared by the feature extractors and the localizer."""

from __future__ import annotations

import torch

__all__ = ["normalize_channels"]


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
