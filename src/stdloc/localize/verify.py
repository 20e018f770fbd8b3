"""Pose verification: does the map, rendered at the estimated pose, look like the query?

RANSAC always returns *some* pose with *some* inliers: on a uniform-noise image, a photo of
another scene or a mirrored view, 12-30 of a few hundred matches agree with a chance pose
within a few pixels. An inlier count alone therefore cannot tell a true pose from a chance
one (on the demo room, 31 of 40 foreign photos passed a 12-inlier rule). What a chance pose
cannot fake is the whole image: rendered at a true pose, the map's feature field agrees with
the query's dense features pixel by pixel; at a chance pose it agrees no better than two
unrelated pixels do.

A mirrored view of a scene *with* near mirror symmetry (a façade of repeated arches, an object
symmetric about its axis) is not a chance pose: the map rendered at the mirrored position
agrees with it like a true query, and it is accepted (docs/tuning.md measures all 20 mirrored
herz-jesus-p25 photos accepted); only mirrored views of asymmetric scenes are rejected.

:func:`verify_pose` renders the map's features and opacity at the pose (features only, at the
sparse working resolution) and compares them with the query descriptors there:

* ``agreement``: the mean cosine between query and rendered features over the *evidence
  pixels*: pixels the map covers (rendered alpha >= ``min_alpha``) where the query has
  texture (local intensity standard deviation >= ``min_texture``; a uniform wall or a
  white/black background says nothing about the pose);
* ``chance``: the same mean with the rendered pixels randomly permuted among the evidence
  pixels (seeded): what unrelated pixels of this query and this render agree by;
* ``margin = agreement - chance`` and ``coverage``: the share of textured query pixels that
  are evidence pixels.

The pose is accepted when the evidence covers at least ``min_coverage`` of the textured
query and ``margin >= min_margin``. A query rolled against the map's views has features that
disagree with the map at its true pose (the features are not rotation invariant): given
``turned``, a pose the upright features do not pass is compared with the features of the
query turned by a quarter turn or more and turned back, and the best margin counts
(``Verification.turns``; the localizer's ``LocalizerConfig.query_turns``). ``confidence``
is ``margin`` mapped through a logistic calibrated on true and chance poses of several scenes
(``confidence_center``, ``confidence_scale``; see docs/tuning.md): about 0.5 at the
acceptance threshold, near 1 for true poses.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from stdloc.cameras import Camera
from stdloc.features.base import match_feature_resolution
from stdloc.gaussians import FeatureGaussians
from stdloc.jsonio import jsonable
from stdloc.render import render

__all__ = ["Verification", "VerifyConfig", "texture_mask", "verify_pose"]


@dataclass(frozen=True)
class VerifyConfig:
    """Settings of :func:`verify_pose` (defaults calibrated in docs/tuning.md).

    Attributes:
        enabled: verify poses at all (False: accept every PnP pose, the paper's behaviour).
        min_alpha: rendered pixels with lower accumulated opacity are not map content.
        min_texture: query pixels whose 5x5 intensity standard deviation (intensity in
            [0, 1]) is below this carry no evidence.
        min_coverage: the evidence pixels must be at least this share of the textured
            query pixels (a pose that shows the map in a corner of the query is no answer).
        min_margin: accept when ``agreement - chance`` reaches this.
        confidence_center: the margin at which the confidence is 0.5.
        confidence_scale: the logistic's scale (margin units).
        seed: seed of the permutation behind ``chance``.
        backend: render backend.
    """

    enabled: bool = True
    min_alpha: float = 0.5
    min_texture: float = 0.02
    min_coverage: float = 0.15
    min_margin: float = 0.15
    confidence_center: float = 0.15
    confidence_scale: float = 0.04
    seed: int = 0
    backend: str = "auto"

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


@dataclass(frozen=True)
class Verification:
    """The outcome of :func:`verify_pose`.

    Attributes:
        accepted: the pose passed.
        reason: why not ("" if accepted).
        agreement: mean query/render feature cosine over the evidence pixels.
        chance: the same with the rendered pixels permuted.
        margin: ``agreement - chance``.
        coverage: evidence pixels / textured query pixels.
        confidence: in [0, 1], logistic in ``margin``.
        num_evidence: number of evidence pixels (at the descriptor resolution).
        ms: time spent.
        turns: the quarter turns of the query whose features these figures are of: 0 for
            the upright query; ``k`` when only the query turned by ``k`` (its features
            turned back) agreed with the map (:attr:`LocalizerConfig.query_turns
            <stdloc.localize.config.LocalizerConfig.query_turns>`).
    """

    accepted: bool
    reason: str
    agreement: float
    chance: float
    margin: float
    coverage: float
    confidence: float
    num_evidence: int
    ms: float
    turns: int = 0

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready (:func:`stdloc.jsonio.jsonable`: non-finite values as None)."""
        return jsonable(dataclasses.asdict(self))


def texture_mask(image: torch.Tensor, size: tuple[int, int], min_std: float,
                 window: int = 5) -> torch.Tensor:
    """Pixels with local intensity variation, at a feature-map size.

    Args:
        image: RGB in [0, 1]. # [H, W, 3]
        size: output ``(h, w)`` (e.g. the descriptor map's).
        min_std: threshold of the local standard deviation of the grey level.
        window: side of the square window.

    Returns:
        Textured pixels. # [h, w] bool
    """
    grey = image.float().mean(dim=-1)[None, None]  # [1, 1, H, W]
    pad = window // 2
    padded = F.pad(grey, (pad, pad, pad, pad), mode="replicate")
    mean = F.avg_pool2d(padded, window, 1)
    sq = F.avg_pool2d(padded * padded, window, 1)
    std = (sq - mean * mean).clamp_min(0.0).sqrt()
    if tuple(std.shape[-2:]) != tuple(size):
        std = F.adaptive_max_pool2d(std, size)
    return std[0, 0] >= min_std


def _confidence(margin: float, config: VerifyConfig) -> float:
    if not math.isfinite(margin):
        return 0.0
    z = (margin - config.confidence_center) / config.confidence_scale
    return float(1.0 / (1.0 + math.exp(-max(min(z, 50.0), -50.0))))


@torch.no_grad()
def verify_pose(gaussians: FeatureGaussians, descriptors: torch.Tensor, stride: int,
                image: torch.Tensor, camera: Camera, w2c: np.ndarray,
                config: VerifyConfig = VerifyConfig(),
                textured: torch.Tensor | None = None,
                feature_decoder: torch.Tensor | None = None,
                turned: Callable[[], Sequence[tuple[int, torch.Tensor]]] | None = None
                ) -> Verification:
    """Check a pose against the whole query (module docstring).

    Args:
        gaussians: the map.
        descriptors: the query's L2-normalised descriptors at ``camera``'s resolution. # [D, h, w]
        stride: image pixels per descriptor pixel.
        image: the query at ``camera``'s resolution, RGB in [0, 1]. # [H, W, 3]
        camera: intrinsics at that resolution (pose ignored).
        w2c: the pose to check. # [4, 4]
        config: thresholds.
        textured: the query's :func:`texture_mask` at ``(h, w)`` if already computed
            (else computed here from ``image``). # [h, w] bool
        feature_decoder: the decoder of a low-dimensional map (:func:`stdloc.render.render`).
            # [D, d]
        turned: called only when the upright ``descriptors`` fall short of the margin: the
            query's descriptors with the image turned by ``k`` quarter turns and turned back
            into the query's frame, ``[(k, # [D, h, w])]``; the best margin of all counts
            (the map is rendered once).

    Returns:
        The :class:`Verification`.
    """
    t0 = time.perf_counter()
    D, h, w = descriptors.shape
    out = render(gaussians, camera.with_pose(np.asarray(w2c, np.float64)),
                 backend=config.backend, render_features=True, normalize_features=True,
                 render_rgb=False, feature_decoder=feature_decoder)
    feats = match_feature_resolution(out.features, stride, (h, w))  # [h, w, D]
    alpha = out.alpha
    if stride != 1:
        alpha = F.avg_pool2d(alpha[None, None], stride, stride, ceil_mode=True)[0, 0]
    covered = alpha >= config.min_alpha
    if textured is None:
        textured = texture_mask(image.to(alpha.device), (h, w), config.min_texture)
    textured = textured.to(alpha.device)
    evidence = covered & textured
    n_tex, n_ev = int(textured.sum()), int(evidence.sum())

    def result(accepted: bool, reason: str, agreement: float = math.nan,
               chance: float = math.nan, turns: int = 0) -> Verification:
        margin = agreement - chance
        conf = _confidence(margin, config) if accepted or math.isfinite(margin) else 0.0
        return Verification(accepted, reason, agreement, chance, margin,
                            n_ev / max(n_tex, 1), conf, n_ev,
                            1e3 * (time.perf_counter() - t0), turns)

    if n_tex == 0:
        return result(False, "the query has no texture to verify a pose against")
    coverage = n_ev / n_tex
    if n_ev < 16 or coverage < config.min_coverage:
        return result(False, f"at the estimated pose the map covers {100 * coverage:.0f} % of "
                             f"the query's textured pixels (need "
                             f"{100 * config.min_coverage:.0f} %)")
    r = feats[evidence].float()  # [E, D]
    perm = torch.randperm(n_ev, generator=torch.Generator().manual_seed(config.seed))
    best = (0, *_agreement(descriptors, evidence, r, perm))
    if best[1] - best[2] < config.min_margin and turned is not None:
        for k, desc in turned():
            if tuple(desc.shape[1:]) != (h, w):  # a stride that does not divide the size
                desc = F.normalize(F.interpolate(desc[None].float(), size=(h, w),
                                                 mode="bilinear", align_corners=False)[0], dim=0)
            candidate = (k, *_agreement(desc, evidence, r, perm))
            if candidate[1] - candidate[2] > best[1] - best[2]:
                best = candidate
    turns, agreement, chance = best
    margin = agreement - chance
    if margin < config.min_margin:
        return result(False, f"the map rendered at the estimated pose does not match the "
                             f"query (feature agreement {agreement:.2f}, chance {chance:.2f}: "
                             f"margin {margin:.2f} < {config.min_margin:.2f})",
                      agreement, chance, turns)
    return result(True, "", agreement, chance, turns)


def _agreement(descriptors: torch.Tensor, evidence: torch.Tensor, rendered: torch.Tensor,
               perm: torch.Tensor) -> tuple[float, float]:
    """``(agreement, chance)``: the mean cosine of the query's ``descriptors`` # [D, h, w]
    and the ``rendered`` features # [E, D] over the ``evidence`` pixels # [h, w], and with
    the rendered pixels permuted by ``perm`` # [E]."""
    q = descriptors.permute(1, 2, 0)[evidence.to(descriptors.device)].float()  # [E, D]
    r = rendered.to(q.device)
    return float((q * r).sum(-1).mean()), float((q * r[perm.to(q.device)]).sum(-1).mean())
