"""The photo refinement: its database format, the triangulation of tracks and query matches,
the refinement on exact synthetic geometry, and its gain on the demo room's map."""

from __future__ import annotations

import dataclasses
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from stdloc.cameras import Camera
from stdloc.features.keypoints import SparseFeatures
from stdloc.geometry import look_at, perturb_pose, pose_errors, triangulate_observations
from stdloc.localize.photos import PhotoConfig, match_scale, refine_with_photos
from stdloc.mapping.photos import PhotoStageConfig, triangulate_tracks
from stdloc.photodb import PhotoDatabase, PhotoFormatError, load_photos, save_photos

WIDTH, HEIGHT, F = 320, 240, 300.0


def _camera(eye: np.ndarray) -> Camera:
    return Camera.from_params(F, F, WIDTH / 2, HEIGHT / 2, WIDTH, HEIGHT,
                              look_at(eye, np.zeros(3)))


def _scene(seed: int = 0, num_points: int = 600, num_photos: int = 8, dim: int = 16):
    """Points on a box face in front of a ring of cameras, each point with a random unit
    descriptor: ``(points # [P, 3], descriptors # [P, dim], cameras)``."""
    rng = np.random.default_rng(seed)
    points = rng.uniform([-1, -1, -0.2], [1, 1, 0.2], size=(num_points, 3))
    desc = rng.normal(size=(num_points, dim)).astype(np.float32)
    desc /= np.linalg.norm(desc, axis=1, keepdims=True)
    angles = np.linspace(-0.5, 0.5, num_photos)
    cameras = [_camera(np.array([4 * np.sin(a), -4 * np.cos(a), 1.0])) for a in angles]
    return points, desc, cameras


def _observe(points: np.ndarray, camera: Camera) -> np.ndarray:
    """Rows of the points inside the image and their pixels. -> ([K], [K, 2])"""
    cam = camera.w2c[:3, :3] @ points.T + camera.w2c[:3, 3:]  # [3, P]
    uv = (camera.K @ cam)[:2] / cam[2]
    inside = (cam[2] > 0) & (uv[0] > 0) & (uv[0] < WIDTH) & (uv[1] > 0) & (uv[1] < HEIGHT)
    return np.nonzero(inside)[0], uv.T[inside]


def _noisy(desc: np.ndarray, rng: np.random.Generator | None, sigma: float) -> np.ndarray:
    """Unit descriptors with Gaussian noise of ``sigma`` per dimension (another view's
    descriptor of the same point: cosine about 0.98 at 0.05 in 16-D)."""
    if rng is None or sigma == 0:
        return desc
    out = desc + rng.normal(scale=sigma, size=desc.shape).astype(np.float32)
    return out / np.linalg.norm(out, axis=1, keepdims=True)


def _database(points: np.ndarray, desc: np.ndarray, cameras: list[Camera], *,
              rng: np.random.Generator | None = None, pixel_sigma: float = 0.0,
              desc_sigma: float = 0.0) -> PhotoDatabase:
    """The photos of ``cameras``: every visible point a keypoint, optionally with pixel noise
    and a per-photo descriptor noise (``rng`` needed for either)."""
    offsets, kps, descs = [0], [], []
    for cam in cameras:
        rows, uv = _observe(points, cam)
        if rng is not None and pixel_sigma > 0:
            uv = uv + rng.normal(scale=pixel_sigma, size=uv.shape)
        kps.append(uv.astype(np.float32))
        descs.append(_noisy(desc[rows], rng, desc_sigma).astype(np.float16))
        offsets.append(offsets[-1] + len(rows))
    n = offsets[-1]
    return PhotoDatabase([f"p{i}.png" for i in range(len(cameras))],
                         np.array([[WIDTH, HEIGHT]] * len(cameras)),
                         np.stack([c.K for c in cameras]), np.stack([c.w2c for c in cameras]),
                         np.array(offsets), np.concatenate(kps), np.concatenate(descs),
                         np.full((n, 3), np.nan, np.float32), {"test": True})


