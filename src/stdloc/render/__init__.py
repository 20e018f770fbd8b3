"""Differentiable rendering of Feature Gaussians: one entry, :func:`render`, several backends.

Backends (``backend=``):

* ``"torch"``: pure PyTorch tile rasterizer, CPU or CUDA, differentiable through autograd;
  the reference implementation.
* ``"cpu"``: native C++ kernel with a hand-written backward (built on first use); same math
  as ``"torch"``, several times faster and leaner on a CPU.
* ``"gsplat"``: ``gsplat.rasterization`` on CUDA (optional extra ``stdloc[cuda]``).
* ``"auto"``: gsplat on CUDA tensors when installed, else the native kernel on CPU, else torch.
  ``$STDLOC_CPU_BACKEND=torch`` makes ``"auto"`` pick the torch rasterizer on CPU tensors
  (e.g. to compare the backends' rounding on a whole map, ``benchmarks/rounding_spread.py``).

RGB, the (L2-normalised) feature vectors and camera depth are composited in a single pass as
``3 + D + 1`` channels.
"""

from __future__ import annotations

import logging
import os
import warnings
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from stdloc.cameras import Camera
from stdloc.gaussians import FeatureGaussians
from stdloc.render.fused import gather_rows, normalize_last_dim
from stdloc.render.projection import Projected, bin_tiles, project_gaussians
from stdloc.render.sh import eval_sh

#: The ``torch.profiler`` regions :func:`render` marks (``benchmarks/step_profile.py`` reads
#: them); the backward passes show as the autograd nodes of the same ops.
PROFILE_REGIONS = ("render.projection", "render.shading", "render.binning",
                   "render.rasterize")
_region = torch.profiler.record_function

__all__ = ["BACKENDS", "RenderOutput", "camera_tensors", "render", "resolve_backend"]

log = logging.getLogger(__name__)
BACKENDS = ("auto", "torch", "cpu", "gsplat")


@dataclass
class RenderOutput:
    """What :func:`render` returns (H, W = the camera's resolution).

    Attributes:
        rgb: colour, or None when rendered without (``render_rgb=False``). # [H, W, 3]
        features: rendered features (normalised per pixel if requested; decoded to the
            decoder's ``D`` when rendered with one), or None. # [H, W, D]
        depth: expected camera depth ``sum(w z) / alpha`` (0 where alpha < 1e-6). # [H, W]
        alpha: accumulated opacity. # [H, W]
        means2d: screen-space centres; holds ``.grad`` after backward (densification). # [N, 2]
        radii: screen-space radius in pixels, 0 for culled Gaussians. # [N] int32
        visible: Gaussians that touch the image. # [N] bool
        backend: the backend that rendered.
    """

    rgb: torch.Tensor | None
    features: torch.Tensor | None
    depth: torch.Tensor
    alpha: torch.Tensor
    means2d: torch.Tensor
    radii: torch.Tensor
    visible: torch.Tensor
    backend: str


