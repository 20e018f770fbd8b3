"""Densification strategies: the hooks through which the training loop changes the Gaussians.

Following gsplat's ``Strategy`` (``gsplat.strategy.DefaultStrategy``), the training loop
(:func:`stdloc.mapping.train.train_gaussians`) never densifies by itself: it calls the hooks
of one :class:`DensificationStrategy`, which may add, remove or replace Gaussians (through
:class:`~stdloc.mapping.densify.TrainableGaussians`, which keeps the Adam state consistent).
Per run, the loop calls:

1. :meth:`~DensificationStrategy.initialize_state` once before step 1 of a fresh run, or
   :meth:`~DensificationStrategy.load_state_dict` with the checkpoint's state on a resumed one;
2. :meth:`~DensificationStrategy.check_sanity` once, before the first step of the run;
3. for every step ``s`` (1-based, as the config's schedules): render, then
   :meth:`~DensificationStrategy.step_pre_backward`, then ``loss.backward()`` and the Adam step
   (and ``zero_grad``), then :meth:`~DensificationStrategy.step_post_backward`;
4. :meth:`~DensificationStrategy.state_dict` whenever a checkpoint is written.

Unlike gsplat, whose strategies are stateless and take a ``state`` dict from the trainer, a
strategy here holds its own state (as a ``torch.optim.Optimizer`` does) and serialises it
with :meth:`~DensificationStrategy.state_dict`, so a resumed run continues bit-identically.

Strategies:

* :class:`DefaultDensification`: 3DGS's adaptive density control with the thresholds and
  schedules of a :class:`~stdloc.mapping.config.GaussianTrainConfig` (what ``stdloc map``
  runs; statistics, clone / split / prune and opacity resets of :mod:`..densify`).
* :class:`NoDensification`: the Gaussians keep their initial count (no densification, no
  pruning, no opacity reset).
"""

from __future__ import annotations

import logging
from abc import ABC, abstractmethod
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import torch

from stdloc.cameras import Camera
from stdloc.mapping import densify
from stdloc.mapping.config import GaussianTrainConfig
from stdloc.mapping.densify import DensifyStats, TrainableGaussians
from stdloc.render import RenderOutput

__all__ = ["DefaultDensification", "DensificationStrategy", "NoDensification", "StepInfo"]

logger = logging.getLogger(__name__)


@dataclass(frozen=True, eq=False)
class StepInfo:
    """What the hooks of a strategy see of one training step.

    Attributes:
        render: the step's render of the current Gaussians. After ``backward``,
            ``render.means2d.grad`` holds the loss gradient w.r.t. the pixel-space 2D means
            # [N, 2]; ``render.radii`` # [N] and ``render.visible`` # [N] bool as rendered.
        camera: the step's view (working resolution; ``width`` x ``height`` pixels).
        extent: the scene extent (:func:`~stdloc.mapping.train.camera_extent` radius).
        generator: the run's CPU generator (checkpointed with the run; draw random numbers
            from it, never from torch's global one, to stay reproducible and resumable).
    """

    render: RenderOutput
    camera: Camera
    extent: float
    generator: torch.Generator


class DensificationStrategy(ABC):
    """How training changes the set of Gaussians; the loop calls only these hooks.

    Subclass it and pass an instance as ``train_gaussians(..., strategy=...)``. Only
    :meth:`step_post_backward` must be written; a strategy with state also overrides
    :meth:`initialize_state`, :meth:`state_dict` and :meth:`load_state_dict` (the state must be
    tensors, numbers, strings, lists and dicts: checkpoints are read with
    ``torch.load(weights_only=True)``).
    """

    @property
    def name(self) -> str:
        """Recorded in checkpoints and ``map.json``; a resume or a complete map with another
        name is refused (default: the class name)."""
        return type(self).__name__

    def initialize_state(self, model: TrainableGaussians) -> None:
        """Start from scratch for ``model``'s initial Gaussians (a fresh run, before step 1)."""
        return None  # nothing to do by default

    def check_sanity(self, model: TrainableGaussians) -> None:
        """Raise ``ValueError`` if this strategy cannot go on with ``model`` (called once per
        run before its first step, after :meth:`initialize_state` or :meth:`load_state_dict`)."""
        return None  # nothing to do by default

    def step_pre_backward(self, model: TrainableGaussians, step: int, info: StepInfo) -> None:
        """Called after rendering step ``step``, before ``loss.backward()``."""
        return None  # nothing to do by default

    @abstractmethod
    def step_post_backward(self, model: TrainableGaussians, step: int, info: StepInfo) -> None:
        """Called after step ``step``'s ``backward`` and Adam step; may change ``model``.

        ``info.render.means2d.grad`` holds the step's screen-space gradients. Changes go
        through :meth:`TrainableGaussians.append` / ``keep`` / ``replace`` (so the Adam state
        follows); the next step renders the changed set.
        """

    def state_dict(self) -> dict[str, Any]:
        """The state a checkpoint stores (default: none)."""
        return {}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Restore :meth:`state_dict`'s state (a resumed run, instead of initialize_state)."""
        return None  # nothing to do by default


