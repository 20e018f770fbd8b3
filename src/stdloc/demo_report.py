"""The pictures of ``stdloc demo``'s report (``OUTPUT/report/report.html``).

For one query (the first whose dense stage refined the pose) the report shows

1. the scene-specific detector's keypoints on the query;
2. the sparse matches: query keypoints (left) and their landmarks projected into the map
   rendered at the sparse pose (right); PnP inliers green, outliers red;
3. the query's dense feature map next to the feature map rendered at the final pose, both
   through one joint PCA to RGB (the same feature has the same colour in both);
4. the query blended (checkerboard) with the colour rendered at the final pose;

and, for all queries, the recall-vs-threshold curves of both stages at paired thresholds
(x cm, x deg).
"""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from stdloc.data.frames import Frame
from stdloc.evaluate import recall_curve
from stdloc.geometry import project_points
from stdloc.localize import LocalizationResult, Localizer, load_image
from stdloc.render import render
from stdloc.report import (
    ReportFigure,
    blend,
    draw_keypoints,
    draw_matches,
    line_plot,
    pca_rgb,
    write_report,
)

__all__ = ["write_demo_report"]

log = logging.getLogger(__name__)

_SCALE = 3  # the demo images are 160x120: show them 3x


def _pick_query(localizer: Localizer, queries: Sequence[Frame]
                ) -> tuple[Frame, LocalizationResult]:
    """The first query whose dense stage refined the pose (else the first query)."""
    first = None
    for frame in queries:
        result = localizer.localize(frame.image_path, frame.camera)
        first = first or (frame, result)
        if result.success and result.dense is not None and result.dense.refined:
            return frame, result
    assert first is not None
    return first


@torch.no_grad()
def _query_figures(localizer: Localizer, frame: Frame,
                   result: LocalizationResult) -> list[ReportFigure]:
    image = load_image(frame.image_path).numpy()
    figures = []
    sp = result.sparse
    if sp is None:  # tracking mode: no sparse stage to draw
        return figures
    sparse_cam = frame.camera.with_longest_edge(
        localizer.config.sparse_longest_edge or localizer.map_longest_edge
        or max(frame.camera.width, frame.camera.height))
    to_image = frame.camera.width / sparse_cam.width
    figures.append(ReportFigure(
        "Scene-specific detector keypoints",
        draw_keypoints(image, sp.keypoints.xy.numpy() * to_image, scale=_SCALE),
        f"{len(sp.keypoints)} keypoints (NMS + top-k) on query {frame.name}"))
    if sp.pose.w2c is None:
        return figures
    cam = sparse_cam.with_pose(sp.pose.w2c)
    rendered = render(localizer.gaussians, cam, render_features=False)
    lm_xyz = localizer.landmarks.positions[sp.match_landmarks].astype(np.float64)
    uv, _ = project_points(lm_xyz, cam.K, cam.w2c)
    figures.append(ReportFigure(
        "Sparse matches (query | map rendered at the sparse pose)",
        draw_matches(image, rendered.rgb.clamp(0, 1).numpy(),
                     sp.keypoints.xy[sp.match_keypoints].numpy() * to_image, uv * to_image,
                     sp.pose.inliers, scale=_SCALE),
        f"{len(sp.match_landmarks)} keypoint-landmark matches, {sp.pose.num_inliers} PnP "
        "inliers (green); landmarks drawn at their projection with the sparse pose"))
    fine = localizer.config.dense.fine_longest_edge if localizer.config.dense else None
    if not (fine and localizer.config.upsample_fine):
        fine = min(fine or 10**9, max(frame.camera.width, frame.camera.height))
    qdesc, _, fcam = localizer.query_features(frame.image_path, frame.camera, fine)
    final = render(localizer.gaussians, fcam.with_pose(result.w2c))
    q_rgb, r_rgb = pca_rgb([qdesc.permute(1, 2, 0).numpy(), final.features.numpy()],
                           [None, (final.alpha > 0.5).numpy()])
    figures.append(ReportFigure(
        "Query feature map | feature map rendered at the final pose (joint PCA)",
        np.concatenate([np.repeat(np.repeat(m, _SCALE, 0), _SCALE, 1)
                        for m in (q_rgb, r_rgb)], axis=1),
        "the same feature has the same colour in both; black: pixels the map does not cover"))
    final_rgb = final.rgb.clamp(0, 1).numpy()
    if final_rgb.shape != image.shape:
        final_rgb = render(localizer.gaussians, frame.camera.with_pose(result.w2c),
                           render_features=False).rgb.clamp(0, 1).numpy()
    figures.append(ReportFigure(
        "Query blended with the map rendered at the final pose",
        np.repeat(np.repeat(blend(image, final_rgb), _SCALE, 0), _SCALE, 1),
        "checkerboard of query and render tiles: edges continue across tiles when the pose "
        "is right"))
    return figures


def _recall_figure(rows: Sequence[Mapping[str, Any]]) -> ReportFigure:
    x = np.linspace(0.0, 10.0, 101)
    curves = {}
    for stage in ("sparse", "dense"):
        key_r, key_t = f"{stage}_rotation_error_deg", f"{stage}_translation_error"
        if rows and key_r in rows[0]:
            curves[stage] = (x, recall_curve([r.get(key_r, np.inf) for r in rows],
                                             [r.get(key_t, np.inf) for r in rows],
                                             x / 100.0, x))
    return ReportFigure("Recall vs threshold",
                        line_plot(curves, xlabel="threshold (cm and deg)", ylabel="recall",
                                  title="queries localized within (x cm, x deg)"),
                        f"{len(rows)} queries")


def write_demo_report(out_dir: Path, localizer: Localizer, queries: Sequence[Frame],
                      rows: Sequence[Mapping[str, Any]], summary: Mapping[str, Any],
                      mapping: Mapping[str, Any]) -> Path:
    """Write ``out_dir/report.html`` and its PNGs; returns the HTML path."""
    frame, result = _pick_query(localizer, queries)
    figures = _query_figures(localizer, frame, result) + [_recall_figure(rows)]
    table = []
    for stage in ("sparse", "dense"):
        if stage in summary:
            s = summary[stage]
            table.append({"stage": stage,
                          "median translation (cm)": 100 * s["median_translation_error"],
                          "median rotation (deg)": s["median_rotation_error_deg"],
                          **{f"recall {k}": s["recall"][k] for k in s["recall"]}})
    timing = [{"module": k, "median ms": v} for k, v in summary["timing_ms"].items()]
    intro = (f"Synthetic room: {mapping['num_gaussians']} Feature Gaussians (query PSNR "
             f"{mapping['query_psnr_db']:.2f} dB, feature cosine "
             f"{mapping['query_feature_cosine']:.3f}), {mapping['num_landmarks']} landmarks; "
             f"{summary['num_queries']} queries localized sparse-to-dense.")
    path = write_report(out_dir, "stdloc demo", figures,
                        {"Localization": table, "Per-module time": timing}, intro)
    log.info("report written to %s", path)
    return path
