"""The dense stage's matching: valid rendered pixels, coarse-to-fine matches, sub-pixel offsets.

What :func:`~stdloc.localize.dense.refine_dense` runs each iteration between the render and
the PnP (the pixel validity and step 2 of :mod:`stdloc.localize.dense`, whose docstring
describes the method), and :class:`DenseMatches`, the 2D-3D matches an iteration keeps. All
of them are re-exported by :mod:`stdloc.localize.dense`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from stdloc.localize.dense_config import DENSE_INDOOR, DenseConfig
from stdloc.localize.matching import (
    dual_softmax,
    dual_softmax_mutual_nearest_neighbours,
    mutual_nearest_neighbours,
)
from stdloc.tensor_ops import as_batch, parabola_vertex

__all__ = [
    "DenseMatches",
    "channels_last",
    "dense_matches",
    "gather_rows",
    "subpixel_offsets",
    "triangle_downsample",
    "valid_depth_mask",
]


@dataclass(frozen=True, eq=False)
class DenseMatches:
    """Fine 2D-3D matches of one dense iteration (for PnP and visualisation).

    Attributes:
        query_uv: query pixel centres (+0.5) at the fine resolution. # [K, 2] float64
        rendered_uv: pixel centres in the image rendered at ``render_w2c``. # [K, 2] float64
        points3d: rendered pixels lifted with the rendered depth. # [K, 3] float64
        render_w2c: pose the features were rendered at. # [4, 4]
        inliers: PnP inlier flags (all False if PnP did not run or failed). # [K] bool
    """

    query_uv: np.ndarray
    rendered_uv: np.ndarray
    points3d: np.ndarray
    render_w2c: np.ndarray
    inliers: np.ndarray

    def __len__(self) -> int:
        return int(self.query_uv.shape[0])


def valid_depth_mask(
    depth: torch.Tensor, alpha: torch.Tensor, min_alpha: float = 0.5, min_depth: float = 1e-3,
    max_depth_jump: float | None = 0.05,
) -> torch.Tensor:
    """Rendered pixels whose expected depth can be lifted to a surface point.

    Args:
        depth: expected camera depth. # [H, W]
        alpha: accumulated opacity. # [H, W]
        min_alpha: minimum alpha.
        min_depth: depth must exceed this.
        max_depth_jump: maximum relative depth difference to each valid 4-neighbour (None:
            off); invalid neighbours and those outside the image do not count (the depth
            of a pixel at an alpha silhouette is its foreground's).

    Returns:
        Validity mask. # [H, W] bool
    """
    valid = (alpha >= min_alpha) & torch.isfinite(depth) & (depth > min_depth)
    if max_depth_jump is not None:
        d = torch.where(valid, depth, torch.zeros_like(depth))
        padded = F.pad(d[None, None], (1, 1, 1, 1))[0, 0]  # [H+2, W+2], 0 outside
        H, W = d.shape
        jump = torch.zeros_like(d)
        for dy, dx in ((0, 1), (2, 1), (1, 0), (1, 2)):
            n = padded[dy:dy + H, dx:dx + W]
            jump = torch.maximum(jump, torch.where(n > 0, (n - d).abs(), torch.zeros_like(d)))
        valid &= jump <= max_depth_jump * d
    return valid


def _window_pixels(cells: torch.Tensor, Wc: int, factor: int, window: int, H: int, W: int
                   ) -> tuple[torch.Tensor, torch.Tensor]:
    """Fine pixels of the window centred on each coarse cell.

    Args:
        cells: flat coarse-cell indices ``row * Wc + col``. # [K]

    Returns:
        ``(xy, inside)``: integer pixel ``(x, y)`` of every window pixel, row-major within a
        window # [K, window^2, 2] int64, and whether it lies in the image # [K, window^2] bool.
    """
    offs = torch.arange(window, device=cells.device) + (factor - window) // 2  # [w]
    oy, ox = torch.meshgrid(offs, offs, indexing="ij")
    x = (cells % Wc)[:, None] * factor + ox.reshape(1, -1)  # [K, w^2]
    y = (cells // Wc)[:, None] * factor + oy.reshape(1, -1)
    inside = (x >= 0) & (x < W) & (y >= 0) & (y < H)
    return torch.stack([x, y], -1), inside


def triangle_downsample(x: torch.Tensor, factor: int) -> torch.Tensor:
    """``F.interpolate(x, scale_factor=1 / factor, mode="bilinear", antialias=True)`` for
    sides that are multiples of ``factor``, as one depthwise convolution: the same triangle
    filter (support ``factor`` pixels each side) and the same renormalisation at the borders,
    equal to float precision (tested) and several times faster on the CPU, where the
    antialiased interpolation is slow on channels-last maps (``[1, 64, 240, 320]`` by 8: ~1
    instead of ~7 ms, 2 threads).

    Args:
        x: feature maps, ``H`` and ``W`` multiples of ``factor`` (a single channels-last map:
            batch it with :func:`stdloc.tensor_ops.as_batch`, not ``x[None]``). # [B, D, H, W]
        factor: integer downsampling factor.

    Returns:
        # [B, D, H / factor, W / factor]
    """
    B, D, H, W = x.shape
    if H % factor or W % factor:
        raise ValueError(f"sides {H}x{W} are not multiples of the factor {factor}")
    if factor == 1:
        return x
    t = torch.arange(-factor, 2 * factor, dtype=x.dtype, device=x.device)  # tap offsets
    w = (1 - (t - (factor - 1) / 2).abs() / factor).clamp_min(0)  # triangle at each centre
    taps = torch.nonzero(w).squeeze(1)
    lo, hi = int(taps[0]), int(taps[-1])
    w2 = torch.outer(w[lo:hi + 1], w[lo:hi + 1])  # [k, k]
    pad = factor - lo
    num = F.conv2d(x, w2.expand(D, 1, *w2.shape), stride=factor, padding=pad, groups=D)
    den = F.conv2d(x.new_ones(1, 1, H, W), w2[None, None], stride=factor, padding=pad)
    return num / den


def dense_matches(
    query: torch.Tensor,
    rendered: torch.Tensor,
    valid: torch.Tensor,
    config: DenseConfig | None = None,
    *,
    query_flat: torch.Tensor | None = None,
    rendered_flat: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Coarse-to-fine mutual-nearest-neighbour matches between two fine feature maps.

    Args:
        query: query features, L2-normalised over D. # [D, H, W]
        rendered: rendered features, L2-normalised over D. # [D, H, W]
        valid: rendered pixels that may be matched. # [H, W] bool
        config: ``coarse_factor``, ``temperature``, ``window``, ``rendered_window_margin``,
            thresholds, ``min_valid_fraction``, ``window_batch`` (None:
            :data:`~stdloc.localize.dense.DENSE_INDOOR`).
        query_flat: optional ``query`` as a contiguous channels-last table (row ``y * W +
            x``; computed if not given, pass it to reuse it). # [H*W, D]
        rendered_flat: the same for ``rendered``. # [H*W, D]

    Returns:
        ``(query_xy, rendered_xy)``: integer fine pixel indices ``(x, y)`` of the K matches
        (pixel centres are these + 0.5). # [K, 2] int64 each
    """
    if config is None:

        config = DENSE_INDOOR
    if query.shape != rendered.shape or query.dim() != 3:
        raise ValueError(f"query and rendered must both be [D, H, W], got {tuple(query.shape)} "
                         f"and {tuple(rendered.shape)}")
    D, H, W = query.shape
    if valid.shape != (H, W):
        raise ValueError(f"valid must be [H={H}, W={W}], got {tuple(valid.shape)}")
    f = config.coarse_factor
    Hc, Wc = H // f, W // f
    empty = torch.zeros(0, 2, dtype=torch.long, device=query.device)
    if Hc == 0 or Wc == 0:
        raise ValueError(f"feature maps of {W}x{H} are smaller than one coarse cell ({f} px)")

    # coarse level: bilinear downsampling of the fine maps (cropped to whole cells)
    def coarse(x: torch.Tensor) -> torch.Tensor:
        x = as_batch(x[:, :Hc * f, :Wc * f])  # channels-last stays so (see as_batch)
        if config.coarse_antialias:
            x = triangle_downsample(x, f)[0]
        else:
            x = F.interpolate(x, size=(Hc, Wc), mode="bilinear", align_corners=False)[0]
        return F.normalize(x, dim=0).reshape(D, -1).T  # [Hc*Wc, D]

    qc, rc = coarse(query), coarse(rendered)
    frac = F.avg_pool2d(valid[None, None, :Hc * f, :Wc * f].to(query.dtype), f)[0, 0]
    cells_r = torch.nonzero(frac.reshape(-1) >= config.min_valid_fraction).squeeze(1)  # [Nv]
    if cells_r.numel() == 0:
        return empty, empty.clone()
    prob = dual_softmax(qc @ rc[cells_r].T, config.temperature)  # [Hc*Wc, Nv]
    ca, cb = mutual_nearest_neighbours(prob, config.coarse_threshold)
    cells_q, cells_r = ca, cells_r[cb]  # [K]
    del prob
    if cells_q.numel() == 0:
        return empty, empty.clone()

    # fine level: the window under each coarse match in both maps
    q_flat = channels_last(query) if query_flat is None else query_flat  # [H*W, D]
    r_flat = channels_last(rendered) if rendered_flat is None else rendered_flat
    # the window pixels of every match at once, then the matrices in cache-sized batches
    xy_q, in_q = _window_pixels(cells_q, Wc, f, config.window, H, W)  # [K, w^2, 2], [K, w^2]
    xy_r, in_r = _window_pixels(cells_r, Wc, f, config.window + 2 * config.rendered_window_margin,
                                H, W)  # [K, wr^2, 2], [K, wr^2]
    lin_q = xy_q[..., 1].clamp(0, H - 1) * W + xy_q[..., 0].clamp(0, W - 1)  # [K, w^2]
    lin_r = xy_r[..., 1].clamp(0, H - 1) * W + xy_r[..., 0].clamp(0, W - 1)  # [K, wr^2]
    ok_r = in_r & valid.reshape(-1)[lin_r]
    out_q, out_r = [], []
    for s in range(0, cells_q.numel(), config.window_batch):
        batch = slice(s, s + config.window_batch)
        # logits sim / temperature, the division folded into the smaller query block
        q_win = gather_rows(q_flat, lin_q[batch]) * (1.0 / config.temperature)  # [k, w^2, D]
        logits = q_win @ gather_rows(r_flat, lin_r[batch]).transpose(1, 2)  # [k, w^2, wr^2]
        mask_q = None if bool(in_q[batch].all()) else in_q[batch]  # inside: no row mask
        b, ia, ib = dual_softmax_mutual_nearest_neighbours(
            logits, mask_q, ok_r[batch], config.fine_threshold, overwrite=True,
            logit_bound=1.01 / config.temperature)  # unit features: |cosine| <= 1
        out_q.append(xy_q[batch][b, ia])
        out_r.append(xy_r[batch][b, ib])
    mq, mr = torch.cat(out_q), torch.cat(out_r)
    if config.window > f:  # overlapping windows can repeat a match
        key = torch.stack([mq[:, 1] * W + mq[:, 0], mr[:, 1] * W + mr[:, 0]], 1)
        key, first = _unique_rows(key)
        mq, mr = mq[first], mr[first]
    return mq, mr


def subpixel_offsets(feature_map: torch.Tensor, descriptors: torch.Tensor, xy: torch.Tensor,
                     *, flat: torch.Tensor | None = None) -> torch.Tensor:
    """Sub-pixel position of each descriptor's best match around an integer pixel.

    Per axis, a parabola through the cosine similarities at ``x - 1, x, x + 1`` (resp. y);
    its vertex gives the offset, clipped to ``[-0.5, 0.5]`` (0 at the image border or where
    the similarity is not peaked at ``x``).

    Args:
        feature_map: L2-normalised features. # [D, H, W]
        descriptors: L2-normalised descriptors matched to the pixels ``xy``. # [K, D]
        xy: integer pixels ``(x, y)``. # [K, 2] int64
        flat: optional ``feature_map`` as a contiguous channels-last table (see
            :func:`dense_matches`). # [H*W, D]

    Returns:
        Offsets to add to the pixel centres. # [K, 2] float64
    """
    D, H, W = feature_map.shape
    if flat is None:
        flat = channels_last(feature_map)
    x, y = xy[:, 0], xy[:, 1]

    def sim(xx: torch.Tensor, yy: torch.Tensor) -> torch.Tensor:
        return (gather_rows(flat, yy * W + xx) * descriptors).sum(-1).to(torch.float64)

    s_0 = sim(x, y)
    offsets = torch.zeros(xy.shape[0], 2, dtype=torch.float64, device=xy.device)
    for axis, size in ((0, W), (1, H)):
        c = xy[:, axis]
        inner = (c > 0) & (c < size - 1)
        lo, hi = (c - 1).clamp(0, size - 1), (c + 1).clamp(0, size - 1)
        s_m = sim(lo, y) if axis == 0 else sim(x, lo)
        s_p = sim(hi, y) if axis == 0 else sim(x, hi)
        off = parabola_vertex(s_m, s_0, s_p, 1e-12)
        offsets[:, axis] = torch.where(inner, off, torch.zeros_like(off))
    return offsets


def channels_last(x: torch.Tensor) -> torch.Tensor:
    """``[D, H, W]`` -> contiguous ``[H*W, D]`` (row gathers read whole descriptors)."""
    return x.reshape(x.shape[0], -1).T.contiguous()


def gather_rows(table: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """``table[index]`` for a 2D table and an index of any shape (via ``index_select``)."""
    return table.index_select(0, index.reshape(-1)).reshape(*index.shape, table.shape[1])


def _unique_rows(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Unique rows of ``x`` [K, 2] and the index of one occurrence of each."""
    uniq, inverse = torch.unique(x, dim=0, return_inverse=True)
    first = torch.full((uniq.shape[0],), x.shape[0], dtype=torch.long, device=x.device)
    first.scatter_reduce_(0, inverse, torch.arange(x.shape[0], device=x.device), "amin")
    return uniq, first
