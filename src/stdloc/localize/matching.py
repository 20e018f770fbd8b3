"""Descriptor matching utilities shared by the sparse and the dense stage.

Every function works on a single score matrix ``[N, M]`` and, where it makes sense, on a batch
of them ``[B, N, M]`` (the dense stage's fine 8x8 windows give ``[K, 64, 64]``). Masks mark
the rows / columns that may take part in a match; masked entries get probability 0.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

__all__ = [
    "batched_mutual_nearest_neighbours",
    "cosine_similarity",
    "dual_softmax",
    "dual_softmax_mutual_nearest_neighbours",
    "mutual_nearest_neighbours",
    "top1",
]


def cosine_similarity(a: torch.Tensor, b: torch.Tensor, normalized: bool = False) -> torch.Tensor:
    """Cosine similarity of every row of ``a`` with every row of ``b``.

    Args:
        a: descriptors. # [..., N, D]
        b: descriptors (same leading batch shape, or broadcastable). # [..., M, D]
        normalized: both are already L2-normalised (skips the normalisation).

    Returns:
        Similarities in ``[-1, 1]``. # [..., N, M]
    """
    if a.shape[-1] != b.shape[-1]:
        raise ValueError(f"descriptor dimensions differ: a is {tuple(a.shape)}, "
                         f"b is {tuple(b.shape)}")
    if not normalized:
        a, b = F.normalize(a, dim=-1), F.normalize(b, dim=-1)
    return a @ b.transpose(-1, -2)


def dual_softmax(
    sim: torch.Tensor,
    temperature: float,
    mask_a: torch.Tensor | None = None,
    mask_b: torch.Tensor | None = None,
) -> torch.Tensor:
    """LoFTR's dual softmax ``softmax(S / t, rows) * softmax(S / t, columns)``.

    Args:
        sim: similarity matrices. # [..., N, M]
        temperature: softmax temperature ``t > 0`` (the paper: 0.1).
        mask_a: rows that may match (others get probability 0). # [..., N] bool
        mask_b: columns that may match (others get probability 0). # [..., M] bool

    Returns:
        Match probabilities in ``[0, 1]``. # [..., N, M]
    """
    if not temperature > 0:
        raise ValueError(f"temperature must be > 0, got {temperature}")
    logits = sim / temperature
    if mask_a is None and mask_b is None:
        return logits.softmax(-1) * logits.softmax(-2)
    # Masked rows / columns get a huge finite negative bias instead of -inf (no 0/0 NaNs, no
    # full-size boolean mask): their exp underflows to exactly 0 in every softmax over a
    # row / column that has a valid entry, and an entry in a masked row (column) gets 0 from
    # the column (row) softmax, so the product is exactly 0 there and the unmasked entries
    # equal the dual softmax of the unmasked sub-matrix. Only a matrix without a valid row
    # or without a valid column would come out uniform: it is zeroed explicitly.
    neg = torch.finfo(logits.dtype).min / 4
    zero = torch.zeros((), dtype=logits.dtype, device=logits.device)
    any_valid = None
    if mask_a is not None:
        logits = logits + torch.where(mask_a, zero, neg)[..., :, None]
        any_valid = mask_a.any(-1)
    if mask_b is not None:
        logits = logits + torch.where(mask_b, zero, neg)[..., None, :]
        any_b = mask_b.any(-1)
        any_valid = any_b if any_valid is None else any_valid & any_b
    prob = logits.softmax(-1) * logits.softmax(-2)
    if not bool(any_valid.all()):
        prob = prob.masked_fill(~any_valid[..., None, None], 0.0)
    return prob


def top1(scores: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Best column of every row: ``(index [..., N] int64, score [..., N])`` of ``[..., N, M]``."""
    if scores.shape[-1] == 0:
        raise ValueError(f"top1 needs at least one column, got scores {tuple(scores.shape)}")
    score, idx = scores.max(-1)
    return idx, score


