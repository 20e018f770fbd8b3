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

Where the ground truth's own error is of the size of the methods' (a LIDAR-registered
façade), :func:`own_errors` splits two methods' pose errors into each one's own part and the
part they share (a three-cornered hat), from the errors' vectors rather than their sizes.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

__all__ = ["BOOTSTRAP_RESAMPLES", "BOOTSTRAP_SEED", "own_errors", "paired_comparison"]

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


def _hat(a: np.ndarray, b: np.ndarray) -> tuple[float, float, float, float, float, float]:
    """Mean squared ``|a|``, ``|b|``, ``|a - b|`` and the three variances of the hat."""
    ag, bg, ab = (float(np.mean(np.sum(x ** 2, axis=1))) for x in (a, b, a - b))
    return ag, bg, ab, (ag + ab - bg) / 2, (bg + ab - ag) / 2, (ag + bg - ab) / 2


def own_errors(a: Sequence[Sequence[float]], b: Sequence[Sequence[float]], *,
               resamples: int = BOOTSTRAP_RESAMPLES, seed: int = BOOTSTRAP_SEED
               ) -> dict[str, Any]:
    """Each method's own error and the error both share, from their error vectors against
    the same ground truth (a three-cornered hat).

    With ``a = e_A + g`` and ``b = e_B + g`` per query, where ``e_A``, ``e_B`` (the methods'
    own errors) and ``g`` (the ground truth's, and whatever else both inherit) are
    independent with zero mean: ``E|a|^2 = A + G``, ``E|b|^2 = B + G`` and ``E|a - b|^2 = A +
    B``, so ``A = (|a|^2 + |a - b|^2 - |b|^2) / 2`` and likewise ``B`` and ``G``. Two
    variants of one pipeline break the independence (their own errors are correlated, and
    show up as shared).

    Args:
        a, b: the two methods' error vectors on the same queries in the same order (e.g.
            rotation vectors in degrees, or camera-centre offsets). # [n, k]

    Returns:
        ``{"num_queries", "rms_a", "rms_b", "rms_between", "own_a", "own_b", "shared"}`` (RMS
        values; NaN where the estimate is not positive), ``"ratio"`` (``own_a / own_b``),
        ``"ratio_ci95"`` (bootstrap over the queries, seeded; resamples whose estimate is not
        positive are left out) and ``"resamples_left_out"``.
    """
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    if a.shape != b.shape or a.ndim != 2 or len(a) < 3:
        raise ValueError(f"own_errors: expected two [n, k] arrays of one shape with n >= 3, "
                         f"got {a.shape} and {b.shape}")
    ag, bg, ab, own_a, own_b, shared = _hat(a, b)

    def root(v: float) -> float:
        return float(np.sqrt(v)) if v > 0 else float("nan")

    rng = np.random.default_rng(seed)
    ratios = []
    for _ in range(resamples):
        pick = rng.integers(0, len(a), len(a))
        *_, ra, rb, _ = _hat(a[pick], b[pick])
        if ra > 0 and rb > 0:
            ratios.append(np.sqrt(ra / rb))
    interval = ([float(x) for x in np.percentile(ratios, [2.5, 97.5])] if ratios
                else [float("nan"), float("nan")])
    return {"num_queries": len(a), "rms_a": root(ag), "rms_b": root(bg),
            "rms_between": root(ab), "own_a": root(own_a), "own_b": root(own_b),
            "shared": root(shared), "ratio": root(own_a) / root(own_b),
            "ratio_ci95": interval, "resamples_left_out": resamples - len(ratios)}
