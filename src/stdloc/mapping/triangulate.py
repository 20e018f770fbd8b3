"""Point triangulation from posed images: SIFT, pose-chosen pairs, COLMAP's point triangulator.

:func:`triangulate_frames` builds a sparse 3D point cloud for frames whose poses and intrinsics
are known and stay fixed (hloc's "triangulation from a reference model", here for frames
without any points), through ``pycolmap`` (4.x API)::

    frames --SIFT--> database.db (cameras, trivial rigs/frames, images, keypoints, descriptors)
           --pairs from the poses--> mutual-NN + ratio matches
           --epipolar check with the known poses--> two-view geometries
           --pycolmap.triangulate_points (poses and intrinsics fixed)--> filter --> points

Steps and their choices (features, pairs, matching and verification are in
:mod:`stdloc.mapping.sift`, re-exported here):

* Features: COLMAP's SIFT (``pycolmap.FeatureExtractor``, CPU) on the grey image resized so
  that its longest side is at most ``max_image_size`` (never upsampled); keypoints are mapped
  back to the image's native resolution. Like stdloc, COLMAP puts pixel centres at +0.5, so
  keypoints, ``Camera.K`` and the model share one convention.
* Pairs (:func:`select_pairs`): for each image its ``pairs_per_image`` nearest other images
  under ``d / d_nn + angle / angle_nn`` (camera-centre distance and optical-axis angle, each in
  units of its median nearest-neighbour value, so the score is scale-free); pairs whose optical
  axes differ by more than 90 degrees are never matched.
* Matching (:func:`match_descriptors`): COLMAP's SIFT matching rule (angle between descriptors,
  ratio test 0.8 and cross check in both directions, max angle 0.7 rad) computed with matrix
  products in torch; on a temple-ring pair it returns exactly COLMAP's matches.
  ``pycolmap.match_image_pairs`` implements the same rule with pair lists, but its CPU
  matcher took 13 s for one 9k x 9k pair on two cores, against under a second here.
* Verification: with known poses no two-view model has to be estimated (hloc's default for
  triangulation, ``geometric_verification``): a match is kept when both keypoints lie within
  ``max_reproj_error_px`` of the epipolar lines the poses predict; pairs keeping fewer than
  ``min_num_matches`` are dropped.
* Pose check (:mod:`stdloc.mapping.pose_check`): a pair whose matches mostly miss the poses'
  epipolar lines gets an essential matrix estimated from its matches; when that explains
  them and the poses do not, the poses are inconsistent. The frames are grouped by the pairs
  that do fit their poses, and a warning names the groups (e.g. poses registered
  differently) and the images that fit their poses once rotated by 90, 180 or 270 degrees
  (image files stored rotated), with that rotation. Recorded in ``stats["pose_check"]``.
* Triangulation: ``pycolmap.triangulate_points`` on a ``Reconstruction`` with the given
  ``PINHOLE`` cameras and poses (image ids equal the database's), intrinsics and poses held
  fixed (its bundle adjustment moves only points). Then every point whose largest
  reprojection error exceeds ``max_reproj_error_px`` or whose largest triangulation angle is
  below ``min_tri_angle_deg`` is removed; colours are the mean image colour at the point's
  observations.

The ``work_dir`` holds ``database.db`` and ``sparse/`` (the filtered binary model); both are
rebuilt on every call. Same frames and config give the same points (no RANSAC in the
verification, COLMAP seeded with ``seed``; tested).
"""

from __future__ import annotations

import contextlib
import logging
import shutil
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pycolmap

from stdloc.configs import ConfigDict
from stdloc.data.frames import Frame, PointCloud
from stdloc.imageio import image_size, read_rgb
from stdloc.mapping.pose_check import (
    PairCheck,
    PoseCheck,
    check_pair,
    log_pose_check,
    pose_groups,
    summarize_pose_check,
)
from stdloc.mapping.sift import (
    SiftFeatures,
    descriptor_tensor,
    epipolar_distances,
    extract_sift,
    match_descriptors,
    select_pairs,
    sift_extractor,
)
from stdloc.progress import progress_bar

