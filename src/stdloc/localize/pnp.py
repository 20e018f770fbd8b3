"""Absolute pose from 2D-3D correspondences: PoseLib's LO-RANSAC with nonlinear refinement.

PoseLib projects with the plain pinhole model ``u = fx * X / Z + cx`` and never shifts by half
a pixel, so 2D points and ``K`` only have to share one convention. stdloc's (see
:mod:`stdloc.cameras`) is continuous image coordinates with pixel centres at +0.5, COLMAP's,
which is also the convention COLMAP ``PINHOLE`` cameras in PoseLib are written for; the pose
is recovered exactly when points are projected with :func:`stdloc.geometry.project_points`
(tested).

A failure is reported as :class:`PoseEstimate` with ``success=False``, ``w2c=None`` and a
reason; no identity or prior pose is ever passed off as an answer.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import poselib

from stdloc.cameras import Camera
from stdloc.configs import check_keys
from stdloc.geometry import project_points

__all__ = ["DENSE_RANSAC", "SPARSE_RANSAC", "PoseEstimate", "RansacConfig",
           "estimate_absolute_pose", "refine_with_posed_views"]

logger = logging.getLogger(__name__)

_MIN_POINTS = 4  # P3P needs 3, one more to verify


@dataclass(frozen=True)
class RansacConfig:
    """RANSAC and refinement settings of :func:`estimate_absolute_pose`.

    Defaults are the paper's sparse-stage settings (:data:`SPARSE_RANSAC`); the dense stage
    uses :data:`DENSE_RANSAC` (8 px, 100-1,000 iterations).

    Attributes:
        max_reproj_error: inlier threshold in pixels (of the resolution ``K`` belongs to).
        success_prob: RANSAC stops once an all-inlier sample was drawn with this probability.
        min_iterations: RANSAC iterations at least.
        max_iterations: RANSAC iterations at most.
        min_inliers: fewer inliers than this is reported as a failure.
        refine_iterations: Levenberg-Marquardt iterations of PoseLib's final refinement
            on the inliers (robust Cauchy loss, scale ``max_reproj_error / 2``).
        seed: RANSAC sampling seed (deterministic results).
        max_sample_points: run RANSAC (hypotheses, scoring, local optimisation) on at most
            this many correspondences, a subset drawn with ``seed``; the pose found there is
            then refined on the inliers of all correspondences (same loss) and the inliers are
            those of all correspondences under the refined pose. None: RANSAC on all of them.
            Scoring is linear in the number of points, so the dense stage's 10-30k matches
            cost 5-10x what a few thousand do for the same pose (see
            :data:`stdloc.localize.dense.TUNED_DENSE_RANSAC`).
    """

    max_reproj_error: float = 12.0
    success_prob: float = 0.99999
    min_iterations: int = 1000
    max_iterations: int = 100000
    min_inliers: int = 6
    refine_iterations: int = 100
    seed: int = 0
    max_sample_points: int | None = None

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], what: str = "RansacConfig") -> RansacConfig:
        """From a dict of fields; unknown keys raise ``ValueError`` naming ``what``."""
        check_keys(cls, data, what)
        return cls(**dict(data))

    def __post_init__(self) -> None:
        if not self.max_reproj_error > 0:
            raise ValueError(f"max_reproj_error must be > 0, got {self.max_reproj_error}")
        if not 0.0 < self.success_prob < 1.0:
            raise ValueError(f"success_prob must be in (0, 1), got {self.success_prob}")
        if not 0 <= self.min_iterations <= self.max_iterations:
            raise ValueError("need 0 <= min_iterations <= max_iterations, got "
                             f"{self.min_iterations} and {self.max_iterations}")
        if self.min_inliers < _MIN_POINTS:
            raise ValueError(f"min_inliers must be >= {_MIN_POINTS}, got {self.min_inliers}")
        if self.refine_iterations < 0:
            raise ValueError(f"refine_iterations must be >= 0, got {self.refine_iterations}")
        if self.max_sample_points is not None and self.max_sample_points < self.min_inliers:
            raise ValueError(f"max_sample_points must be None or >= min_inliers="
                             f"{self.min_inliers}, got {self.max_sample_points}")


def with_nested_ransac(cls: type, data: Mapping[str, Any]) -> Any:
    """``cls(**data)`` for a stage config holding a ``ransac`` field (the ``from_dict`` of
    :class:`~stdloc.localize.sparse.SparseConfig`, ``DenseConfig`` and ``PhotoConfig``):
    unknown keys, also in the nested ``ransac``, raise ``ValueError`` naming ``cls``."""
    data = dict(data)
    check_keys(cls, data)
    if isinstance(data.get("ransac"), Mapping):
        data["ransac"] = RansacConfig.from_dict(data["ransac"], f"{cls.__name__}.ransac")
    return cls(**data)


#: Paper, sparse stage: 12 px, success probability 0.99999, 1,000-100,000 iterations.
SPARSE_RANSAC = RansacConfig()
#: Paper, dense stage: 8-12 px and 100-1,000 iterations; stdloc uses the tighter 8 px since
#: dense matches are pixel-accurate at the fine level.
DENSE_RANSAC = RansacConfig(max_reproj_error=8.0, min_iterations=100, max_iterations=1000)


@dataclass(frozen=True, eq=False)
class PoseEstimate:
    """Result of :func:`estimate_absolute_pose`.

    Attributes:
        w2c: estimated world-to-camera pose, None unless ``success``. # [4, 4] float64
        inliers: inlier flag of every input correspondence (False for non-finite rows). # [N]
        num_inliers: number of inliers.
        success: whether a pose with at least ``min_inliers`` inliers was found.
        reason: why it failed ("" on success).
        iterations: RANSAC iterations run.
    """

    w2c: np.ndarray | None
    inliers: np.ndarray
    num_inliers: int
    success: bool
    reason: str
    iterations: int = 0
    info: dict = field(default_factory=dict, repr=False)

    @classmethod
    def failure(cls, reason: str, num_points: int, **kwargs) -> PoseEstimate:
        """A failed estimate over ``num_points`` correspondences (no inliers, no pose)."""
        return cls(None, np.zeros(num_points, dtype=bool), 0, False, reason, **kwargs)


def _as_points(x: np.ndarray, dim: int, name: str) -> np.ndarray:
    """``x`` as a float64 [N, dim] array (torch tensors accepted), shape checked."""
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    x = np.asarray(x, dtype=np.float64)
    if x.ndim != 2 or x.shape[1] != dim:
        raise ValueError(f"{name} must have shape [N, {dim}], got {tuple(x.shape)}")
    return x


def estimate_absolute_pose(
    points2d: np.ndarray,
    points3d: np.ndarray,
    camera: Camera,
    config: RansacConfig = SPARSE_RANSAC,
) -> PoseEstimate:
    """Estimate a world-to-camera pose from 2D-3D correspondences with PoseLib.

    Runs ``poselib.estimate_absolute_pose`` (LO-RANSAC with P3P, then Levenberg-Marquardt
    refinement on the inliers; with ``config.max_sample_points``, RANSAC on a subset and the
    refinement on the inliers of all rows) with a ``PINHOLE`` camera built from ``camera.K``.
    Rows with a non-finite coordinate are dropped before RANSAC (and flagged as outliers).

    Args:
        points2d: image points in continuous pixel coordinates (pixel centres at +0.5) of the
            resolution ``camera.K`` belongs to. # [N, 2]
        points3d: corresponding world points. # [N, 3]
        camera: intrinsics (``K``, ``width``, ``height``); its pose is ignored.
        config: RANSAC settings.

    Returns:
        A :class:`PoseEstimate`; ``success=False`` and ``w2c=None`` with a reason when fewer
        than 4 finite correspondences (or fewer than ``min_inliers``) are given, PoseLib finds
        no model, the model has fewer than ``min_inliers`` inliers or is not finite.

    Raises:
        ValueError: the point arrays have wrong shapes or different lengths.
    """
    p2 = _as_points(points2d, 2, "points2d")
    p3 = _as_points(points3d, 3, "points3d")
    if p2.shape[0] != p3.shape[0]:
        raise ValueError(f"points2d and points3d differ in length: {p2.shape[0]} vs "
                         f"{p3.shape[0]}")
    n = p2.shape[0]
    finite = np.isfinite(p2).all(1) & np.isfinite(p3).all(1)  # [N]
    m = int(finite.sum())
    if m < _MIN_POINTS:
        return PoseEstimate.failure(f"too few correspondences ({m} < {_MIN_POINTS})", n)
    if m < config.min_inliers:
        return PoseEstimate.failure(
            f"too few correspondences ({m} < min_inliers={config.min_inliers})", n)

    cam = _poselib_camera(camera)
    ransac_opt = _ransac_options(config)
    bundle_opt = _bundle_options(config)
    p2, p3 = np.ascontiguousarray(p2[finite]), np.ascontiguousarray(p3[finite])
    sample = _sample(m, config)
    if sample is None:
        pose, info = poselib.estimate_absolute_pose(p2, p3, cam, ransac_opt, bundle_opt)
        found = np.asarray(info.get("inliers", np.zeros(m, bool)), dtype=bool)
    else:
        pose, info = poselib.estimate_absolute_pose(p2[sample], p3[sample], cam, ransac_opt,
                                                    bundle_opt)
        found = _refine_on_all(p2, p3, pose, cam, camera.K, bundle_opt, config, info)
    iterations = int(info.get("iterations", 0))
    inliers = np.zeros(n, dtype=bool)
    inliers[finite] = found
    num_inliers = int(inliers.sum())
    if num_inliers == 0:
        return PoseEstimate.failure(f"PoseLib found no pose ({m} correspondences)", n,
                                    iterations=iterations, info=info)
    if num_inliers < config.min_inliers:
        return PoseEstimate(None, inliers, num_inliers, False,
                            f"too few inliers ({num_inliers} < {config.min_inliers} of {m})",
                            iterations, info)
    w2c = _rigid_w2c(pose)
    if w2c is None:
        return PoseEstimate(None, inliers, num_inliers, False,
                            "PoseLib returned a non-finite or non-rigid pose", iterations, info)
    logger.debug("PnP: %d/%d inliers after %d iterations", num_inliers, m, iterations)
    return PoseEstimate(w2c, inliers, num_inliers, True, "", iterations, info)


def _poselib_camera(camera: Camera) -> dict[str, Any]:
    """``camera``'s intrinsics as a PoseLib ``PINHOLE`` camera."""
    return {"model": "PINHOLE", "width": camera.width, "height": camera.height,
            "params": [camera.fx, camera.fy, camera.cx, camera.cy]}


