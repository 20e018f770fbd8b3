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
components; a component holding two keypoints of one photo is dropped, or with
``split_tracks`` split: its matches joined again strongest first, skipping any that would
join two keypoints of one photo), and every track is
triangulated from its photos' known poses (linear DLT) and kept when it reprojects within
``max_track_error_px`` in each photo and its rays span at least ``min_track_angle_deg``. A
query keypoint matched with a tracked keypoint then has its 3D point without needing a second
match of its own.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from stdloc.configs import ConfigDict, check_values
from stdloc.data.frames import Frame
from stdloc.data.preprocess import load_mask
from stdloc.features.base import DenseExtractor
from stdloc.features.keypoints import detect_and_describe, keypoint_budget
from stdloc.features.registry import available_extractors
from stdloc.geometry import triangulate_observations
from stdloc.imageio import read_rgb
from stdloc.localize.matching import mutual_nearest_neighbours
from stdloc.localize.photos import keypoints_rule, match_scale, similarity_rule
from stdloc.mapping.sift import epipolar_distances
from stdloc.photodb import DEFAULT_RETRIEVAL_WORDS, PhotoDatabase, load_photos, save_photos
from stdloc.progress import progress_bar
from stdloc.tensor_ops import resize_image

__all__ = ["PhotoStageConfig", "build_photos", "photo_side", "triangulate_tracks"]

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
        strong_score: keypoints past ``max_keypoints`` that score at least this are kept
            too, up to ``strong_max_keypoints`` in all (:class:`~stdloc.features.keypoints.
            KeypointBudget`); None (default): the strongest ``max_keypoints`` only.
        strong_max_keypoints: the most keypoints ``strong_score`` may give.
        track_photos: photos each photo is matched with for the tracks (0: no tracks; the
            refinement then triangulates only through the query's own matches).
        min_similarity: cosine similarity of a track's matches.
        max_track_error_px: a track's largest reprojection error in any of its photos.
        min_track_angle_deg: the smallest largest angle between a track's rays.
        retrieval_words: visual words of the photos' retrieval index (:mod:`stdloc.retrieval`;
            its vectors have ``retrieval_words * D`` dimensions).
        split_tracks: split a component that holds two keypoints of one photo (its matches
            joined again strongest first, skipping those that would join two keypoints of
            one photo) instead of dropping it. Off by default: the split tracks made the
            final poses worse on 6 of temple-ring's 9 queries (median 0.333 against 0.279
            mm) and 12 of the demo room's 20 (docs/tuning.md), although such components hold
            8-20 % of the tracked keypoints.
        extractor: the photos' keypoint extractor, for the photos and the query's keypoints
            of the photo refinement (and a chunked map's routing), e.g. ``"alike-n"``; None:
            the map's own (the Gaussians' feature extractor). The Gaussians, landmarks and
            the dense stage keep the map's.
    """

    enabled: bool = True
    longest_edge: int = 1024
    upsample_below: int = 640
    max_keypoints: int = 2048
    nms_radius: int = 2
    strong_score: float | None = None
    strong_max_keypoints: int = 8192
    track_photos: int = 5
    min_similarity: float = 0.75
    max_track_error_px: float = 1.0
    min_track_angle_deg: float = 1.5
    retrieval_words: int = DEFAULT_RETRIEVAL_WORDS
    split_tracks: bool = False
    extractor: str | None = None

    def __post_init__(self) -> None:
        known = available_extractors()
        check_values(self, {
            "extractor": (self.extractor is None or self.extractor in known,
                          f"None or one of {', '.join(known)}"),
            "longest_edge": (self.longest_edge >= 16, ">= 16"),
            "upsample_below": (self.upsample_below >= 0, ">= 0"),
            "max_keypoints": keypoints_rule(self.max_keypoints),
            "nms_radius": (self.nms_radius >= 0, ">= 0"),
            "strong_score": (self.strong_score is None or 0.0 <= self.strong_score <= 1.0,
                             "None or in [0, 1]"),
            "strong_max_keypoints": keypoints_rule(self.strong_max_keypoints),
            "track_photos": (self.track_photos >= 0, ">= 0"),
            "min_similarity": similarity_rule(self.min_similarity),
            "max_track_error_px": (self.max_track_error_px > 0, "> 0"),
            "min_track_angle_deg": (0.0 <= self.min_track_angle_deg < 90.0, "in [0, 90)"),
            "retrieval_words": (self.retrieval_words >= 1, ">= 1")})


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


def _pair_matches(db: PhotoDatabase, config: PhotoStageConfig, extent: float
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Matches of every photo with its ``track_photos`` nearest, as global keypoint indices
    ``(a # [E], b # [E])`` with their cosine similarities ``# [E] float32`` (each unordered
    pair of photos matched once; the descriptors of two photos are read at a time)."""
    pairs = set()
    for f in range(len(db)):
        for g in db.nearest(db.w2c[f], config.track_photos + 1, extent):
            if int(g) != f:
                pairs.add((min(f, int(g)), max(f, int(g))))
    index = np.int32 if db.offsets[-1] < np.iinfo(np.int32).max else np.int64
    # one score buffer for every pair: a fresh [K, K] block per pair let glibc's dynamic
    # mmap threshold move the blocks into the heap, which then grew to 6-12 GB at 1,000
    # photos (docs/tuning.md, "Thousands of photos on one machine")
    most = int(np.diff(db.offsets).max()) if len(db) else 0
    buffer = torch.empty(most * most)
    cameras = [db.camera(f) for f in range(len(db))]
    a, b, sim = [], [], []
    for f, g in progress_bar(sorted(pairs), desc="photo pairs", unit="pair",
                     leave=False):
        (xa, da), (xg, dg) = db.photo(f), db.photo(g)
        if len(da) == 0 or len(dg) == 0:
            continue
        scores = torch.mm(da, dg.T, out=buffer[:len(da) * len(dg)].view(len(da), len(dg)))
        ia, ib = mutual_nearest_neighbours(scores, config.min_similarity)
        ia, ib = ia.numpy(), ib.numpy()
        near = epipolar_distances(cameras[f], cameras[g], xa[ia],
                                  xg[ib]) < config.max_track_error_px
        ia, ib = ia[near], ib[near]
        a.append((ia + db.offsets[f]).astype(index))
        b.append((ib + db.offsets[g]).astype(index))
        sim.append((da[ia] * dg[ib]).sum(1).numpy())
    if not a:
        return np.zeros(0, index), np.zeros(0, index), np.zeros(0, np.float32)
    return np.concatenate(a), np.concatenate(b), np.concatenate(sim)


