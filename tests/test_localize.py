"""End-to-end localization on the demo's synthetic room: map -> sparse -> dense -> evaluate.

The session fixture ``small_map`` (conftest) builds all three mapping stages once with the
demo's ``cpu-quick`` preset (~4 min on two cores); the tests then localize the room's 20
held-out queries with the real ALIKE-T features, PoseLib and the native rasterizer. The
accuracy thresholds sit a little below the demo's acceptance values (sparse 95 % at
(5 cm, 5 deg), dense 90 % at (2 cm, 2 deg)) so that a different CPU's float rounding
cannot flip them.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from pathlib import Path

import numpy as np
import pytest

from conftest import SMALL_ROOM  # noqa: I001
from stdloc.cameras import Camera
from stdloc.cli import main
from stdloc.data import load_dataset
from stdloc.data.synthetic import SyntheticRoom
from stdloc.detector import load_detector
from stdloc.evaluate import evaluate_queries, write_evaluation
from stdloc.geometry import pose_errors
from stdloc.landmarks import load_landmarks
from stdloc.localize import TIMING_KEYS, Localizer, LocalizerConfig
from stdloc.mapdir import MapFormatError, load_map
from stdloc.paths import realdata_dir


@pytest.fixture(scope="module")
def evaluation(localizer: Localizer, queries):
    """``(rows, summary, wall_ms)``: the evaluation of the queries and its wall time."""
    t0 = time.perf_counter()
    rows, summary = evaluate_queries(localizer, queries, progress=False)
    return rows, summary, 1e3 * (time.perf_counter() - t0)


def test_map_has_all_stages_with_configs(small_map: Path) -> None:
    loaded = load_map(small_map, load_gaussians=False)
    for stage in ("gaussians", "landmarks", "detector", "photos"):
        record = loaded.stage(stage)
        assert record is not None and record["status"] == "complete", stage
        assert "config" in record
    lm = load_landmarks(small_map / "landmarks.npz", loaded.feature_dim)
    assert 100 < len(lm) == loaded.stage("landmarks")["num_landmarks"]
    assert np.allclose(np.linalg.norm(lm.features, axis=1), 1.0, atol=1e-5)
    det = load_detector(small_map / "detector.pt")
    assert det.config.in_dim == loaded.feature_dim
    assert not (small_map / "cache").exists()  # feature cache removed after the last stage


def test_rebuilding_a_complete_map_skips_every_stage(small_map: Path, small_room: Path,
                                                     tmp_path: Path) -> None:
    import shutil

    from conftest import small_map_config
    from stdloc.mapping.pipeline import build_map

    copy = tmp_path / "map"
    shutil.copytree(small_map, copy)
    before = {p.name: p.stat().st_mtime_ns for p in copy.iterdir()}
    build_map(load_dataset(small_room), copy, small_map_config(), progress=False)
    after = {p.name: p.stat().st_mtime_ns for p in copy.iterdir()}
    assert before == after


def test_sparse_and_dense_accuracy(evaluation) -> None:
    rows, summary, wall_ms = evaluation
    assert summary["num_queries"] == SMALL_ROOM.num_test
    sparse, dense = summary["sparse"], summary["dense"]
    assert sparse["recall"]["5cm_5deg"] >= 0.85, summary
    assert sparse["median_translation_error"] < 0.04, summary
    assert dense["recall"]["2cm_2deg"] >= 0.80, summary
    assert dense["recall"]["5cm_5deg"] >= 0.95, summary  # measured 1.0 (sparse 0.95)
    # the final poses (photo refinement): measured 0.22 cm / 0.095 deg (the paper's
    # pipeline: 1.12 cm / 0.273 deg; SIFT + PnP 0.33 cm / 0.118 deg)
    assert dense["median_translation_error"] < 0.005, summary
    assert dense["median_rotation_error_deg"] < 0.2, summary
    assert dense["recall"]["5cm_5deg"] >= sparse["recall"]["5cm_5deg"], summary
    assert dense["recall"]["2cm_2deg"] >= sparse["recall"]["2cm_2deg"], summary
    assert dense["median_rotation_error_deg"] <= sparse["median_rotation_error_deg"], summary
    # Both stages sit on the cpu-quick map's geometric noise floor (Gaussian centres scatter
    # ~2 cm about the surfaces after 1,000 steps), where their median translations agree to
    # about a millimetre; the dense stage is not allowed to be worse than that.
    assert (dense["median_translation_error"]
            <= sparse["median_translation_error"] + 0.002), summary

    # every stage that ran took time (measured: 10 ms at the least); with the photo
    # refinement accepted the dense stage does not run (its times are 0); the stages are
    # disjoint parts of the query's total, and the totals are parts of the evaluation's
    # wall time
    assert summary["timing_ms"].keys() == set(TIMING_KEYS) - {"routing"}  # chunked maps' only
    dense_keys = ("rasterization", "dense_matching", "dense_pnp")
    for row in rows:
        ran = [k for k in TIMING_KEYS[:-1] if k != "routing"
               and (k not in dense_keys or not row["photo_refined"])]
        parts = [row[f"ms_{key}"] for key in ran]
        assert all(math.isfinite(ms) and ms > 0.0 for ms in parts), row
        assert sum(row[f"ms_{key}"] for key in TIMING_KEYS[:-1]) <= row["ms_total"] + 1e-6, row
    assert sum(r["photo_refined"] for r in rows) >= 0.9 * len(rows), rows
    assert sum(row["ms_total"] for row in rows) <= wall_ms


def test_evaluation_files(evaluation, tmp_path: Path) -> None:
    rows, summary, _ = evaluation
    out = write_evaluation(tmp_path / "eval", rows, summary)
    loaded = json.loads((out / "summary.json").read_text())
    assert loaded["sparse"]["recall"].keys() == {"5m_10deg", "2m_5deg", "5cm_5deg",
                                                 "2cm_2deg"}
    lines = (out / "queries.csv").read_text().splitlines()
    assert len(lines) == 1 + len(rows) and lines[0].startswith("name,")


def test_query_at_another_resolution_localizes_as_well(localizer: Localizer, queries) -> None:
    """Render a query at 2x the map's resolution; K is given at that resolution."""
    room = SyntheticRoom.from_config(SMALL_ROOM)
    native, scaled = [], []
    for frame in queries[:4]:
        r = localizer.localize(frame.image_path, frame.camera)
        big = frame.camera.rescaled(2 * frame.camera.width, 2 * frame.camera.height)
        rgb, _ = room.render(big)
        r2 = localizer.localize(rgb, big)
        assert r.success and r2.success
        native.append(pose_errors(r.w2c, frame.camera.w2c))
        scaled.append(pose_errors(r2.w2c, frame.camera.w2c))
    native, scaled = np.array(native), np.array(scaled)
    assert np.median(scaled[:, 1]) < max(2 * np.median(native[:, 1]), 0.03), (native, scaled)
    assert np.median(scaled[:, 0]) < max(2 * np.median(native[:, 0]), 1.0), (native, scaled)