def _ransac_options(config: RansacConfig) -> dict[str, Any]:
    """PoseLib's RANSAC options of ``config``."""
    return {"max_reproj_error": float(config.max_reproj_error),
            "success_prob": float(config.success_prob),
            "min_iterations": int(config.min_iterations),
            "max_iterations": int(config.max_iterations),
            "seed": int(config.seed)}


def _bundle_options(config: RansacConfig) -> dict[str, Any]:
    """PoseLib's refinement options of ``config`` (Cauchy loss, scale half the threshold)."""
    return {"max_iterations": int(config.refine_iterations),
            "loss_type": "CAUCHY", "loss_scale": 0.5 * float(config.max_reproj_error)}


def _rigid_w2c(pose: poselib.CameraPose) -> np.ndarray | None:
    """A PoseLib pose as a [4, 4] world-to-camera matrix; None where it is not finite or
    its rotation not orthonormal."""
    w2c = np.eye(4)
    w2c[:3, :4] = np.asarray(pose.Rt, dtype=np.float64)
    R = w2c[:3, :3]
    if not np.isfinite(w2c).all() or not np.allclose(R @ R.T, np.eye(3), atol=1e-6):
        return None
    return w2c


def _poselib_pose(w2c: np.ndarray) -> poselib.CameraPose:
    """A [4, 4] world-to-camera matrix as a PoseLib pose."""
    pose = poselib.CameraPose()
    pose.R = np.ascontiguousarray(w2c[:3, :3], dtype=np.float64)
    pose.t = np.ascontiguousarray(w2c[:3, 3], dtype=np.float64)
    return pose


