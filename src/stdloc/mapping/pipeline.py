"""``stdloc map``: the three mapping stages, each resumable, into one map directory.

1. ``gaussians``: Feature Gaussians (:func:`stdloc.mapping.train.train_gaussians`;
   checkpointed, resumes mid-way).
2. ``landmarks``: matching-oriented sampling (:mod:`stdloc.mapping.sample_landmarks`) ->
   ``landmarks.npz``.
3. ``detector``: the scene-specific detector (:mod:`stdloc.mapping.train_detector`) ->
   ``detector.pt`` (``detector.enabled = false``: none; queries then take the extractor's
   keypoints).
4. ``photos``: the mapping photos' keypoints and descriptors for the photo refinement
   (:mod:`stdloc.mapping.photos`) -> ``photos.npz`` (``photos.enabled = false``: none).

A stage whose record in ``map.json`` is complete with the same config is skipped; a changed
config of a later stage reruns that stage (and the ones after it), while a changed config of
the Gaussians is an error (the map directory holds another map). The training images'
extracted features are cached under ``MAP_DIR/cache`` across the stages and removed at the
end. Each stage writes its file atomically, then its ``map.json`` record.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import shutil
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from types import MappingProxyType
from typing import Any

import torch

from stdloc.configs import (
    MAP_TABLE_KEYS,
    check_keys,
    check_override_types,
    record_with_defaults,
    toml_tuples,
)
from stdloc.data.frames import Scene
from stdloc.detector import save_detector
from stdloc.features import create_extractor
from stdloc.hashing import file_sha256
from stdloc.landmarks import save_landmarks
from stdloc.mapdir import (
    CACHE_DIR,
    CHECKPOINTS_DIR,
    GAUSSIANS_PLY,
    MAP_JSON,
    STAGE_COMPLETE,
    LoadedMap,
    load_map,
    read_map_json,
    save_map_json,
    update_stage,
)
from stdloc.mapping.config import DEFAULT_PRESET, GaussianTrainConfig, get_preset
from stdloc.mapping.photos import PhotoStageConfig, build_photos
from stdloc.mapping.sample_landmarks import LandmarkConfig, build_landmarks
from stdloc.mapping.strategy import DensificationStrategy
from stdloc.mapping.train import train_gaussians
from stdloc.mapping.train_detector import DetectorTrainConfig, detector_targets, train_detector
from stdloc.mapping.views import compute_feature_targets, load_views, target_sizes
from stdloc.photodb import PHOTOS_NPZ

__all__ = ["LANDMARKS_NPZ", "DETECTOR_PT", "MAP_PRESETS", "MAP_TABLE_KEYS", "MapConfig", "STAGES",
           "build_map", "map_config_from_table",
           "get_map_preset"]

logger = logging.getLogger(__name__)

LANDMARKS_NPZ = "landmarks.npz"
DETECTOR_PT = "detector.pt"
STAGES = ("gaussians", "landmarks", "detector", "photos")


@dataclass(frozen=True)
class MapConfig:
    """The configs of the mapping stages (saved with each stage's record)."""

    gaussians: GaussianTrainConfig = field(default_factory=GaussianTrainConfig)
    landmarks: LandmarkConfig = field(default_factory=LandmarkConfig)
    detector: DetectorTrainConfig = field(default_factory=DetectorTrainConfig)
    photos: PhotoStageConfig = field(default_factory=PhotoStageConfig)


def _presets() -> dict[str, MapConfig]:
    # CPU: no scene detector by default. With the photo refinement the final poses were the
    # same with the extractor's own keypoints on the room, the object, temple-ring and
    # herz-jesus-p25 (docs/tuning.md, "What the scene-specific detector buys"), and its
    # training was 26 % of the demo map's time and 38 % of temple-ring's. Enabled
    # (--set detector.enabled=true) it is a narrower detector (a 3x3 conv stack costs ~0.15 s
    # per 160x120 view and step at widths 64-64-32 on 2 cores, 0.05 s at 32-32-16) trained
    # for 1/60 of the paper's steps.
    cpu_detector = DetectorTrainConfig(enabled=False, steps=500, batch_size=2,
                                       hidden=(32, 32, 16))
    return {
        # paper: 30k Feature-GS steps, 16,384 RS anchors, k = 32, detector 30k steps at 1e-3
        "paper": MapConfig(get_preset("paper"), LandmarkConfig(), DetectorTrainConfig()),
        # CPU: the Gaussians' cpu-quick preset, the CPU detector off
        "cpu-quick": MapConfig(get_preset("cpu-quick"), LandmarkConfig(), cpu_detector),
        # CPU, real scenes: the same, Gaussians densified over a longer window
        "cpu-real": MapConfig(get_preset("cpu-real"), LandmarkConfig(), cpu_detector),
        # CPU, a quarter of the steps: the photos give the final pose
        "cpu-fast": MapConfig(get_preset("cpu-fast"), LandmarkConfig(), cpu_detector),
    }


#: Named mapping presets (read-only).
MAP_PRESETS: Mapping[str, MapConfig] = MappingProxyType(_presets())


def get_map_preset(name: str, **gaussian_overrides: Any) -> MapConfig:
    """The preset ``name``, with overrides of its Gaussian-training config."""
    if name not in MAP_PRESETS:
        raise ValueError(f"unknown preset {name!r}; valid presets: {', '.join(MAP_PRESETS)}")
    preset = MAP_PRESETS[name]
    if not gaussian_overrides:
        return preset
    return dataclasses.replace(preset, gaussians=get_preset(name, **gaussian_overrides))


_STAGE_CONFIGS = {"gaussians": GaussianTrainConfig, "landmarks": LandmarkConfig,
                  "detector": DetectorTrainConfig, "photos": PhotoStageConfig}


def map_config_from_table(table: Mapping[str, Any]) -> MapConfig:
    """The :class:`MapConfig` of a mapping-settings table (:data:`MAP_TABLE_KEYS`): the
    preset (default :data:`~stdloc.mapping.config.DEFAULT_PRESET`, ``cpu-fast``) with the
    table's overrides; every key is checked.

    Raises:
        ValueError: an unknown key (the message names it and lists the valid ones), or a
            value a config refuses.
    """
    unknown = sorted(set(table) - set(MAP_TABLE_KEYS))
    if unknown:
        raise ValueError(f"unknown mapping settings {unknown}; valid keys: "
                         f"{list(MAP_TABLE_KEYS)}")
    for stage, cls in _STAGE_CONFIGS.items():
        if not isinstance(table.get(stage, {}), Mapping):
            raise ValueError(f"mapping setting {stage!r} must be a table of "
                             f"{cls.__name__} fields, got {table[stage]!r}")
        check_keys(cls, table.get(stage, {}), f"{stage} setting")
    g = toml_tuples(table.get("gaussians", {}))
    for key in ("longest_edge", "init", "background"):
        if key in table:
            g[key] = table[key]
    g = toml_tuples(g)
    preset = get_map_preset(table.get("preset", DEFAULT_PRESET))
    stages = {"gaussians": g, **{stage: toml_tuples(table.get(stage, {}))
                                 for stage in ("landmarks", "detector", "photos")}}
    for stage, overrides in stages.items():
        check_override_types(getattr(preset, stage), overrides, f"{stage} setting")
    return MapConfig(*(dataclasses.replace(getattr(preset, stage), **overrides)
                       for stage, overrides in stages.items()))


def _stage_records(map_dir: Path) -> dict[str, Any] | None:
    """The stages' records in ``map_dir``'s map.json (None without one)."""
    return read_map_json(map_dir)["stages"] if (map_dir / MAP_JSON).is_file() else None


def _stage_done(loaded: LoadedMap, name: str, config: Any) -> bool:
    """True if stage ``name`` is complete in the map's map.json with this config (a
    dataclass; fields its record predates count as their defaults) and its file exists."""
    stage = loaded.stage(name)
    if stage is None or stage.get("status") != STAGE_COMPLETE:
        return False
    saved = record_with_defaults(config, stage.get("config", {}))
    if saved != config.to_dict() or not (loaded.path / stage.get("file", "")).is_file():
        logger.info("stage %s: config or file changed; rerunning it", name)
        return False
    return True


def _now() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="seconds")


