"""Shared pytest fixtures."""

from __future__ import annotations

import contextlib
import subprocess
from collections.abc import Iterator
from pathlib import Path

import pytest
import torch

from stdloc.data.synthetic import SyntheticConfig, generate


def _devices() -> list[str]:
    """The devices here: the CPU, and CUDA where there is one."""
    return ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])


@pytest.fixture(params=_devices())
def device(request: pytest.FixtureRequest) -> torch.device:
    """Each available device in turn (kornia's way): the same assertions run on CUDA
    wherever there is one."""
    return torch.device(request.param)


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


#: The room the end-to-end localization tests map: the demo's room (160x120, 60 mapping views,
#: 20 queries).
SMALL_ROOM = SyntheticConfig()


def small_map_config():
    """The demo's mapping preset (``cpu-quick``) with its scene-specific detector enabled,
    so the suite covers the detector's keypoints (the demo's own map has none: its test
    removes the stage from a copy): ~2.5 min on two CPU cores, every stage."""
    import dataclasses

    from stdloc.mapping.pipeline import get_map_preset

    preset = get_map_preset("cpu-quick")
    return dataclasses.replace(preset, detector=dataclasses.replace(preset.detector,
                                                                    enabled=True))


@pytest.fixture(scope="session")
def small_room(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The dataset of :data:`SMALL_ROOM` (read-only)."""
    return generate(tmp_path_factory.mktemp("small_room") / "room", SMALL_ROOM)


@pytest.fixture(scope="session")
def small_map(small_room: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A complete map (Gaussians, landmarks, detector) of the room (read-only)."""
    from stdloc.data import load_dataset
    from stdloc.mapping.pipeline import build_map

    out = tmp_path_factory.mktemp("small_map") / "map"
    return build_map(load_dataset(small_room), out, small_map_config(), progress=False)


@pytest.fixture(scope="session")
def localizer(small_map: Path):
    """The default :class:`~stdloc.localize.Localizer` of :func:`small_map`."""
    from stdloc.localize import Localizer

    return Localizer.from_map(small_map)


@pytest.fixture(scope="session")
def queries(small_room: Path):
    """The room's 20 query frames (with GT poses)."""
    from stdloc.data import load_dataset

    return load_dataset(small_room).split("test")


@contextlib.contextmanager
def running_server(small_map: Path, tmp_path_factory: pytest.TempPathFactory, key: str,
                   args: list[str], *, timeout_s: float = 240, stop_timeout_s: float = 20,
                   clean_log: bool = True) -> Iterator[tuple[str, subprocess.Popen]]:
    """``stdloc serve room=SMALL_MAP ARGS`` with ``key`` as its API key, in a subprocess on a
    loopback port; yields ``(url, process)`` once ready. After stopping it, asserts that the
    process exited cleanly and (``clean_log``) that its log holds no traceback."""
    from stdloc.service.serve import launch_local, stop

    work = tmp_path_factory.mktemp("server")
    (work / "key").write_text(key + "\n")
    log = work / "server.log"
    proc, url = launch_local([f"room={small_map}"], ["--api-key-file", str(work / "key"), *args],
                             log=log, timeout_s=timeout_s)
    try:
        yield url, proc
    finally:
        stop(proc, timeout_s=stop_timeout_s)
    assert proc.returncode == 0 or proc.returncode < 0, log.read_text()
    assert not clean_log or "Traceback" not in log.read_text(), log.read_text()


@pytest.fixture(scope="session")
def query(queries):
    """The first query as ``(rgb # [H, W, 3] uint8, camera, image path)``."""
    import numpy as np
    from PIL import Image

    frame = queries[0]
    with Image.open(frame.image_path) as im:
        return np.asarray(im.convert("RGB")), frame.camera, Path(frame.image_path)


@pytest.fixture(scope="session")
def temple_ring() -> Path:
    """The corrected real temple-ring scene of ../shared/realdata (read-only); skips with the
    folder's name when it is absent."""
    from stdloc.paths import realdata_dir

    root = realdata_dir() / "temple-ring"
    if not root.is_dir():
        pytest.skip(f"real data not found: {root} (set STDLOC_REALDATA_DIR)")
    return root


@pytest.fixture(scope="session")
def temple_map(temple_ring: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A complete ``cpu-quick`` map of temple-ring's 38 mapping photos at 160 px (the
    preset's resolution; about 3 min on two CPU cores), read-only."""
    from stdloc.data import load_dataset
    from stdloc.mapping.pipeline import build_map

    out = tmp_path_factory.mktemp("temple_map") / "map"
    return build_map(load_dataset(temple_ring), out, small_map_config(), progress=False)