def _query(points: np.ndarray, desc: np.ndarray, camera: Camera, *,
           rng: np.random.Generator | None = None, pixel_sigma: float = 0.0,
           desc_sigma: float = 0.0, outliers: float = 0.0) -> SparseFeatures:
    """The query's keypoints at ``camera``; ``outliers``: that share of them carries the
    descriptor of another point (a confident wrong match)."""
    rows, uv = _observe(points, camera)
    d = _noisy(desc[rows], rng, desc_sigma)
    if rng is not None and pixel_sigma > 0:
        uv = uv + rng.normal(scale=pixel_sigma, size=uv.shape)
    if outliers > 0:
        assert rng is not None
        wrong = rng.choice(len(rows), int(outliers * len(rows)), replace=False)
        d = d.copy()
        d[wrong] = d[rng.permutation(wrong)]
    return SparseFeatures(uv.astype(np.float64), torch.from_numpy(d),
                          np.ones(len(rows), np.float32))


def test_photo_database_round_trip_and_clear_errors(tmp_path: Path) -> None:
    points, desc, cameras = _scene()
    db = _database(points, desc, cameras[:3])
    path = save_photos(db, tmp_path / "photos.npz")
    back = load_photos(path, feature_dim=16)
    assert back.names == db.names and back.config == {"test": True}
    for key in ("sizes", "intrinsics", "w2c", "offsets", "keypoints", "descriptors", "points"):
        np.testing.assert_array_equal(getattr(back, key), getattr(db, key), err_msg=key)
    assert back.camera(1).width == WIDTH and np.allclose(back.camera(1).w2c, cameras[1].w2c)

    with pytest.raises(PhotoFormatError, match=r"key 'descriptors': expected shape \(\d+, 32\)"):
        load_photos(path, feature_dim=32)
    bad = dataclasses.replace(db, offsets=db.offsets[::-1].copy())
    with pytest.raises(PhotoFormatError, match="key 'offsets'"):
        load_photos(save_photos(bad, tmp_path / "bad.npz"))
    with np.load(path) as z:
        data = {k: z[k] for k in z.files if k != "points"}
    np.savez(tmp_path / "old.npz", **data)
    with pytest.raises(PhotoFormatError, match=r"missing keys \['points'\]"):
        load_photos(tmp_path / "old.npz")
    (tmp_path / "cut.npz").write_bytes(path.read_bytes()[:1000])
    with pytest.raises(PhotoFormatError, match="truncated or corrupt"):
        load_photos(tmp_path / "cut.npz")
    with pytest.raises(PhotoFormatError, match="not found"):
        load_photos(tmp_path / "none.npz")


def test_triangulation_recovers_points_and_rejects_a_moved_observation() -> None:
    points, _, cameras = _scene(num_points=50)
    proj = np.stack([c.K @ c.w2c[:3] for c in cameras[:4]])  # [V, 3, 4]
    uv = np.stack([_observe(points, c)[1] for c in cameras[:4]], axis=1)  # all inside
    assert uv.shape == (50, 4, 2)
    valid = np.ones((50, 4), dtype=bool)
    valid[:10, 2:] = False  # two views only for the first ten
    X, ok = triangulate_observations(np.broadcast_to(proj, (50, 4, 3, 4)), uv, valid, 0.5)
    assert ok.all()
    np.testing.assert_allclose(X, points, atol=1e-6)
    uv[20, 1] += 3.0  # one observation 3 px off: that point fails the 0.5-px check
    _, ok = triangulate_observations(np.broadcast_to(proj, (50, 4, 3, 4)), uv, valid, 0.5)
    assert not ok[20] and ok[np.arange(50) != 20].all()


