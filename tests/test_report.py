"""Tests of :mod:`stdloc.report`: conversion, joint PCA, drawing, charts and HTML report."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from stdloc.geometry import look_at, rotmat_to_quat
from stdloc.report import (
    INLIER_COLOR,
    OUTLIER_COLOR,
    ReportFigure,
    blend,
    draw_keypoints,
    draw_matches,
    pca_rgb,
    to_uint8,
    upscale,
    write_report,
)
from stdloc.report.evaluation import pick_query
from stdloc.report.plots import (
    camera_centres,
    cumulative_error_figure,
    error_histogram_figure,
    top_down_basis,
    trajectory_figure,
)

# ----------------------------------------------------------------------------- conversion


def test_to_uint8_float_clamps_and_rounds() -> None:
    a = np.array([[[-0.5, 0.0, 0.5], [1.0, 2.0, np.nan]]])  # [1, 2, 3]
    out = to_uint8(a)
    assert out.dtype == np.uint8
    np.testing.assert_array_equal(out, [[[0, 0, 128], [255, 255, 0]]])


def test_to_uint8_torch_and_grey() -> None:
    t = torch.full((2, 3, 3), 0.2, requires_grad=True)
    out = to_uint8(t)
    assert isinstance(out, np.ndarray) and out.shape == (2, 3, 3)
    assert (out == 51).all()
    grey = to_uint8(np.array([[0, 255]], np.uint8))
    np.testing.assert_array_equal(grey, [[[0, 0, 0], [255, 255, 255]]])
    with pytest.raises(ValueError, match="shape"):
        to_uint8(np.zeros((2, 3, 5)))


def test_upscale_nearest_blocks() -> None:
    img = np.zeros((2, 3, 3), np.uint8)
    img[1, 2] = (10, 20, 30)
    out = upscale(img, 3)
    assert out.shape == (6, 9, 3)
    assert (out[3:6, 6:9] == (10, 20, 30)).all()
    assert (out[:3].reshape(-1, 3) == 0).all() and (out[3:, :6] == 0).all()
    with pytest.raises(ValueError):
        upscale(img, 0)


# ----------------------------------------------------------------------------- PCA


def _two_cluster_map(rng: np.random.Generator, h: int = 12, w: int = 10,
                     d: int = 8) -> np.ndarray:
    """Small noise in every channel plus +-3 along channel 0 (top component ~ e0). [H, W, D]"""
    f = rng.normal(scale=0.1, size=(h, w, d))
    f[: h // 2, :, 0] += 3.0
    f[h // 2:, :, 0] -= 3.0
    return f


def test_pca_copy_gets_identical_colours() -> None:
    f = _two_cluster_map(np.random.default_rng(0))
    a, b = pca_rgb([f, f.copy()])
    assert a.dtype == np.uint8 and a.shape == (12, 10, 3)
    np.testing.assert_array_equal(a, b)
    # torch input gives the same colours as numpy input
    np.testing.assert_array_equal(pca_rgb([torch.from_numpy(f)])[0], pca_rgb([f])[0])


def test_pca_top_component_separates_colours() -> None:
    f = _two_cluster_map(np.random.default_rng(1))
    # two pixels identical except along the top component (channel 0)
    f[8, 3] = f[2, 3]
    f[8, 3, 0] = f[2, 3, 0] - 6.0
    (rgb,) = pca_rgb([f])
    assert not np.array_equal(rgb[2, 3], rgb[8, 3])
    # the top component is +e0 (its largest loading is positive): red follows channel 0
    assert int(rgb[2, 3, 0]) - int(rgb[8, 3, 0]) > 200


def test_pca_joint_basis_same_colour_across_maps() -> None:
    rng = np.random.default_rng(2)
    # map 1 varies along channel 0, map 2 (another size) along channel 1, more strongly
    m1 = np.zeros((6, 8, 4))
    m1[..., 0] = np.linspace(-1, 1, 48).reshape(6, 8)
    m2 = np.zeros((5, 7, 4))
    m2[..., 1] = rng.uniform(-3, 3, size=(5, 7))
    feat = np.array([0.4, 1.2, 0.0, 0.0])
    m1[3, 5] = feat
    m2[1, 2] = feat
    c1, c2 = pca_rgb([m1, m2])
    assert c1.shape == (6, 8, 3) and c2.shape == (5, 7, 3)
    np.testing.assert_array_equal(c1[3, 5], c2[1, 2])
    # the basis is joint: alone, map 1 colours the same feature differently
    assert not np.array_equal(pca_rgb([m1])[0][3, 5], c1[3, 5])


def test_pca_invalid_pixels_black_and_ignored() -> None:
    rng = np.random.default_rng(3)
    f = _two_cluster_map(rng)
    valid = np.ones(f.shape[:2], bool)
    valid[:, :2] = False
    polluted = f.copy()
    polluted[:, :2] = rng.normal(scale=1e3, size=(12, 2, 8))  # huge, but invalid
    polluted[0, 5] = np.nan  # non-finite pixels are invalid too
    (rgb,) = pca_rgb([polluted], [valid])
    assert (rgb[:, :2] == 0).all() and (rgb[0, 5] == 0).all()
    assert rgb[valid & np.isfinite(polluted).all(axis=-1)].any(axis=-1).all()
    # invalid pixels do not enter the statistics: the same valid pixels with other
    # (clean) values at the invalid ones give exactly the same picture
    valid_clean = valid.copy()
    valid_clean[0, 5] = False
    (clean,) = pca_rgb([f], [valid_clean])
    np.testing.assert_array_equal(rgb, clean)
    # whereas letting the outliers in changes the colours of the other pixels
    (all_in,) = pca_rgb([np.nan_to_num(polluted)])
    assert not np.array_equal(all_in[:, 2:], rgb[:, 2:])


def test_pca_sign_is_deterministic() -> None:
    rng = np.random.default_rng(4)
    v = np.array([0.2, -0.9, 0.3, 0.1, 0.0])
    v /= np.linalg.norm(v)
    t = np.linspace(-2, 2, 60)
    f = (t[:, None] * v + rng.normal(scale=0.01, size=(60, 5))).reshape(6, 10, 5)
    (rgb,) = pca_rgb([f])
    # the largest loading (-0.9) is made positive: component = -v, red decreases along t
    red = rgb[..., 0].reshape(-1).astype(int)
    assert red[0] == 255 and red[-1] == 0
    assert (np.diff(red) <= 2).all()
    # flipping the features flips the colour ramp, the order of the maps changes nothing
    (flipped,) = pca_rgb([-f])
    assert flipped[..., 0].reshape(-1)[0] == 0
    g = rng.normal(size=(4, 3, 5))
    a, b = pca_rgb([f, g])
    b2, a2 = pca_rgb([g, f])
    np.testing.assert_array_equal(a, a2)
    np.testing.assert_array_equal(b, b2)


def test_pca_rejects_mismatched_dims() -> None:
    with pytest.raises(ValueError, match="feature dimension"):
        pca_rgb([np.zeros((2, 2, 3)), np.zeros((2, 2, 4))])
    with pytest.raises(ValueError, match="mask shape"):
        pca_rgb([np.zeros((2, 2, 3))], [np.ones((3, 2), bool)])


# ----------------------------------------------------------------------------- drawing


def test_draw_keypoints_with_scale() -> None:
    img = np.zeros((10, 12, 3))
    out = draw_keypoints(img, np.array([[3.5, 2.5]]), color=(255, 64, 0), radius=1, scale=4)
    assert out.shape == (40, 48, 3) and out.dtype == np.uint8
    # the point (3.5, 2.5) is at (14, 10) in the 4x image: pixel row 10, column 14
    assert tuple(out[10, 14]) == (255, 64, 0)
    assert tuple(out[9, 13]) == (255, 64, 0)
    assert (out[30, 30] == 0).all() and (out[10, 20] == 0).all()
    assert (out.any(axis=-1)).sum() == 4  # radius 1 around a pixel corner: 2x2 pixels
    assert (img == 0).all()  # the input is not modified


def test_draw_matches_layout_and_colours() -> None:
    left = np.full((20, 30, 3), 0.5)
    right = np.full((10, 25, 3), 0.5)
    xy_l = np.array([[5.5, 4.5], [5.5, 8.5]])
    xy_r = np.array([[20.5, 4.5], [20.5, 8.5]])
    out = draw_matches(left, right, xy_l, xy_r, np.array([True, False]))
    assert out.shape == (20, 55, 3)
    assert tuple(out[4, 27]) == INLIER_COLOR and tuple(out[4, 40]) == INLIER_COLOR
    assert tuple(out[8, 27]) == OUTLIER_COLOR
    assert (out[12:, 31:] == 0).all()  # the shorter right image is padded with black
    assert (out[15, 10] == 128).all()  # the left image is untouched away from the lines
    # with scale 2, y = 4.25 -> 8.5 and y = 8.75 -> 17.5: the centres of pixel rows 8 and 17
    big = draw_matches(left, right, np.array([[5.5, 4.25], [5.5, 8.75]]),
                       np.array([[20.5, 4.25], [20.5, 8.75]]), torch.tensor([True, False]),
                       scale=2)
    assert big.shape == (40, 110, 3)
    assert tuple(big[8, 60]) == INLIER_COLOR and tuple(big[8, 100]) == INLIER_COLOR
    assert tuple(big[17, 60]) == OUTLIER_COLOR


def test_draw_matches_subset_prefers_inliers() -> None:
    rng = np.random.default_rng(0)
    m = 300
    xy_l = rng.uniform(0, 30, size=(m, 2))
    xy_r = rng.uniform(0, 30, size=(m, 2))
    inl = np.zeros(m, bool)
    inl[rng.choice(m, 10, replace=False)] = True
    img = np.zeros((30, 30, 3))
    out = draw_matches(img, img, xy_l, xy_r, inl, max_lines=10, seed=1)
    colours = {tuple(c) for c in out.reshape(-1, 3)}
    assert INLIER_COLOR in colours and OUTLIER_COLOR not in colours
    a = draw_matches(img, img, xy_l, xy_r, inl, max_lines=50, seed=3)
    b = draw_matches(img, img, xy_l, xy_r, inl, max_lines=50, seed=3)
    np.testing.assert_array_equal(a, b)
    assert OUTLIER_COLOR in {tuple(c) for c in a.reshape(-1, 3)}


def test_blend_checker_and_alpha() -> None:
    q = np.zeros((80, 80, 3), np.uint8)
    r = np.full((80, 80, 3), 255, np.uint8)
    out = blend(q, r, tiles=8)  # 10 px tiles
    assert out.shape == (80, 80, 3)
    assert (out[0:10, 0:10] == 0).all() and (out[0:10, 10:20] == 255).all()
    assert (out[10:20, 0:10] == 255).all() and (out[10:20, 10:20] == 0).all()
    assert (out[79, 79] == 0).all()  # tile (7, 7): even parity -> query
    assert (blend(q, r, mode="alpha") == 128).all()


def test_blend_size_mismatch() -> None:
    with pytest.raises(ValueError, match=re.escape("(4, 5, 3)") + ".*" + re.escape("(4, 6, 3)")):
        blend(np.zeros((4, 5, 3)), np.zeros((4, 6, 3)))
    with pytest.raises(ValueError, match="mode"):
        blend(np.zeros((4, 5, 3)), np.zeros((4, 5, 3)), mode="nope")


# ----------------------------------------------------------------------------- charts


def _rows(sparse_t: list[float], sparse_r: list[float], dense_t: list[float] | None = None,
          dense_r: list[float] | None = None) -> list[dict]:
    """Evaluation rows with the given errors (metres, degrees; inf: failed)."""
    rows = []
    for i, (ts, rs) in enumerate(zip(sparse_t, sparse_r, strict=True)):
        row = {"name": f"q{i}", "success": bool(np.isfinite(ts)),
               "sparse_translation_error": ts, "sparse_rotation_error_deg": rs,
               "pose": [1.0, 0.0, 0.0, 0.0, 0.0, 0.0, float(i)] if np.isfinite(ts) else None}
        if dense_t is not None:
            row.update(dense_translation_error=dense_t[i], dense_rotation_error_deg=dense_r[i],
                       dense_refined=bool(np.isfinite(dense_t[i])))
        rows.append(row)
    return rows


def _by_label(artists) -> dict:
    return {a.get_label(): a for a in artists}


def test_cumulative_errors_are_the_recall_at_every_threshold() -> None:
    inf = np.inf
    rows = _rows([0.03, 0.01, inf, 0.0], [3.0, 1.0, inf, 0.5],
                 [0.02, 0.005, inf, 0.001], [0.2, 0.1, inf, 0.4])
    fig = cumulative_error_figure(rows)
    ax_t, ax_r = fig.axes[:2]
    lines = _by_label(ax_t.get_lines())
    # sorted finite errors in cm (the exact 0 at the log floor), heights k / N with N = 4:
    # the failed query keeps both curves below 1
    np.testing.assert_allclose(lines["sparse"].get_xdata(), [1e-3, 1.0, 3.0])
    np.testing.assert_allclose(lines["sparse"].get_ydata(), [0.25, 0.5, 0.75])
    np.testing.assert_allclose(lines["dense"].get_xdata(), [0.1, 0.5, 2.0])
    np.testing.assert_allclose(_by_label(ax_r.get_lines())["dense"].get_xdata(),
                               [0.1, 0.2, 0.4])
    assert lines["sparse"].get_drawstyle() == "steps-post"
    assert ax_t.get_xscale() == "log" and ax_r.get_xscale() == "log"
    # the recall thresholds (2 and 5 cm; 2, 5 and 10 deg) are marked
    vertical = sorted(float(ln.get_xdata()[0]) for ln in ax_t.get_lines()
                      if ln.get_label().startswith("_"))
    assert vertical == [2.0, 5.0]
    # a sparse-only evaluation (the SIFT baseline) has one curve per panel
    only = cumulative_error_figure(_rows([0.01, 0.02], [1.0, 2.0]))
    assert set(_by_label(only.axes[0].get_lines())) >= {"sparse"}
    assert "dense" not in _by_label(only.axes[0].get_lines())


def test_cumulative_errors_without_a_localized_query() -> None:
    fig = cumulative_error_figure(_rows([np.inf, np.inf], [np.inf, np.inf]))
    assert not [ln for ln in fig.axes[0].get_lines() if not ln.get_label().startswith("_")]
    assert "no localized query" in [t.get_text() for t in fig.axes[0].texts]


def test_error_histograms_count_finite_errors_and_name_the_failures() -> None:
    rng = np.random.default_rng(0)
    sparse_t = np.concatenate([rng.uniform(0.001, 0.5, 17), [np.inf] * 3])
    dense_t = np.concatenate([rng.uniform(0.0005, 0.1, 19), [np.inf]])
    rows = _rows(list(sparse_t), list(sparse_t * 10), list(dense_t), list(dense_t * 10))
    fig = error_histogram_figure(rows, num_bins=12)
    ax_t, ax_r = fig.axes[:2]
    sparse_bars, dense_bars = ax_t.containers
    assert sparse_bars.get_label() == "sparse (3 failed)"
    assert dense_bars.get_label() == "dense (1 failed)"
    assert sparse_bars.datavalues.sum() == 17 and dense_bars.datavalues.sum() == 19
    assert len(sparse_bars.datavalues) == 12
    # the counts are those of numpy's histogram on the shared log bins (cm)
    finite_cm = sparse_t[np.isfinite(sparse_t)] * 100
    edges = np.geomspace(min(finite_cm.min(), dense_t.min() * 100),
                         max(finite_cm.max(), dense_t[np.isfinite(dense_t)].max() * 100)
                         * 1.0001, 13)
    np.testing.assert_array_equal(sparse_bars.datavalues, np.histogram(finite_cm, edges)[0])
    assert ax_r.containers[0].datavalues.sum() == 17


def _ring_cameras(n: int, radius: float, height: float, up: np.ndarray) -> np.ndarray:
    """``n`` cameras on a horizontal circle (world up ``up``) looking at its centre."""
    up = up / np.linalg.norm(up)
    a = np.cross(up, [1.0, 0.0, 0.0] if abs(up[0]) < 0.9 else [0.0, 1.0, 0.0])
    a /= np.linalg.norm(a)
    b = np.cross(up, a)
    angles = np.linspace(0, 2 * np.pi, n, endpoint=False)
    eyes = [radius * (np.cos(t) * a + 0.5 * np.sin(t) * b) + height * up for t in angles]
    return np.stack([look_at(e, height * up, up) for e in eyes])


def test_top_down_basis_looks_down_the_cameras_up_axis() -> None:
    up = np.array([0.3, -0.5, 0.8])
    up /= np.linalg.norm(up)
    w2c = _ring_cameras(24, 2.0, 1.5, up)
    origin, axes = top_down_basis(w2c)
    np.testing.assert_allclose(origin, 1.5 * up, atol=1e-9)
    np.testing.assert_allclose(axes @ up, 0.0, atol=1e-9)  # the plane is horizontal
    np.testing.assert_allclose(axes @ axes.T, np.eye(2), atol=1e-9)
    np.testing.assert_allclose(np.cross(axes[0], axes[1]), up, atol=1e-9)  # not mirrored
    # the first axis is the wider spread of the (elliptic) ring
    spread = (camera_centres(w2c) - origin) @ axes.T
    assert np.ptp(spread[:, 0]) == pytest.approx(4.0, rel=1e-6)
    assert np.ptp(spread[:, 1]) == pytest.approx(2.0, rel=0.02)
    # cameras rolled by 90 degrees about their optical axes (up vectors in the ring's plane,
    # as in the temple ring of ../shared/realdata): the ring's normal is still up
    roll = np.eye(4)
    roll[:3, :3] = [[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]
    _, rolled = top_down_basis(roll @ w2c)
    np.testing.assert_allclose(np.abs(np.cross(rolled[0], rolled[1]) @ up), 1.0, atol=1e-9)
    # spread in 3D (not one plane): the cameras' mean up direction
    tilted = w2c.copy()
    tilted[::2, :3, 3] += tilted[::2, :3, :3] @ (0.8 * up)  # every other camera 0.8 lower
    _, axes3d = top_down_basis(tilted)
    np.testing.assert_allclose(np.cross(axes3d[0], axes3d[1]), up, atol=1e-9)


def test_trajectory_figure_plots_projected_centres_and_errors() -> None:
    w2c_map = _ring_cameras(16, 2.0, 0.0, np.array([0.0, 0.0, 1.0]))
    gt = _ring_cameras(4, 1.0, 0.0, np.array([0.0, 0.0, 1.0]))
    rows = []
    for i, g in enumerate(gt):
        est = g.copy()
        est[:3, 3] -= est[:3, :3] @ np.array([0.01 * (i + 1), 0.0, 0.0])  # centre + 1..4 cm
        rows.append({"name": f"q{i}", "success": i != 2, "sparse_translation_error": 0.05,
                     "dense_translation_error": 0.01 * (i + 1) if i != 2 else np.inf,
                     "pose": None if i == 2 else
                     [*rotmat_to_quat(est[:3, :3]), *est[:3, 3]]})
    fig = trajectory_figure(w2c_map, gt, rows)
    ax = fig.axes[0]
    art = _by_label(ax.collections)
    origin, axes = top_down_basis(np.concatenate([w2c_map, gt]))
    plane = lambda w2c: (camera_centres(w2c) - origin) @ axes.T  # noqa: E731
    np.testing.assert_allclose(art["mapping cameras"].get_offsets(), plane(w2c_map), atol=1e-9)
    np.testing.assert_allclose(art["query GT"].get_offsets(), plane(gt), atol=1e-9)
    np.testing.assert_allclose(art["failed"].get_offsets(), plane(gt[[2]]), atol=1e-9)
    est = art["query estimate"]
    assert len(est.get_offsets()) == 3
    # estimates are coloured by the final (dense) translation error in cm
    np.testing.assert_allclose(est.get_array(), [1.0, 2.0, 4.0])
    gaps = np.linalg.norm(est.get_offsets() - plane(gt[[0, 1, 3]]), axis=1)
    np.testing.assert_allclose(gaps, [0.01, 0.02, 0.04], atol=1e-9)
    with pytest.raises(ValueError, match="4 query poses but 3 rows"):
        trajectory_figure(w2c_map, gt, rows[:3])


def test_pick_query_prefers_a_dense_refinement() -> None:
    rows = _rows([np.inf, 0.01, 0.02], [np.inf, 1.0, 1.0], [np.inf, 0.01, 0.005],
                 [np.inf, 1.0, 1.0])
    rows[1]["dense_refined"] = False
    assert pick_query(rows) == "q2"
    assert pick_query(_rows([np.inf, 0.01], [np.inf, 1.0])) == "q1"
    assert pick_query(_rows([np.inf], [np.inf])) == "q0"
    assert pick_query([]) is None


# ----------------------------------------------------------------------------- report


def test_write_report(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    img1 = rng.integers(0, 256, size=(12, 16, 3), dtype=np.uint8)
    img2 = rng.random((9, 7, 3))
    figures = [ReportFigure("Keypoints <query>", img1, "caption & more"),
               ReportFigure("Recall vs threshold", img2)]
    tables = {"Localization": [{"stage": "sparse", "recall": 0.987654, "n": 20},
                               {"stage": "dense", "recall": 0.5, "median (cm)": 1.23456}]}
    out_dir = tmp_path / "report"
    path = write_report(out_dir, "demo <1>", figures, tables, intro="Synthetic room.")
    assert path == out_dir / "report.html"
    text = path.read_text(encoding="utf-8")
    pngs = sorted(p.name for p in out_dir.glob("*.png"))
    assert pngs == ["fig_01_keypoints-query.png", "fig_02_recall-vs-threshold.png"]
    for name in pngs:
        assert f'src="{name}"' in text
    with Image.open(out_dir / pngs[0]) as im:
        np.testing.assert_array_equal(np.asarray(im.convert("RGB")), img1)
    with Image.open(out_dir / pngs[1]) as im:
        np.testing.assert_array_equal(np.asarray(im.convert("RGB")), to_uint8(img2))
    assert "Keypoints &lt;query&gt;" in text and "<query>" not in text
    assert "demo &lt;1&gt;" in text and "caption &amp; more" in text
    assert "Synthetic room." in text and "<style>" in text
    assert "<th>median (cm)</th>" in text
    assert "<td>0.988</td>" in text and "<td>1.23</td>" in text and "<td>20</td>" in text
    assert "<td>sparse</td>" in text and "<td>dense</td>" in text
    assert not [p for p in out_dir.iterdir() if p.name.endswith(".tmp")]
    # without tables the defaults work
    assert write_report(tmp_path / "empty", "t", []).is_file()


def test_write_report_saves_matplotlib_figures_at_their_size(tmp_path: Path) -> None:
    from matplotlib.figure import Figure

    fig = Figure(figsize=(4.0, 2.5), dpi=100)
    fig.subplots().plot([0, 1], [0, 1])
    path = write_report(tmp_path, "charts", [ReportFigure("A chart", fig),
                                             ReportFigure("A panel", np.zeros((4, 4, 3)))])
    with Image.open(tmp_path / "fig_01_a-chart.png") as im:
        assert im.size == (400, 250)
    text = path.read_text(encoding="utf-8")
    # charts are smoothed when scaled, pixel panels stay pixelated
    assert '<img class="chart" src="fig_01_a-chart.png"' in text
    assert '<img src="fig_02_a-panel.png"' in text


def test_report_modules_convert_tensors_through_to_numpy() -> None:
    """``.numpy()`` raises on a CUDA tensor: the report code converts every tensor through
    :func:`stdloc.device.to_numpy`, which moves it to the CPU first."""
    import re

    import torch

    from stdloc.device import to_numpy

    src = Path(__file__).resolve().parents[1] / "src" / "stdloc" / "report"
    calls = {p.name: len(re.findall(r"\.numpy\(\)", p.read_text())) for p in src.glob("*.py")}
    assert calls == dict.fromkeys(calls, 0)
    t = torch.ones(2, 3, dtype=torch.bfloat16, requires_grad=True)
    assert to_numpy(t).dtype == np.float32 and to_numpy(t).shape == (2, 3)
