"""Tests of stdloc.localize.dense: coarse-to-fine dense matching and iterative refinement.

The scene is a self-consistent feature field: Gaussians are placed on the exact depth maps of
a query view of the tiny synthetic room and its three nearest train views, each carrying a
smooth multi-scale random-Fourier feature of its position. The query feature map is rendered
from the same Gaussians at the ground-truth pose, so dense refinement from a perturbed pose
must converge back to it.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F

import stdloc.localize.dense as dense_module
from stdloc.cameras import Camera
from stdloc.data.synthetic import load_synthetic
from stdloc.gaussians import FeatureGaussians
from stdloc.geometry import lift_depth_map, look_at, perturb_pose, pose_errors, project_points
from stdloc.localize.dense import (
    DENSE_INDOOR,
    DENSE_OUTDOOR,
    DENSE_PAPER_INDOOR,
    DENSE_PAPER_OUTDOOR,
    DENSE_PRESETS,
    DenseConfig,
    dense_matches,
    move_evidence,
    refine_dense,
    subpixel_offsets,
    triangle_downsample,
    valid_depth_mask,
)
from stdloc.localize.pnp import DENSE_RANSAC
from stdloc.localize.timing import DENSE_TIMING_KEYS
from stdloc.render import render
from stdloc.tensor_ops import as_batch

FINE = 160
# the threshold is rescaled from 640 to the fine resolution: 4 px at 640 is 1 px at 160
CONFIG = dataclasses.replace(DENSE_INDOOR, fine_longest_edge=FINE)
FEATURE_DIM = 32


@dataclasses.dataclass(frozen=True, eq=False)
class FieldScene:
    gaussians: FeatureGaussians
    camera: Camera  # fine resolution, GT pose
    query_features: torch.Tensor  # [D, H, W]


def _fourier_features(xyz: np.ndarray, seed: int = 0) -> np.ndarray:
    """Smooth features of world positions: cosines at wavelengths 1, 0.5 and 0.25 m. # [N, D]"""
    rng = np.random.default_rng(seed)
    wavelengths = np.repeat([1.0, 0.5, 0.25], [12, 10, 10])
    freqs = rng.normal(size=(3, FEATURE_DIM)) * (2 * np.pi / wavelengths)
    phase = rng.uniform(0, 2 * np.pi, FEATURE_DIM)
    return np.cos(xyz @ freqs + phase)


def _build_scene(root: Path, query_index: int) -> FieldScene:
    scene = load_synthetic(root)
    train, test = scene.split("train"), scene.split("test")
    query = test[query_index]
    dist = [np.linalg.norm(f.camera.center - query.camera.center) for f in train]
    views = [query] + [train[i] for i in np.argsort(dist)[:3]]
    xyz, scale = [], []
    for frame in views:
        depth = np.load(frame.depth_path)  # [h, w]
        xyz.append(lift_depth_map(depth, frame.camera.K, frame.camera.w2c).reshape(-1, 3))
        scale.append(0.8 * depth.reshape(-1) / frame.camera.fx)  # ~ a pixel's footprint
    xyz, scale = np.concatenate(xyz), np.concatenate(scale)
    n = len(xyz)

    def t(a: np.ndarray) -> torch.Tensor:
        return torch.as_tensor(a, dtype=torch.float32)

    gaussians = FeatureGaussians(
        means=t(xyz), quats=t(np.tile([1.0, 0.0, 0.0, 0.0], (n, 1))),
        log_scales=t(np.log(np.repeat(scale[:, None], 3, axis=1))),
        opacity_logits=torch.full((n,), 3.0), sh=torch.zeros(n, 1, 3),
        features=t(_fourier_features(xyz)))
    camera = query.camera.with_longest_edge(FINE)
    with torch.no_grad():
        out = render(gaussians, camera, render_features=True)
    return FieldScene(gaussians, camera, out.features.permute(2, 0, 1).contiguous())


