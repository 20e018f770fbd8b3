"""Records every dataset reader yields: frames (image + camera + split) and point clouds."""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from stdloc.cameras import Camera
from stdloc.hashing import views_sha256

__all__ = ["Frame", "PointCloud", "Scene", "SPLITS", "frames_sha256"]

#: Split names: ``train`` frames build the map, ``test`` frames are queries with ground truth.
SPLITS = ("train", "test")


@dataclass(frozen=True)
class Frame:
    """One posed image.

    Attributes:
        name: image name relative to the dataset's image folder (unique within a scene).
        image_path: absolute path of the image file.
        camera: intrinsics at the image's native resolution and the world-to-camera pose.
        split: ``"train"`` (mapping) or ``"test"`` (query).
        depth_path: optional ground-truth depth (``.npy``, camera z in scene units).
        mask_path: optional validity mask for the image (any image file of the image's size;
            white / nonzero = valid pixel, zero = excluded), read by
            :func:`stdloc.data.preprocess.load_mask`.
    """

    name: str
    image_path: Path
    camera: Camera
    split: str
    depth_path: Path | None = None
    mask_path: Path | None = None

    def __post_init__(self) -> None:
        if self.split not in SPLITS:
            raise ValueError(
                f"Frame {self.name!r}: split must be one of {SPLITS}, got {self.split!r}")


@dataclass(frozen=True, eq=False)
class PointCloud:
    """A coloured point cloud (e.g. SfM points) used to initialise Gaussians.

    Attributes:
        xyz: world positions. # [N, 3] float64
        rgb: colours in [0, 1]. # [N, 3] float64
    """

    xyz: np.ndarray
    rgb: np.ndarray

    def __post_init__(self) -> None:
        xyz = np.asarray(self.xyz, dtype=np.float64)
        rgb = np.asarray(self.rgb, dtype=np.float64)
        if xyz.ndim != 2 or xyz.shape[1] != 3:
            raise ValueError(f"PointCloud.xyz must be [N, 3], got {xyz.shape}")
        if rgb.shape != xyz.shape:
            raise ValueError(f"PointCloud.rgb must be {xyz.shape}, got {rgb.shape}")
        object.__setattr__(self, "xyz", xyz)
        object.__setattr__(self, "rgb", rgb)

    def __len__(self) -> int:
        return int(self.xyz.shape[0])


@dataclass(frozen=True)
class Scene:
    """What a dataset reader returns: frames of all splits and the initial points, if any."""

    root: Path
    frames: list[Frame]
    points: PointCloud | None = None
    info: dict = field(default_factory=dict)

    def split(self, name: str) -> list[Frame]:
        """Frames of one split, in reader order."""
        if name not in SPLITS:
            raise ValueError(f"unknown split {name!r}; expected one of {SPLITS}")
        return [f for f in self.frames if f.split == name]


def frames_sha256(frames: Sequence[Frame], preprocess: Sequence[Any] = ()) -> str:
    """SHA-256 over the frames' names, native sizes, intrinsics and poses, then the
    preprocessing records (JSON): what a map built from ``frames`` depends on."""
    return views_sha256(((f.name, f.camera) for f in frames),
                        json.dumps(list(preprocess)).encode())
