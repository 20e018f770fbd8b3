"""``photos.npz``: the mapping photos' keypoints, descriptors and cameras (map stage ``photos``).

What the photo refinement (:mod:`stdloc.localize.photos`) matches a query against: for every
mapping photo, its camera (intrinsics at the resolution its keypoints were detected at, and
its world-to-camera pose) and its keypoints with their descriptors
(:func:`stdloc.features.keypoints.detect_and_describe`). Written by
:mod:`stdloc.mapping.photos`; read and checked by :func:`load_photos`.

Keys of the ``.npz`` (``F`` photos, ``N`` keypoints in all, ``D`` descriptor channels)::

    format        "stdloc-photos"
    version       1
    names         photo names # [F] str
    sizes         (width, height) of the keypoints' resolution # [F, 2] int64
    intrinsics    K at that resolution # [F, 3, 3] float64
    w2c           world-to-camera poses # [F, 4, 4] float64
    offsets       photo f's keypoints are rows offsets[f]:offsets[f + 1] # [F + 1] int64
    keypoints     continuous pixel coordinates # [N, 2] float32
    descriptors   L2-normalised, half precision # [N, D] float16
    points        each keypoint's 3D point triangulated across the photos (NaN: none)
                  # [N, 3] float32
    config        the stage's config (JSON)
"""

from __future__ import annotations

import io
import json
import os
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np
import torch

from stdloc.atomic import atomic_write_bytes, npz_json_object, read_npz
from stdloc.cameras import Camera

__all__ = ["PHOTOS_NPZ", "PhotoDatabase", "PhotoFormatError", "load_photos", "save_photos"]

PHOTOS_NPZ = "photos.npz"
PHOTOS_FORMAT = "stdloc-photos"
PHOTOS_VERSION = 1
#: Keypoints per photo (the strongest) that retrieval by descriptors compares.
RETRIEVAL_KEYPOINTS = 512
_KEYS = ("format", "version", "names", "sizes", "intrinsics", "w2c", "offsets", "keypoints",
         "descriptors", "points", "config")


class PhotoFormatError(ValueError):
    """``photos.npz`` is missing, unreadable or inconsistent (the message says which key)."""


@dataclass(frozen=True, eq=False)
class PhotoDatabase:
    """The mapping photos' sparse features (module docstring for the arrays' shapes)."""

    names: list[str]
    sizes: np.ndarray
    intrinsics: np.ndarray
    w2c: np.ndarray
    offsets: np.ndarray
    keypoints: np.ndarray
    descriptors: np.ndarray
    points: np.ndarray
    config: dict[str, Any]

    def __len__(self) -> int:
        return len(self.names)

    @property
    def centers(self) -> np.ndarray:
        """Camera centres in world coordinates. # [F, 3]"""
        R, t = self.w2c[:, :3, :3], self.w2c[:, :3, 3]
        return -np.einsum("fji,fj->fi", R, t)

    @property
    def axes(self) -> np.ndarray:
        """Viewing directions (camera +z) in world coordinates. # [F, 3]"""
        return self.w2c[:, 2, :3]

    @property
    def photo_of_keypoint(self) -> np.ndarray:
        """The photo each keypoint belongs to. # [N] int64"""
        return np.repeat(np.arange(len(self)), np.diff(self.offsets))

    def projections(self) -> np.ndarray:
        """Each photo's projection matrix ``K [R | t]``. # [F, 3, 4]"""
        return self.intrinsics @ self.w2c[:, :3]

    def nearest(self, w2c: np.ndarray, k: int, extent: float) -> np.ndarray:
        """Indices of the ``k`` photos nearest the pose ``w2c`` # [4, 4]: camera-centre
        distance over ``extent`` plus the viewing directions' angle over 30 deg, smallest
        first. # [k']"""
        center = -w2c[:3, :3].T @ w2c[:3, 3]
        cos = np.clip(self.axes @ w2c[2, :3], -1.0, 1.0)
        cost = (np.linalg.norm(self.centers - center, axis=1) / max(extent, 1e-12)
                + np.degrees(np.arccos(cos)) / 30.0)
        return np.argsort(cost, kind="stable")[:k]

    def camera(self, f: int) -> Camera:
        """Photo ``f``'s camera at its keypoints' resolution."""
        K = self.intrinsics[f]
        return Camera.from_params(K[0, 0], K[1, 1], K[0, 2], K[1, 2], int(self.sizes[f, 0]),
                                  int(self.sizes[f, 1]), self.w2c[f])

    def photo(self, f: int) -> tuple[np.ndarray, torch.Tensor]:
        """Photo ``f``'s keypoints # [K, 2] float64 and descriptors # [K, D] float32."""
        lo, hi = int(self.offsets[f]), int(self.offsets[f + 1])
        return (self.keypoints[lo:hi].astype(np.float64),
                torch.from_numpy(self.descriptors[lo:hi].astype(np.float32)))

    @cached_property
    def retrieval_descriptors(self) -> torch.Tensor:
        """The first (strongest) :data:`RETRIEVAL_KEYPOINTS` descriptors of every photo,
        zero-padded where a photo has fewer. # [F, R, D] float32"""
        out = torch.zeros(len(self), RETRIEVAL_KEYPOINTS, self.descriptors.shape[1])
        for f in range(len(self)):
            lo = int(self.offsets[f])
            hi = min(int(self.offsets[f + 1]), lo + RETRIEVAL_KEYPOINTS)
            out[f, :hi - lo] = torch.from_numpy(self.descriptors[lo:hi].astype(np.float32))
        return out

    @property
    def longest_edge(self) -> int:
        """The largest side the photos' keypoints were detected at."""
        return int(self.sizes.max()) if len(self.sizes) else 0


