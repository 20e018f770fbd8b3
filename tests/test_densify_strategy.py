"""Tests of densification strategies: the hooks the training loop calls, and what they do.

Runs use the tiny synthetic room and :func:`test_train.tiny_config` (12 steps, densification
at steps 4 and 8, opacity reset at 8, a checkpoint every 5 steps); each takes a few seconds.
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from stdloc.data.frames import PointCloud
from stdloc.data.synthetic import load_synthetic
from stdloc.features import DenseExtractor, create_extractor
from stdloc.gaussians import FeatureGaussians
from stdloc.mapdir import CACHE_DIR, GAUSSIANS_PLY, MAP_JSON
from stdloc.mapping.densify import PARAM_NAMES, DensifyStats, TrainableGaussians
from stdloc.mapping.strategy import (
    DefaultDensification,
    DensificationStrategy,
    NoDensification,
    StepInfo,
)
from stdloc.mapping.train import camera_extent, load_views, train_gaussians
from test_train import _weights_dir, tiny_config


@pytest.fixture(scope="module")
def alike_t() -> DenseExtractor:
    """Pretrained ALIKE-T from the shared weights."""
    return create_extractor("alike-t", weights=_weights_dir() / "alike-t.pth")


def _stage(map_dir: Path) -> dict[str, Any]:
    return json.loads((map_dir / MAP_JSON).read_text())["stages"]["gaussians"]


def _counts(tiny_synthetic_dataset: Path, map_dir: Path, alike_t: DenseExtractor,
            strategy: DensificationStrategy | None,
            cache_from: Path | None = None) -> dict[int, int]:
    """Train ``tiny_config`` with ``strategy``; the Gaussian count after every step.

    The feature cache is kept, and copied from ``cache_from`` first (saves the extraction).
    """
    if cache_from is not None:
        shutil.copytree(cache_from / CACHE_DIR, map_dir / CACHE_DIR)
    counts: dict[int, int] = {}
    train_gaussians(load_synthetic(tiny_synthetic_dataset), map_dir,
                    tiny_config(checkpoint_every=0), extractor=alike_t, progress=False,
                    strategy=strategy, keep_feature_cache=True,
                    callback=lambda step, model: counts.__setitem__(step, len(model)))
    return counts


def test_no_densification_keeps_the_initial_count_and_the_default_follows_the_config(
        tiny_synthetic_dataset: Path, alike_t: DenseExtractor, tmp_path: Path) -> None:
    scene = load_synthetic(tiny_synthetic_dataset)
    n0 = len(scene.points)  # cpu-quick's init='auto' starts from the dataset's 3000 points
    none = _counts(tiny_synthetic_dataset, tmp_path / "none", alike_t, NoDensification())
    assert none == dict.fromkeys(range(1, 13), n0)
    assert _stage(tmp_path / "none")["num_gaussians"] == n0
    assert _stage(tmp_path / "none")["densification"] == "NoDensification"

    default = _counts(tiny_synthetic_dataset, tmp_path / "default", alike_t, None,
                      tmp_path / "none")
    # the count changes only at the densification steps 4 and 8 of the config
    changes = [s for s in range(1, 13) if default[s] != default.get(s - 1, n0)]
    assert changes == [4, 8] and default[12] > n0
    assert _stage(tmp_path / "default")["densification"] == "DefaultDensification"
    # passing the default explicitly is the same as passing None: byte-identical Gaussians
    explicit = _counts(tiny_synthetic_dataset, tmp_path / "explicit", alike_t,
                       DefaultDensification(tiny_config(checkpoint_every=0)), tmp_path / "none")
    assert explicit == default
    assert ((tmp_path / "explicit" / GAUSSIANS_PLY).read_bytes()
            == (tmp_path / "default" / GAUSSIANS_PLY).read_bytes())


class _Recording(DensificationStrategy):
    """Records every hook call; keeps every other Gaussian after step 3 (a custom pruning);
    its state is the number of post-backward calls (checkpointed)."""

    def __init__(self) -> None:
        self.calls: list[tuple[Any, ...]] = []
        self.posts = 0

    def initialize_state(self, model: TrainableGaussians) -> None:
        self.calls.append(("initialize_state", len(model)))
        self.posts = 0

    def check_sanity(self, model: TrainableGaussians) -> None:
        self.calls.append(("check_sanity", len(model)))

    def step_pre_backward(self, model: TrainableGaussians, step: int, info: StepInfo) -> None:
        assert info.render.means2d.grad is None  # not yet differentiated
        self.calls.append(("pre", step))

    def step_post_backward(self, model: TrainableGaussians, step: int, info: StepInfo) -> None:
        grad = info.render.means2d.grad
        assert grad is not None and grad.shape == (len(model), 2)
        assert info.render.radii.shape == info.render.visible.shape == (len(model),)
        assert (info.camera.width, info.camera.height) == (80, 60)
        assert isinstance(info.generator, torch.Generator) and info.extent > 0
        self.calls.append(("post", step, info.extent))
        self.posts += 1
        if step == 3:
            keep = torch.zeros(len(model), dtype=torch.bool)
            keep[::2] = True
            model.keep(keep)

    def state_dict(self) -> dict[str, Any]:
        return {"posts": self.posts}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        self.calls.append(("load_state_dict", dict(state)))
        self.posts = int(state["posts"])


class _InterruptError(Exception):
    pass


def test_a_custom_strategy_gets_its_hooks_and_is_checkpointed(
        tiny_synthetic_dataset: Path, alike_t: DenseExtractor, tmp_path: Path) -> None:
    scene = load_synthetic(tiny_synthetic_dataset)
    n0 = len(scene.points)
    _, extent = camera_extent([v.camera for v in load_views(scene.split("train"), None)])
    first = _Recording()

    def interrupt(step: int, model: TrainableGaussians) -> None:
        if step == 7:
            raise _InterruptError

    with pytest.raises(_InterruptError):
        train_gaussians(scene, tmp_path, tiny_config(), extractor=alike_t, progress=False,
                        strategy=first, callback=interrupt)
    per_step = [c for s in range(1, 8) for c in (("pre", s), ("post", s, extent))]
    assert first.calls == [("initialize_state", n0), ("check_sanity", n0), *per_step]

    # the checkpoint of step 5 refuses another strategy ...
    with pytest.raises(ValueError, match="strategy '_Recording', not 'DefaultDensification'"):
        train_gaussians(scene, tmp_path, tiny_config(), extractor=alike_t, progress=False)
    # ... and resumes this one from its state (5 post-backward calls), not from scratch
    second = _Recording()
    train_gaussians(scene, tmp_path, tiny_config(), extractor=alike_t, progress=False,
                    strategy=second)
    per_step = [c for s in range(6, 13) for c in (("pre", s), ("post", s, extent))]
    assert second.calls == [("load_state_dict", {"posts": 5}),
                            ("check_sanity", (n0 + 1) // 2), *per_step]
    assert second.posts == 12
    assert _stage(tmp_path)["num_gaussians"] == (n0 + 1) // 2  # the custom pruning held
    assert _stage(tmp_path)["densification"] == "_Recording"
    # a complete map built with another strategy is not taken for this one
    with pytest.raises(ValueError, match="densification: '_Recording' vs 'NoDensification'"):
        train_gaussians(scene, tmp_path, tiny_config(), extractor=alike_t, progress=False,
                        strategy=NoDensification())


def test_default_strategy_state_round_trip_and_sanity() -> None:
    gen = torch.Generator().manual_seed(0)
    points = PointCloud(torch.rand(5, 3, generator=gen).double().numpy(), np.full((5, 3), 0.5))
    model = TrainableGaussians(FeatureGaussians.from_point_cloud(points, 4, sh_degree=1),
                               dict.fromkeys(PARAM_NAMES, 1e-3))
    strategy = DefaultDensification(tiny_config())
    with pytest.raises(ValueError, match="no statistics"):
        strategy.check_sanity(model)
    strategy.initialize_state(model)
    strategy.check_sanity(model)
    strategy.stats.count += 2  # state after some steps
    again = DefaultDensification(tiny_config())
    again.load_state_dict(strategy.state_dict())
    assert torch.equal(again.stats.count, torch.full((5,), 2))
    again.load_state_dict(DensifyStats.zeros(4).state_dict())
    with pytest.raises(ValueError, match="4 statistics for 5 Gaussians"):
        again.check_sanity(model)
    assert NoDensification().state_dict() == {} and NoDensification().name == "NoDensification"
