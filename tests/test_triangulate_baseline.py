"""Triangulation from posed images and the SIFT + PnP baseline built on it.

The synthetic room here is 320x240 with 24 mapping and 6 query views (SIFT finds too little
texture at the demo's 160x120). Measured on two CPU cores (the thresholds keep a margin of
3-10x, so that another CPU's float rounding or a pycolmap patch release cannot flip them):

* 4,149 points, mean reprojection error 0.13 px, median distance to the room's true surfaces
  1.9 mm (90 %: 9.8 mm);
* the baseline localizes all 6 queries: median 1.3 mm / 0.057 deg, worst 2.1 mm / 0.062 deg;
* temple-ring (real, 38 mapping images, about 15 s): 9.9k points, 98.7 % inside the
  README's box expanded by 1 cm (99.1 % by 3 cm; most of the rest lie 1-4 cm under the
  temple's base, on what it stands on); one group of 38 agreeing images. With its upper half
  (templeR0032-0047) rotated by 180 degrees, the pose check names those 13 mapping images.

The whole file runs in about a minute.
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import numpy as np
import pycolmap
import pytest

from stdloc.baselines import SiftPnPConfig, SiftPnPLocalizer, evaluate_sift_pnp
from stdloc.cameras import Camera
from stdloc.data.frames import Frame
from stdloc.data.synthetic import SyntheticConfig, SyntheticRoom, generate, load_synthetic
from stdloc.localize.localizer import TIMING_KEYS, LocalizationResult
from stdloc.mapping.triangulate import (
    TriangulationConfig,
    TriangulationResult,
    match_descriptors,
    point3d_ids_per_keypoint,
    select_pairs,
    triangulate_frames,
)
from stdloc.paths import realdata_dir

ROOM = SyntheticConfig(seed=0, width=320, height=240, num_train=24, num_test=6,
                       num_points=5000)

#: temple-ring's tight bounding box (../shared/realdata/README.md), metres
TEMPLE_BOX = (np.array([-0.023121, -0.038009, -0.091940]),
              np.array([0.078626, 0.121636, -0.017395]))


@pytest.fixture(scope="module")
def room(tmp_path_factory: pytest.TempPathFactory):
    return load_synthetic(generate(tmp_path_factory.mktemp("tri_room") / "room", ROOM))


@pytest.fixture(scope="module")
def triangulated(room, tmp_path_factory: pytest.TempPathFactory) -> TriangulationResult:
    return triangulate_frames(room.split("train"), tmp_path_factory.mktemp("tri"),
                              TriangulationConfig(), progress=False)


@pytest.fixture(scope="module")
def baseline_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("sift_pnp")


@pytest.fixture(scope="module")
def baseline(room, baseline_dir: Path) -> SiftPnPLocalizer:
    return SiftPnPLocalizer.build(room.split("train"), baseline_dir, SiftPnPConfig(),
                                  progress=False)


# -- configs and building blocks ----------------------------------------------------------------


def test_configs_round_trip_and_reject_bad_values() -> None:
    cfg = TriangulationConfig(pairs_per_image=5, max_reproj_error_px=2.0)
    assert TriangulationConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ValueError, match="unknown TriangulationConfig keys.*pairs_per_imag"):
        TriangulationConfig.from_dict({"pairs_per_imag": 3})
    with pytest.raises(ValueError, match="max_reproj_error_px"):
        TriangulationConfig(max_reproj_error_px=0.0)
    base = SiftPnPConfig(triangulation=cfg, retrieval_top_k=3)
    assert SiftPnPConfig.from_dict(base.to_dict()) == base
    with pytest.raises(ValueError, match=r"unknown SiftPnPConfig keys \['top_k'\]"):
        SiftPnPConfig.from_dict({"top_k": 3})
    with pytest.raises(ValueError, match="min_inliers"):
        SiftPnPConfig(min_inliers=2)


def test_match_descriptors_recovers_a_permutation() -> None:
    rng = np.random.default_rng(0)

    def colmap_uint8(d: np.ndarray) -> np.ndarray:  # COLMAP's storage: round(512 * unit)
        d = d / np.linalg.norm(d, axis=1, keepdims=True)
        return np.clip(np.round(512.0 * d), 0, 255).astype(np.uint8)

    raw = rng.random((300, 128))
    desc = colmap_uint8(raw)
    perm = rng.permutation(300)
    noisy = colmap_uint8(raw[perm] + 0.02 * rng.random((300, 128)))
    m = match_descriptors(desc, noisy)
    assert m.shape[1] == 2 and m.dtype == np.int64
    assert len(m) > 290
    assert np.array_equal(perm[m[:, 1]], m[:, 0])
    assert match_descriptors(desc[:1], desc).shape == (0, 2)  # no second neighbour: no ratio


def test_select_pairs_uses_poses_only() -> None:
    K = np.array([[100.0, 0, 50], [0, 100.0, 50], [0, 0, 1]])
    def cam(x: float, flip: bool = False) -> Camera:
        w2c = np.eye(4)
        if flip:  # looking the other way (180 degrees about y)
            w2c[:3, :3] = np.diag([-1.0, 1.0, -1.0])
        w2c[:3, 3] = -w2c[:3, :3] @ np.array([x, 0.0, 0.0])
        return Camera(K, w2c, 100, 100)
    cams = [cam(0.0), cam(0.1), cam(0.2), cam(0.05, flip=True)]
    pairs = select_pairs(cams, pairs_per_image=3)
    assert pairs == sorted(set(pairs)) and all(i < j for i, j in pairs)
    assert not any(3 in p for p in pairs)  # the opposite camera pairs with nobody (> 90 deg)
    assert select_pairs(cams[:3], pairs_per_image=1) == [(0, 1), (1, 2)]


def test_input_errors_name_the_problem(room, tmp_path: Path) -> None:
    frames = room.split("train")
    with pytest.raises(ValueError, match="at least 2"):
        triangulate_frames(frames[:1], tmp_path)
    missing = Frame("nope.png", tmp_path / "nope.png", frames[0].camera, "train")
    with pytest.raises(FileNotFoundError, match="nope.png"):
        triangulate_frames([frames[0], missing], tmp_path)
    small = Frame(frames[1].name, frames[1].image_path, frames[1].camera.rescaled(160, 120),
                  "train")
    with pytest.raises(ValueError, match=r"320x240 pixels.*160x120"):
        triangulate_frames([frames[0], small], tmp_path)


def test_too_few_points_is_a_clear_error(room, tmp_path: Path) -> None:
    cfg = TriangulationConfig(min_num_points=10**6)
    with pytest.raises(ValueError, match=r"only \d+ points triangulated .* pairs"):
        triangulate_frames(room.split("train")[:4], tmp_path, cfg, progress=False)


# -- triangulation on the synthetic room ---------------------------------------------------------


def test_points_lie_on_the_room_surfaces(triangulated: TriangulationResult) -> None:
    pts = triangulated.points
    assert len(pts) == triangulated.stats["num_points"] > 1000
    dist = np.abs(SyntheticRoom.from_config(ROOM).clearance(pts.xyz))  # [N] to nearest surface
    assert np.median(dist) < 0.01  # measured 1.9 mm
    assert np.percentile(dist, 90) < 0.05  # measured 9.8 mm
    assert pts.rgb.min() >= 0.0 and pts.rgb.max() <= 1.0 and pts.rgb.std() > 0.01


def test_reprojection_error_and_stats(triangulated: TriangulationResult, room) -> None:
    stats = triangulated.stats
    assert set(stats) == {"num_images", "num_pairs", "num_verified_pairs", "num_points",
                          "mean_track_length", "mean_reprojection_error_px", "pose_check",
                          "seconds"}
    # true poses: no pair contradicts them, and all frames form one group
    assert stats["pose_check"]["num_inconsistent_pairs"] == 0
    assert stats["pose_check"]["group_sizes"] == [24] and stats["pose_check"]["groups"] == []
    assert stats["num_images"] == 24 and 0 < stats["num_verified_pairs"] <= stats["num_pairs"]
    assert stats["mean_reprojection_error_px"] < 2.0  # measured 0.13
    assert stats["mean_track_length"] >= 2.0
    # recomputed independently: project every track element with the frames' cameras
    frames, rec, errors = room.split("train"), triangulated.reconstruction, []
    for p in rec.points3D.values():
        for el in p.track.elements:
            cam = frames[el.image_id - 1].camera
            x = cam.K @ (cam.R @ p.xyz + cam.t)
            errors.append(np.linalg.norm(x[:2] / x[2] - rec.images[el.image_id]
                                         .points2D[el.point2D_idx].xy))
    assert np.mean(errors) == pytest.approx(stats["mean_reprojection_error_px"], rel=1e-6)
    assert max(errors) <= TriangulationConfig().max_reproj_error_px + 1e-9


def test_reconstruction_keeps_poses_ids_and_tracks(triangulated: TriangulationResult,
                                                   room) -> None:
    frames, rec = room.split("train"), triangulated.reconstruction
    assert sorted(rec.images) == list(range(1, len(frames) + 1))
    with pycolmap.Database.open(triangulated.database_path) as db:
        db_names = {im.image_id: im.name for im in db.read_all_images()}
        assert db.num_keypoints_for_image(1) == rec.images[1].num_points2D()
    for image_id, image in rec.images.items():
        frame = frames[image_id - 1]
        assert image.name == frame.name == db_names[image_id]
        assert np.allclose(image.cam_from_world().matrix(), frame.camera.w2c[:3], atol=1e-9)
        cam = rec.cameras[image.camera_id]
        assert np.allclose(cam.params, [frame.camera.fx, frame.camera.fy, frame.camera.cx,
                                        frame.camera.cy])
    ids = point3d_ids_per_keypoint(rec, 1)
    assert len(ids) == rec.images[1].num_points2D() and (ids >= 0).sum() > 50
    for k in np.flatnonzero(ids >= 0)[:20]:
        track = {(e.image_id, e.point2D_idx) for e in rec.points3D[int(ids[k])].track.elements}
        assert (1, int(k)) in track
    assert (triangulated.database_path.parent / "sparse" / "points3D.bin").is_file()


def _moved(frame: Frame, degrees: float, shift: np.ndarray) -> Frame:
    """``frame`` with its pose wrong by a rigid motion of the world about the x axis (the
    cameras look horizontally: an error that moves points vertically, across the epipolar
    lines; one along them would be invisible to any two-view check)."""
    a = math.radians(degrees)
    motion = np.eye(4)
    motion[:3, :3] = [[1, 0, 0], [0, math.cos(a), -math.sin(a)], [0, math.sin(a), math.cos(a)]]
    motion[:3, 3] = shift
    return Frame(frame.name, frame.image_path, frame.camera.with_pose(frame.camera.w2c @ motion),
                 frame.split)


def test_rotate_pixels_round_trips_and_keeps_the_image() -> None:
    from stdloc.mapping.pose_check import rotate_pixels

    xy = np.random.default_rng(0).uniform([0, 0], [320, 240], size=(50, 2))
    for degrees in (90, 180, 270):
        back = rotate_pixels(rotate_pixels(xy, 320, 240, degrees),
                             *((240, 320) if degrees % 180 else (320, 240)), 360 - degrees)
        np.testing.assert_allclose(back, xy, atol=1e-12)
    # the top-left corner goes to the top-right corner of the image turned clockwise
    np.testing.assert_allclose(rotate_pixels(np.zeros((1, 2)), 320, 240, 90), [[240, 0]])
    with pytest.raises(ValueError, match="0, 90, 180 or 270"):
        rotate_pixels(xy, 320, 240, 45)


def test_poses_that_contradict_the_images_are_reported(room, tmp_path: Path, caplog) -> None:
    # a second "session": the last 12 frames' poses off by 15 degrees and 20 cm (temple-ring's
    # second session is off by 180-370 px; smaller errors hide along some pairs' epipolar
    # lines: at 4 degrees a few pairs across the halves still fit and join the groups)
    train = room.split("train")
    frames = [_moved(f, 15.0, np.array([0.0, 0.2, 0.0])) if k >= 12 else f
              for k, f in enumerate(train)]
    with caplog.at_level("WARNING", logger="stdloc.mapping.pose_check"):
        result = triangulate_frames(frames, tmp_path, TriangulationConfig(), progress=False)
    check = result.stats["pose_check"]
    session = {f.name: k >= 12 for k, f in enumerate(frames)}
    # measured: 38 of the 43 across the halves
    across = [p for p in check["inconsistent_pairs"]
              if session[p["images"][0]] != session[p["images"][1]]]
    assert len(across) >= 20 and len(across) >= 0.8 * check["num_inconsistent_pairs"]
    for pair in across:
        assert pair["model_inliers"] >= 0.5 * pair["matches"] > pair["pose_inliers"]
    # every group lies within one session (measured: 11 and 10 frames, and 2 weakly linked)
    assert len(check["groups"]) >= 2 and check["group_sizes"][0] >= 8
    assert all(len({session[n] for n in g}) == 1 for g in check["groups"])
    assert "the given poses contradict the images" in caplog.text
    assert check["groups"][0][0] in caplog.text and check["groups"][1][0] in caplog.text


def test_triangulation_is_deterministic(triangulated: TriangulationResult,
                                        baseline: SiftPnPLocalizer) -> None:
    # the baseline's build triangulated the same frames again, in another folder
    again = baseline.triangulation
    assert again.stats["num_points"] == triangulated.stats["num_points"]
    assert np.array_equal(again.points.xyz, triangulated.points.xyz)
    assert np.array_equal(again.points.rgb, triangulated.points.rgb)


# -- the SIFT + PnP baseline ----------------------------------------------------------------------


def test_baseline_localizes_the_queries(baseline: SiftPnPLocalizer, room) -> None:
    t0 = time.perf_counter()
    rows, summary = evaluate_sift_pnp(baseline, room.split("test"), progress=False)
    wall_ms = 1e3 * (time.perf_counter() - t0)
    assert len(rows) == summary["num_queries"] == 6
    assert all(r["success"] and r["reason"] == "" for r in rows)
    sparse = summary["sparse"]
    assert sparse["success_rate"] == 1.0 and "dense" not in summary
    assert sparse["median_translation_error"] < 0.01  # measured 1.3 mm
    assert sparse["median_rotation_error_deg"] < 1.0  # measured 0.057 deg
    assert max(r["sparse_rotation_error_deg"] for r in rows) < 1.0
    assert sparse["recall"]["5cm_5deg"] == 1.0
    assert min(r["sparse_inliers"] for r in rows) >= SiftPnPConfig().min_inliers
    assert all(r["sparse_matches"] >= r["sparse_inliers"] for r in rows)
    # the three stages the baseline has ran for every query and took time, the others (the
    # detector, the dense stage, verification) did not run; the stages are disjoint parts
    # of the query's total, and the totals parts of the evaluation's wall time (measured: the
    # smallest stage time 4.2 ms (PnP), each total about 1 s, 6.9 s of wall time for the six)
    ran = ("feature_extraction", "sparse_matching", "sparse_pnp")
    for r in rows:
        assert all(math.isfinite(r[f"ms_{key}"]) and r[f"ms_{key}"] > 0.0 for key in ran), r
        assert all(r[f"ms_{key}"] == 0.0 for key in TIMING_KEYS[:-1] if key not in ran), r
        assert sum(r[f"ms_{key}"] for key in ran) <= r["ms_total"] + 1e-6, r
    assert all(summary["timing_ms"][key] > 0.0 for key in (*ran, "total")), summary
    assert sum(r["ms_total"] for r in rows) <= wall_ms


def test_localize_returns_the_localizer_result_shape(baseline: SiftPnPLocalizer, room) -> None:
    query = room.split("test")[0]
    result = baseline.localize(query.image_path, query.camera)
    assert isinstance(result, LocalizationResult) and result.dense is None
    assert result.success and result.w2c.shape == (4, 4)
    assert set(result.timing_ms) == set(TIMING_KEYS)
    assert result.timing_ms["total"] >= result.timing_ms["sparse_matching"] > 0.0
    sparse = result.sparse
    assert len(sparse.match_keypoints) == len(sparse.match_landmarks) == len(sparse.similarities)
    assert np.isin(sparse.match_landmarks, list(baseline.triangulation.reconstruction.points3D)
                   ).all()
    assert len(sparse.pose.info["retrieved"]) == SiftPnPConfig().retrieval_top_k
    scores = sparse.keypoints.scores.numpy()
    assert np.all(np.diff(scores) <= 0)  # keypoints by descending SIFT scale
    d = result.to_dict()
    assert d["success"] and d["sparse"]["num_inliers"] == sparse.pose.num_inliers
    again = baseline.localize(query.image_path, query.camera)  # seeded RANSAC
    assert np.array_equal(again.w2c, result.w2c)


def test_baseline_reloads_from_its_folder(baseline: SiftPnPLocalizer, baseline_dir: Path,
                                          room) -> None:
    train = room.split("train")
    loaded = SiftPnPLocalizer.load(train, baseline_dir, SiftPnPConfig())
    assert loaded.num_points == baseline.num_points
    assert np.array_equal(np.sort(loaded.triangulation.points.xyz, axis=0),
                          np.sort(baseline.triangulation.points.xyz, axis=0))
    assert loaded.triangulation.stats == baseline.triangulation.stats
    for query in room.split("test")[:2]:
        a = baseline.localize(query.image_path, query.camera)
        b = loaded.localize(query.image_path, query.camera)
        assert a.success and np.array_equal(a.w2c, b.w2c)
    stamp = (baseline_dir / "baseline.json").stat().st_mtime_ns
    opened = SiftPnPLocalizer.open(train, baseline_dir, SiftPnPConfig(), progress=False)
    assert opened.num_points == baseline.num_points  # reused, not rebuilt
    assert (baseline_dir / "baseline.json").stat().st_mtime_ns == stamp
    with pytest.raises(ValueError, match="built with another config"):
        SiftPnPLocalizer.load(train, baseline_dir, SiftPnPConfig(min_inliers=30))
    with pytest.raises(ValueError, match="other mapping frames"):
        SiftPnPLocalizer.load(train[1:], baseline_dir, SiftPnPConfig())
    with pytest.raises(FileNotFoundError, match="no complete SIFT"):
        SiftPnPLocalizer.load(train, baseline_dir / "missing", SiftPnPConfig())


def test_baseline_loads_while_another_process_holds_its_database(
        baseline: SiftPnPLocalizer, baseline_dir: Path, room) -> None:
    """Ray actors load the same baseline at once, and opening a COLMAP database takes
    SQLite's lock: a process holding it for 0.5 s (a real exclusive lock) delays the load,
    which retries, instead of failing with "No registered database factory succeeded"."""
    import subprocess
    import sys

    db_path = str(baseline.triangulation.database_path)
    holder = subprocess.Popen([sys.executable, "-c", (
        "import sqlite3, sys, time\n"
        "con = sqlite3.connect(sys.argv[1], isolation_level=None)\n"
        "con.execute('BEGIN EXCLUSIVE'); print('locked', flush=True)\n"
        "time.sleep(0.5); con.execute('COMMIT')\n"), db_path],
        stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout is not None and holder.stdout.readline().strip() == "locked"
        loaded = SiftPnPLocalizer.load(room.split("train"), baseline_dir, SiftPnPConfig())
    finally:
        holder.wait(timeout=30)
    assert loaded.num_points == baseline.num_points


def test_blank_and_noise_images_fail_with_a_reason(baseline: SiftPnPLocalizer, room) -> None:
    cam = room.split("test")[0].camera
    grey = np.full((cam.height, cam.width, 3), 128, dtype=np.uint8)
    result = baseline.localize(grey, cam)
    assert not result.success and result.w2c is None and result.sparse.pose.w2c is None
    assert "SIFT features" in result.reason
    noise = np.random.default_rng(0).integers(0, 256, (cam.height, cam.width, 3), np.uint8)
    result = baseline.localize(noise, cam)
    assert not result.success and result.w2c is None and result.reason
    with pytest.raises(ValueError, match="query image is 320x240"):
        baseline.localize(grey, cam.rescaled(160, 120))


# -- real data --------------------------------------------------------------------------------


def _temple_ring() -> Path:
    root = realdata_dir() / "temple-ring"
    if not root.is_dir():
        pytest.skip(f"real data not found: {root} (set STDLOC_REALDATA_DIR)")
    return root


def _is_upper_half(name: str) -> bool:
    """The gantry's positive-latitude images, templeR0032-0047."""
    return int(name[len("templeR"):-len(".png")]) > 31


