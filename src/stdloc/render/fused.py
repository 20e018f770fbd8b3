"""Small fused tensor ops used on full images (fewer passes over memory than autograd's)."""

from __future__ import annotations

import torch

__all__ = ["gather_rows", "normalize_last_dim"]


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


class _GatherRows(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
        ctx.save_for_backward(index)
        ctx.rows = x.shape[0]
        return x.index_select(0, index)

    @staticmethod
    def backward(ctx, g: torch.Tensor):
        (index,) = ctx.saved_tensors
        out = g.new_zeros((ctx.rows, *g.shape[1:]))
        return out.index_copy_(0, index, g), None


def gather_rows(x: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """``x[index]`` for an index without repeats (the visible Gaussians), whose backward
    copies the gradient rows into place instead of accumulating them (``x[index]``'s
    ``index_put_`` with accumulation), about 2x faster on the CPU.

    Args:
        x: # [N, ...]
        index: distinct rows, int64. # [M]

    Returns:
        # [M, ...]
    """
    return _GatherRows.apply(x, index)
