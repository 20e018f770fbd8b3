"""The real temple-ring (corrected copy): accuracy and rejection on a CPU-preset map.

The map is ``cpu-quick`` at 160 px (``conftest.temple_map``, about 3.5 min on two cores).
The bounds keep a margin of about 2x over the values measured here (the photo refinement's
median bound, 0.5 mm, is near the SIFT + PnP baseline's 0.42 mm), and the count bounds one
query below them, so that another CPU's rounding passes while a regression toward the old
numbers or the old copy's state (16 images upside down: 4 of 9 queries centimetres off)
fails.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from stdloc.paths import realdata_dir


def test_temple_ring_queries_localize(temple_map: Path, temple_ring: Path) -> None:
    from stdloc.data import load_dataset
    from stdloc.evaluate import evaluate_queries
    from stdloc.localize import Localizer

    queries = load_dataset(temple_ring).split("test")
    assert len(queries) == 9
    localizer = Localizer.from_map(temple_map)
    rows, summary = evaluate_queries(localizer, queries, progress=False)
    final = summary["dense"]  # the final poses (after the photo refinement)
    assert final["success_rate"] == 1.0, [r["reason"] for r in rows if not r["success"]]
    # measured: median 0.28 mm / 0.028 deg, 8 of 9 within 0.6 mm / 0.06 deg and every query
    # within 1.2 mm / 0.12 deg (the SIFT + PnP baseline: 0.42 mm / 0.054 deg); templeR0013,
    # whose sparse pose comes from across the near-symmetric temple, is found by the photos
    # retrieved by descriptors
    assert final["median_translation_error"] < 0.0005, final
    assert final["median_rotation_error_deg"] < 0.06, final
    assert final["recall_relative"]["2pct_2deg"] == 1.0, final
    close = [r["name"] for r in rows
             if r["dense_translation_error"] < 0.001 and r["dense_rotation_error_deg"] < 0.1]
    assert len(close) >= 7, close
    assert all(r["photo_refined"] for r in rows), [r["photo_reason"] for r in rows]

    # the paper's pipeline on the same map (no photo refinement): measured 3.4 mm / 0.351 deg,
    # 8 of 9 queries within 7 mm / 0.75 deg and templeR0013 accepted 73 cm / 81 deg off
    localizer.config = dataclasses.replace(localizer.config, photos=None)
    _, paper = evaluate_queries(localizer, queries, progress=False)
    assert paper["dense"]["median_translation_error"] < 0.008, paper["dense"]
    assert final["median_translation_error"] < 0.25 * paper["dense"]["median_translation_error"]


def test_temple_ring_rejects_noise_and_foreign_photos(temple_map: Path, temple_ring: Path,
                                                      small_room: Path) -> None:
    """Noise, smooth noise, blank frames and photos of other scenes (the demo room and
    herz-jesus-p25) are all rejected; every temple query is accepted."""
    from stdloc.data import load_dataset
    from stdloc.localize import Localizer
    from stdloc.rejection import negative_images, rejection_report

    queries = load_dataset(temple_ring).split("test")
    foreign = [small_room / "images", *[p for p in realdata_dir().glob("*/images")
                                        if p.parent.name != "temple-ring"]]
    negatives = [n for n in negative_images(queries[0].camera, 40, seed=2, foreign=foreign)
                 if n.kind != "flipped"]
    assert {n.kind for n in negatives} == {"noise", "smooth_noise", "blank", "foreign"}
    report = rejection_report(Localizer.from_map(temple_map), negatives, queries[0].camera,
                              queries)
    neg, pos = report["negatives"], report["positives"]
    assert neg["accepted"] == 0, neg["accepted_labels"]
    assert pos["accepted"] == pos["num"] == 9
    # measured: negatives' largest margin 0.040; the queries' smallest 0.263 (0.173 with the
    # scalar native kernel, STDLOC_NATIVE_SIMD=0): both sides of the 0.15 threshold
    assert neg["max_margin"] is None or neg["max_margin"] < 0.13, neg["max_margin"]
    assert np.min(pos["margins"]) > 0.15


def test_a_noise_image_stops_where_no_temple_photo_sees_it(temple_map: Path,
                                                          temple_ring: Path) -> None:
    """None of the temple's photos shares matches with uniform noise (measured: at most 1 %
    of their typical count), so the query ends at the photos' gate, before the dense stage
    and verification render anything, even from the chance sparse pose noise can get (16 of
    2,048 correspondences on the 320-px fold maps)."""
    from stdloc.data import load_dataset
    from stdloc.localize import Localizer

    camera = load_dataset(temple_ring).split("test")[0].camera
    localizer = Localizer.from_map(temple_map)
    noise = np.random.default_rng(0).integers(0, 256, (camera.height, camera.width, 3),
                                              dtype=np.uint8)
    result = localizer.localize(noise, camera)
    assert not result.success and result.photo is not None and result.photo.unseen
    assert "no mapping photo sees the query" in result.reason, result.reason
    assert result.timing_ms["rasterization"] == result.timing_ms["verification"] == 0.0
