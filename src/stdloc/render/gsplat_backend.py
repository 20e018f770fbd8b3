"""gsplat backend: ``gsplat.rasterization`` on CUDA (optional dependency ``stdloc[cuda]``).

RGB and features are passed as precomputed colours (SH evaluated by stdloc, so every backend
shades identically) and rendered together with the expected depth (``RGB+ED``) in one pass.
Differences from the torch reference: gsplat clamps alpha at 0.999 (3DGS: 0.99) and may
bin tiles with a slightly different radius; parity is tested within a tolerance.
"""

from __future__ import annotations

import torch

from stdloc.gaussians import FeatureGaussians

__all__ = ["rasterize_gsplat"]


def _import_gsplat():
    try:
        import gsplat
    except ImportError as exc:
        raise ImportError(
            "backend='gsplat' needs gsplat and a CUDA GPU: pip install 'stdloc[cuda]'"
        ) from exc
    return gsplat


def rasterize_gsplat(
    gaussians: FeatureGaussians,
    colors: torch.Tensor,
    K: torch.Tensor,
    w2c: torch.Tensor,
    width: int,
    height: int,
    *,
    near: float,
    far: float,
    eps2d: float,
    tile_size: int,
    background: torch.Tensor | None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Render with gsplat.

    Args:
        gaussians: the Gaussians (CUDA tensors).
        colors: per-Gaussian channels, RGB first. # [N, C]
        K: intrinsics. # [3, 3]
        w2c: world-to-camera. # [4, 4]
        width: image width.
        height: image height.
        near: near plane.
        far: far plane.
        eps2d: screen-space low-pass.
        tile_size: tile size.
        background: RGB background behind the first three channels, or None. # [3]

    Returns:
        ``(image # [H, W, C], alpha # [H, W], means2d # [N, 2], radii # [N], depth # [H, W])``.
    """
    gsplat = _import_gsplat()
    C = colors.shape[1]
    bg = torch.zeros(C, dtype=colors.dtype, device=colors.device)
    if background is not None:  # None: no colour channels (features and depth only)
        bg[:3] = background
    bg = torch.cat([bg, bg.new_zeros(1)])  # the depth channel
    renders, alphas, meta = gsplat.rasterization(
        means=gaussians.means, quats=gaussians.rotations, scales=gaussians.scales,
        opacities=gaussians.opacities, colors=colors[None], viewmats=w2c[None], Ks=K[None],
        width=width, height=height, near_plane=near, far_plane=far, eps2d=eps2d,
        sh_degree=None, packed=False, tile_size=tile_size, backgrounds=bg[None],
        render_mode="RGB+ED", rasterize_mode="classic",
    )
    out = renders[0]  # [H, W, C + 1]
    means2d = meta["means2d"]
    radii = meta["radii"]
    radii = radii[0] if radii.dim() > 1 else radii
    if radii.dim() > 1:  # newer gsplat: per-axis radii [N, 2]
        radii = radii.max(-1).values
    means2d_out = means2d[0] if means2d.dim() == 3 else means2d
    return out[..., :C], alphas[0, ..., 0], means2d_out, radii.to(torch.int32), out[..., C]
