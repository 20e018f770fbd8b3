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
    vocabulary    (version 2) the retrieval index's visual words # [C, D] float32
    retrieval_index  (version 2) the photos' VLAD vectors, a serialised faiss index
                  (:mod:`stdloc.retrieval`) # [B] uint8

The file is written streamed (``np.savez`` into an atomic temp file: the arrays may be
memory-mapped themselves) and read memory-mapped (:func:`stdloc.atomic.read_npz`): the
keypoints, descriptors and points stay on disk and each query reads only the photos it
matches. A version-1 file (no index) is read and its index built in memory.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from stdloc.atomic import atomic_write, npz_json_object, read_npz
from stdloc.cameras import Camera
from stdloc.retrieval import GlobalIndex, build_global_index, index_photos

__all__ = ["PHOTOS_NPZ", "PhotoDatabase", "PhotoFormatError", "load_photos", "save_photos"]

PHOTOS_NPZ = "photos.npz"
PHOTOS_FORMAT = "stdloc-photos"
PHOTOS_VERSION = 2
#: Keypoints per photo (the strongest) that retrieval by descriptors compares.
RETRIEVAL_KEYPOINTS = 512
#: Visual words of the retrieval index (:mod:`stdloc.retrieval`): the photos stage's default
#: and what a version-1 file's index is built with.
DEFAULT_RETRIEVAL_WORDS = 32
_KEYS = ("format", "version", "names", "sizes", "intrinsics", "w2c", "offsets", "keypoints",
         "descriptors", "points", "config")
_INDEX_KEYS = ("vocabulary", "retrieval_index")
#: Arrays of at least this many bytes are memory-mapped when a file is read.
_MMAP_MIN_BYTES = 1 << 16

logger = logging.getLogger(__name__)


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
    index: GlobalIndex | None = None

    def __len__(self) -> int:
        return len(self.names)

    @classmethod
    def random(cls, cameras: Sequence[Camera], per_photo: int, dim: int, seed: int = 0
               ) -> PhotoDatabase:
        """Photos of random unit descriptors (each photo its own) and uniform keypoint
        positions at ``cameras``, with no tracks and no index: a database of any size for
        measuring the photo path's cost (tests, ``benchmarks/``), not a scene."""
        rng = np.random.default_rng(seed)
        n = len(cameras) * per_photo
        desc = rng.normal(size=(n, dim)).astype(np.float32)
        desc /= np.linalg.norm(desc, axis=1, keepdims=True)
        sizes = np.array([[c.width, c.height] for c in cameras])
        xy = rng.uniform(0, 1, (n, 2)) * np.repeat(sizes, per_photo, axis=0)
        return cls([f"p{i}.png" for i in range(len(cameras))], sizes,
                   np.stack([c.K for c in cameras]), np.stack([c.w2c for c in cameras]),
                   np.arange(len(cameras) + 1) * per_photo, xy.astype(np.float32),
                   desc.astype(np.float16), np.full((n, 3), np.nan, np.float32), {})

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

    def spread(self, sample: int) -> np.ndarray:
        """Up to ``sample`` photo indices evenly spread over the database, in order. # [S]"""
        if not len(self):
            return np.zeros(0, dtype=np.int64)
        return np.unique(np.linspace(0, len(self) - 1, min(sample, len(self))).round()
                         .astype(np.int64))

    def depth_scale(self, sample: int = 64) -> float | None:
        """The photos' typical scene depth: the median depth of the tracked keypoints' 3D
        points in up to ``sample`` photos evenly spread (None: no tracked keypoint there).
        Unlike the camera extent it does not grow with the area the photos cover."""
        depths = [np.zeros(0)]
        for f in self.spread(sample):
            points = np.asarray(self.points[self.offsets[f]:self.offsets[f + 1]], np.float64)
            points = points[np.isfinite(points[:, 0])]  # [T, 3]
            z = points @ self.w2c[f, 2, :3] + self.w2c[f, 2, 3]
            depths.append(z[z > 0])
        found = np.concatenate(depths)
        return float(np.median(found)) if len(found) else None

    def nearest(self, w2c: np.ndarray, k: int, extent: float) -> np.ndarray:
        """Indices of the ``k`` photos nearest the pose ``w2c`` # [4, 4]: camera-centre
        distance over ``extent`` (the distance scale) plus the viewing directions' angle over
        30 deg, smallest first. # [k']"""
        center = -w2c[:3, :3].T @ w2c[:3, 3]
        cos = np.clip(self.axes @ w2c[2, :3], -1.0, 1.0)
        cost = (np.linalg.norm(self.centers - center, axis=1) / max(extent, 1e-12)
                + np.degrees(np.arccos(cos)) / 30.0)
        if 0 < k < len(cost):  # the k smallest in O(F), ties broken by index as a stable sort
            near = np.nonzero(cost <= np.partition(cost, k - 1)[k - 1])[0]
            return near[np.argsort(cost[near], kind="stable")][:k]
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

    def retrieval_descriptors(self, f: int) -> torch.Tensor:
        """Photo ``f``'s first (strongest) :data:`RETRIEVAL_KEYPOINTS` descriptors.
        # [R', D] float32"""
        lo = int(self.offsets[f])
        hi = min(int(self.offsets[f + 1]), lo + RETRIEVAL_KEYPOINTS)
        return torch.from_numpy(self.descriptors[lo:hi].astype(np.float32))

    def photo_descriptors(self) -> Iterator[np.ndarray]:
        """Every photo's descriptors in turn, read one photo at a time. # [K_f, D] float32"""
        for f in range(len(self)):
            yield np.asarray(self.descriptors[self.offsets[f]:self.offsets[f + 1]],
                             dtype=np.float32)

    def with_index(self, num_words: int, seed: int = 0) -> PhotoDatabase:
        """This database with its retrieval index built (:mod:`stdloc.retrieval`): a
        vocabulary of ``num_words`` words trained on up to
        :data:`~stdloc.retrieval.VOCABULARY_SAMPLE_PER_PHOTO` strongest descriptors per
        photo, one VLAD vector per photo."""
        index = index_photos(self.photo_descriptors, len(self), num_words, seed)
        if index is None:
            return self
        return dataclasses.replace(self, index=index)

    @property
    def longest_edge(self) -> int:
        """The largest side the photos' keypoints were detected at."""
        return int(self.sizes.max()) if len(self.sizes) else 0