def test_tracks_give_every_shared_keypoint_its_point() -> None:
    points, desc, cameras = _scene()
    db = _database(points, desc, cameras)
    tracked, metrics = triangulate_tracks(db, PhotoStageConfig(track_photos=3), extent=4.0)
    finite = np.isfinite(tracked[:, 0])
    assert finite.mean() > 0.95, metrics
    # each keypoint's true point: photo rows follow _observe's order
    truth = np.concatenate([points[_observe(points, c)[0]] for c in cameras])
    np.testing.assert_allclose(tracked[finite], truth[finite], atol=1e-4)
    none, metrics = triangulate_tracks(db, PhotoStageConfig(track_photos=0), extent=4.0)
    assert np.isnan(none).all() and metrics["num_tracks"] == 0


@pytest.mark.parametrize(("use_tracks", "hybrid"), [(True, False), (False, False), (True, True)])
def test_refinement_recovers_the_pose_from_a_rough_one_or_from_none(use_tracks: bool,
                                                                    hybrid: bool) -> None:
    """Noisy keypoints (0.5 px), descriptors that differ between views, 20 % of the query's
    matches wrong, and a query farther from the scene than every photo: from a rough pose
    and from none (retrieval by descriptors), the pose is found and the wrong matches are
    outliers; with the photos' 2D-2D matches in the final refinement too (hybrid)."""
    rng = np.random.default_rng(7)
    points, desc, cameras = _scene()
    db = _database(points, desc, cameras, rng=rng, pixel_sigma=0.5, desc_sigma=0.05)
    if use_tracks:
        db = dataclasses.replace(db, points=triangulate_tracks(db, PhotoStageConfig(), 4.0)[0])
    truth = _camera(np.array([0.4, -6.0, 1.6]))  # the photos are 4 from the centre, this 6
    query = _query(points, desc, truth, rng=rng, pixel_sigma=0.5, desc_sigma=0.05,
                   outliers=0.2)
    config = PhotoConfig(num_photos=4, use_tracks=use_tracks, hybrid_refinement=hybrid)
    rough = perturb_pose(truth.w2c, 0.2, 5.0, np.random.default_rng(1))
    for start in (rough, None):
        result = refine_with_photos(db, query, truth, start, config, extent=4.0)
        assert result.success, result.reason
        assert result.retrieval == ("pose" if start is not None else "descriptors")
        rot, trans = pose_errors(result.w2c, truth.w2c)
        # measured 0.05-0.10 deg / 10.5-16.4 mm (0.3 % of the 6-unit distance)
        assert rot < 0.2 and trans < 0.03, (rot, trans)
        # the wrong fifth is out, the rest in: measured 0.80-0.81 of the points
        assert 0.7 * result.num_points < result.num_inliers < 0.85 * result.num_points
        assert result.num_points > 200


def test_refinement_of_an_unrelated_query_fails_with_a_reason() -> None:
    points, desc, cameras = _scene()
    db = _database(points, desc, cameras)
    other_points, other_desc, _ = _scene(seed=5)
    truth = _camera(np.array([0.3, -3.8, 1.2]))
    result = refine_with_photos(db, _query(other_points, other_desc, truth), truth, truth.w2c,
                                PhotoConfig(), extent=4.0)
    assert not result.success and result.w2c is None
    assert "photos" in result.reason or "PnP" in result.reason, result.reason


def test_the_photos_depth_scale_is_their_points_median_depth() -> None:
    """``depth_scale`` is the median depth of the tracked points in the photos sampled; it
    does not change when photos of a far place widen the area the photos cover (their
    camera extent does), and photos without tracks have none."""
    points, desc, cameras = _scene()
    db = _database(points, desc, cameras)
    assert db.depth_scale() is None  # no tracks
    rows = [_observe(points, c)[0] for c in cameras]
    tracked = dataclasses.replace(db, points=np.concatenate(
        [points[r] for r in rows]).astype(np.float32))
    depths = np.concatenate([points[r] @ c.w2c[2, :3] + c.w2c[2, 3]
                             for r, c in zip(rows, cameras, strict=True)])
    assert tracked.depth_scale() == pytest.approx(np.median(depths), rel=1e-5)
    far = [_camera_at(c, np.array([50.0, 0.0, 0.0])) for c in cameras]
    wide = _database(np.concatenate([points, points + [50.0, 0.0, 0.0]]),
                     np.concatenate([desc, desc]), cameras + far)
    wide = dataclasses.replace(wide, points=np.concatenate(
        [points[r] for r in rows] + [points[r] + [50.0, 0.0, 0.0] for r in rows]
    ).astype(np.float32))
    assert wide.depth_scale() == pytest.approx(tracked.depth_scale(), rel=0.05)
    with pytest.raises(ValueError, match="distance_scale: expected 'depth' or 'extent'"):
        PhotoConfig(distance_scale="width")


