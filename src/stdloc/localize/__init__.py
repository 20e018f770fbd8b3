"""Localization: PnP (PoseLib), matching utilities, the sparse and the dense stage."""

from __future__ import annotations

from stdloc.localize.cancel import LocalizationCancelledError
from stdloc.localize.chunked import ChunkedLocalizer, open_localizer
from stdloc.localize.config import LocalizerConfig, RoutingConfig
from stdloc.localize.dense import (
    DENSE_INDOOR,
    DENSE_OUTDOOR,
    DENSE_PRESETS,
    DenseConfig,
    DenseIteration,
    DenseMatches,
    DenseResult,
    refine_dense,
)
from stdloc.localize.localizer import TIMING_KEYS, LocalizationResult, Localizer
from stdloc.localize.matching import (
    batched_mutual_nearest_neighbours,
    cosine_similarity,
    dual_softmax,
    mutual_nearest_neighbours,
    top1,
)
from stdloc.localize.pnp import (
    DENSE_RANSAC,
    SPARSE_RANSAC,
    PoseEstimate,
    RansacConfig,
    estimate_absolute_pose,
)
from stdloc.localize.query import LocalizationInputError, RoutedQuery, load_image
from stdloc.localize.sparse import SparseConfig, SparseResult, localize_sparse, match_landmarks

__all__ = [
    "DENSE_INDOOR",
    "DENSE_OUTDOOR",
    "DENSE_PRESETS",
    "DENSE_RANSAC",
    "SPARSE_RANSAC",
    "TIMING_KEYS",
    "ChunkedLocalizer",
    "DenseConfig",
    "DenseIteration",
    "DenseMatches",
    "DenseResult",
    "LocalizationCancelledError",
    "LocalizationInputError",
    "LocalizationResult",
    "Localizer",
    "LocalizerConfig",
    "PoseEstimate",
    "RansacConfig",
    "RoutedQuery",
    "RoutingConfig",
    "SparseConfig",
    "SparseResult",
    "batched_mutual_nearest_neighbours",
    "cosine_similarity",
    "dual_softmax",
    "estimate_absolute_pose",
    "load_image",
    "localize_sparse",
    "match_landmarks",
    "mutual_nearest_neighbours",
    "open_localizer",
    "refine_dense",
    "top1",
]
