"""PLY I/O of Feature Gaussians: the standard 3DGS vertex layout with ``feat_*`` fields appended.

:func:`write_ply` writes :class:`PlyArrays` (plain numpy arrays of the Gaussians' raw
parameters) as a binary little-endian float32 PLY that ordinary 3DGS viewers open;
:func:`read_ply` reads one back (or a plain 3DGS PLY). :func:`stdloc.gaussians.save_ply` and
:func:`stdloc.gaussians.load_ply` wrap them for :class:`~stdloc.gaussians.FeatureGaussians`;
this module knows nothing of that class (the import arrow runs one way).
"""

from __future__ import annotations

import errno
import logging
import math
import os
from collections.abc import Sequence
from pathlib import Path
from typing import NamedTuple

import numpy as np
import plyfile

from stdloc.atomic import atomic_write
from stdloc.spherical_harmonics import num_sh_coeffs

__all__ = ["PlyArrays", "PlyFormatError", "ply_property_names", "read_ply", "read_ply_means",
           "write_ply"]

logger = logging.getLogger(__name__)

_PLY_ELEMENT = "vertex"
_REQUIRED_SCALARS = (
    "x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2", "opacity",
    "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3",
)
#: each array of :class:`PlyArrays` read from scalar properties -> its properties, in order
_SCALAR_FIELDS = {"means": ("x", "y", "z"), "dc": ("f_dc_0", "f_dc_1", "f_dc_2"),
                  "opacity": ("opacity",), "scales": ("scale_0", "scale_1", "scale_2"),
                  "quats": ("rot_0", "rot_1", "rot_2", "rot_3")}
_REST_PREFIX = "f_rest_"
_FEAT_PREFIX = "feat_"


class PlyArrays(NamedTuple):
    """The raw parameters of N Gaussians as float32 arrays (:mod:`stdloc.gaussians` names).

    Attributes:
        means: # [N, 3]
        quats: ``(w, x, y, z)``. # [N, 4]
        log_scales: # [N, 3]
        opacity_logits: # [N]
        sh: DC term first. # [N, K, 3]
        features: # [N, D]
    """

    means: np.ndarray
    quats: np.ndarray
    log_scales: np.ndarray
    opacity_logits: np.ndarray
    sh: np.ndarray
    features: np.ndarray

    @property
    def sh_degree(self) -> int:
        return int(round(self.sh.shape[1] ** 0.5)) - 1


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


def _rows(a: np.ndarray) -> np.ndarray:
    """float32 rows of ``a``. # [N, ...] -> [N, -1]"""
    a = np.asarray(a, dtype=np.float32)
    return a.reshape(a.shape[0], math.prod(a.shape[1:]))


def _vertex_matrix(g: PlyArrays) -> np.ndarray:
    """All vertex properties as columns, in :func:`ply_property_names` order. # [N, P] float32"""
    n = len(g.means)
    rest = np.swapaxes(g.sh[:, 1:], 1, 2)  # [N, 3, K-1]: channel-major, as 3DGS stores f_rest
    cols = [_rows(g.means), np.zeros((n, 3), np.float32), _rows(g.sh[:, 0]), _rows(rest),
            _rows(g.opacity_logits), _rows(g.log_scales), _rows(g.quats), _rows(g.features)]
    return np.ascontiguousarray(np.concatenate(cols, axis=1))


def _vertex_element(g: PlyArrays) -> plyfile.PlyElement:
    """The ``vertex`` element (little-endian float32 properties) of ``g``."""
    names = ply_property_names(g.sh_degree, g.features.shape[1])
    mat = _vertex_matrix(g)  # [N, P]
    dtype = np.dtype([(name, "<f4") for name in names])
    records = mat.astype("<f4", copy=False).view(dtype).reshape(-1)  # [N]
    return plyfile.PlyElement.describe(records, _PLY_ELEMENT)


