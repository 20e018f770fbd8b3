"""Landmarks (records, visibility, scores, sampling), the scene detector and the sparse stage."""

from __future__ import annotations

import dataclasses
import io
import math
import re
import weakref
from collections.abc import Sequence

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from stdloc.cameras import Camera
from stdloc.detector import (
    DetectorConfig,
    DetectorFormatError,
    Keypoints,
    SceneDetector,
    load_detector,
    nms_topk,
    sample_descriptors,
    save_detector,
)
from stdloc.gaussians import FeatureGaussians
from stdloc.geometry import look_at, pose_errors, project_points
from stdloc.landmarks import LandmarkFormatError, Landmarks, load_landmarks, save_landmarks
from stdloc.localize.sparse import SparseConfig, localize_sparse, match_landmarks, refine_keypoints
from stdloc.mapping.sample_landmarks import (
    LandmarkConfig,
    build_landmarks,
    farthest_point_sampling,
    matching_scores,
    sample_landmarks,
    visible_points,
)
from stdloc.mapping.train_detector import (
    DetectorTargets,
    DetectorTrainConfig,
    balanced_bce,
    detector_targets,
    train_detector,
)
from stdloc.render import render

# -- helpers ------------------------------------------------------------------------------------


def make_gaussians(means, sigma, opacity, features) -> FeatureGaussians:
    """Isotropic Gaussians with identity rotations and zero colour."""
    means = torch.as_tensor(np.asarray(means), dtype=torch.float32)
    features = torch.as_tensor(np.asarray(features), dtype=torch.float32)
    n = len(means)
    sigma = torch.as_tensor(sigma, dtype=torch.float32).expand(n)
    opacity = torch.as_tensor(opacity, dtype=torch.float32).expand(n)
    quats = torch.zeros(n, 4)
    quats[:, 0] = 1.0
    return FeatureGaussians(means=means, quats=quats,
                            log_scales=torch.log(sigma)[:, None].repeat(1, 3).contiguous(),
                            opacity_logits=torch.logit(opacity).contiguous(),
                            sh=torch.zeros(n, 1, 3), features=features)


def unit(rng: np.random.Generator, *shape: int) -> np.ndarray:
    x = rng.standard_normal(shape)
    return (x / np.linalg.norm(x, axis=-1, keepdims=True)).astype(np.float32)


W, H, FOCAL = 48, 36, 40.0


def cam(w2c=None) -> Camera:
    return Camera.from_params(FOCAL, FOCAL, W / 2, H / 2, W, H, w2c)


def translated(x: float) -> np.ndarray:
    """w2c of a camera with identity rotation centred at (x, 0, 0)."""
    w2c = np.eye(4)
    w2c[0, 3] = -x
    return w2c


# -- nms_topk ------------------------------------------------------------------------------------


def test_nms_finds_known_peaks_with_pixel_centre_coordinates():
    heat = torch.zeros(10, 12)
    heat[2, 3] = 0.9
    heat[7, 8] = 0.7
    kp = nms_topk(heat, radius=2, max_keypoints=10, threshold=0.0, stride=4)
    assert isinstance(kp, Keypoints) and len(kp) == 2
    assert kp.ij.tolist() == [[2, 3], [7, 8]]
    assert kp.ij.dtype == torch.int64
    # xy = (column + 0.5, row + 0.5) * stride
    assert kp.xy.tolist() == [[14.0, 10.0], [34.0, 30.0]]
    assert torch.allclose(kp.scores, torch.tensor([0.9, 0.7]))


def test_nms_radius_suppresses_close_peaks_only():
    heat = torch.zeros(11, 11)
    heat[5, 2] = 0.9
    heat[5, 5] = 0.8  # 3 px to the right
    kp4 = nms_topk(heat, radius=4)
    assert kp4.ij.tolist() == [[5, 2]]
    kp1 = nms_topk(heat, radius=1)
    assert kp1.ij.tolist() == [[5, 2], [5, 5]]
    # radius 0: no suppression at all, even of direct neighbours
    heat[5, 3] = 0.85
    assert nms_topk(heat, radius=0).ij.tolist() == [[5, 2], [5, 3], [5, 5]]
    assert nms_topk(heat, radius=1).ij.tolist() == [[5, 2], [5, 5]]


def test_nms_threshold_is_strict():
    heat = torch.zeros(8, 8)
    heat[1, 1], heat[6, 6], heat[1, 6] = 0.9, 0.3, 0.5
    kp = nms_topk(heat, radius=1, threshold=0.5)
    assert kp.ij.tolist() == [[1, 1]]  # 0.5 is not strictly above the threshold
    assert len(nms_topk(heat, radius=1, threshold=0.95)) == 0
    assert nms_topk(torch.zeros(4, 4), radius=1).xy.shape == (0, 2)