def clear_map(map_dir: str | os.PathLike[str]) -> None:
    """Remove what the mapping stages write into ``map_dir`` (map.json first, so an
    interrupted clear never leaves a map.json describing missing files); other files stay."""
    map_dir = Path(map_dir)
    (map_dir / MAP_JSON).unlink(missing_ok=True)
    for name in (GAUSSIANS_PLY, LANDMARKS_NPZ, DETECTOR_PT, PHOTOS_NPZ):
        (map_dir / name).unlink(missing_ok=True)
    for name in (CHECKPOINTS_DIR, CACHE_DIR):
        shutil.rmtree(map_dir / name, ignore_errors=True)


def build_map(scene: Scene, map_dir: str | os.PathLike[str],
              config: MapConfig | str = DEFAULT_PRESET,
              *, stages: tuple[str, ...] = STAGES, progress: bool = True,
              device: torch.device | str = "cpu", force: bool = False,
              strategy: DensificationStrategy | None = None,
              settings: Mapping[str, Any] | None = None) -> Path:
    """Run the mapping stages on ``scene`` into ``map_dir`` (resumable per stage).

    Args:
        scene: posed frames and SfM points.
        map_dir: the map directory.
        config: a :class:`MapConfig` or a preset name (:data:`MAP_PRESETS`).
        stages: which stages to run, in order (a later stage needs the earlier ones).
        progress: show progress bars.
        device: where to train.
        force: rebuild from scratch (:func:`clear_map` first) instead of resuming, e.g. a
            map directory of another scene.
        strategy: the densification of the Gaussian stage
            (:class:`~stdloc.mapping.strategy.DensificationStrategy`; None: the config's
            :class:`~stdloc.mapping.strategy.DefaultDensification`).
        settings: the mapping-settings table ``config`` was made from
            (:func:`map_config_from_table`: a preset and the user's overrides), recorded in
            ``map.json`` as ``build.settings`` beside the build's wall time.

    Returns:
        ``map_dir`` as a :class:`~pathlib.Path`.

    Raises:
        ValueError: ``map_dir`` holds a map of another scene or config (unless ``force``).
    """
    if isinstance(config, str):
        config = get_map_preset(config)
    unknown = [s for s in stages if s not in STAGES]
    if unknown:
        raise ValueError(f"unknown mapping stages {unknown}; valid: {', '.join(STAGES)}")
    map_dir = Path(map_dir)
    t0 = time.perf_counter()
    if force:
        clear_map(map_dir)
    before = _stage_records(map_dir)
    if "gaussians" in stages:
        train_gaussians(scene, map_dir, config.gaussians, keep_feature_cache=True,
                        progress=progress, device=device, strategy=strategy)
    later = [s for s in stages if s in ("landmarks", "detector")]
    if later:
        _later_stages(scene, map_dir, config, later, progress, torch.device(device))
    if "photos" in stages:
        _photos_stage(scene, map_dir, config.photos, progress, torch.device(device))
    shutil.rmtree(map_dir / CACHE_DIR, ignore_errors=True)
    if _stage_records(map_dir) == before:  # every stage was complete: nothing was built
        return map_dir
    seconds = time.perf_counter() - t0
    meta = read_map_json(map_dir)
    # total_seconds adds up the calls that built this map (a resumed build adds its part)
    before = (meta.get("build") or {}).get("total_seconds", 0.0)
    meta["build"] = {"seconds": seconds, "total_seconds": before + seconds,
                     "stages": list(stages), "finished_at": _now(),
                     "settings": dict(settings) if settings is not None else None}
    save_map_json(map_dir, meta)
    logger.info("map %s built in %.1f s (stages: %s)", map_dir, seconds, ", ".join(stages))
    return map_dir