def save_photos(db: PhotoDatabase, path: str | os.PathLike[str]) -> Path:
    """Write ``photos.npz`` atomically and streamed (each array is copied in blocks, so
    memory-mapped arrays are never read whole). A database without a retrieval index gets
    one of :data:`DEFAULT_RETRIEVAL_WORDS` words."""
    if db.index is None and len(db):
        db = db.with_index(DEFAULT_RETRIEVAL_WORDS)
    arrays: dict[str, Any] = {
        "format": np.array(PHOTOS_FORMAT), "version": np.array(PHOTOS_VERSION),
        "names": np.array(db.names, dtype=str), "sizes": db.sizes.astype(np.int64),
        "intrinsics": db.intrinsics.astype(np.float64), "w2c": db.w2c.astype(np.float64),
        "offsets": db.offsets.astype(np.int64),
        "keypoints": _as_dtype(db.keypoints, np.float32),
        "descriptors": _as_dtype(db.descriptors, np.float16),
        "points": _as_dtype(db.points, np.float32),
        "config": np.array(json.dumps(db.config, sort_keys=True))}
    if db.index is not None:
        arrays["vocabulary"] = db.index.vocabulary
        arrays["retrieval_index"] = db.index.to_bytes()
    else:  # no photos: an empty index
        empty = build_global_index([], np.zeros((1, db.descriptors.shape[1]), np.float32))
        arrays["vocabulary"] = empty.vocabulary
        arrays["retrieval_index"] = empty.to_bytes()
    return atomic_write(path, lambda f: np.savez(f, **arrays))


def _as_dtype(array: np.ndarray, dtype: type) -> np.ndarray:
    """``array`` itself when it has ``dtype`` (a memory map stays one), else a converted
    copy."""
    return array if array.dtype == dtype else array.astype(dtype)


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
    data = read_npz(path, PhotoFormatError, "run `stdloc map` to build the photos stage",
                    mmap_min_bytes=_MMAP_MIN_BYTES)
    missing = [k for k in _KEYS if k not in data]
    if missing:
        raise PhotoFormatError(f"{path}: missing keys {missing}")
    if str(data["format"]) != PHOTOS_FORMAT:
        raise PhotoFormatError(f"{path}: key 'format': expected {PHOTOS_FORMAT!r}, got "
                               f"{str(data['format'])!r}")
    if data["version"].shape != () or int(data["version"]) not in (1, PHOTOS_VERSION):
        raise PhotoFormatError(f"{path}: key 'version': expected 1 or {PHOTOS_VERSION}, got "
                               f"{data['version'].tolist()!r}")
    version = int(data["version"])
    missing = [k for k in _INDEX_KEYS if k not in data] if version >= 2 else []
    if missing:
        raise PhotoFormatError(f"{path}: missing keys {missing}")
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
    db = PhotoDatabase([str(n) for n in data["names"]], data["sizes"], data["intrinsics"],
                       data["w2c"], offsets, data["keypoints"], data["descriptors"],
                       data["points"], config)
    if version == 1:
        logger.info("%s: a version-1 photo file without a retrieval index; building it in "
                    "memory (rebuild the photos stage to store it)", path)
        return db.with_index(DEFAULT_RETRIEVAL_WORDS)
    vocabulary = np.asarray(data["vocabulary"])
    if vocabulary.ndim != 2 or vocabulary.shape[1] != data["descriptors"].shape[1]:
        raise PhotoFormatError(f"{path}: key 'vocabulary': expected shape (*, "
                               f"{data['descriptors'].shape[1]}), got {vocabulary.shape}")
    try:
        index = GlobalIndex.from_bytes(vocabulary, np.asarray(data["retrieval_index"]))
    except (RuntimeError, ValueError) as err:
        raise PhotoFormatError(f"{path}: key 'retrieval_index': not a readable index "
                               f"({err})") from err
    if len(index) != n_photos:
        raise PhotoFormatError(f"{path}: key 'retrieval_index': expected {n_photos} photos, "
                               f"got {len(index)}")
    return dataclasses.replace(db, index=index)
