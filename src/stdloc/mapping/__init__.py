"""Mapping: the three stages of ``stdloc map`` (Feature Gaussians, landmarks, detector).

Stage 1 (:mod:`~stdloc.mapping.train`) trains the Feature Gaussians, densified by a
:class:`~stdloc.mapping.strategy.DensificationStrategy`; :mod:`~stdloc.mapping.pipeline`
runs all three stages (:func:`~stdloc.mapping.pipeline.build_map`).

Example::

    from stdloc.mapping import get_preset, train_gaussians_from_dir
    from stdloc.mapdir import load_map

    train_gaussians_from_dir("data/room", "maps/room", get_preset("cpu-quick"))
    m = load_map("maps/room")     # map.json checked, gaussians.ply loaded
    m.stage("gaussians")["metrics"]["query_psnr"]
"""

from stdloc.mapping.config import (
    PRESETS,
    RUNTIME_FIELDS,
    GaussianTrainConfig,
    available_presets,
    get_preset,
)
from stdloc.mapping.densify import (
    DensifyReport,
    DensifyStats,
    TrainableGaussians,
    densify_and_prune,
    reset_opacity,
)
from stdloc.mapping.losses import feature_gs_loss, psnr, ssim
from stdloc.mapping.strategy import (
    DefaultDensification,
    DensificationStrategy,
    NoDensification,
    StepInfo,
)
from stdloc.mapping.train import (
    evaluate_gaussians,
    train_gaussians,
    train_gaussians_from_dir,
)

__all__ = [
    "PRESETS",
    "RUNTIME_FIELDS",
    "DefaultDensification",
    "DensificationStrategy",
    "DensifyReport",
    "DensifyStats",
    "GaussianTrainConfig",
    "NoDensification",
    "StepInfo",
    "TrainableGaussians",
    "available_presets",
    "densify_and_prune",
    "evaluate_gaussians",
    "feature_gs_loss",
    "get_preset",
    "psnr",
    "reset_opacity",
    "ssim",
    "train_gaussians",
    "train_gaussians_from_dir",
]
