"""Do the given poses agree with the images? A check run while triangulating posed frames.

Posed images from a calibrated rig, a robot or several capture sessions can carry poses that
are each plausible but do not agree with one another: a second session registered with a
stale calibration, an object moved on its stand between passes. A map trained on them holds
the scene twice, blurred, and every query near the seam ends centimetres off. Nothing later
in the pipeline can tell this apart from a hard scene, so it is checked where the evidence
is: the SIFT matches of the image pairs chosen from the poses (:mod:`stdloc.mapping.sift`).

For a pair whose matches mostly miss the epipolar lines the poses predict, an essential
matrix is estimated from the matches alone (``pycolmap.estimate_essential_matrix``,
LO-RANSAC, seeded). The pair's poses are **inconsistent** when the matches are real (the
estimated geometry explains at least ``min_model_ratio`` of them, and at least
``min_matches``) while the given poses explain under ``max_pose_ratio`` of what the estimated
geometry explains. Wrong matches on repeated texture explain no single geometry and are not
flagged; pairs that see different parts of a scene have few matches and are not checked.

The frames then fall into **groups**: connected components of the pairs whose matches do
fit the poses (:func:`pose_groups`). Only a contradicting pair *between* two groups counts as
inconsistent poses: inside one group other pairs tie the two frames' poses together, and the
contradiction is repeated texture (the synthetic room's procedural walls give pairs whose
30-odd matches all fit one wrong geometry). Several groups with inconsistent pairs between
them: the poses of each group agree among themselves but not across, which
:func:`log_pose_check` reports with the images of each group.

**Rotated images.** The most common cause in practice is an image stored rotated by a
multiple of 90 degrees while its pose is right (EXIF orientation lost in a conversion, a
camera mounted upside down). For every inconsistent pair, each side's keypoints are rotated
by 90, 180 and 270 degrees (:func:`rotate_pixels`; the given intrinsics and pose are taken to
describe the upright image) and checked against the given poses again; when one rotation of
one side makes the matches fit, the pair names that frame and rotation
(:attr:`PairCheck.rotation`), and :func:`rotated_frames` collects the votes per frame.
The warning then names the images and the rotation that corrects them.

Measured (``tests/test_triangulate_baseline.py``): temple-ring's 38 mapping images (as
corrected in ``../shared/realdata``) form one group with no inconsistent pair; with its
positive-latitude images ``templeR0032``-``0047`` rotated by 180 degrees in a copy (the
defect the first copy of the data had) the check reports the rotated mapping images, each
corrected by 180 degrees.
"""

from __future__ import annotations

import logging
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import pycolmap
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from stdloc.cameras import Camera
from stdloc.mapping.sift import epipolar_distances

__all__ = ["ROTATIONS", "PairCheck", "PoseCheck", "check_pair", "log_pose_check", "pose_groups",
           "rotate_pixels", "rotated_frames", "summarize_pose_check"]

logger = logging.getLogger(__name__)

#: A pair is checked when fewer than this share of its matches fit the given poses.
CHECK_BELOW_RATIO = 0.5

#: Image rotations (degrees, clockwise) tried on the frames of an inconsistent pair.
ROTATIONS = (90, 180, 270)


@dataclass(frozen=True)
class PairCheck:
    """One image pair's matches against its given poses and against a fitted geometry.

    Attributes:
        i, j: 0-based frame indices, ``i < j``.
        num_matches: SIFT matches (ratio test and cross check).
        pose_inliers: matches within the threshold of the given poses' epipolar lines.
        model_inliers: inliers of the essential matrix estimated from the matches (0 when no
            model was found or the pair was not estimated).
        median_epipolar_px: median distance of the matches to the poses' epipolar lines.
        inconsistent: the matches fit a geometry that the given poses contradict.
        rotation: for an inconsistent pair, ``(frame index, degrees)`` when rotating that
            frame's image clockwise by ``degrees`` makes at least :data:`CHECK_BELOW_RATIO`
            of the matches fit the poses (the best such rotation), else None.
    """

    i: int
    j: int
    num_matches: int
    pose_inliers: int
    model_inliers: int
    median_epipolar_px: float
    inconsistent: bool
    rotation: tuple[int, int] | None = None

    @property
    def estimated(self) -> bool:
        """Fewer than :data:`CHECK_BELOW_RATIO` of the matches fit the poses: the pair was
        checked (a geometry is estimated only when it also has ``min_matches`` matches;
        with fewer, ``model_inliers`` is 0)."""
        return self.pose_inliers < CHECK_BELOW_RATIO * self.num_matches

    def agrees(self, min_inliers: int) -> bool:
        """At least ``min_inliers`` and :data:`CHECK_BELOW_RATIO` of the matches fit the
        poses: the pair ties its two frames' poses together."""
        return self.pose_inliers >= max(min_inliers, CHECK_BELOW_RATIO * self.num_matches)


