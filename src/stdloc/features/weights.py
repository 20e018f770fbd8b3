"""Find pretrained feature-extractor weights on disk, or download them with a checksum check.

:func:`resolve_weights` looks for the weights file of an extractor (its file name in
:data:`KNOWN_WEIGHTS`, e.g. ``superpoint_v1.pth``, else ``<name>.pth``) in this order:

1. an explicit path (it must exist);
2. the directory named by the environment variable ``STDLOC_WEIGHTS_DIR``;
3. the user cache, ``$XDG_CACHE_HOME/stdloc/weights`` (default ``~/.cache/stdloc/weights``);
4. a download from the official URL into the user cache, verified against the SHA-256 in
   :data:`KNOWN_WEIGHTS` (streamed to a temporary file, checked, then atomically renamed).

Downloads are disabled by ``allow_download=False`` or the environment variable
``STDLOC_OFFLINE=1``. Files found in steps 2 and 3 are checked against the known SHA-256 too
(the hash of a given ``(path, size, mtime)`` is computed once per process).
"""

from __future__ import annotations

import hashlib
import http.client
import logging
import os
import tempfile
import urllib.request
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType

from stdloc.hashing import file_sha256
from stdloc.paths import user_cache_dir

__all__ = [
    "CACHE_SUBDIR",
    "ENV_OFFLINE",
    "ENV_WEIGHTS_DIR",
    "KNOWN_WEIGHTS",
    "WeightsChecksumError",
    "WeightsInfo",
    "WeightsNotFoundError",
    "default_cache_dir",
    "download_weights",
    "resolve_weights",
]

logger = logging.getLogger(__name__)

#: Environment variable naming a directory that holds ``<name>.pth`` files.
ENV_WEIGHTS_DIR = "STDLOC_WEIGHTS_DIR"
#: Environment variable that, when truthy (``1``, ``true``, ``yes``, ``on``), disables downloads.
ENV_OFFLINE = "STDLOC_OFFLINE"
#: Sub-directory of the user cache directory (``$XDG_CACHE_HOME`` or ``~/.cache``).
CACHE_SUBDIR = Path("stdloc") / "weights"

_TRUTHY = frozenset({"1", "true", "yes", "on"})
_CHUNK = 1 << 20


@dataclass(frozen=True)
class WeightsInfo:
    """Where a published weights file lives and what it must hash to.

    Attributes:
        filename: file name inside a weights directory, e.g. ``"alike-t.pth"``.
        url: official download URL (``https://``; ``file://`` works too, for tests).
        sha256: lowercase hex SHA-256 of the file.
    """

    filename: str
    url: str
    sha256: str


_ALIKE_URL = "https://github.com/Shiaoming/ALIKE/raw/main/models/{}.pth"

#: Published weights by extractor name (read-only). ALIKE checksums from
#: shared/weights/README.md; SuperPoint and XFeat checksums as recorded by several independent
#: projects that pin the published files.
KNOWN_WEIGHTS: Mapping[str, WeightsInfo] = MappingProxyType(
    {
        "alike-t": WeightsInfo(
            "alike-t.pth",
            _ALIKE_URL.format("alike-t"),
            "c0840329a6b88518d914b03af2be956f5607055a389ba17441db02bb94f7d12e",
        ),
        "alike-s": WeightsInfo(
            "alike-s.pth",
            _ALIKE_URL.format("alike-s"),
            "a9c0789ff0a09f576cc24afe4924d3233471499d1ce3b0248d650c8794e99a94",
        ),
        "alike-n": WeightsInfo(
            "alike-n.pth",
            _ALIKE_URL.format("alike-n"),
            "8bd4789272eec779be280f8fc1007608ff604241440a0a3377c1559199412ee3",
        ),
        "alike-l": WeightsInfo(
            "alike-l.pth",
            _ALIKE_URL.format("alike-l"),
            "bed5fbbf352ab1c3e92e2241881f8b84edce949984fa23bc7f2517eab93938a0",
        ),
        # MagicLeap's superpoint_v1.pth (5,206,945 bytes); independent projects pin this
        # SHA-256 for it and for its copies in SuperGluePretrainedNetwork/models/weights and
        # the cvg/LightGlue v0.1_arxiv release.
        "superpoint": WeightsInfo(
            "superpoint_v1.pth",
            "https://github.com/magicleap/SuperPointPretrainedNetwork/raw/master/superpoint_v1.pth",
            "52b6708629640ca883673b5d5c097c4ddad37d8048b33f09c8ca0d69db12c40e",
        ),
        # verlab/accelerated_features weights/xfeat.pt (6,247,949 bytes), the URL of
        # kornia.feature.XFeat.weights_url; fetched through kornia (stdloc.features.xfeat).
        "xfeat": WeightsInfo(
            "xfeat.pt",
            "https://github.com/verlab/accelerated_features/raw/main/weights/xfeat.pt",
            "0f5187fd7bedd26c7fe6acc9685444493a165a35ecc087b33c2db3627f3ea10b",
        ),
    }
)