def _conflicted(labels: np.ndarray, photo: np.ndarray) -> np.ndarray:
    """Which components of ``labels`` # [N] hold two keypoints of one photo (``photo``
    # [N]). # [max(labels) + 1] bool"""
    n_labels = int(labels.max()) + 1 if len(labels) else 0
    span = int(photo.max()) + 1 if len(photo) else 1
    per_label = np.bincount(np.unique(labels.astype(np.int64) * span + photo) // span,
                            minlength=n_labels)
    return np.bincount(labels, minlength=n_labels) > per_label


def _drop_conflicts(labels: np.ndarray, photo: np.ndarray) -> np.ndarray:
    """``labels`` # [N] with the keypoints of the components that hold two keypoints of one
    photo made singletons (no track). # [N]"""
    conflicted = _conflicted(labels, photo)
    out = labels.astype(np.int64).copy()
    bad = np.nonzero(conflicted[labels])[0]
    out[bad] = len(conflicted) + np.arange(len(bad))
    return out


def _split_tracks(labels: np.ndarray, photo: np.ndarray, a: np.ndarray, b: np.ndarray,
                  sim: np.ndarray) -> np.ndarray:
    """Split the components that hold two keypoints of one photo (``labels`` # [N] from the
    match graph ``a``-``b`` # [E]): their matches are joined again strongest first, and a
    match that would put two keypoints of one photo into one track is skipped. Returns the
    new labels. # [N]"""
    conflicted = _conflicted(labels, photo)
    n_labels = len(conflicted)
    if not conflicted.any():
        return labels
    edges = np.nonzero(conflicted[labels[a]])[0]
    edges = edges[np.argsort(-sim[edges], kind="stable")]
    nodes, local = np.unique(np.concatenate([a[edges], b[edges]]), return_inverse=True)
    ua, ub = local[:len(edges)].tolist(), local[len(edges):].tolist()
    parent = list(range(len(nodes)))
    members: list[set[int]] = [{int(p)} for p in photo[nodes]]

    def find(x: int) -> int:
        while parent[x] != x:
            parent[x] = parent[parent[x]]
            x = parent[x]
        return x

    for u, v in zip(ua, ub, strict=True):
        ru, rv = find(u), find(v)
        if ru == rv or not members[ru].isdisjoint(members[rv]):
            continue
        if len(members[ru]) < len(members[rv]):
            ru, rv = rv, ru
        parent[rv] = ru
        members[ru] |= members[rv]
        members[rv] = set()
    roots = np.array([find(x) for x in range(len(nodes))], dtype=np.int64)
    out = labels.astype(np.int64).copy()
    out[nodes] = n_labels + roots
    return out


