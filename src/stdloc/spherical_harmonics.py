"""Spherical-harmonic colour constants and conversions of 3D Gaussian Splatting (a leaf: it
imports nothing of stdloc, so the Gaussians, the PLY format and the renderer all share it)."""

from __future__ import annotations

from typing import TypeVar

import numpy as np
import torch

__all__ = ["SH_C0", "num_sh_coeffs", "rgb_to_sh", "sh_to_rgb"]

#: Zeroth-order real spherical harmonic, ``1 / (2 sqrt(pi))``.
SH_C0 = 0.28209479177387814

_ArrayT = TypeVar("_ArrayT", torch.Tensor, np.ndarray, float)


def num_sh_coeffs(degree: int) -> int:
    """Number of SH coefficients per colour channel for ``degree`` in 0..3."""
    if degree not in (0, 1, 2, 3):
        raise ValueError(f"SH degree must be 0, 1, 2 or 3, got {degree}")
    return (degree + 1) ** 2


def rgb_to_sh(rgb: _ArrayT) -> _ArrayT:
    """DC spherical-harmonic coefficient whose colour is ``rgb`` (3DGS ``RGB2SH``).

    Args:
        rgb: colours in [0, 1], any shape (tensor, array or scalar).

    Returns:
        ``(rgb - 0.5) / SH_C0``, same shape and type as ``rgb``.
    """
    return (rgb - 0.5) / SH_C0


def sh_to_rgb(sh_dc: _ArrayT) -> _ArrayT:
    """Colour of a DC spherical-harmonic coefficient (3DGS ``SH2RGB``); not clamped.

    Args:
        sh_dc: DC coefficients, any shape (tensor, array or scalar).

    Returns:
        ``sh_dc * SH_C0 + 0.5``, same shape and type as ``sh_dc``.
    """
    return sh_dc * SH_C0 + 0.5
