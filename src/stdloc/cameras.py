"""Pinhole cameras and the conventions every stdloc stage shares.

Conventions (written once, here):

* Camera axes are OpenCV's: x right, y down, z forward (into the scene).
* A pose is the world-to-camera rigid transform ``w2c`` (4x4): ``X_cam = R @ X_world + t``.
* Intrinsics ``K`` (3x3) always belong to one resolution ``(width, height)``.
* Pixel centres sit at +0.5: the pixel with integer index ``(u, v)`` covers
  ``[u, u+1) x [v, v+1)`` and has its centre at ``(u + 0.5, v + 0.5)`` (COLMAP's convention).
  Resizing an image by ``(sx, sy)`` therefore scales ``fx, cx`` by ``sx`` and ``fy, cy`` by ``sy``
  with no half-pixel shift; :meth:`Camera.rescaled` is the one place that does it.
* Quaternions are ``(w, x, y, z)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["MAX_FOCAL_RATIO", "Camera", "implausible_intrinsics", "intrinsics_matrix",
           "scaled_size"]


def intrinsics_matrix(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    """Build a pinhole ``K`` [3, 3] (float64) from focal lengths and principal point in pixels."""
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], dtype=np.float64)


def scaled_size(width: int, height: int, longest_edge: int) -> tuple[int, int]:
    """Return ``(w, h)`` with the longest side equal to ``longest_edge``, aspect kept (rounded)."""
    if longest_edge <= 0:
        raise ValueError(f"longest_edge must be positive, got {longest_edge}")
    scale = longest_edge / max(width, height)
    return max(1, round(width * scale)), max(1, round(height * scale))


@dataclass(frozen=True, eq=False)
class Camera:
    """A pinhole camera: intrinsics bound to a resolution and a world-to-camera pose.

    Attributes:
        K: intrinsics for an image of ``width`` x ``height`` pixels. # [3, 3] float64
        w2c: world-to-camera rigid transform (OpenCV axes). # [4, 4] float64
        width: image width in pixels the intrinsics refer to.
        height: image height in pixels the intrinsics refer to.
    """

    K: np.ndarray
    w2c: np.ndarray
    width: int
    height: int

    def __post_init__(self) -> None:
        # copies: the camera must not alias (and silently follow) arrays its caller may mutate
        K = np.array(self.K, dtype=np.float64)
        w2c = np.array(self.w2c, dtype=np.float64)
        if K.shape != (3, 3):
            raise ValueError(f"Camera.K must have shape (3, 3), got {K.shape}")
        if w2c.shape != (4, 4):
            raise ValueError(f"Camera.w2c must have shape (4, 4), got {w2c.shape}")
        if not (np.isfinite(K).all() and np.isfinite(w2c).all()):
            raise ValueError("Camera.K and Camera.w2c must be finite")
        if K[0, 0] <= 0 or K[1, 1] <= 0:
            raise ValueError(
                f"Camera focal lengths must be positive, got fx={K[0, 0]}, fy={K[1, 1]}")
        if int(self.width) <= 0 or int(self.height) <= 0:
            raise ValueError(f"Camera size must be positive, got {self.width}x{self.height}")
        R = w2c[:3, :3]
        if not np.allclose(R @ R.T, np.eye(3), atol=1e-5) or np.linalg.det(R) < 0:
            raise ValueError("Camera.w2c rotation block is not a proper rotation matrix")
        if not np.allclose(w2c[3], [0.0, 0.0, 0.0, 1.0]):
            raise ValueError(f"Camera.w2c last row must be [0, 0, 0, 1], got {w2c[3].tolist()}")
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "w2c", w2c)
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))

    @classmethod
    def from_params(
        cls, fx: float, fy: float, cx: float, cy: float, width: int, height: int,
        w2c: np.ndarray | None = None,
    ) -> Camera:
        """Build a camera from ``fx, fy, cx, cy`` (pixels) and an optional ``w2c`` [4, 4]."""
        return cls(intrinsics_matrix(fx, fy, cx, cy), np.eye(4) if w2c is None else w2c,
                   width, height)

    @property
    def fx(self) -> float:
        return float(self.K[0, 0])

    @property
    def fy(self) -> float:
        return float(self.K[1, 1])

    @property
    def cx(self) -> float:
        return float(self.K[0, 2])

    @property
    def cy(self) -> float:
        return float(self.K[1, 2])

    @property
    def R(self) -> np.ndarray:
        """World-to-camera rotation. # [3, 3]"""
        return self.w2c[:3, :3]

    @property
    def t(self) -> np.ndarray:
        """World-to-camera translation. # [3]"""
        return self.w2c[:3, 3]

    @property
    def c2w(self) -> np.ndarray:
        """Camera-to-world transform. # [4, 4]"""
        c2w = np.eye(4)
        c2w[:3, :3] = self.R.T
        c2w[:3, 3] = -self.R.T @ self.t
        return c2w

    @property
    def center(self) -> np.ndarray:
        """Camera centre in world coordinates. # [3]"""
        return -self.R.T @ self.t

    def rescaled(self, width: int, height: int) -> Camera:
        """The same camera for an image resized to ``width`` x ``height`` (K scaled with it)."""
        sx, sy = width / self.width, height / self.height
        K = self.K.copy()
        K[0, :] *= sx
        K[1, :] *= sy
        return Camera(K, self.w2c, width, height)

    def with_longest_edge(self, longest_edge: int) -> Camera:
        """The camera rescaled so that its longest image side is ``longest_edge`` pixels."""
        return self.rescaled(*scaled_size(self.width, self.height, longest_edge))

    def with_pose(self, w2c: np.ndarray) -> Camera:
        """The same intrinsics with another world-to-camera pose ``w2c`` [4, 4]."""
        return Camera(self.K, w2c, self.width, self.height)

    def turned(self, k: int) -> Camera:
        """The camera of its image turned ``k`` quarter turns counter-clockwise
        (``np.rot90``'s sense, :func:`stdloc.features.keypoints.turn_image`): the same
        centre, rolled about its optical axis, with the intrinsics and size of the turned
        image."""
        cam = self
        for _ in range(k % 4):  # (u, v) -> (v, width - u); camera axes (x, y, z) -> (y, -x, z)
            roll = np.eye(4)
            roll[:3, :3] = [[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]
            cam = Camera.from_params(cam.fy, cam.fx, cam.cy, cam.width - cam.cx, cam.height,
                                     cam.width, roll @ cam.w2c)
        return cam

    def check_image_size(self, width: int, height: int, what: str = "image") -> None:
        """Raise ``ValueError`` unless ``(width, height)`` is the resolution K belongs to."""
        if (width, height) != (self.width, self.height):
            raise ValueError(
                f"{what} is {width}x{height} pixels but its intrinsics belong to "
                f"{self.width}x{self.height}; rescale the camera with Camera.rescaled()"
            )

    def __repr__(self) -> str:
        return (f"Camera({self.width}x{self.height}, fx={self.fx:.2f}, fy={self.fy:.2f}, "
                f"cx={self.cx:.2f}, cy={self.cy:.2f}, center={np.round(self.center, 3).tolist()})")


#: ``fx / fy`` outside ``[1 / MAX_FOCAL_RATIO, MAX_FOCAL_RATIO]`` is implausible for a camera.
MAX_FOCAL_RATIO = 2.0


def implausible_intrinsics(camera: Camera) -> dict[str, str]:
    """What is implausible about a camera's intrinsics, by kind (empty if nothing).

    Kinds: ``"principal_point"`` (outside the image) and ``"focal_ratio"`` (``fx / fy``
    outside ``[1 / MAX_FOCAL_RATIO, MAX_FOCAL_RATIO]``; legitimate only for anamorphic
    lenses). The service refuses both; ``stdloc localize`` refuses the first and warns about
    the second.
    """
    issues = {}
    if not (0.0 <= camera.cx <= camera.width and 0.0 <= camera.cy <= camera.height):
        issues["principal_point"] = (f"principal point ({camera.cx:g}, {camera.cy:g}) lies "
                                     f"outside the {camera.width}x{camera.height} image")
    ratio = camera.fx / camera.fy
    if not 1.0 / MAX_FOCAL_RATIO <= ratio <= MAX_FOCAL_RATIO:
        issues["focal_ratio"] = (f"fx / fy = {ratio:.3g} is implausible (expected within "
                                 f"[{1 / MAX_FOCAL_RATIO:g}, {MAX_FOCAL_RATIO:g}])")
    return issues
