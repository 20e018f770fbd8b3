"""Ablation of landmark sampling and detector (the paper's sampling/detector table).

Rows, on the synthetic demo room (sparse stage only, every query):

======  ==================  ==========================================================
row     sampling            keypoints
======  ==================  ==========================================================
1       FPS                 generic (the extractor's own score map, NMS + top-k)
2       FPS + M.O.          generic
3       RS                  generic
4       RS + M.O.           generic
5       RS                  scene-specific detector (trained on row 3's landmarks)
6       RS + M.O.           scene-specific detector (trained on row 4's landmarks)
======  ==================  ==========================================================

The Feature Gaussians are trained once (or reused from ``--map``); matching scores, training
features and query features are computed once and shared by all rows. Prints a table and
writes JSON::

    python benchmarks/ablation_sampling.py --json outputs/ablation_sampling.json

(builds the demo room and its Gaussians under ``--work`` if absent: ~3-4 min on 2 cores, then
~1 min per detector row).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import time
from pathlib import Path

import numpy as np
import torch

from stdloc.data import load_dataset
from stdloc.data.synthetic import SyntheticConfig, generate, is_complete
from stdloc.evaluate import stage_summary
from stdloc.features import create_extractor
from stdloc.geometry import pose_errors
from stdloc.landmarks import Landmarks
from stdloc.localize.sparse import SparseConfig, localize_sparse
from stdloc.mapdir import load_map
from stdloc.mapping.pipeline import get_map_preset
from stdloc.mapping.sample_landmarks import matching_scores, sample_landmarks
from stdloc.mapping.train import compute_feature_targets, load_views, train_gaussians
from stdloc.mapping.train_detector import detector_targets, train_detector

log = logging.getLogger("ablation")

ROWS = [
    ("FPS", "fps", False, "extractor"),
    ("FPS+M.O.", "fps", True, "extractor"),
    ("RS", "random", False, "extractor"),
    ("RS+M.O.", "random", True, "extractor"),
    ("RS", "random", False, "scene"),
    ("RS+M.O.", "random", True, "scene"),
]


def _ensure_map(work: Path, preset: str) -> tuple[Path, Path]:
    data, map_dir = work / "data", work / "map"
    if not is_complete(data, SyntheticConfig()):
        generate(data, SyntheticConfig())
    config = get_map_preset(preset)
    train_gaussians(load_dataset(data), map_dir, config.gaussians, progress=True)
    return data, map_dir


def _evaluate(landmarks: Landmarks, queries, query_feats, detector) -> dict:
    """Sparse localization of every query; the summary of stdloc.evaluate."""
    kp = "scene" if detector is not None else "extractor"
    feats = landmarks.features_tensor()
    rot, trans, ok = [], [], []
    for frame, (desc, scores) in zip(queries, query_feats, strict=True):
        res = localize_sparse(desc, 1, frame.camera, feats, landmarks.positions,
                              SparseConfig(keypoints=kp), detector=detector,
                              score_map=scores)
        r, t = (pose_errors(res.pose.w2c, frame.camera.w2c) if res.success
                else (np.inf, np.inf))
        rot.append(r)
        trans.append(t)
        ok.append(res.success)
    return stage_summary(rot, trans, ok)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--work", type=Path, default=Path("outputs/ablation"),
                   help="where the demo room and its Gaussians are (built if absent)")
    p.add_argument("--preset", default="cpu-quick")
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    torch.manual_seed(0)
    data, map_dir = _ensure_map(args.work, args.preset)
    config = get_map_preset(args.preset)
    loaded = load_map(map_dir)
    gaussians = loaded.gaussians
    extractor = create_extractor(loaded.extractor_name)
    scene = load_dataset(data)
    views = load_views(scene.split("train"), config.gaussians.longest_edge)
    targets = compute_feature_targets(extractor, views, progress=True)
    cameras = [v.camera for v in views]
    queries = scene.split("test")
    query_feats = []
    with torch.no_grad():
        for frame in queries:
            q = load_views([frame], None)[0]
            out = extractor(q.image.permute(2, 0, 1)[None])
            query_feats.append((out.descriptors[0], out.scores[0, 0]))
    t0 = time.perf_counter()
    scores, _, observed = matching_scores(gaussians, cameras, targets, extractor.stride,
                                          config.landmarks, progress=True)
    log.info("matching scores in %.1f s", time.perf_counter() - t0)
    results = []
    for name, anchors, mo, keypoints in ROWS:
        lm_cfg = dataclasses.replace(config.landmarks, anchor_sampling=anchors,
                                     matching_oriented=mo)
        landmarks = sample_landmarks(gaussians, scores, lm_cfg, observed)
        detector = None
        if keypoints == "scene":
            sizes = [tuple(t.shape[:2]) for t in targets]
            det_targets = detector_targets(gaussians, landmarks, cameras, sizes,
                                           extractor.stride, config.detector)
            detector, _ = train_detector(targets, det_targets, config.detector, progress=True)
        summary = _evaluate(landmarks, queries, query_feats, detector)
        row = {"sampling": name, "detector": "scene-specific" if detector else "generic",
               "num_landmarks": len(landmarks),
               "mean_landmark_score": float(np.mean(landmarks.scores)), **summary}
        results.append(row)
        log.info("%s / %s: %s", name, row["detector"], json.dumps(summary))
    header = (f"{'sampling':<10}{'detector':<16}{'landmarks':>10}{'mean score':>11}"
              f"{'med t cm':>10}{'med R deg':>10}{'5cm5deg':>9}{'2cm2deg':>9}{'5m10deg':>9}")
    print(header)
    for r in results:
        print(f"{r['sampling']:<10}{r['detector']:<16}{r['num_landmarks']:>10}"
              f"{r['mean_landmark_score']:>11.3f}{100 * r['median_translation_error']:>10.2f}"
              f"{r['median_rotation_error_deg']:>10.2f}{100 * r['recall']['5cm_5deg']:>8.0f}%"
              f"{100 * r['recall']['2cm_2deg']:>8.0f}%{100 * r['recall']['5m_10deg']:>8.0f}%")
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"rows": results, "num_queries": len(queries)},
                                        indent=2, default=float))


if __name__ == "__main__":
    main()
