"""Where stdloc keeps files that are not the user's: the user cache, derived images, and the
development data sets.

* :func:`user_cache_dir`: ``$XDG_CACHE_HOME/stdloc`` (default ``~/.cache/stdloc``): weights,
  derived images.
* :func:`derived_cache_dir`: images derived from a dataset (CLAHE output, RGBA composited on
  a background) live in the user cache, never in the dataset folder, which may be read-only
  or shared: one folder per dataset, named after the dataset's resolved path (its
  ``index.json`` revalidates each output against its source's size and modification time,
  :func:`stdloc.data.preprocess.cached_image_transform`).
* :func:`realdata_dir`: the real scenes the tests and benchmarks read,
  ``$STDLOC_REALDATA_DIR`` or the first ``shared/realdata`` beside an ancestor of the working
  directory or of this checkout.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

__all__ = ["REALDATA_ENV", "derived_cache_dir", "realdata_dir", "user_cache_dir"]

#: Environment variable naming the folder of the real scenes.
REALDATA_ENV = "STDLOC_REALDATA_DIR"


def user_cache_dir(*parts: str) -> Path:
    """``$XDG_CACHE_HOME/stdloc/<parts>`` (default ``~/.cache/stdloc/<parts>``); not created."""
    xdg = os.environ.get("XDG_CACHE_HOME", "").strip()
    base = Path(xdg) if xdg else Path.home() / ".cache"
    return base.joinpath("stdloc", *parts)


def derived_cache_dir(dataset_root: str | os.PathLike[str]) -> Path:
    """The cache folder of images derived from the dataset at ``dataset_root``."""
    root = Path(dataset_root).resolve()
    key = hashlib.sha256(str(root).encode()).hexdigest()[:16]
    return user_cache_dir("derived", f"{root.name or 'root'}-{key}")


def realdata_dir() -> Path:
    """The folder of the real development scenes (module docstring); the default location
    even when it does not exist, so that callers can name it when they skip."""
    env = os.environ.get(REALDATA_ENV, "").strip()
    if env:
        return Path(env)
    here = Path(__file__).resolve()
    for start in (Path.cwd().resolve(), here.parent):
        for parent in (start, *start.parents):
            candidate = parent / "shared" / "realdata"
            if candidate.is_dir():
                return candidate
    return here.parents[3] / "shared" / "realdata"
