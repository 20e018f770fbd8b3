"""Projection, lifting pixels with depth, rotations and pose errors.

All functions follow the conventions of :mod:`stdloc.cameras` (OpenCV axes, world-to-camera
``w2c``, pixel centres at +0.5, ``(w, x, y, z)`` quaternions). Point functions accept NumPy
arrays or torch tensors and return the same kind; ``K`` and ``w2c`` may be either.
"""

from __future__ import annotations

import math
from typing import TypeVar

import numpy as np
import torch
from scipy.spatial.transform import Rotation

__all__ = [
    "scene_radius",
    "triangulate_observations",
    "look_at",
    "perturb_pose",
    "lift_depth_map",
    "lift_pixels",
    "pixel_centers",
    "pose_errors",
    "project_points",
    "quat_to_rotmat",
    "rotmat_to_quat",
    "transform_points",
]

Array = TypeVar("Array", np.ndarray, torch.Tensor)


def _like(x: np.ndarray | torch.Tensor, ref: Array) -> Array:
    """Convert ``x`` to the array kind, dtype and device of ``ref``."""
    if isinstance(ref, torch.Tensor):
        return torch.as_tensor(x, dtype=ref.dtype, device=ref.device)
    return np.asarray(x.detach().cpu().numpy() if isinstance(x, torch.Tensor) else x,
                      dtype=ref.dtype)


def _floating(x: Array) -> Array:
    """``x`` if it is floating point, else ``x`` as float64 (so that integer points, pixels or
    depths never truncate ``K`` / ``w2c`` when these are cast to their dtype by :func:`_like`)."""
    if isinstance(x, torch.Tensor):
        return x if x.is_floating_point() else x.to(torch.float64)
    x = np.asarray(x)
    return x if np.issubdtype(x.dtype, np.floating) else x.astype(np.float64)


def transform_points(points: Array, T: np.ndarray | torch.Tensor) -> Array:
    """Apply a rigid 4x4 transform to points. points: # [N, 3] -> # [N, 3]"""
    points = _floating(points)
    T = _like(T, points)
    return points @ T[:3, :3].T + T[:3, 3]


def project_points(
    points: Array, K: np.ndarray | torch.Tensor, w2c: np.ndarray | torch.Tensor
) -> tuple[Array, Array]:
    """Project world points to pixels.

    Args:
        points: world points. # [N, 3]
        K: intrinsics. # [3, 3]
        w2c: world-to-camera transform. # [4, 4]

    Returns:
        ``(uv, z)``: continuous pixel coordinates # [N, 2] (pixel centres at +0.5) and camera
        depth # [N]. Points with ``z <= 0`` get non-finite or meaningless ``uv``; mask by ``z``.
    """
    points = _floating(points)
    K = _like(K, points)
    cam = transform_points(points, w2c)
    z = cam[:, 2]
    xy = cam[:, :2] / z[:, None]
    uv = xy * K[[0, 1], [0, 1]] + K[[0, 1], [2, 2]]
    return uv, z


def lift_pixels(
    uv: Array, depth: Array, K: np.ndarray | torch.Tensor, w2c: np.ndarray | torch.Tensor
) -> Array:
    """Lift pixels with camera depth (z, not ray length) to world points.

    Args:
        uv: continuous pixel coordinates (centres at +0.5). # [N, 2]
        depth: camera-space z of each pixel. # [N]
        K: intrinsics. # [3, 3]
        w2c: world-to-camera transform. # [4, 4]

    Returns:
        World points. # [N, 3]
    """
    uv, depth = _floating(uv), _floating(depth)
    K = _like(K, uv)
    w2c = _like(w2c, uv)
    xy = (uv - K[[0, 1], [2, 2]]) / K[[0, 1], [0, 1]]
    ones = torch.ones_like(depth) if isinstance(uv, torch.Tensor) else np.ones_like(depth)
    stack = torch.stack if isinstance(uv, torch.Tensor) else np.stack
    cam = stack([xy[:, 0], xy[:, 1], ones], -1) * depth[:, None]
    R, t = w2c[:3, :3], w2c[:3, 3]
    return (cam - t) @ R  # R^T (cam - t), row-vector form


def pixel_centers(width: int, height: int, like: Array) -> Array:
    """Pixel-centre coordinates ``(u + 0.5, v + 0.5)`` of an image. -> # [H, W, 2] (x, y)"""
    like = _floating(like)
    if isinstance(like, torch.Tensor):
        xs = torch.arange(width, dtype=like.dtype, device=like.device) + 0.5
        ys = torch.arange(height, dtype=like.dtype, device=like.device) + 0.5
        gy, gx = torch.meshgrid(ys, xs, indexing="ij")
        return torch.stack([gx, gy], -1)
    gx, gy = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    return np.stack([gx, gy], -1).astype(like.dtype)


def lift_depth_map(depth: Array, K: np.ndarray | torch.Tensor,
                   w2c: np.ndarray | torch.Tensor) -> Array:
    """Lift every pixel centre of a depth map (camera z) to world points. # [H, W] -> # [H, W, 3]"""
    depth = _floating(depth)
    H, W = depth.shape
    uv = pixel_centers(W, H, depth).reshape(-1, 2)
    return lift_pixels(uv, depth.reshape(-1), K, w2c).reshape(H, W, 3)


