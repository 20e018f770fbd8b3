"""The localizer's fallbacks, end to end on real maps: the demo room (``small_map``) and the
real temple-ring (``temple_map``).

* a rejected photo pose: the dense stage still refines (full and tracking mode);
* tracking with the photo refinement alone (no dense stage);
* a sparse failure: the photos retrieved by descriptors give the pose;
* a map without photos (and without a detector): the paper's pipeline, with a log line.

The rejected photo pose comes from a photo file whose world is moved by 30 % of the camera
extent (a stale ``photos.npz`` beside re-registered Gaussians): the photos' PnP is then
consistent, and wrong by that shift, which verification rejects.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import shutil
from pathlib import Path

import numpy as np
import pytest

from stdloc.geometry import perturb_pose, pose_errors
from stdloc.localize import Localizer, LocalizerConfig, SparseConfig

#: Translation bounds per scene, about twice the largest error measured over all its queries
#: (room: 20, temple-ring: 9; every one localized in every scenario). Measured maxima:
#: - room: photo pose rejected -> dense 21.6 mm (tracking; 19.9 full); photos-only tracking
#:   7.9 mm; sparse failure -> descriptors 7.7 mm; no photos nor detector: median 12.1 mm;
#: - temple-ring: rejected -> dense 7.8 mm (5.5 full); photos-only tracking 0.74 mm; sparse
#:   failure -> descriptors 0.74 mm; no photos nor detector: median 3.9 mm.
_SCENES = {
    "room": {"rejected": 0.04, "photos": 0.015, "retrieved": 0.015, "paper_median": 0.025},
    "temple": {"rejected": 0.015, "photos": 0.0015, "retrieved": 0.0015,
               "paper_median": 0.008},
}


@pytest.fixture(params=sorted(_SCENES))
def scene(request: pytest.FixtureRequest) -> tuple[str, Path, list]:
    """``(name, map_dir, queries)`` of the room and of temple-ring."""
    from stdloc.data import load_dataset

    if request.param == "room":
        return "room", request.getfixturevalue("small_map"), request.getfixturevalue("queries")
    data = request.getfixturevalue("temple_ring")
    return ("temple", request.getfixturevalue("temple_map"),
            load_dataset(data).split("test"))


def _shifted_photos(localizer: Localizer, fraction: float = 0.3) -> None:
    """Move the localizer's photos (poses and track points) by ``fraction`` of the camera
    extent, in place."""
    db = localizer.photos
    assert db is not None
    shift = np.array([1.0, 0.5, 0.0]) / np.linalg.norm([1.0, 0.5, 0.0])
    shift *= fraction * localizer.camera_extent
    move = np.eye(4)
    move[:3, 3] = -shift
    localizer.photos = dataclasses.replace(db, w2c=db.w2c @ move,
                                           points=np.asarray(db.points) + shift)


def _priors(queries: list, extent: float) -> list[np.ndarray]:
    """Each query's GT pose perturbed by 3.7 % of the camera extent (5 cm in the room) and
    3 deg."""
    rng = np.random.default_rng(0)
    return [perturb_pose(f.camera.w2c, 0.037 * extent, 3.0, rng) for f in queries]


@pytest.mark.parametrize("mode", ["full", "tracking"])
def test_a_rejected_photo_pose_falls_back_to_the_dense_stage(scene, mode: str) -> None:
    """Before: the sparse pose was the answer (full mode, the dense stage never ran) or the
    query failed (tracking: the prior is never an answer)."""
    name, map_dir, queries = scene
    localizer = Localizer.from_map(map_dir)
    _shifted_photos(localizer)
    queries = queries[:5]
    priors = _priors(queries, localizer.camera_extent)
    for frame, prior in zip(queries, priors, strict=True):
        res = localizer.localize(frame.image_path, frame.camera,
                                 prior_w2c=prior if mode == "tracking" else None)
        assert res.success, (frame.name, res.reason)
        assert res.photo is not None and not res.photo.success
        assert res.photo.reason == "verification: photo pose rejected"
        assert res.dense is not None and res.dense.refined, frame.name
        np.testing.assert_array_equal(res.w2c, res.dense.w2c)
        trans = pose_errors(res.w2c, frame.camera.w2c)[1]
        assert trans < _SCENES[name]["rejected"], (frame.name, trans)


def test_tracking_with_the_photo_refinement_alone(scene) -> None:
    """No dense stage: the photos near the prior refine it. Before: a ValueError (tracking
    needed the dense stage)."""
    name, map_dir, queries = scene
    localizer = Localizer.from_map(map_dir, LocalizerConfig(dense=None))
    queries = queries[:5]
    for frame, prior in zip(queries, _priors(queries, localizer.camera_extent), strict=True):
        res = localizer.localize(frame.image_path, frame.camera, prior_w2c=prior)
        assert res.success and res.mode == "tracking", (frame.name, res.reason)
        assert res.photo is not None and res.photo.success and res.dense is None
        trans = pose_errors(res.w2c, frame.camera.w2c)[1]
        assert trans < _SCENES[name]["photos"], (frame.name, trans)
        assert trans < 0.25 * pose_errors(prior, frame.camera.w2c)[1]
    assert localizer.can_track and not localizer.dense_enabled


def test_a_sparse_failure_is_recovered_by_the_photos_retrieved_by_descriptors(scene) -> None:
    """A sparse stage that cannot succeed (its RANSAC needs 10^6 inliers): the photos found
    through the retrieval index give the pose; the paper's pipeline fails instead."""
    name, map_dir, queries = scene
    sparse = SparseConfig()
    sparse = dataclasses.replace(sparse, ransac=dataclasses.replace(sparse.ransac,
                                                                    min_inliers=10**6))
    localizer = Localizer.from_map(map_dir, LocalizerConfig(sparse=sparse))
    for frame in queries[:5]:
        res = localizer.localize(frame.image_path, frame.camera)
        assert res.sparse is not None and not res.sparse.success
        assert res.success, (frame.name, res.reason)
        assert res.photo is not None and res.photo.retrieval == "descriptors"
        trans = pose_errors(res.w2c, frame.camera.w2c)[1]
        assert trans < _SCENES[name]["retrieved"], (frame.name, trans)
    paper = Localizer.from_map(map_dir, LocalizerConfig(sparse=sparse, photos=None))
    res = paper.localize(queries[0].image_path, queries[0].camera)
    assert not res.success and res.reason.startswith("sparse stage:"), res.reason