__all__ = [
    "SiftFeatures",
    "TriangulationConfig",
    "TriangulationResult",
    "descriptor_tensor",
    "extract_sift",
    "match_descriptors",
    "point3d_ids_per_keypoint",
    "select_pairs",
    "sift_extractor",
    "triangulate_frames",
]

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class TriangulationConfig(ConfigDict):
    """Settings of :func:`triangulate_frames`.

    Attributes:
        max_image_size: longest image side SIFT runs at (larger images are downscaled).
        max_num_features: SIFT features kept per image (COLMAP counts them before extra
            orientations, so an image may get somewhat more).
        pairs_per_image: nearest images (by pose) each image is matched with.
        min_tri_angle_deg: points whose largest triangulation angle is smaller are removed.
        max_reproj_error_px: largest reprojection error a kept point may have (native pixels);
            also the epipolar tolerance of the match verification.
        seed: seed of COLMAP's triangulator and bundle adjustment.
        num_threads: threads of COLMAP's SIFT and triangulation, and the torch threads of
            the descriptor matching (:func:`match_descriptors`).
        max_ratio: ratio test of the descriptor matching (COLMAP's 0.8).
        max_distance: largest descriptor angle of a match in radians (COLMAP's 0.7).
        min_num_matches: verified matches a pair needs to enter triangulation (COLMAP's 15).
        min_num_points: fewer triangulated points than this is an error.
        keep_two_view_tracks: also triangulate points seen in only two images (COLMAP's
            ``ignore_two_view_tracks=False``). COLMAP drops them in SfM, where poses are
            uncertain; with known poses they pass the same epipolar, reprojection and angle
            checks. On the 320x240 synthetic room (24 views) they take the map from 1.1k to
            4.1k points and the SIFT + PnP baseline from 4 of 6 queries within 2 cm to all
            six within 3 mm.
    """

    max_image_size: int = 1024
    max_num_features: int = 8192
    pairs_per_image: int = 10
    min_tri_angle_deg: float = 1.5
    max_reproj_error_px: float = 4.0
    seed: int = 0
    num_threads: int = 2
    max_ratio: float = 0.8
    max_distance: float = 0.7
    min_num_matches: int = 15
    min_num_points: int = 50
    keep_two_view_tracks: bool = True

    def __post_init__(self) -> None:
        checks = {
            "max_image_size": self.max_image_size > 0,
            "max_num_features": self.max_num_features > 0,
            "pairs_per_image": self.pairs_per_image >= 1,
            "min_tri_angle_deg": 0.0 < self.min_tri_angle_deg < 90.0,
            "max_reproj_error_px": self.max_reproj_error_px > 0.0,
            "num_threads": self.num_threads >= 1,
            "max_ratio": 0.0 < self.max_ratio <= 1.0,
            "max_distance": self.max_distance > 0.0,
            "min_num_matches": self.min_num_matches >= 1,
            "min_num_points": self.min_num_points >= 1,
        }
        bad = [f"{k}={getattr(self, k)!r}" for k, ok in checks.items() if not ok]
        if bad:
            raise ValueError(f"invalid TriangulationConfig values: {', '.join(bad)}")



@dataclass(frozen=True, eq=False)
class TriangulationResult:
    """Output of :func:`triangulate_frames`.

    Attributes:
        points: the filtered points with colours in [0, 1].
        reconstruction: cameras, fixed poses, every image's SIFT keypoints as ``points2D``
            and the points with their tracks (``Image.points2D[k].point3D_id`` says which
            point keypoint ``k`` observes). Image ``i + 1`` is ``frames[i]``.
        database_path: the COLMAP database (same image ids, keypoints and descriptors).
        pairs: the matched image pairs as 0-based frame indices ``(i, j)``, ``i < j``.
        stats: ``num_images``, ``num_pairs``, ``num_verified_pairs``, ``num_points``,
            ``mean_track_length``, ``mean_reprojection_error_px``, ``pose_check``
            (:func:`~stdloc.mapping.pose_check.summarize_pose_check`: pairs whose matches
            contradict their poses, and the groups of frames whose poses agree),
            ``seconds``.
    """

    points: PointCloud
    reconstruction: pycolmap.Reconstruction
    database_path: Path
    pairs: list[tuple[int, int]]
    stats: dict[str, Any]