@pytest.fixture(scope="module")
def field_scenes(tiny_synthetic_dataset: Path) -> dict[int, FieldScene]:
    return {i: _build_scene(tiny_synthetic_dataset, i) for i in (0, 4)}


def _perturb(w2c: np.ndarray, translation: float, degrees: float, seed: int) -> np.ndarray:
    """``w2c`` with its camera rotated by ``degrees`` about a random axis and moved."""
    return perturb_pose(w2c, translation, degrees, np.random.default_rng(seed))


# ------------------------------------------------------------------------- refinement


@pytest.mark.parametrize("view", [0, 4])
def test_refinement_converges(field_scenes: dict[int, FieldScene], view: int) -> None:
    s = field_scenes[view]
    gt = s.camera.w2c
    init = _perturb(gt, 0.05, 3.0, seed=view + 1)
    init_rot, init_trans = pose_errors(init, gt)
    res = refine_dense(s.gaussians, s.query_features, s.camera, init, CONFIG)
    assert res.success and res.refined and res.reason == ""
    assert len(res.iterations) == CONFIG.iterations == 4
    rot, trans = pose_errors(res.w2c, gt)
    assert rot < 0.5 and trans < 0.01, (rot, trans)
    prev = (init_rot, init_trans)
    for it in res.iterations:
        assert it.success and it.w2c is not None
        assert it.num_inliers >= CONFIG.min_inliers
        assert it.num_inliers >= 0.9 * it.num_matches  # a self-consistent field
        assert set(it.timing_ms) == set(DENSE_TIMING_KEYS) and all(
            v > 0 for v in it.timing_ms.values())
        err = pose_errors(it.w2c, gt)
        # never much worse than the pose it started from (noise in the near-degenerate
        # rotation/translation direction of a flat view is allowed)
        assert err[0] < max(prev[0], 0.2) + 0.1 and err[1] < max(prev[1], 0.005) + 0.003
        prev = err
    np.testing.assert_array_equal(res.w2c, res.iterations[-1].w2c)
    summary = json.loads(json.dumps(res.to_dict()))
    assert summary["refined"] and len(summary["iterations"]) == 4
    np.testing.assert_allclose(summary["w2c"], res.w2c)
    # matches of the last iteration: query pixels agree with the GT projection of the 3D points
    m = res.matches
    assert m is not None and len(m) == res.iterations[-1].num_matches
    assert m.query_uv.shape == m.rendered_uv.shape == (len(m), 2)
    assert m.points3d.shape == (len(m), 3) and m.inliers.shape == (len(m),)
    np.testing.assert_array_equal(m.render_w2c, res.iterations[-2].w2c)
    uv_gt, _ = project_points(m.points3d, s.camera.K, gt)
    assert np.median(np.linalg.norm(m.query_uv - uv_gt, axis=1)) < 0.3


def test_subpixel_refinement_helps(field_scenes: dict[int, FieldScene]) -> None:
    s = field_scenes[4]
    init = _perturb(s.camera.w2c, 0.05, 3.0, seed=5)
    integer = refine_dense(s.gaussians, s.query_features, s.camera, init,
                           dataclasses.replace(CONFIG, subpixel=False))
    sub = refine_dense(s.gaussians, s.query_features, s.camera, init, CONFIG)
    assert integer.refined and sub.refined
    rot_i, trans_i = pose_errors(integer.w2c, s.camera.w2c)
    rot_s, trans_s = pose_errors(sub.w2c, s.camera.w2c)
    init_rot, init_trans = pose_errors(init, s.camera.w2c)
    # integer matches stall once the residual motion is under half a pixel ...
    assert rot_i < init_rot / 3 and trans_i < init_trans / 2
    # ... sub-pixel matches keep converging
    assert rot_s < rot_i and trans_s < trans_i


