"""Photo refinement: the final pose from the query's matches with its nearest mapping photos.

The dense stage aligns the query with feature maps rendered from the map, so its accuracy is
bounded by the render's sharpness (a map trained for minutes on a CPU is blurrier than the
photos it was trained on). This stage goes past that bound with the mapping photos themselves,
as MeshLoc (Panek et al., ECCV 2022) does with a mesh's renders and real images:

1. **Retrieval by pose**: the ``num_photos`` mapping photos nearest the current pose (camera
   centre distance over the photos' typical scene depth, plus the viewing directions' angle
   over 30 deg; ``distance_scale``). The pose comes from the sparse or dense stage, so no
   global descriptor is needed.
   When that fails (or there is no pose: the sparse stage failed), **retrieval by
   descriptors** takes the ``retrieval_shortlist`` photos nearest the query in the map's
   retrieval index (one VLAD vector per photo, :mod:`stdloc.retrieval`), ranks them by their
   mutual nearest neighbours with the query among the strongest
   :data:`~stdloc.photodb.RETRIEVAL_KEYPOINTS` keypoints of each (as the SIFT + PnP baseline
   ranks its mapping images), and the refinement runs again from the best ones. Its cost does
   not grow with the number of photos. Where even the best of them shares fewer matches with
   the query than ``min_match_ratio`` of the map's typical photo-to-photo count
   (:func:`match_scale`), no photo sees the query: the stage stops there, ``unseen``, and the
   localizer gives the query up (a junk image costs its retrieval, not the other stages).
2. **Matching**: the query's keypoints (:func:`stdloc.features.keypoints.detect_and_describe`
   at the photos' resolution) with each photo's (cached at mapping time, :mod:`stdloc.photodb`),
   mutual nearest neighbours with cosine similarity above ``min_similarity``.
3. **Lifting**: a query keypoint matched in at least ``min_views`` photos is triangulated
   from those photos' keypoints with their known poses (linear DLT), and kept when it
   reprojects within ``max_triangulation_error_px`` in every one of them. One that is not (or
   whose triangulation fails that check) but is matched with a photo keypoint that belongs to
   a track (triangulated across the photos at mapping time, :mod:`stdloc.mapping.photos`)
   takes that track's 3D point (``use_tracks``). The 3D points come from the photos'
   geometry, not from the map's rendered depth: on temple-ring (160-px map) the map's depth
   gave 1.08 mm where points triangulated through the query's matches gave 0.24 mm; on the
   demo room the tracks took 3.4 mm to 2.3-2.7 mm.
4. **PnP**: PoseLib LO-RANSAC and refinement on those 2D-3D correspondences at the query's
   photo resolution.

The stage fails (the earlier pose stands) with fewer than ``ransac.min_inliers`` inliers or
an inlier ratio below ``min_inlier_ratio`` (a wrong starting pose retrieves photos of another
part of the scene, whose few chance correspondences do not agree).
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from stdloc.cameras import Camera
from stdloc.configs import ConfigDict, check_choice, check_values
from stdloc.features.keypoints import SparseFeatures
from stdloc.geometry import triangulate_observations
from stdloc.localize.matching import batched_mutual_nearest_neighbours, mutual_nearest_neighbours
from stdloc.localize.pnp import (
    PoseEstimate,
    RansacConfig,
    estimate_absolute_pose,
    refine_with_posed_views,
    with_nested_ransac,
)
from stdloc.photodb import RETRIEVAL_KEYPOINTS, PhotoDatabase

__all__ = ["DISTANCE_SCALES", "PHOTO_RANSAC", "MatchMemo", "PhotoConfig", "PhotoResult",
           "keypoints_rule", "match_counts", "match_scale", "photo_camera",
           "photo_match_counts", "ranked_photos", "refine_with_photos", "retrieve_photos",
           "similarity_rule"]

#: PnP on triangulated photo points: 3 px at the photos' resolution, at least 20 inliers (on
#: the demo room at 320 px, 1 / 2 / 3 / 4 / 6 px gave 5.0 / 3.6 / 3.4 / 3.5 / 4.3 mm; on
#: temple-ring at 640 px, 2 / 4 / 6 px gave 0.20 / 0.16 / 0.38 mm).
PHOTO_RANSAC = RansacConfig(max_reproj_error=3.0, min_iterations=100, max_iterations=10000,
                            min_inliers=20)


#: What retrieval by pose divides camera-centre distances by
#: (:attr:`PhotoConfig.distance_scale`).
DISTANCE_SCALES = ("depth", "extent")


def similarity_rule(value: float) -> tuple[bool, str]:
    """The rule of a mutual nearest neighbour's cosine similarity (the photo refinement's and
    the photos stage's ``min_similarity``), for :func:`~stdloc.configs.check_values`."""
    return -1.0 <= value < 1.0, "in [-1, 1)"


