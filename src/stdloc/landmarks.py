"""Landmark records (``landmarks.npz``), shared by mapping and localization.

Landmarks are the subset of the map's Feature Gaussians that sparse localization matches
query keypoints against (paper Sec. 3.2). They are sampled by
:mod:`stdloc.mapping.sample_landmarks`; this module holds the record and its file format only.

``landmarks.npz`` holds (L landmarks, D feature dimensions):

=============  ==============  ============================================================
key            array           meaning
=============  ==============  ============================================================
``format``     str             ``"stdloc-landmarks"``
``version``    int             :data:`LANDMARKS_VERSION`
``indices``    [L] int64       rows of the landmarks in ``gaussians.ply``
``positions``  [L, 3] float32  Gaussian centres (world frame)
``features``   [L, D] float32  L2-normalised Gaussian features
``scores``     [L] float32     matching scores (mean cosine to the training features)
``config``     str             JSON of the sampling config
=============  ==============  ============================================================
"""

from __future__ import annotations

import io
import json
import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from stdloc.atomic import atomic_write_bytes, npz_json_object, read_npz

__all__ = ["LANDMARKS_FORMAT", "LANDMARKS_VERSION", "LandmarkFormatError", "Landmarks",
           "load_landmarks", "save_landmarks"]

LANDMARKS_FORMAT = "stdloc-landmarks"
LANDMARKS_VERSION = 1


class LandmarkFormatError(ValueError):
    """A ``landmarks.npz`` file is unreadable or inconsistent; the message names the key."""


@dataclass(frozen=True, eq=False)
class Landmarks:
    """Sampled landmarks.

    Attributes:
        indices: rows in the map's Gaussians. # [L] int64
        positions: world positions. # [L, 3] float32
        features: L2-normalised features. # [L, D] float32
        scores: matching scores. # [L] float32
        config: the sampling config that produced them.
    """

    indices: np.ndarray
    positions: np.ndarray
    features: np.ndarray
    scores: np.ndarray
    config: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        n = len(self.indices)
        for name, arr, shape in [("indices", self.indices, (n,)),
                                 ("positions", self.positions, (n, 3)),
                                 ("scores", self.scores, (n,))]:
            if arr.shape != shape:
                raise ValueError(f"Landmarks.{name}: expected shape {shape}, got {arr.shape}")
        if self.features.ndim != 2 or self.features.shape[0] != n:
            raise ValueError(f"Landmarks.features: expected shape ({n}, D), got "
                             f"{self.features.shape}")

    def __len__(self) -> int:
        return len(self.indices)

    @property
    def feature_dim(self) -> int:
        return int(self.features.shape[1])

    def features_tensor(self, device: torch.device | str = "cpu") -> torch.Tensor:
        """The features as a float32 tensor. -> # [L, D]"""
        return torch.from_numpy(np.ascontiguousarray(self.features, np.float32)).to(device)


def save_landmarks(landmarks: Landmarks, path: str | os.PathLike[str]) -> Path:
    """Write ``landmarks.npz`` atomically."""
    buf = io.BytesIO()
    np.savez(buf, format=np.array(LANDMARKS_FORMAT), version=np.array(LANDMARKS_VERSION),
             indices=landmarks.indices.astype(np.int64),
             positions=landmarks.positions.astype(np.float32),
             features=landmarks.features.astype(np.float32),
             scores=landmarks.scores.astype(np.float32),
             config=np.array(json.dumps(dict(landmarks.config), sort_keys=True)))
    path = Path(path)
    atomic_write_bytes(path, buf.getvalue())
    return path


def load_landmarks(path: str | os.PathLike[str], feature_dim: int | None = None) -> Landmarks:
    """Read ``landmarks.npz``, checking format, version, every key and shape.

    Args:
        path: the file.
        feature_dim: the map's feature dimension, if it should be checked.

    Raises:
        LandmarkFormatError: missing/unreadable file, wrong format or version, a missing key
            or a shape that does not fit (the message names the key and both shapes).
    """
    path = Path(path)
    data = read_npz(path, LandmarkFormatError, "run `stdloc map` to sample landmarks")
    for key in ("format", "version", "indices", "positions", "features", "scores", "config"):
        if key not in data:
            raise LandmarkFormatError(f"{path}: missing key {key!r}")
    if str(data["format"]) != LANDMARKS_FORMAT:
        raise LandmarkFormatError(f"{path}: key 'format': expected {LANDMARKS_FORMAT!r}, got "
                                  f"{str(data['format'])!r}")
    version = data["version"]
    if version.shape != () or not np.issubdtype(version.dtype, np.integer) \
            or int(version) != LANDMARKS_VERSION:
        raise LandmarkFormatError(f"{path}: key 'version': expected {LANDMARKS_VERSION}, got "
                                  f"{version.tolist()!r}")
    if feature_dim is not None and (data["features"].ndim != 2
                                    or data["features"].shape[1] != feature_dim):
        raise LandmarkFormatError(f"{path}: key 'features': expected shape (L, {feature_dim}) "
                                  f"(the map's feature dimension), got {data['features'].shape}")
    config = npz_json_object(data, path, "config", LandmarkFormatError)
    try:
        return Landmarks(indices=data["indices"], positions=data["positions"],
                         features=data["features"], scores=data["scores"], config=config)
    except ValueError as err:
        raise LandmarkFormatError(f"{path}: {err}") from err