@dataclass(frozen=True)
class PoseCheck:
    """The pairs checked while matching, and the frames grouped by pose agreement.

    Attributes:
        pairs: every matched pair.
        groups: 0-based frame indices per group (connected by the pairs that
            :meth:`PairCheck.agrees`), largest first; frames in no such pair are left out.
    """

    pairs: list[PairCheck]
    groups: list[list[int]]

    @property
    def inconsistent_pairs(self) -> list[PairCheck]:
        """Pairs that contradict their poses and link two different groups (a frame in no
        group is a group of its own). A contradicting pair inside one group is repeated
        texture, not a pose error: other pairs tie its two frames' poses together."""
        group_of = {i: k for k, g in enumerate(self.groups) for i in g}
        return [p for p in self.pairs if p.inconsistent
                and group_of.get(p.i, -1 - p.i) != group_of.get(p.j, -1 - p.j)]

    @property
    def ambiguous_pairs(self) -> list[PairCheck]:
        """Pairs that contradict their poses inside one group (repeated texture)."""
        bad = {(p.i, p.j) for p in self.inconsistent_pairs}
        return [p for p in self.pairs if p.inconsistent and (p.i, p.j) not in bad]

    @property
    def consistent(self) -> bool:
        """No pair's matches contradict its poses."""
        return not self.inconsistent_pairs


def _pinhole(cam: Camera) -> pycolmap.Camera:
    return pycolmap.Camera(model="PINHOLE", width=cam.width, height=cam.height,
                           params=[cam.fx, cam.fy, cam.cx, cam.cy])


def rotate_pixels(xy: np.ndarray, width: int, height: int, degrees: int) -> np.ndarray:
    """Pixels of a ``width`` x ``height`` image after rotating the image clockwise by
    ``degrees`` (0, 90, 180 or 270; centres at +0.5 stay at +0.5). # [K, 2] -> # [K, 2]"""
    x, y = xy[:, 0], xy[:, 1]
    if degrees == 0:
        return xy
    if degrees == 90:
        return np.stack([height - y, x], axis=1)
    if degrees == 180:
        return np.stack([width - x, height - y], axis=1)
    if degrees == 270:
        return np.stack([y, width - x], axis=1)
    raise ValueError(f"rotate_pixels: degrees must be 0, 90, 180 or 270, got {degrees}")


def _rotation_fix(i: int, j: int, cam1: Camera, cam2: Camera, xy1: np.ndarray,
                  xy2: np.ndarray, max_error_px: float) -> tuple[int, int] | None:
    """``(frame, degrees)``: the rotation of one side that makes the most matches fit the
    poses, when it makes at least :data:`CHECK_BELOW_RATIO` of them fit; else None."""
    best, best_fit = None, CHECK_BELOW_RATIO * len(xy1)
    for degrees in ROTATIONS:
        for frame, rotated in ((i, 0), (j, 1)):
            xy = [xy1, xy2]
            cam = (cam1, cam2)[rotated]
            xy[rotated] = rotate_pixels(xy[rotated], cam.width, cam.height, degrees)
            fit = int((epipolar_distances(cam1, cam2, xy[0], xy[1]) <= max_error_px).sum())
            if fit >= best_fit:
                best, best_fit = (frame, degrees), fit
    return best


def check_pair(i: int, j: int, cam1: Camera, cam2: Camera, xy1: np.ndarray, xy2: np.ndarray,
               max_error_px: float, *, dist: np.ndarray | None = None, min_matches: int = 30,
               min_model_ratio: float = 0.5, max_pose_ratio: float = 0.5,
               seed: int = 0) -> PairCheck:
    """Check one pair's matches ``xy1 <-> xy2`` (# [K, 2] each, native pixels, centres at
    +0.5) against its given poses (module docstring); ``dist``: their
    :func:`~stdloc.mapping.sift.epipolar_distances` if already computed. # [K]"""
    if dist is None:
        dist = epipolar_distances(cam1, cam2, xy1, xy2)
    k = len(dist)
    pose_inliers = int((dist <= max_error_px).sum())
    median = float(np.median(dist)) if k else 0.0
    model_inliers = 0
    if k >= min_matches and pose_inliers < CHECK_BELOW_RATIO * k:
        options = pycolmap.RANSACOptions()
        options.max_error = max_error_px
        options.random_seed = seed
        # COLMAP's pixel coordinates put pixel centres at +0.5 too
        est = pycolmap.estimate_essential_matrix(xy1.astype(np.float64), xy2.astype(np.float64),
                                                 _pinhole(cam1), _pinhole(cam2), options)
        if est is not None:
            model_inliers = int(np.asarray(est["inlier_mask"]).sum())
    inconsistent = (model_inliers >= max(min_matches, min_model_ratio * k)
                    and pose_inliers < max_pose_ratio * model_inliers)
    rotation = (_rotation_fix(i, j, cam1, cam2, xy1, xy2, max_error_px) if inconsistent
                else None)
    return PairCheck(i, j, k, pose_inliers, model_inliers, median, inconsistent, rotation)