def keypoints_rule(value: int) -> tuple[bool, str]:
    """The rule of a keypoint budget (``max_keypoints`` of both photo configs)."""
    return value >= 8, ">= 8"


@dataclass(frozen=True)
class PhotoConfig(ConfigDict):
    """Settings of the photo refinement (module docstring).

    Attributes:
        num_photos: mapping photos matched per query (nearest the current pose). 5: 0.24 mm
            on temple-ring, 3: 0.34 mm, 8: 0.48 mm (farther photos add wider-baseline matches
            that agree less).
        min_similarity: cosine similarity a mutual nearest neighbour needs.
        max_keypoints: the query's keypoints, strongest first.
        nms_radius: their non-maximum suppression radius in pixels.
        strong_score: keypoints past ``max_keypoints`` that score at least this are kept
            too, up to ``strong_max_keypoints`` in all (:class:`~stdloc.features.keypoints.
            KeypointBudget`); None (default): the strongest ``max_keypoints`` only.
        strong_max_keypoints: the most keypoints ``strong_score`` may give.
        min_views: photos a query keypoint must be matched in to be triangulated.
        max_triangulation_error_px: reprojection error a triangulated point may have in each
            of its photos (1 px: 0.24 mm on temple-ring; 2 px: 0.30 mm).
        ransac: the PnP's RANSAC (threshold in pixels at the photos' resolution).
        min_inlier_ratio: the PnP's inliers over its correspondences below this fail the
            stage.
        use_tracks: take the 3D points of the photos' tracks (:mod:`stdloc.mapping.photos`)
            for the query keypoints matched with a tracked keypoint (False: every point is
            triangulated through the query's own matches).
        descriptor_retrieval: when retrieval by pose fails, retry from the photos that share
            the most matches with the query (on temple-ring this recovers a query whose
            sparse pose came from the far side of the near-symmetric temple).
        retrieval_shortlist: photos the retrieval index proposes for retrieval by
            descriptors; their matches with the query rank them.
        distance_scale: what a camera-centre distance is divided by in retrieval by pose:
            ``"depth"`` (default), the photos' typical scene depth
            (:meth:`~stdloc.photodb.PhotoDatabase.depth_scale`), or ``"extent"``, the map's
            camera extent (as before). The extent grows with the area a map covers: a chunk
            of a building, 17 % wider than its room, chose photos 1.0-1.9 m away where the
            room's map chose 0.2-0.6 m. Over 192 queries of seven maps "depth" won 50 and
            lost 18 (ratio of medians 0.95, 95 % CI [0.86, 1.00]; docs/tuning.md).
        min_match_ratio: retrieval by descriptors whose best photo shares fewer mutual
            matches with the query than this share of the map's typical photo-to-photo
            count (:func:`match_scale`) stops the stage: no photo sees the query, and the
            localizer gives it up without its dense stage and verification. 0 turns the gate
            off. The chunked maps' routing gate (``RoutingConfig.min_match_ratio``) with the
            same 0.1: on the real scenes measured real queries kept 0.53-0.97 of the scale,
            uniform noise 0.00-0.01 and photos of another scene 0.14-0.22; the synthetic
            rooms' noise-like textures keep noise at 0.16-0.32, above it (docs/tuning.md).
        sparse_max_iterations: with the photo refinement on, the sparse stage's RANSAC stops
            after this many iterations (None: its own ``max_iterations``, the paper's
            100,000). The paper's budget is for a sparse pose that stays; here the photos
            refine it, and a sparse failure still gets the photos retrieved by descriptors.
            A query that matches nothing (noise, another place) ran the full budget: 1.5 s
            of the demo room's 2 s noise query.
        hybrid_refinement: refine the PnP's pose with the query's matches with the photos
            too (Sampson errors to each photo of known pose, beside the 2D-3D reprojection
            errors: :func:`stdloc.localize.pnp.refine_with_posed_views`), so every matched
            observation counts, not only the points triangulated from them. Off by default
            (docs/tuning.md, the ablation of issue 35 item 2).
        max_epipolar_error_px: that refinement's 2D-2D inlier threshold (Sampson error, in
            pixels at the photos' resolution).
    """

    num_photos: int = 5
    min_similarity: float = 0.75
    max_keypoints: int = 2048
    nms_radius: int = 2
    strong_score: float | None = None
    strong_max_keypoints: int = 8192
    min_views: int = 2
    max_triangulation_error_px: float = 1.0
    ransac: RansacConfig = field(default_factory=lambda: PHOTO_RANSAC)
    min_inlier_ratio: float = 0.25
    use_tracks: bool = True
    descriptor_retrieval: bool = True
    retrieval_shortlist: int = 20
    distance_scale: str = "depth"
    min_match_ratio: float = 0.1
    sparse_max_iterations: int | None = 10_000
    hybrid_refinement: bool = False
    max_epipolar_error_px: float = 1.0

    def __post_init__(self) -> None:
        budget = self.sparse_max_iterations
        check_choice("PhotoConfig.distance_scale", self.distance_scale, DISTANCE_SCALES)
        check_values(self, {
            "num_photos": (self.num_photos >= 1, ">= 1"),
            "min_similarity": similarity_rule(self.min_similarity),
            "max_keypoints": keypoints_rule(self.max_keypoints),
            "nms_radius": (self.nms_radius >= 0, ">= 0"),
            "strong_score": (self.strong_score is None or 0.0 <= self.strong_score <= 1.0,
                             "None or in [0, 1]"),
            "strong_max_keypoints": keypoints_rule(self.strong_max_keypoints),
            "min_views": (2 <= self.min_views <= max(2, self.num_photos),
                          "between 2 and num_photos"),
            "max_triangulation_error_px": (self.max_triangulation_error_px > 0, "> 0"),
            "min_inlier_ratio": (0.0 <= self.min_inlier_ratio <= 1.0, "in [0, 1]"),
            "retrieval_shortlist": (self.retrieval_shortlist >= 1, ">= 1"),
            "min_match_ratio": (0.0 <= self.min_match_ratio <= 1.0, "in [0, 1]"),
            "max_epipolar_error_px": (self.max_epipolar_error_px > 0, "> 0"),
            "sparse_max_iterations": (budget is None or budget >= 1, ">= 1 or None")})

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> PhotoConfig:
        """Inverse of :meth:`to_dict` (the nested ``ransac`` too); unknown keys raise."""
        return with_nested_ransac(cls, data)


