"""What a localization returns (:class:`LocalizationResult`, and its JSON form), and the
state of one query through the stages that makes it (:class:`QueryState`)."""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from stdloc.cameras import Camera
from stdloc.features.keypoints import SparseFeatures
from stdloc.geometry import rotmat_to_quat
from stdloc.localize.cancel import StopCheck
from stdloc.localize.dense import DenseResult
from stdloc.localize.photos import MatchMemo, PhotoResult
from stdloc.localize.sparse import SparseResult
from stdloc.localize.verify import Verification

__all__ = ["LocalizationResult", "QueryState", "photo_succeeded", "untracked_reason"]


@dataclass(frozen=True, eq=False)
class LocalizationResult:
    """The pose of one query and how it was found.

    Attributes:
        success: a pose was found and verified: the photo refinement's, the dense stage's or
            the sparse stage's, the first of them that verification accepted.
        reason: why not ("" on success).
        w2c: final world-to-camera pose, None on failure. # [4, 4]
        sparse: the sparse stage (None in tracking mode, and on a chunk of a chunked map
            whose routed photos gave a verified pose before it ran,
            :attr:`~stdloc.localize.config.RoutingConfig.photos_first`).
        dense: the dense stage (None if disabled or not run).
        timing_ms: :data:`TIMING_KEYS` -> milliseconds.
        verification: the check of the final pose (None if no stage gave a pose or
            verification is disabled).
        mode: ``"full"`` (from the sparse stage, from the photos retrieved by descriptors
            when it fails, or from a chunked map's routed photos) or ``"tracking"`` (the
            photo refinement or the dense stage from a prior; ``sparse`` is None).
        photo: the photo refinement (None if the map has no photos or it is disabled).
        chunk: the chunk of a chunked map (:mod:`stdloc.chunkmap`) the pose was found in
            (on failure: the first chunk tried); None on an ordinary map.
    """

    success: bool
    reason: str
    w2c: np.ndarray | None
    sparse: SparseResult | None
    dense: DenseResult | None
    timing_ms: dict[str, float]
    verification: Verification | None = None
    mode: str = "full"
    photo: PhotoResult | None = None
    chunk: str | None = None

    @property
    def confidence(self) -> float:
        """In [0, 1]: the verification's confidence (0 on failure, 1 if not verified)."""
        if not self.success:
            return 0.0
        return 1.0 if self.verification is None else self.verification.confidence

    @property
    def sparse_w2c(self) -> np.ndarray | None:
        """The sparse stage's pose (None if it did not run or failed)."""
        return None if self.sparse is None else self.sparse.pose.w2c

    @property
    def num_inliers(self) -> int:
        """PnP inliers of the stage that gave the pose (photo refinement, dense, sparse)."""
        if self.photo is not None and self.photo.success:
            return self.photo.num_inliers
        if self.dense is not None and self.dense.refined:
            return self.dense.num_inliers
        return 0 if self.sparse is None else self.sparse.pose.num_inliers

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready summary: pose (4x4, wxyz quaternion + translation), inliers, timings."""
        out: dict[str, Any] = {"success": self.success, "reason": self.reason,
                               "mode": self.mode, "confidence": self.confidence,
                               **_pose_dict(self.w2c), "sparse": None,
                               "timing_ms": dict(self.timing_ms)}
        if self.sparse is not None:
            out["sparse"] = {"success": self.sparse.pose.success,
                             "reason": self.sparse.pose.reason,
                             "num_keypoints": len(self.sparse.keypoints),
                             "num_matches": int(len(self.sparse.match_landmarks)),
                             "num_inliers": self.sparse.pose.num_inliers,
                             **_pose_dict(self.sparse.pose.w2c)}
        if self.dense is not None:
            out["dense"] = self.dense.to_dict()
        if self.photo is not None:
            out["photo"] = self.photo.to_dict()
        if self.verification is not None:
            out["verification"] = self.verification.to_dict()
        out["num_inliers"] = self.num_inliers
        if self.chunk is not None:
            out["chunk"] = self.chunk
        return out


def _pose_dict(w2c: np.ndarray | None) -> dict[str, Any]:
    if w2c is None:
        return {"w2c": None, "quaternion_wxyz": None, "translation": None}
    return {"w2c": np.asarray(w2c).tolist(),
            "quaternion_wxyz": rotmat_to_quat(np.asarray(w2c)[:3, :3]).tolist(),
            "translation": np.asarray(w2c)[:3, 3].tolist()}


@dataclass
class QueryState:
    """One query's state through the stages of :meth:`~stdloc.localize.Localizer.localize`,
    and the result it makes."""

    img: torch.Tensor  # the preprocessed image # [H, W, 3]
    camera: Camera  # its intrinsics at its own size
    cam_s: Camera  # at the sparse working resolution
    img_s: torch.Tensor  # the image there # [h, w, 3]
    desc: torch.Tensor  # its dense features # [D, hd, wd]
    scores: torch.Tensor | None  # the extractor's score map # [hs, ws]
    textured: torch.Tensor | None  # verification's texture mask # [hd, wd]
    prior: np.ndarray | None  # the tracking prior # [4, 4]
    should_stop: StopCheck | None
    timing: dict[str, float]
    t_start: float
    sparse: SparseResult | None = None
    dense: DenseResult | None = None
    photo: PhotoResult | None = None
    #: the query's keypoints at the photos' resolution (detected by the photo refinement, or
    #: given by a chunked map's routing, which detected them already)
    photo_query: SparseFeatures | None = None
    #: the query's matches with the photos its photo refinements met (reused by a later one)
    photo_matches: MatchMemo = field(default_factory=dict)
    #: ``photo_query`` described turned by each of ``LocalizerConfig.query_turns``, with its
    #: matches with the photos met so far: ``{k: (features, memo)}``; made when first needed
    turned_photo_queries: dict[int, tuple[SparseFeatures, MatchMemo]] | None = None
    #: the query's dense features with the image turned by ``k`` quarter turns and turned
    #: back, for verification; computed when first needed ``[(k, # [D, hd, wd])]``
    turned_desc: list[tuple[int, torch.Tensor]] | None = None

    @property
    def tracking(self) -> bool:
        return self.prior is not None

    def result(self, success: bool, reason: str, w2c: np.ndarray | None,
               verification: Verification | None = None) -> LocalizationResult:
        self.timing["total"] = 1e3 * (time.perf_counter() - self.t_start)
        return LocalizationResult(success, reason, w2c, self.sparse, self.dense, self.timing,
                                  verification, "tracking" if self.tracking else "full",
                                  self.photo)


def photo_succeeded(photo: PhotoResult | None) -> bool:
    """The photo refinement ran and gave a pose."""
    return photo is not None and photo.success


def untracked_reason(q: QueryState) -> str:
    """Why no stage refined a tracking prior (the only way to have no candidate at all)."""
    parts = []
    if q.photo is not None:
        parts.append(f"photo refinement: {q.photo.reason}")
    if q.dense is not None:
        parts.append(f"dense stage: {q.dense.reason}")
    return "tracking: nothing refined the prior (" + "; ".join(parts or ["no stage ran"]) + ")"