def test_retrieval_stops_where_no_photo_sees_the_query() -> None:
    """A query of another place shares almost no mutual matches with the photos: under
    ``min_matches`` the retrieval by descriptors is not refined (``unseen``, no PnP), from no
    start and after a failed start alike; a query of the place passes the same gate."""
    points, desc, cameras = _scene(dim=64)  # 64-D: chance cosines stay below 0.75
    db = _database(points, desc, cameras)
    scale = match_scale(db)
    assert scale > 100, scale  # each photo shares most of its points with its neighbours
    need = PhotoConfig().min_match_ratio * scale
    other_points, other_desc, _ = _scene(seed=5, dim=64)
    truth = _camera(np.array([0.3, -3.8, 1.2]))
    junk = _query(other_points, other_desc, truth)
    config = PhotoConfig(num_photos=4)
    for start in (None, truth.w2c):
        result = refine_with_photos(db, junk, truth, start, config, extent=4.0,
                                    min_matches=need)
        assert not result.success and result.unseen, result.reason
        assert "no mapping photo sees the query" in result.reason, result.reason
    assert refine_with_photos(db, junk, truth, None, config, extent=4.0,
                              min_matches=need).pose is None  # no PnP was run
    ungated = refine_with_photos(db, junk, truth, None, config, extent=4.0)
    assert not ungated.unseen and ungated.pose is not None
    found = refine_with_photos(db, _query(points, desc, truth), truth, None, config,
                               extent=4.0, min_matches=need)
    assert found.success and not found.unseen, found.reason


def test_matches_that_disagree_fail_the_inlier_ratio_gate() -> None:
    """Every descriptor passes the similarity gate, but only 15 % of the query's keypoints
    sit where their point projects (the rest are shuffled): the PnP finds those 15 % as
    inliers, more than RANSAC's minimum, and the inlier-ratio gate fails the stage."""
    rng = np.random.default_rng(3)
    points, desc, cameras = _scene()
    db = _database(points, desc, cameras)
    truth = _camera(np.array([0.3, -3.8, 1.2]))
    query = _query(points, desc, truth)
    moved = rng.choice(len(query), int(0.85 * len(query)), replace=False)
    xy = query.xy.copy()
    xy[moved] = xy[rng.permutation(moved)]
    query = SparseFeatures(xy, query.descriptors, query.scores)
    config = PhotoConfig(num_photos=4)
    result = refine_with_photos(db, query, truth, truth.w2c, config, extent=4.0)
    assert not result.success and result.w2c is None
    assert result.reason.startswith("inlier ratio 0.1"), result.reason
    assert result.pose is not None and result.pose.num_inliers >= config.ransac.min_inliers
    loose = dataclasses.replace(config, min_inlier_ratio=0.1)
    assert refine_with_photos(db, query, truth, truth.w2c, loose, extent=4.0).success


