"""Reports of stdloc runs: image panels, matplotlib charts and the HTML page that holds them.

* :mod:`stdloc.report.images`: pictures as ``uint8`` arrays (keypoints, matches, joint-PCA
  feature colours, checkerboard blends).
* :mod:`stdloc.report.plots`: matplotlib figures of evaluation rows (cumulative errors, error
  histograms, cameras from above).
* :mod:`stdloc.report.page`: :class:`ReportFigure` and :func:`write_report`, the PNGs and the
  self-contained ``report.html``.
* :mod:`stdloc.report.evaluation`: the report of an evaluation
  (:func:`~stdloc.report.evaluation.write_evaluation_report`; imported on use, it needs the
  localizer).
"""

from stdloc.report.images import (
    INLIER_COLOR,
    MATCH_COLOR,
    OUTLIER_COLOR,
    blend,
    draw_keypoints,
    draw_matches,
    pca_rgb,
    to_uint8,
    upscale,
)
from stdloc.report.page import ReportFigure, figure_png, write_report

__all__ = ["INLIER_COLOR", "MATCH_COLOR", "OUTLIER_COLOR", "ReportFigure", "blend",
           "draw_keypoints", "draw_matches", "figure_png", "pca_rgb", "to_uint8", "upscale",
           "write_report"]
