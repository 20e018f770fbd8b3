"""The report of an evaluation: tables, charts and one query's panels (``evaluate --report``).

:func:`write_evaluation_report` writes ``OUT/report.html`` with

* the localization summary (median errors and recalls per stage) and the per-module median
  milliseconds;
* for one query (the first whose dense stage refined the pose, else the first localized one),
  when a :class:`~stdloc.localize.Localizer` is given: the sparse stage's keypoints (the
  scene-specific detector's, or the extractor's on a map without one); the sparse matches
  between the query and the map rendered at the sparse pose (PnP inliers green, outliers
  red); the query's dense feature map next to the one rendered
  at the final pose (one joint PCA to RGB); the query blended (checkerboard) with the colour
  rendered at the final pose;
* the cumulative error distributions, the error histograms and a top-down plot of the
  mapping and query cameras (:mod:`stdloc.report.plots`).
"""

from __future__ import annotations

import logging
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from PIL import Image

from stdloc.cameras import Camera
from stdloc.data.frames import Frame
from stdloc.device import to_numpy
from stdloc.geometry import project_points
from stdloc.localize import LocalizationResult, Localizer, load_image
from stdloc.localize.sparse import keypoint_source
from stdloc.render import render
from stdloc.report.images import blend, draw_keypoints, draw_matches, pca_rgb, upscale
from stdloc.report.page import ReportFigure, write_report
from stdloc.report.plots import (
    cumulative_error_figure,
    error_histogram_figure,
    trajectory_figure,
)

__all__ = ["DISPLAY_LONGEST_EDGE", "evaluation_figures", "pick_query", "query_figures",
           "summary_tables", "write_evaluation_report"]

log = logging.getLogger(__name__)

#: Query panels are drawn at most this many pixels along the longer side (larger images are
#: shown smaller), and small images are enlarged by an integer factor towards it.
DISPLAY_LONGEST_EDGE = 640


def pick_query(rows: Sequence[Mapping[str, Any]]) -> str | None:
    """The name of the query the panels show: the first whose dense stage refined the pose,
    else the first localized, else the first (None without rows)."""
    for test in (lambda r: r.get("dense_refined"), lambda r: r.get("success"), lambda r: True):
        for r in rows:
            if test(r):
                return str(r["name"])
    return None