@pytest.mark.parametrize("kind", ["blank", "noise"])
def test_unlocalizable_query_is_a_failure_with_a_reason(localizer: Localizer, queries,
                                                        kind: str) -> None:
    cam = queries[0].camera
    rng = np.random.default_rng(0)
    image = (np.full((cam.height, cam.width, 3), 0.5, np.float32) if kind == "blank"
             else rng.random((cam.height, cam.width, 3), dtype=np.float32))
    result = localizer.localize(image, cam)
    assert not result.success and result.confidence == 0.0
    assert result.w2c is None
    assert result.reason.startswith(("sparse stage: ", "verification: "))
    assert len(result.reason) > 25
    d = result.to_dict()
    assert d["success"] is False and d["w2c"] is None and d["reason"] == result.reason


def _realdata_images() -> list[Path]:
    return sorted(p for p in realdata_dir().glob("*/images") if p.is_dir())


def test_no_false_positives_and_every_query_accepted(localizer: Localizer, queries,
                                                     small_room: Path,
                                                     tiny_synthetic_dataset: Path) -> None:
    """60 seeded images that no pose explains are all rejected; every true query passes.

    The negatives mix uniform and smooth noise, blank frames, photos of another synthetic
    room (and of the real scenes when ../shared/realdata is there) and mirrored photos of
    this room; they are the kinds that the 12-inlier rule of the PnP stage accepted.
    """
    from stdloc.rejection import negative_images, rejection_report

    foreign = [tiny_synthetic_dataset / "images", *_realdata_images()]
    negatives = negative_images(queries[0].camera, 60, seed=1, foreign=foreign,
                                own=[small_room / "images"])
    assert {n.kind for n in negatives} == {"noise", "smooth_noise", "blank", "foreign",
                                           "flipped"}
    report = rejection_report(localizer, negatives, queries[0].camera, queries)
    neg, pos = report["negatives"], report["positives"]
    assert neg["accepted"] == 0, neg["accepted_labels"]
    assert pos["accepted"] == pos["num"] == len(queries)
    # the verification margin separates the two sets with room to spare on both sides of
    # the threshold (VerifyConfig.min_margin = 0.15)
    assert neg["max_margin"] is None or neg["max_margin"] < 0.13, neg["max_margin"]
    assert pos["min_margin"] > 0.2, pos["min_margin"]
    confidences = [r["confidence"] for r in report["rows"] if r["role"] == "positive"]
    assert min(confidences) > 0.9