def pose_groups(num_frames: int, verified: Sequence[tuple[int, int]]) -> list[list[int]]:
    """Connected components of the frames over the ``verified`` pairs (pairs whose matches
    fit the poses, :meth:`PairCheck.agrees`), largest first; frames in no pair are left
    out."""
    if not verified:
        return []
    ij = np.asarray(verified, dtype=np.int64).reshape(-1, 2)  # [P, 2]
    graph = coo_matrix((np.ones(len(ij)), (ij[:, 0], ij[:, 1])), shape=(num_frames,) * 2)
    _, label = connected_components(graph, directed=False)
    members: dict[int, list[int]] = {}
    for a in sorted(set(ij.ravel().tolist())):
        members.setdefault(int(label[a]), []).append(a)
    return sorted(members.values(), key=lambda g: (-len(g), g[0]))


def rotated_frames(check: PoseCheck) -> dict[int, int]:
    """Frames whose image, rotated clockwise by the given degrees, fits its poses.

    A frame is named when a rotation fixes at least half of its inconsistent pairs
    (:attr:`PairCheck.rotation`; the rotation most of them name). Images rotated alike agree
    with one another and form a group of their own, and a group's members without a pair
    into another group get no vote: a group of which at least half the members are named
    with one rotation, and none with another, is named whole.
    """
    votes: dict[int, Counter[int]] = {}
    pairs_of: Counter[int] = Counter()
    for p in check.inconsistent_pairs:
        pairs_of.update((p.i, p.j))
        if p.rotation is not None:
            frame, degrees = p.rotation
            votes.setdefault(frame, Counter())[degrees] += 1
    out = {}
    for frame, counts in sorted(votes.items()):
        degrees, n = counts.most_common(1)[0]
        if 2 * n >= pairs_of[frame]:
            out[frame] = degrees
    for group in check.groups:
        named = {out[i] for i in group if i in out}
        if len(named) == 1 and 2 * sum(i in out for i in group) >= len(group):
            out.update(dict.fromkeys(group, named.pop()))
    return dict(sorted(out.items()))


def summarize_pose_check(check: PoseCheck, names: Sequence[str]) -> dict[str, Any]:
    """JSON-ready record (saved in map.json with the triangulation's stats)."""
    bad = check.inconsistent_pairs
    return {
        # pairs with fewer than CHECK_BELOW_RATIO of their matches on the poses
        "num_checked_pairs": sum(p.estimated for p in check.pairs),
        "num_ambiguous_pairs": len(check.ambiguous_pairs),
        "num_inconsistent_pairs": len(bad),
        "inconsistent_pairs": [
            {"images": [names[p.i], names[p.j]], "matches": p.num_matches,
             "pose_inliers": p.pose_inliers, "model_inliers": p.model_inliers,
             "median_epipolar_px": round(p.median_epipolar_px, 2)} for p in bad],
        "group_sizes": [len(g) for g in check.groups],
        # frames that fit their poses once their image is rotated clockwise by these degrees
        "rotated_images": {names[i]: d for i, d in rotated_frames(check).items()},
        # the members only when the poses split the frames (one group: all verified frames)
        "groups": ([[names[i] for i in g] for g in check.groups]
                   if len(check.groups) > 1 else []),
    }


def _span(names: Sequence[str]) -> str:
    shown = ", ".join(names[:4])
    return f"{shown}, ... ({len(names)} images)" if len(names) > 4 else shown


def log_pose_check(check: PoseCheck, names: Sequence[str]) -> None:
    """Warn, naming the images, when pairs' matches contradict their poses."""
    bad = check.inconsistent_pairs
    if not bad:
        logger.info("poses agree with the images: %d of %d pairs checked, none inconsistent "
                    "(%d with matches on repeated texture)",
                    sum(p.estimated for p in check.pairs), len(check.pairs),
                    len(check.ambiguous_pairs))
        return
    median = float(np.median([p.median_epipolar_px for p in bad]))
    worst = max(bad, key=lambda p: p.median_epipolar_px)
    groups = "; ".join(f"group {k + 1}: {_span([names[i] for i in g])}"
                       for k, g in enumerate(check.groups))
    logger.warning(
        "the given poses contradict the images: in %d image pairs (e.g. %s / %s: %d of %d "
        "SIFT matches fit a two-view geometry, %d fit the poses) the matches lie a median of "
        "%.0f px from the epipolar lines the poses predict. The frames form %d group(s) whose "
        "poses agree within the group: %s. A map of all of them holds the scene more than "
        "once; map one group (e.g. through the split lists) or correct the poses.",
        len(bad), names[worst.i], names[worst.j], worst.model_inliers, worst.num_matches,
        worst.pose_inliers, median, len(check.groups), groups)
    rotated = rotated_frames(check)
    for degrees in sorted(set(rotated.values())):
        frames = [names[i] for i, d in rotated.items() if d == degrees]
        logger.warning(
            "%s fit their poses once rotated by %d degrees clockwise: the image files are "
            "stored rotated (EXIF orientation lost in a conversion, or a camera mounted %s); "
            "rotate them, or correct the orientation where the images were exported.",
            _span(frames), degrees, "upside down" if degrees == 180 else "sideways")