def test_a_wrong_start_is_recovered_by_retrieval_by_descriptors() -> None:
    """Two places 20 units apart, each with its own photos and points. From a start pose at
    the other place, the photos retrieved by pose share no descriptor with the query and
    the stage fails there; the retry from the photos retrieved by descriptors finds the
    pose (off: it fails)."""
    points, desc, cameras = _scene()
    far_points, far_desc, _ = _scene(seed=11)
    offset = np.array([20.0, 0.0, 0.0])
    far_cameras = [_camera_at(c, offset) for c in cameras]
    db = _database(np.concatenate([points, far_points + offset]),
                   np.concatenate([desc, far_desc]), cameras + far_cameras)
    assert db.index is None  # built by hand: every photo is ranked
    truth = _camera(np.array([0.3, -3.8, 1.2]))
    query = _query(points, desc, truth)
    wrong = _camera_at(truth, offset).w2c
    config = PhotoConfig(num_photos=4)
    result = refine_with_photos(db, query, truth, wrong, config, extent=4.0)
    assert result.success and result.retrieval == "descriptors", result.reason
    assert all(int(name[1:-4]) < len(cameras) for name in result.photos), result.photos
    rot, trans = pose_errors(result.w2c, truth.w2c)
    assert rot < 1e-3 and trans < 1e-4, (rot, trans)
    off = dataclasses.replace(config, descriptor_retrieval=False)
    failed = refine_with_photos(db, query, truth, wrong, off, extent=4.0)
    assert not failed.success and failed.retrieval == "pose"


def _camera_at(camera: Camera, offset: np.ndarray) -> Camera:
    """``camera`` moved by ``offset`` in the world."""
    move = np.eye(4)
    move[:3, 3] = -offset
    return camera.with_pose(camera.w2c @ move)


def test_photo_refinement_is_more_accurate_than_the_paper_pipeline(localizer, queries) -> None:
    """On the demo room's map the final poses with the photo refinement are at least 2x
    closer than the paper's sparse-to-dense poses (measured: 0.27 vs 1.1 cm median)."""
    from stdloc.localize import Localizer

    paper = Localizer(localizer.gaussians, localizer.landmarks, localizer.detector,
                      localizer.extractor, localizer.map_longest_edge,
                      dataclasses.replace(localizer.config, photos=None))
    errors = {"photo": [], "paper": []}
    for frame in queries[::4]:
        ours, theirs = localizer.localize(frame.image_path, frame.camera), \
            paper.localize(frame.image_path, frame.camera)
        assert ours.success and theirs.success and theirs.photo is None
        assert ours.photo is not None and ours.photo.success, ours.photo
        assert ours.to_dict()["photo"]["num_inliers"] == ours.num_inliers >= 20
        errors["photo"].append(pose_errors(ours.w2c, frame.camera.w2c)[1])
        errors["paper"].append(pose_errors(theirs.w2c, frame.camera.w2c)[1])
    assert np.median(errors["photo"]) < 0.5 * np.median(errors["paper"]), errors
    assert np.median(errors["photo"]) < 0.006, errors


def test_the_photos_typical_match_count_is_stored_and_gates_a_blank_frame(
        small_map: Path, queries) -> None:
    """The photos stage stores the photos' typical match count; a localizer of a map without
    it (built before) computes the same once. A blank frame fails at the gate, and a query
    of the room passes it."""
    from stdloc.localize import Localizer
    from stdloc.mapdir import read_map_json

    stored = read_map_json(small_map)["stages"]["photos"]["metrics"]["match_scale"]
    loc = Localizer.from_map(small_map)
    assert loc.photo_distance_scale == loc.photo_depth == loc.photos.depth_scale() > 0
    extent = dataclasses.replace(loc.config, photos=dataclasses.replace(
        loc.config.photos, distance_scale="extent"))
    assert Localizer.from_map(small_map, extent).photo_distance_scale == loc.camera_extent
    assert loc.match_scale == stored > 50, stored
    loc.match_scale = None  # as a map built before the stage stored it
    assert loc.min_photo_matches() == pytest.approx(PhotoConfig().min_match_ratio * stored)
    assert loc.match_scale == stored
    camera = queries[0].camera
    blank = loc.localize(np.full((camera.height, camera.width, 3), 128, np.uint8), camera)
    assert not blank.success and blank.photo is not None and blank.photo.unseen, blank.reason
    assert "no mapping photo sees the query" in blank.reason, blank.reason
    real = loc.localize(queries[1].image_path, queries[1].camera)
    assert real.success and not real.photo.unseen, real.reason


