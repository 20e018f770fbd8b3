"""SIFT + PnP: the classic structure-based localization baseline (hloc style) on posed images.

Mapping (:meth:`SiftPnPLocalizer.build`): :func:`stdloc.mapping.triangulate.triangulate_frames`
triangulates SIFT points with the mapping frames' poses held fixed; the localizer keeps every
mapping image's SIFT descriptors (read back from the COLMAP database) and, per keypoint, the id
of the 3D point it observes (-1: none).

Localization of one query (:meth:`SiftPnPLocalizer.localize`), given its intrinsics:

1. ``feature_extraction``: COLMAP SIFT at the query's native resolution, downscaled only
   when its longest side exceeds the map's ``max_image_size`` (same settings as the map).
2. ``sparse_matching`` (retrieval and matching): retrieval is pose-free and
   vocabulary-free: the query is matched with every mapping image by COLMAP's SIFT rule
   (mutual nearest neighbours, ratio test 0.8 both ways; :func:`match_descriptors`) using the
   ``retrieval_max_features`` largest-scale features on both sides, and the
   ``retrieval_top_k`` images with the most matches are kept. Those are matched again with all
   features; every match whose mapping keypoint observes a 3D point gives a 2D-3D
   correspondence (unique ``(query keypoint, point)`` pairs, as hloc's ``localize_sfm``).
3. ``sparse_pnp``: ``pycolmap.estimate_and_refine_absolute_pose`` (LO-RANSAC with P3P, then
   nonlinear refinement on the inliers) with the known camera; the inlier threshold is hloc's
   ``localize_sfm`` default, 12 px at the query's native resolution.

A query succeeds with at least ``min_inliers`` (20) PnP inliers; otherwise the result has
``success=False``, ``w2c=None`` and a reason (no features, no retrieved image, too few
correspondences, no RANSAC model, too few inliers), never a retrieved image's pose.

Results are :class:`stdloc.localize.LocalizationResult` (``dense=None``; ``sparse.keypoints``
the query's SIFT keypoints by descending scale, ``sparse.match_landmarks`` the point3D ids of
the correspondences, ``sparse.pose.info`` the retrieved images), so
:func:`evaluate_sift_pnp` yields the rows and summary of :func:`stdloc.evaluate.evaluate_queries`.
The baseline writes only into its own ``work_dir`` (no map directory).
"""

from __future__ import annotations

import json
import logging
import os
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pycolmap
import torch

from stdloc.atomic import atomic_write_json
from stdloc.cameras import Camera
from stdloc.configs import ConfigDict, check_keys
from stdloc.data.frames import Frame, PointCloud, frames_sha256
from stdloc.detector import Keypoints
from stdloc.evaluate import Journal, evaluate_queries, scene_radius
from stdloc.localize.localizer import TIMING_KEYS, LocalizationResult
from stdloc.localize.pnp import PoseEstimate
from stdloc.localize.sparse import SparseResult
from stdloc.mapping.triangulate import (
    SiftFeatures,
    TriangulationConfig,
    TriangulationResult,
    descriptor_tensor,
    extract_sift,
    match_descriptors,
    point3d_ids_per_keypoint,
    sift_extractor,
    triangulate_frames,
)

__all__ = ["SiftPnPConfig", "SiftPnPLocalizer", "evaluate_sift_pnp"]

logger = logging.getLogger(__name__)

#: The record of a complete baseline in its ``work_dir`` (config, frames hash, stats).
BASELINE_JSON = "baseline.json"