def test_paper_preset_converges(field_scenes: dict[int, FieldScene]) -> None:
    s = field_scenes[4]
    init = _perturb(s.camera.w2c, 0.05, 3.0, seed=7)
    # the paper's 8 px are fine pixels at 640: 2 px at 160
    paper = dataclasses.replace(DENSE_PAPER_INDOOR, fine_longest_edge=FINE,
                                ransac=dataclasses.replace(DENSE_RANSAC, max_reproj_error=2.0))
    res = refine_dense(s.gaussians, s.query_features, s.camera, init, paper)
    assert res.success and len(res.iterations) == 4
    rot, trans = pose_errors(res.w2c, s.camera.w2c)
    init_rot, init_trans = pose_errors(init, s.camera.w2c)
    assert rot < init_rot / 3 and trans < init_trans / 2


def test_outdoor_preset_runs_one_iteration(field_scenes: dict[int, FieldScene]) -> None:
    s = field_scenes[0]
    init = _perturb(s.camera.w2c, 0.05, 3.0, seed=2)
    config = dataclasses.replace(DENSE_OUTDOOR, fine_longest_edge=FINE)
    res = refine_dense(s.gaussians, s.query_features, s.camera, init, config)
    assert len(res.iterations) == 1 and res.success
    assert pose_errors(res.w2c, s.camera.w2c)[1] < pose_errors(init, s.camera.w2c)[1] / 2


# ------------------------------------------------------------------------- guards


def test_empty_render_keeps_initial_pose(field_scenes: dict[int, FieldScene]) -> None:
    s = field_scenes[0]
    away = look_at(np.array([0.0, 0.0, 50.0]), np.array([0.0, 0.0, 100.0]),
                   up=np.array([0.0, 1.0, 0.0]))  # every Gaussian is behind the camera
    res = refine_dense(s.gaussians, s.query_features, s.camera, away, CONFIG)
    assert not res.success and not res.refined
    np.testing.assert_array_equal(res.w2c, away)
    assert len(res.iterations) == 1
    it = res.iterations[0]
    assert it.w2c is None and not it.success and it.num_matches == 0
    assert "empty render" in it.reason and "empty render" in res.reason
    assert res.matches is None and res.num_inliers == 0
    assert json.loads(json.dumps(res.to_dict()))["iterations"][0]["w2c"] is None


def test_zero_iterations_return_initial_pose(field_scenes: dict[int, FieldScene]) -> None:
    s = field_scenes[0]
    init = _perturb(s.camera.w2c, 0.05, 3.0, seed=6)
    res = refine_dense(s.gaussians, s.query_features, s.camera, init,
                       dataclasses.replace(CONFIG, iterations=0))
    assert not res.refined and res.iterations == [] and res.matches is None
    np.testing.assert_array_equal(res.w2c, init)


def test_noise_query_is_not_refined(field_scenes: dict[int, FieldScene]) -> None:
    s = field_scenes[0]
    init = _perturb(s.camera.w2c, 0.05, 3.0, seed=3)
    noise = F.normalize(torch.randn(s.query_features.shape,
                                    generator=torch.Generator().manual_seed(0)), dim=0)
    res = refine_dense(s.gaussians, noise, s.camera, init, CONFIG)
    assert not res.refined and not res.success
    np.testing.assert_array_equal(res.w2c, init)
    it = res.iterations[0]
    assert it.w2c is None and "dense PnP failed" in it.reason
    assert it.num_inliers < max(CONFIG.min_inliers, CONFIG.min_inlier_ratio * it.num_matches)


def test_too_few_matches(field_scenes: dict[int, FieldScene]) -> None:
    s = field_scenes[0]
    init = _perturb(s.camera.w2c, 0.02, 1.0, seed=4)
    config = dataclasses.replace(CONFIG, min_matches=10**6)
    res = refine_dense(s.gaussians, s.query_features, s.camera, init, config)
    assert not res.refined and len(res.iterations) == 1
    assert "too few dense matches" in res.iterations[0].reason
    assert res.matches is not None and len(res.matches) == res.iterations[0].num_matches > 0
    assert res.iterations[0].timing_ms["dense_pnp"] == 0.0


