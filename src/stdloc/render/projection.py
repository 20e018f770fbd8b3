"""EWA projection of 3D Gaussians to screen space and tile binning (shared by all CPU backends).

This is the differentiable first half of 3DGS rendering, written in PyTorch so autograd
carries gradients from the 2D quantities back to the Gaussian parameters:

* camera-space means ``t = R mu + t_w2c``; Gaussians with ``z <= near`` or ``z >= far`` culled;
* ``Sigma_2d = J W Sigma_3d W^T J^T + eps2d * I`` with the perspective Jacobian ``J`` evaluated
  at the mean clamped to 1.3x the field of view (as 3DGS/gsplat), ``eps2d = 0.3`` px low-pass;
* conic ``Sigma_2d^{-1}`` as ``(a, b, c)`` for ``[[a, b], [b, c]]``;
* radius ``ceil(3 sqrt(lambda_max))`` (3-sigma) and the covered 16x16 tile rectangle.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from stdloc.geometry import quat_to_rotmat

__all__ = ["Projected", "bin_tiles", "project_gaussians"]


@dataclass
class Projected:
    """Screen-space Gaussians (N = all input Gaussians; culled ones have ``radii == 0``).

    Attributes:
        means2d: pixel-space centres (pixel centres at +0.5). # [N, 2]
        conics: inverse 2D covariance ``(a, b, c)``. # [N, 3]
        depths: camera-space z. # [N]
        radii: 3-sigma radius in pixels, 0 if culled. # [N] int32
        rects: covered tiles ``(x0, y0, x1, y1)``, half-open, clipped to the grid. # [N, 4] int32
        tiles_x: number of tile columns.
        tiles_y: number of tile rows.
    """

    means2d: torch.Tensor
    conics: torch.Tensor
    depths: torch.Tensor
    radii: torch.Tensor
    rects: torch.Tensor
    tiles_x: int
    tiles_y: int

    @property
    def visible(self) -> torch.Tensor:
        """Gaussians that touch at least one tile. # [N] bool"""
        r = self.rects
        return (self.radii > 0) & (r[:, 2] > r[:, 0]) & (r[:, 3] > r[:, 1])


def _covariances(quats: torch.Tensor, scales: torch.Tensor) -> torch.Tensor:
    """World covariances R S S^T R^T. quats # [N, 4], scales # [N, 3] -> # [N, 3, 3]"""
    R = quat_to_rotmat(quats)
    M = R * scales[:, None, :]
    return M @ M.transpose(1, 2)


def project_gaussians(
    means: torch.Tensor,
    quats: torch.Tensor,
    scales: torch.Tensor,
    K: torch.Tensor,
    w2c: torch.Tensor,
    width: int,
    height: int,
    *,
    near: float = 0.01,
    far: float = 1e10,
    eps2d: float = 0.3,
    tile_size: int = 16,
) -> Projected:
    """Project 3D Gaussians to the image plane (differentiable w.r.t. means, quats, scales).

    Args:
        means: world centres. # [N, 3]
        quats: (w, x, y, z) rotations, any norm. # [N, 4]
        scales: standard deviations (activated). # [N, 3]
        K: intrinsics for ``width`` x ``height``. # [3, 3]
        w2c: world-to-camera transform. # [4, 4]
        width: image width in pixels.
        height: image height in pixels.
        near: near clipping distance (camera z).
        far: far clipping distance (camera z).
        eps2d: screen-space low-pass added to the covariance diagonal (pixels^2).
        tile_size: tile edge in pixels for binning.

    Returns:
        A :class:`Projected` record.
    """
    R, t = w2c[:3, :3], w2c[:3, 3]
    cam = means @ R.T + t  # [N, 3]
    z = cam[:, 2]
    in_depth = (z > near) & (z < far)
    zs = torch.where(in_depth, z, torch.ones_like(z))  # safe divisor for culled Gaussians
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]

    # Jacobian at the mean clamped to 1.3x the field of view (gsplat's persp_proj).
    tan_x, tan_y = 0.5 * width / fx, 0.5 * height / fy
    lim_x_pos, lim_x_neg = (width - cx) / fx + 0.3 * tan_x, cx / fx + 0.3 * tan_x
    lim_y_pos, lim_y_neg = (height - cy) / fy + 0.3 * tan_y, cy / fy + 0.3 * tan_y
    tx = zs * torch.clamp(cam[:, 0] / zs, -lim_x_neg, lim_x_pos)
    ty = zs * torch.clamp(cam[:, 1] / zs, -lim_y_neg, lim_y_pos)
    zero = torch.zeros_like(zs)
    J = torch.stack([
        torch.stack([fx / zs, zero, -fx * tx / zs**2], -1),
        torch.stack([zero, fy / zs, -fy * ty / zs**2], -1),
    ], 1)  # [N, 2, 3]

    cov_cam = R @ _covariances(quats, scales) @ R.T  # [N, 3, 3]
    cov2d = J @ cov_cam @ J.transpose(1, 2)  # [N, 2, 2]
    a = cov2d[:, 0, 0] + eps2d
    b = cov2d[:, 0, 1]
    c = cov2d[:, 1, 1] + eps2d
    det = a * c - b * b
    ok = in_depth & (det > 0)
    det_s = torch.where(ok, det, torch.ones_like(det))
    conics = torch.stack([c / det_s, -b / det_s, a / det_s], -1)

    means2d = torch.stack([fx * cam[:, 0] / zs + cx, fy * cam[:, 1] / zs + cy], -1)

    with torch.no_grad():
        mid = 0.5 * (a + c)
        lam = mid + torch.sqrt(torch.clamp_min(mid * mid - det, 0.1))
        radii = torch.ceil(3.0 * torch.sqrt(lam))
        radii = torch.where(ok & torch.isfinite(radii), radii, torch.zeros_like(radii))
        radii = radii.to(torch.int32)
        rects, tiles_x, tiles_y = _tile_rects(means2d.detach(), radii, width, height, tile_size)
    return Projected(means2d, conics, z, radii, rects, tiles_x, tiles_y)


