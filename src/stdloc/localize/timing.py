"""The per-stage timing keys of a localization: the modules of the paper's appendix table."""

from __future__ import annotations

__all__ = ["DENSE_TIMING_KEYS", "TIMING_KEYS"]

#: Every stage of a query, in milliseconds (``total`` last).
TIMING_KEYS = ("feature_extraction", "detector", "sparse_matching", "sparse_pnp",
               "rasterization", "dense_matching", "dense_pnp", "photo_refinement", "verification",
               "routing", "total")
#: The dense stage's share of them (what :mod:`stdloc.localize.dense` times).
DENSE_TIMING_KEYS = TIMING_KEYS[4:7]
