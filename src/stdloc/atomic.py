"""Atomic file writes: a reader never sees a half-written file (temp file, fsync, rename);
and the checked read of the ``.npz`` files written that way."""

from __future__ import annotations

import json
import os
import struct
import uuid
import zipfile
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import IO, Any

import numpy as np

from stdloc.jsonio import jsonable

__all__ = ["atomic_write", "atomic_write_bytes", "atomic_write_json", "atomic_write_text",
           "npz_json_object", "read_npz"]


def atomic_write(path: str | os.PathLike[str], write: Callable[[IO[bytes]], None]) -> Path:
    """Write a file atomically: ``write(f)`` into a temp file beside ``path``, fsync, rename.

    Either the complete new file or the previous one (if any) is at ``path`` afterwards,
    never a partial file; the temp file is removed if ``write`` raises. Missing parent
    directories are created.

    Args:
        path: destination file.
        write: called once with a binary file object open for writing.

    Returns:
        ``path`` as a :class:`~pathlib.Path`.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex[:12]}.tmp")
    # os.open with 0o666 lets the umask set the permissions, as a plain open() would
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_BINARY", 0), 0o666)
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path


def atomic_write_bytes(path: str | os.PathLike[str], data: bytes) -> Path:
    """Atomically write ``data`` to ``path`` (see :func:`atomic_write`)."""
    return atomic_write(path, lambda f: f.write(data))


def atomic_write_text(path: str | os.PathLike[str], text: str, encoding: str = "utf-8") -> Path:
    """Atomically write ``text`` to ``path`` (see :func:`atomic_write`)."""
    return atomic_write_bytes(path, text.encode(encoding))


def atomic_write_json(path: str | os.PathLike[str], obj: Any) -> Path:
    """Atomically write ``obj`` as indented strict JSON (:func:`stdloc.jsonio.jsonable`:
    NaN/inf written as null)."""
    return atomic_write_text(path, json.dumps(jsonable(obj), indent=2, sort_keys=True,
                                              allow_nan=False) + "\n")


def npz_json_object(data: Mapping[str, np.ndarray], path: str | os.PathLike[str], key: str,
                    error: type[Exception]) -> dict[str, Any]:
    """The JSON object stored as a string under ``key`` of an ``.npz`` file's arrays (e.g. the
    config a stage saved), or ``error`` naming the file and key."""
    try:
        value = json.loads(str(data[key]))
    except json.JSONDecodeError as err:
        raise error(f"{path}: key {key!r}: not valid JSON ({err})") from err
    if not isinstance(value, dict):
        raise error(f"{path}: key {key!r}: expected a JSON object, got {type(value).__name__}")
    return value


def read_npz(path: str | os.PathLike[str], error: type[Exception], missing: str,
             mmap_min_bytes: int | None = None) -> dict[str, np.ndarray]:
    """Every array of an ``.npz`` file (no pickles), or ``error`` naming the file: ``missing``
    says how to make a file that is not there; an unreadable one is "truncated or corrupt".

    Args:
        mmap_min_bytes: arrays stored uncompressed (``np.savez``) of at least this many bytes
            are memory-mapped read-only instead of read (None: every array is read).
    """
    path = Path(path)
    if not path.is_file():
        raise error(f"{path}: not found ({missing})")
    try:
        if mmap_min_bytes is not None:
            return _mapped_npz(path, mmap_min_bytes)
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, struct.error) as err:
        raise error(f"{path}: not a readable .npz file, truncated or corrupt ({err}); "
                    f"rebuild it with `stdloc map`") from err


def _mapped_npz(path: Path, min_bytes: int) -> dict[str, np.ndarray]:
    """:func:`read_npz` with the large uncompressed members memory-mapped: a member of an
    uncompressed zip is a plain ``.npy`` at a fixed offset (its local header's end)."""
    out: dict[str, np.ndarray] = {}
    with zipfile.ZipFile(path) as zf, open(path, "rb") as fh:
        for info in zf.infolist():
            key = info.filename.removesuffix(".npy")
            if info.compress_type != zipfile.ZIP_STORED or info.file_size < min_bytes:
                with zf.open(info) as member:
                    out[key] = np.lib.format.read_array(member, allow_pickle=False)
                continue
            fh.seek(info.header_offset)
            local = fh.read(30)
            if local[:4] != b"PK\x03\x04":
                raise zipfile.BadZipFile(f"member {info.filename!r}: bad local header")
            name_len, extra_len = struct.unpack("<HH", local[26:30])
            fh.seek(info.header_offset + 30 + name_len + extra_len)
            version = np.lib.format.read_magic(fh)
            read_header = (np.lib.format.read_array_header_1_0 if version == (1, 0)
                           else np.lib.format.read_array_header_2_0)
            shape, fortran, dtype = read_header(fh)
            if dtype.hasobject:
                raise ValueError(f"member {info.filename!r} holds Python objects")
            out[key] = np.memmap(path, dtype=dtype, mode="r", offset=fh.tell(), shape=shape,
                                 order="F" if fortran else "C")
    return out
