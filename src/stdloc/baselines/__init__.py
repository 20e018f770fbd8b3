"""Baselines that stdloc is compared with, built on the same data records and evaluation.

* :mod:`stdloc.baselines.sift_pnp`: the classic structure-based pipeline (hloc style): SIFT
  points triangulated with the known mapping poses, vocabulary-free retrieval by SIFT match
  counts, 2D-3D matches through the mapping keypoints, PnP-RANSAC (pycolmap).
"""

from stdloc.baselines.sift_pnp import SiftPnPConfig, SiftPnPLocalizer, evaluate_sift_pnp

__all__ = ["SiftPnPConfig", "SiftPnPLocalizer", "evaluate_sift_pnp"]