def write_ply(path: str | os.PathLike[str], gaussians: PlyArrays) -> Path:
    """Write Gaussians as a binary little-endian float32 PLY in the 3DGS vertex layout.

    Property order is :func:`ply_property_names` (normals written as zeros, ``feat_*`` appended
    after ``rot_3``), so the file opens in ordinary 3DGS viewers; float32 arrays round-trip
    bitwise through :func:`read_ply`. The write is atomic: a temp file in the same directory
    is ``os.replace``-d onto ``path``, so a failed write leaves any existing file untouched.
    Missing parent directories are created.

    Returns:
        ``path`` as a :class:`~pathlib.Path`.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    data = plyfile.PlyData([_vertex_element(gaussians)], text=False, byte_order="<")
    atomic_write(path, data.write)
    logger.debug("wrote %d Gaussians (SH %d, D=%d) to %s", len(gaussians.means),
                 gaussians.sh_degree, gaussians.features.shape[1], path)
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
    """The named vertex properties as a C-contiguous float32 matrix (a copy).
    # [N, len(names)]

    A vertex of float32 properties only (every PLY :func:`write_ply` writes) is viewed as one
    matrix: properties that are adjacent in the file, in order, are one strided copy of its
    columns, others a gather. Any other vertex is copied property by property."""
    data = vertex.data
    if not names:
        return np.zeros((vertex.count, 0), dtype=np.float32)
    fields = data.dtype.fields or {}
    little_f4 = np.dtype("<f4")
    if (data.dtype.names and all(fields[n][0] == little_f4 for n in data.dtype.names)
            and data.dtype.itemsize == 4 * len(data.dtype.names) and data.flags.c_contiguous):
        matrix = data.view(np.float32).reshape(len(data), len(data.dtype.names))  # [N, P]
        order = {n: i for i, n in enumerate(data.dtype.names)}
        idx = [order[n] for n in names]
        if idx == list(range(idx[0], idx[0] + len(idx))):
            return np.ascontiguousarray(matrix[:, idx[0]:idx[0] + len(idx)])
        return matrix[:, idx]  # fancy indexing copies
    out = np.empty((vertex.count, len(names)), dtype=np.float32)
    for j, name in enumerate(names):
        out[:, j] = data[name]
    return out


def read_ply_means(path: str | os.PathLike[str], step: int = 1) -> np.ndarray:
    """Every ``step``-th Gaussian's mean of a 3DGS PLY, read without its other properties
    (the file is memory-mapped; only the three columns are copied). # [ceil(N / step), 3]

    Raises:
        FileNotFoundError, PlyFormatError: as :func:`read_ply`.
    """
    path = Path(path)
    vertex = _read_vertex_element(path)
    _check_properties(path, vertex)
    return np.ascontiguousarray(_columns(vertex, ("x", "y", "z"))[::step])


def read_ply(path: str | os.PathLike[str]) -> PlyArrays:
    """Read a PLY written by :func:`write_ply`, or a plain 3DGS PLY (features then [N, 0]).

    Properties are looked up by name (their order in the file does not matter, normals are
    optional and ignored, other extra properties and elements are ignored); values are read
    as float32.

    Returns:
        The Gaussians' arrays; SH degree from the ``f_rest_*`` count, D from the ``feat_*``
        count.

    Raises:
        FileNotFoundError: ``path`` does not exist.
        PlyFormatError: (a ``ValueError``) not a PLY, truncated, no ``vertex`` element, a
            required property missing, non-contiguous ``f_rest_*`` / ``feat_*`` numbering,
            or an ``f_rest_*`` count that is not 3 * (K - 1) for K in 1, 4, 9, 16.
    """
    path = Path(path)
    vertex = _read_vertex_element(path)
    rest, feat = _check_properties(path, vertex)
    n, k = vertex.count, len(rest) // 3 + 1
    cols = {field: _columns(vertex, props) for field, props in _SCALAR_FIELDS.items()}
    sh_rest = _columns(vertex, rest).reshape(n, 3, k - 1).transpose(0, 2, 1)  # [N, K-1, 3]
    out = PlyArrays(means=cols["means"], quats=cols["quats"], log_scales=cols["scales"],
                    opacity_logits=cols["opacity"][:, 0],
                    sh=np.concatenate([cols["dc"][:, None, :], sh_rest], 1),
                    features=_columns(vertex, feat))
    del vertex
    logger.debug("read %d Gaussians (SH %d, D=%d) from %s", n, out.sh_degree, len(feat), path)
    return out