class WeightsNotFoundError(FileNotFoundError):
    """The weights file could not be found locally nor downloaded."""


class WeightsChecksumError(RuntimeError):
    """A weights file does not match its published SHA-256."""


def default_cache_dir() -> Path:
    """The user weights cache: ``$XDG_CACHE_HOME/stdloc/weights`` or ``~/.cache/stdloc/weights``."""
    return user_cache_dir("weights")


def _offline_by_env() -> bool:
    """Whether ``STDLOC_OFFLINE`` asks for no downloads."""
    return os.environ.get(ENV_OFFLINE, "").strip().lower() in _TRUTHY


def download_weights(
    name: str,
    cache_dir: str | Path | None = None,
    *,
    known_weights: Mapping[str, WeightsInfo] | None = None,
    timeout: float = 60.0,
) -> Path:
    """Download the published weights ``name`` into ``cache_dir`` and verify their SHA-256.

    The file is streamed to a temporary file in ``cache_dir``, hashed while it is written,
    and atomically renamed to ``<cache_dir>/<filename>`` only if the hash matches.

    Args:
        name: key in ``known_weights``.
        cache_dir: destination directory (default :func:`default_cache_dir`); created if needed.
        known_weights: table of weights (default :data:`KNOWN_WEIGHTS`).
        timeout: socket timeout in seconds.

    Returns:
        Path of the verified file.

    Raises:
        KeyError: ``name`` is not in ``known_weights``.
        WeightsChecksumError: the downloaded file has the wrong SHA-256 (it is discarded).
        OSError: the download or the write failed (``urllib.error.URLError`` is an OSError).
        http.client.HTTPException: the connection broke off mid-download.
    """
    info = (KNOWN_WEIGHTS if known_weights is None else known_weights)[name]
    cache = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    cache.mkdir(parents=True, exist_ok=True)
    dest = cache / info.filename
    logger.info("downloading %s weights from %s to %s", name, info.url, dest)
    fd, tmp_name = tempfile.mkstemp(dir=cache, prefix=f".{info.filename}.", suffix=".part")
    tmp = Path(tmp_name)
    try:
        h = hashlib.sha256()
        with os.fdopen(fd, "wb") as out, urllib.request.urlopen(info.url, timeout=timeout) as r:
            for chunk in iter(lambda: r.read(_CHUNK), b""):
                h.update(chunk)
                out.write(chunk)
        got = h.hexdigest()
        if got != info.sha256.lower():
            raise WeightsChecksumError(
                f"downloaded {info.filename} from {info.url} has SHA-256 {got}, expected "
                f"{info.sha256}; the file was discarded (corrupt or changed upstream download)"
            )
        os.replace(tmp, dest)
    finally:
        tmp.unlink(missing_ok=True)
    logger.info("saved verified %s weights to %s", name, dest)
    return dest


