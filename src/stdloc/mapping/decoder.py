"""The feature decoder of low-dimensional Feature Gaussians (Feature 3DGS's speed-up module).

With :attr:`GaussianTrainConfig.feature_dim` ``d`` below the extractor's dimension ``D``, each
Gaussian carries a ``d``-dimensional feature and the rasterizer blends ``d`` channels instead of
``D``. A learned linear map without bias (a 1x1 convolution), :class:`FeatureDecoder`, turns the
rendered map into the extractor's ``D`` dimensions before the feature loss, and is trained with
the Gaussians (its own Adam, at the features' learning rate).

The map stores the decoded ``D``-dimensional features (:meth:`FeatureDecoder.decode_gaussians`),
so landmarks, photos and the viewer read it as any map, and ``map.json`` records the decoder
(``stages.gaussians.feature_decoder``, ``D x d``). The render normalises each Gaussian's
feature before blending and each pixel after (the paper's two-step normalisation), which does
not commute with a trained decoder; so the query-view metrics, the dense stage and the
verification render the ``d`` channels as training did and decode them
(:func:`stdloc.render.render`'s ``feature_decoder``; the ``d``-dim features come back from the
stored ones through the decoder's pseudo-inverse, :func:`stdloc.gaussians.encode_features`).
``LocalizerConfig.low_dim_features=False`` renders the stored ``D``-dim features instead.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from typing import Any

import torch

from stdloc.gaussians import FeatureGaussians

__all__ = ["FeatureDecoder"]


class FeatureDecoder:
    """A trainable ``D x d`` linear decoder and its Adam optimizer.

    Args:
        weight: the initial decoder (copied). # [D, d]
        lr: Adam learning rate.

    Attributes:
        weight: the leaf tensor (``requires_grad``). # [D, d]
        optimizer: Adam over :attr:`weight`.
    """

    def __init__(self, weight: torch.Tensor, lr: float) -> None:
        self.weight = weight.detach().clone().float().contiguous().requires_grad_(True)
        self.optimizer = torch.optim.Adam([self.weight], lr=lr, eps=1e-15)

    @classmethod
    def initial(cls, out_dim: int, in_dim: int, lr: float, generator: torch.Generator,
                device: torch.device | str = "cpu") -> FeatureDecoder:
        """A random decoder with orthonormal columns (``W^T W = I``: unit features stay unit),
        drawn from ``generator`` (CPU) so the same seed gives the same map on any device."""
        if not 1 <= in_dim <= out_dim:
            raise ValueError(f"FeatureDecoder: need 1 <= d <= D, got d={in_dim}, D={out_dim}")
        q, _ = torch.linalg.qr(torch.randn(out_dim, in_dim, generator=generator))
        return cls(q.to(device), lr)

    @property
    def in_dim(self) -> int:
        """``d``, the Gaussians' feature dimension."""
        return int(self.weight.shape[1])

    @property
    def out_dim(self) -> int:
        """``D``, the extractor's dimension."""
        return int(self.weight.shape[0])

    def decode(self, features: torch.Tensor) -> torch.Tensor:
        """Decode a channels-last map (differentiable). # [..., d] -> # [..., D]"""
        return features @ self.weight.t()

    def decode_gaussians(self, gaussians: FeatureGaussians) -> FeatureGaussians:
        """``gaussians`` with their features decoded to ``D`` dimensions (detached)."""
        with torch.no_grad():
            features = self.decode(gaussians.features.detach().float())
        return dataclasses.replace(gaussians.detach(), features=features)

    def step(self) -> None:
        """One Adam step on the accumulated gradient, then clear it."""
        self.optimizer.step()
        self.optimizer.zero_grad(set_to_none=True)

    def state_dict(self) -> dict[str, Any]:
        """The weight and the Adam state (a checkpoint's ``decoder``)."""
        return {"weight": self.weight.detach().cpu(), "optimizer": self.optimizer.state_dict()}

    @classmethod
    def from_state_dict(cls, state: Mapping[str, Any], lr: float,
                        device: torch.device | str = "cpu") -> FeatureDecoder:
        """Inverse of :meth:`state_dict` (the learning rate is the config's)."""
        decoder = cls(torch.as_tensor(state["weight"]).to(device), lr)
        decoder.optimizer.load_state_dict(state["optimizer"])
        for group in decoder.optimizer.param_groups:
            group["lr"] = lr
        return decoder

    def __repr__(self) -> str:
        return (f"FeatureDecoder(d={self.in_dim} -> D={self.out_dim}, "
                f"|W|={float(self.weight.detach().norm()) / math.sqrt(self.in_dim):.3f})")