@dataclass(frozen=True, eq=False)
class PhotoResult:
    """The photo refinement of one query.

    Attributes:
        success: the PnP on the photos' points gave an accepted pose.
        reason: why not ("" on success).
        w2c: the refined pose, None unless ``success``. # [4, 4]
        photos: names of the photos matched.
        retrieval: how they were chosen: ``"pose"``, ``"descriptors"``, ``"routing"``
            (ranked by a chunked map's routing) or ``"descriptors, turned k"`` (the
            localizer's retry with the query described turned by ``k`` quarter turns,
            :attr:`~stdloc.localize.config.LocalizerConfig.query_turns`).
        num_matches: query-photo matches over all photos.
        num_points: triangulated 2D-3D correspondences.
        pose: the PnP estimate (None if it was not run).
        ms: the stage's time (keypoints, matching, triangulation, PnP).
        unseen: retrieval by descriptors found no photo that sees the query (fewer matches
            than ``min_matches``, :func:`refine_with_photos`), so nothing was refined.
    """

    success: bool
    reason: str
    w2c: np.ndarray | None
    photos: list[str]
    num_matches: int
    num_points: int
    pose: PoseEstimate | None
    ms: float
    retrieval: str = "pose"
    unseen: bool = False

    @property
    def num_inliers(self) -> int:
        """PnP inliers (0 if it was not run)."""
        return 0 if self.pose is None else self.pose.num_inliers

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready summary."""
        return {"success": self.success, "reason": self.reason, "photos": list(self.photos),
                "retrieval": self.retrieval, "unseen": self.unseen,
                "num_matches": self.num_matches, "num_points": self.num_points,
                "num_inliers": self.num_inliers, "ms": self.ms}


def ranked_photos(db: PhotoDatabase, query: SparseFeatures, k: int, min_similarity: float,
                  shortlist: int) -> tuple[np.ndarray, np.ndarray]:
    """The ``k`` photos that most likely see the query and their mutual matches with it,
    most first: the ``shortlist`` nearest in the retrieval index (:mod:`stdloc.retrieval`),
    ranked by their mutual nearest neighbours with the query among the strongest
    :data:`~stdloc.photodb.RETRIEVAL_KEYPOINTS` keypoints of each (:func:`match_counts`).
    Cost is flat in the number of photos (a database without an index, built by hand, ranks
    every photo). ``(indices # [k'], counts # [k'])``"""
    if db.index is None:
        candidates = np.arange(len(db))
    else:
        candidates, _ = db.index.search(query.descriptors.numpy(), max(shortlist, k))
    counts = match_counts(db, query.descriptors, candidates, min_similarity)
    order = np.argsort(-counts, kind="stable")[:k]
    return candidates[order], counts[order]


def retrieve_photos(db: PhotoDatabase, query: SparseFeatures, k: int,
                    min_similarity: float, shortlist: int) -> np.ndarray:
    """Indices of the ``k`` photos that most likely see the query, most likely first
    (:func:`ranked_photos`). # [k']"""
    return ranked_photos(db, query, k, min_similarity, shortlist)[0]


def photo_match_counts(db: PhotoDatabase, sample: int = 64, shortlist: int = 20,
                       min_similarity: float = PhotoConfig.min_similarity) -> np.ndarray:
    """How many mutual matches a mapping photo has with its best other photo (its retrieval
    shortlist, ranked as a query's is: :func:`match_counts`), for up to ``sample`` photos
    evenly spread. # [S] float64"""
    out = []
    for f in db.spread(sample) if len(db) > 1 else ():
        desc = db.retrieval_descriptors(int(f))  # [R, D]
        if db.index is None:
            candidates = np.arange(len(db))
        else:
            candidates, _ = db.index.search(desc.numpy(), shortlist + 1)
        candidates = candidates[candidates != f][:shortlist]
        out.append(match_counts(db, desc, candidates, min_similarity).max(initial=0))
    return np.asarray(out, dtype=np.float64)


def match_scale(db: PhotoDatabase, sample: int = 64, shortlist: int = 20,
                min_similarity: float = PhotoConfig.min_similarity) -> float:
    """The map's typical photo-to-photo count: the median of :func:`photo_match_counts` (0
    for fewer than two photos). A query's best retrieved photo is compared with it."""
    counts = photo_match_counts(db, sample, shortlist, min_similarity)
    return float(np.median(counts)) if len(counts) else 0.0


def match_counts(db: PhotoDatabase, descriptors: torch.Tensor, photos: np.ndarray,
                 min_similarity: float, batch: int = 32) -> np.ndarray:
    """The mutual nearest neighbours of the query's strongest descriptors # [N, D] (strongest
    first) and each of ``photos``' # [k], the first :data:`~stdloc.photodb.RETRIEVAL_KEYPOINTS`
    of both, with similarity above ``min_similarity``: how surely a photo sees the query.
    Scored ``batch`` photos at a time in one batched product. # [k] int64"""
    q = descriptors[:RETRIEVAL_KEYPOINTS]  # [R, D]
    counts = np.zeros(len(photos), dtype=np.int64)
    if len(q) == 0:
        return counts
    for lo in range(0, len(photos), batch):
        descs = [db.retrieval_descriptors(int(f)) for f in photos[lo:lo + batch]]
        width = max(len(d) for d in descs)
        if width == 0:
            continue
        stack = torch.zeros((len(descs), width, q.shape[1]), dtype=q.dtype)  # [b, R', D]
        for i, d in enumerate(descs):
            stack[i, :len(d)] = d
        scores = torch.matmul(q, stack.transpose(1, 2))  # [b, R, R']
        for i, d in enumerate(descs):
            scores[i, :, len(d):] = -torch.inf  # padding never matches
        found, _, _ = batched_mutual_nearest_neighbours(scores, min_similarity)
        counts[lo:lo + len(descs)] = torch.bincount(found, minlength=len(descs)).numpy()
    return counts


#: A query's matches with photos it met already: photo -> (query rows, photo keypoints)
#: # [K] int64 each (:func:`refine_with_photos`' ``memo``).
MatchMemo = dict[int, tuple[np.ndarray, np.ndarray]]


def _photo_matches(query: SparseFeatures, db: PhotoDatabase, f: int, min_similarity: float,
                   memo: MatchMemo | None) -> tuple[np.ndarray, np.ndarray]:
    """The query's mutual nearest neighbours with photo ``f``: query rows and the photo's
    keypoints (local indices) # [K] each; from ``memo`` when it holds them."""
    if memo is not None and f in memo:
        return memo[f]
    _, desc = db.photo(f)
    if len(desc) == 0:
        found = (np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64))
    else:
        qi, pi = mutual_nearest_neighbours(query.descriptors @ desc.T, min_similarity)
        found = (qi.numpy(), pi.numpy())
    if memo is not None:
        memo[f] = found
    return found