def test_input_validation(field_scenes: dict[int, FieldScene]) -> None:
    s = field_scenes[0]
    with pytest.raises(ValueError, match="rescale the camera"):
        refine_dense(s.gaussians, s.query_features[:, :-8], s.camera, s.camera.w2c, CONFIG)
    with pytest.raises(ValueError, match="D=16 channels but the map's features have D=32"):
        refine_dense(s.gaussians, s.query_features[:16], s.camera, s.camera.w2c, CONFIG)
    with pytest.raises(ValueError, match=r"must be a tensor \[D, H, W\]"):
        refine_dense(s.gaussians, s.query_features[0], s.camera, s.camera.w2c, CONFIG)
    bad = s.camera.w2c.copy()
    bad[0, 0] = 2.0
    with pytest.raises(ValueError, match="not a proper rotation"):
        refine_dense(s.gaussians, s.query_features, s.camera, bad, CONFIG)


def test_config_validation_and_presets() -> None:
    # What each preset does is tested by running it: indoor's 4 iterations in
    # test_refinement_converges, outdoor's one in test_outdoor_preset_runs_one_iteration, the
    # paper's in test_paper_preset_converges, its matching in
    # test_dense_matches_identity_and_shift, the thresholds and RANSAC subsets in
    # test_refine_dense_uses_the_threshold_of_the_camera_resolution.
    presets = {"indoor": DENSE_INDOOR, "outdoor": DENSE_OUTDOOR,
               "paper-indoor": DENSE_PAPER_INDOOR, "paper-outdoor": DENSE_PAPER_OUTDOOR}
    assert DENSE_PRESETS.keys() == presets.keys()
    assert all(DENSE_PRESETS[name] is preset for name, preset in presets.items())
    with pytest.raises(ValueError, match="temperature=0"):
        DenseConfig(temperature=0)
    with pytest.raises(ValueError, match="reference_longest_edge=0"):
        DenseConfig(reference_longest_edge=0)
    with pytest.raises(ValueError, match="min_reproj_error=0"):
        DenseConfig(min_reproj_error=0)
    with pytest.raises(ValueError, match="rendered_window_margin=-1"):
        DenseConfig(rendered_window_margin=-1)
    with pytest.raises(ValueError, match="unknown render backend 'vulkan'"):
        DenseConfig(backend="vulkan")
    with pytest.raises(dataclasses.FrozenInstanceError):
        DENSE_INDOOR.iterations = 2  # type: ignore[misc]
    assert DenseConfig.from_dict(json.loads(json.dumps(CONFIG.to_dict()))) == CONFIG
    with pytest.raises(ValueError, match=r"unknown DenseConfig keys \['windw'\]"):
        DenseConfig.from_dict({"windw": 4})
    with pytest.raises(ValueError, match=r"unknown DenseConfig.ransac keys \['tresh'\]"):
        DenseConfig.from_dict({"ransac": {"tresh": 4}})
    # the sparse stage's config is as strict (it was not), nested RANSAC settings included
    from stdloc.localize.sparse import SparseConfig

    sparse = SparseConfig(keypoints="extractor", refine_radius=1)
    assert SparseConfig.from_dict(json.loads(json.dumps(sparse.to_dict()))) == sparse
    with pytest.raises(ValueError, match=r"unknown SparseConfig keys \['match'\]"):
        SparseConfig.from_dict({"match": "mnn"})
    with pytest.raises(ValueError, match=r"unknown SparseConfig.ransac keys \['iters'\]"):
        SparseConfig.from_dict({"ransac": {"iters": 5}})
    cam = Camera.from_params(500, 500, 320, 240, 1280, 960)
    fine = DENSE_INDOOR.fine_camera(cam)
    assert (fine.width, fine.height) == (640, 480) and fine.fx == 250