def _display(frame: Frame, image: np.ndarray) -> tuple[np.ndarray, Camera, int]:
    """The query image # [H, W, 3] and camera at display size, and the panels' enlargement."""
    cam = frame.camera
    longest = max(cam.width, cam.height)
    if longest > DISPLAY_LONGEST_EDGE:
        cam = cam.with_longest_edge(DISPLAY_LONGEST_EDGE)
    if (image.shape[1], image.shape[0]) != (cam.width, cam.height):
        pil = Image.fromarray(np.rint(image * 255).astype(np.uint8))
        image = np.asarray(pil.resize((cam.width, cam.height), Image.BILINEAR)) / 255.0
    return image, cam, max(1, DISPLAY_LONGEST_EDGE // max(cam.width, cam.height))


def _feature_camera(localizer: Localizer, camera: Camera) -> Camera:
    """The camera of the feature-map panel: the dense stage's fine size, else the map's."""
    if localizer.config.dense is not None:
        return localizer.dense_camera(camera)
    return camera.with_longest_edge(localizer.map_longest_edge or max(camera.width,
                                                                      camera.height))


@torch.no_grad()
def query_figures(localizer: Localizer, frame: Frame, result: LocalizationResult,
                  image: torch.Tensor | None = None) -> list[ReportFigure]:
    """The panels of one localized query (keypoints, sparse matches, feature maps, blend);
    fewer when a stage did not run or found no pose.

    ``image`` is the query as :func:`~stdloc.localize.load_image` reads ``frame.image_path``
    (read here when None). # [H, W, 3]
    """
    localizer = localizer.localizer_for(result)  # a chunked map's: the chunk that made it
    full = load_image(frame.image_path) if image is None else image
    image, cam, scale = _display(frame, to_numpy(full))
    sp = result.sparse
    if sp is None:  # tracking mode, or a chunk's routed photos: no sparse stage to draw
        return []
    sparse_w = frame.camera.with_longest_edge(
        localizer.config.sparse_longest_edge or localizer.map_longest_edge
        or max(frame.camera.width, frame.camera.height)).width
    to_display = cam.width / sparse_w
    source = keypoint_source(localizer.config.sparse, localizer.detector)
    figures = [ReportFigure(
        "Scene-specific detector keypoints" if source == "scene" else "Extractor keypoints",
        draw_keypoints(image, to_numpy(sp.keypoints.xy) * to_display, scale=scale),
        f"{len(sp.keypoints)} keypoints (NMS + top-k) on query {frame.name}")]
    if sp.pose.w2c is None:
        return figures
    sparse_cam = cam.with_pose(sp.pose.w2c)
    rendered = render(localizer.gaussians, sparse_cam, render_features=False)
    lm_xyz = localizer.landmarks.positions[sp.match_landmarks].astype(np.float64)
    uv, _ = project_points(lm_xyz, sparse_cam.K, sparse_cam.w2c)
    figures.append(ReportFigure(
        "Sparse matches (query | map rendered at the sparse pose)",
        draw_matches(image, to_numpy(rendered.rgb.clamp(0, 1)),
                     to_numpy(sp.keypoints.xy[sp.match_keypoints]) * to_display, uv,
                     sp.pose.inliers, scale=scale),
        f"{len(sp.match_landmarks)} keypoint-landmark matches, {sp.pose.num_inliers} PnP "
        "inliers (green); landmarks drawn at their projection with the sparse pose"))
    if not result.success:
        return figures
    fcam = _feature_camera(localizer, frame.camera)
    qdesc, _, fcam = localizer.query_features(full, frame.camera,
                                              max(fcam.width, fcam.height))
    final = render(localizer.gaussians, fcam.with_pose(result.w2c),
                   feature_decoder=localizer.feature_decoder)
    q_rgb, r_rgb = pca_rgb([to_numpy(qdesc.permute(1, 2, 0)), to_numpy(final.features)],
                           [None, to_numpy(final.alpha > 0.5)])
    fscale = max(1, DISPLAY_LONGEST_EDGE // max(fcam.width, fcam.height))
    figures.append(ReportFigure(
        "Query feature map | feature map rendered at the final pose (joint PCA)",
        np.concatenate([upscale(m, fscale) for m in (q_rgb, r_rgb)], axis=1),
        "the same feature has the same colour in both; black: pixels the map does not cover"))
    final_rgb = to_numpy(render(localizer.gaussians, cam.with_pose(result.w2c),
                                render_features=False).rgb.clamp(0, 1))
    figures.append(ReportFigure(
        "Query blended with the map rendered at the final pose",
        upscale(blend(image, final_rgb), scale),
        "checkerboard of query and render tiles: edges continue across tiles when the pose "
        "is right"))
    return figures


def evaluation_figures(rows: Sequence[Mapping[str, Any]], mapping_frames: Sequence[Frame],
                       query_frames: Sequence[Frame]) -> list[ReportFigure]:
    """The charts of all queries: cumulative errors, histograms, cameras from above.

    ``query_frames`` are matched to ``rows`` by name (rows of other frames are ignored).
    """
    by_name = {f.name: f for f in query_frames}
    kept = [r for r in rows if r["name"] in by_name]
    query_w2c = np.stack([by_name[r["name"]].camera.w2c for r in kept]) if kept else \
        np.zeros((0, 4, 4))
    mapping_w2c = (np.stack([f.camera.w2c for f in mapping_frames]) if mapping_frames
                   else np.zeros((0, 4, 4)))
    n_fail = sum(not r.get("success") for r in kept)
    return [
        ReportFigure("Cumulative error distribution", cumulative_error_figure(kept),
                     "fraction of all queries localized within each error (failed queries "
                     "never are); dotted: the recall thresholds"),
        ReportFigure("Error histograms", error_histogram_figure(kept),
                     "log-spaced bins shared by both stages; failed queries are counted in "
                     "the legend"),
        ReportFigure("Mapping and query cameras from above", trajectory_figure(
            mapping_w2c, query_w2c, kept),
            f"ground truth (rings) and estimates (dots coloured by translation error) of "
            f"{len(kept)} queries, {n_fail} failed (red crosses); grey: mapping cameras"),
    ]


def summary_tables(summary: Mapping[str, Any]) -> dict[str, list[dict[str, Any]]]:
    """The report's tables from an evaluation summary: per stage median errors (cm, deg),
    success rate and recalls; the median milliseconds per module."""
    table = []
    for stage in ("sparse", "dense"):
        if stage in summary:
            s = summary[stage]
            t = s["median_translation_error"]
            table.append({"stage": stage,
                          "median translation (cm)": None if t is None else 100 * t,
                          "median rotation (deg)": s["median_rotation_error_deg"],
                          "success rate": s["success_rate"],
                          **{f"recall {k}": s["recall"][k] for k in s["recall"]},
                          **{f"recall {k}": v for k, v in s.get("recall_relative", {}).items()}})
    timing = [{"module": k, "median ms": v} for k, v in summary.get("timing_ms", {}).items()]
    return {"Localization": table, "Per-module time": timing}


def write_evaluation_report(out_dir: str | os.PathLike[str], rows: Sequence[Mapping[str, Any]],
                            summary: Mapping[str, Any], mapping_frames: Sequence[Frame],
                            query_frames: Sequence[Frame], localizer: Localizer | None = None,
                            title: str = "stdloc evaluation", intro: str = "") -> Path:
    """Write ``out_dir/report.html`` and its PNGs (see the module docstring); returns the path.

    Args:
        out_dir: output folder.
        rows: the evaluation rows (:func:`stdloc.evaluate.evaluate_queries`).
        summary: their summary.
        mapping_frames: the frames the map was built from (drawn from above).
        query_frames: the queries (ground truth), matched to ``rows`` by name.
        localizer: when given, the picked query is localized again to draw its panels.
        title: page title.
        intro: text under the title.
    """
    figures: list[ReportFigure] = []
    name = pick_query(rows)
    frame = next((f for f in query_frames if f.name == name), None)
    if localizer is not None and frame is not None:
        image = load_image(frame.image_path)  # read once for the localizer and the panels
        result = localizer.localize(image, frame.camera)
        figures += query_figures(localizer, frame, result, image)
    figures += evaluation_figures(rows, mapping_frames, query_frames)
    path = write_report(out_dir, title, figures, summary_tables(summary), intro)
    log.info("report written to %s", path)
    return path
