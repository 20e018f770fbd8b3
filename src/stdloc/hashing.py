"""Fingerprints: SHA-256 of files (map files, weights) and of posed views (what a map or a
checkpoint was built from). One definition of each, used everywhere."""

from __future__ import annotations

import functools
import hashlib
import os
from collections.abc import Iterable
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from stdloc.cameras import Camera

__all__ = ["file_sha256", "views_sha256"]


def file_sha256(path: str | os.PathLike[str]) -> str:
    """Lowercase hex SHA-256 of a file, read in 1 MiB chunks; memoised in this process per
    ``(resolved path, size, modification time)``, so an edited file is hashed again."""
    path = Path(path).resolve()
    st = path.stat()
    return _sha256_memo(str(path), st.st_size, st.st_mtime_ns)


@functools.lru_cache(maxsize=64)
def _sha256_memo(path: str, size: int, mtime_ns: int) -> str:
    """Hash ``path``; ``size`` and ``mtime_ns`` only key the memo."""
    del size, mtime_ns
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def views_sha256(views: Iterable[tuple[str, Camera]], suffix: bytes = b"") -> str:
    """SHA-256 over each view's name, image size, intrinsics and pose (float64 bytes), in
    order, then ``suffix`` (e.g. the preprocessing record): the fingerprint of what a map
    or a checkpoint depends on."""
    h = hashlib.sha256()
    for name, camera in views:
        h.update(name.encode())
        h.update(np.asarray([camera.width, camera.height], np.int64).tobytes())
        h.update(np.ascontiguousarray(camera.K, np.float64).tobytes())
        h.update(np.ascontiguousarray(camera.w2c, np.float64).tobytes())
    h.update(suffix)
    return h.hexdigest()