def _observations(query: SparseFeatures, db: PhotoDatabase, photos: np.ndarray,
                  min_similarity: float, memo: MatchMemo | None = None
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, int]:
    """Each matched query keypoint's matches in the photos.

    Returns:
        ``(rows # [Q], keypoint # [Q, P], xy # [Q, P, 2], valid # [Q, P], num_matches)``: the
        ``Q`` query keypoints with at least one match (their rows in ``query``) and, in each of
        the ``P`` photos, the matched keypoint's global index (-1: none) and position.
    """
    n, p = len(query), len(photos)
    keypoint = np.full((n, p), -1, dtype=np.int64)
    for slot, f in enumerate(photos):
        qi, pi = _photo_matches(query, db, int(f), min_similarity, memo)
        keypoint[qi, slot] = pi + db.offsets[f]
    valid = keypoint >= 0
    matched = valid.any(axis=1)
    keypoint, valid = keypoint[matched], valid[matched]
    xy = db.keypoints[np.maximum(keypoint, 0)].astype(np.float64)
    return np.nonzero(matched)[0], keypoint, xy, valid, int(valid.sum())


#: A query's matches in its photos (:func:`_observations`): ``(rows # [Q], keypoint # [Q, P],
#: xy # [Q, P, 2], valid # [Q, P], num_matches)``.
Observations = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, int]


