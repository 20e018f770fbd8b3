"""The real temple-ring (corrected copy): accuracy and rejection on a CPU-preset map.

The map is ``cpu-quick`` at 160 px (``conftest.temple_map``, about 3.5 min on two cores).
The bounds keep a margin of 2x over the values measured here, and the recall bound one
query below it, so that another CPU's rounding passes while a regression toward the old
copy's state (16 images upside down: 4 of 9 queries centimetres off) fails.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from stdloc.paths import realdata_dir


def test_temple_ring_queries_localize(temple_map: Path, temple_ring: Path) -> None:
    from stdloc.data import load_dataset
    from stdloc.evaluate import evaluate_queries
    from stdloc.localize import Localizer

    queries = load_dataset(temple_ring).split("test")
    assert len(queries) == 9
    rows, summary = evaluate_queries(Localizer.from_map(temple_map), queries, progress=False)
    dense = summary["dense"]
    assert dense["success_rate"] == 1.0, [r["reason"] for r in rows if not r["success"]]
    # measured: dense median 3.4 mm / 0.351 deg; 8 of 9 queries within 7 mm / 0.75 deg, and
    # templeR0013 accepted 73 cm / 81 deg off (a view from across the near-symmetric temple:
    # a known false accept at this map's 160 px, docs/tuning.md)
    assert dense["median_translation_error"] < 0.008
    assert dense["median_rotation_error_deg"] < 0.8
    close = [r["name"] for r in rows
             if r["dense_translation_error"] < 0.01 and r["dense_rotation_error_deg"] < 1.0]
    assert len(close) >= 7, close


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