#: Observations per triangulation batch (bounds the batch's temporaries: about 1 KB each).
_TRACK_BATCH = 1 << 16


def _triangulate_group(db: PhotoDatabase, members: np.ndarray, photo: np.ndarray,
                       config: PhotoStageConfig, points: np.ndarray) -> int:
    """Triangulate tracks of one length ``L`` (``members`` # [M, L] global keypoint indices,
    ``photo`` # [M, L] their photos) into ``points`` # [N, 3] in place, in batches; returns
    the tracks kept."""
    length = members.shape[1]
    batch = max(1, min(_TRACK_BATCH // length, (_TRACK_BATCH * 4) // (length * length)))
    projections, centers = db.projections(), db.centers
    kept = 0
    for lo in range(0, len(members), batch):
        m, p = members[lo:lo + batch], photo[lo:lo + batch]
        X, ok = triangulate_observations(projections[p], db.keypoints[m].astype(np.float64),
                                         np.ones(m.shape, dtype=bool),
                                         config.max_track_error_px)
        rays = X[:, None, :] - centers[p]  # [m, L, 3]
        rays /= np.linalg.norm(rays, axis=2, keepdims=True).clip(1e-12)
        cos = np.einsum("mvi,mwi->mvw", rays, rays).clip(-1.0, 1.0).min((1, 2))
        ok &= np.degrees(np.arccos(cos)) >= config.min_track_angle_deg
        points[m[ok]] = X[ok, None, :].astype(np.float32)
        kept += int(ok.sum())
    return kept


def triangulate_tracks(db: PhotoDatabase, config: PhotoStageConfig, extent: float,
                       out: np.ndarray | None = None) -> tuple[np.ndarray, dict[str, Any]]:
    """Each keypoint's 3D point from the tracks (module docstring); NaN where none.

    Tracks are grouped by their length, so none is padded to the longest, and triangulated
    in batches: time and memory grow with the keypoints and matches, not with the longest
    track.

    Args:
        out: where to write the points (e.g. a file-backed memory map) # [N, 3] float32;
            None: a new array.

    Returns:
        ``(points # [N, 3] float32, metrics)``.
    """
    n = int(db.offsets[-1])
    points = np.empty((n, 3), dtype=np.float32) if out is None else out
    points[:] = np.nan
    if config.track_photos == 0 or len(db) < 2:
        return points, {"num_tracks": 0, "num_tracked_keypoints": 0}
    a, b, sim = _pair_matches(db, config, extent)
    graph = coo_matrix((np.ones(len(a), dtype=np.int8), (a, b)), shape=(n, n))
    _, labels = connected_components(graph, directed=False)
    del graph
    photo = db.photo_of_keypoint
    if config.split_tracks:
        labels = _split_tracks(labels, photo, a, b, sim)
    else:
        labels = _drop_conflicts(labels, photo)
    num_matches = len(a)
    del a, b, sim
    _, labels = np.unique(labels, return_inverse=True)
    size = np.bincount(labels)
    nodes = np.nonzero(size[labels] >= 2)[0]
    order = nodes[np.argsort(labels[nodes], kind="stable")]  # tracks' keypoints, by track
    _, start, length = np.unique(labels[order], return_index=True, return_counts=True)
    kept, longest = 0, int(length.max()) if len(length) else 0
    for size_l in np.unique(length):
        first = start[length == size_l]
        members = order[first[:, None] + np.arange(size_l)]
        kept += _triangulate_group(db, members, photo[members], config, points)
    return points, {"num_tracks": kept,
                    "num_tracked_keypoints": int(np.isfinite(points[:, 0]).sum()),
                    "num_pair_matches": int(num_matches), "longest_track": longest}


def build_photos(frames: Sequence[Frame], extractor: DenseExtractor, config: PhotoStageConfig,
                 path: str | os.PathLike[str], progress: bool = True, extent: float = 1.0
                 ) -> tuple[PhotoDatabase, dict[str, Any]]:
    """Keypoints, descriptors, tracks and the retrieval index of every mapping frame, written
    to ``path`` (``photos.npz``, atomically).

    Memory stays flat in the number of photos: each photo's keypoints and descriptors are
    appended to scratch files beside ``path`` as they are computed, the tracks read the
    descriptors of two photos at a time from there, and the file is written from them
    streamed.

    Args:
        path: the file to write.
        extent: the mapping cameras' extent (the scale of the nearest-photo distances).

    Returns:
        ``(database, metrics)``: the written database (memory-mapped) and the keypoints per
        photo, the tracks, the photos' typical match count
        (:func:`~stdloc.localize.photos.match_scale`, the localizer's gate) and the seconds.
    """
    if not frames:
        raise ValueError("photos stage: no mapping frames")
    t0 = time.perf_counter()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix=".photos-", dir=path.parent) as scratch:
        db = _extract_photos(frames, extractor, config, Path(scratch), progress)
        t1 = time.perf_counter()
        tracked, track_metrics = triangulate_tracks(
            db, config, extent, out=_file_array(Path(scratch) / "points.f32", np.float32,
                                                (int(db.offsets[-1]), 3), "w+"))
        t2 = time.perf_counter()
        db = dataclasses.replace(db, points=tracked).with_index(config.retrieval_words)
        save_photos(db, path)
        del db, tracked
    db = load_photos(path)
    counts = np.diff(db.offsets)
    scale = match_scale(db)  # at the localizer's default similarity, as queries are
    seconds = time.perf_counter() - t0
    logger.info("photos: %d photos at up to %d px, %.0f keypoints each (median), %d tracks "
                "(longest %d photos), %.1f s (keypoints %.1f s, tracks %.1f s)", len(db),
                db.longest_edge, float(np.median(counts)), track_metrics["num_tracks"],
                track_metrics.get("longest_track", 0), seconds, t1 - t0, t2 - t1)
    return db, {**track_metrics, "num_photos": len(db), "num_keypoints": int(db.offsets[-1]),
                "median_keypoints": float(np.median(counts)), "match_scale": scale,
                "longest_edge": db.longest_edge, "seconds": seconds,
                "keypoint_seconds": t1 - t0, "track_seconds": t2 - t1}


def _extract_photos(frames: Sequence[Frame], extractor: DenseExtractor,
                    config: PhotoStageConfig, scratch: Path, progress: bool) -> PhotoDatabase:
    """Every frame's keypoints and descriptors, appended to raw files in ``scratch`` and
    returned memory-mapped from there (no points, no index)."""
    names, sizes, Ks, w2cs, offsets = [], [], [], [], [0]
    dim = 0
    with open(scratch / "keypoints.f32", "wb") as kp_file, \
            open(scratch / "descriptors.f16", "wb") as desc_file:
        for frame in progress_bar(frames, desc="photos", enabled=progress, leave=False):
            image, cam = _photo(frame, config)
            mask = None
            if frame.mask_path is not None:
                mask = load_mask(frame, (cam.width, cam.height)).numpy()
            feats = detect_and_describe(extractor, image, config.max_keypoints,
                                        config.nms_radius, mask,
                                        keypoint_budget(config.strong_score,
                                                        config.strong_max_keypoints))
            names.append(frame.name)
            sizes.append((cam.width, cam.height))
            Ks.append(cam.K)
            w2cs.append(cam.w2c)
            kp_file.write(np.ascontiguousarray(feats.xy, dtype=np.float32).tobytes())
            desc = feats.descriptors.numpy().astype(np.float16)
            dim = desc.shape[1]
            desc_file.write(np.ascontiguousarray(desc).tobytes())
            offsets.append(offsets[-1] + len(feats))
    n = offsets[-1]
    return PhotoDatabase(names, np.array(sizes, dtype=np.int64).reshape(-1, 2),
                         np.array(Ks, dtype=np.float64).reshape(-1, 3, 3),
                         np.array(w2cs, dtype=np.float64).reshape(-1, 4, 4),
                         np.array(offsets, dtype=np.int64),
                         _file_array(scratch / "keypoints.f32", np.float32, (n, 2), "r"),
                         _file_array(scratch / "descriptors.f16", np.float16, (n, dim), "r"),
                         np.zeros((0, 3), np.float32), config.to_dict())


def _file_array(path: Path, dtype: type, shape: tuple[int, int], mode: str) -> np.ndarray:
    """A raw file as an array (``mode`` ``"r"``: read-only, ``"w+"``: created writable); an
    in-memory array for no rows (mmap cannot map 0 bytes)."""
    if shape[0] == 0:
        return np.zeros(shape, dtype=dtype)
    return np.memmap(path, dtype=dtype, mode=mode, shape=shape)