def refine_with_posed_views(estimate: PoseEstimate, points2d: np.ndarray, points3d: np.ndarray,
                            camera: Camera, views: Sequence[tuple[np.ndarray, np.ndarray]],
                            view_w2c: np.ndarray, view_cameras: Sequence[Camera],
                            config: RansacConfig, max_epipolar_error: float,
                            iterations: int = 10) -> PoseEstimate:
    """Refine a PnP ``estimate`` with the query's 2D-2D matches to images of known pose too.

    PoseLib's hybrid estimator (``poselib.estimate_hybrid_pose``) scores a pose by the 2D-3D
    reprojection errors and, for every posed view, the Sampson errors of its matches with
    the query, and refines it on the inliers of both (a pose that agrees with every matched
    observation, not only with the points triangulated from them). It starts from
    ``estimate``'s pose, the first model it scores; ``iterations`` RANSAC samples more may
    replace it only by scoring better.

    Args:
        estimate: a successful :func:`estimate_absolute_pose` on ``points2d, points3d``.
        points2d: the query's points. # [N, 2]
        points3d: their world points. # [N, 3]
        camera: the query's intrinsics at the resolution of ``points2d``.
        views: per posed view, ``(view_xy # [M, 2], query_xy # [M, 2])``: its matched
            keypoints and the query's, in pixels of ``view_cameras[i]`` and ``camera``.
        view_w2c: the views' world-to-camera poses. # [V, 4, 4]
        view_cameras: the views' intrinsics.
        config: the PnP's settings (its reprojection threshold and refinement iterations).
        max_epipolar_error: the 2D-2D inlier threshold (Sampson error, pixels).
        iterations: RANSAC iterations after the starting pose.

    Returns:
        ``estimate`` with the refined pose (its 2D-3D inliers under that pose), or
        ``estimate`` itself where it failed or PoseLib returned a non-finite pose.
    """
    if not estimate.success:
        return estimate
    matches = []
    for i, (view_xy, query_xy) in enumerate(views):
        m = poselib.PairwiseMatches()
        m.cam_id1, m.cam_id2 = i, 0
        m.x1 = np.ascontiguousarray(view_xy, dtype=np.float64)
        m.x2 = np.ascontiguousarray(query_xy, dtype=np.float64)
        matches.append(m)
    ransac_opt = dict(_ransac_options(config), min_iterations=0, max_iterations=int(iterations),
                      max_epipolar_error=float(max_epipolar_error))
    p2, p3 = _as_points(points2d, 2, "points2d"), _as_points(points3d, 3, "points3d")
    pose, info = poselib.estimate_hybrid_pose(
        np.ascontiguousarray(p2), np.ascontiguousarray(p3), matches, _poselib_camera(camera),
        [_poselib_pose(w) for w in view_w2c], [_poselib_camera(c) for c in view_cameras],
        ransac_opt, _bundle_options(config), initial_pose=_poselib_pose(estimate.w2c))
    w2c = _rigid_w2c(pose)
    if w2c is None:
        return estimate
    inliers = _inliers(p2, p3, pose, camera.K, float(config.max_reproj_error))
    return PoseEstimate(w2c, inliers, int(inliers.sum()), True, "", estimate.iterations,
                        dict(estimate.info, hybrid=info))