@dataclass(frozen=True)
class SiftPnPConfig(ConfigDict):
    """Settings of the SIFT + PnP baseline.

    Attributes:
        triangulation: mapping settings; its SIFT settings (``max_image_size``,
            ``max_num_features``), matching rule (``max_ratio``, ``max_distance``),
            ``num_threads`` and ``seed`` also apply to the queries.
        retrieval_top_k: mapping images whose matches give the 2D-3D correspondences (hloc's
            usual 10).
        retrieval_max_features: largest-scale features per image (query and mapping) used to
            rank the mapping images; None: all. 1024 and all gave the same poses on
            temple-ring and herz-jesus-p25, at 9.0 instead of 23.5 s per herz-jesus query.
        ransac_max_error_px: PnP-RANSAC inlier threshold in native query pixels (hloc
            ``localize_sfm``: 12).
        min_inliers: PnP inliers a pose needs; fewer is a failure. At 12 px a few wrong
            correspondences can agree by chance; correct poses had 143-373 inliers on the
            320x240 synthetic room and medians of 928 (temple-ring) and 3036 (herz-jesus-p25).
            It is a floor, not a guarantee: a map without two-view tracks once gave a 1.3 m
            wrong pose with 23 inliers on the synthetic room.
    """

    triangulation: TriangulationConfig = field(default_factory=TriangulationConfig)
    retrieval_top_k: int = 10
    retrieval_max_features: int | None = 1024
    ransac_max_error_px: float = 12.0
    min_inliers: int = 20

    def __post_init__(self) -> None:
        checks = {
            "retrieval_top_k": self.retrieval_top_k >= 1,
            "retrieval_max_features": self.retrieval_max_features is None
            or self.retrieval_max_features >= 2,
            "ransac_max_error_px": self.ransac_max_error_px > 0,
            "min_inliers": self.min_inliers >= 4,
        }
        bad = [f"{k}={getattr(self, k)!r}" for k, ok in checks.items() if not ok]
        if bad:
            raise ValueError(f"invalid SiftPnPConfig values: {', '.join(bad)}")

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> SiftPnPConfig:
        """Inverse of :meth:`to_dict` (nested ``triangulation`` too); unknown keys raise."""
        data = dict(data)
        if isinstance(data.get("triangulation"), Mapping):
            data["triangulation"] = TriangulationConfig.from_dict(data["triangulation"])
        check_keys(cls, data)
        return cls(**data)


#: Tries at opening the SIFT database, and the first wait between them (doubled each time).
_DB_OPEN_TRIES, _DB_OPEN_WAIT_S = 6, 0.1


def _open_database(path: str | os.PathLike[str]) -> pycolmap.Database:
    """``pycolmap.Database.open``, retried a few times: opening creates the tables if they
    are missing, so it takes SQLite's write lock, and two processes loading the same baseline
    at once (Ray actors) can find it held ("No registered database factory succeeded")."""
    for attempt in range(_DB_OPEN_TRIES - 1):
        try:
            return pycolmap.Database.open(str(path))
        except RuntimeError as err:
            logger.debug("%s: database busy (%s); retrying", path, err)
            time.sleep(_DB_OPEN_WAIT_S * 2 ** attempt)
    try:
        return pycolmap.Database.open(str(path))
    except RuntimeError as err:
        raise RuntimeError(f"{path}: cannot open the SIFT database ({err})") from err


def _map_images(tri: TriangulationResult) -> list[_MapImage]:
    """Every mapping image's descriptors and keypoint -> point3D ids, from the database."""
    rec = tri.reconstruction
    images = []
    with _open_database(tri.database_path) as db:
        for image_id in sorted(rec.images):
            kps = np.asarray(db.read_keypoints(image_id), dtype=np.float32)
            desc = np.asarray(db.read_descriptors(image_id).data, dtype=np.uint8)
            order = _scale_order(SiftFeatures(kps, desc, 0, 0))
            images.append(_MapImage(rec.images[image_id].name, descriptor_tensor(desc),
                                    point3d_ids_per_keypoint(rec, image_id), order))
    return images


def _scale_order(features: SiftFeatures) -> np.ndarray:
    """Keypoint indices by descending SIFT scale (stable). -> # [N] int64"""
    k = features.keypoints
    scale = np.sqrt(np.abs(k[:, 2] * k[:, 5] - k[:, 3] * k[:, 4]))
    return np.argsort(-scale, kind="stable")


@dataclass(frozen=True, eq=False)
class _MapImage:
    """One mapping image in memory: descriptors, keypoint -> point3D id, scale order."""

    name: str
    descriptors: torch.Tensor  # [N, 128] float32 (uint8 / 512)
    point3d_ids: np.ndarray  # [N] int64, -1: no point
    scale_order: np.ndarray  # [N] int64, keypoints by descending scale