def test_image_camera_size_mismatch_is_an_error(localizer: Localizer, queries) -> None:
    frame = queries[0]
    wrong = frame.camera.rescaled(frame.camera.width * 2, frame.camera.height * 2)
    with pytest.raises(ValueError, match="query image"):
        localizer.localize(frame.image_path, wrong)


def test_sparse_only_config_has_no_dense_block(small_map: Path, queries) -> None:
    loc = Localizer.from_map(small_map, LocalizerConfig(dense=None))
    result = loc.localize(queries[0].image_path, queries[0].camera)
    assert result.dense is None and "dense" not in result.to_dict()
    assert result.timing_ms["rasterization"] == 0.0


def test_localizer_needs_a_complete_map(small_map: Path, tmp_path: Path) -> None:
    """Landmarks are required; the detector only for ``keypoints="scene"`` (without one,
    ``"auto"`` takes the extractor's keypoints)."""
    import shutil

    from stdloc.localize import SparseConfig

    partial = tmp_path / "map"
    shutil.copytree(small_map, partial)
    meta = json.loads((partial / "map.json").read_text())
    del meta["stages"]["detector"]
    (partial / "map.json").write_text(json.dumps(meta))
    assert Localizer.from_map(partial).detector is None
    scene_kp = LocalizerConfig(sparse=SparseConfig(keypoints="scene"))
    with pytest.raises(MapFormatError, match="stages.detector.*keypoints='scene'"):
        Localizer.from_map(partial, scene_kp)
    del meta["stages"]["landmarks"]
    (partial / "map.json").write_text(json.dumps(meta))
    with pytest.raises(MapFormatError, match="stages.landmarks"):
        Localizer.from_map(partial)


def test_cli_localize_with_intrinsics(small_map: Path, queries, tmp_path: Path,
                                      capsys: pytest.CaptureFixture[str]) -> None:
    frame = queries[1]
    c: Camera = frame.camera
    out = tmp_path / "poses.json"
    rc = main(["localize", str(small_map), str(frame.image_path), "--intrinsics",
               f"{c.fx},{c.fy},{c.cx},{c.cy}", "--output", str(out), "--iterations", "1"])
    assert rc == 0
    result = json.loads(out.read_text())[str(frame.image_path)]
    w2c = np.array(result["w2c"])
    rot, trans = pose_errors(w2c, c.w2c)
    assert rot < 1.0 and trans < 0.02  # measured 0.116 deg, 0.36 cm
    assert len(result["quaternion_wxyz"]) == 4 and math.isclose(
        np.linalg.norm(result["quaternion_wxyz"]), 1.0, rel_tol=1e-6)
    assert set(result["timing_ms"]) >= {"feature_extraction", "dense_pnp", "total"}
    assert result["num_inliers"] >= 12


def test_cli_localize_bad_intrinsics(small_map: Path, queries,
                                     caplog: pytest.LogCaptureFixture) -> None:
    rc = main(["localize", str(small_map), str(queries[0].image_path), "--intrinsics", "1,2"])
    assert rc == 2
    assert ("--intrinsics (fx,fy,cx,cy): expected 4 comma-separated numbers, got '1,2'"
            in caplog.text)


