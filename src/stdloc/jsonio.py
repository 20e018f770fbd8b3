"""The one JSON policy of stdloc's files and answers: strict JSON (RFC 8259), in which a
non-finite float (a failed query's error, an undefined metric) is written as ``null``."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["jsonable"]


def jsonable(x: Any) -> Any:
    """Strict-JSON values, recursively: inf/NaN -> None, tuples -> lists, paths -> strings,
    numpy scalars and arrays -> Python numbers and lists."""
    if isinstance(x, np.generic | np.ndarray):
        x = x.tolist()
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, dict):
        return {k: jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [jsonable(v) for v in x]
    if isinstance(x, Path):
        return str(x)
    return x
