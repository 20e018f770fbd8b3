"""SIFT features of posed images, their descriptor matching, pose-based pairs and epipolar check.

The steps :func:`stdloc.mapping.triangulate.triangulate_frames` runs before triangulation (see
its module docstring for the choices): COLMAP's CPU SIFT (:func:`extract_sift`), COLMAP's
matching rule in torch (:func:`match_descriptors`), image pairs chosen from the poses alone
(:func:`select_pairs`) and the check of matches against the epipolar lines of known poses.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pycolmap
import torch
from PIL import Image

from stdloc.cameras import Camera
from stdloc.imageio import read_image
from stdloc.threads import torch_threads

__all__ = [
    "SiftFeatures",
    "descriptor_tensor",
    "epipolar_distances",
    "extract_sift",
    "match_descriptors",
    "select_pairs",
    "sift_extractor",
]

#: COLMAP stores SIFT descriptors as ``round(512 * d)`` of unit-length float descriptors.
_DESCRIPTOR_SCALE = 512.0


@dataclass(frozen=True, eq=False)
class SiftFeatures:
    """SIFT features of one image at its native resolution.

    Attributes:
        keypoints: ``x, y, a11, a12, a21, a22`` (position with pixel centres at +0.5 and the
            affine shape, COLMAP's layout). # [N, 6] float32
        descriptors: COLMAP's uint8 SIFT descriptors. # [N, 128] uint8
        width: image width in pixels.
        height: image height in pixels.
    """

    keypoints: np.ndarray
    descriptors: np.ndarray
    width: int
    height: int

    def __len__(self) -> int:
        return int(self.keypoints.shape[0])

    @property
    def xy(self) -> np.ndarray:
        """Keypoint positions. # [N, 2] float64"""
        return self.keypoints[:, :2].astype(np.float64)


def sift_extractor(max_num_features: int, num_threads: int) -> pycolmap.FeatureExtractor:
    """COLMAP's CPU SIFT extractor with default settings except the feature count."""
    options = pycolmap.FeatureExtractionOptions()
    options.num_threads = num_threads
    options.sift.max_num_features = max_num_features
    return pycolmap.FeatureExtractor.create(options, pycolmap.Device.cpu)


def extract_sift(image: str | os.PathLike[str] | np.ndarray, max_image_size: int = 1024,
                 max_num_features: int = 8192, num_threads: int = 2,
                 extractor: pycolmap.FeatureExtractor | None = None) -> SiftFeatures:
    """COLMAP SIFT of one image, downscaled to ``max_image_size`` and mapped back.

    Args:
        image: an image file, or RGB / grey pixels (uint8, or float in [0, 1]).
            # [H, W, 3] or [H, W]
        max_image_size: the longest side SIFT sees (never upsampled).
        max_num_features: features kept at most.
        num_threads: extractor threads (ignored when ``extractor`` is given).
        extractor: a reusable extractor (:func:`sift_extractor`).

    Returns:
        :class:`SiftFeatures` in the image's native pixel coordinates.

    Raises:
        FileNotFoundError: ``image`` is a path that does not exist.
        ValueError: the pixel array has a wrong shape.
    """
    if isinstance(image, (str, os.PathLike)):
        path = Path(image)
        if not path.is_file():
            raise FileNotFoundError(f"image file not found: {path}")
        grey = Image.fromarray(read_image(path, "L"))
    else:
        arr = np.asarray(image)
        if arr.ndim == 3 and arr.shape[2] == 3:
            arr = arr.astype(np.float32) @ np.array([0.299, 0.587, 0.114], np.float32)
        elif arr.ndim != 2:
            raise ValueError(f"image must be [H, W, 3] or [H, W], got shape {arr.shape}")
        if np.issubdtype(np.asarray(image).dtype, np.floating):
            arr = arr * 255.0
        grey = Image.fromarray(np.clip(np.round(arr), 0, 255).astype(np.uint8))
    width, height = grey.size
    scale = min(1.0, max_image_size / max(width, height))
    if scale < 1.0:
        grey = grey.resize((max(1, round(width * scale)), max(1, round(height * scale))),
                           Image.Resampling.LANCZOS)
    pixels = np.ascontiguousarray(np.asarray(grey, dtype=np.float32) / 255.0)  # [h, w]
    if extractor is None:
        extractor = sift_extractor(max_num_features, num_threads)
    kps, desc = extractor.extract_from_float32_array(pixels)
    sx, sy = width / grey.size[0], height / grey.size[1]
    keypoints = np.array([[k.x, k.y, k.a11, k.a12, k.a21, k.a22] for k in kps],
                         dtype=np.float32).reshape(-1, 6)
    # continuous coordinates with pixel centres at +0.5 scale without a half-pixel shift
    keypoints[:, [0, 2, 3]] *= sx
    keypoints[:, [1, 4, 5]] *= sy
    return SiftFeatures(keypoints, np.ascontiguousarray(desc.data, dtype=np.uint8)
                        .reshape(-1, 128), width, height)


def descriptor_tensor(descriptors: np.ndarray | torch.Tensor) -> torch.Tensor:
    """uint8 COLMAP descriptors -> float32 (about unit length). # [N, 128]"""
    if isinstance(descriptors, torch.Tensor):
        return descriptors.float() / _DESCRIPTOR_SCALE
    return torch.from_numpy(np.asarray(descriptors, dtype=np.float32)) / _DESCRIPTOR_SCALE


def match_descriptors(desc1: np.ndarray | torch.Tensor, desc2: np.ndarray | torch.Tensor,
                      max_ratio: float = 0.8, max_distance: float = 0.7,
                      chunk: int = 4096, threads: int | None = None) -> np.ndarray:
    """COLMAP's SIFT matching rule: mutual nearest neighbours passing the ratio test both ways.

    The distance of two descriptors is the angle ``acos(d1 . d2)`` of their unit versions
    (uint8 / 512, as COLMAP). A match ``(i, j)`` needs ``j`` to be ``i``'s nearest neighbour
    and ``i`` to be ``j``'s, each with best angle ``< max_ratio *`` second-best angle and
    ``<= max_distance``.

    Args:
        desc1: uint8 descriptors (or their float / 512 tensor). # [N, 128]
        desc2: uint8 descriptors (or their float / 512 tensor). # [M, 128]
        max_ratio: ratio test threshold.
        max_distance: largest accepted angle in radians.
        chunk: rows of ``desc1`` scored at once (bounds memory to ``chunk x M`` floats).
        threads: torch threads of the similarity products (None: the current number).

    Returns:
        ``(index in desc1, index in desc2)`` rows, sorted by the first. # [K, 2] int64
    """
    a = desc1 if isinstance(desc1, torch.Tensor) and desc1.is_floating_point() else \
        descriptor_tensor(desc1)
    b = desc2 if isinstance(desc2, torch.Tensor) and desc2.is_floating_point() else \
        descriptor_tensor(desc2)
    n, m = a.shape[0], b.shape[0]
    if n < 2 or m < 2:  # the ratio test needs a second neighbour on both sides
        return np.zeros((0, 2), dtype=np.int64)
    # two products (a b^T and b a^T) instead of one: top-k along a strided dimension is
    # several times slower than the second product (and a transposed copy no faster). The
    # products use the caller's torch threads: on 2 idle cores, two 8.7k x 8.7k matchings
    # take 0.69 s with two threads against 1.28 s with one (docs/tuning.md, "A faster step").
    with torch_threads(threads):
        row_top, row_arg = _best_two(a, b, chunk)
        col_top, col_arg = _best_two(b, a, chunk)
    row_ok = _ratio_ok(row_top.numpy(), max_ratio, max_distance)  # [N]
    col_ok = _ratio_ok(col_top.numpy(), max_ratio, max_distance)  # [M]
    i = np.arange(n)
    j = row_arg.numpy()
    keep = row_ok & col_ok[j] & (col_arg.numpy()[j] == i)
    return np.stack([i[keep], j[keep]], axis=1).astype(np.int64)


def _best_two(a: torch.Tensor, b: torch.Tensor, chunk: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Two largest similarities of each row of ``a`` to ``b`` and the best index. [N, 2], [N]"""
    tops, args = [], []
    for s in range(0, a.shape[0], chunk):
        top, arg = (a[s:s + chunk] @ b.T).topk(2, dim=1)
        tops.append(top)
        args.append(arg[:, 0])
    return torch.cat(tops), torch.cat(args)


def _ratio_ok(top2: np.ndarray, max_ratio: float, max_distance: float) -> np.ndarray:
    """COLMAP's ratio and distance test on the two best similarities per row. # [K, 2] -> [K]"""
    ang = np.arccos(np.clip(top2, -1.0, 1.0))
    return (ang[:, 0] < max_ratio * ang[:, 1]) & (ang[:, 0] <= max_distance)


def select_pairs(cameras: Sequence[Camera], pairs_per_image: int,
                 max_axis_angle_deg: float = 90.0) -> list[tuple[int, int]]:
    """Image pairs to match, chosen from the poses alone.

    Each image is paired with its ``pairs_per_image`` lowest-scoring other images under
    ``d_ij / d_nn + a_ij / a_nn``: ``d`` the distance of the camera centres, ``a`` the angle of
    the optical axes, ``d_nn`` / ``a_nn`` the median over images of the nearest other image's
    distance / angle (floored to stay positive). Pairs with ``a_ij > max_axis_angle_deg`` are
    never chosen.

    Args:
        cameras: the posed cameras.
        pairs_per_image: neighbours per image.
        max_axis_angle_deg: largest optical-axis angle of a pair.

    Returns:
        Sorted unique pairs ``(i, j)`` with ``i < j``.
    """
    n = len(cameras)
    if n < 2:
        return []
    centers = np.stack([c.center for c in cameras])  # [N, 3]
    axes = np.stack([c.R[2] for c in cameras])  # [N, 3] optical axes in world coordinates
    dist = np.linalg.norm(centers[:, None] - centers[None], axis=-1)  # [N, N]
    angle = np.degrees(np.arccos(np.clip(axes @ axes.T, -1.0, 1.0)))  # [N, N]
    off = ~np.eye(n, dtype=bool)
    d_nn = float(np.median(np.where(off, dist, np.inf).min(axis=1)))
    a_nn = float(np.median(np.where(off, angle, np.inf).min(axis=1)))
    scale = float(np.median(dist[off]))
    d_nn = max(d_nn, 1e-3 * scale, 1e-12)
    a_nn = max(a_nn, 1.0)
    score = np.where(off & (angle <= max_axis_angle_deg), dist / d_nn + angle / a_nn, np.inf)
    pairs: set[tuple[int, int]] = set()
    for i in range(n):
        order = np.argsort(score[i], kind="stable")[:pairs_per_image]
        pairs.update((min(i, int(j)), max(i, int(j))) for j in order if np.isfinite(score[i, j]))
    return sorted(pairs)


def epipolar_distances(cam1: Camera, cam2: Camera, xy1: np.ndarray, xy2: np.ndarray
                       ) -> np.ndarray:
    """The larger of the two point-to-epipolar-line distances (px) of matched pixels under
    the cameras' poses and intrinsics. ``xy1``, ``xy2``: # [K, 2] -> # [K]"""
    rel = cam2.w2c @ cam1.c2w  # cam1 -> cam2
    t = rel[:3, 3]
    skew = np.array([[0.0, -t[2], t[1]], [t[2], 0.0, -t[0]], [-t[1], t[0], 0.0]])
    fund = np.linalg.inv(cam2.K).T @ (skew @ rel[:3, :3]) @ np.linalg.inv(cam1.K)
    h1 = np.concatenate([xy1, np.ones((len(xy1), 1))], axis=1)  # [K, 3]
    h2 = np.concatenate([xy2, np.ones((len(xy2), 1))], axis=1)
    l2, l1 = h1 @ fund.T, h2 @ fund  # lines in image 2, in image 1
    alg = np.abs(np.sum(l2 * h2, axis=1))
    e2 = alg / np.maximum(np.linalg.norm(l2[:, :2], axis=1), 1e-12)
    e1 = alg / np.maximum(np.linalg.norm(l1[:, :2], axis=1), 1e-12)
    return np.maximum(e1, e2)