def test_nms_max_keypoints_keeps_the_best_in_descending_order_deterministically():
    g = torch.Generator().manual_seed(0)
    heat = torch.rand(20, 30, generator=g)
    kp = nms_topk(heat, radius=0, max_keypoints=7)
    top = torch.topk(heat.flatten(), 7)
    assert torch.equal(kp.scores, top.values)
    expected_ij = torch.stack([top.indices // 30, top.indices % 30], dim=1)
    assert torch.equal(kp.ij, expected_ij)
    assert torch.all(kp.scores[:-1] >= kp.scores[1:])
    again = nms_topk(heat.clone(), radius=0, max_keypoints=7)
    assert torch.equal(again.ij, kp.ij) and torch.equal(again.xy, kp.xy)
    # ties: equal scores keep raster order
    flat = torch.zeros(3, 3)
    flat[0, 2] = flat[2, 0] = flat[1, 1] = 0.5
    assert nms_topk(flat, radius=0, max_keypoints=2).ij.tolist() == [[0, 2], [1, 1]]


def test_nms_every_keypoint_is_a_window_maximum():
    g = torch.Generator().manual_seed(1)
    heat = torch.rand(25, 25, generator=g)
    r = 2
    kp = nms_topk(heat, radius=r, max_keypoints=10_000)
    for i, j in kp.ij.tolist():
        window = heat[max(0, i - r):i + r + 1, max(0, j - r):j + r + 1]
        assert heat[i, j] == window.max()
    # and every window maximum is a keypoint (completeness, brute force)
    brute = {(i, j) for i in range(25) for j in range(25)
             if heat[i, j] == heat[max(0, i - r):i + r + 1, max(0, j - r):j + r + 1].max()}
    assert {tuple(x) for x in kp.ij.tolist()} == brute


def test_nms_rejects_non_2d_heatmaps():
    with pytest.raises(ValueError, match=re.escape("nms_topk expects a [h, w] heatmap, got "
                                                   "(1, 4, 4)")):
        nms_topk(torch.zeros(1, 4, 4))


def test_sample_descriptors_picks_and_normalises():
    d = torch.zeros(3, 4, 5)
    d[:, 1, 2] = torch.tensor([3.0, 0.0, 4.0])
    d[:, 3, 0] = torch.tensor([0.0, -2.0, 0.0])
    out = sample_descriptors(d, torch.tensor([[1, 2], [3, 0]]))
    assert torch.allclose(out, torch.tensor([[0.6, 0.0, 0.8], [0.0, -1.0, 0.0]]))


# -- SceneDetector -------------------------------------------------------------------------------


SMALL = DetectorConfig(in_dim=8, hidden=(12, 10, 6), nms_radius=1, max_keypoints=5)


def test_scene_detector_architecture_and_forward_known_answer():
    torch.manual_seed(0)
    det = SceneDetector(SMALL)
    layers = list(det.net)
    kinds = [type(m).__name__ for m in layers]
    assert kinds == ["Conv2d", "SiLU", "Conv2d", "SiLU", "Conv2d", "SiLU", "Conv2d"]
    convs = [m for m in layers if isinstance(m, torch.nn.Conv2d)]
    assert [(c.in_channels, c.out_channels) for c in convs] == [(8, 12), (12, 10), (10, 6),
                                                                 (6, 1)]
    assert all(c.kernel_size == (3, 3) and c.padding == (1, 1) for c in convs)
    x = F.normalize(torch.randn(2, 8, 9, 11), dim=1)
    y = x
    for i, c in enumerate(convs):
        y = F.conv2d(y, c.weight, c.bias, padding=1)
        if i < 3:
            y = F.silu(y)
    with torch.no_grad():
        logits = det(x)
        heat = det.heatmap(x)
    assert logits.shape == heat.shape == (2, 1, 9, 11)
    assert torch.allclose(logits, y, atol=1e-6)
    assert torch.allclose(heat, torch.sigmoid(y), atol=1e-6)
    assert heat.min() > 0 and heat.max() < 1


def test_scene_detector_rejects_wrong_inputs():
    det = SceneDetector(SMALL)
    with pytest.raises(ValueError, match=re.escape("SceneDetector expects [B, 8, h, w] "
                                                   "descriptors, got (8, 9, 11)")):
        det(torch.zeros(8, 9, 11))
    with pytest.raises(ValueError, match=re.escape("got (1, 7, 9, 11)")):
        det.heatmap(torch.zeros(1, 7, 9, 11))


def test_scene_detector_detect_uses_config_settings():
    torch.manual_seed(1)
    det = SceneDetector(SMALL)
    x = F.normalize(torch.randn(8, 16, 20), dim=0)
    kp = det.detect(x, stride=8)
    assert isinstance(kp, Keypoints) and len(kp) == 5
    with torch.no_grad():
        ref = nms_topk(det.heatmap(x[None])[0, 0], 1, 5, 0.0, 8)
    assert torch.equal(kp.ij, ref.ij) and torch.equal(kp.xy, ref.xy)
    assert torch.equal(kp.xy, (kp.ij.flip(1).float() + 0.5) * 8)


def test_detector_config_validation_and_dict_round_trip():
    cfg = DetectorConfig(in_dim=16, hidden=[8, 8, 4], nms_radius=2, max_keypoints=9,
                         score_threshold=0.1)
    assert cfg.hidden == (8, 8, 4)
    assert DetectorConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ValueError, match="three hidden widths"):
        DetectorConfig(hidden=(8, 8))
    with pytest.raises(ValueError, match="nms_radius >= 0 and max_keypoints > 0"):
        DetectorConfig(max_keypoints=0)
    with pytest.raises(ValueError, match=re.escape("unknown DetectorConfig keys ['bogus']")):
        DetectorConfig.from_dict({"bogus": 1})


# -- detector.pt ---------------------------------------------------------------------------------


def test_detector_save_load_round_trip(tmp_path):
    torch.manual_seed(2)
    det = SceneDetector(SMALL)
    path = save_detector(det, tmp_path / "detector.pt", extra={"steps": 3})
    payload = torch.load(path, weights_only=True)
    assert payload["format"] == "stdloc-detector" and payload["version"] == 1
    assert payload["config"] == SMALL.to_dict()
    assert payload["extra"] == {"steps": 3}
    loaded = load_detector(path)
    assert loaded.config == SMALL and not loaded.training
    x = F.normalize(torch.randn(1, 8, 7, 9), dim=1)
    with torch.no_grad():
        assert torch.equal(loaded.heatmap(x), det.heatmap(x))
    for k, v in det.state_dict().items():
        assert torch.equal(loaded.state_dict()[k], v)


def _payload(det: SceneDetector) -> dict:
    return {"format": "stdloc-detector", "version": 1, "config": det.config.to_dict(),
            "state_dict": dict(det.state_dict()), "extra": {}}


def test_detector_load_errors(tmp_path):
    det = SceneDetector(SMALL)
    missing = tmp_path / "nope.pt"
    with pytest.raises(DetectorFormatError, match=re.escape(f"{missing}: not found")):
        load_detector(missing)

    corrupt = tmp_path / "corrupt.pt"
    corrupt.write_bytes(b"not a torch file")
    with pytest.raises(DetectorFormatError,
                       match=re.escape(f"{corrupt}: not a readable detector file")):
        load_detector(corrupt)

    def write(name: str, **changes) -> str:
        p = tmp_path / name
        torch.save({**_payload(det), **changes}, p)
        return str(p)

    p = write("fmt.pt", format="something-else")
    with pytest.raises(DetectorFormatError, match=re.escape(
            f"{p}: field 'format': expected 'stdloc-detector', got 'something-else'")):
        load_detector(p)
    p = write("ver.pt", version=2)
    with pytest.raises(DetectorFormatError,
                       match=re.escape(f"{p}: field 'version': expected 1, got 2")):
        load_detector(p)
    p = write("cfg.pt", config={**SMALL.to_dict(), "extra_key": 1})
    with pytest.raises(DetectorFormatError, match=re.escape(f"{p}: field 'config':")):
        load_detector(p)
    state = dict(det.state_dict())
    del state["net.6.bias"]
    p = write("keys.pt", state_dict=state)
    with pytest.raises(DetectorFormatError,
                       match=re.escape(f"{p}: field 'state_dict': expected keys")):
        load_detector(p)
    # the config says the third conv has 4 outputs, the weights have 6
    p = write("shape.pt", config={**SMALL.to_dict(), "hidden": [12, 10, 4]})
    with pytest.raises(DetectorFormatError, match=re.escape(
            f"{p}: state_dict['net.4.weight'] has shape (6, 10, 3, 3)")) as info:
        load_detector(p)
    assert "needs (4, 10, 3, 3)" in str(info.value)
    assert issubclass(DetectorFormatError, ValueError)


def test_detector_load_non_tensor_state_entry_is_a_format_error(tmp_path):
    det = SceneDetector(SMALL)
    state = dict(det.state_dict())
    state["net.0.bias"] = [0.0] * 12
    p = tmp_path / "list.pt"
    torch.save({**_payload(det), "state_dict": state}, p)
    with pytest.raises(DetectorFormatError, match=re.escape(f"{p}: state_dict['net.0.bias']")):
        load_detector(p)


# -- landmarks.npz -------------------------------------------------------------------------------


def _landmarks(n: int = 5, d: int = 8) -> Landmarks:
    rng = np.random.default_rng(0)
    return Landmarks(indices=np.array([3, 7, 11, 20, 42][:n], dtype=np.int64),
                     positions=rng.standard_normal((n, 3)).astype(np.float32),
                     features=unit(rng, n, d), scores=rng.random(n).astype(np.float32),
                     config={"k": 32, "anchor_sampling": "random", "seed": 0})


def test_landmarks_save_load_round_trip(tmp_path):
    lm = _landmarks()
    path = save_landmarks(lm, tmp_path / "landmarks.npz")
    back = load_landmarks(path, feature_dim=8)
    for name, dtype in [("indices", np.int64), ("positions", np.float32),
                        ("features", np.float32), ("scores", np.float32)]:
        arr = getattr(back, name)
        assert arr.dtype == dtype
        np.testing.assert_array_equal(arr, getattr(lm, name))
    assert dict(back.config) == dict(lm.config)
    assert len(back) == 5 and back.feature_dim == 8
    t = back.features_tensor()
    assert t.dtype == torch.float32 and torch.equal(t, torch.from_numpy(lm.features))


def _write_npz(path, **arrays) -> None:
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    path.write_bytes(buf.getvalue())


def test_landmarks_load_errors(tmp_path):
    lm = _landmarks()
    good = save_landmarks(lm, tmp_path / "good.npz")
    with np.load(good) as z:
        data = {k: z[k] for k in z.files}

    missing = tmp_path / "none.npz"
    with pytest.raises(LandmarkFormatError, match=re.escape(f"{missing}: not found")):
        load_landmarks(missing)

    p = tmp_path / "nokey.npz"
    _write_npz(p, **{k: v for k, v in data.items() if k != "scores"})
    with pytest.raises(LandmarkFormatError, match=re.escape(f"{p}: missing key 'scores'")):
        load_landmarks(p)

    p = tmp_path / "version.npz"
    _write_npz(p, **{**data, "version": np.array(2)})
    with pytest.raises(LandmarkFormatError,
                       match=re.escape(f"{p}: key 'version': expected 1, got 2")):
        load_landmarks(p)

    p = tmp_path / "format.npz"
    _write_npz(p, **{**data, "format": np.array("other")})
    with pytest.raises(LandmarkFormatError, match=re.escape(
            f"{p}: key 'format': expected 'stdloc-landmarks', got 'other'")):
        load_landmarks(p)

    with pytest.raises(LandmarkFormatError, match=re.escape(
            f"{good}: key 'features': expected shape (L, 16) (the map's feature dimension), "
            "got (5, 8)")):
        load_landmarks(good, feature_dim=16)

    p = tmp_path / "shape.npz"
    _write_npz(p, **{**data, "positions": data["positions"][:, :2]})
    with pytest.raises(LandmarkFormatError, match=re.escape(
            f"{p}: Landmarks.positions: expected shape (5, 3), got (5, 2)")):
        load_landmarks(p)

    p = tmp_path / "garbage.npz"
    p.write_bytes(b"garbage")
    with pytest.raises(LandmarkFormatError, match=re.escape(f"{p}: not a readable .npz file")):
        load_landmarks(p)


@pytest.mark.parametrize("version", [np.array("one"), np.array([1, 1])], ids=["str", "array"])
def test_landmarks_load_malformed_version_is_a_format_error(tmp_path, version):
    good = save_landmarks(_landmarks(), tmp_path / "good.npz")
    with np.load(good) as z:
        data = {k: z[k] for k in z.files}
    p = tmp_path / "bad_version.npz"
    _write_npz(p, **{**data, "version": version})
    with pytest.raises(LandmarkFormatError, match=re.escape(f"{p}: key 'version'")):
        load_landmarks(p)


def test_landmarks_shape_validation():
    lm = _landmarks()
    with pytest.raises(ValueError, match=re.escape(
            "Landmarks.positions: expected shape (5, 3), got (5, 2)")):
        dataclasses.replace(lm, positions=lm.positions[:, :2])
    with pytest.raises(ValueError, match=re.escape(
            "Landmarks.scores: expected shape (5,), got (4,)")):
        dataclasses.replace(lm, scores=lm.scores[:4])
    with pytest.raises(ValueError, match=re.escape(
            "Landmarks.features: expected shape (5, D), got (5,)")):
        dataclasses.replace(lm, features=lm.features[:, 0])
    with pytest.raises(ValueError, match=re.escape(
            "Landmarks.features: expected shape (5, D), got (4, 8)")):
        dataclasses.replace(lm, features=lm.features[:4])


# -- visible_points ------------------------------------------------------------------------------


def test_visible_points_against_a_hand_made_depth_plane():
    camera = cam()
    depth = torch.full((H, W), 2.0)
    alpha = torch.ones(H, W)
    pts = torch.tensor([
        [0.0, 0.0, 1.5],     # 0 in front of the plane: visible
        [0.0, 0.0, 3.0],     # 1 behind it: occluded
        [0.1, 0.1, 2.05],    # 2 within the 3 % tolerance: visible
        [0.1, 0.1, 2.1],     # 3 beyond it: occluded
        [2.0, 0.0, 2.0],     # 4 u = 82 > W: outside the image
        [0.1, 0.1, -1.0],    # 5 behind the camera (would project to (20, 14))
        [-0.6, -0.3, 1.5],   # 6 in front, but on the low-alpha pixel
        [0.0, 0.0, 0.0],     # 7 at the camera centre
    ])
    u6, v6 = int(FOCAL * -0.6 / 1.5 + W / 2), int(FOCAL * -0.3 / 1.5 + H / 2)
    alpha[v6, u6] = 0.2
    visible, uv = visible_points(pts, camera, depth, alpha)
    assert visible.tolist() == [True, False, True, False, False, False, False, False]
    assert torch.allclose(uv[0], torch.tensor([24.0, 18.0]))
    assert torch.allclose(uv[6], torch.tensor([8.0, 10.0]))
    ref_uv, _ = project_points(pts, torch.as_tensor(camera.K, dtype=torch.float32),
                               torch.as_tensor(camera.w2c, dtype=torch.float32))
    assert torch.allclose(uv[:5], ref_uv[:5])
    # tolerance and alpha threshold are honoured
    vis_tight, _ = visible_points(pts, camera, depth, alpha, depth_tolerance=0.0)
    assert not vis_tight[2]
    vis_alpha, _ = visible_points(pts, camera, depth, alpha, alpha_threshold=0.1)
    assert vis_alpha[6]
    # a pixel the map does not cover (depth 0, alpha 0) sees nothing
    vis_empty, _ = visible_points(pts, camera, torch.zeros(H, W), torch.zeros(H, W))
    assert not vis_empty.any()


def test_visible_points_image_border():
    camera = cam()
    z = 2.0
    # u = W - 1e-3 is inside, u = W exactly is outside; same for v and 0
    pts = torch.tensor([[(W - 1e-3 - W / 2) * z / FOCAL, 0.0, z],
                        [(W - W / 2) * z / FOCAL, 0.0, z],
                        [(0 - W / 2) * z / FOCAL, 0.0, z],
                        [0.0, (H - H / 2) * z / FOCAL, z]], dtype=torch.float64)
    visible, _ = visible_points(pts, camera, torch.full((H, W), 2.0, dtype=torch.float64),
                                torch.ones(H, W, dtype=torch.float64))
    assert visible.tolist() == [True, False, True, False]


# -- matching_scores -----------------------------------------------------------------------------


def isolated_grid(seed: int = 0):
    """5 x 3 isolated opaque Gaussians at z = 3, 8 px apart, random features (D = 8)."""
    rng = np.random.default_rng(seed)
    xs, ys = np.array([-1.2, -0.6, 0.0, 0.6, 1.2]), np.array([-0.6, 0.0, 0.6])
    means = np.array([[x + 0.013, y - 0.021, 3.0] for y in ys for x in xs])
    return make_gaussians(means, 0.06, 0.99, unit(rng, len(means), 8))


def test_matching_scores_self_consistent_views():
    g = isolated_grid()
    # view 2 is centred at x = 0.9: the column x = -1.2 projects to u ~ -4, outside it
    cams = [cam(), cam(translated(0.9))]
    targets = [render(g, c, normalize_features=True).features for c in cams]
    cfg = LandmarkConfig()
    scores, counts, observed = matching_scores(g, cams, targets, 1, cfg)
    assert counts.dtype == torch.int64
    left = np.isclose(g.means[:, 0].numpy(), -1.2 + 0.013)
    expected_counts = np.where(left, 1, 2)
    np.testing.assert_array_equal(counts.numpy(), expected_counts)
    assert torch.isfinite(scores).all()
    assert scores.min() > 0.9, scores
    feats = F.normalize(g.features, dim=1)
    assert ((observed * feats).sum(1) > 0.9).all()
    assert torch.allclose(observed.norm(dim=1), torch.ones(len(g)), atol=1e-5)
    # a random unrelated target gives low scores; min_views = 2 leaves the left column unscored
    rng = np.random.default_rng(5)
    noise = [torch.from_numpy(unit(rng, H, W, 8)) for _ in cams]
    s_noise, c_noise, _ = matching_scores(g, cams, noise, 1, LandmarkConfig(min_views=2))
    assert torch.equal(c_noise, counts)
    assert torch.isnan(s_noise[torch.from_numpy(left)]).all()
    assert s_noise[torch.from_numpy(~left)].abs().max() < 0.9


class _CountingTargets(Sequence):
    """Feature maps made when indexed; records how many are alive at once."""

    def __init__(self, maps: list[torch.Tensor]) -> None:
        self.maps, self.alive, self.peak = maps, 0, 0

    def __len__(self) -> int:
        return len(self.maps)

    def __getitem__(self, i: int) -> torch.Tensor:
        t = self.maps[i].clone()
        self.alive += 1
        self.peak = max(self.peak, self.alive)
        weakref.finalize(t, self._release)
        return t

    def _release(self) -> None:
        self.alive -= 1


def test_matching_scores_hold_one_target_at_a_time():
    """Scoring streams the targets (a FeatureTargets reads each from disk): never all of
    them in memory at once, whatever the number of views."""
    g = isolated_grid()
    cams = [cam(), cam(translated(0.9))] * 4
    maps = [render(g, c, normalize_features=True).features for c in cams]
    counting = _CountingTargets(maps)
    scores, counts, _ = matching_scores(g, cams, counting, 1, LandmarkConfig())
    ref_scores, ref_counts, _ = matching_scores(g, cams, maps, 1, LandmarkConfig())
    assert torch.equal(counts, ref_counts) and torch.equal(scores, ref_scores)
    assert counting.peak <= 2, counting.peak


def wall_scene(seed: int = 0):
    """An opaque wall (z = 2, |x|, |y| <= 0.5, one feature), 9 Gaussians hidden behind it
    (z = 4) and 2 visible ones beside it (z = 4, x = +-1.75)."""
    rng = np.random.default_rng(seed)
    lin = np.linspace(-0.5, 0.5, 21)
    wall = np.array([[x, y, 2.0] for y in lin for x in lin])
    hidden = np.array([[x, y, 4.0] for y in (-0.4, 0.0, 0.4) for x in (-0.6, 0.0, 0.6)])
    beside = np.array([[1.75, 0.15, 4.0], [-1.75, -0.15, 4.0]])
    wall_feat = np.repeat(unit(rng, 1, 8), len(wall), axis=0)
    feats = np.concatenate([wall_feat, unit(rng, len(hidden) + len(beside), 8)])
    sigma = np.concatenate([np.full(len(wall), 0.04), np.full(len(hidden) + 2, 0.06)])
    g = make_gaussians(np.concatenate([wall, hidden, beside]), torch.from_numpy(sigma).float(),
                       0.99, feats)
    nw, nh = len(wall), len(hidden)
    return g, np.arange(nw), np.arange(nw, nw + nh), np.arange(nw + nh, nw + nh + 2)


def test_matching_scores_occluded_gaussians_get_no_score(device: torch.device):
    g, wall, hidden, beside = wall_scene()
    g = g.to(device)
    camera = cam()
    target = render(g, camera).features
    assert target.device.type == device.type
    scores, counts, observed = matching_scores(g, [camera], [target], 1, LandmarkConfig())
    assert counts[hidden].tolist() == [0] * len(hidden)
    assert torch.isnan(scores[hidden]).all()
    assert torch.equal(observed[hidden], torch.zeros(len(hidden), 8))
    assert counts[beside].tolist() == [1, 1]
    assert scores[beside].min() > 0.9
    means = g.means.cpu()
    inner = [i for i in wall if abs(means[i, 0]) < 0.4 and abs(means[i, 1]) < 0.4]
    assert counts[inner].min() == 1 and scores[inner].min() > 0.9


def test_matching_scores_sample_the_feature_pixel_at_stride():
    """Stride 4 on a 50 x 38 camera (a 10 x 13 feature map, the last column and row partly
    outside the image): Gaussians at feature-pixel centres read exactly their pixel."""
    w_img, h_img, stride, z = 50, 38, 4, 3.0
    camera = Camera.from_params(FOCAL, FOCAL, w_img / 2, h_img / 2, w_img, h_img)
    cells = [(1, 1), (1, 11), (4, 6), (8, 2), (8, 10), (7, 12)]
    uv = np.array([((j + 0.5) * stride, (i + 0.5) * stride) for i, j in cells])
    means = np.stack([(uv[:, 0] - w_img / 2) / FOCAL * z, (uv[:, 1] - h_img / 2) / FOCAL * z,
                      np.full(len(uv), z)], 1)
    g = make_gaussians(means, 0.06, 0.99, np.eye(len(cells), 8))
    target = torch.zeros(10, 13, 8)
    target[..., 7] = 1.0  # orthogonal to every Gaussian feature
    for n, (i, j) in enumerate(cells[:-1]):
        target[i, j] = 0.0
        target[i, j, n] = 1.0
    scores, counts, _ = matching_scores(g, [camera], [target], stride, LandmarkConfig())
    assert counts.tolist() == [1] * 5 + [0]  # cell (7, 12) projects to u = 50: outside
    assert torch.allclose(scores[:5], torch.ones(5), atol=1e-5)
    assert torch.isnan(scores[5])


def test_build_landmarks_returns_visible_landmarks_and_record():
    g, wall, hidden, beside = wall_scene()
    camera = cam()
    target = render(g, camera).features
    cfg = LandmarkConfig(num_anchors=50, k=4, seed=3)
    lm, record = build_landmarks(g, [camera], [target], 1, cfg)
    assert not set(lm.indices.tolist()) & set(hidden.tolist())
    assert record["status"] == "complete" and record["file"] == "landmarks.npz"
    assert record["num_landmarks"] == len(lm)
    assert record["config"] == cfg.to_dict()
    scored = int((torch.isfinite(matching_scores(g, [camera], [target], 1, cfg)[0])).sum())
    assert record["metrics"]["num_scored_gaussians"] == scored == len(g) - len(hidden)
    assert record["metrics"]["mean_landmark_score"] == pytest.approx(float(np.mean(lm.scores)))


# -- sample_landmarks ----------------------------------------------------------------------------


def scored_map(n: int = 200, n_nan: int = 30, seed: int = 0):
    rng = np.random.default_rng(seed)
    g = make_gaussians(rng.random((n, 3)), 0.05, 0.5, rng.standard_normal((n, 8)) * 3)
    scores = torch.from_numpy(rng.random(n).astype(np.float32))
    nan_idx = rng.choice(n, n_nan, replace=False)
    scores[torch.from_numpy(nan_idx)] = float("nan")
    return g, scores, np.sort(nan_idx)


def brute_force_best(g: FeatureGaussians, scores: torch.Tensor, k: int) -> np.ndarray:
    """For every scored Gaussian: the best-scoring of its k nearest scored Gaussians."""
    scored = np.flatnonzero(np.isfinite(scores.numpy()))
    p = g.means.double().numpy()[scored]
    d2 = ((p[:, None] - p[None]) ** 2).sum(-1)
    knn = np.argsort(d2, axis=1)[:, :k]
    s = scores.numpy()[scored]
    return scored[knn[np.arange(len(scored)), np.argmax(s[knn], axis=1)]]


def test_sample_landmarks_matching_oriented_equals_brute_force_knn():
    g, scores, nan_idx = scored_map()
    k = 8
    best = brute_force_best(g, scores, k)
    # num_anchors >= the scored Gaussians: every scored Gaussian is an anchor
    lm = sample_landmarks(g, scores, LandmarkConfig(num_anchors=10_000, k=k))
    np.testing.assert_array_equal(lm.indices, np.unique(best))
    assert len(lm) < 170  # duplicates removed
    assert not set(lm.indices.tolist()) & set(nan_idx.tolist())
    np.testing.assert_array_equal(lm.positions, g.means.numpy()[lm.indices])
    np.testing.assert_array_equal(lm.scores, scores.numpy()[lm.indices])
    # fewer anchors: a subset of those winners, unique and sorted
    few = sample_landmarks(g, scores, LandmarkConfig(num_anchors=20, k=k, seed=4))
    assert set(few.indices.tolist()) <= set(best.tolist())
    assert len(few) <= 20
    assert np.all(np.diff(few.indices) > 0)
    assert lm.config == LandmarkConfig(num_anchors=10_000, k=k).to_dict()


def test_sample_landmarks_k1_and_plain_anchors():
    g, scores, nan_idx = scored_map()
    scored = np.setdiff1d(np.arange(len(g)), nan_idx)
    # k = 1 (the anchor itself) and matching_oriented=False both keep every anchor
    for cfg in (LandmarkConfig(num_anchors=10_000, k=1),
                LandmarkConfig(num_anchors=10_000, matching_oriented=False)):
        np.testing.assert_array_equal(sample_landmarks(g, scores, cfg).indices, scored)
    plain = sample_landmarks(g, scores, LandmarkConfig(num_anchors=25, matching_oriented=False))
    assert len(plain) == 25 and set(plain.indices.tolist()) <= set(scored.tolist())
    # k larger than the map is clipped
    big_k = sample_landmarks(g, scores, LandmarkConfig(num_anchors=5, k=10_000))
    assert big_k.indices.tolist() == [int(scored[np.nanargmax(scores.numpy()[scored])])]


def test_sample_landmarks_deterministic_with_seed():
    g, scores, _ = scored_map()
    for sampling in ("random", "fps"):
        a = sample_landmarks(g, scores, LandmarkConfig(num_anchors=30, k=4,
                                                       anchor_sampling=sampling, seed=7))
        b = sample_landmarks(g, scores, LandmarkConfig(num_anchors=30, k=4,
                                                       anchor_sampling=sampling, seed=7))
        np.testing.assert_array_equal(a.indices, b.indices)
        np.testing.assert_array_equal(a.features, b.features)
    c = sample_landmarks(g, scores, LandmarkConfig(num_anchors=30, k=4, seed=8))
    d = sample_landmarks(g, scores, LandmarkConfig(num_anchors=30, k=4, seed=7))
    assert not np.array_equal(c.indices, d.indices)


def _min_pairwise(p: np.ndarray) -> float:
    d = np.sqrt(((p[:, None] - p[None]) ** 2).sum(-1))
    return float(d[~np.eye(len(p), dtype=bool)].min())


def test_fps_spreads_points_on_a_clustered_cloud():
    rng = np.random.default_rng(0)
    cloud = np.concatenate([rng.normal(0.0, 0.02, (300, 3)), rng.uniform(-5, 5, (12, 3))])
    g = make_gaussians(cloud, 0.01, 0.5, rng.standard_normal((len(cloud), 4)))
    scores = torch.ones(len(cloud))
    fps = sample_landmarks(g, scores, LandmarkConfig(num_anchors=8, anchor_sampling="fps",
                                                     matching_oriented=False, seed=1))
    rnd = sample_landmarks(g, scores, LandmarkConfig(num_anchors=8, matching_oriented=False,
                                                     seed=1))
    assert len(fps) == len(rnd) == 8
    assert _min_pairwise(fps.positions) > 1.0
    assert _min_pairwise(fps.positions) > 10 * _min_pairwise(rnd.positions)


def test_farthest_point_sampling_is_greedy_farthest():
    rng = np.random.default_rng(3)
    pts = rng.random((60, 3))
    picked = farthest_point_sampling(pts, 10, np.random.default_rng(0))
    assert picked.dtype == np.int64 and len(set(picked.tolist())) == 10
    for i in range(1, 10):
        d = np.min(((pts[:, None] - pts[picked[:i]][None]) ** 2).sum(-1), axis=1)
        assert d[picked[i]] == pytest.approx(d.max(), rel=1e-5)
    # on a line the second pick is the end farther from the start
    line = np.stack([np.arange(11.0), np.zeros(11), np.zeros(11)], 1)
    for seed in range(4):
        p = farthest_point_sampling(line, 2, np.random.default_rng(seed))
        assert p[1] == (0 if p[0] >= 5 else 10)


def test_sample_landmarks_errors_and_feature_sources():
    g, scores, _ = scored_map()
    with pytest.raises(ValueError, match="no Gaussian is visible in any training view"):
        sample_landmarks(g, torch.full((len(g),), float("nan")), LandmarkConfig())
    cfg = LandmarkConfig(num_anchors=40, k=4)
    lm = sample_landmarks(g, scores, cfg)
    ref = F.normalize(g.features[torch.from_numpy(lm.indices)], dim=1).numpy()
    np.testing.assert_allclose(lm.features, ref, atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(lm.features, axis=1), 1.0, atol=1e-6)
    observed = F.normalize(torch.randn(len(g), 8, generator=torch.Generator().manual_seed(0)),
                           dim=1)
    obs_cfg = dataclasses.replace(cfg, feature_source="observed")
    lm_obs = sample_landmarks(g, scores, obs_cfg, observed)
    np.testing.assert_array_equal(lm_obs.indices, lm.indices)
    np.testing.assert_array_equal(lm_obs.features, observed[torch.from_numpy(lm.indices)].numpy())
    with pytest.raises(ValueError, match="feature_source='observed' needs the observed features"):
        sample_landmarks(g, scores, obs_cfg)
    with pytest.raises(ValueError, match="feature_source: expected 'observed' or 'gaussian'"):
        LandmarkConfig(feature_source="mean")
    with pytest.raises(ValueError, match="anchor_sampling: expected 'random' or 'fps'"):
        LandmarkConfig(anchor_sampling="grid")
    assert LandmarkConfig.from_dict(cfg.to_dict()) == cfg


# -- balanced_bce --------------------------------------------------------------------------------


def test_balanced_bce_gives_both_classes_equal_weight():
    g = torch.Generator().manual_seed(0)
    logits = torch.randn(2, 1, 4, 5, generator=g, dtype=torch.float64)
    target = torch.zeros(2, 1, 4, 5, dtype=torch.float64)
    target[0, 0, 1, 2] = target[1, 0, 3, 4] = target[1, 0, 0, 0] = 1.0
    p = torch.sigmoid(logits)
    pos_terms = -torch.log(p[target > 0.5])
    neg_terms = -torch.log(1 - p[target < 0.5])
    expected = 0.5 * pos_terms.mean() + 0.5 * neg_terms.mean()
    assert balanced_bce(logits, target).item() == pytest.approx(expected.item(), rel=1e-10)
    # equal total weight: gradient mass of the positives equals that of the negatives
    x = logits.clone().requires_grad_(True)
    balanced_bce(x, target).backward()
    # d/dx of -log sigmoid(x) is sigmoid(x) - 1; weights are 0.5/num_pos and 0.5/num_neg
    wpos = (x.grad[target > 0.5] / (p[target > 0.5] - 1)).sum()
    wneg = (x.grad[target < 0.5] / p[target < 0.5]).sum()
    assert wpos.item() == pytest.approx(0.5) and wneg.item() == pytest.approx(0.5)
    # no positives: the plain mean over negatives
    zero = torch.zeros_like(target)
    assert balanced_bce(logits, zero).item() == pytest.approx(
        (-torch.log(1 - p)).mean().item(), rel=1e-10)


def test_balanced_bce_pos_weight_path():
    g = torch.Generator().manual_seed(1)
    logits = torch.randn(1, 1, 6, 6, generator=g)
    target = (torch.rand(1, 1, 6, 6, generator=g) > 0.8).float()
    for pw in (1.0, 7.5):
        ref = F.binary_cross_entropy_with_logits(logits, target, pos_weight=torch.tensor(pw))
        assert torch.allclose(balanced_bce(logits, target, pw), ref)
    assert torch.allclose(balanced_bce(logits, target, 1.0),
                          F.binary_cross_entropy_with_logits(logits, target))
    p = torch.sigmoid(logits)
    hand = -(7.5 * target * torch.log(p) + (1 - target) * torch.log(1 - p)).mean()
    assert balanced_bce(logits, target, 7.5).item() == pytest.approx(hand.item(), rel=1e-5)


# -- train_detector ------------------------------------------------------------------------------


def toy_maps(num: int, seed: int, size: int = 24, dim: int = 8, per_map: int = 8):
    """Maps of random unit descriptors orthogonal to ``e0``; positives (at least 5 px apart)
    carry exactly ``e0``."""
    rng = np.random.default_rng(seed)
    feats, targets = [], []
    for _ in range(num):
        x = rng.standard_normal((size, size, dim))
        x[..., 0] = 0.0
        x /= np.linalg.norm(x, axis=-1, keepdims=True)
        t = np.zeros((size, size), np.float32)
        placed = []
        while len(placed) < per_map:
            i, j = rng.integers(1, size - 1, 2)
            if all(max(abs(i - a), abs(j - b)) >= 5 for a, b in placed):
                placed.append((i, j))
                x[i, j] = 0.0
                x[i, j, 0] = 1.0
                t[i, j] = 1.0
        feats.append(torch.from_numpy(x.astype(np.float32)))
        targets.append(torch.from_numpy(t))
    return feats, targets


TOY_CFG = DetectorTrainConfig(steps=150, lr=1e-2, batch_size=4, hidden=(16, 16, 8),
                              nms_radius=2, max_keypoints=8, seed=0)


@pytest.fixture(scope="module")
def trained_toy():
    feats, targets = toy_maps(8, seed=0)
    rng_before = torch.get_rng_state()
    det, metrics = train_detector(feats, targets, TOY_CFG)
    rng_after = torch.get_rng_state()
    return det, metrics, (feats, targets), (rng_before, rng_after)


def test_train_detector_learns_the_toy_task(trained_toy):
    det, metrics, (feats, targets), _ = trained_toy
    assert not det.training
    assert metrics["steps"] == 150
    assert metrics["positive_fraction"] == pytest.approx(8 / (24 * 24))
    assert math.isfinite(metrics["final_loss"])
    test_feats, test_targets = toy_maps(4, seed=99)
    hits = total = 0
    for x, t in zip(test_feats, test_targets, strict=True):
        kp = det.detect(x.permute(2, 0, 1), stride=1)
        assert len(kp) == 8
        hits += int(t[kp.ij[:, 0], kp.ij[:, 1]].sum())
        total += len(kp)
    assert hits / total > 0.8, f"precision {hits}/{total}"


def test_train_detector_is_deterministic_and_leaves_global_rng_alone(trained_toy):
    det, _, (feats, targets), (before, after) = trained_toy
    assert torch.equal(before, after)
    det2, _ = train_detector(feats, targets, dataclasses.replace(TOY_CFG, steps=150))
    for k, v in det.state_dict().items():
        assert torch.equal(det2.state_dict()[k], v), k
    det3, _ = train_detector(feats, targets, dataclasses.replace(TOY_CFG, steps=5, seed=1))
    det4, _ = train_detector(feats, targets, dataclasses.replace(TOY_CFG, steps=5, seed=0))
    assert not torch.equal(det3.state_dict()["net.0.weight"], det4.state_dict()["net.0.weight"])


def test_train_detector_and_config_errors():
    with pytest.raises(ValueError, match=re.escape(
            "train_detector needs as many feature maps as targets (> 0), got 0 and 0")):
        train_detector([], [], TOY_CFG)
    with pytest.raises(ValueError, match=re.escape("got 1 and 2")):
        train_detector([torch.zeros(4, 4, 8)], [torch.zeros(4, 4)] * 2, TOY_CFG)
    with pytest.raises(ValueError, match="pos_weight must be > 0 or None"):
        DetectorTrainConfig(pos_weight=0.0)
    with pytest.raises(ValueError, match="steps, lr and batch_size must be > 0"):
        DetectorTrainConfig(steps=0)
    assert DetectorTrainConfig.from_dict(TOY_CFG.to_dict()) == TOY_CFG
    assert TOY_CFG.net_config(8) == DetectorConfig(in_dim=8, hidden=(16, 16, 8), nms_radius=2,
                                                   max_keypoints=8)


# -- detector_targets ----------------------------------------------------------------------------


def test_detector_targets_visible_occluded_and_masked(device: torch.device):
    g, wall, hidden, beside = wall_scene()
    camera = cam()
    # landmark 0 is the visible Gaussian at (1.75, 0.15, 4): u = 41.5, v = 19.5 -> feature
    # pixel (4, 10) at stride 4; landmark 1 is hidden behind the wall; landmark 2 lies where
    # the map renders nothing
    positions = np.stack([g.means[beside[0]].numpy(), g.means[hidden[5]].numpy(),
                          np.array([-1.0, 0.6, 4.0], np.float32)])
    lm = Landmarks(indices=np.array([beside[0], hidden[5], 0]), positions=positions,
                   features=np.eye(3, 8, dtype=np.float32), scores=np.ones(3, np.float32))
    cfg = DetectorTrainConfig()
    sizes = [(9, 12)]
    g = g.to(device)  # targets come back on the CPU, where training batches them
    (t,) = detector_targets(g, lm, [camera], sizes, 4, cfg)
    assert t.shape == (9, 12) and t.dtype == torch.bool and t.device.type == "cpu"
    expected = torch.zeros(9, 12, dtype=torch.bool)
    expected[4, 10] = True
    assert torch.equal(t, expected)
    # masks: excluding the landmark's image pixel removes it, excluding elsewhere changes nothing
    mask = torch.ones(H, W, dtype=torch.bool)
    mask[19, 41] = False
    (t_masked,) = detector_targets(g, lm, [camera], sizes, 4, cfg, masks=[mask])
    assert t_masked.sum() == 0
    other = torch.ones(H, W, dtype=torch.bool)
    other[:10] = False
    (t_other,) = detector_targets(g, lm, [camera], sizes, 4, cfg, masks=[other])
    assert torch.equal(t_other, expected)
    (t_none,) = detector_targets(g, lm, [camera], sizes, 4, cfg, masks=[None])
    assert torch.equal(t_none, expected)
    # from x = 0.9 landmark 0 (u = 32.5) is still visible and parallax uncovers landmark 1
    # (its ray crosses z = 2 at x = 0.75, beside the wall; u = 21, v = 18)
    both = detector_targets(g, lm, [camera, cam(translated(0.9))], sizes * 2, 4, cfg)
    assert len(both) == 2 and torch.equal(both[0], expected)
    expected2 = torch.zeros(9, 12, dtype=torch.bool)
    expected2[4, 8] = expected2[4, 5] = True
    assert torch.equal(both[1], expected2)
    # held as the positive pixels' flat indices; slices and the positive fraction
    assert isinstance(both, DetectorTargets)
    assert both.indices[1].tolist() == [4 * 12 + 5, 4 * 12 + 8]
    assert both.indices[1].dtype == torch.int32 and both.sizes == [(9, 12)] * 2
    assert torch.equal(both[1:][0], expected2) and len(both[1:]) == 1
    assert both.positive_fraction() == pytest.approx(3 / (2 * 9 * 12))
    assert both[0].data_ptr() != both[0].data_ptr()  # built when indexed, not held


# -- match_landmarks -----------------------------------------------------------------------------


def test_match_landmarks_top1_mnn_and_min_similarity(device: torch.device):
    e = torch.eye(6, device=device)
    lms = e[:4]  # L0..L3 = e0..e3
    q = torch.stack([e[0], 0.8 * e[0] + 0.6 * e[1], 0.5 * e[2] + math.sqrt(0.75) * e[4]])
    qi, li, sim = match_landmarks(q, lms, "top1")
    assert qi.device == li.device == sim.device == lms.device
    assert qi.tolist() == [0, 1, 2] and li.tolist() == [0, 0, 2]
    assert torch.allclose(sim.cpu(), torch.tensor([1.0, 0.8, 0.5]))
    # q1's best landmark (L0) prefers q0: not mutual
    qi, li, sim = match_landmarks(q, lms, "mnn")
    assert qi.tolist() == [0, 2] and li.tolist() == [0, 2]
    assert torch.allclose(sim.cpu(), torch.tensor([1.0, 0.5]))
    qi, li, sim = match_landmarks(q, lms, "top1", min_similarity=0.7)
    assert qi.tolist() == [0, 1] and li.tolist() == [0, 0]
    qi, li, _ = match_landmarks(q, lms, "mnn", min_similarity=0.7)
    assert qi.tolist() == [0] and li.tolist() == [0]
    qi, li, sim = match_landmarks(torch.zeros(0, 6, device=device), lms)
    assert qi.numel() == li.numel() == sim.numel() == 0 and qi.device == lms.device


# -- localize_sparse -----------------------------------------------------------------------------


QW, QH, QF, STRIDE, QD = 128, 96, 100.0, 4, 32


def sparse_scene(seed: int = 0, num: int = 40):
    """Landmarks lifted from distinct coarse-pixel centres of a GT camera, a descriptor map that
    holds each landmark's feature at its pixel (noise elsewhere) and a score map peaking there."""
    rng = np.random.default_rng(seed)
    w2c = look_at(np.array([0.4, -3.0, 1.0]), np.array([0.0, 0.0, 0.5]))
    camera = Camera.from_params(QF, QF, QW / 2, QH / 2, QW, QH, w2c)
    h, w = QH // STRIDE, QW // STRIDE
    lattice = [(i, j) for i in range(1, h, 3) for j in range(1, w, 3)]
    picks = rng.choice(len(lattice), num, replace=False)
    ij = np.array([lattice[p] for p in picks])
    uv = (ij[:, ::-1] + 0.5) * STRIDE
    z = rng.uniform(2.0, 5.0, num)
    cam_pts = np.stack([(uv[:, 0] - QW / 2) / QF * z, (uv[:, 1] - QH / 2) / QF * z, z], 1)
    world = (cam_pts - w2c[:3, 3]) @ w2c[:3, :3]
    feats = unit(rng, num, QD)
    desc = torch.from_numpy(unit(rng, h, w, QD)).permute(2, 0, 1).contiguous()
    desc[:, ij[:, 0], ij[:, 1]] = torch.from_numpy(feats).T
    score = torch.from_numpy(rng.uniform(0.0, 0.5, (h, w)).astype(np.float32))
    score[ij[:, 0], ij[:, 1]] = 1.0
    return camera, desc, score, torch.from_numpy(feats), world, ij


def test_localize_sparse_recovers_the_pose_from_exact_correspondences():
    camera, desc, score, feats, world, ij = sparse_scene()
    res = localize_sparse(desc, STRIDE, camera.with_pose(np.eye(4)), feats, world,
                          SparseConfig(keypoints="extractor", refine_radius=0), score_map=score)
    assert res.success and res.pose.reason == ""
    rot, trans = pose_errors(res.pose.w2c, camera.w2c)
    assert rot < 0.5 and trans < 1e-3
    assert res.pose.num_inliers >= 40
    # the default keypoint refinement only adds sub-pixel jitter from the noise neighbours
    res = localize_sparse(desc, STRIDE, camera.with_pose(np.eye(4)), feats, world,
                          SparseConfig(keypoints="extractor"), score_map=score)
    rot, trans = pose_errors(res.pose.w2c, camera.w2c)
    assert res.success and rot < 0.5 and trans < 1e-2

    # every landmark pixel is a keypoint matched to its own landmark with cosine 1
    kp_ij = {tuple(x): n for n, x in enumerate(res.keypoints.ij.tolist())}
    pairs = dict(zip(res.match_keypoints.tolist(), res.match_landmarks.tolist(), strict=True))
    for l_idx, (i, j) in enumerate(ij.tolist()):
        assert pairs[kp_ij[(i, j)]] == l_idx
    assert res.similarities.max() == pytest.approx(1.0, abs=1e-5)
    assert set(res.timing_ms) == {"detector", "sparse_matching", "sparse_pnp"}


def test_refine_keypoints_moves_to_the_best_fitting_pixel():
    rng = np.random.default_rng(3)
    D, h, w = 16, 12, 14
    desc = torch.from_numpy(unit(rng, h, w, D)).permute(2, 0, 1).contiguous()
    target = torch.from_numpy(unit(rng, 2, D))
    desc[:, 5, 7] = target[0]  # one pixel right of the keypoint at (row 5, col 6)
    # a two-pixel plateau for the second target: the parabola puts it half-way
    desc[:, 2, 3] = target[1]
    desc[:, 2, 4] = target[1]
    ij = torch.tensor([[5, 6], [2, 3]])
    xy = refine_keypoints(desc, ij, target, radius=2, stride=2)
    assert abs(float(xy[0, 0]) - (7 + 0.5) * 2) < 0.5 and abs(float(xy[0, 1]) - 5.5 * 2) < 0.5
    assert abs(float(xy[1, 0]) - 4.0 * 2) < 0.05  # between columns 3 and 4 (centres 3.5, 4.5)
    assert torch.equal(refine_keypoints(desc, ij, target, radius=0, stride=2),
                       (ij.flip(1).float() + 0.5) * 2)


def test_localize_sparse_with_a_finer_score_map():
    """Score map at image resolution: keypoints in image pixels, descriptors at floor(xy/4)."""
    rng = np.random.default_rng(1)
    w2c = look_at(np.array([-0.5, -3.0, 0.8]), np.array([0.0, 0.0, 0.4]))
    camera = Camera.from_params(QF, QF, QW / 2, QH / 2, QW, QH, w2c)
    h, w = QH // STRIDE, QW // STRIDE
    lattice = [(i, j) for i in range(0, h, 2) for j in range(0, w, 2)]
    coarse = np.array([lattice[p] for p in rng.choice(len(lattice), 30, replace=False)])
    fine = coarse * STRIDE + rng.integers(0, STRIDE, coarse.shape)  # fine pixel inside it
    uv = fine[:, ::-1] + 0.5
    z = rng.uniform(2.0, 4.0, len(uv))
    cam_pts = np.stack([(uv[:, 0] - QW / 2) / QF * z, (uv[:, 1] - QH / 2) / QF * z, z], 1)
    world = (cam_pts - w2c[:3, 3]) @ w2c[:3, :3]
    feats = torch.from_numpy(unit(rng, len(uv), QD))
    desc = torch.from_numpy(unit(rng, h, w, QD)).permute(2, 0, 1).contiguous()
    desc[:, coarse[:, 0], coarse[:, 1]] = feats.T
    score = torch.zeros(QH, QW)
    score[fine[:, 0], fine[:, 1]] = 1.0
    res = localize_sparse(desc, STRIDE, camera, feats, world,
                          SparseConfig(keypoints="extractor", refine_radius=0), score_map=score)
    assert len(res.keypoints) == 30
    assert torch.equal(res.keypoints.xy, res.keypoints.xy.floor() + 0.5)  # fine pixel centres
    assert torch.equal(res.keypoints.ij, (res.keypoints.xy / STRIDE).floor().long().flip(1))
    assert res.success
    rot, trans = pose_errors(res.pose.w2c, w2c)
    assert rot < 0.5 and trans < 1e-3


def test_localize_sparse_failures_and_errors():
    camera, desc, score, feats, world, _ = sparse_scene()
    with pytest.raises(ValueError, match=re.escape(
            "descriptor map 23x32 (rows x cols) does not fit a 128x96 camera at stride 4")):
        localize_sparse(desc[:, :-1], STRIDE, camera, feats, world,
                        SparseConfig(keypoints="extractor"), score_map=score[:-1])
    with pytest.raises(ValueError, match="keypoints='scene' needs the scene-specific detector"):
        localize_sparse(desc, STRIDE, camera, feats, world, SparseConfig(keypoints="scene"))
    with pytest.raises(ValueError, match="keypoints='extractor' needs the extractor's score"):
        localize_sparse(desc, STRIDE, camera, feats, world, SparseConfig(keypoints="extractor"))
    # the default, "auto", takes the extractor's keypoints when there is no detector
    with pytest.raises(ValueError, match="keypoints='auto' without a scene detector takes the "
                                         "extractor's keypoints and needs the extractor's score"):
        localize_sparse(desc, STRIDE, camera, feats, world, SparseConfig())
    with pytest.raises(ValueError, match="SparseConfig.matching: expected 'top1' or 'mnn'"):
        SparseConfig(matching="ratio")
    # all-noise descriptors: no pose, with a reason
    rng = np.random.default_rng(11)
    noise = torch.from_numpy(unit(rng, *desc.shape[1:], QD)).permute(2, 0, 1).contiguous()
    res = localize_sparse(noise, STRIDE, camera, feats, world,
                          SparseConfig(keypoints="extractor"), score_map=score)
    assert not res.success and res.pose.w2c is None and res.pose.reason
    assert len(res.match_keypoints) == len(res.keypoints) > 12
    # a similarity floor no noise match reaches: no matches at all
    res = localize_sparse(noise, STRIDE, camera, feats, world,
                          SparseConfig(keypoints="extractor", min_similarity=0.95),
                          score_map=score)
    assert not res.success and res.pose.w2c is None and "too few correspondences" in \
        res.pose.reason
    assert len(res.match_keypoints) == 0


def test_localize_sparse_scene_keypoints_follow_the_detector():
    torch.manual_seed(3)
    camera, desc, _, feats, world, _ = sparse_scene()
    det = SceneDetector(DetectorConfig(in_dim=QD, hidden=(8, 8, 8), nms_radius=2,
                                       max_keypoints=50)).eval()
    cfg = SparseConfig(reference_longest_edge=None)
    res = localize_sparse(desc, STRIDE, camera, feats, world, cfg, detector=det)
    kp = det.detect(desc, STRIDE)
    assert torch.equal(res.keypoints.ij, kp.ij) and torch.equal(res.keypoints.xy, kp.xy)
    # max_keypoints overrides the detector's setting
    res10 = localize_sparse(desc, STRIDE, camera, feats, world,
                            dataclasses.replace(cfg, max_keypoints=10), detector=det)
    assert torch.equal(res10.keypoints.ij, kp.ij[:10])


def test_localize_sparse_scene_keypoints_honour_the_detector_threshold():
    torch.manual_seed(3)
    camera, desc, _, feats, world, _ = sparse_scene()
    det = SceneDetector(DetectorConfig(in_dim=QD, hidden=(8, 8, 8), nms_radius=2,
                                       max_keypoints=50)).eval()
    threshold = float(det.detect(desc, STRIDE).scores[9])  # the 10th best keypoint's score
    det.config = dataclasses.replace(det.config, score_threshold=threshold)
    kp = det.detect(desc, STRIDE)
    assert len(kp) == 9
    res = localize_sparse(desc, STRIDE, camera, feats, world,
                          SparseConfig(reference_longest_edge=None), detector=det)
    assert torch.equal(res.keypoints.ij, kp.ij)