def camera_tensors(camera: Camera, like: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``(K [3, 3], w2c [4, 4])`` of ``camera`` on the device and dtype of ``like``."""
    K = torch.as_tensor(camera.K, dtype=like.dtype, device=like.device)
    w2c = torch.as_tensor(camera.w2c, dtype=like.dtype, device=like.device)
    return K, w2c


def _gsplat_installed() -> bool:
    try:
        import gsplat  # noqa: F401
    except ImportError:
        return False
    return True


#: Environment switch: what ``"auto"`` picks on CPU tensors (``cpu``, the default, or
#: ``torch``).
CPU_BACKEND_ENV = "STDLOC_CPU_BACKEND"


def _auto_cpu_backend() -> str:
    choice = os.environ.get(CPU_BACKEND_ENV, "cpu").strip() or "cpu"
    if choice not in ("cpu", "torch"):
        raise ValueError(f"${CPU_BACKEND_ENV}: expected 'cpu' or 'torch', got {choice!r}")
    if choice == "torch":
        return "torch"
    from stdloc.render.cpu_backend import native_available

    return "cpu" if native_available() else "torch"


def resolve_backend(backend: str, device: torch.device) -> str:
    """The concrete backend ``"auto"`` stands for on ``device`` (or ``backend`` validated)."""
    if backend not in BACKENDS:
        raise ValueError(f"unknown render backend {backend!r}; expected one of {BACKENDS}")
    if backend != "auto":
        if backend == "cpu" and device.type != "cpu":
            raise ValueError(f"backend='cpu' needs CPU tensors, got {device}")
        if backend == "gsplat" and device.type != "cuda":
            raise ValueError(f"backend='gsplat' needs CUDA tensors, got {device}")
        return backend
    if device.type == "cuda":
        if _gsplat_installed():
            return "gsplat"
        # Python's default warning filter shows this once per process
        warnings.warn("CUDA tensors without gsplat: rendering falls back to the pure-torch "
                      "rasterizer, which is much slower; install it with "
                      "pip install 'stdloc[cuda]'", RuntimeWarning, stacklevel=3)
        return "torch"
    if device.type == "cpu":
        return _auto_cpu_backend()
    return "torch"


def render(
    gaussians: FeatureGaussians,
    camera: Camera,
    *,
    backend: str = "auto",
    render_features: bool = True,
    normalize_features: bool = True,
    render_rgb: bool = True,
    background: torch.Tensor | np.ndarray | tuple[float, float, float] | None = None,
    sh_degree: int | None = None,
    near: float = 0.01,
    far: float = 1e10,
    eps2d: float = 0.3,
    tile_size: int = 16,
    feature_decoder: torch.Tensor | None = None,
) -> RenderOutput:
    """Render colour, features, depth and alpha of Feature Gaussians from one camera.

    Args:
        gaussians: the map (its tensors' device and dtype decide where rendering runs).
        camera: intrinsics at the output resolution and the world-to-camera pose.
        backend: ``"auto"``, ``"torch"``, ``"cpu"`` or ``"gsplat"`` (module docstring).
        render_features: also composite the feature vectors.
        normalize_features: the paper's two-step normalisation: L2-normalise each Gaussian's
            feature before compositing and each rendered pixel after.
        render_rgb: also evaluate SH and composite colour (False: features and depth only,
            as localization needs; ``rgb`` is then None and ``background`` unused).
        background: RGB behind the Gaussians (default black); features and depth get 0.
        sh_degree: highest SH degree to evaluate (default: all the Gaussians hold).
        near: near clipping plane (camera z).
        far: far clipping plane (camera z).
        eps2d: screen-space low-pass filter in pixels^2 (3DGS: 0.3).
        tile_size: tile size in pixels (16 as in 3DGS).
        feature_decoder: for low-dimensional Feature Gaussians (``d`` channels,
            :mod:`stdloc.mapping.decoder`), the ``D x d`` decoder: the ``d`` channels are
            rendered (normalised as ``normalize_features`` says, as training renders them),
            then decoded to ``D`` and, with ``normalize_features``, normalised again per
            pixel. # [D, d]

    Returns:
        A :class:`RenderOutput`.
    """
    means = gaussians.means
    if feature_decoder is not None and feature_decoder.shape[1:] != (gaussians.feature_dim,):
        raise ValueError(f"feature_decoder must be [D, {gaussians.feature_dim}] for these "
                         f"Gaussians' {gaussians.feature_dim}-dim features, got "
                         f"{list(feature_decoder.shape)}")
    backend = resolve_backend(backend, means.device)
    K, w2c = camera_tensors(camera, means)
    bg = torch.zeros(3, dtype=means.dtype, device=means.device)
    if background is not None:
        bg = torch.as_tensor(background, dtype=means.dtype, device=means.device).reshape(3)

    if backend == "gsplat":
        from stdloc.render.gsplat_backend import rasterize_gsplat

        out, alpha, means2d, radii, depth = rasterize_gsplat(
            gaussians, _channels(gaussians, None, w2c, sh_degree, render_features,
                                 normalize_features, render_rgb), K, w2c, camera.width,
            camera.height, near=near, far=far, eps2d=eps2d, tile_size=tile_size,
            background=bg if render_rgb else None)
        visible = radii > 0
    else:
        if backend == "cpu":
            from stdloc.render.cpu_backend import project_cpu as project
        else:
            project = project_gaussians
        with _region("render.projection"):
            proj = project(means, gaussians.quats, gaussians.scales, K, w2c, camera.width,
                           camera.height, near=near, far=far, eps2d=eps2d,
                           tile_size=tile_size)
            visible = proj.visible
            vis = torch.nonzero(visible).squeeze(1)  # only these are shaded and composited
            sub = Projected(gather_rows(proj.means2d, vis), gather_rows(proj.conics, vis),
                            gather_rows(proj.depths, vis), proj.radii[vis], proj.rects[vis],
                            proj.tiles_x, proj.tiles_y)
        with _region("render.shading"):
            colors = _channels(gaussians, vis, w2c, sh_degree, render_features,
                               normalize_features, render_rgb)
        out, alpha = _rasterize(sub, torch.cat([colors, sub.depths[:, None]], -1),
                                torch.sigmoid(gather_rows(gaussians.opacity_logits, vis)),
                                bg if render_rgb else None, camera.width, camera.height,
                                tile_size, backend)
        depth_sum = out[..., -1]
        depth = torch.where(alpha > 1e-6, depth_sum / alpha.clamp_min(1e-6),
                            torch.zeros_like(depth_sum))
        means2d, radii = proj.means2d, proj.radii
    if means2d.requires_grad:
        means2d.retain_grad()

    features = None
    first = 3 if render_rgb else 0
    if render_features:
        features = out[..., first:first + gaussians.feature_dim]
        if normalize_features:
            features = normalize_last_dim(features)
        if feature_decoder is not None:
            features = features @ feature_decoder.to(features.dtype).t()
            if normalize_features:
                features = normalize_last_dim(features)
    rgb = out[..., :3] if render_rgb else None
    return RenderOutput(rgb, features, depth, alpha, means2d, radii, visible, backend)


def _channels(gaussians: FeatureGaussians, index: torch.Tensor | None, w2c: torch.Tensor,
              sh_degree: int | None, render_features: bool, normalize_features: bool,
              render_rgb: bool = True) -> torch.Tensor:
    """Per-Gaussian channels to composite: SH colour (if ``render_rgb``), then (normalised)
    features.

    Args:
        index: Gaussians to shade (all if None), without repeats. # [M]

    Returns:
        # [M, 3 (if render_rgb) + D (if render_features)]
    """
    def pick(t: torch.Tensor) -> torch.Tensor:
        return t if index is None else gather_rows(t, index)

    channels = []
    if render_rgb:
        means = pick(gaussians.means)
        center = -w2c[:3, :3].T @ w2c[:3, 3]
        channels.append(eval_sh(pick(gaussians.sh), F.normalize(means - center, dim=-1),
                                sh_degree))
    if render_features:
        f = pick(gaussians.features)
        unit = normalize_features and not gaussians.features_normalized
        channels.append(F.normalize(f, dim=-1) if unit else f)
    if not channels:  # depth and alpha only
        ref = gaussians.means if index is None else gaussians.means[index]
        return ref.new_zeros(len(ref), 0)
    return channels[0] if len(channels) == 1 else torch.cat(channels, -1)


def _rasterize(proj: Projected, colors: torch.Tensor, opacities: torch.Tensor,
               rgb_background: torch.Tensor | None, width: int, height: int, tile_size: int,
               backend: str) -> tuple[torch.Tensor, torch.Tensor]:
    """Bin and composite with the torch or native backend (``rgb_background``: behind the
    first three channels; None: no colour channels). -> # [H, W, C], # [H, W]"""
    if backend == "cpu":
        from stdloc.render.cpu_backend import bin_tiles_cpu as binning
        from stdloc.render.cpu_backend import rasterize_cpu as fn
    else:
        from stdloc.render.torch_backend import rasterize_torch as fn

        binning = bin_tiles
    with _region("render.binning"):
        ranges, tile_gaussians = binning(proj)
    bg = torch.zeros(colors.shape[1], dtype=colors.dtype, device=colors.device)
    if rgb_background is not None:
        bg[:3] = rgb_background
    with _region("render.rasterize"):
        return fn(proj.means2d, proj.conics, colors, opacities, ranges, tile_gaussians,
                  width, height, tile_size, bg)