def batched_mutual_nearest_neighbours(
    scores: torch.Tensor, threshold: float | None = None
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Mutual nearest neighbours in each of a batch of score matrices.

    Row ``i`` and column ``j`` of matrix ``b`` match when ``j`` is the best column of ``i``,
    ``i`` the best row of ``j`` and the score is positive (above ``threshold`` if given).

    Args:
        scores: higher is better, e.g. dual-softmax probabilities. # [B, N, M]
        threshold: minimum score of a match (None: any positive score).

    Returns:
        ``(batch, idx_a, idx_b)`` of the K matches, sorted by batch then row. # [K] int64 each
    """
    empty = _no_matches(scores, "scores")
    if empty is not None:
        return empty
    best_val, best_b = scores.max(2)  # [B, N]
    # Row i is column j's best when its best score equals the column's maximum. The values
    # alone (amax) reduce over the rows ~15x faster on the CPU than max(1) with its indices.
    col_best = scores.amax(1)  # [B, M]
    mutual = best_val == torch.gather(col_best, 1, best_b)  # [B, N]
    keep = mutual & (best_val > (0.0 if threshold is None else threshold))
    batch, idx_a = torch.nonzero(keep, as_tuple=True)
    idx_b = best_b[batch, idx_a]
    return _first_row_per_column(batch, idx_a, idx_b, scores.shape[2])


def _first_row_per_column(batch: torch.Tensor, idx_a: torch.Tensor, idx_b: torch.Tensor,
                          num_cols: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Matches # [K] sorted by batch then row, with only the first row of a column that
    several rows tie for (equal maxima): each column is matched at most once, to its first
    best row, as an argmax over the rows would choose."""
    key = batch * num_cols + idx_b  # [K]
    if len(torch.unique(key)) == len(key):
        return batch, idx_a, idx_b
    order = torch.argsort(key, stable=True)  # rows ascending within a column
    sorted_key = key[order]
    first = torch.ones_like(sorted_key, dtype=torch.bool)
    first[1:] = sorted_key[1:] != sorted_key[:-1]
    keep = torch.sort(order[first]).values  # back to batch-then-row order
    return batch[keep], idx_a[keep], idx_b[keep]


def _no_matches(x: torch.Tensor, name: str
                ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None:
    """Check that ``x`` is a batch of matrices # [B, N, M]; the empty ``(batch, idx_a, idx_b)``
    if it has no entry, else None."""
    if x.dim() != 3:
        raise ValueError(f"{name} must be [B, N, M], got {tuple(x.shape)}")
    if x.numel() > 0:
        return None
    empty = torch.zeros(0, dtype=torch.long, device=x.device)
    return empty, empty.clone(), empty.clone()


def mutual_nearest_neighbours(
    scores: torch.Tensor, threshold: float | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """Mutual nearest neighbours of one score matrix.

    Args:
        scores: higher is better. # [N, M]
        threshold: minimum score of a match (None: any positive score).

    Returns:
        ``(idx_a, idx_b)``: matched rows and columns, sorted by row. # [K] int64 each
    """
    if scores.dim() != 2:
        raise ValueError(f"scores must be [N, M], got {tuple(scores.shape)}")
    _, idx_a, idx_b = batched_mutual_nearest_neighbours(scores[None], threshold)
    return idx_a, idx_b


#: |logits| below which ``exp`` stays well inside float32 (and a matrix's sums too).
_SAFE_EXP = 64.0


def dual_softmax_mutual_nearest_neighbours(
    logits: torch.Tensor,
    mask_a: torch.Tensor | None = None,
    mask_b: torch.Tensor | None = None,
    threshold: float | None = None,
    *,
    overwrite: bool = False,
    logit_bound: float | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``batched_mutual_nearest_neighbours(dual_softmax(logits, 1, mask_a, mask_b), threshold)``
    with one ``exp`` per entry and no full-size temporaries beyond two scaled copies.

    With ``E = exp(logits - max)`` per matrix (masked entries 0), row sums ``r`` and column
    sums ``c``, the dual softmax is ``E^2 / (r c)``: the best column of row ``i`` maximises
    ``E_ij / sqrt(c_j)``, the best row of column ``j`` maximises ``E_ij / sqrt(r_i)``, and the
    probability is computed only at the mutual matches. Entries more than ~87 (float32) below
    their matrix's maximum underflow to probability 0 (the reference gives them a tiny
    positive one); logits from cosine similarities at temperature ``t`` span at most ``2 / t``.

    Args:
        logits: similarities already divided by the temperature. # [B, N, M] float
        mask_a: rows that may match. # [B, N] bool
        mask_b: columns that may match. # [B, M] bool
        threshold: minimum dual-softmax probability of a match (None: any positive).
        overwrite: ``logits`` may be overwritten (saves a copy).
        logit_bound: a bound on every ``|logit|`` (``1 / t`` for cosines of unit vectors at
            temperature ``t``, up to rounding). Below 64, ``exp(logits)`` can neither
            overflow nor underflow float32 and the shift by the maxima (one pass over the
            matrices) is skipped: the dual softmax does not depend on it.

    Returns:
        ``(batch, idx_a, idx_b)`` as :func:`batched_mutual_nearest_neighbours`. # [K] int64 each
    """
    empty = _no_matches(logits, "logits")
    if empty is not None:
        return empty
    e = logits if overwrite else logits.clone()
    if logit_bound is not None and logit_bound < _SAFE_EXP:
        e.exp_()  # E times a per-matrix constant, which every ratio below cancels
    else:
        e.sub_(e.amax(dim=(1, 2), keepdim=True)).exp_()  # E, in (0, 1]
    if mask_a is not None:
        e.mul_(mask_a[:, :, None])
    if mask_b is not None:
        e.mul_(mask_b[:, None, :])
    tiny = torch.finfo(e.dtype).tiny
    rows, cols = e.sum(2), e.sum(1)  # [B, N], [B, M]
    best_b = (e * cols.clamp_min(tiny).rsqrt()[:, None, :]).max(2).indices  # [B, N]
    by_col = e * rows.clamp_min(tiny).rsqrt()[:, :, None]  # [B, N, M]
    # row i is its best column's best row iff it reaches that column's maximum (amax is far
    # faster than max(1).indices on the CPU; an exact tie would keep both rows)
    mutual = (torch.gather(by_col, 2, best_b[:, :, None])[:, :, 0]
              == torch.gather(by_col.amax(1), 1, best_b))  # [B, N]
    e_best = torch.gather(e, 2, best_b[:, :, None])[:, :, 0]  # [B, N]
    col_best = torch.gather(cols, 1, best_b)  # [B, N]
    prob = (e_best / rows.clamp_min(tiny)) * (e_best / col_best.clamp_min(tiny))
    keep = mutual & (prob > (0.0 if threshold is None else threshold))
    batch, idx_a = torch.nonzero(keep, as_tuple=True)
    return batch, idx_a, best_b[batch, idx_a]
