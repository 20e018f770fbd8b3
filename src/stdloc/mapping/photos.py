"""Map stage ``photos``: the mapping photos' keypoints and descriptors -> ``photos.npz``.

The photo refinement (:mod:`stdloc.localize.photos`) matches a query with the mapping photos
nearest its pose. Their features are computed here once, at mapping time, with the map's own
extractor at ``longest_edge`` (default 1,024 px, never above a photo's native size: the
resolution the SIFT + PnP baseline reads its photos at), and stored with each photo's camera
(:mod:`stdloc.photodb`). The stage needs the photos and their poses only, not the Gaussians,
so it can be added to a finished map (``stdloc map`` resumes at the missing stage).

**Tracks**: each photo is matched with its ``track_photos`` nearest photos (mutual nearest
neighbours above ``min_similarity``, within ``max_track_error_px`` of the epipolar lines the
known poses predict); the matches are joined into tracks (connected
components; a track holding two keypoints of one photo is dropped), and every track is
triangulated from its photos' known poses (linear DLT) and kept when it reprojects within
``max_track_error_px`` in each photo and its rays span at least ``min_track_angle_deg``. A
query keypoint matched with a tracked keypoint then has its 3D point without needing a second
match of its own.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from tqdm import tqdm

from stdloc.configs import ConfigDict
from stdloc.data.frames import Frame
from stdloc.data.preprocess import load_mask
from stdloc.features.base import DenseExtractor
from stdloc.features.keypoints import detect_and_describe
from stdloc.geometry import triangulate_observations
from stdloc.imageio import read_rgb
from stdloc.localize.matching import mutual_nearest_neighbours
from stdloc.photodb import PhotoDatabase
from stdloc.tensor_ops import resize_image

__all__ = ["PhotoStageConfig", "build_photos", "epipolar_distance", "photo_side",
           "triangulate_tracks"]

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class PhotoStageConfig(ConfigDict):
    """Settings of the ``photos`` stage.

    Attributes:
        enabled: build the stage (False: the map has no photos and localizes with the
            paper's sparse-to-dense pipeline alone).
        longest_edge: the photos' resolution for keypoints (a photo's native size if smaller).
            On temple-ring (640x480 photos, 160-px map), the refined median was 1.05 mm at 320
            px, 0.35 mm at 480 and 0.24 mm at 640.
        upsample_below: photos whose longest side is below this are upsampled 2x (bicubic;
            never past ``longest_edge``) before their keypoints are detected, as SIFT's first
            octave doubles an image. The demo room's 160x120 photos: 7.7 mm read at 160 px,
            3.6 mm at 320 (without tracks); with tracks 2.5 mm at 320 and 2.9 mm at 640. The
            object's 320x240 photos: 1.9 mm at 320 and 1.2 mm at 640.
        max_keypoints: keypoints per photo, strongest first.
        nms_radius: non-maximum suppression radius in pixels.
        track_photos: photos each photo is matched with for the tracks (0: no tracks; the
            refinement then triangulates only through the query's own matches).
        min_similarity: cosine similarity of a track's matches.
        max_track_error_px: a track's largest reprojection error in any of its photos.
        min_track_angle_deg: the smallest largest angle between a track's rays.
    """

    enabled: bool = True
    longest_edge: int = 1024
    upsample_below: int = 640
    max_keypoints: int = 2048
    nms_radius: int = 2
    track_photos: int = 5
    min_similarity: float = 0.75
    max_track_error_px: float = 1.0
    min_track_angle_deg: float = 1.5

    def __post_init__(self) -> None:
        if (self.longest_edge < 16 or self.upsample_below < 0 or self.max_keypoints < 8
                or self.nms_radius < 0 or self.track_photos < 0
                or self.max_track_error_px <= 0):
            raise ValueError(f"invalid PhotoStageConfig: longest_edge={self.longest_edge} "
                             f"(>= 16), upsample_below={self.upsample_below} (>= 0), "
                             f"max_keypoints={self.max_keypoints} (>= 8), nms_radius="
                             f"{self.nms_radius} (>= 0), track_photos={self.track_photos} "
                             f"(>= 0), max_track_error_px={self.max_track_error_px} (> 0)")


def photo_side(native: int, config: PhotoStageConfig) -> int:
    """The longest side a photo of longest side ``native`` is read at (``upsample_below``,
    ``longest_edge``)."""
    return min(2 * native if native < config.upsample_below else native, config.longest_edge)


def _photo(frame: Frame, config: PhotoStageConfig) -> tuple[torch.Tensor, Any]:
    """A frame's image at :func:`photo_side` and its camera there."""
    cam = frame.camera
    side = max(cam.width, cam.height)
    if photo_side(side, config) != side:
        cam = cam.with_longest_edge(photo_side(side, config))
    image = torch.from_numpy(read_rgb(frame.image_path).astype(np.float32) / 255.0)
    frame.camera.check_image_size(image.shape[1], image.shape[0],
                                  what=f"mapping image {frame.image_path}")
    return resize_image(image, cam.width, cam.height), cam


def epipolar_distance(db: PhotoDatabase, f: int, g: int, xf: np.ndarray,
                      xg: np.ndarray) -> np.ndarray:
    """Symmetric distance in pixels of matched points ``xf`` # [M, 2] (photo ``f``) and ``xg``
    # [M, 2] (photo ``g``) from the epipolar lines the photos' known poses predict. # [M]"""
    rel = db.w2c[g] @ np.linalg.inv(db.w2c[f])  # f's camera -> g's camera
    t = rel[:3, 3]
    tx = np.array([[0.0, -t[2], t[1]], [t[2], 0.0, -t[0]], [-t[1], t[0], 0.0]])
    fundamental = np.linalg.inv(db.intrinsics[g]).T @ tx @ rel[:3, :3] @ np.linalg.inv(
        db.intrinsics[f])
    hf = np.concatenate([xf, np.ones((len(xf), 1))], axis=1)
    hg = np.concatenate([xg, np.ones((len(xg), 1))], axis=1)
    line_g = hf @ fundamental.T  # lines in g  [M, 3]
    line_f = hg @ fundamental  # lines in f
    residual = np.abs((hg * line_g).sum(1))
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.maximum(residual / np.linalg.norm(line_g[:, :2], axis=1).clip(1e-12),
                          residual / np.linalg.norm(line_f[:, :2], axis=1).clip(1e-12))


def _pair_matches(db: PhotoDatabase, config: PhotoStageConfig, extent: float
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Matches of every photo with its ``track_photos`` nearest, as global keypoint indices
    ``(a # [E], b # [E])`` (each unordered pair of photos matched once)."""
    pairs = set()
    for f in range(len(db)):
        for g in db.nearest(db.w2c[f], config.track_photos + 1, extent):
            if int(g) != f:
                pairs.add((min(f, int(g)), max(f, int(g))))
    a, b = [], []
    for f, g in sorted(pairs):
        (xa, da), (xg, dg) = db.photo(f), db.photo(g)
        if len(da) == 0 or len(dg) == 0:
            continue
        ia, ib = mutual_nearest_neighbours(da @ dg.T, config.min_similarity)
        ia, ib = ia.numpy(), ib.numpy()
        near = epipolar_distance(db, f, g, xa[ia], xg[ib]) < config.max_track_error_px
        a.append(ia[near] + db.offsets[f])
        b.append(ib[near] + db.offsets[g])
    empty = np.zeros(0, dtype=np.int64)
    return (np.concatenate(a) if a else empty), (np.concatenate(b) if b else empty)


def triangulate_tracks(db: PhotoDatabase, config: PhotoStageConfig, extent: float
                       ) -> tuple[np.ndarray, dict[str, Any]]:
    """Each keypoint's 3D point from the tracks (module docstring); NaN where none.

    Returns:
        ``(points # [N, 3] float32, metrics)``.
    """
    n = len(db.keypoints)
    points = np.full((n, 3), np.nan, dtype=np.float32)
    if config.track_photos == 0 or len(db) < 2:
        return points, {"num_tracks": 0, "num_tracked_keypoints": 0}
    a, b = _pair_matches(db, config, extent)
    graph = coo_matrix((np.ones(len(a)), (a, b)), shape=(n, n))
    _, labels = connected_components(graph, directed=False)
    photo = db.photo_of_keypoint
    size = np.bincount(labels)
    nodes = np.nonzero(size[labels] >= 2)[0]
    order = nodes[np.argsort(labels[nodes], kind="stable")]
    track, start, length = np.unique(labels[order], return_index=True, return_counts=True)
    # photos per track: a track with two keypoints of one photo is dropped
    seen = np.unique(labels[order].astype(np.int64) * len(db) + photo[order]) // len(db)
    keep = np.bincount(seen, minlength=size.size)[track] == length
    track, start, length = track[keep], start[keep], length[keep]
    if len(track) == 0:
        return points, {"num_tracks": 0, "num_tracked_keypoints": 0}
    views = int(length.max())
    slot = np.arange(views)[None, :]
    valid = slot < length[:, None]  # [M, V]
    members = order[np.minimum(start[:, None] + slot, len(order) - 1)]  # [M, V]
    proj = db.projections()[photo[members]]  # [M, V, 3, 4]
    xy = db.keypoints[members].astype(np.float64)
    X, ok = triangulate_observations(proj, xy, valid, config.max_track_error_px)
    rays = X[:, None, :] - db.centers[photo[members]]  # [M, V, 3]
    rays /= np.linalg.norm(rays, axis=2, keepdims=True).clip(1e-12)
    cos = np.einsum("mvi,mwi->mvw", rays, rays)
    pair_valid = valid[:, :, None] & valid[:, None, :]
    widest = np.degrees(np.arccos(np.where(pair_valid, cos, 1.0).clip(-1.0, 1.0).min((1, 2))))
    ok &= widest >= config.min_track_angle_deg
    for v in range(views):
        rows = ok & valid[:, v]
        points[members[rows, v]] = X[rows].astype(np.float32)
    return points, {"num_tracks": int(ok.sum()),
                    "num_tracked_keypoints": int(np.isfinite(points[:, 0]).sum()),
                    "num_pair_matches": int(len(a))}


def build_photos(frames: Sequence[Frame], extractor: DenseExtractor, config: PhotoStageConfig,
                 progress: bool = True, extent: float = 1.0
                 ) -> tuple[PhotoDatabase, dict[str, Any]]:
    """Keypoints, descriptors and tracks of every mapping frame.

    Args:
        extent: the mapping cameras' extent (the scale of the nearest-photo distances).

    Returns:
        ``(database, metrics)``: metrics hold the keypoints per photo, the tracks and the
        seconds.
    """
    if not frames:
        raise ValueError("photos stage: no mapping frames")
    t0 = time.perf_counter()
    names, sizes, Ks, w2cs, offsets, points, descs = [], [], [], [], [0], [], []
    for frame in tqdm(frames, desc="photos", disable=not progress, leave=False):
        image, cam = _photo(frame, config)
        mask = None
        if frame.mask_path is not None:
            mask = load_mask(frame, (cam.width, cam.height)).numpy()
        feats = detect_and_describe(extractor, image, config.max_keypoints, config.nms_radius,
                                    mask)
        names.append(frame.name)
        sizes.append((cam.width, cam.height))
        Ks.append(cam.K)
        w2cs.append(cam.w2c)
        points.append(feats.xy.astype(np.float32))
        descs.append(feats.descriptors.numpy().astype(np.float16))
        offsets.append(offsets[-1] + len(feats))
    db = PhotoDatabase(names, np.array(sizes, dtype=np.int64).reshape(-1, 2),
                       np.array(Ks, dtype=np.float64).reshape(-1, 3, 3),
                       np.array(w2cs, dtype=np.float64).reshape(-1, 4, 4),
                       np.array(offsets, dtype=np.int64),
                       np.concatenate(points), np.concatenate(descs),
                       np.zeros((0, 3), np.float32), config.to_dict())
    tracked, track_metrics = triangulate_tracks(db, config, extent)
    db = dataclasses.replace(db, points=tracked)
    counts = np.diff(db.offsets)
    seconds = time.perf_counter() - t0
    logger.info("photos: %d photos at up to %d px, %.0f keypoints each (median), %d tracks, "
                "%.1f s", len(db), db.longest_edge,
                float(np.median(counts)) if len(counts) else 0.0, track_metrics["num_tracks"],
                seconds)
    return db, {**track_metrics, "num_photos": len(db), "num_keypoints": int(db.offsets[-1]),
                "median_keypoints": float(np.median(counts)) if len(counts) else 0.0,
                "longest_edge": db.longest_edge, "seconds": seconds}