def _later_stages(scene: Scene, map_dir: Path, config: MapConfig, stages: list[str],
                  progress: bool, device: torch.device) -> None:
    """Landmarks and/or detector: they share the views, features and Gaussians."""
    det_cfg = config.detector.to_dict()
    if "detector" in stages and not config.detector.enabled:
        _remove_stage(map_dir, "detector", DETECTOR_PT)
        stages = [s for s in stages if s != "detector"]
    built = load_map(map_dir, load_gaussians=False)
    redo_lm = "landmarks" in stages and not _stage_done(built, "landmarks", config.landmarks)
    redo_det = "detector" in stages and (redo_lm or not _stage_done(built, "detector",
                                                                      config.detector))
    if not (redo_lm or redo_det):
        logger.info("%s: landmarks and detector already built with these configs", map_dir)
        return
    loaded = load_map(map_dir, device=device)
    gaussians = loaded.gaussians
    gs_stage = loaded.stage("gaussians")
    extractor = create_extractor(loaded.extractor_name, device=device)
    views = load_views(scene.split("train"), gs_stage["config"].get("longest_edge"),
                       map_dir / CACHE_DIR)
    targets = compute_feature_targets(extractor, views, map_dir / CACHE_DIR, progress)
    cameras = [v.camera for v in views]
    if redo_lm:
        landmarks, record = build_landmarks(gaussians, cameras, targets, extractor.stride,
                                            config.landmarks, progress)
        path = save_landmarks(landmarks, map_dir / LANDMARKS_NPZ)
        update_stage(map_dir, "landmarks", {**record, "file": LANDMARKS_NPZ,
                                            "sha256": file_sha256(path),
                                            "finished_at": _now()})
    if redo_det:
        from stdloc.landmarks import load_landmarks

        t0 = time.perf_counter()
        landmarks = load_landmarks(map_dir / LANDMARKS_NPZ, loaded.feature_dim)
        sizes = target_sizes(targets)
        det_targets = detector_targets(gaussians, landmarks, cameras, sizes, extractor.stride,
                                       config.detector, masks=[v.mask for v in views])
        model, metrics = train_detector(targets, det_targets, config.detector,
                                        progress=progress, device=device)
        path = save_detector(model, map_dir / DETECTOR_PT,
                             extra={"extractor": loaded.extractor_name})
        update_stage(map_dir, "detector", {
            "status": STAGE_COMPLETE, "file": DETECTOR_PT, "sha256": file_sha256(path),
            "config": det_cfg, "network": model.config.to_dict(),
            "metrics": {**metrics, "seconds": time.perf_counter() - t0},
            "finished_at": _now()})