class SiftPnPLocalizer:
    """A triangulated SIFT map in memory; localizes query images with known intrinsics.

    Build it with :meth:`build`; :meth:`localize` takes an image and its camera.

    Attributes:
        config: the settings.
        triangulation: the mapping result (points, reconstruction, database, stats).
    """

    def __init__(self, config: SiftPnPConfig, triangulation: TriangulationResult,
                 images: Sequence[_MapImage]) -> None:
        self.config = config
        self.triangulation = triangulation
        self._images = list(images)
        rec = triangulation.reconstruction
        self._point_ids = np.array(sorted(rec.points3D), dtype=np.int64)  # [P]
        self._xyz = np.array([rec.points3D[int(i)].xyz for i in self._point_ids],
                             dtype=np.float64).reshape(-1, 3)  # [P, 3]
        tri = config.triangulation
        self._extractor = sift_extractor(tri.max_num_features, tri.num_threads)
        nr = config.retrieval_max_features
        self._retrieval_desc = [im.descriptors[im.scale_order[:nr]] for im in self._images]

    @property
    def num_points(self) -> int:
        return int(len(self._point_ids))

    @classmethod
    def build(cls, frames_train: Sequence[Frame], work_dir: str | os.PathLike[str],
              config: SiftPnPConfig = SiftPnPConfig(), progress: bool = True
              ) -> SiftPnPLocalizer:
        """Triangulate the mapping frames and keep what localization needs.

        Args:
            frames_train: posed mapping frames.
            work_dir: the baseline's folder (``database.db``, ``sparse/``, and
                ``baseline.json`` once complete), replaced.
            config: settings.
            progress: show progress bars.

        Raises:
            ValueError, FileNotFoundError: from
                :func:`stdloc.mapping.triangulate.triangulate_frames`.
        """
        logger.info("building the SIFT + PnP baseline: %s", config.to_dict())
        work_dir = Path(work_dir)
        (work_dir / BASELINE_JSON).unlink(missing_ok=True)
        tri = triangulate_frames(frames_train, work_dir, config.triangulation, progress)
        record = {"status": "complete", "config": config.to_dict(),
                  "frames_sha256": frames_sha256(frames_train), "pairs": tri.pairs,
                  "stats": tri.stats}
        atomic_write_json(work_dir / BASELINE_JSON, record)
        return cls(config, tri, _map_images(tri))

    @classmethod
    def load(cls, frames_train: Sequence[Frame], work_dir: str | os.PathLike[str],
             config: SiftPnPConfig = SiftPnPConfig()) -> SiftPnPLocalizer:
        """The baseline :meth:`build` wrote into ``work_dir`` from these frames and config.

        Raises:
            FileNotFoundError: ``work_dir`` holds no complete baseline.
            ValueError: it was built from other frames or another config.
        """
        work_dir = Path(work_dir)
        path = work_dir / BASELINE_JSON
        if not path.is_file():
            raise FileNotFoundError(f"{path}: no complete SIFT + PnP baseline (build it first)")
        record = json.loads(path.read_text(encoding="utf-8"))
        if record.get("config") != config.to_dict():
            raise ValueError(f"{path}: built with another config ({record.get('config')})")
        if record.get("frames_sha256") != frames_sha256(frames_train):
            raise ValueError(f"{path}: built from other mapping frames (names, sizes, "
                             "intrinsics or poses differ)")
        rec = pycolmap.Reconstruction(str(work_dir / "sparse"))
        ids = sorted(rec.points3D)
        xyz = np.array([rec.points3D[i].xyz for i in ids], np.float64).reshape(-1, 3)
        rgb = np.array([rec.points3D[i].color for i in ids], np.float64).reshape(-1, 3) / 255.0
        tri = TriangulationResult(PointCloud(xyz, rgb), rec, work_dir / "database.db",
                                  [tuple(p) for p in record["pairs"]], record["stats"])
        return cls(config, tri, _map_images(tri))

    @classmethod
    def open(cls, frames_train: Sequence[Frame], work_dir: str | os.PathLike[str],
             config: SiftPnPConfig = SiftPnPConfig(), progress: bool = True
             ) -> SiftPnPLocalizer:
        """:meth:`load` the baseline in ``work_dir`` if it was built from these frames with
        this config, else :meth:`build` it there (resumable benchmarks reuse the SIFT map)."""
        try:
            localizer = cls.load(frames_train, work_dir, config)
        except (FileNotFoundError, ValueError) as err:
            logger.info("%s; building it", err)
            return cls.build(frames_train, work_dir, config, progress)
        logger.info("SIFT + PnP baseline reused from %s (%d points)", work_dir,
                    localizer.num_points)
        return localizer

    def _fail(self, reason: str, keypoints: Keypoints, timing: dict[str, float],
              t_start: float, num: int = 0, info: dict | None = None) -> LocalizationResult:
        """A failed result with ``reason`` (no pose) and the timings so far."""
        timing["total"] = 1e3 * (time.perf_counter() - t_start)
        pose = PoseEstimate.failure(reason, num, info=info or {})
        empty = np.zeros(0, dtype=np.int64)
        sparse = SparseResult(pose, keypoints, empty, empty, np.zeros(0), _sparse_times(timing))
        logger.debug("SIFT + PnP failed: %s", reason)
        return LocalizationResult(False, reason, None, sparse, None, dict(timing))

    def localize(self, image: str | os.PathLike[str] | np.ndarray,
                 camera: Camera) -> LocalizationResult:
        """Estimate the pose of one query image.

        Args:
            image: image file, or RGB pixels (uint8 or float in [0, 1]). # [H, W, 3]
            camera: its intrinsics at the image's resolution (its pose is ignored).

        Returns:
            A :class:`~stdloc.localize.LocalizationResult` with ``dense=None`` and
            ``timing_ms`` over :data:`~stdloc.localize.localizer.TIMING_KEYS`
            (``feature_extraction``, ``sparse_matching`` = retrieval + matching,
            ``sparse_pnp``, ``total``; the others 0).

        Raises:
            ValueError: the image size differs from the camera's.
            FileNotFoundError: the image file is missing.
        """
        cfg = self.config
        t_start = time.perf_counter()
        timing = dict.fromkeys(TIMING_KEYS, 0.0)
        feats, keypoints = self._query_features(image, camera)
        timing["feature_extraction"] = 1e3 * (time.perf_counter() - t_start)
        if len(feats) < 2:
            return self._fail(f"too few SIFT features in the query ({len(feats)}); blank or "
                              "textureless image?", keypoints, timing, t_start)

        t0 = time.perf_counter()
        qdesc = descriptor_tensor(feats.descriptors)
        ranked, counts = self._retrieve(qdesc)
        info: dict[str, Any] = {"retrieved": [self._images[i].name for i in ranked],
                                "retrieval_matches": counts.tolist()}
        if len(ranked) == 0:
            timing["sparse_matching"] = 1e3 * (time.perf_counter() - t0)
            return self._fail("retrieval found no mapping image with a SIFT match",
                              keypoints, timing, t_start, info=info)
        q_idx, p_idx, sims = self._correspondences(qdesc, ranked)
        timing["sparse_matching"] = 1e3 * (time.perf_counter() - t0)
        xy = feats.xy

        num = len(q_idx)
        info["num_correspondences"] = num
        if num < cfg.min_inliers:
            return self._fail(f"too few 2D-3D correspondences ({num} < min_inliers="
                              f"{cfg.min_inliers}) from {len(ranked)} retrieved images",
                              keypoints, timing, t_start, num, info)
        t0 = time.perf_counter()
        pose = self._pnp(xy[q_idx], self._xyz[p_idx], camera, info)
        timing["sparse_pnp"] = 1e3 * (time.perf_counter() - t0)
        timing["total"] = 1e3 * (time.perf_counter() - t_start)
        sparse = SparseResult(pose, keypoints, q_idx, self._point_ids[p_idx], sims,
                              _sparse_times(timing))
        return LocalizationResult(pose.success, pose.reason, pose.w2c, sparse, None,
                                  dict(timing))

    def _query_features(self, image: str | os.PathLike[str] | np.ndarray, camera: Camera
                        ) -> tuple[SiftFeatures, Keypoints]:
        """The query's SIFT features by descending scale, and them as :class:`Keypoints`."""
        tri = self.config.triangulation
        feats = extract_sift(image, tri.max_image_size, tri.max_num_features,
                             extractor=self._extractor)
        camera.check_image_size(feats.width, feats.height, what="query image")
        order = _scale_order(feats)
        feats = SiftFeatures(feats.keypoints[order], feats.descriptors[order], feats.width,
                             feats.height)
        k = feats.keypoints
        scale = np.sqrt(np.abs(k[:, 2] * k[:, 5] - k[:, 3] * k[:, 4])).astype(np.float32)
        xy = feats.xy
        keypoints = Keypoints(torch.from_numpy(xy).float(),
                              torch.from_numpy(np.floor(xy[:, ::-1]).astype(np.int64)),
                              torch.from_numpy(scale))
        return feats, keypoints

    def _retrieve(self, qdesc: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
        """Mapping images with the most retrieval matches: ``(indices [k], matches [k])``."""
        tri, cfg = self.config.triangulation, self.config
        nr = cfg.retrieval_max_features or len(qdesc)
        counts = np.array([len(match_descriptors(qdesc[:nr], d, tri.max_ratio,
                                                 tri.max_distance))
                           for d in self._retrieval_desc])
        ranked = np.argsort(-counts, kind="stable")[:cfg.retrieval_top_k]
        ranked = ranked[counts[ranked] > 0]
        return ranked, counts[ranked]

    def _correspondences(self, qdesc: torch.Tensor, ranked: np.ndarray
                         ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Unique (query keypoint, point row) pairs from the retrieved images' matches.

        Returns:
            ``(query keypoint [C], row in the point arrays [C], descriptor cosine [C])``.
        """
        tri = self.config.triangulation
        q_all, pid_all, sim_all = [], [], []
        for i in ranked:
            im = self._images[int(i)]
            m = match_descriptors(qdesc, im.descriptors, tri.max_ratio, tri.max_distance)
            pid = im.point3d_ids[m[:, 1]]
            keep = pid >= 0
            m, pid = m[keep], pid[keep]
            q_all.append(m[:, 0])
            pid_all.append(pid)
            sim_all.append((qdesc[m[:, 0]] * im.descriptors[m[:, 1]]).sum(1).numpy())
        q = np.concatenate(q_all)
        rows = np.searchsorted(self._point_ids, np.concatenate(pid_all))
        sims = np.concatenate(sim_all).astype(np.float64)
        pairs, first = np.unique(np.stack([q, rows], 1).reshape(-1, 2), axis=0,
                                 return_index=True)
        return pairs[:, 0].astype(np.int64), pairs[:, 1].astype(np.int64), sims[first]

    def _pnp(self, points2d: np.ndarray, points3d: np.ndarray, camera: Camera,
             info: dict[str, Any]) -> PoseEstimate:
        """pycolmap LO-RANSAC + refinement with the known camera. # [C, 2], [C, 3]"""
        cfg = self.config
        n = len(points2d)
        cam = pycolmap.Camera(model="PINHOLE", width=camera.width, height=camera.height,
                              params=[camera.fx, camera.fy, camera.cx, camera.cy])
        estimation = pycolmap.AbsolutePoseEstimationOptions()
        estimation.ransac.max_error = cfg.ransac_max_error_px
        estimation.ransac.random_seed = cfg.triangulation.seed
        ret = pycolmap.estimate_and_refine_absolute_pose(
            np.ascontiguousarray(points2d, dtype=np.float64),
            np.ascontiguousarray(points3d, dtype=np.float64), cam, estimation,
            pycolmap.AbsolutePoseRefinementOptions())
        if ret is None:
            return PoseEstimate.failure(f"PnP-RANSAC found no pose ({n} correspondences)", n,
                                        info=info)
        inliers = np.asarray(ret["inlier_mask"], dtype=bool).reshape(n)
        num_inliers = int(ret["num_inliers"])
        w2c = np.eye(4)
        w2c[:3, :4] = np.asarray(ret["cam_from_world"].matrix(), dtype=np.float64)
        if num_inliers < cfg.min_inliers:
            return PoseEstimate(None, inliers, num_inliers, False,
                                f"too few PnP inliers ({num_inliers} < {cfg.min_inliers} of "
                                f"{n} correspondences)", 0, info)
        if not np.isfinite(w2c).all():
            return PoseEstimate(None, inliers, num_inliers, False,
                                "PnP returned a non-finite pose", 0, info)
        return PoseEstimate(w2c, inliers, num_inliers, True, "", 0, info)


def _sparse_times(timing: dict[str, float]) -> dict[str, float]:
    """The sparse-stage part of a timing dict (SparseResult's keys)."""
    return {k: timing[k] for k in ("detector", "sparse_matching", "sparse_pnp")}


def evaluate_sift_pnp(localizer: SiftPnPLocalizer, frames: Sequence[Frame],
                      progress: bool = True, journal: Journal | None = None
                      ) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """Localize ``frames`` (with GT poses): the rows and summary of
    :func:`stdloc.evaluate.evaluate_queries`, sparse stage only.

    ``sparse_inliers`` are the PnP inliers, ``sparse_matches`` the 2D-3D correspondences;
    the relative recalls use :func:`stdloc.evaluate.scene_radius` of the triangulated points.
    """
    radius = scene_radius(localizer.triangulation.points.xyz)
    # a Localizer-like object: evaluate_queries only calls localize(image_path, camera)
    return evaluate_queries(localizer, frames, progress=progress,  # type: ignore[arg-type]
                            radius=radius, dense=False, journal=journal)
