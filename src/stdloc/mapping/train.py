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
   (:func:`~stdloc.mapping.losses.feature_gs_loss`) with Adam and the 3DGS schedules; then
   densification and opacity resets run at their steps (:mod:`stdloc.mapping.densify`).
   Unlike 3DGS, the Adam step of a densification step is taken before densifying (3DGS
   densifies first and so skips that step's update of the replaced tensors).
5. Held-out (test split) views are rendered at the working resolution for the metrics
   (:func:`evaluate_gaussians`).
6. ``gaussians.ply`` is written (atomically), then ``map.json`` (atomically, last: its
   presence marks a complete map), then the checkpoints (and feature cache) are removed.

Determinism: one ``torch.Generator`` seeded with :attr:`GaussianTrainConfig.seed` drives the
feature initialisation, the view order and the split samples, so the same inputs and config
give byte-identical ``gaussians.ply`` on the same machine and torch thread count (the native
CPU rasterizer's backward assigns tiles to threads in a fixed order; a different thread count
may change the last bits of gradient sums).

Checkpoints (``MAP_DIR/checkpoints/step_XXXXXXX.pt``, every
:attr:`GaussianTrainConfig.checkpoint_every` steps, written atomically, only the latest kept)
hold the parameters, the Adam state, the densification statistics, the generator state, the
remaining view order, the step and the config. Running the same call again on a map directory
with a checkpoint resumes from it and ends with the same Gaussians as an uninterrupted run; a
checkpoint written with a different config (other than :data:`RUNTIME_FIELDS`) is an error.
Running it on a complete map with the same config returns at once.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import math
import os
import shutil
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from stdloc.atomic import atomic_write
from stdloc.cameras import Camera
from stdloc.data.frames import Frame, Scene, frames_sha256
from stdloc.features import DenseExtractor, create_extractor
from stdloc.gaussians import FeatureGaussians, save_ply
from stdloc.mapdir import (
    CACHE_DIR,
    CHECKPOINTS_DIR,
    GAUSSIANS_PLY,
    MAP_JSON,
    STAGE_COMPLETE,
    file_sha256,
    new_map_meta,
    read_map_json,
    save_map_json,
)
from stdloc.mapping.config import RUNTIME_FIELDS, GaussianTrainConfig, get_preset
from stdloc.mapping.densify import (
    DensifyStats,
    TrainableGaussians,
    densify_and_prune,
    reset_opacity,
)
from stdloc.mapping.initialize import initial_points
from stdloc.mapping.losses import (
    feature_cosine,
    feature_gs_loss,
    match_feature_resolution,
    psnr,
)
from stdloc.mapping.views import (
    TrainView,
    check_memory,
    compute_feature_targets,
    load_views,
    mapping_memory,
    masked_prediction,
)
from stdloc.render import render

__all__ = [
    "CHECKPOINT_FORMAT",
    "TrainView",
    "camera_extent",
    "compute_feature_targets",
    "evaluate_gaussians",
    "learning_rates",
    "masked_prediction",
    "load_views",
    "train_gaussians",
    "train_gaussians_from_dir",
]

logger = logging.getLogger(__name__)

CHECKPOINT_FORMAT = "stdloc-gaussians-checkpoint"
_CHECKPOINT_VERSION = 1
_STAGE = "gaussians"
#: Train views whose PSNR is reported in the metrics (evenly spaced), to spot overfitting.
_TRAIN_EVAL_VIEWS = 10
#: Held-out views the metrics render at most (evenly spaced): bounded time and memory on
#: scenes with thousands of test images.
_QUERY_EVAL_VIEWS = 50

StepCallback = Callable[[int, TrainableGaussians], None]


# -- scene-level quantities -----------------------------------------------------------------------


def _evenly_spaced(frames: Sequence[Frame], num: int) -> list[Frame]:
    """At most ``num`` of ``frames``, evenly spaced, in order."""
    if len(frames) <= num:
        return list(frames)
    return [frames[i] for i in np.linspace(0, len(frames) - 1, num).round().astype(int)]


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


def learning_rates(config: GaussianTrainConfig, extent: float, step: int = 1) -> dict[str, float]:
    """Learning rate of every parameter group at ``step`` (means scaled by ``extent``)."""
    return {
        "means": config.position_lr(step, extent),
        "quats": config.rotation_lr,
        "log_scales": config.scaling_lr,
        "opacity_logits": config.opacity_lr,
        "sh_dc": config.sh_dc_lr,
        "sh_rest": config.sh_rest_lr,
        "features": config.feature_lr,
    }


# -- evaluation ----------------------------------------------------------------------------------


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
    alpha_threshold: float = 0.5,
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

    Returns:
        ``{"psnr", "feature_cosine", "feature_cosine_all", "num_views"}`` (None without views).
    """
    psnrs, cos_masked, cos_all = [], [], []
    for view, target in zip(views, targets, strict=True):
        out = render(gaussians, view.camera, backend=backend, background=background)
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


# -- checkpoints ---------------------------------------------------------------------------------


@dataclass
class _TrainState:
    """Everything a step changes (what a checkpoint holds)."""

    step: int
    model: TrainableGaussians
    stats: DensifyStats
    generator: torch.Generator
    view_queue: list[int]
    elapsed: float  # seconds spent in earlier (interrupted) runs of the loop
    init: dict[str, Any] = dataclasses.field(default_factory=dict)  # how it was initialised


def _scene_key(views: Sequence[TrainView]) -> str:
    """Fingerprint of the training views (names, sizes, intrinsics, poses)."""
    h = hashlib.sha256()
    for v in views:
        h.update(v.name.encode())
        h.update(np.asarray([v.camera.width, v.camera.height], np.int64).tobytes())
        h.update(v.camera.K.tobytes())
        h.update(v.camera.w2c.tobytes())
    return h.hexdigest()


def _checkpoint_dir(map_dir: Path) -> Path:
    return map_dir / CHECKPOINTS_DIR


def _latest_checkpoint(map_dir: Path) -> Path | None:
    """The checkpoint with the highest step, if any."""
    paths = sorted(_checkpoint_dir(map_dir).glob("step_*.pt"))
    return paths[-1] if paths else None


def _save_checkpoint(map_dir: Path, state: _TrainState, config: GaussianTrainConfig,
                     scene_key: str, elapsed: float) -> Path:
    """Write the state atomically as ``checkpoints/step_XXXXXXX.pt``; drop older ones."""
    payload = {
        "format": CHECKPOINT_FORMAT,
        "version": _CHECKPOINT_VERSION,
        "step": state.step,
        "config": config.to_dict(),
        "scene_key": scene_key,
        "model": state.model.state_dict(),
        "stats": state.stats.state_dict(),
        "generator": state.generator.get_state(),
        "view_queue": list(state.view_queue),
        "elapsed": float(elapsed),
        "init": json.dumps(state.init),
    }
    path = _checkpoint_dir(map_dir) / f"step_{state.step:07d}.pt"
    atomic_write(path, lambda f: torch.save(payload, f))
    for old in _checkpoint_dir(map_dir).glob("step_*.pt"):
        if old != path:
            old.unlink(missing_ok=True)
    logger.info("checkpoint at step %d: %s", state.step, path)
    return path


def _config_mismatch(saved: dict[str, Any], config: GaussianTrainConfig) -> list[str]:
    """``field: saved vs now`` for every result-affecting field that differs."""
    now = config.to_dict()
    keys = sorted((set(saved) | set(now)) - RUNTIME_FIELDS)
    return [f"{k}: {saved.get(k, '<absent>')!r} vs {now.get(k, '<absent>')!r}"
            for k in keys if saved.get(k, "<absent>") != now.get(k, "<absent>")]


def _load_checkpoint(path: Path, config: GaussianTrainConfig, scene_key: str,
                     extent: float, device: torch.device) -> _TrainState:
    """Read a checkpoint and check it belongs to this config and scene."""
    try:
        payload = torch.load(path, map_location=device, weights_only=True)
    except Exception as err:  # noqa: BLE001 - torch raises many kinds on corrupt files
        raise ValueError(f"{path}: corrupt or truncated checkpoint ({type(err).__name__}); "
                         "delete it to resume from the previous checkpoint, or delete "
                         f"{path.parent} to start over") from err
    if not isinstance(payload, dict):
        raise ValueError(f"{path}: not a stdloc Gaussian checkpoint; delete it")
    if payload.get("format") != CHECKPOINT_FORMAT or payload.get("version") != \
            _CHECKPOINT_VERSION:
        raise ValueError(f"{path}: not a stdloc Gaussian checkpoint of version "
                         f"{_CHECKPOINT_VERSION} (format {payload.get('format')!r}, version "
                         f"{payload.get('version')!r}); delete it to start over")
    diff = _config_mismatch(payload["config"], config)
    if diff:
        raise ValueError(
            f"{path} was written with a different training config ({'; '.join(diff)}: "
            "checkpoint vs now). Rerun with the checkpoint's config to resume, or delete "
            f"{path.parent} (or use another map directory) to start over")
    if payload["scene_key"] != scene_key:
        raise ValueError(f"{path} was written for other training views (names, sizes or "
                         f"poses differ); delete {path.parent} to start over")
    lrs = learning_rates(config, extent, payload["step"])
    model = TrainableGaussians.from_state_dict(payload["model"], lrs)
    gen = torch.Generator()
    gen.set_state(payload["generator"].cpu())
    return _TrainState(payload["step"], model, DensifyStats.from_state_dict(payload["stats"]),
                       gen, list(payload["view_queue"]), float(payload["elapsed"]),
                       json.loads(payload.get("init", "{}")))


# -- the training loop ---------------------------------------------------------------------------


def _initial_state(scene: Scene, config: GaussianTrainConfig, feature_dim: int,
                   extent: float, device: torch.device, work_dir: Path,
                   progress: bool = True) -> _TrainState:
    """Gaussians from the initial points, a fresh optimizer and generator."""
    points, record = initial_points(scene, config.init, work_dir, seed=config.seed,
                                    num_random=config.num_random_points, progress=progress)
    shutil.rmtree(work_dir, ignore_errors=True)  # the SIFT database is not needed any more
    gen = torch.Generator().manual_seed(config.seed)
    feature_seed = int(torch.randint(0, 2**62, (1,), generator=gen))
    g = FeatureGaussians.from_point_cloud(points, feature_dim, sh_degree=config.sh_degree,
                                          init_opacity=config.init_opacity,
                                          seed=feature_seed).to(device)
    model = TrainableGaussians(g, learning_rates(config, extent))
    return _TrainState(0, model, DensifyStats.zeros(len(g), device), gen, [], 0.0, record)


def _next_view(state: _TrainState, num_views: int) -> int:
    """Index of the next training view: a fresh random permutation each pass (3DGS)."""
    if not state.view_queue:
        state.view_queue = torch.randperm(num_views, generator=state.generator).tolist()
    return state.view_queue.pop(0)


def _train_step(state: _TrainState, view: TrainView, target: torch.Tensor, stride: int,
                config: GaussianTrainConfig, extent: float) -> tuple[torch.Tensor, torch.Tensor]:
    """One optimisation step (render, loss, backward, Adam, densify, reset).

    Returns:
        ``(loss, rendered rgb)``, detached (the caller computes PSNR when it logs).
    """
    step = state.step + 1
    model = state.model
    model.set_lr("means", config.position_lr(step, extent))
    out = render(model.gaussians(), view.camera, backend=config.backend,
                 sh_degree=config.active_sh_degree(step), background=config.background)
    image = view.image_on(out.rgb.device)  # only this step's view moves to the device
    target = target.to(out.rgb.device, non_blocking=True)
    feats = match_feature_resolution(out.features, stride, tuple(target.shape[:2]))
    rgb = masked_prediction(out.rgb, image, view.mask)
    feats = masked_prediction(feats, target, view.mask)
    terms = feature_gs_loss(rgb, image, feats, target, lambda_dssim=config.lambda_dssim,
                            rgb_weight=config.rgb_weight, feature_weight=config.feature_weight)
    terms.total.backward()
    if config.gathers_densify_stats(step):
        state.stats.accumulate(out.means2d.grad, out.radii, out.visible, view.camera.width,
                               view.camera.height)
    model.optimizer.step()
    model.optimizer.zero_grad(set_to_none=True)
    if config.is_densify_step(step):
        state.stats, report = densify_and_prune(
            model, state.stats, grad_threshold=config.densify_grad_threshold,
            percent_dense=config.percent_dense, extent=extent,
            prune_opacity=config.prune_opacity, generator=state.generator,
            max_world_size=(config.prune_world_size * extent if config.prunes_big(step)
                            else None),
            max_screen_size=config.max_screen_size if config.prunes_big(step) else None)
        logger.debug("step %d: %s", step, report)
    if config.is_opacity_reset_step(step):
        reset_opacity(model, config.opacity_reset_value)
        logger.debug("step %d: opacity reset", step)
    state.step = step
    return terms.total.detach(), out.rgb.detach()


def _run_loop(state: _TrainState, views: Sequence[TrainView], targets: Sequence[torch.Tensor],
              stride: int, config: GaussianTrainConfig, extent: float, map_dir: Path,
              scene_key: str, progress: bool, callback: StepCallback | None) -> float:
    """Train from ``state.step`` to ``config.steps``; returns the total loop seconds."""
    t0 = time.perf_counter()
    bar = tqdm(total=config.steps, initial=state.step, desc="gaussians", disable=not progress,
               dynamic_ncols=True)
    try:
        while state.step < config.steps:
            idx = _next_view(state, len(views))
            loss, rgb = _train_step(state, views[idx], targets[idx], stride, config, extent)
            bar.update(1)
            if state.step % config.log_every == 0 or state.step == config.steps:
                loss, step_psnr = float(loss), float(psnr(rgb, views[idx].image_on(rgb.device)))
                bar.set_postfix(loss=f"{loss:.4f}", psnr=f"{step_psnr:.2f}",
                                n=len(state.model), refresh=False)
                logger.debug("step %d: loss %.4f psnr %.2f n %d", state.step, loss, step_psnr,
                             len(state.model))
            if (config.checkpoint_every and state.step % config.checkpoint_every == 0
                    and state.step < config.steps):
                elapsed = state.elapsed + time.perf_counter() - t0
                _save_checkpoint(map_dir, state, config, scene_key, elapsed)
            if callback is not None:
                callback(state.step, state.model)
    finally:
        bar.close()
    return state.elapsed + time.perf_counter() - t0


# -- the stage -----------------------------------------------------------------------------------


def scene_fingerprint(scene: Scene) -> dict[str, Any]:
    """What a map was built from: SHA-256 over the mapping frames' names, native sizes,
    intrinsics and poses, their count, and the preprocessing applied (``scene.info``)."""
    frames = scene.split("train")
    preprocess = list(scene.info.get("preprocess", []))
    return {"sha256": frames_sha256(frames, preprocess), "num_mapping_frames": len(frames),
            "preprocess": preprocess, "root": str(scene.root)}


def _existing_result(map_dir: Path, config: GaussianTrainConfig,
                     fingerprint: dict[str, Any]) -> bool:
    """True if ``map_dir`` already holds this stage done with ``config`` from this scene;
    error if from another config or scene."""
    if not (map_dir / MAP_JSON).is_file():
        return False
    meta = read_map_json(map_dir)
    built = meta.get("scene", {})
    if built.get("sha256") not in (None, fingerprint["sha256"]):
        raise ValueError(
            f"{map_dir} holds a map of another scene (built from {built.get('root')!r}, "
            f"{built.get('num_mapping_frames')} mapping frames, preprocessing "
            f"{built.get('preprocess')}; now {fingerprint['root']!r}, "
            f"{fingerprint['num_mapping_frames']} frames, {fingerprint['preprocess']}: names, "
            "sizes, intrinsics, poses or preprocessing differ); use another map directory, or "
            "`stdloc map --force` to rebuild it")
    stage = meta["stages"].get(_STAGE)
    if stage is None or stage.get("status") != STAGE_COMPLETE:
        return False
    diff = _config_mismatch(stage.get("config", {}), config)
    if diff:
        raise ValueError(
            f"{map_dir} already holds Feature Gaussians trained with another config "
            f"({'; '.join(diff)}: existing vs requested); use another map directory or "
            "delete this one")
    return True


def _scene_bounds(gaussians: FeatureGaussians, center: np.ndarray,
                  extent: float) -> dict[str, Any]:
    """Axis-aligned bounds of the Gaussian means, camera centre and camera extent."""
    means = gaussians.means.detach().double().cpu().numpy()
    lo = means.min(axis=0) if len(means) else center
    hi = means.max(axis=0) if len(means) else center
    return {"min": lo.tolist(), "max": hi.tolist(), "center": center.tolist(),
            "camera_extent": extent}


def _write_map(map_dir: Path, gaussians: FeatureGaussians, extractor: DenseExtractor,
               config: GaussianTrainConfig, views: Sequence[TrainView], center: np.ndarray,
               extent: float, metrics: dict[str, Any], fingerprint: dict[str, Any]) -> None:
    """gaussians.ply, then map.json (the completion marker), then drop the checkpoints."""
    json_path = map_dir / MAP_JSON
    json_path.unlink(missing_ok=True)  # never let an old map.json describe a new PLY
    ply_path = save_ply(gaussians, map_dir / GAUSSIANS_PLY)
    sizes = sorted({(v.camera.width, v.camera.height) for v in views})
    meta = new_map_meta(extractor_name=extractor.name, feature_dim=extractor.descriptor_dim,
                        extractor_stride=extractor.stride, longest_edge=config.longest_edge,
                        sizes=sizes, scene_bounds=_scene_bounds(gaussians, center, extent))
    meta["scene"] = fingerprint
    meta["stages"][_STAGE] = {
        "status": STAGE_COMPLETE,
        "file": GAUSSIANS_PLY,
        "num_gaussians": len(gaussians),
        "sh_degree": gaussians.sh_degree,
        "feature_dim": gaussians.feature_dim,
        "sha256": file_sha256(ply_path),
        "config": config.to_dict(),
        "metrics": metrics,
        "finished_at": datetime.now(timezone.utc).isoformat(timespec="seconds"),
    }
    save_map_json(map_dir, meta)
    shutil.rmtree(_checkpoint_dir(map_dir), ignore_errors=True)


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

    Returns:
        ``map_dir`` as a :class:`~pathlib.Path`.

    Raises:
        ValueError: no training frames or SfM points, a checkpoint or complete map with a
            different config, or an extractor that does not match the config.
    """
    map_dir = Path(map_dir)
    config = config.with_scene_background(scene.info.get("background"))
    fingerprint = scene_fingerprint(scene)
    if _existing_result(map_dir, config, fingerprint):
        logger.info("%s already holds Feature Gaussians trained with this config; skipping",
                    map_dir)
        return map_dir
    t_start = time.perf_counter()
    logger.info("training Feature Gaussians into %s with config:\n%s", map_dir, config.to_json())
    train_frames, test_frames = scene.split("train"), scene.split("test")
    if not train_frames:
        raise ValueError(f"scene {scene.root} has no training frames")
    device = torch.device(device)
    extractor = _resolve_extractor(config, extractor, device)
    cache_dir = map_dir / CACHE_DIR if cache_features else None
    views = load_views(train_frames, config.longest_edge, cache_dir)
    test_views = load_views(_evenly_spaced(test_frames, _QUERY_EVAL_VIEWS), config.longest_edge,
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

    scene_key = _scene_key(views)
    ckpt = _latest_checkpoint(map_dir)
    if ckpt is not None:
        state = _load_checkpoint(ckpt, config, scene_key, extent, device)
        logger.info("resuming from %s (step %d of %d)", ckpt, state.step, config.steps)
    else:
        state = _initial_state(scene, config, extractor.descriptor_dim, extent, device,
                               map_dir / CACHE_DIR / "triangulation", progress)
    loop_seconds = _run_loop(state, views, targets, extractor.stride, config, extent, map_dir,
                             scene_key, progress, callback)

    gaussians = state.model.detached()
    t_eval = time.perf_counter()
    test_targets = compute_feature_targets(extractor, test_views, cache_dir, False)
    metrics = evaluate_gaussians(gaussians, test_views, test_targets, stride=extractor.stride,
                                 backend=config.backend, background=config.background)
    every = max(1, len(views) // _TRAIN_EVAL_VIEWS)
    train_metrics = evaluate_gaussians(gaussians, views[::every], targets[::every],
                                       stride=extractor.stride, backend=config.backend,
                                       background=config.background)
    metrics = {
        "query_psnr": metrics["psnr"],
        "query_feature_cosine": metrics["feature_cosine"],
        "query_feature_cosine_all_pixels": metrics["feature_cosine_all"],
        "num_query_views": metrics["num_views"],
        "feature_cosine_alpha_threshold": 0.5,
        "train_psnr": train_metrics["psnr"],
        "train_feature_cosine": train_metrics["feature_cosine"],
        "num_gaussians": len(gaussians),
        "steps": config.steps,
        "train_seconds": loop_seconds,
        "feature_extraction_seconds": feature_seconds,
        "eval_seconds": time.perf_counter() - t_eval,
        "total_seconds": time.perf_counter() - t_start,
        "init": state.init,
    }
    _write_map(map_dir, gaussians, extractor, config, views, center, extent, metrics,
               fingerprint)
    if cache_dir is not None and not keep_feature_cache:
        shutil.rmtree(cache_dir, ignore_errors=True)
    logger.info("Feature Gaussians done: %s", json.dumps(metrics))
    return map_dir


def train_gaussians_from_dir(
    data_dir: str | os.PathLike[str],
    map_dir: str | os.PathLike[str],
    config: GaussianTrainConfig | str = "cpu-quick",
    *,
    longest_edge: int | None = None,
    progress: bool = True,
    **overrides: Any,
) -> Path:
    """:func:`train_gaussians` on a dataset folder (``stdloc map DATA MAP --stage gaussians``).

    Args:
        data_dir: a stdloc synthetic dataset or a COLMAP dataset (see :func:`load_dataset`).
        map_dir: output map directory.
        config: a config, or the name of a preset (:func:`~stdloc.mapping.config.get_preset`).
        longest_edge: override of the working resolution (None: the config's).
        progress: show progress bars.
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

    return train_gaussians(load_dataset(data_dir), map_dir, config, progress=progress)


def _with_overrides(config: GaussianTrainConfig, **overrides: Any) -> GaussianTrainConfig:
    """``config`` with ``overrides`` (unknown keys are a ``ValueError``)."""
    return GaussianTrainConfig.from_dict({**config.to_dict(), **overrides})