def _sample(m: int, config: RansacConfig) -> np.ndarray | None:
    """Sorted indices of the ``config.max_sample_points`` of ``m`` correspondences RANSAC
    runs on (drawn with ``config.seed``), or None for all of them."""
    k = config.max_sample_points
    if k is None or m <= k:
        return None
    return np.sort(np.random.default_rng(config.seed).choice(m, size=k, replace=False))


def _inliers(p2: np.ndarray, p3: np.ndarray, pose: poselib.CameraPose, K: np.ndarray,
             threshold: float) -> np.ndarray:
    """Correspondences in front of the camera reprojecting within ``threshold`` px. # [N]"""
    w2c = np.eye(4)
    w2c[:3, :4] = np.asarray(pose.Rt, dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        uv, z = project_points(p3, K, w2c)
        err2 = ((uv - p2) ** 2).sum(1)
    return (z > 0) & (err2 < threshold * threshold)


def _refine_on_all(p2: np.ndarray, p3: np.ndarray, pose: poselib.CameraPose, cam: dict,
                   K: np.ndarray, bundle_opt: dict, config: RansacConfig, info: dict
                   ) -> np.ndarray:
    """Refine a subset's RANSAC ``pose`` in place on the inliers of all correspondences;
    return their inlier flags under the refined pose. # [N] bool"""
    thr = float(config.max_reproj_error)
    if not np.asarray(info.get("inliers", []), dtype=bool).any():
        return np.zeros(p2.shape[0], dtype=bool)
    inl = _inliers(p2, p3, pose, K, thr)
    if inl.sum() >= _MIN_POINTS and config.refine_iterations > 0:
        refined, _ = poselib.refine_absolute_pose(np.ascontiguousarray(p2[inl]),
                                                  np.ascontiguousarray(p3[inl]), pose, cam,
                                                  bundle_opt)
        pose.q, pose.t = refined.q, refined.t
        inl = _inliers(p2, p3, pose, K, thr)
    info["sample_points"] = int(config.max_sample_points or 0)
    return inl
