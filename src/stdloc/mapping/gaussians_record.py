"""The ``gaussians`` stage's record in a map directory: its source, its presence, its writing.

* :func:`scene_fingerprint`: what a map was built from (``map.json`` ``scene``);
* :func:`existing_result`: whether a map directory already holds this stage done with the
  same config, strategy and scene (and an error if it holds another map);
* :func:`write_map`: ``gaussians.ply``, then ``map.json`` (its presence marks a complete map),
  then the checkpoints are removed.
"""

from __future__ import annotations

import shutil
from collections.abc import Sequence
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np
import torch

from stdloc.data.frames import Scene, frames_sha256
from stdloc.features import DenseExtractor
from stdloc.gaussians import FeatureGaussians, save_ply
from stdloc.hashing import file_sha256
from stdloc.mapdir import (
    GAUSSIANS_PLY,
    MAP_JSON,
    STAGE_COMPLETE,
    new_map_meta,
    read_map_json,
    save_map_json,
)
from stdloc.mapping.checkpoint import checkpoint_dir, config_mismatch
from stdloc.mapping.config import GaussianTrainConfig
from stdloc.mapping.strategy import DefaultDensification, DensificationStrategy
from stdloc.mapping.views import TrainView

__all__ = ["STAGE", "existing_result", "scene_fingerprint", "write_map"]

#: The stage's name in ``map.json``.
STAGE = "gaussians"


def scene_fingerprint(scene: Scene) -> dict[str, Any]:
    """What a map was built from: SHA-256 over the mapping frames' names, native sizes,
    intrinsics and poses, their count, and the preprocessing applied (``scene.info``)."""
    frames = scene.split("train")
    preprocess = list(scene.info.get("preprocess", []))
    return {"sha256": frames_sha256(frames, preprocess), "num_mapping_frames": len(frames),
            "preprocess": preprocess, "root": str(scene.root)}


def existing_result(map_dir: Path, config: GaussianTrainConfig, fingerprint: dict[str, Any],
                    strategy: DensificationStrategy) -> bool:
    """True if ``map_dir`` already holds this stage done with ``config`` and ``strategy`` from
    this scene; error if from another config, strategy or scene."""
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
    stage = meta["stages"].get(STAGE)
    if stage is None or stage.get("status") != STAGE_COMPLETE:
        return False
    diff = config_mismatch(stage.get("config", {}), config)
    built_with = stage.get("densification", DefaultDensification.__name__)
    if built_with != strategy.name:
        diff.append(f"densification: {built_with!r} vs {strategy.name!r}")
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


def write_map(map_dir: Path, gaussians: FeatureGaussians, extractor: DenseExtractor,
              config: GaussianTrainConfig, strategy: DensificationStrategy,
              views: Sequence[TrainView], center: np.ndarray, extent: float,
              metrics: dict[str, Any], fingerprint: dict[str, Any],
              feature_decoder: torch.Tensor | None = None) -> None:
    """gaussians.ply, then map.json (the completion marker), then drop the checkpoints.

    ``feature_decoder``: the ``D x d`` decoder of a low-dimensional map, recorded in the stage
    as ``feature_decoder`` (``gaussians`` hold the decoded features). # [D, d]"""
    json_path = map_dir / MAP_JSON
    json_path.unlink(missing_ok=True)  # never let an old map.json describe a new PLY
    ply_path = save_ply(gaussians, map_dir / GAUSSIANS_PLY)
    sizes = sorted({(v.camera.width, v.camera.height) for v in views})
    meta = new_map_meta(extractor_name=extractor.name, feature_dim=extractor.descriptor_dim,
                        extractor_stride=extractor.stride, longest_edge=config.longest_edge,
                        sizes=sizes, scene_bounds=_scene_bounds(gaussians, center, extent))
    meta["scene"] = fingerprint
    meta["stages"][STAGE] = {
        "status": STAGE_COMPLETE,
        "file": GAUSSIANS_PLY,
        "num_gaussians": len(gaussians),
        "sh_degree": gaussians.sh_degree,
        "feature_dim": gaussians.feature_dim,
        "sha256": file_sha256(ply_path),
        "config": config.to_dict(),
        "densification": strategy.name,
        "metrics": metrics,
        "finished_at": datetime.now(timezone.utc).isoformat(timespec="seconds"),
    }
    if feature_decoder is not None:
        meta["stages"][STAGE]["feature_decoder"] = feature_decoder.detach().cpu().double().tolist()
    save_map_json(map_dir, meta)
    shutil.rmtree(checkpoint_dir(map_dir), ignore_errors=True)