def test_temple_ring_points_lie_in_the_object_box(tmp_path: Path) -> None:
    from stdloc.data import load_dataset

    train = load_dataset(_temple_ring()).split("train")
    assert len(train) == 38
    result = triangulate_frames(train, tmp_path, TriangulationConfig(), progress=False)
    xyz = result.points.xyz
    lo, hi = TEMPLE_BOX

    def inside(margin: float) -> float:
        return float(((xyz >= lo - margin) & (xyz <= hi + margin)).all(axis=1).mean())

    assert len(xyz) > 8000  # measured 9,890
    assert inside(0.01) >= 0.95  # measured 0.987
    assert inside(0.03) >= 0.97  # measured 0.991
    assert result.stats["mean_reprojection_error_px"] < 0.6  # measured 0.37
    # the corrected images agree with their poses: one group, no pair contradicts them
    check = result.stats["pose_check"]
    assert check["num_inconsistent_pairs"] == 0 and check["rotated_images"] == {}
    assert check["group_sizes"] == [38] and check["groups"] == []


def test_temple_ring_rotated_images_are_named_with_their_rotation(tmp_path: Path,
                                                                   caplog) -> None:
    """The defect the first copy of temple-ring had: its upper half stored rotated by 180
    degrees with right poses. The pose check names exactly those images and the rotation."""
    from PIL import Image

    from stdloc.data import load_dataset

    src = _temple_ring()
    copy = tmp_path / "temple-ring"
    (copy / "images").mkdir(parents=True)
    for name in ("sparse", "train.txt", "test.txt"):
        (copy / name).symlink_to(src / name)
    for image in sorted((src / "images").iterdir()):
        if _is_upper_half(image.name):
            Image.open(image).rotate(180).save(copy / "images" / image.name)
        else:
            (copy / "images" / image.name).symlink_to(image)
    train = load_dataset(copy).split("train")
    with caplog.at_level("WARNING", logger="stdloc.mapping.pose_check"):
        result = triangulate_frames(train, tmp_path / "work", TriangulationConfig(),
                                    progress=False)
    check = result.stats["pose_check"]
    rotated = sorted(f.name for f in train if _is_upper_half(f.name))
    assert len(rotated) == 13
    assert check["num_inconsistent_pairs"] >= 10  # measured 29
    assert check["rotated_images"] == dict.fromkeys(rotated, 180)
    assert "fit their poses once rotated by 180 degrees clockwise" in caplog.text
    assert rotated[0] in caplog.text


