"""Sparse keypoints with sub-pixel positions and descriptors from a dense extractor.

One function for both sides of the photo refinement (:mod:`stdloc.mapping.photos` at mapping
time, :mod:`stdloc.localize.photos` per query), so the mapping photos and the queries are
described identically.

Positions are continuous pixel coordinates (pixel centres at +0.5, as
:func:`stdloc.localize.pnp.estimate_absolute_pose` expects). The integer maximum of the score
map after non-maximum suppression is moved by the soft-argmax of its 3x3 neighbourhood (ALIKE's
differentiable keypoint detection uses the same local soft-argmax), and the descriptor is
sampled bilinearly there (:meth:`~stdloc.features.base.DenseExtractor.sparse_maps`, which
ALIKE computes without its full-resolution descriptor map).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from stdloc.detector import nms_topk
from stdloc.features.base import DenseExtractor

__all__ = ["KeypointBudget", "SparseFeatures", "describe_turned", "detect_and_describe",
           "keypoint_budget", "subpixel_offsets", "turn_image", "turn_points"]

#: Temperature of the 3x3 soft-argmax on the score map (ALIKE's scores lie in [0, 1]).
SOFTARGMAX_TEMPERATURE = 0.02


@dataclass(frozen=True)
class KeypointBudget:
    """Keypoints past a fixed count where an image holds many strong ones: beyond the
    strongest ``max_keypoints`` of :func:`detect_and_describe`, those scoring at least
    ``min_score`` are kept too, up to ``max_keypoints`` here in all. A richly textured photo
    (a façade) then gives more keypoints, a sparse one (an object on black) its usual count.

    Attributes:
        min_score: score a keypoint past the fixed count needs (ALIKE's scores lie in
            [0, 1]; its reference detection keeps those above 0.2).
        max_keypoints: at most this many in all.
    """

    min_score: float = 0.2
    max_keypoints: int = 8192


def keypoint_budget(strong_score: float | None, strong_max_keypoints: int
                    ) -> KeypointBudget | None:
    """The budget of the photo configs' ``strong_score`` / ``strong_max_keypoints`` (None
    where ``strong_score`` is None: a fixed count)."""
    if strong_score is None:
        return None
    return KeypointBudget(strong_score, strong_max_keypoints)


@dataclass(frozen=True, eq=False)
class SparseFeatures:
    """Keypoints of one image.

    Attributes:
        xy: positions in continuous pixel coordinates. # [K, 2] float64
        descriptors: L2-normalised descriptors. # [K, D] float32
        scores: detection scores, descending. # [K] float32
    """

    xy: np.ndarray
    descriptors: torch.Tensor
    scores: np.ndarray

    def __len__(self) -> int:
        return int(self.xy.shape[0])


def subpixel_offsets(scores: torch.Tensor, ij: torch.Tensor,
                     temperature: float = SOFTARGMAX_TEMPERATURE) -> torch.Tensor:
    """Soft-argmax offsets in [-1, 1] px of the 3x3 neighbourhoods of ``ij``.

    Args:
        scores: score map. # [h, w]
        ij: row/column of each keypoint. # [K, 2] int64

    Returns:
        ``(dx, dy)`` per keypoint. # [K, 2] float32
    """
    pad = F.pad(scores.float()[None, None], (1, 1, 1, 1), mode="replicate")[0, 0]
    dy, dx = torch.meshgrid(torch.arange(3), torch.arange(3), indexing="ij")
    window = pad[ij[:, :1] + dy.reshape(1, 9), ij[:, 1:] + dx.reshape(1, 9)]  # [K, 9]
    weights = torch.softmax(window / temperature, dim=1)
    offsets = torch.stack([dx.reshape(9), dy.reshape(9)], 1).float() - 1.0  # [9, 2]
    return weights @ offsets


@torch.no_grad()
def detect_and_describe(extractor: DenseExtractor, image: torch.Tensor, max_keypoints: int,
                        nms_radius: int = 2, mask: np.ndarray | None = None,
                        budget: KeypointBudget | None = None) -> SparseFeatures:
    """The ``max_keypoints`` strongest keypoints of an image and their descriptors.

    Args:
        extractor: a dense extractor with a score map (ALIKE, SuperPoint).
        image: RGB in [0, 1]. # [H, W, 3]
        max_keypoints: at least this many (where the image has them), by descending score.
        nms_radius: non-maximum suppression radius in pixels of the score map.
        mask: valid pixels (False: no keypoint there), of the image's size. # [H, W] bool
        budget: more keypoints where the image holds many strong ones
            (:class:`KeypointBudget`); None: the strongest ``max_keypoints`` only.

    Raises:
        ValueError: the extractor has no score map.
    """
    device = next(extractor.parameters()).device
    scores, describe = extractor.sparse_maps(image.permute(2, 0, 1)[None].to(device))
    if scores is None:
        raise ValueError(f"{type(extractor).__name__} has no keypoint score map; photo "
                         f"refinement needs an extractor that detects keypoints (ALIKE)")
    stride = image.shape[1] / scores.shape[1]
    if mask is not None:
        m = torch.as_tensor(np.asarray(mask, dtype=bool), device=scores.device)
        if tuple(m.shape) != tuple(scores.shape):
            m = F.interpolate(m[None, None].float(), size=tuple(scores.shape),
                              mode="nearest-exact")[0, 0] > 0.5
        scores = torch.where(m, scores, torch.zeros_like(scores))
    cap = max_keypoints if budget is None else max(max_keypoints, budget.max_keypoints)
    kp = nms_topk(scores, nms_radius, cap, 0.0, 1)
    ij, kp_scores = kp.ij, kp.scores
    if budget is not None:  # the strongest max_keypoints, then those above the budget's score
        keep = (torch.arange(len(kp_scores), device=kp_scores.device) < max_keypoints) | (
            kp_scores >= budget.min_score)
        ij, kp_scores = ij[keep], kp_scores[keep]
    xy = (ij.flip(1).float() + 0.5 + subpixel_offsets(scores, ij)) * stride  # [K, 2]
    descriptors = describe(xy)
    return SparseFeatures(xy.cpu().numpy().astype(np.float64), descriptors.cpu(),
                          kp_scores.cpu().numpy().astype(np.float32))


def turn_image(image: torch.Tensor, k: int) -> torch.Tensor:
    """``image`` # [H, W, C] turned ``k`` quarter turns counter-clockwise (``np.rot90``'s
    sense). # [H, W, C] or [W, H, C]"""
    return torch.rot90(image, k % 4, dims=(0, 1))