def test_photo_settings_from_the_command_line_and_recipes(small_map: Path, queries,
                                                         tmp_path: Path) -> None:
    """``--photo-set KEY=VALUE`` and a recipe's ``photos`` table set any PhotoConfig field
    (the nested ``ransac`` too); mistakes name what was wrong."""
    from stdloc.cli import build_parser
    from stdloc.cli.common import localizer_config
    from stdloc.localize.photos import PHOTO_RANSAC

    config = LocalizerConfig.from_options({"photos": {"num_photos": 3, "ransac": {
        "max_reproj_error": 2.0}}})
    assert config.photos is not None and config.photos.num_photos == 3
    assert config.photos.ransac == dataclasses.replace(PHOTO_RANSAC, max_reproj_error=2.0)
    assert LocalizerConfig.from_options({"photos": False}).photos is None
    args = build_parser().parse_args(["localize", "MAP", "q.png", "--intrinsics", "1,1,1,1",
                                      "--photo-set",
                                      "num_photos=3", "--photo-set",
                                      "ransac.max_reproj_error=2.0"])
    assert localizer_config(args).photos == config.photos
    with pytest.raises(ValueError, match=r"unknown PhotoConfig keys \['num_photo'\]"):
        LocalizerConfig.from_options({"photos": {"num_photo": 3}})
    with pytest.raises(ValueError, match="photos 'num_photos': expected a value like 5"):
        LocalizerConfig.from_options({"photos": {"num_photos": "three"}})
    with pytest.raises(ValueError, match="--no-photos turns off"):
        localizer_config(build_parser().parse_args(["localize", "MAP", "q.png", "--no-photos",
                                                    "--intrinsics", "1,1,1,1",
                                                    "--photo-set", "num_photos=3"]))
    frame = queries[1]
    c: Camera = frame.camera
    out = tmp_path / "poses.json"
    rc = main(["localize", str(small_map), str(frame.image_path), "--intrinsics",
               f"{c.fx},{c.fy},{c.cx},{c.cy}", "--output", str(out), "--photo-set",
               "num_photos=3"])
    assert rc == 0
    result = json.loads(out.read_text())[str(frame.image_path)]
    assert result["photo"]["success"] and len(result["photo"]["photos"]) == 3, result["photo"]


def test_cli_evaluate_writes_summary(small_map: Path, small_room: Path, tmp_path: Path) -> None:
    rc = main(["evaluate", str(small_map), str(small_room), "--output", str(tmp_path / "ev"),
               "--no-dense", "--no-photos", "--no-progress", "--report"])
    assert rc == 0
    summary = json.loads((tmp_path / "ev" / "summary.json").read_text())
    assert summary["num_queries"] == SMALL_ROOM.num_test and "dense" not in summary
    assert set(summary["timing_ms"]) == {"feature_extraction", "detector", "sparse_matching",
                                         "sparse_pnp", "verification", "total"}
    assert summary["sparse"]["success_rate"] == 1.0 and summary["scene_radius"] > 1.0
    # --report: the sparse-only run has the keypoint and match panels (no dense feature map,
    # the pose is the sparse one, so also the overlay) and the three charts
    html = (tmp_path / "ev" / "report" / "report.html").read_text()
    pngs = sorted(p.name for p in (tmp_path / "ev" / "report").glob("fig_*.png"))
    assert [n.split("_", 2)[2] for n in pngs] == [
        "scene-specific-detector-keypoints.png", "sparse-matches-query-map-rendered-at-the.png",
        "query-feature-map-feature-map-rendered-a.png",
        "query-blended-with-the-map-rendered-at-t.png",
        "cumulative-error-distribution.png", "error-histograms.png",
        "mapping-and-query-cameras-from-above.png"]
    assert all(name in html for name in pngs)
    assert f"{SMALL_ROOM.num_test} queries of {small_room}" in html


