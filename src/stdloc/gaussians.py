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

:meth:`FeatureGaussians.from_point_cloud` initialises a set from SfM points as 3DGS does;
:func:`save_ply` / :func:`load_ply` store it in the standard 3DGS vertex layout with the feature
vector appended as ``feat_0 .. feat_{D-1}`` (see :func:`ply_property_names`).
"""

from __future__ import annotations

import dataclasses
import logging
import math
import os
from dataclasses import dataclass, fields
from pathlib import Path
from typing import TYPE_CHECKING, ClassVar

import numpy as np
import torch
from scipy.spatial import cKDTree

from stdloc.ply import PlyArrays, PlyFormatError, ply_property_names, read_ply, write_ply
from stdloc.spherical_harmonics import SH_C0, num_sh_coeffs, rgb_to_sh, sh_to_rgb

if TYPE_CHECKING:
    from stdloc.data.frames import PointCloud

__all__ = [
    "SH_C0",
    "FeatureGaussians",
    "PlyFormatError",
    "encode_features",
    "load_ply",
    "num_sh_coeffs",
    "ply_property_names",
    "rgb_to_sh",
    "save_ply",
    "sh_to_rgb",
]

logger = logging.getLogger(__name__)

def _inverse_sigmoid(p: float) -> float:
    """Logit of a probability ``p`` in (0, 1)."""
    if not 0.0 < p < 1.0:
        raise ValueError(f"opacity must be in (0, 1), got {p}")
    return math.log(p / (1.0 - p))


def _nn_log_scales(xyz: np.ndarray, min_dist2: float = 1e-7) -> np.ndarray:
    """Isotropic 3DGS initial scales from the 3 nearest neighbours of every point.

    ``log(sqrt(max(mean squared distance to the 3 nearest other points, min_dist2)))``; with
    fewer than 4 points, all other points are used.

    Args:
        xyz: point positions. # [N, 3] float64, N >= 2
        min_dist2: lower clamp of the mean squared distance (duplicate points).

    Returns:
        Log scales. # [N] float64
    """
    n = xyz.shape[0]
    k = min(4, n)  # the query returns the point itself (distance 0) first
    dist, _ = cKDTree(xyz).query(xyz, k=k)  # [N, k]
    dist2 = np.maximum(np.mean(dist[:, 1:] ** 2, axis=1), min_dist2)  # [N]
    return np.log(np.sqrt(dist2))


@dataclass
class FeatureGaussians:
    """A set of Feature Gaussians (see the module docstring for fields and activations)."""

    #: the features are unit vectors already (:class:`UnitFeatureGaussians`)
    features_normalized: ClassVar[bool] = False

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
            raise ValueError(
                f"FeatureGaussians.sh must be [N={n}, K, 3], got {tuple(self.sh.shape)}")
        k = self.sh.shape[1]
        if k not in (1, 4, 9, 16):
            raise ValueError(f"FeatureGaussians.sh has K={k} coefficients; expected 1, 4, 9 or 16")
        if self.features.ndim != 2 or self.features.shape[0] != n:
            raise ValueError(
                f"FeatureGaussians.features must be [N={n}, D], got {tuple(self.features.shape)}")

    # -- construction ------------------------------------------------------------------------
    @classmethod
    def from_point_cloud(
        cls,
        points: PointCloud,
        feature_dim: int,
        sh_degree: int = 3,
        init_opacity: float = 0.1,
        seed: int = 0,
        dtype: torch.dtype = torch.float32,
    ) -> FeatureGaussians:
        """Initialise one Gaussian per point, as 3DGS does from SfM points.

        Means are the points, the DC colour is ``rgb_to_sh(rgb)`` with higher SH bands zero,
        scales are isotropic ``sqrt`` of the mean squared distance to the 3 nearest
        neighbours (clamped below at 1e-7), rotations are the identity and every opacity is
        ``init_opacity``. Features are ``0.1 * N(0, 1)`` drawn from a ``torch.Generator``
        seeded with ``seed`` (deterministic; never all zero, as they get L2-normalised).

        Args:
            points: the point cloud (``xyz`` and ``rgb`` [N, 3]); N = 0 gives an empty set.
            feature_dim: feature dimension D >= 0.
            sh_degree: SH degree in 0..3 (K = (degree + 1)^2 coefficients).
            init_opacity: initial opacity in (0, 1).
            seed: seed of the feature initialisation.
            dtype: floating dtype of every tensor (CPU).

        Returns:
            The Gaussians, on the CPU.

        Raises:
            ValueError: bad ``feature_dim``, ``sh_degree`` or ``init_opacity``, or a cloud
                of a single point (its scale is undefined).
        """
        if feature_dim < 0:
            raise ValueError(f"feature_dim must be >= 0, got {feature_dim}")
        k = num_sh_coeffs(sh_degree)
        logit = _inverse_sigmoid(init_opacity)
        xyz = np.asarray(points.xyz, dtype=np.float64)  # [N, 3]
        rgb = np.asarray(points.rgb, dtype=np.float64)  # [N, 3]
        n = xyz.shape[0]
        if n == 1:
            raise ValueError("from_point_cloud needs at least 2 points to set scales, got 1")
        log_scale = _nn_log_scales(xyz) if n else np.zeros(0)  # [N]

        def t(a: np.ndarray) -> torch.Tensor:
            return torch.from_numpy(np.ascontiguousarray(a)).to(dtype)

        sh = torch.zeros(n, k, 3, dtype=dtype)  # [N, K, 3]
        sh[:, 0] = t(rgb_to_sh(rgb))
        quats = torch.zeros(n, 4, dtype=dtype)  # [N, 4]
        quats[:, 0] = 1.0
        gen = torch.Generator().manual_seed(seed)
        feats = torch.randn(n, feature_dim, generator=gen, dtype=torch.float32) * 0.1  # [N, D]
        logger.debug("initialised %d Gaussians (SH %d, D=%d) from points", n, sh_degree,
                     feature_dim)
        return cls(
            means=t(xyz),
            quats=quats,
            log_scales=t(np.repeat(log_scale[:, None], 3, axis=1)),
            opacity_logits=torch.full((n,), logit, dtype=dtype),
            sh=sh,
            features=feats.to(dtype),
        )

    # -- PLY I/O (see save_ply / load_ply below; the format is stdloc.ply's) -----------------
    def save_ply(self, path: str | os.PathLike[str]) -> Path:
        """Write these Gaussians as a 3DGS PLY; see :func:`save_ply`."""
        return save_ply(self, path)

    @classmethod
    def load_ply(
        cls,
        path: str | os.PathLike[str],
        dtype: torch.dtype = torch.float32,
        device: torch.device | str = "cpu",
    ) -> FeatureGaussians:
        """Read a 3DGS PLY (with or without features); see :func:`load_ply`."""
        return load_ply(path, dtype=dtype, device=device)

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

    def with_unit_features(self) -> UnitFeatureGaussians:
        """The same Gaussians, detached, with L2-normalised features: for rendering a fixed
        map many times (:class:`UnitFeatureGaussians`)."""
        t = self.detach().tensors()
        t["features"] = torch.nn.functional.normalize(t["features"], dim=-1)
        return UnitFeatureGaussians(**t)

    @staticmethod
    def cat(parts: list[FeatureGaussians]) -> FeatureGaussians:
        """Concatenate several sets with the same SH degree and feature dimension."""
        names = FeatureGaussians.field_names()
        return FeatureGaussians(**{n: torch.cat([getattr(p, n) for p in parts]) for n in names})


class UnitFeatureGaussians(FeatureGaussians):
    """Feature Gaussians whose features are unit vectors (:meth:`FeatureGaussians.
    with_unit_features`).

    :func:`stdloc.render.render` then skips the first step of the two-step normalisation (the
    result is the same): the localizer renders its map several times per query and normalised
    the same ``[N, D]`` features each time. The features' original norms are gone, so renders
    with ``normalize_features=False`` differ from the original map's. Whole-set operations
    (:meth:`map`, :meth:`select`, ...) return plain :class:`FeatureGaussians`.
    """

    features_normalized: ClassVar[bool] = True


def _f32(t: torch.Tensor) -> np.ndarray:
    """CPU float32 numpy copy of a tensor (any device / dtype)."""
    return t.detach().to("cpu", torch.float32).numpy()


def save_ply(gaussians: FeatureGaussians, path: str | os.PathLike[str]) -> Path:
    """Write Gaussians as a binary little-endian float32 PLY in the 3DGS vertex layout
    (:func:`stdloc.ply.write_ply`: ``feat_*`` appended, atomic, opens in 3DGS viewers;
    float32 tensors round-trip bitwise through :func:`load_ply`)."""
    g = gaussians
    return write_ply(path, PlyArrays(_f32(g.means), _f32(g.quats), _f32(g.log_scales),
                                     _f32(g.opacity_logits), _f32(g.sh), _f32(g.features)))


def load_ply(path: str | os.PathLike[str], dtype: torch.dtype = torch.float32,
             device: torch.device | str = "cpu") -> FeatureGaussians:
    """Read a PLY written by :func:`save_ply`, or a plain 3DGS PLY (features then [N, 0]),
    as ``dtype`` tensors on ``device`` (:func:`stdloc.ply.read_ply` says what is checked).

    Raises:
        FileNotFoundError: ``path`` does not exist.
        PlyFormatError: (a ``ValueError``) the file is not a readable 3DGS PLY.
    """
    arrays = read_ply(path)

    def t(a: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(np.ascontiguousarray(a)).to(device=device, dtype=dtype)

    return FeatureGaussians(means=t(arrays.means), quats=t(arrays.quats),
                            log_scales=t(arrays.log_scales),
                            opacity_logits=t(arrays.opacity_logits), sh=t(arrays.sh),
                            features=t(arrays.features))


def encode_features(gaussians: FeatureGaussians, weight: torch.Tensor
                    ) -> tuple[FeatureGaussians, torch.Tensor]:
    """Back from a low-dimensional map's stored decoded features to the ``d``-dim ones it
    was trained with (:mod:`stdloc.mapping.decoder`).

    The decoder has full column rank, so ``f = W^+ (W f)`` recovers each Gaussian's feature
    (up to float rounding).

    Args:
        gaussians: a low-dimensional map as stored (decoded ``D``-dim features). # [N, D]
        weight: its decoder. # [D, d]

    Returns:
        ``(gaussians with d-dim features, weight on their device and dtype)``.
    """
    features = gaussians.features.detach()
    w = torch.as_tensor(weight).to(device=features.device, dtype=torch.float64)
    if w.dim() != 2 or w.shape[0] != features.shape[1] or not 1 <= w.shape[1] <= w.shape[0]:
        raise ValueError(f"feature decoder must be [{features.shape[1]}, d] with d <= "
                         f"{features.shape[1]}, got {list(w.shape)}")
    low = (features.double() @ torch.linalg.pinv(w).t()).to(features.dtype)
    return dataclasses.replace(gaussians, features=low), w.to(features.dtype)