def quat_to_rotmat(q: Array) -> Array:
    """Rotation matrices from (w, x, y, z) quaternions (normalised here). # [N, 4] -> # [N, 3, 3]

    Tensors (the Gaussians' rotations, differentiated through while training) are converted
    in torch; arrays by ``scipy.spatial.transform.Rotation`` (4x faster on 100k quaternions).
    """
    if not isinstance(q, torch.Tensor):
        q = np.asarray(q, dtype=np.float64)
        flat = Rotation.from_quat(q.reshape(-1, 4), scalar_first=True).as_matrix()
        return flat.reshape(*q.shape[:-1], 3, 3)
    q = q / q.norm(dim=-1, keepdim=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    rows = [
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ]
    return torch.stack(rows, -1).reshape(*q.shape[:-1], 3, 3)


def rotmat_to_quat(R: np.ndarray) -> np.ndarray:
    """(w, x, y, z) unit quaternion with w >= 0 from a rotation matrix
    (``scipy.spatial.transform.Rotation``; once per pose, never on a per-pixel path).
    # [3, 3] -> # [4]"""
    return Rotation.from_matrix(np.asarray(R, dtype=np.float64)).as_quat(scalar_first=True,
                                                                         canonical=True)


def pose_errors(w2c_est: np.ndarray, w2c_gt: np.ndarray) -> tuple[float, float]:
    """Rotation error in degrees (angle of ``R_gt R_est^T``) and camera-centre distance.

    Args:
        w2c_est: estimated world-to-camera pose. # [4, 4] (or [3, 4])
        w2c_gt: ground-truth world-to-camera pose. # [4, 4] (or [3, 4])

    Returns:
        ``(rotation_error_deg, translation_error)``, the latter in the poses' unit.
    """
    Re, te = np.asarray(w2c_est)[:3, :3], np.asarray(w2c_est)[:3, 3]
    Rg, tg = np.asarray(w2c_gt)[:3, :3], np.asarray(w2c_gt)[:3, 3]
    cos = (np.trace(Rg @ Re.T) - 1.0) / 2.0
    rot = float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))
    trans = float(np.linalg.norm(-Re.T @ te + Rg.T @ tg))
    return rot, trans


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray = (0.0, 0.0, 1.0)) -> np.ndarray:
    """World-to-camera pose (OpenCV axes) of a camera at ``eye`` looking at ``target``.

    Args:
        eye: camera centre. # [3]
        target: point the optical axis passes through. # [3]
        up: world up direction; image "up" (-y) points towards it. # [3]

    Returns:
        ``w2c``. # [4, 4]
    """
    eye, target, up = (np.asarray(v, dtype=np.float64) for v in (eye, target, up))
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-8:
        raise ValueError("look_at: viewing direction is parallel to the up vector")
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])  # rows: camera axes in world coordinates
    w2c = np.eye(4)
    w2c[:3, :3] = R
    w2c[:3, 3] = -R @ eye
    return w2c


def perturb_pose(w2c: np.ndarray, translation: float, degrees: float,
                 rng: np.random.Generator) -> np.ndarray:
    """``w2c`` with the camera rotated by ``degrees`` about a random axis (camera frame) and
    its centre moved by ``translation`` in a random direction. # [4, 4] -> # [4, 4]"""
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    a = np.radians(degrees)
    Kx = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    R = np.eye(3) + np.sin(a) * Kx + (1 - np.cos(a)) * Kx @ Kx
    step = rng.normal(size=3)
    c2w = np.linalg.inv(w2c)
    c2w[:3, :3] = c2w[:3, :3] @ R
    c2w[:3, 3] += step / np.linalg.norm(step) * translation
    return np.linalg.inv(c2w)


def triangulate_observations(projections: np.ndarray, xy: np.ndarray, valid: np.ndarray,
                             max_error_px: float) -> tuple[np.ndarray, np.ndarray]:
    """Linear (DLT) triangulation of points seen in several photos, with a reprojection check.

    Args:
        projections: each observation's projection matrix ``K [R | t]``. # [M, V, 3, 4]
        xy: each observation's pixel position. # [M, V, 2]
        valid: which of the ``V`` slots hold an observation (at least 2 per point). # [M, V]
        max_error_px: largest reprojection error allowed in any observing photo.

    Returns:
        ``(points # [M, 3], ok # [M] bool)``: ok where the point is in front of every photo
        observing it and reprojects within ``max_error_px`` there.
    """
    rows = np.concatenate([xy[..., :1] * projections[..., 2, :] - projections[..., 0, :],
                           xy[..., 1:] * projections[..., 2, :] - projections[..., 1, :]],
                          axis=1)  # [M, 2V, 4]
    rows = rows / np.linalg.norm(rows, axis=2, keepdims=True).clip(1e-12)
    rows = rows * np.concatenate([valid, valid], axis=1)[..., None]
    homogeneous = np.linalg.svd(rows, full_matrices=False)[2][:, -1]  # [M, 4] (thin SVD)
    w = homogeneous[:, 3]
    ok = np.abs(w) > 1e-12
    points = homogeneous[:, :3] / np.where(ok, w, 1.0)[:, None]
    proj = np.einsum("mvij,mj->mvi", projections, np.concatenate(
        [points, np.ones((len(points), 1))], axis=1))  # [M, V, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        err = np.linalg.norm(proj[..., :2] / proj[..., 2:] - xy, axis=2)  # [M, V]
    good = (proj[..., 2] > 0) & (err < max_error_px)
    ok &= (good | ~valid).all(axis=1)
    return points, ok


def scene_radius(points: np.ndarray) -> float:
    """Half the diagonal of the box holding the central 90 % of ``points`` # [N, 3] per axis.

    The scale of :data:`stdloc.evaluate.RELATIVE_THRESHOLDS`: for an object-centric map,
    about the object's radius; percentiles keep a few floaters from inflating it.
    """
    pts = np.asarray(points).reshape(-1, 3)
    if len(pts) == 0:
        return math.nan
    # one axis at a time in float64: the copies the percentiles make are a column's, not all
    spans = [np.diff(np.percentile(pts[:, k].astype(np.float64), [5, 95]))[0] for k in range(3)]
    return float(np.linalg.norm(spans) / 2.0)