def _correspondences(query: SparseFeatures, db: PhotoDatabase, photos: np.ndarray,
                     config: PhotoConfig, observations: Observations
                     ) -> tuple[np.ndarray, np.ndarray, int]:
    """The query's 2D-3D correspondences through the photos: a query keypoint matched in
    ``min_views`` photos is triangulated from them; one that is not (or whose triangulation
    fails its check) but is matched with a tracked photo keypoint takes that track's point
    (the nearest such photo's).

    Returns:
        ``(points2d # [C, 2], points3d # [C, 3], num_matches)``.
    """
    rows, keypoint, xy, valid, num_matches = observations
    linked = np.nonzero(valid.sum(axis=1) >= config.min_views)[0]
    done = np.zeros(len(rows), dtype=bool)
    p2, p3 = [np.zeros((0, 2))], [np.zeros((0, 3))]
    if len(linked):
        proj = db.projections()[photos][None].repeat(len(linked), axis=0)
        X, ok = triangulate_observations(proj, xy[linked], valid[linked],
                                         config.max_triangulation_error_px)
        done[linked[ok]] = True
        p2.append(query.xy[rows[linked[ok]]])
        p3.append(X[ok])
    if config.use_tracks:
        tracked = db.points[np.maximum(keypoint, 0)].astype(np.float64)  # [Q, P, 3]
        has_point = valid & np.isfinite(tracked[..., 0])
        direct = np.nonzero(has_point.any(axis=1) & ~done)[0]
        p2.append(query.xy[rows[direct]])
        p3.append(tracked[direct, has_point[direct].argmax(axis=1)])
    return np.concatenate(p2), np.concatenate(p3), num_matches


