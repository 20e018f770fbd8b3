"""PLY I/O of Feature Gaussians: the standard 3DGS vertex layout with ``feat_*`` fields appended.

:func:`save_ply` writes a :class:`~stdloc.gaussians.FeatureGaussians` set as a binary
little-endian float32 PLY that ordinary 3DGS viewers open; :func:`load_ply` reads it back (or a
plain 3DGS PLY). :mod:`stdloc.gaussians` re-exports every public name here; this module imports
it only inside the functions that need it, as it imports this one.
"""

from __future__ import annotations

import errno
import logging
import math
import os
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import plyfile
import torch

from stdloc.atomic import atomic_write

if TYPE_CHECKING:
    from stdloc.gaussians import FeatureGaussians

__all__ = ["PlyFormatError", "load_ply", "ply_property_names", "save_ply"]

logger = logging.getLogger(__name__)

_PLY_ELEMENT = "vertex"
_REQUIRED_SCALARS = (
    "x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2", "opacity",
    "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3",
)
_REST_PREFIX = "f_rest_"
_FEAT_PREFIX = "feat_"


class PlyFormatError(ValueError):
    """A file is not a readable Feature-Gaussian / 3DGS PLY; the message names file and problem."""


def ply_property_names(sh_degree: int, feature_dim: int) -> list[str]:
    """Vertex property names, in file order, of a PLY written by :func:`save_ply`.

    ``x y z nx ny nz f_dc_0..2 f_rest_0..3(K-1)-1 opacity scale_0..2 rot_0..3 feat_0..D-1``
    (the 3DGS layout, with the feature vector appended).

    Args:
        sh_degree: SH degree in 0..3.
        feature_dim: feature dimension D >= 0.
    """
    from stdloc.gaussians import num_sh_coeffs

    n_rest = 3 * (num_sh_coeffs(sh_degree) - 1)
    return [
        "x", "y", "z", "nx", "ny", "nz",
        *(f"f_dc_{i}" for i in range(3)),
        *(f"{_REST_PREFIX}{i}" for i in range(n_rest)),
        "opacity",
        *(f"scale_{i}" for i in range(3)),
        *(f"rot_{i}" for i in range(4)),
        *(f"{_FEAT_PREFIX}{i}" for i in range(feature_dim)),
    ]


def _f32(t: torch.Tensor) -> np.ndarray:
    """CPU float32 numpy copy of a tensor, rows first. # [N, ...] -> [N, -1]"""
    width = math.prod(t.shape[1:])
    return t.detach().to("cpu", torch.float32).reshape(t.shape[0], width).numpy()


def _vertex_matrix(g: FeatureGaussians) -> np.ndarray:
    """All vertex properties as columns, in :func:`ply_property_names` order. # [N, P] float32"""
    n = len(g)
    sh = g.sh.detach()
    rest = sh[:, 1:].transpose(1, 2)  # [N, 3, K-1]: channel-major, as 3DGS stores f_rest
    cols = [
        _f32(g.means), np.zeros((n, 3), np.float32), _f32(sh[:, 0]), _f32(rest),
        _f32(g.opacity_logits), _f32(g.log_scales), _f32(g.quats), _f32(g.features),
    ]
    return np.ascontiguousarray(np.concatenate(cols, axis=1))


def _vertex_element(g: FeatureGaussians) -> plyfile.PlyElement:
    """The ``vertex`` element (little-endian float32 properties) of ``g``."""
    names = ply_property_names(g.sh_degree, g.feature_dim)
    mat = _vertex_matrix(g)  # [N, P]
    dtype = np.dtype([(name, "<f4") for name in names])
    records = mat.astype("<f4", copy=False).view(dtype).reshape(-1)  # [N]
    return plyfile.PlyElement.describe(records, _PLY_ELEMENT)