def save_photos(db: PhotoDatabase, path: str | os.PathLike[str]) -> Path:
    """Write ``photos.npz`` atomically."""
    buf = io.BytesIO()
    np.savez(buf, format=np.array(PHOTOS_FORMAT), version=np.array(PHOTOS_VERSION),
             names=np.array(db.names, dtype=str), sizes=db.sizes.astype(np.int64),
             intrinsics=db.intrinsics.astype(np.float64), w2c=db.w2c.astype(np.float64),
             offsets=db.offsets.astype(np.int64), keypoints=db.keypoints.astype(np.float32),
             descriptors=db.descriptors.astype(np.float16),
             points=db.points.astype(np.float32),
             config=np.array(json.dumps(db.config, sort_keys=True)))
    path = Path(path)
    atomic_write_bytes(path, buf.getvalue())
    return path


def _check_shape(path: Path, data: dict[str, np.ndarray], key: str,
                 shape: tuple[int | None, ...]) -> None:
    """Raise naming ``key`` unless its array has ``shape`` (None: any length there)."""
    got = data[key].shape
    if len(got) != len(shape) or any(s is not None and g != s
                                     for g, s in zip(got, shape, strict=True)):
        want = tuple("*" if s is None else s for s in shape)
        raise PhotoFormatError(f"{path}: key {key!r}: expected shape {want}, got {got}")


def load_photos(path: str | os.PathLike[str], feature_dim: int | None = None) -> PhotoDatabase:
    """Read ``photos.npz``, checking its format, version, keys and shapes.

    Args:
        path: the file.
        feature_dim: the descriptors' expected dimension (the map's extractor), if checked.

    Raises:
        PhotoFormatError: missing or unreadable file, wrong format or version, a missing key
            or an inconsistent shape (the message names the key and both shapes).
    """
    path = Path(path)
    data = read_npz(path, PhotoFormatError, "run `stdloc map` to build the photos stage")
    missing = [k for k in _KEYS if k not in data]
    if missing:
        raise PhotoFormatError(f"{path}: missing keys {missing}")
    if str(data["format"]) != PHOTOS_FORMAT:
        raise PhotoFormatError(f"{path}: key 'format': expected {PHOTOS_FORMAT!r}, got "
                               f"{str(data['format'])!r}")
    if data["version"].shape != () or int(data["version"]) != PHOTOS_VERSION:
        raise PhotoFormatError(f"{path}: key 'version': expected {PHOTOS_VERSION}, got "
                               f"{data['version'].tolist()!r}")
    n_photos = len(data["names"])
    n_points = len(data["keypoints"])
    for key, shape in (("sizes", (n_photos, 2)), ("intrinsics", (n_photos, 3, 3)),
                       ("w2c", (n_photos, 4, 4)), ("offsets", (n_photos + 1,)),
                       ("keypoints", (n_points, 2)), ("descriptors", (n_points, feature_dim)),
                       ("points", (n_points, 3))):
        _check_shape(path, data, key, shape)
    offsets = data["offsets"]
    if offsets[0] != 0 or offsets[-1] != n_points or (np.diff(offsets) < 0).any():
        raise PhotoFormatError(f"{path}: key 'offsets': expected a non-decreasing sequence "
                               f"from 0 to {n_points} (the keypoints' count)")
    config = npz_json_object(data, path, "config", PhotoFormatError)
    return PhotoDatabase([str(n) for n in data["names"]], data["sizes"], data["intrinsics"],
                         data["w2c"], offsets, data["keypoints"], data["descriptors"],
                         data["points"], config)