def refine_with_photos(db: PhotoDatabase, query: SparseFeatures, camera: Camera,
                       w2c: np.ndarray | None, config: PhotoConfig,
                       extent: float | None, *, retrieved: np.ndarray | None = None,
                       memo: MatchMemo | None = None, min_matches: float = 0.0) -> PhotoResult:
    """Refine ``w2c`` # [4, 4] with the mapping photos nearest it, and retry from the photos
    retrieved by descriptors when that fails (module docstring).

    Args:
        db: the map's photos.
        query: the query's keypoints at ``camera``'s resolution.
        camera: the query's intrinsics at the resolution of ``query``.
        w2c: the starting pose, or None (retrieval by descriptors only).
        config: the stage's settings.
        extent: the distance scale of retrieval by pose (:attr:`PhotoConfig.distance_scale`;
            the localizer's ``photo_distance_scale``); None only without ``w2c``.
        retrieved: photos already ranked by descriptors, best first (a chunked map's
            routing ranks them as :func:`retrieve_photos` would): the retry takes the first
            ``num_photos`` of them instead of searching again. # [k]
        memo: the query's matches with the photos met so far, filled here: another pass of
            the same query (a retry, a later stage) reuses those it meets again.
        min_matches: the mutual matches the best photo retrieved by descriptors needs
            (:attr:`PhotoConfig.min_match_ratio` of :func:`match_scale`); below it the retry
            is not refined and the result is ``unseen``. Not applied to ``retrieved``.
    """
    t0 = time.perf_counter()
    result = None
    if w2c is not None:
        if extent is None:
            raise ValueError("refine_with_photos: retrieval by pose needs its distance scale "
                             "(extent)")
        photos = db.nearest(np.asarray(w2c, dtype=np.float64), config.num_photos, extent)
        result = _refine_from(db, query, camera, photos, config, "pose", memo)
    if config.descriptor_retrieval and (result is None or not result.success):
        if retrieved is None:
            photos, counts = ranked_photos(db, query, config.num_photos, config.min_similarity,
                                           config.retrieval_shortlist)
            best = int(counts[0]) if len(counts) else 0
            retry = (_unseen(db, photos, best, min_matches) if best < min_matches else
                     _refine_from(db, query, camera, photos, config, "descriptors", memo))
        else:
            photos = np.asarray(retrieved)[:config.num_photos]
            retry = _refine_from(db, query, camera, photos, config, "routing", memo)
        if result is None or retry.success:
            result = retry
        elif retry.unseen:  # the pose's photos failed, and no photo sees the query
            result = dataclasses.replace(result, unseen=True,
                                         reason=f"{result.reason}; {retry.reason}")
    if result is None:
        raise ValueError("refine_with_photos: no starting pose and descriptor_retrieval is "
                         "off: nothing to retrieve the photos by")
    return dataclasses.replace(result, ms=1e3 * (time.perf_counter() - t0))