class NoDensification(DensificationStrategy):
    """Identity: the Gaussians keep their initial count (no clone, split, prune or reset)."""

    def step_post_backward(self, model: TrainableGaussians, step: int, info: StepInfo) -> None:
        """Nothing to do."""


class DefaultDensification(DensificationStrategy):
    """3DGS adaptive density control at the schedules and thresholds of ``config``.

    Each step below ``config.densify_until`` accumulates the screen-space gradient
    statistics (:class:`~stdloc.mapping.densify.DensifyStats`); at
    :meth:`~GaussianTrainConfig.is_densify_step` steps it clones, splits and prunes
    (:func:`~stdloc.mapping.densify.densify_and_prune`, also pruning too-large Gaussians once
    :meth:`~GaussianTrainConfig.prunes_big`), and at
    :meth:`~GaussianTrainConfig.is_opacity_reset_step` steps it resets the opacities
    (:func:`~stdloc.mapping.densify.reset_opacity`), in that order.

    Args:
        config: the training config whose densification fields apply.

    Attributes:
        stats: statistics since the last densification (None before
            :meth:`initialize_state`). # len == len(model)
    """

    def __init__(self, config: GaussianTrainConfig) -> None:
        self.config = config
        self.stats: DensifyStats | None = None

    def initialize_state(self, model: TrainableGaussians) -> None:
        """Zero statistics for ``model``'s Gaussians."""
        self.stats = DensifyStats.zeros(len(model), model.params["means"].device)

    def check_sanity(self, model: TrainableGaussians) -> None:
        """The statistics must exist and describe ``model``'s Gaussians."""
        if len(self._stats()) != len(model):
            raise ValueError(f"DefaultDensification: {len(self._stats())} statistics for "
                             f"{len(model)} Gaussians")

    def step_post_backward(self, model: TrainableGaussians, step: int, info: StepInfo) -> None:
        """Accumulate the statistics, then densify and reset opacities at their steps."""
        cfg, out = self.config, info.render
        if cfg.gathers_densify_stats(step):
            self._stats().accumulate(out.means2d.grad, out.radii, out.visible,
                                     info.camera.width, info.camera.height)
        if cfg.is_densify_step(step):
            big = cfg.prunes_big(step)
            self.stats, report = densify.densify_and_prune(
                model, self._stats(), grad_threshold=cfg.densify_grad_threshold,
                percent_dense=cfg.percent_dense, extent=info.extent,
                prune_opacity=cfg.prune_opacity, generator=info.generator,
                max_world_size=cfg.prune_world_size * info.extent if big else None,
                max_screen_size=cfg.max_screen_size if big else None,
                max_gaussians=cfg.max_gaussians)
            logger.debug("step %d: %s", step, report)
        if cfg.is_opacity_reset_step(step):
            densify.reset_opacity(model, cfg.opacity_reset_value)
            logger.debug("step %d: opacity reset", step)

    def _stats(self) -> DensifyStats:
        """:attr:`stats`, which must exist."""
        if self.stats is None:
            raise ValueError("DefaultDensification: no statistics; call initialize_state() "
                             "or load_state_dict() first")
        return self.stats

    def state_dict(self) -> dict[str, Any]:
        """The statistics (:meth:`DensifyStats.state_dict`)."""
        return self._stats().state_dict()

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Statistics from :meth:`state_dict`."""
        self.stats = DensifyStats.from_state_dict(state)