def _tile_rects(means2d: torch.Tensor, radii: torch.Tensor, width: int, height: int,
                tile_size: int) -> tuple[torch.Tensor, int, int]:
    """3DGS ``getRect``: half-open tile rectangle of each Gaussian's radius. -> # [N, 4] int32"""
    tiles_x = (width + tile_size - 1) // tile_size
    tiles_y = (height + tile_size - 1) // tile_size
    r = radii.to(means2d.dtype)
    m = torch.nan_to_num(means2d, nan=-1e9, posinf=1e9, neginf=-1e9).clamp(-1e9, 1e9)
    x0 = ((m[:, 0] - r) / tile_size).trunc().clamp(0, tiles_x)
    y0 = ((m[:, 1] - r) / tile_size).trunc().clamp(0, tiles_y)
    x1 = ((m[:, 0] + r + tile_size - 1) / tile_size).trunc().clamp(0, tiles_x)
    y1 = ((m[:, 1] + r + tile_size - 1) / tile_size).trunc().clamp(0, tiles_y)
    rects = torch.stack([x0, y0, x1, y1], -1).to(torch.int32)
    rects[radii <= 0] = 0
    return rects, tiles_x, tiles_y


def bin_tiles(proj: Projected) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-tile lists of Gaussians sorted front to back.

    Returns:
        ``(tile_ranges, tile_gaussians)``: list ``i`` is
        ``tile_gaussians[tile_ranges[i]:tile_ranges[i + 1]]`` (Gaussian indices, nearest first).
        # [T + 1] int64, # [L] int64
    """
    device = proj.rects.device
    n_tiles = proj.tiles_x * proj.tiles_y
    vis = torch.nonzero(proj.visible).squeeze(1)
    order = vis[torch.argsort(proj.depths.detach()[vis], stable=True)]  # front to back
    r = proj.rects[order].long()
    w, h = r[:, 2] - r[:, 0], r[:, 3] - r[:, 1]
    counts = w * h
    total = int(counts.sum())
    if total == 0:
        return torch.zeros(n_tiles + 1, dtype=torch.long, device=device), order[:0]
    owner = torch.repeat_interleave(torch.arange(len(order), device=device), counts)
    start = torch.cumsum(counts, 0) - counts
    local = torch.arange(total, device=device) - start[owner]
    tx = r[owner, 0] + local % w[owner]
    ty = r[owner, 1] + local // w[owner]
    tile_id = ty * proj.tiles_x + tx
    tile_id, perm = torch.sort(tile_id, stable=True)  # keeps depth order inside each tile
    gaussians = order[owner[perm]]
    per_tile = torch.bincount(tile_id, minlength=n_tiles)
    ranges = torch.zeros(n_tiles + 1, dtype=torch.long, device=device)
    ranges[1:] = torch.cumsum(per_tile, 0)
    return ranges, gaussians