def _unseen(db: PhotoDatabase, photos: np.ndarray, best: int, min_matches: float
            ) -> PhotoResult:
    """The result of retrieval by descriptors whose best photo (of ``photos`` # [P]) shares
    only ``best`` mutual matches with the query, below ``min_matches``."""
    return PhotoResult(False, f"retrieval: no mapping photo sees the query (the best "
                              f"retrieved photo shares {best} mutual matches with it, "
                              f"{min_matches:.0f} needed: PhotoConfig.min_match_ratio of the "
                              f"map's typical photo-to-photo count)",
                       None, [db.names[int(f)] for f in photos], 0, 0, None, 0.0,
                       "descriptors", unseen=True)


def _refine_from(db: PhotoDatabase, query: SparseFeatures, camera: Camera, photos: np.ndarray,
                 config: PhotoConfig, retrieval: str, memo: MatchMemo | None = None
                 ) -> PhotoResult:
    """Match, triangulate and solve the PnP with the photos ``photos`` # [P] (``ms`` 0: the
    caller times the whole stage)."""
    names = [db.names[int(f)] for f in photos]

    def done(reason: str, pose: PoseEstimate | None = None, matches: int = 0,
             points: int = 0) -> PhotoResult:
        ok = not reason
        return PhotoResult(ok, reason, pose.w2c if ok and pose is not None else None, names,
                           matches, points, pose, 0.0, retrieval)

    observations = _observations(query, db, photos, config.min_similarity, memo)
    p2, p3, num_matches = _correspondences(query, db, photos, config, observations)
    pose = estimate_absolute_pose(p2, p3, camera, config.ransac)
    if not pose.success:
        return done(f"PnP: {pose.reason}", pose, num_matches, len(p2))
    if config.hybrid_refinement:
        pose = _with_photo_matches(pose, p2, p3, query, db, camera, photos, observations,
                                   config)
    ratio = pose.num_inliers / max(len(p2), 1)
    if ratio < config.min_inlier_ratio:
        return done(f"inlier ratio {ratio:.2f} < {config.min_inlier_ratio} ({pose.num_inliers} "
                    f"of {len(p2)}): the photos retrieved do not see this view", pose,
                    num_matches, len(p2))
    return done("", pose, num_matches, len(p2))


def _with_photo_matches(pose: PoseEstimate, p2: np.ndarray, p3: np.ndarray,
                        query: SparseFeatures, db: PhotoDatabase, camera: Camera,
                        photos: np.ndarray, observations: Observations, config: PhotoConfig
                        ) -> PoseEstimate:
    """``pose`` refined with the query's matches with each photo as well
    (:attr:`PhotoConfig.hybrid_refinement`)."""
    rows, _, xy, valid, _ = observations
    query_xy = query.xy[rows]  # [Q, 2]
    views = [(xy[valid[:, s], s], query_xy[valid[:, s]]) for s in range(len(photos))]
    return refine_with_posed_views(pose, p2, p3, camera, views, db.w2c[photos],
                                   [db.camera(int(f)) for f in photos], config.ransac,
                                   config.max_epipolar_error_px)


def photo_camera(camera: Camera, db: PhotoDatabase) -> Camera:
    """The query camera at the photos' resolution (their longest side; a query smaller than
    the photos is upsampled, as they were)."""
    if max(camera.width, camera.height) != db.longest_edge:
        return camera.with_longest_edge(db.longest_edge)
    return camera

