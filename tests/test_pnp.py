"""Tests of stdloc.localize.pnp: PoseLib absolute pose on synthetic correspondences."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from stdloc.cameras import Camera
from stdloc.geometry import lift_pixels, look_at, pose_errors, project_points
from stdloc.localize.pnp import (
    DENSE_RANSAC,
    SPARSE_RANSAC,
    PoseEstimate,
    RansacConfig,
    estimate_absolute_pose,
    refine_with_posed_views,
)

SCENE_SCALE = 4.0  # metres: points span about this much


def _scene(n: int = 200, seed: int = 0) -> tuple[Camera, np.ndarray, np.ndarray, np.ndarray]:
    """A 640x480 camera with a known pose and ``n`` visible points: (camera, w2c, uv, xyz)."""
    rng = np.random.default_rng(seed)
    w2c = look_at(np.array([1.0, -3.0, 1.5]), np.array([0.2, 0.5, 1.0]))
    cam = Camera.from_params(500.0, 510.0, 321.3, 238.7, 640, 480)
    # pixels inside the image at depths 2..6, lifted to the world, so every point is visible
    uv = rng.uniform([0, 0], [640, 480], (n, 2))
    z = rng.uniform(2.0, 6.0, n)
    xyz = lift_pixels(uv, z, cam.K, w2c)
    uv_proj, _ = project_points(xyz, cam.K, w2c)
    return cam, w2c, uv_proj, xyz


def test_exact_correspondences_recover_pose() -> None:
    cam, w2c, uv, xyz = _scene()
    est = estimate_absolute_pose(uv, xyz, cam, SPARSE_RANSAC)
    assert est.success and est.reason == ""
    assert est.w2c is not None and est.w2c.shape == (4, 4) and est.w2c.dtype == np.float64
    assert np.abs(est.w2c - w2c).max() < 1e-6
    assert est.num_inliers == len(uv) and est.inliers.all()
    assert est.iterations >= SPARSE_RANSAC.min_iterations


def test_pixel_centre_convention_matters() -> None:
    """PoseLib uses K as given: points shifted by half a pixel give a measurably other pose,
    so the +0.5 convention of project_points and K must (and does) match."""
    cam, w2c, uv, xyz = _scene()
    shifted = estimate_absolute_pose(uv - 0.5, xyz, cam, SPARSE_RANSAC)
    assert shifted.success
    rot, trans = pose_errors(shifted.w2c, w2c)
    assert rot > 0.02 or trans > 1e-3


def test_rescaled_camera_gives_same_pose() -> None:
    cam, w2c, uv, xyz = _scene()
    small = cam.rescaled(160, 120)
    est = estimate_absolute_pose(uv * 0.25, xyz, small, SPARSE_RANSAC)
    assert est.success and np.abs(est.w2c - w2c).max() < 1e-6


def test_half_outliers_with_noise() -> None:
    rng = np.random.default_rng(1)
    cam, w2c, uv, xyz = _scene(n=400, seed=1)
    uv = uv + rng.normal(0.0, 0.3, uv.shape)
    outlier = np.zeros(len(uv), dtype=bool)
    outlier[rng.permutation(len(uv))[: len(uv) // 2]] = True
    uv[outlier] = rng.uniform([0, 0], [640, 480], (int(outlier.sum()), 2))
    est = estimate_absolute_pose(uv, xyz, cam, SPARSE_RANSAC)
    assert est.success
    rot, trans = pose_errors(est.w2c, w2c)
    assert rot < 0.1
    assert trans < 1e-3 * SCENE_SCALE
    # inliers are (nearly) the true inliers; a random outlier may fall within 12 px
    assert est.inliers[~outlier].mean() > 0.99
    assert est.inliers[outlier].mean() < 0.05


def test_dense_preset_recovers_pose() -> None:
    cam, w2c, uv, xyz = _scene(n=100, seed=2)
    est = estimate_absolute_pose(uv, xyz, cam, DENSE_RANSAC)
    assert est.success and np.abs(est.w2c - w2c).max() < 1e-6
    assert est.iterations <= DENSE_RANSAC.max_iterations
    # the paper's 8 px inlier threshold: points moved 6 px away are inliers, 11 px are not
    rng = np.random.default_rng(3)
    angle = rng.uniform(0.0, 2 * np.pi, 20)
    moved = uv.copy()
    moved[:20] += np.stack([np.cos(angle), np.sin(angle)], 1) * np.repeat([6.0, 11.0], 10)[:, None]
    est = estimate_absolute_pose(moved, xyz, cam, DENSE_RANSAC)
    assert est.success and est.inliers[:10].all() and not est.inliers[10:20].any()
    assert est.inliers[20:].all() and est.num_inliers == 90


def test_torch_inputs_accepted() -> None:
    cam, w2c, uv, xyz = _scene(n=50)
    est = estimate_absolute_pose(torch.from_numpy(uv).float(), torch.from_numpy(xyz).float(),
                                 cam)
    assert est.success
    rot, trans = pose_errors(est.w2c, w2c)
    assert rot < 0.01 and trans < 1e-3


def _assert_failure(est: PoseEstimate, n: int, reason: str) -> None:
    assert not est.success
    assert est.w2c is None
    assert reason in est.reason
    assert est.inliers.shape == (n,) and est.inliers.dtype == bool


def test_too_few_points() -> None:
    cam, _, uv, xyz = _scene(n=3)
    _assert_failure(estimate_absolute_pose(uv, xyz, cam), 3, "too few correspondences (3 < 4)")
    cam, _, uv, xyz = _scene(n=5)
    _assert_failure(estimate_absolute_pose(uv, xyz, cam), 5,
                    "too few correspondences (5 < min_inliers=6)")
    empty = estimate_absolute_pose(np.zeros((0, 2)), np.zeros((0, 3)), cam)
    _assert_failure(empty, 0, "too few correspondences (0 < 4)")


def test_non_finite_rows_are_dropped() -> None:
    cam, w2c, uv, xyz = _scene(n=40)
    uv[:5, 0] = np.nan
    xyz[5:10, 2] = np.inf
    est = estimate_absolute_pose(uv, xyz, cam)
    assert est.success and np.abs(est.w2c - w2c).max() < 1e-6
    assert not est.inliers[:10].any() and est.inliers[10:].all()
    # non-finite everywhere but 3 rows -> too few
    uv[13:] = np.nan  # rows 10..12 stay finite
    _assert_failure(estimate_absolute_pose(uv, xyz, cam), 40, "too few correspondences (3 < 4)")


def test_all_outliers_fail() -> None:
    rng = np.random.default_rng(13)
    cam, _, _, xyz = _scene(n=100, seed=3)
    uv = rng.uniform([0, 0], [640, 480], (100, 2))  # unrelated to xyz
    # 30 random correspondences: P3P fits 3 exactly, chance agreement adds one or two
    est = estimate_absolute_pose(uv[:30], xyz[:30], cam, SPARSE_RANSAC)
    _assert_failure(est, 30, "too few inliers")
    assert 0 < est.num_inliers < SPARSE_RANSAC.min_inliers
    # with more points 6 chance inliers are likely; a larger min_inliers rejects them
    strict = dataclasses.replace(SPARSE_RANSAC, min_inliers=12)
    _assert_failure(estimate_absolute_pose(uv, xyz, cam, strict), 100, "too few inliers")


def test_degenerate_points_fail() -> None:
    cam, _, uv, _ = _scene(n=30)
    same = np.tile([[0.5, 0.2, 1.0]], (30, 1))  # every 3D point identical
    est = estimate_absolute_pose(uv, same, cam)
    assert not est.success and est.w2c is None and est.reason


def test_shape_errors() -> None:
    cam, _, uv, xyz = _scene(n=10)
    with pytest.raises(ValueError, match=r"points2d must have shape \[N, 2\], got \(10, 3\)"):
        estimate_absolute_pose(xyz, xyz, cam)
    with pytest.raises(ValueError, match="differ in length: 10 vs 9"):
        estimate_absolute_pose(uv, xyz[:9], cam)


def test_ransac_config_validation() -> None:
    with pytest.raises(ValueError, match="max_reproj_error"):
        RansacConfig(max_reproj_error=0.0)
    with pytest.raises(ValueError, match="min_iterations <= max_iterations"):
        RansacConfig(min_iterations=10, max_iterations=5)
    with pytest.raises(ValueError, match="min_inliers must be >= 4"):
        RansacConfig(min_inliers=3)
    with pytest.raises(ValueError, match="success_prob"):
        RansacConfig(success_prob=1.0)
    with pytest.raises(ValueError, match="max_sample_points"):
        RansacConfig(max_sample_points=3)
    with pytest.raises(dataclasses.FrozenInstanceError):
        SPARSE_RANSAC.min_inliers = 10  # type: ignore[misc]


def test_subsampled_ransac_matches_full_ransac() -> None:
    """RANSAC on a 500-point subset, then refinement on the inliers of all 5,000 points: the
    pose is as accurate as RANSAC on all of them and every point gets an inlier flag."""
    rng = np.random.default_rng(3)
    cam, w2c, uv, xyz = _scene(n=5000, seed=3)
    uv = uv + rng.normal(0.0, 0.5, uv.shape)
    outlier = rng.random(len(uv)) < 0.6
    uv[outlier] = rng.uniform([0, 0], [640, 480], (int(outlier.sum()), 2))
    full = estimate_absolute_pose(uv, xyz, cam, DENSE_RANSAC)
    sub_cfg = dataclasses.replace(DENSE_RANSAC, max_sample_points=500)
    sub = estimate_absolute_pose(uv, xyz, cam, sub_cfg)
    assert full.success and sub.success
    assert sub.inliers.shape == (5000,) and sub.info["sample_points"] == 500
    for est in (full, sub):
        rot, trans = pose_errors(est.w2c, w2c)
        assert rot < 0.05 and trans < 5e-4 * SCENE_SCALE
        assert est.inliers[~outlier].mean() > 0.99
    # the refined subset pose and the full pose agree far better than their errors
    rot, trans = pose_errors(sub.w2c, full.w2c)
    assert rot < 0.02 and trans < 2e-4 * SCENE_SCALE
    assert abs(sub.num_inliers - full.num_inliers) <= 0.01 * full.num_inliers
    # deterministic for a seed; fewer points than the cap: plain RANSAC
    again = estimate_absolute_pose(uv, xyz, cam, sub_cfg)
    assert np.array_equal(again.w2c, sub.w2c)
    small = estimate_absolute_pose(uv[:400], xyz[:400], cam, sub_cfg)
    assert "sample_points" not in small.info


def test_subsampled_ransac_all_outliers_fail() -> None:
    rng = np.random.default_rng(40)
    cam, _, uv, xyz = _scene(n=3000, seed=4)
    uv = rng.uniform([0, 0], [640, 480], uv.shape)
    est = estimate_absolute_pose(uv, xyz, cam,
                                 dataclasses.replace(DENSE_RANSAC, max_sample_points=300,
                                                     max_reproj_error=0.5, min_inliers=50))
    assert not est.success and est.w2c is None


def _posed_views(xyz: np.ndarray, cam: Camera, centres: list[list[float]]
                 ) -> tuple[np.ndarray, list[tuple[np.ndarray, np.ndarray]]]:
    """Views of known pose at ``centres`` looking at the scene: their w2c # [V, 4, 4] and
    their projections of the visible ``xyz`` beside the query's indices of them."""
    w2cs, projected = [], []
    for c in centres:
        w2c = look_at(np.array(c), np.array([0.2, 0.5, 1.0]))
        uv, z = project_points(xyz, cam.K, w2c)
        seen = (z > 0) & (uv >= 0).all(1) & (uv < [cam.width, cam.height]).all(1)
        w2cs.append(w2c)
        projected.append((uv[seen], np.nonzero(seen)[0]))
    return np.stack(w2cs), projected


