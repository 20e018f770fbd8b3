"""Paired statistics of two methods on the same queries: per-query wins and losses, and a
bootstrap interval of the ratio of their medians.

A bench compares methods on a few dozen queries, where a ratio of medians alone can be
noise: 0.86x on 5 queries says little. For each scene and method against the baseline,
:func:`paired_comparison` counts the queries where the method's error is smaller (a win),
larger (a loss) or equal, and resamples the queries with replacement (seeded, so a rerun
gives the same figures) to give the 2.5th and 97.5th percentiles of the ratio of the
medians. A failed query counts as infinitely wrong, as in the tables: it loses against any
pose, ties with another failure, and a resample whose median is a failure gives an infinite
ratio (or none, when both medians fail).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

__all__ = ["BOOTSTRAP_RESAMPLES", "BOOTSTRAP_SEED", "paired_comparison"]

#: Bootstrap resamples of the queries.
BOOTSTRAP_RESAMPLES = 2000
#: The bootstrap's seed (the interval is reproducible).
BOOTSTRAP_SEED = 0


def _wins(method: np.ndarray, base: np.ndarray) -> dict[str, int]:
    """Queries where ``method``'s error is below, above and equal to ``base``'s."""
    return {"wins": int(np.sum(method < base)), "losses": int(np.sum(method > base)),
            "ties": int(np.sum(method == base))}


def _ratio_interval(method: np.ndarray, base: np.ndarray, resamples: int,
                    seed: int) -> list[float | None]:
    """The 95 % bootstrap interval of ``median(method) / median(base)`` over queries
    resampled in pairs; None bounds where the ratio is undefined (both medians failures or
    a zero baseline median) in more than 2.5 % of the resamples."""
    n = len(method)
    if n == 0:
        return [None, None]
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, n, size=(resamples, n))  # [B, n]
    m = np.median(method[idx], axis=1)
    b = np.median(base[idx], axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.where(np.isfinite(b) & (b > 0), m / b, np.nan)
    ratio = np.where(np.isinf(m) & np.isinf(b), np.nan, ratio)
    if np.mean(np.isnan(ratio)) > 0.025:
        return [None, None]
    lo, hi = np.nanpercentile(ratio, [2.5, 97.5])
    return [float(lo), float(hi)]


def paired_comparison(method: dict[str, Sequence[float]], base: dict[str, Sequence[float]],
                      *, resamples: int = BOOTSTRAP_RESAMPLES,
                      seed: int = BOOTSTRAP_SEED) -> dict[str, Any]:
    """Per-query wins and losses of ``method`` against ``base`` and the bootstrap interval of
    the ratio of their medians, for translation and rotation.

    Args:
        method, base: per-query errors of the same queries in the same order,
            ``{"translation": [n], "rotation_deg": [n]}`` (inf: the query failed).

    Returns:
        ``{"num_queries", "translation": {"wins", "losses", "ties", "ratio_ci95"},
        "rotation_deg": {...}}``.

    Raises:
        ValueError: the two do not have the same number of queries.
    """
    out: dict[str, Any] = {}
    for key in ("translation", "rotation_deg"):
        m = np.asarray(method[key], dtype=np.float64)
        b = np.asarray(base[key], dtype=np.float64)
        if m.shape != b.shape:
            raise ValueError(f"paired comparison of {key} errors needs the same queries: "
                             f"{len(m)} against {len(b)}")
        out["num_queries"] = len(m)
        out[key] = {**_wins(m, b), "ratio_ci95": _ratio_interval(m, b, resamples, seed)}
    return out
