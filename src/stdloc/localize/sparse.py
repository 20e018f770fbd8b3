"""The sparse stage: detector keypoints -> landmark matches -> PnP-RANSAC (paper Sec. 3.4).

Given the query's dense descriptor map, keypoints come from the scene-specific detector
(:class:`stdloc.detector.SceneDetector`; or, for the ablation, the extractor's own score map
with the same NMS and top-k). Each keypoint's descriptor is compared with every landmark
feature by cosine similarity; its match is the most similar landmark (``"top1"``, the paper)
or only a mutual nearest neighbour (``"mnn"``). The 2D keypoint / 3D landmark-centre pairs go
to PoseLib's absolute-pose RANSAC (:func:`stdloc.localize.pnp.estimate_absolute_pose`, paper
settings: 12 px, success probability 0.99999, 1,000-100,000 iterations, PoseLib's own
refinement).

Resolution: the paper's pixel settings (NMS radius 4, RANSAC threshold 12 px) are meant for
images of about 640 px. With ``reference_longest_edge=640`` (default) both scale with the query
resolution: at 160 px the radius is 1 and the threshold 3 px (on the synthetic room at 160 px
radius 4 / 12 px give a (5 cm, 5 deg) recall of 60 %, radius 1 / 3 px 90-100 %). With
``reference_longest_edge=None`` they are used as given (the paper's setting at any size).

The camera passed here must be the query camera *at the resolution the descriptors were
extracted from* (``descriptors`` is ``ceil(H / stride) x ceil(W / stride)``); keypoints are
expressed in its pixel coordinates.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from stdloc.cameras import Camera
from stdloc.configs import check_choice
from stdloc.detector import Keypoints, SceneDetector, nms_topk, sample_descriptors
from stdloc.device import synchronize
from stdloc.localize.matching import mutual_nearest_neighbours, top1
from stdloc.localize.pnp import (
    PoseEstimate,
    RansacConfig,
    estimate_absolute_pose,
    with_nested_ransac,
)
from stdloc.tensor_ops import as_batch, parabola_vertex

__all__ = ["SparseConfig", "SparseResult", "keypoint_source", "localize_sparse",
           "match_landmarks", "refine_keypoints"]


@dataclass(frozen=True)
class SparseConfig:
    """Settings of the sparse stage.

    Attributes:
        keypoints: ``"auto"`` (default: the scene-specific detector when the map has one,
            else the extractor's keypoints), ``"scene"`` (the scene-specific detector, paper)
            or ``"extractor"`` (the extractor's own score map: the "generic detector" of the
            ablation).
        matching: ``"top1"`` (paper) or ``"mnn"`` (mutual nearest neighbours).
        min_similarity: matches below this cosine are dropped (None: keep all).
        max_keypoints: keypoints used, by score (None: the detector's own setting, 2,048).
        nms_radius: NMS radius for ``keypoints="extractor"`` (the scene detector uses its own).
        ransac: PnP-RANSAC settings (paper: 12 px, 0.99999, 1,000-100,000 iterations; stdloc
            also asks for 8 inliers). The floor only saves work: chance poses get 8-15
            inliers on noise and foreign photos, and the Localizer's verification
            (:mod:`stdloc.localize.verify`) is what rejects them. 12 (the earlier floor)
            stopped 2 of 20 object-on-white queries with ALIKE-t at 9 and 11 inliers of
            41-49 matches (8 localized them within 1 cm); with 8 no negative of 100 per
            map was accepted on the demo room, the object and the temple-ring and
            herz-jesus-p25 maps beyond the mirrored views (docs/tuning.md).
        reference_longest_edge: image size the pixel settings are meant for (module
            docstring); None: no scaling.
        refine_radius: move each matched keypoint to the best-fitting pixel for its
            landmark within this radius, with sub-pixel precision (:func:`refine_keypoints`;
            0: the keypoint itself, as the paper). Default 2: on the synthetic room it halves
            the sparse median error (2.5 -> 1.1 cm, 0.88 -> 0.41 deg) and lifts the (5 cm,
            5 deg) recall from 90 % to 100 %.
    """

    keypoints: str = "auto"
    matching: str = "top1"
    min_similarity: float | None = None
    max_keypoints: int | None = None
    nms_radius: int = 4
    ransac: RansacConfig = field(default_factory=lambda: RansacConfig(min_inliers=8))
    reference_longest_edge: int | None = 640
    refine_radius: int = 2

    def __post_init__(self) -> None:
        check_choice("SparseConfig.keypoints", self.keypoints, ("auto", "scene", "extractor"))
        check_choice("SparseConfig.matching", self.matching, ("top1", "mnn"))

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def scaled(self, longest_edge: int) -> tuple[float, float]:
        """``(scale, ransac threshold in px)`` for a query of this longest edge."""
        if self.reference_longest_edge is None:
            return 1.0, self.ransac.max_reproj_error
        scale = longest_edge / self.reference_longest_edge
        return scale, max(1.0, self.ransac.max_reproj_error * scale)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> SparseConfig:
        """Inverse of :meth:`to_dict`; unknown keys (also in ``ransac``) raise ``ValueError``."""
        return with_nested_ransac(cls, data)


@dataclass(frozen=True, eq=False)
class SparseResult:
    """Output of :func:`localize_sparse`.

    Attributes:
        pose: the PnP estimate (``pose.w2c`` is None when it failed).
        keypoints: the query keypoints.
        match_keypoints: keypoint index of each match. # [M] int64
        match_landmarks: landmark index of each match. # [M] int64
        similarities: cosine of each match. # [M]
        timing_ms: ``detector``, ``sparse_matching``, ``sparse_pnp``.
    """

    pose: PoseEstimate
    keypoints: Keypoints
    match_keypoints: np.ndarray
    match_landmarks: np.ndarray
    similarities: np.ndarray
    timing_ms: dict[str, float]

    @property
    def success(self) -> bool:
        return self.pose.success


def match_landmarks(query: torch.Tensor, landmarks: torch.Tensor, method: str = "top1",
                    min_similarity: float | None = None
                    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Match keypoint descriptors to landmark features by cosine similarity.

    Args:
        query: L2-normalised keypoint descriptors. # [K, D]
        landmarks: L2-normalised landmark features. # [L, D]
        method: ``"top1"`` or ``"mnn"``.
        min_similarity: drop matches below this cosine.

    Returns:
        ``(query_idx, landmark_idx, similarity)``, each # [M].
    """
    if len(query) == 0 or len(landmarks) == 0:
        empty = torch.zeros(0, dtype=torch.long, device=query.device)
        return empty, empty, torch.zeros(0, device=query.device)
    sim = query @ landmarks.T  # [K, L]
    if method == "top1":
        lm, best = top1(sim)
        qi = torch.arange(len(query), device=query.device)
    else:
        qi, lm = mutual_nearest_neighbours(sim)
        best = sim[qi, lm]
    if min_similarity is not None:
        keep = best >= min_similarity
        qi, lm, best = qi[keep], lm[keep], best[keep]
    return qi, lm, best


def keypoint_source(config: SparseConfig, detector: SceneDetector | None) -> str:
    """Where the sparse stage's keypoints come from: ``"scene"`` (the scene-specific
    detector) or ``"extractor"`` (the extractor's score map), resolving ``"auto"``."""
    if config.keypoints == "auto":
        return "scene" if detector is not None else "extractor"
    return config.keypoints


def _keypoints(descriptors: torch.Tensor, stride: int, detector: SceneDetector | None,
               score_map: torch.Tensor | None, config: SparseConfig,
               scale: float = 1.0, mask: torch.Tensor | None = None) -> Keypoints:
    """Keypoints from the scene detector or the extractor's score map (NMS radius x scale),
    only where ``mask`` # [h', w'] bool (any size; nearest-resized) allows."""
    if keypoint_source(config, detector) == "scene":
        if detector is None:
            raise ValueError("SparseConfig.keypoints='scene' needs the scene-specific detector "
                             "(the map's detector.pt)")
        heat = detector.heatmap(as_batch(descriptors))[0, 0]
        radius, k = detector.config.nms_radius, detector.config.max_keypoints
        threshold = detector.config.score_threshold
        score_stride = stride
    else:
        if score_map is None:
            which = ("'extractor'" if config.keypoints == "extractor"
                     else "'auto' without a scene detector takes the extractor's keypoints and")
            raise ValueError(f"SparseConfig.keypoints={which} needs the extractor's score "
                             "map, and this extractor has none")
        heat = score_map
        radius, k, threshold = config.nms_radius, 2048, 0.0
        score_stride = round(stride * descriptors.shape[-1] / score_map.shape[-1])
    if config.max_keypoints is not None:
        k = config.max_keypoints
    radius = max(1, round(radius * scale)) if radius > 0 else 0
    if mask is not None:
        if tuple(mask.shape) != tuple(heat.shape):
            mask = torch.nn.functional.interpolate(mask[None, None].float(),
                                                   size=tuple(heat.shape),
                                                   mode="nearest-exact")[0, 0] > 0.5
        heat = torch.where(mask.to(heat.device), heat, torch.zeros_like(heat))
    kp = nms_topk(heat, radius, k, threshold, score_stride)
    if score_stride != stride:  # score map finer than the descriptors: index the coarse map
        ij = (kp.xy / stride).floor().long()
        ij = torch.stack([ij[:, 1].clamp(0, descriptors.shape[1] - 1),
                          ij[:, 0].clamp(0, descriptors.shape[2] - 1)], dim=1)
        kp = Keypoints(kp.xy, ij, kp.scores)
    return kp


def refine_keypoints(descriptors: torch.Tensor, ij: torch.Tensor, targets: torch.Tensor,
                     radius: int, stride: int = 1, xy: torch.Tensor | None = None
                     ) -> torch.Tensor:
    """Move each matched keypoint to where its landmark's feature fits best nearby.

    Within the ``(2 radius + 1)^2`` feature pixels around a keypoint, the pixel whose
    descriptor is most similar to the matched landmark's feature wins; a 1D parabola through
    the similarities of its neighbours along x and y gives the sub-pixel position. The
    keypoint moves by that displacement (in image pixels: feature pixels x ``stride``).

    Args:
        descriptors: query descriptor map. # [D, h, w]
        ij: keypoint feature-map indices (row, column). # [M, 2] int64
        targets: the matched landmark features. # [M, D]
        radius: search radius in feature pixels (0: no change).
        stride: image pixels per feature pixel.
        xy: the keypoints' image coordinates (default: their feature-pixel centres). # [M, 2]

    Returns:
        Image coordinates (pixel centres at +0.5). # [M, 2]
    """
    centers = (ij.flip(1).float() + 0.5) * stride if xy is None else xy.float()
    if radius <= 0 or len(ij) == 0:
        return centers
    D, h, w = descriptors.shape
    r = radius + 1  # one extra ring for the parabola
    offs = torch.arange(-r, r + 1, device=ij.device)
    rows = (ij[:, :1] + offs[None]).clamp(0, h - 1)  # [M, S]
    cols = (ij[:, 1:] + offs[None]).clamp(0, w - 1)  # [M, S]
    # gathered channels-last: whole descriptors per pixel (fast for channels-last maps)
    patch = descriptors.permute(1, 2, 0)[rows[:, :, None], cols[:, None, :]]  # [M, S, S, D]
    sim = torch.einsum("myxd,md->myx", patch.float(), targets.float())  # [M, S, S]
    inner = sim[:, 1:-1, 1:-1]
    best = inner.flatten(1).argmax(dim=1)
    S = inner.shape[-1]
    by, bx = best // S + 1, best % S + 1
    m = torch.arange(len(ij), device=ij.device)

    dx = parabola_vertex(sim[m, by, bx - 1], sim[m, by, bx], sim[m, by, bx + 1], 1e-6)
    dy = parabola_vertex(sim[m, by - 1, bx], sim[m, by, bx], sim[m, by + 1, bx], 1e-6)
    shift_row = rows[m, by].float() + dy - ij[:, 0].float()
    shift_col = cols[m, bx].float() + dx - ij[:, 1].float()
    return centers + torch.stack([shift_col, shift_row], dim=1) * stride


@torch.no_grad()
def localize_sparse(descriptors: torch.Tensor, stride: int, camera: Camera,
                    landmark_features: torch.Tensor, landmark_positions: np.ndarray,
                    config: SparseConfig = SparseConfig(), *,
                    detector: SceneDetector | None = None,
                    score_map: torch.Tensor | None = None,
                    keypoint_mask: torch.Tensor | None = None) -> SparseResult:
    """Estimate a query pose from its descriptor map and the map's landmarks.

    Args:
        descriptors: the query's L2-normalised descriptor map. # [D, h, w]
        stride: image pixels per descriptor pixel.
        camera: query intrinsics at the extraction resolution (pose ignored).
        landmark_features: L2-normalised landmark features. # [L, D]
        landmark_positions: landmark centres in the world frame. # [L, 3]
        config: the stage settings.
        detector: the scene-specific detector (``keypoints="scene"``, or ``"auto"`` with one).
        score_map: the extractor's score map (``keypoints="extractor"``, or ``"auto"``
            without a detector). # [hs, ws]
        keypoint_mask: where keypoints may lie (e.g. the query's textured pixels; None:
            anywhere). # [h', w'] bool

    Returns:
        The :class:`SparseResult`; ``result.pose.success`` is False (with a reason and no
        pose) when it cannot localize.
    """
    h, w = descriptors.shape[1:]
    if (h, w) != (-(-camera.height // stride), -(-camera.width // stride)):
        raise ValueError(f"descriptor map {h}x{w} (rows x cols) does not fit a "
                         f"{camera.width}x{camera.height} camera at stride {stride}")
    scale, threshold = config.scaled(max(camera.width, camera.height))
    t0 = time.perf_counter()
    kp = _keypoints(descriptors, stride, detector, score_map, config, scale, keypoint_mask)
    synchronize(descriptors.device)
    t1 = time.perf_counter()
    qdesc = sample_descriptors(descriptors, kp.ij)
    qi, li, sim = match_landmarks(qdesc, landmark_features.to(qdesc.device), config.matching,
                                  config.min_similarity)
    synchronize(descriptors.device)
    t2 = time.perf_counter()
    if config.refine_radius > 0:
        xy = refine_keypoints(descriptors, kp.ij[qi], landmark_features.to(qdesc.device)[li],
                              config.refine_radius, stride, kp.xy[qi])
    else:
        xy = kp.xy[qi]
    pts2d = xy.double().cpu().numpy()
    pts3d = np.asarray(landmark_positions, np.float64)[li.cpu().numpy()]
    ransac = dataclasses.replace(config.ransac, max_reproj_error=threshold)
    pose = estimate_absolute_pose(pts2d, pts3d, camera, ransac)
    t3 = time.perf_counter()
    return SparseResult(
        pose=pose, keypoints=kp, match_keypoints=qi.cpu().numpy(),
        match_landmarks=li.cpu().numpy(), similarities=sim.cpu().numpy(),
        timing_ms={"detector": 1e3 * (t1 - t0), "sparse_matching": 1e3 * (t2 - t1),
                   "sparse_pnp": 1e3 * (t3 - t2)})
