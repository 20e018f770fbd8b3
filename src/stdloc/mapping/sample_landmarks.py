"""Matching-oriented landmark sampling: ``stdloc map`` stage 2 (paper Sec. 3.2, algorithm 1).

Every Gaussian gets a *matching score*: the mean cosine similarity between its (normalised)
feature and the extractor's feature, bilinearly sampled at its projected centre, over the
training images in which it is visible. Visible means: in front of the camera, projected
inside the image, on a pixel the map covers (rendered alpha > ``alpha_threshold``) and not
occluded: its camera depth is at most the rendered (expected) depth times
``1 + depth_tolerance``. Gaussians never visible get no score and are never landmarks.

Sampling then picks ``num_anchors`` anchors (random sampling, ``"random"``, the paper's
default; or farthest-point sampling, ``"fps"``), finds each anchor's ``k`` nearest Gaussians in
3D (scipy's cKDTree) and keeps the best-scoring one ("matching-oriented", MO); duplicates are
removed. With ``matching_oriented=False`` the anchors themselves are the landmarks (the plain
RS / FPS rows of the paper's ablation).

Landmark features: the paper matches query keypoints against the landmark Gaussians' own
(normalised) features (``feature_source="gaussian"``, the default). ``"observed"`` stores
instead the normalised mean of the extracted training features sampled at the landmark's
projections (the samples its score averages), which live in the query features' domain: on
the synthetic room they raise the fraction of correct keypoint-landmark matches from 18 % to
26 %, but the sparse recall did not change measurably (20 queries), so the paper's choice
stays the default.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from scipy.spatial import cKDTree

from stdloc.cameras import Camera
from stdloc.configs import ConfigDict, check_choice
from stdloc.device import to_numpy
from stdloc.gaussians import FeatureGaussians
from stdloc.geometry import project_points
from stdloc.landmarks import Landmarks
from stdloc.progress import progress_bar
from stdloc.render import render

__all__ = [
    "LandmarkConfig",
    "build_landmarks",
    "farthest_point_sampling",
    "landmark_stage_record",
    "matching_scores",
    "sample_landmarks",
    "visible_points",
]

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class LandmarkConfig(ConfigDict):
    """Settings of landmark sampling.

    Attributes:
        num_anchors: anchors sampled (paper: 16,384); clipped to the number of scored
            Gaussians for small maps.
        k: nearest Gaussians (in 3D, anchor included) searched per anchor (paper: 32).
        anchor_sampling: ``"random"`` (paper) or ``"fps"`` (farthest-point sampling).
        matching_oriented: keep the best-scoring of the k neighbours (paper); ``False`` keeps
            the anchor (plain RS / FPS).
        alpha_threshold: rendered alpha a visible Gaussian's pixel needs.
        depth_tolerance: relative slack of the occlusion test against rendered depth.
        min_views: views a Gaussian must be visible in to get a score.
        backend: render backend of the visibility test.
        feature_source: ``"gaussian"`` (paper, default: the Gaussian's feature) or
            ``"observed"`` (mean extracted feature at the landmark's projections).
        seed: seed of the anchor sampling.
    """

    num_anchors: int = 16_384
    k: int = 32
    anchor_sampling: str = "random"
    matching_oriented: bool = True
    alpha_threshold: float = 0.5
    depth_tolerance: float = 0.03
    min_views: int = 1
    backend: str = "auto"
    feature_source: str = "gaussian"
    seed: int = 0

    def __post_init__(self) -> None:
        check_choice("LandmarkConfig.feature_source", self.feature_source,
                     ("observed", "gaussian"))
        check_choice("LandmarkConfig.anchor_sampling", self.anchor_sampling, ("random", "fps"))
        if self.num_anchors <= 0 or self.k <= 0 or self.min_views <= 0:
            raise ValueError(f"LandmarkConfig: num_anchors, k and min_views must be > 0, got "
                             f"{self.num_anchors}, {self.k}, {self.min_views}")




def visible_points(points: torch.Tensor, camera: Camera, depth: torch.Tensor,
                   alpha: torch.Tensor, *, alpha_threshold: float = 0.5,
                   depth_tolerance: float = 0.03) -> tuple[torch.Tensor, torch.Tensor]:
    """Which points a rendered view sees, tested against its rendered depth and alpha.

    Args:
        points: world points. # [N, 3]
        camera: the view (K at the size of ``depth``).
        depth: rendered expected depth. # [H, W]
        alpha: rendered alpha. # [H, W]
        alpha_threshold: coverage a visible point's pixel needs.
        depth_tolerance: a point is occluded if its depth exceeds the rendered depth times
            ``1 + depth_tolerance``.

    Returns:
        ``(visible, uv)``: mask # [N] bool and continuous pixel coordinates # [N, 2].
    """
    H, W = depth.shape
    K = torch.as_tensor(camera.K, dtype=points.dtype, device=points.device)
    w2c = torch.as_tensor(camera.w2c, dtype=points.dtype, device=points.device)
    uv, z = project_points(points, K, w2c)
    inside = (z > 1e-6) & (uv[:, 0] >= 0) & (uv[:, 0] < W) & (uv[:, 1] >= 0) & (uv[:, 1] < H)
    inside &= torch.isfinite(uv).all(dim=1)
    px = torch.zeros_like(uv, dtype=torch.long)
    px[inside] = uv[inside].floor().long()
    d = depth[px[:, 1], px[:, 0]]
    a = alpha[px[:, 1], px[:, 0]]
    visible = inside & (a > alpha_threshold) & (z <= d * (1.0 + depth_tolerance))
    return visible, uv


def _sample_features(target: torch.Tensor, uv: torch.Tensor, stride: int) -> torch.Tensor:
    """Bilinear samples of a feature map at image coordinates, normalised.

    Args:
        target: feature map. # [h, w, D]
        uv: continuous image coordinates. # [M, 2]
        stride: image pixels per feature pixel.

    Returns:
        # [M, D]
    """
    h, w, _ = target.shape
    grid = torch.stack([uv[:, 0] / (stride * w), uv[:, 1] / (stride * h)], dim=1) * 2 - 1
    fmap = target.permute(2, 0, 1)[None].float()  # [1, D, h, w]
    samples = F.grid_sample(fmap, grid[None, None].float(), mode="bilinear",
                            padding_mode="border", align_corners=False)  # [1, D, 1, M]
    return F.normalize(samples[0, :, 0].T, dim=1)


@torch.no_grad()
def matching_scores(gaussians: FeatureGaussians, cameras: Sequence[Camera],
                    targets: Sequence[torch.Tensor], stride: int, config: LandmarkConfig,
                    progress: bool = False
                    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Each Gaussian's mean cosine to the extracted features where it is visible.

    Args:
        gaussians: the map.
        cameras: training views at the working resolution.
        targets: their extracted feature maps. # [h, w, D] each
        stride: the extractor's stride.
        config: visibility settings.
        progress: show a progress bar.

    Returns:
        ``(scores, counts, observed)``: mean cosine (NaN where seen in fewer than
        ``min_views`` views) # [N], the number of views each Gaussian is visible in # [N]
        int64, and the normalised mean of the sampled features (0 where never seen) # [N, D].
    """
    means = gaussians.means.detach().float()
    feats = F.normalize(gaussians.features.detach().float(), dim=1)
    total = torch.zeros(len(gaussians), dtype=torch.float64, device=feats.device)
    counts = torch.zeros(len(gaussians), dtype=torch.int64, device=feats.device)
    observed = torch.zeros_like(feats)
    if len(cameras) != len(targets):
        raise ValueError(f"matching_scores: {len(cameras)} cameras but {len(targets)} targets")
    # one target at a time: a FeatureTargets reads each map from disk when indexed
    for cam, target in progress_bar(zip(cameras, targets, strict=True), total=len(cameras),
                            desc="landmark scores", enabled=progress, leave=False):
        out = render(gaussians, cam, backend=config.backend, render_features=False)
        visible, uv = visible_points(means, cam, out.depth, out.alpha,
                                     alpha_threshold=config.alpha_threshold,
                                     depth_tolerance=config.depth_tolerance)
        idx = visible.nonzero()[:, 0]
        if len(idx) == 0:
            continue
        sampled = _sample_features(target.to(uv.device), uv[idx], stride)
        total[idx] += (sampled * feats[idx]).sum(dim=1).double()
        observed[idx] += sampled
        counts[idx] += 1
    total, counts = total.cpu(), counts.cpu()  # the sampling runs on the CPU (numpy, seeds)
    scores = torch.full((len(gaussians),), float("nan"), dtype=torch.float32)
    ok = counts >= config.min_views
    scores[ok] = (total[ok] / counts[ok]).float()
    return scores, counts, F.normalize(observed, dim=1).cpu()


def farthest_point_sampling(points: np.ndarray, num: int, rng: np.random.Generator) -> np.ndarray:
    """Indices of ``num`` points picked greedily farthest from those already picked.

    Args:
        points: # [N, 3]
        num: how many (<= N).
        rng: picks the first point.

    Returns:
        # [num] int64
    """
    xs, ys, zs = (np.ascontiguousarray(points[:, i], np.float64) for i in range(3))
    n = len(xs)
    picked = np.empty(num, dtype=np.int64)
    picked[0] = int(rng.integers(n))
    dist = np.full(n, np.inf)
    d = np.empty(n)
    for i in range(1, num):
        j = picked[i - 1]
        # one squared distance per axis, in place (a [N, 3] reduction per step is 50x slower)
        np.subtract(xs, xs[j], out=d)
        np.square(d, out=d)
        acc = d.copy()
        np.subtract(ys, ys[j], out=d)
        acc += np.square(d, out=d)
        np.subtract(zs, zs[j], out=d)
        acc += np.square(d, out=d)
        np.minimum(dist, acc, out=dist)
        picked[i] = int(np.argmax(dist))
    return picked


def sample_landmarks(gaussians: FeatureGaussians, scores: torch.Tensor,
                     config: LandmarkConfig,
                     observed: torch.Tensor | None = None) -> Landmarks:
    """Anchors (random or FPS) -> best-scoring of k nearest Gaussians -> unique landmarks.

    Only Gaussians with a score (visible in ``min_views`` views) take part.

    Args:
        gaussians: the map.
        scores: matching scores, NaN for unscored Gaussians. # [N]
        config: the sampling settings.
        observed: mean observed features (:func:`matching_scores`), needed when
            ``config.feature_source == "observed"``. # [N, D]

    Returns:
        The landmarks, sorted by Gaussian index.

    Raises:
        ValueError: no Gaussian has a score.
    """
    score_np = to_numpy(scores)
    scored = np.nonzero(np.isfinite(score_np))[0]
    if len(scored) == 0:
        raise ValueError("no Gaussian is visible in any training view; cannot sample landmarks "
                         "(check the map and the training cameras)")
    means = gaussians.means.detach().double().cpu().numpy()[scored]
    score_np = score_np[scored]
    rng = np.random.default_rng(config.seed)
    num = min(config.num_anchors, len(scored))
    if config.anchor_sampling == "random":
        anchors = rng.choice(len(scored), size=num, replace=False)
    else:
        anchors = farthest_point_sampling(means, num, rng)
    if config.matching_oriented:
        k = min(config.k, len(scored))
        _, nn_idx = cKDTree(means).query(means[anchors], k=k)
        nn_idx = nn_idx.reshape(num, k)
        best = nn_idx[np.arange(num), np.argmax(score_np[nn_idx], axis=1)]
    else:
        best = anchors
    local = np.unique(best)
    idx = scored[local]
    if config.feature_source == "observed":
        if observed is None:
            raise ValueError("feature_source='observed' needs the observed features")
        feats = observed[torch.from_numpy(idx)]
    else:
        feats = F.normalize(gaussians.features.detach().float()[torch.from_numpy(idx)], dim=1)
    logger.info("landmarks: %d unique of %d anchors (%s%s, k=%d) from %d scored Gaussians",
                len(idx), num, config.anchor_sampling, "+MO" if config.matching_oriented else "",
                config.k, len(scored))
    return Landmarks(indices=idx.astype(np.int64),
                     positions=means[local].astype(np.float32),
                     features=feats.cpu().numpy(), scores=score_np[local].astype(np.float32),
                     config=config.to_dict())


def landmark_stage_record(landmarks: Landmarks, counts: torch.Tensor, seconds: float,
                          file: str) -> dict[str, Any]:
    """The ``stages.landmarks`` entry of map.json."""
    return {
        "status": "complete",
        "file": file,
        "num_landmarks": len(landmarks),
        "config": dict(landmarks.config),
        "metrics": {
            "num_scored_gaussians": int((counts > 0).sum()),
            "mean_landmark_score": float(np.mean(landmarks.scores)) if len(landmarks) else None,
            "seconds": seconds,
        },
    }


def build_landmarks(gaussians: FeatureGaussians, cameras: Sequence[Camera],
                    targets: Sequence[torch.Tensor], stride: int, config: LandmarkConfig,
                    progress: bool = False) -> tuple[Landmarks, dict[str, Any]]:
    """Scores + sampling in one call; returns the landmarks and their stage record (no file)."""
    t0 = time.perf_counter()
    scores, counts, observed = matching_scores(gaussians, cameras, targets, stride, config,
                                               progress)
    landmarks = sample_landmarks(gaussians, scores, config, observed)
    record = landmark_stage_record(landmarks, counts, time.perf_counter() - t0,
                                   "landmarks.npz")
    return landmarks, record