def test_photos_stage_can_be_disabled_and_rebuilt(small_map: Path, small_room: Path,
                                                  tmp_path: Path) -> None:
    from stdloc.data import load_dataset
    from stdloc.localize import Localizer
    from stdloc.mapdir import load_map
    from stdloc.mapping.pipeline import build_map, map_config_from_table

    copy = tmp_path / "map"
    shutil.copytree(small_map, copy)
    scene = load_dataset(small_room)
    record = load_map(copy, load_gaussians=False).stage("photos")
    assert record["metrics"]["num_tracks"] > 500 and record["config"]["longest_edge"] == 1024
    build_map(scene, copy, map_config_from_table({"photos": {"enabled": False}}),
              stages=("photos",), progress=False)
    assert load_map(copy, load_gaussians=False).stage("photos") is None
    assert not (copy / "photos.npz").exists() and Localizer.from_map(copy).photos is None
    build_map(scene, copy, map_config_from_table({}), stages=("photos",), progress=False)
    again = load_map(copy, load_gaussians=False).stage("photos")
    assert again["sha256"] == record["sha256"]  # deterministic: the same file again


def test_the_photos_stage_takes_its_own_extractor(small_map: Path, small_room: Path,
                                                  queries, tmp_path: Path) -> None:
    """PhotoStageConfig.extractor: the photos (and the query's keypoints of the photo
    refinement) from alike-n, the Gaussians and the dense stage still from the map's."""
    from stdloc.data import load_dataset
    from stdloc.localize import Localizer
    from stdloc.mapdir import load_map
    from stdloc.mapping.pipeline import build_map, map_config_from_table

    copy = tmp_path / "map"
    shutil.copytree(small_map, copy)
    build_map(load_dataset(small_room), copy,
              map_config_from_table({"photos": {"extractor": "alike-n", "track_photos": 2}}),
              stages=("photos",), progress=False)
    loaded = load_map(copy, load_gaussians=False)
    assert loaded.stage("photos")["extractor"] == {"name": "alike-n", "dim": 128}
    assert (loaded.photo_extractor_name, loaded.extractor_name) == ("alike-n", "alike-t")
    loc = Localizer.from_map(copy)
    assert loc.photo_extractor.name == "alike-n" and loc.extractor.name == "alike-t"
    assert loc.photos is not None and loc.photos.descriptors.shape[1] == 128
    frame = queries[0]
    result = loc.localize(frame.image_path, frame.camera)
    assert result.success and result.photo is not None and result.photo.success
    assert pose_errors(result.w2c, frame.camera.w2c)[1] < 0.01
    with pytest.raises(ValueError, match="extractor"):
        map_config_from_table({"photos": {"extractor": "alike-x"}})


@pytest.mark.parametrize("size", [(96, 128), (75, 101)])
def test_alike_sparse_path_matches_the_dense_network(size: tuple[int, int]) -> None:
    """ALIKE's sparse path (score map per level, descriptors only at the points) gives the
    dense network's scores and, at pixel centres, its descriptors."""
    from stdloc.features import create_extractor
    from stdloc.features.base import DenseExtractor

    ext = create_extractor("alike-t")
    image = torch.rand(1, 3, *size, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        dense = ext(image)
        scores, describe = ext.sparse_maps(image)
        ij = torch.tensor([[0, 0], [size[0] // 2, size[1] // 3], [size[0] - 1, size[1] - 1]])
        got = describe(ij.flip(1).float() + 0.5)  # [3, D]
        _, generic = DenseExtractor.sparse_maps(ext, image)  # the dense default's sampler
        also = generic(ij.flip(1).float() + 0.5)
    torch.testing.assert_close(scores, dense.scores[0, 0], atol=1e-5, rtol=0)
    want = dense.descriptors[0, :, ij[:, 0], ij[:, 1]].T
    assert torch.all((got * want).sum(1) > 0.9999)
    assert torch.all((also * want).sum(1) > 0.9999)
