"""Feature Gaussians: 3D Gaussian Splatting primitives that also carry a feature vector.

Parameters are stored raw (as optimised), activations are properties:

==================  ==============  =================================================
field               shape           activation
==================  ==============  =================================================
``means``           [N, 3]          none (world coordinates)
``quats``           [N, 4]          normalised, ``(w, x, y, z)``
``log_scales``      [N, 3]          ``exp``
``opacity_logits``  [N]             ``sigmoid``
``sh``              [N, K, 3]       spherical-harmonic colour, ``K = (degree + 1)^2``;
                                    ``sh[:, 0]`` is the DC term (3DGS ``f_dc``)
``features``        [N, D]          L2-normalised before rasterisation (two-step norm)
==================  ==============  =================================================
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import torch

__all__ = ["FeatureGaussians", "num_sh_coeffs"]


def num_sh_coeffs(degree: int) -> int:
    """Number of SH coefficients per colour channel for ``degree`` in 0..3."""
    if degree not in (0, 1, 2, 3):
        raise ValueError(f"SH degree must be 0, 1, 2 or 3, got {degree}")
    return (degree + 1) ** 2


@dataclass
class FeatureGaussians:
    """A set of Feature Gaussians (see the module docstring for fields and activations)."""

    means: torch.Tensor  # [N, 3]
    quats: torch.Tensor  # [N, 4]
    log_scales: torch.Tensor  # [N, 3]
    opacity_logits: torch.Tensor  # [N]
    sh: torch.Tensor  # [N, K, 3]
    features: torch.Tensor  # [N, D]

    def __post_init__(self) -> None:
        n = self.means.shape[0]
        expected = {
            "means": (n, 3), "quats": (n, 4), "log_scales": (n, 3), "opacity_logits": (n,),
        }
        for name, shape in expected.items():
            got = tuple(getattr(self, name).shape)
            if got != shape:
                raise ValueError(f"FeatureGaussians.{name} must have shape {shape}, got {got}")
        if self.sh.ndim != 3 or self.sh.shape[0] != n or self.sh.shape[2] != 3:
            raise ValueError(f"FeatureGaussians.sh must be [N={n}, K, 3], got {tuple(self.sh.shape)}")
        k = self.sh.shape[1]
        if k not in (1, 4, 9, 16):
            raise ValueError(f"FeatureGaussians.sh has K={k} coefficients; expected 1, 4, 9 or 16")
        if self.features.ndim != 2 or self.features.shape[0] != n:
            raise ValueError(
                f"FeatureGaussians.features must be [N={n}, D], got {tuple(self.features.shape)}")

    # -- sizes -------------------------------------------------------------------------------
    def __len__(self) -> int:
        return int(self.means.shape[0])

    @property
    def sh_degree(self) -> int:
        return int(round(self.sh.shape[1] ** 0.5)) - 1

    @property
    def feature_dim(self) -> int:
        return int(self.features.shape[1])

    @property
    def device(self) -> torch.device:
        return self.means.device

    # -- activations -------------------------------------------------------------------------
    @property
    def scales(self) -> torch.Tensor:
        """Standard deviations along the local axes. # [N, 3]"""
        return torch.exp(self.log_scales)

    @property
    def opacities(self) -> torch.Tensor:
        """Opacity in (0, 1). # [N]"""
        return torch.sigmoid(self.opacity_logits)

    @property
    def rotations(self) -> torch.Tensor:
        """Unit (w, x, y, z) quaternions. # [N, 4]"""
        return torch.nn.functional.normalize(self.quats, dim=-1)

    # -- whole-set operations (every per-Gaussian tensor treated alike) ----------------------
    @classmethod
    def field_names(cls) -> tuple[str, ...]:
        return tuple(f.name for f in fields(cls))

    def tensors(self) -> dict[str, torch.Tensor]:
        """All per-Gaussian tensors by field name (first dimension N)."""
        return {name: getattr(self, name) for name in self.field_names()}

    def map(self, fn) -> FeatureGaussians:
        """A new set with ``fn`` applied to every per-Gaussian tensor."""
        return FeatureGaussians(**{k: fn(v) for k, v in self.tensors().items()})

    def to(self, device: torch.device | str, dtype: torch.dtype | None = None) -> FeatureGaussians:
        return self.map(lambda t: t.to(device=device, dtype=dtype))

    def detach(self) -> FeatureGaussians:
        return self.map(lambda t: t.detach())

    def clone(self) -> FeatureGaussians:
        return self.map(lambda t: t.detach().clone())

    def requires_grad_(self, flag: bool = True) -> FeatureGaussians:
        for t in self.tensors().values():
            t.requires_grad_(flag)
        return self

    def select(self, index: torch.Tensor) -> FeatureGaussians:
        """Subset by boolean mask # [N] or integer indices # [M]."""
        return self.map(lambda t: t[index])

    @staticmethod
    def cat(parts: list[FeatureGaussians]) -> FeatureGaussians:
        """Concatenate several sets with the same SH degree and feature dimension."""
        names = FeatureGaussians.field_names()
        return FeatureGaussians(**{n: torch.cat([getattr(p, n) for p in parts]) for n in names})