def _remove_stage(map_dir: Path, name: str, file: str) -> None:
    """Remove stage ``name``'s record and file, if the map has them (a disabled stage)."""
    meta = read_map_json(map_dir)
    if name in meta.get("stages", {}):
        del meta["stages"][name]
        save_map_json(map_dir, meta)
        logger.info("%s: %s disabled; the stage was removed", map_dir, name)
    (map_dir / file).unlink(missing_ok=True)


def _photos_stage(scene: Scene, map_dir: Path, config: PhotoStageConfig, progress: bool,
                  device: torch.device) -> None:
    """The ``photos`` stage (skipped when complete with this config; with ``enabled`` off,
    an earlier stage's record and file are removed, so the map has no photos)."""
    cfg = config.to_dict()
    if not config.enabled:
        _remove_stage(map_dir, "photos", PHOTOS_NPZ)
        return
    loaded = load_map(map_dir, load_gaussians=False)
    if _stage_done(loaded, "photos", config):
        logger.info("%s: photos already built with this config", map_dir)
        return
    extractor = create_extractor(config.extractor or loaded.extractor_name, device=device)
    extent = float(loaded.meta.get("scene_bounds", {}).get("camera_extent") or 1.0)
    path = map_dir / PHOTOS_NPZ
    _, metrics = build_photos(scene.split("train"), extractor, config, path, progress, extent)
    update_stage(map_dir, "photos", {"status": STAGE_COMPLETE, "file": PHOTOS_NPZ,
                                     "sha256": file_sha256(path), "config": cfg,
                                     "extractor": {"name": extractor.name,
                                                   "dim": int(extractor.descriptor_dim)},
                                     "metrics": metrics, "finished_at": _now()})