def test_reprojection_threshold_scales_with_resolution() -> None:
    cfg = DenseConfig()  # 4 px at 640
    assert cfg.reprojection_threshold() == 4.0  # fine_longest_edge 640
    assert cfg.reprojection_threshold(1280) == 8.0 and cfg.reprojection_threshold(320) == 2.0
    assert cfg.reprojection_threshold(160) == 1.0 and cfg.reprojection_threshold(80) == 1.0
    assert DenseConfig(fine_longest_edge=320).reprojection_threshold() == 2.0
    floor = DenseConfig(min_reproj_error=0.25)
    assert floor.reprojection_threshold(80) == 0.5 and floor.reprojection_threshold(32) == 0.25
    paper = dataclasses.replace(DENSE_PAPER_INDOOR, fine_longest_edge=160)
    assert paper.reprojection_threshold() == paper.reprojection_threshold(160) == 8.0
    custom = DenseConfig(reference_longest_edge=1024,
                         ransac=dataclasses.replace(DENSE_RANSAC, max_reproj_error=12.0))
    assert custom.reprojection_threshold(512) == 6.0
    assert DenseConfig.from_dict(json.loads(json.dumps(custom.to_dict()))) == custom


def test_refine_dense_uses_the_threshold_of_the_camera_resolution(
        field_scenes: dict[int, FieldScene], monkeypatch: pytest.MonkeyPatch) -> None:
    s = field_scenes[0]
    seen = []
    real = dense_module.estimate_absolute_pose

    def spy(points2d, points3d, camera, config):
        seen.append((config.max_reproj_error, config.max_sample_points))
        return real(points2d, points3d, camera, config)

    monkeypatch.setattr(dense_module, "estimate_absolute_pose", spy)
    init = _perturb(s.camera.w2c, 0.02, 1.0, seed=8)
    # the camera (160 px), not config.fine_longest_edge (640), decides: 4 px * 160 / 640
    one = dataclasses.replace(DENSE_OUTDOOR, min_reproj_error=0.5)
    assert refine_dense(s.gaussians, s.query_features, s.camera, init, one).refined
    paper = dataclasses.replace(DENSE_PAPER_OUTDOOR, ransac=dataclasses.replace(
        DENSE_RANSAC, max_reproj_error=3.0))
    assert refine_dense(s.gaussians, s.query_features, s.camera, init, paper).refined
    # stdloc's RANSAC runs on a subset of 2,000 matches, the paper's on every match
    assert seen == [(1.0, 2000), (3.0, None)]