def resolve_weights(
    name: str,
    explicit_path: str | Path | None = None,
    *,
    allow_download: bool | None = None,
    cache_dir: str | Path | None = None,
    verify: bool = True,
    known_weights: Mapping[str, WeightsInfo] | None = None,
    timeout: float = 60.0,
    downloader: Callable[[WeightsInfo, Path, float], Path] | None = None,
) -> Path:
    """Find the weights file for extractor ``name``.

    Search order: ``explicit_path`` -> ``$STDLOC_WEIGHTS_DIR/<file>`` -> ``<cache_dir>/<file>``
    -> download into ``cache_dir``. ``<file>`` is the known file name of ``name``, or
    ``<name>.pth`` for names without a table entry (those can only be found locally).

    Args:
        name: extractor (weights) name, e.g. ``"alike-n"``.
        explicit_path: a file to use as is (not checksum-verified, so fine-tuned weights work).
        allow_download: ``True``/``False`` to allow/forbid the download step; ``None`` allows
            it unless ``STDLOC_OFFLINE`` is truthy.
        cache_dir: the user cache to search and download into (default
            :func:`default_cache_dir`).
        verify: check files found in the env directory or cache against the known SHA-256.
            A mismatch in the env directory raises; a mismatching cached file is ignored
            (and replaced by a download if allowed).
        known_weights: table of weights (default :data:`KNOWN_WEIGHTS`).
        timeout: download socket timeout in seconds.
        downloader: replaces :func:`download_weights` in the download step:
            ``downloader(info, cache_dir, timeout)`` fetches ``info.url`` into
            ``cache_dir / info.filename`` and returns the path; it signals failure with an
            OSError or ``http.client.HTTPException``. Its file is checked against the known
            SHA-256 like the others (e.g. XFeat downloads through kornia's loader).

    Returns:
        An existing weights file.

    Raises:
        FileNotFoundError: ``explicit_path`` does not exist.
        WeightsNotFoundError: nothing was found and downloading was disabled or failed; the
            message names the file, every place searched and how to supply it.
        WeightsChecksumError: a file in ``STDLOC_WEIGHTS_DIR`` or a download has the wrong hash.
    """
    if explicit_path is not None:
        path = Path(explicit_path).expanduser()
        if not path.is_file():
            raise FileNotFoundError(f"weights file for {name!r} not found at {str(path)!r}")
        logger.debug("using explicit %s weights %s", name, path)
        return path

    table = KNOWN_WEIGHTS if known_weights is None else known_weights
    info = table.get(name)
    filename = info.filename if info is not None else f"{name}.pth"
    searched: list[str] = []

    def matches(path: Path) -> bool:
        return not verify or info is None or file_sha256(path) == info.sha256.lower()

    env_dir = os.environ.get(ENV_WEIGHTS_DIR, "").strip()
    if env_dir:
        path = Path(env_dir).expanduser() / filename
        if path.is_file():
            if not matches(path):
                raise WeightsChecksumError(
                    f"{path} (from ${ENV_WEIGHTS_DIR}) has SHA-256 {file_sha256(path)}, expected "
                    f"{info.sha256 if info else '?'}; replace it with the published file"
                )
            logger.debug("using %s weights from $%s: %s", name, ENV_WEIGHTS_DIR, path)
            return path
        note = "" if Path(env_dir).expanduser().is_dir() else ", directory does not exist"
        searched.append(f"${ENV_WEIGHTS_DIR}: {path} (not found{note})")
    else:
        searched.append(f"${ENV_WEIGHTS_DIR}: not set")

    cache = Path(cache_dir).expanduser() if cache_dir is not None else default_cache_dir()
    cached = cache / filename
    if cached.is_file():
        if matches(cached):
            logger.debug("using cached %s weights %s", name, cached)
            return cached
        logger.warning("ignoring %s: SHA-256 does not match the published %s", cached, name)
        searched.append(f"user cache: {cached} (found, but SHA-256 mismatch)")
    else:
        searched.append(f"user cache: {cached} (not found)")

    if allow_download is None:
        allow_download = not _offline_by_env()
    failure: str
    if info is None:
        failure = f"no download URL is known for {name!r}"
    elif not allow_download:
        why = f"${ENV_OFFLINE} is set" if _offline_by_env() else "allow_download=False"
        failure = f"download from {info.url} disabled ({why})"
    else:
        try:
            if downloader is None:
                return download_weights(name, cache, known_weights=table, timeout=timeout)
            path = Path(downloader(info, cache, timeout))
            if not path.is_file() or file_sha256(path) != info.sha256.lower():
                got = file_sha256(path) if path.is_file() else "no file"
                raise WeightsChecksumError(
                    f"downloaded {info.filename} from {info.url} to {path} has SHA-256 {got}, "
                    f"expected {info.sha256}; delete it and retry"
                )
            return path
        except (OSError, http.client.HTTPException) as err:  # URLError, timeouts, truncation
            failure = f"download from {info.url} failed: {err}"
            searched.append(f"download: {info.url} (failed)")

    where = "\n".join(f"  - {s}" for s in searched)
    raise WeightsNotFoundError(
        f"weights file {filename!r} for extractor {name!r} not found; {failure}.\n"
        f"Searched:\n{where}\n"
        f"Supply it by one of: passing its path explicitly (weights=...); setting "
        f"{ENV_WEIGHTS_DIR} to a directory containing {filename}; or placing the file at "
        f"{cached}" + (f" (published at {info.url})." if info is not None else ".")
    )