def test_a_map_without_photos_or_detector_runs_the_papers_pipeline(
        scene, tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    """A map built before the photos stage, without a detector (the CPU presets' default):
    loading says why it runs the paper's pipeline, and every query localizes with the
    extractor's keypoints."""
    from stdloc.evaluate import evaluate_queries

    name, map_dir, queries = scene
    copy = tmp_path / "map"
    shutil.copytree(map_dir, copy)
    meta = json.loads((copy / "map.json").read_text())
    del meta["stages"]["photos"], meta["stages"]["detector"]
    (copy / "map.json").write_text(json.dumps(meta))
    (copy / "photos.npz").unlink()
    (copy / "detector.pt").unlink()
    with caplog.at_level(logging.INFO, logger="stdloc.localize.localizer"):
        localizer = Localizer.from_map(copy)
    assert "the map has no photos stage" in caplog.text
    assert localizer.photos is None and localizer.detector is None
    rows, summary = evaluate_queries(localizer, queries, progress=False)
    assert all(r["success"] for r in rows), [r["reason"] for r in rows if not r["success"]]
    assert not any(r.get("photo_refined") for r in rows)
    assert summary["dense"]["median_translation_error"] < _SCENES[name]["paper_median"]


def test_a_corrupt_photo_file_blocks_only_the_photo_refinement(small_map: Path, queries,
                                                               tmp_path: Path) -> None:
    """A stale or corrupt ``photos.npz``: the default localizer says which file is wrong,
    the paper's pipeline (``photos=None``, ``--no-photos``) does not read it and localizes.
    Before, ``from_map`` read it in both cases."""
    from stdloc.photodb import PhotoFormatError

    copy = tmp_path / "map"
    shutil.copytree(small_map, copy)
    (copy / "photos.npz").write_bytes(b"not a zip file")
    with pytest.raises(PhotoFormatError, match="photos.npz"):
        Localizer.from_map(copy)
    paper = Localizer.from_map(copy, LocalizerConfig(photos=None))
    assert paper.photos is None
    frame = queries[0]
    res = paper.localize(frame.image_path, frame.camera)
    assert res.success and res.photo is None, res.reason