def save_ply(gaussians: FeatureGaussians, path: str | os.PathLike[str]) -> Path:
    """Write Gaussians as a binary little-endian float32 PLY in the 3DGS vertex layout.

    Property order is :func:`ply_property_names` (normals written as zeros, ``feat_*`` appended
    after ``rot_3``), so the file opens in ordinary 3DGS viewers. Tensors are written as
    float32; float32 tensors round-trip bitwise through :func:`load_ply`. The write is
    atomic: a temp file in the same directory is ``os.replace``-d onto ``path``, so a failed
    write leaves any existing file untouched. Missing parent directories are created.

    Args:
        gaussians: the Gaussians (any device / floating dtype).
        path: destination ``.ply`` file.

    Returns:
        ``path`` as a :class:`~pathlib.Path`.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    data = plyfile.PlyData([_vertex_element(gaussians)], text=False, byte_order="<")
    atomic_write(path, data.write)
    logger.debug("wrote %d Gaussians (SH %d, D=%d) to %s", len(gaussians),
                 gaussians.sh_degree, gaussians.feature_dim, path)
    return path


def _read_vertex_element(path: Path) -> plyfile.PlyElement:
    """Parse ``path`` and return its ``vertex`` element, turning parse failures into errors."""
    if not path.is_file():
        if not path.exists():
            raise FileNotFoundError(errno.ENOENT, "PLY file not found", str(path))
        raise PlyFormatError(f"{path}: not a regular file")
    try:
        with open(path, "rb") as f:
            ply = plyfile.PlyData.read(f, mmap="c")
    except plyfile.PlyElementParseError as e:
        raise PlyFormatError(f"{path}: truncated or corrupt PLY data ({e})") from e
    except plyfile.PlyHeaderParseError as e:
        raise PlyFormatError(f"{path}: not a PLY file or bad PLY header ({e})") from e
    except (plyfile.PlyParseError, UnicodeDecodeError, ValueError, TypeError) as e:
        raise PlyFormatError(f"{path}: unreadable PLY ({type(e).__name__}: {e})") from e
    if _PLY_ELEMENT not in ply:
        elements = [el.name for el in ply.elements]
        raise PlyFormatError(f"{path}: no 'vertex' element (elements: {elements})")
    return ply[_PLY_ELEMENT]


def _numbered(path: Path, names: Sequence[str], prefix: str) -> list[str]:
    """The ``prefix<i>`` property names, checked to be exactly ``prefix0 .. prefix<n-1>``."""
    found = [name for name in names if name.startswith(prefix)]
    expected = [f"{prefix}{i}" for i in range(len(found))]
    if set(found) != set(expected) or len(set(found)) != len(found):
        missing = sorted(set(expected) - set(found), key=lambda s: (len(s), s))
        extra = sorted(set(found) - set(expected), key=lambda s: (len(s), s))
        raise PlyFormatError(
            f"{path}: {prefix}* properties must be numbered contiguously "
            f"{prefix}0..{prefix}{len(found) - 1}; missing {missing}, unexpected {extra}")
    return expected


def _check_properties(path: Path, vertex: plyfile.PlyElement) -> tuple[list[str], list[str]]:
    """Validate the vertex properties; return the (f_rest, feat) names in index order."""
    lists = [p.name for p in vertex.properties if isinstance(p, plyfile.PlyListProperty)]
    if lists:
        raise PlyFormatError(f"{path}: vertex list properties are not supported: {lists}")
    names = [p.name for p in vertex.properties]
    missing = [name for name in _REQUIRED_SCALARS if name not in names]
    if missing:
        raise PlyFormatError(f"{path}: vertex element lacks required properties {missing}")
    rest = _numbered(path, names, _REST_PREFIX)
    feat = _numbered(path, names, _FEAT_PREFIX)
    if len(rest) % 3 or len(rest) // 3 + 1 not in (1, 4, 9, 16):
        raise PlyFormatError(
            f"{path}: {len(rest)} f_rest_* properties; expected 3*(K-1) for K in 1, 4, 9, 16 "
            "(0, 9, 24 or 45)")
    return rest, feat


def _columns(vertex: plyfile.PlyElement, names: Sequence[str]) -> np.ndarray:
    """The named vertex properties as a float32 matrix (a copy). # [N, len(names)]"""
    data = vertex.data
    out = np.empty((vertex.count, len(names)), dtype=np.float32)
    for j, name in enumerate(names):
        out[:, j] = data[name]
    return out


def load_ply(
    path: str | os.PathLike[str],
    dtype: torch.dtype = torch.float32,
    device: torch.device | str = "cpu",
) -> FeatureGaussians:
    """Read a PLY written by :func:`save_ply`, or a plain 3DGS PLY (features then [N, 0]).

    Properties are looked up by name (their order in the file does not matter, normals are
    optional and ignored, other extra properties and elements are ignored); values are read
    as float32 and then cast to ``dtype``.

    Args:
        path: the ``.ply`` file (binary or ASCII).
        dtype: floating dtype of the returned tensors.
        device: device of the returned tensors.

    Returns:
        The Gaussians; SH degree from the ``f_rest_*`` count, D from the ``feat_*`` count.

    Raises:
        FileNotFoundError: ``path`` does not exist.
        PlyFormatError: (a ``ValueError``) not a PLY, truncated, no ``vertex`` element, a
            required property missing, non-contiguous ``f_rest_*`` / ``feat_*`` numbering,
            or an ``f_rest_*`` count that is not 3 * (K - 1) for K in 1, 4, 9, 16.
    """
    from stdloc.gaussians import FeatureGaussians

    path = Path(path)
    vertex = _read_vertex_element(path)
    rest, feat = _check_properties(path, vertex)
    n, k = vertex.count, len(rest) // 3 + 1
    mat = _columns(vertex, [*_REQUIRED_SCALARS, *rest, *feat])  # [N, 14 + 3(K-1) + D]
    del vertex

    def t(a: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(np.ascontiguousarray(a)).to(device=device, dtype=dtype)

    dc = mat[:, 3:6]  # [N, 3]
    sh_rest = mat[:, 14:14 + 3 * (k - 1)].reshape(n, 3, k - 1).transpose(0, 2, 1)  # [N, K-1, 3]
    g = FeatureGaussians(
        means=t(mat[:, 0:3]),
        quats=t(mat[:, 10:14]),
        log_scales=t(mat[:, 7:10]),
        opacity_logits=t(mat[:, 6]),
        sh=t(np.concatenate([dc[:, None, :], sh_rest], axis=1)),
        features=t(mat[:, 14 + 3 * (k - 1):]),
    )
    logger.debug("read %d Gaussians (SH %d, D=%d) from %s", n, g.sh_degree, g.feature_dim, path)
    return g
