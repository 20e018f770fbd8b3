"""Shared pytest fixtures."""

from __future__ import annotations

from pathlib import Path

import pytest

from stdloc.data.synthetic import SyntheticConfig, generate


@pytest.fixture(scope="session")
def tiny_synthetic_config() -> SyntheticConfig:
    """A small, fast synthetic-room config (80x60, 16 train + 6 test views, 3000 points)."""
    return SyntheticConfig(seed=3, width=80, height=60, num_train=16, num_test=6,
                           num_points=3000)


@pytest.fixture(scope="session")
def tiny_synthetic_dataset(tmp_path_factory: pytest.TempPathFactory,
                           tiny_synthetic_config: SyntheticConfig) -> Path:
    """The dataset of :func:`tiny_synthetic_config`, generated once per session (read-only)."""
    return generate(tmp_path_factory.mktemp("synthetic") / "room", tiny_synthetic_config)