def _check_frames(frames: Sequence[Frame]) -> None:
    """Names unique, image files present, image sizes equal to the cameras'."""
    if len(frames) < 2:
        raise ValueError(f"triangulation needs at least 2 posed frames, got {len(frames)}")
    names = [f.name for f in frames]
    if len(set(names)) != len(names):
        dup = sorted({n for n in names if names.count(n) > 1})
        raise ValueError(f"duplicate frame names: {dup[:3]}")
    for f in frames:
        if not Path(f.image_path).is_file():
            raise FileNotFoundError(f"frame {f.name!r}: image file not found: {f.image_path}")
        f.camera.check_image_size(*image_size(f.image_path), what=f"image {f.image_path}")


def _build_reconstruction(frames: Sequence[Frame]) -> pycolmap.Reconstruction:
    """Cameras (PINHOLE, one per frame), trivial rigs/frames and posed images, ids from 1."""
    rec = pycolmap.Reconstruction()
    for image_id, frame in enumerate(frames, start=1):
        cam = frame.camera
        rec.add_camera_with_trivial_rig(pycolmap.Camera(
            camera_id=image_id, model="PINHOLE", width=cam.width, height=cam.height,
            params=[cam.fx, cam.fy, cam.cx, cam.cy]))
        image = pycolmap.Image(name=frame.name, camera_id=image_id, image_id=image_id)
        rec.add_image_with_trivial_frame(image, pycolmap.Rigid3d(cam.w2c[:3, :]))
    return rec


def _write_database(path: Path, rec: pycolmap.Reconstruction,
                    features: Sequence[SiftFeatures]) -> None:
    """Cameras, rigs, frames and images of ``rec`` (same ids) with their SIFT features."""
    with pycolmap.Database.open(path) as db:
        for camera_id in sorted(rec.cameras):
            db.write_camera(rec.cameras[camera_id], use_camera_id=True)
        for rig_id in sorted(rec.rigs):
            db.write_rig(rec.rigs[rig_id], use_rig_id=True)
        for frame_id in sorted(rec.frames):
            db.write_frame(rec.frames[frame_id], use_frame_id=True)
        for image_id in sorted(rec.images):
            db.write_image(rec.images[image_id], use_image_id=True)
            feats = features[image_id - 1]
            db.write_keypoints(image_id, feats.keypoints)
            db.write_descriptors(image_id, pycolmap.FeatureDescriptors(
                pycolmap.FeatureExtractorType.SIFT, feats.descriptors))


def _match_pairs(db_path: Path, frames: Sequence[Frame], features: Sequence[SiftFeatures],
                 pairs: Sequence[tuple[int, int]], config: TriangulationConfig,
                 progress: bool) -> tuple[list[tuple[int, int]], list[int], PoseCheck]:
    """Match and verify ``pairs``; writes matches and two-view geometries, and checks the
    poses of pairs whose matches mostly miss them (:mod:`stdloc.mapping.pose_check`).

    Returns:
        ``(verified pairs, verified matches per pair, the pose check)``.
    """
    desc = [descriptor_tensor(f.descriptors) for f in features]
    verified: list[tuple[int, int]] = []
    counts: list[int] = []
    checks: list[PairCheck] = []
    with pycolmap.Database.open(db_path) as db:
        for i, j in progress_bar(pairs, desc="match pairs", unit="pair", enabled=progress):
            matches = match_descriptors(desc[i], desc[j], config.max_ratio, config.max_distance,
                                        threads=config.num_threads)
            db.write_matches(i + 1, j + 1, matches.astype(np.uint32))
            xy1, xy2 = features[i].xy[matches[:, 0]], features[j].xy[matches[:, 1]]
            dist = epipolar_distances(frames[i].camera, frames[j].camera, xy1, xy2)
            check = check_pair(i, j, frames[i].camera, frames[j].camera, xy1, xy2,
                               config.max_reproj_error_px, dist=dist, seed=config.seed)
            checks.append(check)
            inliers = matches[dist <= config.max_reproj_error_px]
            counts.append(len(inliers))
            if len(inliers) < config.min_num_matches:
                continue
            geometry = pycolmap.TwoViewGeometry()
            geometry.config = pycolmap.TwoViewGeometryConfiguration.CALIBRATED
            geometry.inlier_matches = inliers.astype(np.uint32)
            db.write_two_view_geometry(i + 1, j + 1, geometry)
            verified.append((i, j))
    agreeing = [(c.i, c.j) for c in checks if c.agrees(config.min_num_matches)]
    return verified, counts, PoseCheck(checks, pose_groups(len(frames), agreeing))