def test_demo_reuses_the_built_room_and_map(small_room: Path, small_map: Path,
                                            tmp_path: Path) -> None:
    """``stdloc demo`` on an output folder that already holds its room and map: it reuses
    both, localizes every query and writes summary.json, the evaluation and the report.
    The suite's map has a scene detector, which the demo's preset leaves out: the demo
    removes that stage (nothing is retrained) and localizes with the extractor's keypoints
    (``SparseConfig.keypoints="auto"``) as accurately as the detector's map does."""
    import shutil

    from stdloc.demo import DemoConfig, format_table, run_demo

    out = tmp_path / "demo"
    shutil.copytree(small_room, out / "data")
    shutil.copytree(small_map, out / "map")
    ply_mtime = (out / "map" / "gaussians.ply").stat().st_mtime_ns
    # the suite's map is cpu-quick's (the demo's default is cpu-fast: another preset's map
    # would be refused, not silently reused)
    summary = run_demo(DemoConfig(output=out, preset="cpu-quick", progress=False))
    assert (out / "map" / "gaussians.ply").stat().st_mtime_ns == ply_mtime  # not rebuilt
    assert not (out / "map" / "detector.pt").exists()
    assert "detector" not in json.loads((out / "map" / "map.json").read_text())["stages"]
    written = json.loads((out / "summary.json").read_text())
    assert set(written) >= {"dataset", "render", "mapping", "localization", "report", "config"}
    mapping = written["mapping"]
    assert mapping["query_psnr_db"] > 20 and mapping["query_feature_cosine"] > 0.7
    assert mapping["num_gaussians"] > 0 and mapping["train_seconds"] > 0
    loc = written["localization"]
    assert loc["num_queries"] == SMALL_ROOM.num_test and {"sparse", "dense"} <= set(loc)
    # the final poses with the extractor's keypoints (with the detector: 2.2 mm / 0.095 deg)
    assert loc["dense"]["recall"]["2cm_2deg"] >= 0.95  # measured 1.0
    assert loc["dense"]["median_translation_error"] < 0.005  # measured 2.1 mm
    assert written["mapping"]["detector_seconds"] == 0.0
    assert (out / "evaluation" / "queries.csv").is_file()
    html = (out / "report" / "report.html").read_text()
    pngs = sorted(p.name for p in (out / "report").glob("fig_*.png"))
    # four panels of one query, then the cumulative errors, histograms and cameras from above
    assert len(pngs) == 7 and all(name in html for name in pngs)
    assert pngs[-1] == "fig_07_mapping-and-query-cameras-from-above.png"
    table = format_table(summary)
    assert "sparse" in table and "final" in table and "5cm_5deg" in table


def test_should_stop_cancels_at_each_stage_boundary(localizer: Localizer, queries) -> None:
    """A caller's stop flag ends a localization at the next stage boundary, naming it; a
    flag that never fires changes nothing."""
    from stdloc.localize import LocalizationCancelledError

    frame = queries[0]
    reference = localizer.localize(frame.image_path, frame.camera)
    assert reference.success, reference.reason
    calls: list[int] = []
    same = localizer.localize(frame.image_path, frame.camera,
                              should_stop=lambda: calls.append(1) is not None)
    np.testing.assert_allclose(same.w2c, reference.w2c, atol=1e-9)
    # sparse stage, photo refinement, one check per dense iteration when the photo
    # refinement failed, verification
    assert reference.photo is not None
    iterations = 0 if reference.photo.success else localizer.config.dense.iterations
    assert len(calls) == 3 + iterations
    stages = []
    for stop_at in range(len(calls)):
        count = iter(range(len(calls)))
        with pytest.raises(LocalizationCancelledError) as err:
            localizer.localize(frame.image_path, frame.camera,
                               should_stop=lambda k=stop_at, c=count: next(c) == k)
        stages.append(err.value.stage)
    assert stages == (["the sparse stage", "the photo refinement"]
                      + [f"dense iteration {i + 1}" for i in range(iterations)]
                      + ["verification"])


def test_warm_up_runs_every_stage_on_a_rendered_view(localizer: Localizer, queries) -> None:
    """The warm-up localizes a view rendered from the map (full and tracking mode) and leaves
    the localizer's answers unchanged."""
    frame = queries[2]
    before = localizer.localize(frame.image_path, frame.camera)
    camera = localizer._warm_up_camera()
    assert max(camera.width, camera.height) == localizer.map_longest_edge
    assert localizer.warm_up() > 0
    after = localizer.localize(frame.image_path, frame.camera)
    assert before.success and after.success
    np.testing.assert_allclose(after.w2c, before.w2c, atol=1e-9)