# -- wired into stdloc map / stdloc evaluate ------------------------------------------------------


def test_cli_evaluates_the_baseline(room, tmp_path: Path) -> None:
    from stdloc.cli import main

    out = tmp_path / "eval"
    assert main(["evaluate", str(tmp_path / "work"), str(room.root), "--method", "sift-pnp",
                 "--output", str(out), "--no-progress", "--report"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["method"] == "sift-pnp" and summary["num_queries"] == ROOM.num_test
    assert summary["sparse"]["success_rate"] == 1.0
    assert summary["sparse"]["median_translation_error"] < 0.01
    assert "dense" not in summary
    # the baseline's report: its tables and the three charts (no stdloc query panels)
    html = (out / "report" / "report.html").read_text()
    pngs = sorted(p.name for p in (out / "report").glob("fig_*.png"))
    assert pngs == ["fig_01_cumulative-error-distribution.png", "fig_02_error-histograms.png",
                    "fig_03_mapping-and-query-cameras-from-above.png"]
    assert "by sift-pnp" in html and "<td>sparse</td>" in html and "<td>dense</td>" not in html


def test_mapping_without_points_triangulates_them(room, tmp_path: Path) -> None:
    """init='auto' on posed images without points: triangulated, recorded in map.json."""
    import dataclasses

    from stdloc.mapping.config import get_preset
    from stdloc.mapping.train import train_gaussians

    bare = dataclasses.replace(room, points=None)
    cfg = get_preset("cpu-quick", steps=3, longest_edge=80, checkpoint_every=0)
    map_dir = train_gaussians(bare, tmp_path / "map", cfg, progress=False)
    meta = json.loads((map_dir / "map.json").read_text())
    init = meta["stages"]["gaussians"]["metrics"]["init"]
    assert init["method"] == "triangulate" and init["num_points"] > 1000
    assert init["triangulation"]["mean_reprojection_error_px"] < 1.0
    assert meta["stages"]["gaussians"]["config"]["init"] == "auto"
    with pytest.raises(ValueError, match="has no point cloud"):
        train_gaussians(bare, tmp_path / "map2", dataclasses.replace(cfg, init="dataset"),
                        progress=False)