@contextlib.contextmanager
def _quiet_colmap() -> Iterator[None]:
    """COLMAP's per-image INFO lines off (warnings stay); stdloc logs the summary."""
    level = pycolmap.logging.minloglevel
    pycolmap.logging.minloglevel = 1
    try:
        yield
    finally:
        pycolmap.logging.minloglevel = level


def _pipeline_options(config: TriangulationConfig) -> pycolmap.IncrementalPipelineOptions:
    """COLMAP options: poses and intrinsics fixed, this config's thresholds and seed."""
    options = pycolmap.IncrementalPipelineOptions()
    options.min_num_matches = config.min_num_matches
    options.num_threads = config.num_threads
    options.random_seed = config.seed
    options.extract_colors = False  # colours are averaged over the observations here
    options.ba_refine_focal_length = False
    options.ba_refine_principal_point = False
    options.ba_refine_extra_params = False
    options.ba_refine_sensor_from_rig = False
    mapper = options.mapper
    mapper.filter_max_reproj_error = config.max_reproj_error_px
    mapper.filter_min_tri_angle = config.min_tri_angle_deg
    mapper.num_threads = config.num_threads
    mapper.random_seed = config.seed
    tri = options.triangulation
    tri.min_angle = config.min_tri_angle_deg
    tri.merge_max_reproj_error = config.max_reproj_error_px
    tri.complete_max_reproj_error = config.max_reproj_error_px
    tri.random_seed = config.seed
    tri.ignore_two_view_tracks = not config.keep_two_view_tracks
    return options