def test_posed_views_correct_a_pose_from_biased_points() -> None:
    """Points triangulated with an error give a PnP pose off by that error; the query's exact
    2D-2D matches with two views of known pose pull it back (refine_with_posed_views)."""
    cam, w2c, uv, xyz = _scene(300)
    rng = np.random.default_rng(1)
    biased = xyz + np.array([0.01, -0.01, 0.005]) + rng.normal(0, 0.002, xyz.shape)
    config = RansacConfig(max_reproj_error=3.0, min_iterations=100, max_iterations=10000)
    pnp = estimate_absolute_pose(uv, biased, cam, config)
    assert pnp.success
    view_w2c, projected = _posed_views(xyz, cam, [[0.6, -3.2, 1.4], [1.4, -2.8, 1.6]])
    views = [(view_uv, uv[rows]) for view_uv, rows in projected]
    assert all(len(v[0]) > 100 for v in views)
    refined = refine_with_posed_views(pnp, uv, biased, cam, views, view_w2c, [cam, cam], config,
                                      max_epipolar_error=1.0)
    assert refined.success and refined.info["hybrid"]["iterations"] >= 0
    rot0, trans0 = pose_errors(pnp.w2c, w2c)
    rot1, trans1 = pose_errors(refined.w2c, w2c)
    assert trans0 > 5e-3
    assert trans1 < 0.9 * trans0 and rot1 < rot0  # 15.1 -> 12.3 mm here: both kinds weigh


def test_posed_views_leave_a_failed_pose_alone() -> None:
    cam, _, uv, xyz = _scene(10)
    failed = PoseEstimate.failure("too few", len(uv))
    out = refine_with_posed_views(failed, uv, xyz, cam, [], np.zeros((0, 4, 4)), [],
                                  SPARSE_RANSAC, max_epipolar_error=1.0)
    assert out is failed
