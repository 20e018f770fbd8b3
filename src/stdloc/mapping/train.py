"""Feature Gaussian training: ``stdloc map`` stage 1 (paper Sec. 3.1, appendix A).

:func:`train_gaussians` turns a posed :class:`~stdloc.data.frames.Scene` with an SfM point
cloud into a map directory holding ``gaussians.ply`` and ``map.json``
(:mod:`stdloc.mapdir`); :func:`train_gaussians_from_dir` does the same from a dataset folder.

What happens, in order:

1. Train images (and at most 50 evenly spaced test images) are loaded once as uint8,
   resized to the working resolution (:attr:`GaussianTrainConfig.longest_edge`) with their
   K rescaled (:meth:`Camera.with_longest_edge`) and written to ``MAP_DIR/cache/images``
   (held on the host with ``cache_features=False``); each step reads its own view back and
   moves only that one to the training device (:mod:`stdloc.mapping.views`). The estimated
   peak memory is logged first, and a run that cannot fit is refused with advice.
2. The extractor's feature map of every image is computed once at that resolution and
   written as float16 to ``MAP_DIR/cache/`` (where a resumed run finds them; removed with
   the checkpoints unless ``keep_feature_cache``); training reads one map per step back from
   there, so memory does not grow with the number of views. With ``cache_features=False``
   they are kept in memory instead.
3. Gaussians are initialised from the initial points (:mod:`stdloc.mapping.initialize`:
   the dataset's SfM points, else points triangulated with the known poses, else random;
   :meth:`FeatureGaussians.from_point_cloud`, feature dimension = the extractor's).
4. Each step renders one training view (views in a random order, a new permutation per pass,
   as 3DGS) and minimises ``1.0 [(1 - 0.2) L1 + 0.2 D-SSIM](rgb) + 1.0 L1(features)``
   (:func:`~stdloc.mapping.losses.feature_gs_loss`) with Adam and the 3DGS schedules (with
   :attr:`GaussianTrainConfig.feature_dim` set, the rendered low-dimensional features are
   decoded first, :mod:`stdloc.mapping.decoder`, and the map stores decoded features). The
   Gaussians change only through the hooks of a densification strategy
   (:mod:`stdloc.mapping.strategy`; default: :class:`DefaultDensification`, 3DGS's
   densification and opacity resets at the config's steps, :mod:`stdloc.mapping.densify`).
   Unlike 3DGS, the Adam step of a densification step is taken before densifying (3DGS
   densifies first and so skips that step's update of the replaced tensors). Steps below
   :attr:`GaussianTrainConfig.coarse_until` train at the working resolution divided by
   :attr:`~GaussianTrainConfig.coarse_factor` (:func:`coarse_view`: K rescaled, the image and
   the targets area-resized), the rest at the working resolution.
5. Held-out (test split) views are rendered at the working resolution for the metrics
   (:mod:`stdloc.mapping.view_metrics`).
6. ``gaussians.ply`` is written (atomically), then ``map.json`` (atomically, last: its
   presence marks a complete map), then the checkpoints (and feature cache) are removed
   (:mod:`stdloc.mapping.gaussians_record`).

Determinism: one ``torch.Generator`` seeded with :attr:`GaussianTrainConfig.seed` drives the
feature initialisation, the view order and the split samples, so the same inputs and config
give byte-identical ``gaussians.ply`` on the same machine and torch thread count (the native
CPU rasterizer's backward assigns tiles to threads in a fixed order; a different thread count
may change the last bits of gradient sums).

Checkpoints (``MAP_DIR/checkpoints/step_XXXXXXX.pt``, every
:attr:`GaussianTrainConfig.checkpoint_every` steps, written atomically, only the latest kept)
hold the parameters, the Adam state, the strategy's state (densification statistics), the
generator state, the remaining view order, the step and the config
(:mod:`stdloc.mapping.checkpoint`). Running the same call again on a map directory
with a checkpoint resumes from it and ends with the same Gaussians as an uninterrupted run; a
checkpoint written with a different config (other than :data:`RUNTIME_FIELDS`) or strategy is
an error. Running it on a complete map with the same config and strategy returns at once.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from stdloc.cameras import Camera
from stdloc.data.frames import Scene
from stdloc.features import DenseExtractor, create_extractor
from stdloc.features.base import match_feature_resolution
from stdloc.gaussians import FeatureGaussians
from stdloc.heap import retained_heap
from stdloc.mapdir import CACHE_DIR
from stdloc.mapping.checkpoint import (
    CHECKPOINT_FORMAT,
    TrainState,
    latest_checkpoint,
    load_checkpoint,
    save_checkpoint,
    scene_key,
)
from stdloc.mapping.config import DEFAULT_PRESET, GaussianTrainConfig, get_preset, learning_rates
from stdloc.mapping.decoder import FeatureDecoder
from stdloc.mapping.densify import TrainableGaussians
from stdloc.mapping.gaussians_record import existing_result, scene_fingerprint, write_map
from stdloc.mapping.initialize import initial_points
from stdloc.mapping.losses import feature_gs_loss, psnr
from stdloc.mapping.strategy import DefaultDensification, DensificationStrategy, StepInfo
from stdloc.mapping.view_metrics import evaluate_gaussians, map_metrics
from stdloc.mapping.views import (
    TrainView,
    check_memory,
    compute_feature_targets,
    evenly_spaced,
    load_views,
    mapping_memory,
    masked_prediction,
)
from stdloc.progress import progress_bar
from stdloc.render import render
from stdloc.tensor_ops import area_resize

__all__ = [
    "CHECKPOINT_FORMAT",
    "TrainView",
    "camera_extent",
    "compute_feature_targets",
    "evaluate_gaussians",
    "learning_rates",
    "masked_prediction",
    "load_views",
    "scene_fingerprint",
    "train_gaussians",
    "train_gaussians_from_dir",
]

logger = logging.getLogger(__name__)

#: The ``torch.profiler`` regions of one training step (``benchmarks/step_profile.py``).
STEP_REGIONS = ("train.losses", "train.backward", "train.adam", "train.densify")
_region = torch.profiler.record_function

#: Held-out views the metrics render at most (evenly spaced): bounded time and memory on
#: scenes with thousands of test images.
_QUERY_EVAL_VIEWS = 50

StepCallback = Callable[[int, TrainableGaussians], None]


# -- scene-level quantities -----------------------------------------------------------------------


def camera_extent(cameras: Sequence[Camera]) -> tuple[np.ndarray, float]:
    """3DGS's ``getNerfppNorm``: camera centre mean and 1.1 x the largest distance to it.

    Returns:
        ``(center [3], radius)``; the radius is the ``extent`` of the densification rules and
        the scale of the means' learning rate.
    """
    centers = np.stack([c.center for c in cameras])  # [V, 3]
    center = centers.mean(axis=0)
    radius = 1.1 * float(np.linalg.norm(centers - center, axis=1).max())
    if radius <= 0.0:  # a single camera: fall back to a unit extent
        radius = 1.0
    return center, radius


# -- the training loop ---------------------------------------------------------------------------


def _initial_state(scene: Scene, config: GaussianTrainConfig, feature_dim: int,
                   extent: float, device: torch.device, work_dir: Path,
                   strategy: DensificationStrategy, progress: bool = True) -> TrainState:
    """Gaussians from the initial points, a fresh optimizer, generator and strategy state
    (and, with :attr:`GaussianTrainConfig.feature_dim` below the extractor's
    ``feature_dim``, a fresh decoder)."""
    points, record = initial_points(
        scene, config.init, work_dir, seed=config.seed, num_random=config.num_random_points,
        progress=progress, triangulation={"max_image_size": config.init_max_image_size,
                                          "max_num_features": config.init_max_num_features})
    shutil.rmtree(work_dir, ignore_errors=True)  # the SIFT database is not needed any more
    gen = torch.Generator().manual_seed(config.seed)
    feature_seed = int(torch.randint(0, 2**62, (1,), generator=gen))
    dim = feature_dim if config.feature_dim is None else config.feature_dim
    if dim > feature_dim:
        raise ValueError(f"GaussianTrainConfig.feature_dim={dim} exceeds the extractor's "
                         f"{feature_dim} dimensions")
    g = FeatureGaussians.from_point_cloud(points, dim, sh_degree=config.sh_degree,
                                          init_opacity=config.init_opacity,
                                          seed=feature_seed).to(device)
    model = TrainableGaussians(g, learning_rates(config, extent))
    strategy.initialize_state(model)
    decoder = None
    if dim < feature_dim:
        decoder = FeatureDecoder.initial(feature_dim, dim, config.feature_lr, gen, device)
    return TrainState(0, model, strategy, gen, [], 0.0, record, decoder)


def _next_view(state: TrainState, num_views: int) -> int:
    """Index of the next training view: a fresh random permutation each pass (3DGS)."""
    if not state.view_queue:
        state.view_queue = torch.randperm(num_views, generator=state.generator).tolist()
    return state.view_queue.pop(0)


def coarse_view(camera: Camera, image: torch.Tensor, target: torch.Tensor, stride: int,
                divisor: int) -> tuple[Camera, torch.Tensor, torch.Tensor]:
    """A training view at ``1 / divisor`` of its resolution (a coarse step): the camera
    rescaled, the image and the feature targets area-resized (the targets L2-renormalised).

    Args:
        camera: the view's camera at the working resolution.
        image: its RGB. # [H, W, 3]
        target: its feature targets. # [ceil(H / stride), ceil(W / stride), D]
        stride: image pixels per target pixel.
        divisor: the resolution divisor (1: the inputs themselves).

    Returns:
        ``(camera, image # [H', W', 3], target # [ceil(H' / stride), ceil(W' / stride), D])``.
    """
    if divisor == 1:
        return camera, image, target
    w, h = max(1, round(camera.width / divisor)), max(1, round(camera.height / divisor))
    small = area_resize(target, -(-h // stride), -(-w // stride))
    small = torch.nn.functional.normalize(small, dim=-1).to(target.dtype)
    return camera.rescaled(w, h), area_resize(image, h, w), small


def _train_step(state: TrainState, view: TrainView, target: torch.Tensor, stride: int,
                config: GaussianTrainConfig, extent: float
                ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """One optimisation step (render, loss, backward, Adam; the strategy's hooks around them),
    at the step's resolution (:meth:`GaussianTrainConfig.resolution_divisor`).

    Returns:
        ``(loss, rendered rgb, target rgb)``, detached (the caller computes PSNR when it
        logs).
    """
    step = state.step + 1
    model = state.model
    model.set_lr("means", config.position_lr(step, extent))
    image = view.image_on("cpu")
    camera, image, target = coarse_view(view.camera, image, target, stride,
                                        config.resolution_divisor(step))
    out = render(model.gaussians(), camera, backend=config.backend,
                 sh_degree=config.active_sh_degree(step), background=config.background)
    info = StepInfo(out, camera, extent, state.generator)
    state.strategy.step_pre_backward(model, step, info)
    with _region("train.losses"):
        image = image.to(out.rgb.device)  # only this step's view moves to the device
        target = target.to(out.rgb.device, non_blocking=True)
        feats = out.features if state.decoder is None else state.decoder.decode(out.features)
        feats = match_feature_resolution(feats, stride, tuple(target.shape[:2]))
        rgb = masked_prediction(out.rgb, image, view.mask)
        feats = masked_prediction(feats, target, view.mask)
        terms = feature_gs_loss(rgb, image, feats, target, lambda_dssim=config.lambda_dssim,
                                rgb_weight=config.rgb_weight,
                                feature_weight=config.feature_weight)
    with _region("train.backward"):
        terms.total.backward()
    with _region("train.adam"):
        model.optimizer.step()
        model.optimizer.zero_grad(set_to_none=True)
        if state.decoder is not None:
            state.decoder.step()
    with _region("train.densify"):
        state.strategy.step_post_backward(model, step, info)
    state.step = step
    return terms.total.detach(), out.rgb.detach(), image


def _run_loop(state: TrainState, views: Sequence[TrainView], targets: Sequence[torch.Tensor],
              stride: int, config: GaussianTrainConfig, extent: float, map_dir: Path,
              key: str, progress: bool, callback: StepCallback | None) -> float:
    """Train from ``state.step`` to ``config.steps``; returns the total loop seconds."""
    t0 = time.perf_counter()
    state.strategy.check_sanity(state.model)
    bar = progress_bar(total=config.steps, initial=state.step, desc="gaussians",
                       enabled=progress, dynamic_ncols=True)
    try:
        while state.step < config.steps:
            idx = _next_view(state, len(views))
            loss, rgb, image = _train_step(state, views[idx], targets[idx], stride, config,
                                           extent)
            bar.update(1)
            if state.step % config.log_every == 0 or state.step == config.steps:
                loss, step_psnr = float(loss), float(psnr(rgb, image))
                bar.set_postfix(loss=f"{loss:.4f}", psnr=f"{step_psnr:.2f}",
                                n=len(state.model), refresh=False)
                logger.debug("step %d: loss %.4f psnr %.2f n %d", state.step, loss, step_psnr,
                             len(state.model))
            if (config.checkpoint_every and state.step % config.checkpoint_every == 0
                    and state.step < config.steps):
                elapsed = state.elapsed + time.perf_counter() - t0
                save_checkpoint(map_dir, state, config, key, elapsed)
            if callback is not None:
                callback(state.step, state.model)
    finally:
        bar.close()
    return state.elapsed + time.perf_counter() - t0


# -- the stage -----------------------------------------------------------------------------------


def _resolve_extractor(config: GaussianTrainConfig, extractor: DenseExtractor | None,
                       device: torch.device) -> DenseExtractor:
    """The given extractor (checked to be ``config.extractor``) or the registered one."""
    if extractor is None:
        return create_extractor(config.extractor, device=device)
    if extractor.name != config.extractor:
        raise ValueError(f"extractor {extractor.name!r} given but the config names "
                         f"{config.extractor!r}")
    return extractor.eval()


def train_gaussians(
    scene: Scene,
    map_dir: str | os.PathLike[str],
    config: GaussianTrainConfig,
    *,
    extractor: DenseExtractor | None = None,
    cache_features: bool = True,
    keep_feature_cache: bool = False,
    progress: bool = True,
    callback: StepCallback | None = None,
    device: torch.device | str = "cpu",
    strategy: DensificationStrategy | None = None,
) -> Path:
    """Train Feature Gaussians on a scene and write the map directory (stage ``gaussians``).

    Resumable: with a checkpoint in ``map_dir/checkpoints`` it continues from there (the
    config must match, except :data:`~stdloc.mapping.config.RUNTIME_FIELDS`); on a complete
    map trained with the same config it returns at once.

    Args:
        scene: posed frames (``train`` split trains, ``test`` split is evaluated) and SfM points.
        map_dir: output map directory (created).
        config: the training configuration.
        extractor: the dense extractor to use (default: ``create_extractor(config.extractor)``,
            pretrained); its name must equal ``config.extractor``.
        cache_features: keep the resized images and the extracted feature maps on disk
            under ``map_dir/cache`` while training, each step reading its own back (host
            memory then does not grow with the views), so a resumed run does not extract
            again. False: both held in memory.
        keep_feature_cache: keep that cache once the map is complete (it holds
            ``views x h x w x D`` float16 values and the uint8 images: ~200 MB for the demo
            room, far more for real scenes, so it is removed by default, with the
            checkpoints).
        progress: show progress bars.
        callback: called as ``callback(step, model)`` after every step (and after that step's
            checkpoint); an exception raised there aborts training, leaving the checkpoints.
        device: where training runs (Gaussians, optimizer, each step's image and target);
            the random generator stays on the CPU so results do not depend on the device's
            RNG.
        strategy: how the Gaussians are densified (:mod:`stdloc.mapping.strategy`; its hooks
            are the only changes made to the set). None: :class:`DefaultDensification` of
            ``config`` (3DGS); :class:`~stdloc.mapping.strategy.NoDensification` keeps the
            initial Gaussians. Its :attr:`~DensificationStrategy.name` is recorded in the
            checkpoints and ``map.json``: resuming, or finding a complete map, needs the same.

    Returns:
        ``map_dir`` as a :class:`~pathlib.Path`.

    Raises:
        ValueError: no training frames or SfM points, a checkpoint or complete map with a
            different config or strategy, or an extractor that does not match the config.
    """
    map_dir = Path(map_dir)
    config = config.with_scene_background(scene.info.get("background"))
    strategy = DefaultDensification(config) if strategy is None else strategy
    fingerprint = scene_fingerprint(scene)
    if existing_result(map_dir, config, fingerprint, strategy):
        logger.info("%s already holds Feature Gaussians trained with this config; skipping",
                    map_dir)
        return map_dir
    t_start = time.perf_counter()
    logger.info("training Feature Gaussians into %s with config:\n%s", map_dir, config.to_json())
    if config.coarse_until > config.steps and config.coarse_factor > 1:
        logger.warning("coarse_until=%d is past steps=%d: every step trains at 1/%d of the "
                       "working resolution (set coarse_until below steps, or 0)",
                       config.coarse_until, config.steps, config.coarse_factor)
    train_frames, test_frames = scene.split("train"), scene.split("test")
    if not train_frames:
        raise ValueError(f"scene {scene.root} has no training frames")
    device = torch.device(device)
    extractor = _resolve_extractor(config, extractor, device)
    cache_dir = map_dir / CACHE_DIR if cache_features else None
    views = load_views(train_frames, config.longest_edge, cache_dir)
    test_views = load_views(evenly_spaced(test_frames, _QUERY_EVAL_VIEWS), config.longest_edge,
                            cache_dir)
    center, extent = camera_extent([v.camera for v in views])
    logger.info("%d train / %d test views at %s, camera extent %.3f, %d SfM points", len(views),
                len(test_views), sorted({(v.camera.width, v.camera.height) for v in views}),
                extent, 0 if scene.points is None else len(scene.points))
    num_points = (len(scene.points) if scene.points is not None and len(scene.points)
                  else config.num_random_points)
    check_memory(mapping_memory(views, extractor.descriptor_dim, num_points), device)
    map_dir.mkdir(parents=True, exist_ok=True)
    t_feat = time.perf_counter()
    targets = compute_feature_targets(extractor, views, cache_dir, progress)
    feature_seconds = time.perf_counter() - t_feat

    key = scene_key(views)
    ckpt = latest_checkpoint(map_dir)
    if ckpt is not None:
        state = load_checkpoint(ckpt, config, key, extent, device, strategy)
        logger.info("resuming from %s (step %d of %d)", ckpt, state.step, config.steps)
    else:
        state = _initial_state(scene, config, extractor.descriptor_dim, extent, device,
                               map_dir / CACHE_DIR / "triangulation", strategy, progress)
    with retained_heap():  # the steps free and reallocate the same tensors (stdloc.heap)
        loop_seconds = _run_loop(state, views, targets, extractor.stride, config, extent,
                                 map_dir, key, progress, callback)

    gaussians = state.model.detached()
    decoder = None if state.decoder is None else state.decoder.weight.detach()
    t_eval = time.perf_counter()
    test_targets = compute_feature_targets(extractor, test_views, cache_dir, False)
    metrics = {  # low-dimensional maps are rendered as training and localization render them
        **map_metrics(gaussians, views, targets, test_views, test_targets, extractor.stride,
                      config, feature_decoder=decoder),
        "num_gaussians": len(gaussians),
        "steps": config.steps,
        "train_seconds": loop_seconds,
        "feature_extraction_seconds": feature_seconds,
        "eval_seconds": time.perf_counter() - t_eval,
        "total_seconds": time.perf_counter() - t_start,
        "init": state.init,
    }
    if state.decoder is not None:  # the map holds the decoded features (mapping.decoder)
        gaussians = state.decoder.decode_gaussians(gaussians)
    write_map(map_dir, gaussians, extractor, config, strategy, views, center, extent, metrics,
              fingerprint, decoder)
    if cache_dir is not None and not keep_feature_cache:
        shutil.rmtree(cache_dir, ignore_errors=True)
    logger.info("Feature Gaussians done: %s", json.dumps(metrics))
    return map_dir


def train_gaussians_from_dir(
    data_dir: str | os.PathLike[str],
    map_dir: str | os.PathLike[str],
    config: GaussianTrainConfig | str = DEFAULT_PRESET,
    *,
    longest_edge: int | None = None,
    progress: bool = True,
    strategy: DensificationStrategy | None = None,
    **overrides: Any,
) -> Path:
    """:func:`train_gaussians` on a dataset folder (``stdloc map DATA MAP --stage gaussians``).

    Args:
        data_dir: a stdloc synthetic dataset or a COLMAP dataset (see :func:`load_dataset`).
        map_dir: output map directory.
        config: a config, or the name of a preset (:func:`~stdloc.mapping.config.get_preset`).
        longest_edge: override of the working resolution (None: the config's).
        progress: show progress bars.
        strategy: the densification strategy (None: the config's 3DGS default).
        **overrides: further config field overrides.

    Returns:
        ``map_dir`` as a :class:`~pathlib.Path`.
    """
    if longest_edge is not None:
        overrides["longest_edge"] = longest_edge
    if isinstance(config, str):
        config = get_preset(config, **overrides)
    elif overrides:
        config = _with_overrides(config, **overrides)
    from stdloc.data import load_dataset

    return train_gaussians(load_dataset(data_dir), map_dir, config, progress=progress,
                           strategy=strategy)


def _with_overrides(config: GaussianTrainConfig, **overrides: Any) -> GaussianTrainConfig:
    """``config`` with ``overrides`` (unknown keys are a ``ValueError``)."""
    return GaussianTrainConfig.from_dict({**config.to_dict(), **overrides})