def test_a_move_without_evidence_ends_the_refinement(
        field_scenes: dict[int, FieldScene], monkeypatch: pytest.MonkeyPatch) -> None:
    """A PnP pose that moves the matches beyond the threshold but explains no more of them
    than the start pose is no refinement (the start pose is kept, with the reason)."""
    s = field_scenes[0]
    real = dense_module.estimate_absolute_pose

    def wander(points2d, points3d, camera, config):  # a real PnP, then a pose 6 cm away
        est = real(points2d, points3d, camera, config)
        far = _perturb(est.w2c, 0.06, 0.0, seed=1)
        return dataclasses.replace(est, w2c=far, num_inliers=len(points2d) // 2)

    init = s.camera.w2c.copy()  # the true pose explains almost every match
    honest = refine_dense(s.gaussians, s.query_features, s.camera, init, CONFIG)
    assert honest.refined
    # measured: the true pose explains 0.97 of the matches, the PnP pose moves them 0.05 px
    it = honest.iterations[0]
    assert it.start_support >= 0.8 * it.num_matches and it.num_inliers >= 0.8 * it.num_matches
    monkeypatch.setattr(dense_module, "estimate_absolute_pose", wander)
    res = refine_dense(s.gaussians, s.query_features, s.camera, init, CONFIG)
    assert not res.refined and not res.success
    np.testing.assert_array_equal(res.w2c, init)
    assert "no evidence for the move" in res.reason and res.iterations[0].start_support > 3


def test_move_evidence_counts_the_start_pose_support() -> None:
    K = np.array([[100.0, 0, 80], [0, 100.0, 60], [0, 0, 1]])
    w2c = np.eye(4)
    rng = np.random.default_rng(0)
    xyz = np.c_[rng.uniform(-1, 1, (200, 2)), rng.uniform(2, 4, 200)]  # [200, 3]
    rendered, _ = project_points(xyz, K, w2c)
    query = rendered + np.where(np.arange(200)[:, None] < 150, 0.3, 9.0)  # 150 fit the start
    support, shift = move_evidence(query, rendered, xyz, K, w2c, 1.0)
    assert support == 150 and shift == pytest.approx(0.0, abs=1e-9)
    moved = w2c.copy()
    moved[0, 3] = 0.2  # about 5-10 px to the right at these depths
    support, shift = move_evidence(query, rendered, xyz, K, moved, 1.0)
    assert support == 150 and 4.0 < shift < 11.0


# ------------------------------------------------------------------------- building blocks


def _smooth_map(dim: int, height: int, width: int, seed: int) -> torch.Tensor:
    """A smooth, L2-normalised random feature map (bicubically upsampled noise). # [D, H, W]"""
    g = torch.Generator().manual_seed(seed)
    low = torch.randn(1, dim, height // 4 + 2, width // 4 + 2, generator=g)
    up = F.interpolate(low, size=(height + 8, width + 8), mode="bicubic", align_corners=False)
    return F.normalize(up[0, :, 4:4 + height, 4:4 + width], dim=0)


def test_dense_matches_identity_and_shift() -> None:
    fmap = _smooth_map(16, 64, 96, seed=0)
    valid = torch.ones(64, 96, dtype=torch.bool)
    equal = dataclasses.replace(DENSE_INDOOR, rendered_window_margin=0)
    q, r = dense_matches(fmap, fmap, valid, equal)
    assert len(q) > 0.9 * 64 * 96 and (q == r).all()
    # a rendered-side margin lets a window's border pixels pick a neighbour just outside
    q, r = dense_matches(fmap, fmap, valid, DENSE_INDOOR)
    assert len(q) > 0.9 * 64 * 96 and (q == r).all(1).float().mean() > 0.999
    assert (q - r).abs().max() <= 1
    # rendered content moved by (+3, +2) px: matches must be offset by the same amount
    shifted = torch.roll(fmap, shifts=(2, 3), dims=(1, 2))
    q, r = dense_matches(fmap, shifted, valid, DENSE_INDOOR)
    correct = ((r - q) == torch.tensor([3, 2])).all(1)
    assert len(q) > 0.75 * 64 * 96 and correct.float().mean() > 0.95
    # plain bilinear point sampling at the coarse level is far less robust to the shift
    point = dataclasses.replace(DENSE_INDOOR, coarse_antialias=False)
    q2, r2 = dense_matches(fmap, shifted, valid, point)
    correct2 = ((r2 - q2) == torch.tensor([3, 2])).all(1)
    assert correct2.sum() < 0.6 * correct.sum()
    # the paper's preset: point sampling and equal windows (no margin), worse than either
    q_p, r_p = dense_matches(fmap, shifted, valid, DENSE_PAPER_INDOOR)
    correct_p = ((r_p - q_p) == torch.tensor([3, 2])).all(1)
    assert correct_p.sum() < 0.6 * correct2.sum()  # measured 509 vs 1,084 (default 4,812)
    # with equal 8x8 windows only the overlap can match correctly; DENSE_INDOOR's
    # rendered-side margin (half a cell) holds the counterpart of every query pixel of the window
    q3, r3 = dense_matches(fmap, shifted, valid, equal)
    correct3 = ((r3 - q3) == torch.tensor([3, 2])).all(1)
    assert len(q3) < 0.55 * 64 * 96 and correct.sum() > 1.5 * correct3.sum()
    assert correct.float().mean() > correct3.float().mean()
    assert len(torch.unique(q[:, 1] * 96 + q[:, 0])) == len(q)  # each query pixel once
    # invalid rendered pixels are never matched
    valid[:, :48] = False
    q, r = dense_matches(fmap, fmap, valid, DENSE_INDOOR)
    assert len(r) > 0 and (r[:, 0] >= 48).all()
    with pytest.raises(ValueError, match="smaller than one coarse cell"):
        dense_matches(fmap[:, :4], fmap[:, :4], valid[:4], DENSE_INDOOR)


def test_subpixel_offsets_recover_fractional_shift() -> None:
    fmap = _smooth_map(16, 40, 40, seed=1)
    xy = torch.stack(torch.meshgrid(torch.arange(5, 35), torch.arange(5, 35), indexing="xy"),
                     -1).reshape(-1, 2)
    true = torch.tensor([0.3, -0.2])
    # descriptors sampled bilinearly at pixel centre + true offset
    centres = xy.float() + 0.5 + true
    grid = (centres / torch.tensor([40.0, 40.0])) * 2 - 1
    desc = F.grid_sample(fmap[None], grid[None, None], align_corners=False)[0, :, 0].T
    off = subpixel_offsets(fmap, F.normalize(desc, dim=-1), xy)
    assert off.shape == xy.shape and off.dtype == torch.float64
    # per-match estimates are noisy (the field is not quadratic), their mean is not biased much
    assert (off.mean(0).float() - true).abs().max() < 0.05
    assert (torch.sign(off.float()) == torch.sign(true)).float().mean() > 0.9
    assert off.abs().max() <= 0.5


def test_valid_depth_mask() -> None:
    depth = torch.full((6, 8), 2.0)
    depth[:, 4:] = 4.0  # a silhouette between columns 3 and 4
    depth[0, 0] = 0.0
    alpha = torch.ones(6, 8)
    alpha[5, 6] = 0.3
    valid = valid_depth_mask(depth, alpha, max_depth_jump=0.05)
    assert not valid[:, 3:5].any()  # both sides of the step
    assert not valid[0, 0] and not valid[5, 6]  # depth 0, alpha < 0.5
    # all the rest (neighbours of invalid pixels included) is valid
    expected = torch.ones(6, 8, dtype=torch.bool)
    expected[:, 3:5] = False
    expected[0, 0] = expected[5, 6] = False
    assert (valid == expected).all()
    no_jump = valid_depth_mask(depth, alpha, max_depth_jump=None)
    assert no_jump[:, 3:5].all() and not no_jump[0, 0] and not no_jump[5, 6]


@pytest.mark.parametrize("factor", [1, 2, 3, 8])
def test_triangle_downsample_equals_antialiased_interpolation(factor: int) -> None:
    g = torch.Generator().manual_seed(factor)
    x = torch.randn(2, 5, 6 * factor, 7 * factor, generator=g)
    ref = F.interpolate(x, size=(6, 7), mode="bilinear", align_corners=False, antialias=True)
    assert torch.allclose(triangle_downsample(x, factor), ref, atol=1e-6)
    # a channels-last [D, H, W] view batched as the dense stage passes it
    hwd = torch.randn(6 * factor, 7 * factor, 16, generator=g)
    view = as_batch(hwd.permute(2, 0, 1))
    ref = F.interpolate(view.contiguous(), size=(6, 7), mode="bilinear", align_corners=False,
                        antialias=True)
    assert torch.allclose(triangle_downsample(view, factor), ref, atol=1e-6)
    if factor > 1:
        with pytest.raises(ValueError, match="multiples of the factor"):
            triangle_downsample(x[..., :-1], factor)


def test_tensor_helpers_as_batch_and_normalize_channels() -> None:
    from stdloc.tensor_ops import normalize_channels

    hwd = torch.randn(12, 16, 8, generator=torch.Generator().manual_seed(0))
    x = hwd.permute(2, 0, 1)  # a channels-last [D, H, W] view
    b = as_batch(x)
    assert torch.equal(b, x[None]) and b.stride()[0] == x.numel()
    assert b.is_contiguous(memory_format=torch.channels_last)
    for t, dim in ((x, 0), (b, 1), (hwd, -1)):
        assert torch.allclose(normalize_channels(t, dim), F.normalize(t, dim=dim), atol=1e-7)
    assert torch.equal(normalize_channels(torch.zeros(3, 4), 1), torch.zeros(3, 4))
