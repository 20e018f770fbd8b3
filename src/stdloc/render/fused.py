"""Small fused tensor ops used on full images (fewer passes over memory than autograd's)."""

from __future__ import annotations

import torch

__all__ = ["normalize_last_dim"]


class _NormalizeLastDim(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x: torch.Tensor, eps: float) -> torch.Tensor:
        raw = torch.linalg.vector_norm(x, dim=-1, keepdim=True)
        n = raw.clamp_min(eps)
        y = x / n
        ctx.save_for_backward(y, n, raw >= eps)
        return y

    @staticmethod
    def backward(ctx, g: torch.Tensor):
        y, n, unclamped = ctx.saved_tensors
        dot = (g * y).sum(-1, keepdim=True) * unclamped
        return torch.addcmul(g, y, dot, value=-1.0).div_(n), None


def normalize_last_dim(x: torch.Tensor, eps: float = 1e-12) -> torch.Tensor:
    """``F.normalize(x, dim=-1)`` with a fused backward. # [..., D] -> # [..., D]"""
    return _NormalizeLastDim.apply(x, eps)