def _observations(rec: pycolmap.Reconstruction
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Every track element: ``(point3D ids [P], point index [O], image id [O], xy [O, 2])``."""
    ids = np.array(sorted(rec.points3D), dtype=np.int64)
    pidx, iid, xy = [], [], []
    for k, pid in enumerate(ids):
        for el in rec.points3D[int(pid)].track.elements:
            pidx.append(k)
            iid.append(el.image_id)
            xy.append(rec.images[el.image_id].points2D[el.point2D_idx].xy)
    return (ids, np.asarray(pidx, np.int64), np.asarray(iid, np.int64),
            np.asarray(xy, np.float64).reshape(-1, 2))


def _reprojection_errors(xyz: np.ndarray, pidx: np.ndarray, iid: np.ndarray, xy: np.ndarray,
                         frames: Sequence[Frame]) -> tuple[np.ndarray, np.ndarray]:
    """Per-observation pixel error and unit ray (world) from the camera centre. -> [O], [O, 3]"""
    w2c = np.stack([f.camera.w2c for f in frames])[iid - 1]  # [O, 4, 4]
    K = np.stack([f.camera.K for f in frames])[iid - 1]  # [O, 3, 3]
    X = xyz[pidx]  # [O, 3]
    Xc = np.einsum("oij,oj->oi", w2c[:, :3, :3], X) + w2c[:, :3, 3]
    uv = np.einsum("oij,oj->oi", K, Xc)
    z = Xc[:, 2]
    proj = uv[:, :2] / np.where(np.abs(z) > 1e-12, z, 1e-12)[:, None]
    err = np.where(z > 0, np.linalg.norm(proj - xy, axis=1), np.inf)
    centers = -np.einsum("oji,oj->oi", w2c[:, :3, :3], w2c[:, :3, 3])  # R^T t
    ray = X - centers
    ray /= np.maximum(np.linalg.norm(ray, axis=1, keepdims=True), 1e-12)
    return err, ray


def _max_tri_angle_deg(pidx: np.ndarray, ray: np.ndarray, num_points: int) -> np.ndarray:
    """Largest angle between two observation rays of each point. -> # [P] degrees"""
    counts = np.bincount(pidx, minlength=num_points)
    lmax = int(counts.max()) if len(counts) else 0
    rays = np.zeros((num_points, max(lmax, 1), 3))
    valid = np.zeros((num_points, max(lmax, 1)), dtype=bool)
    order = np.argsort(pidx, kind="stable")
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    slot = np.arange(len(pidx)) - starts[pidx[order]]
    rays[pidx[order], slot] = ray[order]
    valid[pidx[order], slot] = True
    cos = np.einsum("pad,pbd->pab", rays, rays)  # [P, L, L]
    cos = np.where(valid[:, :, None] & valid[:, None, :], cos, 1.0)
    return np.degrees(np.arccos(np.clip(cos.min(axis=(1, 2)), -1.0, 1.0)))


def _filter_points(rec: pycolmap.Reconstruction, frames: Sequence[Frame],
                   config: TriangulationConfig) -> tuple[np.ndarray, ...]:
    """Delete points over the error / under the angle limit; the kept points' arrays.

    Returns:
        ``(ids [P], xyz [P, 3], point index [O], image id [O], xy [O, 2], reprojection error
        [O])`` of the kept points and their observations.
    """
    ids, pidx, iid, xy = _observations(rec)
    xyz = np.array([rec.points3D[int(p)].xyz for p in ids], dtype=np.float64).reshape(-1, 3)
    err, ray = _reprojection_errors(xyz, pidx, iid, xy, frames)
    worst = np.zeros(len(ids))
    np.maximum.at(worst, pidx, err)
    angle = _max_tri_angle_deg(pidx, ray, len(ids))
    keep = (worst <= config.max_reproj_error_px) & (angle >= config.min_tri_angle_deg)
    for pid in ids[~keep]:
        rec.delete_point3D(int(pid))
    remap = np.cumsum(keep) - 1
    obs = keep[pidx]
    logger.info("point filter: kept %d of %d points (removed %d over %.1f px, %d under %.1f deg)",
                int(keep.sum()), len(ids), int((worst > config.max_reproj_error_px).sum()),
                config.max_reproj_error_px, int((angle < config.min_tri_angle_deg).sum()),
                config.min_tri_angle_deg)
    return ids[keep], xyz[keep], remap[pidx[obs]], iid[obs], xy[obs], err[obs]


def _point_colors(frames: Sequence[Frame], num_points: int, pidx: np.ndarray,
                  iid: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Mean RGB in [0, 1] of each point over its observations (nearest pixel). -> # [P, 3]"""
    total = np.zeros((num_points, 3))
    count = np.zeros(num_points)
    for image_id in np.unique(iid):
        sel = np.nonzero(iid == image_id)[0]
        rgb = read_rgb(frames[int(image_id) - 1].image_path) / 255.0  # [H, W, 3] float64
        u = np.clip(np.floor(xy[sel, 0]).astype(int), 0, rgb.shape[1] - 1)
        v = np.clip(np.floor(xy[sel, 1]).astype(int), 0, rgb.shape[0] - 1)
        np.add.at(total, pidx[sel], rgb[v, u])
        np.add.at(count, pidx[sel], 1.0)
    return total / np.maximum(count, 1.0)[:, None]


def _image_root(frames: Sequence[Frame], fallback: Path) -> Path:
    """The folder that ``name`` is relative to for every frame (COLMAP reads colours there)."""
    roots = set()
    for f in frames:
        path, name = Path(f.image_path), Path(f.name)
        if path.parts[-len(name.parts):] != name.parts:
            return fallback
        roots.add(Path(*path.parts[:-len(name.parts)]))
    return roots.pop() if len(roots) == 1 else fallback


def point3d_ids_per_keypoint(rec: pycolmap.Reconstruction, image_id: int) -> np.ndarray:
    """The point3D id each keypoint of image ``image_id`` observes (-1: none). -> # [N] int64"""
    image = rec.images[image_id]
    out = np.full(image.num_points2D(), -1, dtype=np.int64)
    for k in image.get_observation_point2D_idxs():
        out[k] = image.points2D[k].point3D_id
    return out


def triangulate_frames(frames: Sequence[Frame], work_dir: str | Path,
                       config: TriangulationConfig = TriangulationConfig(),
                       progress: bool = True) -> TriangulationResult:
    """Triangulate a point cloud from posed frames with fixed poses and intrinsics.

    See the module docstring for the steps. ``work_dir`` gets ``database.db`` and ``sparse/``
    (binary model of the filtered reconstruction), both replaced on every call.

    Args:
        frames: posed images (``name``, absolute ``image_path``, ``camera`` with ``K`` and
            ``w2c`` at the image's native resolution). Frame ``i`` becomes image ``i + 1``.
        work_dir: folder for the database and the model (created).
        config: triangulation settings.
        progress: show progress bars.

    Returns:
        A :class:`TriangulationResult`.

    Raises:
        ValueError: fewer than 2 frames, duplicate names, an image whose size is not its
            camera's, or fewer than ``config.min_num_points`` points triangulated.
        FileNotFoundError: an image file is missing.
    """
    t0 = time.perf_counter()
    frames = list(frames)
    _check_frames(frames)
    logger.info("triangulating %d posed frames: %s", len(frames), config.to_dict())
    work_dir = Path(work_dir)
    work_dir.mkdir(parents=True, exist_ok=True)
    db_path = work_dir / "database.db"
    db_path.unlink(missing_ok=True)
    model_dir = work_dir / "sparse"
    shutil.rmtree(model_dir, ignore_errors=True)
    model_dir.mkdir(parents=True)

    extractor = sift_extractor(config.max_num_features, config.num_threads)
    features = [extract_sift(f.image_path, config.max_image_size, config.max_num_features,
                             extractor=extractor)
                for f in progress_bar(frames, desc="SIFT", unit="image", enabled=progress)]
    logger.info("SIFT: median %d features per image (max side %d)",
                int(np.median([len(f) for f in features])), config.max_image_size)
    rec = _build_reconstruction(frames)
    _write_database(db_path, rec, features)
    pairs = select_pairs([f.camera for f in frames], config.pairs_per_image)
    verified, counts, pose_check = _match_pairs(db_path, frames, features, pairs, config,
                                                progress)
    num_verified = len(verified)
    names = [f.name for f in frames]
    log_pose_check(pose_check, names)
    logger.info("matched %d pairs (%d images x %d neighbours): %d verified, median %d "
                "verified matches", len(pairs), len(frames), config.pairs_per_image,
                num_verified, int(np.median(counts)) if counts else 0)
    if num_verified == 0:
        raise ValueError(f"no image pair kept {config.min_num_matches} verified matches "
                         f"({len(pairs)} pairs of {len(frames)} images matched); the images "
                         "may be textureless or their poses wrong")

    with _quiet_colmap():
        rec = pycolmap.triangulate_points(rec, db_path, _image_root(frames, work_dir),
                                          model_dir, clear_points=True,
                                          options=_pipeline_options(config),
                                          refine_intrinsics=False)
    ids, xyz, pidx, iid, xy, err = _filter_points(rec, frames, config)
    if len(ids) < config.min_num_points:
        raise ValueError(f"only {len(ids)} points triangulated (min_num_points="
                         f"{config.min_num_points}) from {num_verified} verified of "
                         f"{len(pairs)} matched pairs of {len(frames)} images")
    rgb = _point_colors(frames, len(ids), pidx, iid, xy)
    for pid, color in zip(ids, np.clip(np.round(rgb * 255.0), 0, 255).astype(np.uint8),
                          strict=True):
        rec.points3D[int(pid)].color = color
    rec.write_binary(str(model_dir))
    stats = {
        "num_images": len(frames),
        "num_pairs": len(pairs),
        "num_verified_pairs": num_verified,
        "num_points": len(ids),
        "mean_track_length": float(len(pidx) / len(ids)),
        "mean_reprojection_error_px": float(np.mean(err)),
        "pose_check": summarize_pose_check(pose_check, names),
        "seconds": time.perf_counter() - t0,
    }
    logger.info("triangulated %d points (mean track length %.2f, mean reprojection error "
                "%.3f px) in %.1f s", stats["num_points"], stats["mean_track_length"],
                stats["mean_reprojection_error_px"], stats["seconds"])
    return TriangulationResult(PointCloud(xyz, rgb), rec, db_path, list(pairs), stats)
