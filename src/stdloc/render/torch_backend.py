"""Pure-PyTorch tile rasterizer: the reference backend (CPU or CUDA, autograd-differentiable).

Compositing rules, identical in every backend (3DGS's):

* Gaussian ``i`` at pixel centre ``p``: ``power = -0.5 (a dx^2 + c dy^2) - b dx dy`` with
  ``d = mean2d - p``; skipped if ``power > 0``;
* ``alpha = min(0.99, opacity * exp(power))``, skipped if ``alpha < 1/255``;
* front to back, ``T`` starts at 1; a Gaussian whose inclusion would bring ``T`` below
  ``1e-4`` ends the pixel (and is not included);
* ``out = sum_i alpha_i T_i c_i + T_final * background``; ``alpha_out = 1 - T_final``.
"""

from __future__ import annotations

import torch

__all__ = ["ALPHA_MAX", "ALPHA_MIN", "T_MIN", "rasterize_torch"]

ALPHA_MIN = 1.0 / 255.0
ALPHA_MAX = 0.99
T_MIN = 1e-4
_CHUNK_ELEMENTS = 4_000_000  # pixel x Gaussian pairs per chunk; bounds autograd memory


def _tile_pixels(tile_ids: torch.Tensor, tiles_x: int, tile_size: int,
                 dtype: torch.dtype) -> torch.Tensor:
    """Pixel centres of each tile. tile_ids # [T] -> # [T, P, 2] with P = tile_size^2"""
    ar = torch.arange(tile_size, device=tile_ids.device, dtype=dtype)
    gy, gx = torch.meshgrid(ar, ar, indexing="ij")
    local = torch.stack([gx.reshape(-1), gy.reshape(-1)], -1) + 0.5  # [P, 2]
    origin = torch.stack([tile_ids % tiles_x, tile_ids // tiles_x], -1).to(dtype) * tile_size
    return origin[:, None, :] + local[None]


def _composite_chunk(
    pix: torch.Tensor, idx: torch.Tensor, pad: torch.Tensor, means2d: torch.Tensor,
    conics: torch.Tensor, colors: torch.Tensor, opacities: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Composite tiles. pix # [T, P, 2], idx/pad # [T, K] -> colour # [T, P, C], T_final # [T, P]"""
    m = means2d[idx]  # [T, K, 2]
    con = conics[idx]  # [T, K, 3]
    dx = m[:, None, :, 0] - pix[:, :, None, 0]  # [T, P, K]
    dy = m[:, None, :, 1] - pix[:, :, None, 1]
    power = (-0.5 * (con[:, None, :, 0] * dx * dx + con[:, None, :, 2] * dy * dy)
             - con[:, None, :, 1] * dx * dy)
    alpha = torch.clamp_max(opacities[idx][:, None, :] * torch.exp(power), ALPHA_MAX)
    with torch.no_grad():
        skip = (power > 0) | (alpha < ALPHA_MIN) | pad[:, None, :]
        a0 = torch.where(skip, torch.zeros_like(alpha), alpha)
        include = torch.cumprod(1.0 - a0, -1) >= T_MIN
        keep = include & ~skip
    alpha = torch.where(keep, alpha, torch.zeros_like(alpha))
    trans = torch.cumprod(1.0 - alpha, -1)  # inclusive transmittance
    trans_excl = torch.cat([torch.ones_like(trans[..., :1]), trans[..., :-1]], -1)
    weights = alpha * trans_excl
    out = torch.einsum("tpk,tkc->tpc", weights, colors[idx])
    return out, trans[..., -1]


def rasterize_torch(
    means2d: torch.Tensor,
    conics: torch.Tensor,
    colors: torch.Tensor,
    opacities: torch.Tensor,
    tile_ranges: torch.Tensor,
    tile_gaussians: torch.Tensor,
    width: int,
    height: int,
    tile_size: int,
    background: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Alpha-composite binned screen-space Gaussians (see the module docstring for the rules).

    Args:
        means2d: pixel-space centres. # [N, 2]
        conics: inverse 2D covariances (a, b, c). # [N, 3]
        colors: per-Gaussian channels (RGB, features, depth, ...). # [N, C]
        opacities: opacity in (0, 1). # [N]
        tile_ranges: offsets of each tile's list in ``tile_gaussians``. # [T + 1]
        tile_gaussians: Gaussian indices per tile, front to back. # [L]
        width: image width.
        height: image height.
        tile_size: tile edge in pixels.
        background: channel values behind all Gaussians. # [C]

    Returns:
        ``(image, alpha)``: composited channels # [H, W, C] and accumulated opacity # [H, W].
    """
    C = colors.shape[1]
    tiles_x = (width + tile_size - 1) // tile_size
    tiles_y = (height + tile_size - 1) // tile_size
    P = tile_size * tile_size
    device, dtype = colors.device, colors.dtype
    n_per_tile = tile_ranges[1:] - tile_ranges[:-1]  # [T]
    nonempty = torch.nonzero(n_per_tile > 0).squeeze(1)
    nonempty = nonempty[torch.argsort(n_per_tile[nonempty], stable=True)]  # similar lengths

    tile_img = background.expand(tiles_x * tiles_y, P, C).clone()
    tile_t = torch.ones(tiles_x * tiles_y, P, device=device, dtype=dtype)
    counts = n_per_tile[nonempty].tolist()
    start = 0
    while start < len(counts):
        end = start + 1
        while end < len(counts) and (end - start + 1) * P * counts[end] <= _CHUNK_ELEMENTS:
            end += 1
        k_max = counts[end - 1]
        tiles = nonempty[start:end]
        ar = torch.arange(k_max, device=device)
        pos = tile_ranges[tiles][:, None] + ar[None]  # [T, K]
        pad = ar[None] >= n_per_tile[tiles][:, None]
        idx = tile_gaussians[torch.where(pad, tile_ranges[tiles][:, None], pos)]
        pix = _tile_pixels(tiles, tiles_x, tile_size, dtype)
        out, t_final = _composite_chunk(pix, idx, pad, means2d, conics, colors, opacities)
        tile_img = tile_img.index_put((tiles,), out + t_final[..., None] * background)
        tile_t = tile_t.index_put((tiles,), t_final)
        start = end

    img = (tile_img.reshape(tiles_y, tiles_x, tile_size, tile_size, C)
           .permute(0, 2, 1, 3, 4).reshape(tiles_y * tile_size, tiles_x * tile_size, C))
    t_img = (tile_t.reshape(tiles_y, tiles_x, tile_size, tile_size)
             .permute(0, 2, 1, 3).reshape(tiles_y * tile_size, tiles_x * tile_size))
    return img[:height, :width], 1.0 - t_img[:height, :width]
