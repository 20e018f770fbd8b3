"""Checkpoints of Feature Gaussian training: the training state, written and resumed.

A checkpoint (``MAP_DIR/checkpoints/step_XXXXXXX.pt``, written atomically by
:func:`save_checkpoint`, only the latest kept) holds everything a step changes
(:class:`TrainState`): the parameters and Adam state, the densification strategy's state
(:meth:`~stdloc.mapping.strategy.DensificationStrategy.state_dict`) and name, the generator
state, the remaining view order, the step, the loop seconds so far, how the Gaussians were
initialised, the feature decoder and its Adam state (low-dimensional features), plus the
config and a fingerprint of the training views (:func:`scene_key`).
:func:`load_checkpoint` refuses a checkpoint of another config (other than
:data:`~stdloc.mapping.config.RUNTIME_FIELDS`), other views or another strategy, so a
resumed run ends with the same Gaussians as an uninterrupted one.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from stdloc.atomic import atomic_write
from stdloc.configs import record_with_defaults
from stdloc.hashing import views_sha256
from stdloc.mapdir import CHECKPOINTS_DIR
from stdloc.mapping.config import RUNTIME_FIELDS, GaussianTrainConfig, learning_rates
from stdloc.mapping.decoder import FeatureDecoder
from stdloc.mapping.densify import TrainableGaussians
from stdloc.mapping.strategy import DefaultDensification, DensificationStrategy
from stdloc.mapping.views import TrainView

__all__ = ["CHECKPOINT_FORMAT", "TrainState", "checkpoint_dir", "config_mismatch",
           "latest_checkpoint", "load_checkpoint", "save_checkpoint", "scene_key"]

logger = logging.getLogger(__name__)

CHECKPOINT_FORMAT = "stdloc-gaussians-checkpoint"
_CHECKPOINT_VERSION = 1
#: The strategy of checkpoints that name none (written before strategies were recorded).
_LEGACY_STRATEGY = DefaultDensification.__name__


@dataclass
class TrainState:
    """Everything a step changes (what a checkpoint holds)."""

    step: int
    model: TrainableGaussians
    strategy: DensificationStrategy
    generator: torch.Generator
    view_queue: list[int]
    elapsed: float  # seconds spent in earlier (interrupted) runs of the loop
    init: dict[str, Any] = field(default_factory=dict)  # how it was initialised
    decoder: FeatureDecoder | None = None  # low-dimensional features' decoder, if any


def scene_key(views: Sequence[TrainView]) -> str:
    """Fingerprint of the training views (names, sizes, intrinsics, poses)."""
    return views_sha256((v.name, v.camera) for v in views)


def checkpoint_dir(map_dir: Path) -> Path:
    """The folder of ``map_dir``'s checkpoints."""
    return map_dir / CHECKPOINTS_DIR


def latest_checkpoint(map_dir: Path) -> Path | None:
    """The checkpoint with the highest step, if any."""
    paths = sorted(checkpoint_dir(map_dir).glob("step_*.pt"))
    return paths[-1] if paths else None


def save_checkpoint(map_dir: Path, state: TrainState, config: GaussianTrainConfig,
                    key: str, elapsed: float) -> Path:
    """Write the state atomically as ``checkpoints/step_XXXXXXX.pt``; drop older ones.

    Args:
        map_dir: the map directory.
        state: the training state after ``state.step``.
        config: the training config.
        key: :func:`scene_key` of the training views.
        elapsed: loop seconds so far (earlier runs included).
    """
    payload = {
        "format": CHECKPOINT_FORMAT,
        "version": _CHECKPOINT_VERSION,
        "step": state.step,
        "config": config.to_dict(),
        "scene_key": key,
        "model": state.model.state_dict(),
        "strategy": state.strategy.name,
        "stats": state.strategy.state_dict(),
        "generator": state.generator.get_state(),
        "view_queue": list(state.view_queue),
        "elapsed": float(elapsed),
        "init": json.dumps(state.init),
        "decoder": None if state.decoder is None else state.decoder.state_dict(),
    }
    path = checkpoint_dir(map_dir) / f"step_{state.step:07d}.pt"
    atomic_write(path, lambda f: torch.save(payload, f))
    for old in checkpoint_dir(map_dir).glob("step_*.pt"):
        if old != path:
            old.unlink(missing_ok=True)
    logger.info("checkpoint at step %d: %s", state.step, path)
    return path


def config_mismatch(saved: dict[str, Any], config: GaussianTrainConfig) -> list[str]:
    """``field: saved vs now`` for every result-affecting field that differs. A field
    absent from ``saved`` (a map or checkpoint older than the field) counts as its
    default, which reproduces what that older version did."""
    now = config.to_dict()
    saved = record_with_defaults(config, saved)
    keys = sorted((set(saved) | set(now)) - RUNTIME_FIELDS)
    return [f"{k}: {saved.get(k, '<absent>')!r} vs {now.get(k, '<absent>')!r}"
            for k in keys if saved.get(k, "<absent>") != now.get(k, "<absent>")]


def load_checkpoint(path: Path, config: GaussianTrainConfig, key: str, extent: float,
                    device: torch.device | str, strategy: DensificationStrategy) -> TrainState:
    """Read a checkpoint and check it belongs to this config, scene and strategy.

    Args:
        path: the checkpoint file.
        config: the training config (must match the checkpoint's but for runtime fields).
        key: :func:`scene_key` of the training views (must match).
        extent: the scene extent (scales the means' learning rate).
        device: where the tensors go.
        strategy: the run's densification strategy (same name as the checkpoint's); it is
            given the checkpoint's state (:meth:`~DensificationStrategy.load_state_dict`).

    Raises:
        ValueError: a corrupt file, another format, config, scene or strategy.
    """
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
    diff = config_mismatch(payload["config"], config)
    if diff:
        raise ValueError(
            f"{path} was written with a different training config ({'; '.join(diff)}: "
            "checkpoint vs now). Rerun with the checkpoint's config to resume, or delete "
            f"{path.parent} (or use another map directory) to start over")
    if payload["scene_key"] != key:
        raise ValueError(f"{path} was written for other training views (names, sizes or "
                         f"poses differ); delete {path.parent} to start over")
    saved_strategy = payload.get("strategy", _LEGACY_STRATEGY)
    if saved_strategy != strategy.name:
        raise ValueError(f"{path} was written with the densification strategy "
                         f"{saved_strategy!r}, not {strategy.name!r}; pass that strategy to "
                         f"resume, or delete {path.parent} to start over")
    lrs = learning_rates(config, extent, payload["step"])
    model = TrainableGaussians.from_state_dict(payload["model"], lrs)
    strategy.load_state_dict(payload["stats"])
    gen = torch.Generator()
    gen.set_state(payload["generator"].cpu())
    decoder = None
    if payload.get("decoder") is not None:
        decoder = FeatureDecoder.from_state_dict(payload["decoder"], config.feature_lr, device)
    return TrainState(payload["step"], model, strategy, gen, list(payload["view_queue"]),
                      float(payload["elapsed"]), json.loads(payload.get("init", "{}")),
                      decoder)