def turn_points(xy: np.ndarray, k: int, width: int, height: int) -> np.ndarray:
    """Continuous pixel positions # [K, 2] in an image of ``width`` x ``height``, moved to
    where :func:`turn_image` by ``k`` puts them. # [K, 2]"""
    out = np.asarray(xy, dtype=np.float64).copy()
    w, h = width, height
    for _ in range(k % 4):  # one counter-clockwise quarter turn: (x, y) -> (y, w - x)
        out = np.stack([out[:, 1], w - out[:, 0]], axis=1)
        w, h = h, w
    return out


@torch.no_grad()
def describe_turned(extractor: DenseExtractor, image: torch.Tensor, xy: np.ndarray,
                    turns: tuple[int, ...]) -> dict[int, torch.Tensor]:
    """The descriptors of the keypoints ``xy`` # [K, 2] of ``image`` # [H, W, 3] with the image
    turned by each of ``turns`` quarter turns counter-clockwise: the keypoints stay those
    found upright, described as a photo rolled by that much against the image would see them
    (the local features are not rotation invariant). ``{k: # [K, D] float32}``"""
    device = next(extractor.parameters()).device
    height, width = image.shape[:2]
    out: dict[int, torch.Tensor] = {}
    for k in turns:
        turned = turn_image(image, k)
        _, describe = extractor.sparse_maps(turned.permute(2, 0, 1)[None].to(device))
        moved = torch.as_tensor(turn_points(xy, k, width, height), dtype=torch.float32,
                                device=device)
        out[k] = describe(moved).cpu()
    return out
