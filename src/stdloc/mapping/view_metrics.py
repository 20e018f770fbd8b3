"""Metrics of trained Feature Gaussians: PSNR and feature cosine of rendered views.

:func:`evaluate_gaussians` renders views at their working resolution and compares them with
the images and the extracted features; :func:`map_metrics` gives the held-out and training
entries that ``map.json`` records for the ``gaussians`` stage.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

from stdloc.features.base import match_feature_resolution
from stdloc.gaussians import FeatureGaussians
from stdloc.mapping.config import GaussianTrainConfig
from stdloc.mapping.losses import feature_cosine, psnr
from stdloc.mapping.views import TrainView
from stdloc.render import render

__all__ = ["ALPHA_THRESHOLD", "evaluate_gaussians", "map_metrics"]

#: Train views whose PSNR is reported in the metrics (evenly spaced), to spot overfitting.
_TRAIN_EVAL_VIEWS = 10
#: Rendered alpha above which a pixel counts as covered by the map (``feature_cosine``).
ALPHA_THRESHOLD = 0.5


def _coverage(alpha: torch.Tensor, stride: int) -> torch.Tensor:
    """Alpha averaged over each feature pixel's footprint. # [H, W] -> # [h, w]"""
    if stride == 1:
        return alpha
    pooled = torch.nn.functional.avg_pool2d(alpha[None, None], stride, stride, ceil_mode=True)
    return pooled[0, 0]


@torch.no_grad()
def evaluate_gaussians(
    gaussians: FeatureGaussians,
    views: Sequence[TrainView],
    targets: Sequence[torch.Tensor],
    *,
    stride: int = 1,
    backend: str = "auto",
    background: Sequence[float] = (0.0, 0.0, 0.0),
    alpha_threshold: float = ALPHA_THRESHOLD,
    feature_decoder: torch.Tensor | None = None,
) -> dict[str, Any]:
    """Render views at their working resolution; PSNR and feature cosine against the images.

    PSNR uses the rendered colour clamped to [0, 1] (as 3DGS's evaluation) and is averaged
    over views. ``feature_cosine`` is the mean cosine similarity between rendered and extracted
    features over the pixels with rendered ``alpha > alpha_threshold`` (pixels the map
    covers), averaged over views; ``feature_cosine_all`` uses every pixel.

    Args:
        gaussians: the map.
        views: views to render.
        targets: their extracted features. # [h, w, D] each
        stride: the extractor's stride.
        backend: render backend.
        background: RGB background.
        alpha_threshold: coverage threshold of ``feature_cosine``.
        feature_decoder: the decoder of low-dimensional ``gaussians``
            (:func:`stdloc.render.render`). # [D, d]

    Returns:
        ``{"psnr", "feature_cosine", "feature_cosine_all", "num_views"}`` (None without views).
    """
    psnrs, cos_masked, cos_all = [], [], []
    for view, target in zip(views, targets, strict=True):
        out = render(gaussians, view.camera, backend=backend, background=background,
                     feature_decoder=feature_decoder)
        target = target.to(out.rgb.device)
        psnrs.append(float(psnr(out.rgb.clamp(0.0, 1.0), view.image_on(out.rgb.device))))
        feats = match_feature_resolution(out.features, stride, tuple(target.shape[:2]))
        mask = _coverage(out.alpha, stride) > alpha_threshold
        cos_masked.append(feature_cosine(feats, target, mask))
        cos_all.append(feature_cosine(feats, target))

    def mean(values: list[float]) -> float | None:
        finite = [v for v in values if math.isfinite(v)]
        return float(np.mean(finite)) if finite else None

    return {"psnr": mean(psnrs), "feature_cosine": mean(cos_masked),
            "feature_cosine_all": mean(cos_all), "num_views": len(psnrs)}


def map_metrics(gaussians: FeatureGaussians, views: Sequence[TrainView],
                targets: Sequence[torch.Tensor], test_views: Sequence[TrainView],
                test_targets: Sequence[torch.Tensor], stride: int,
                config: GaussianTrainConfig,
                feature_decoder: torch.Tensor | None = None) -> dict[str, Any]:
    """The quality entries of the stage's ``map.json`` metrics.

    Held-out (``query_*``) metrics over ``test_views``; training ones over at most
    :data:`_TRAIN_EVAL_VIEWS` evenly strided ``views`` (to spot overfitting).

    Args:
        gaussians: the trained map.
        views: the training views, and ``targets`` their features. # [h, w, D] each
        test_views: the held-out views, and ``test_targets`` their features.
        stride: the extractor's stride.
        config: the training config (render backend and background).
        feature_decoder: the decoder of low-dimensional ``gaussians``. # [D, d]
    """
    kw: dict[str, Any] = {"stride": stride, "backend": config.backend,
                          "background": config.background, "feature_decoder": feature_decoder}
    query = evaluate_gaussians(gaussians, test_views, test_targets, **kw)
    every = max(1, len(views) // _TRAIN_EVAL_VIEWS)
    train = evaluate_gaussians(gaussians, views[::every], targets[::every], **kw)
    return {
        "query_psnr": query["psnr"],
        "query_feature_cosine": query["feature_cosine"],
        "query_feature_cosine_all_pixels": query["feature_cosine_all"],
        "num_query_views": query["num_views"],
        "feature_cosine_alpha_threshold": ALPHA_THRESHOLD,
        "train_psnr": train["psnr"],
        "train_feature_cosine": train["feature_cosine"],
    }
