"""Charts of stdloc's reports (matplotlib): error distributions and top-down trajectories.

Every function takes evaluation rows (:func:`stdloc.evaluate.evaluate_queries`: per query
``{stage}_translation_error`` in the dataset's unit, ``{stage}_rotation_error_deg``, ``inf``
for a failure, and ``pose`` as ``[qw, qx, qy, qz, tx, ty, tz]`` world-to-camera or ``None``)
and returns a :class:`matplotlib.figure.Figure` built without pyplot (no global state; Agg
renders it when saved). Tests read the plotted data back from the figure's artists.

* :func:`cumulative_error_figure`: the fraction of queries within each translation / rotation
  error, per stage (the recall at every threshold).
* :func:`error_histogram_figure`: histograms of the translation and rotation errors on log bins.
* :func:`trajectory_figure`: mapping cameras, query cameras at their ground-truth and
  estimated poses seen from above, estimates coloured by error.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from matplotlib.axes import Axes
from matplotlib.colors import LogNorm
from matplotlib.figure import Figure
from matplotlib.ticker import FuncFormatter, LogLocator, MaxNLocator, NullFormatter

from stdloc.evaluate import RECALL_THRESHOLDS
from stdloc.geometry import quat_to_rotmat

__all__ = ["STAGES", "STAGE_COLORS", "camera_centres", "cumulative_error_figure",
           "error_histogram_figure", "final_errors_cm", "stage_errors", "top_down_basis",
           "trajectory_figure"]

#: The localization stages a row may hold, in drawing order.
STAGES: tuple[str, ...] = ("sparse", "dense")
#: Line / bar colour of each stage.
STAGE_COLORS: Mapping[str, str] = {"sparse": "tab:orange", "dense": "tab:blue"}

_CM = 100.0  # dataset unit (metres) -> cm on the translation axes
_FLOOR_CM, _FLOOR_DEG = 1e-3, 1e-4  # an exact pose is drawn at this error on a log axis


def _figure(width: float, height: float, ncols: int = 1) -> tuple[Figure, list[Axes]]:
    """A white figure of ``width x height`` inches (100 dpi) with ``ncols`` axes side by side."""
    fig = Figure(figsize=(width, height), dpi=100, layout="constrained")
    axes = fig.subplots(1, ncols, squeeze=False)[0]
    return fig, list(axes)


def stage_errors(rows: Sequence[Mapping[str, Any]], stage: str
                 ) -> tuple[np.ndarray, np.ndarray] | None:
    """``(translation [N], rotation_deg [N])`` of one stage (``inf``: failed), or None if no
    row has that stage."""
    key_t, key_r = f"{stage}_translation_error", f"{stage}_rotation_error_deg"
    if not any(key_t in r for r in rows):
        return None

    def column(key: str) -> np.ndarray:
        vals = [r.get(key) for r in rows]
        return np.array([math.inf if v is None else float(v) for v in vals], dtype=np.float64)

    return column(key_t), column(key_r)


def _present_stages(rows: Sequence[Mapping[str, Any]]
                    ) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """``(stage, translation cm [N], rotation deg [N])`` of every stage the rows hold."""
    out = []
    for stage in STAGES:
        errs = stage_errors(rows, stage)
        if errs is not None:
            out.append((stage, errs[0] * _CM, errs[1]))
    return out


def _log_ticks(axis: Any, lo: float, hi: float) -> None:
    """Readable ticks on a log axis spanning ``[lo, hi]``: plain numbers (``0.2``, ``5``, not
    ``2 x 10^-1``) at 1, 2, 5 x 10^k when it spans up to three decades, else at 10^k."""
    decades = math.log10(max(hi, lo * 1.0001) / lo) if lo > 0 else 10.0
    axis.set_major_locator(LogLocator(base=10.0, subs=(1.0, 2.0, 5.0) if decades <= 3
                                      else (1.0,)))
    axis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))
    axis.set_minor_formatter(NullFormatter())


def _no_data(ax: Axes, text: str) -> None:
    ax.text(0.5, 0.5, text, ha="center", va="center", transform=ax.transAxes, color="0.4")


def cumulative_error_figure(rows: Sequence[Mapping[str, Any]]) -> Figure:
    """The fraction of all queries whose error is at most x, per stage, for translation (cm)
    and rotation (deg), on log x axes.

    Each stage is a step line (``label`` the stage name) through the sorted finite errors
    ``e_(1) <= ... <= e_(k)`` at heights ``1/N, ..., k/N`` (``N`` the number of rows, so failed
    queries keep the curve below 1); exact zeros are drawn at a small floor. Dotted vertical
    lines mark the thresholds of :data:`stdloc.evaluate.RECALL_THRESHOLDS` under 1 m / 10 deg.
    """
    fig, (ax_t, ax_r) = _figure(10.0, 3.8, 2)
    n = max(len(rows), 1)
    stages = _present_stages(rows)
    for ax, which, unit, floor in ((ax_t, 0, "cm", _FLOOR_CM), (ax_r, 1, "deg", _FLOOR_DEG)):
        drawn = False
        for stage, t_cm, r_deg in stages:
            e = np.sort((t_cm, r_deg)[which])
            e = np.maximum(e[np.isfinite(e)], floor)
            if len(e) == 0:
                continue
            ax.step(e, np.arange(1, len(e) + 1) / n, where="post", label=stage,
                    color=STAGE_COLORS[stage], linewidth=1.8)
            drawn = True
        thresholds = sorted({(tt * _CM, rr)[which] for tt, rr in RECALL_THRESHOLDS.values()})
        for v in thresholds:
            if v <= (100.0 if which == 0 else 10.0):
                ax.axvline(v, color="0.6", linestyle=":", linewidth=1.0)
        ax.set_ylim(0.0, 1.02)
        ax.set_xlabel(f"{'translation' if which == 0 else 'rotation'} error ({unit})")
        ax.set_ylabel("fraction of queries")
        ax.grid(True, which="major", alpha=0.3)
        if drawn:
            ax.set_xscale("log")
            _log_ticks(ax.xaxis, *ax.get_xlim())
            ax.legend(loc="lower right")
        else:
            _no_data(ax, "no localized query")
    fig.suptitle(f"Cumulative error distribution ({len(rows)} queries)")
    return fig


def _log_bins(values: Sequence[np.ndarray], floor: float, num: int = 30) -> np.ndarray | None:
    """Log-spaced bin edges covering every finite value (clipped at ``floor``), or None."""
    finite = [np.maximum(v[np.isfinite(v)], floor) for v in values]
    allv = np.concatenate(finite) if finite else np.zeros(0)
    if len(allv) == 0:
        return None
    lo, hi = float(allv.min()), float(allv.max())
    if hi <= lo * 1.0001:
        lo, hi = lo / 2.0, hi * 2.0
    return np.geomspace(lo, hi * 1.0001, num + 1)


def error_histogram_figure(rows: Sequence[Mapping[str, Any]], num_bins: int = 20) -> Figure:
    """Histograms of the translation (cm) and rotation (deg) errors per stage.

    Both stages share ``num_bins`` log-spaced bins per panel, their bars side by side in each
    bin; each bar series (one :class:`~matplotlib.container.BarContainer` per stage, in
    :data:`STAGES` order, ``label`` "stage (k failed)") counts the finite errors only, the
    failures are counted in the label.
    """
    fig, (ax_t, ax_r) = _figure(10.0, 3.6, 2)
    stages = _present_stages(rows)
    for ax, which, unit, floor in ((ax_t, 0, "cm", _FLOOR_CM), (ax_r, 1, "deg", _FLOOR_DEG)):
        bins = _log_bins([s[1 + which] for s in stages], floor, num_bins)
        if bins is None:
            _no_data(ax, "no localized query")
        else:
            ratio = bins[1:] / bins[:-1]  # [B]; each stage gets its share of a bin (log x)
            for k, (stage, t_cm, r_deg) in enumerate(stages):
                e = (t_cm, r_deg)[which]
                finite = np.maximum(e[np.isfinite(e)], floor)
                counts = np.histogram(finite, bins)[0]
                left = bins[:-1] * ratio ** (k / len(stages))
                right = bins[:-1] * ratio ** ((k + 1) / len(stages))
                ax.bar(left, counts, width=right - left, align="edge",
                       color=STAGE_COLORS[stage],
                       label=f"{stage} ({len(e) - len(finite)} failed)")
            ax.set_xscale("log")
            _log_ticks(ax.xaxis, float(bins[0]), float(bins[-1]))
            ax.yaxis.set_major_locator(MaxNLocator(integer=True))
            ax.legend(loc="best")
        ax.set_xlabel(f"{'translation' if which == 0 else 'rotation'} error ({unit})")
        ax.set_ylabel("queries")
        ax.grid(True, axis="y", alpha=0.3)
    fig.suptitle("Error histograms")
    return fig


# --------------------------------------------------------------------------- trajectories


def camera_centres(w2c: np.ndarray) -> np.ndarray:
    """Camera centres ``-R^T t`` of world-to-camera poses ``[N, 4, 4]`` (or ``[N, 3, 4]``).
    -> # [N, 3]"""
    w2c = np.asarray(w2c, dtype=np.float64).reshape(-1, w2c.shape[-2], 4)
    R, t = w2c[:, :3, :3], w2c[:, :3, 3]
    return -np.einsum("nji,nj->ni", R, t)


def top_down_basis(w2c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The plane a top-down plot of these cameras is drawn in: ``(origin [3], axes [2, 3])``.

    "Up" is the normal of the camera centres' plane when they lie nearly in one (least spread
    under 5 % of the next: a ring around an object, a walk at one height; signed to agree
    with the cameras' mean up direction), else the mean of the cameras' up directions (``-y``
    of the OpenCV camera frame, in world coordinates) when they agree (mean length > 0.3),
    else the direction of least spread. The two plot axes are the principal directions of the
    centres within the plane orthogonal to up (the first the wider spread, its largest world
    component positive) with ``axes[0] x axes[1] = up``: the plot is seen from above, not
    mirrored.

    Args:
        w2c: world-to-camera poses. # [N, 4, 4], N >= 1
    """
    w2c = np.asarray(w2c, dtype=np.float64)
    centres = camera_centres(w2c)
    origin = centres.mean(axis=0)
    mean_up = (-w2c[:, 1, :3]).mean(axis=0)  # rows of R: the camera axes in world coordinates
    cov = np.cov((centres - origin).T) if len(centres) > 1 else np.eye(3)
    evals, evecs = np.linalg.eigh(cov)  # ascending
    normal = evecs[:, 0]
    if evals[0] <= 0.05 * evals[1] or np.linalg.norm(mean_up) < 0.3:
        up = normal if normal @ mean_up >= 0 else -normal
    else:
        up = mean_up / np.linalg.norm(mean_up)
    proj = np.eye(3) - np.outer(up, up)
    pevals, pevecs = np.linalg.eigh(proj @ cov @ proj)
    a0 = pevecs[:, int(np.argmax(pevals))]
    if a0[int(np.argmax(np.abs(a0)))] < 0:
        a0 = -a0
    a1 = np.cross(up, a0)  # a0 x a1 = up
    return origin, np.stack([a0, a1])


def _pose_w2c(pose: Sequence[float]) -> np.ndarray:
    """A row's ``[qw, qx, qy, qz, tx, ty, tz]`` as a 4x4 world-to-camera matrix."""
    w2c = np.eye(4)
    w2c[:3, :3] = quat_to_rotmat(np.asarray(pose[:4], dtype=np.float64))
    w2c[:3, 3] = np.asarray(pose[4:7], dtype=np.float64)
    return w2c


def final_errors_cm(rows: Sequence[Mapping[str, Any]]) -> np.ndarray:
    """The translation error (cm) of each row's final pose: dense if it ran, else sparse. # [N]"""
    out = []
    for r in rows:
        v = r.get("dense_translation_error", r.get("sparse_translation_error"))
        out.append(math.inf if v is None else float(v) * _CM)
    return np.array(out, dtype=np.float64)


def trajectory_figure(mapping_w2c: np.ndarray, query_w2c: np.ndarray,
                      rows: Sequence[Mapping[str, Any]]) -> Figure:
    """Mapping and query cameras seen from above (:func:`top_down_basis` of all of them).

    Artists, by ``label``: ``"mapping cameras"`` (grey dots), ``"query GT"`` (black rings),
    ``"query estimate"`` (dots coloured by the final translation error on a log colour scale,
    with a colour bar; a thin grey segment joins each to its ground truth) and ``"failed"``
    (red crosses at the ground truth of queries with no pose). The axes are in the dataset's
    unit with equal aspect.

    Args:
        mapping_w2c: the mapping cameras. # [M, 4, 4]
        query_w2c: ground truth of the queries, in the order of ``rows``. # [Q, 4, 4]
        rows: evaluation rows (``pose`` and the errors), one per query.
    """
    mapping_w2c = np.asarray(mapping_w2c, dtype=np.float64).reshape(-1, 4, 4)
    query_w2c = np.asarray(query_w2c, dtype=np.float64).reshape(-1, 4, 4)
    if len(query_w2c) != len(rows):
        raise ValueError(f"trajectory_figure: {len(query_w2c)} query poses but {len(rows)} rows")
    fig, (ax,) = _figure(7.0, 6.0)
    everything = np.concatenate([mapping_w2c, query_w2c])
    if len(everything) == 0:
        _no_data(ax, "no cameras")
        return fig
    origin, axes = top_down_basis(everything)

    def plane(centres: np.ndarray) -> np.ndarray:  # [N, 3] -> [N, 2]
        return (centres - origin) @ axes.T

    ax.scatter(*plane(camera_centres(mapping_w2c)).T, s=8, color="0.6",
               label="mapping cameras", zorder=1)
    gt = plane(camera_centres(query_w2c))
    est_rows = [i for i, r in enumerate(rows) if r.get("pose") is not None]
    failed = [i for i, r in enumerate(rows) if r.get("pose") is None]
    ax.scatter(*gt.T, s=36, facecolors="none", edgecolors="black", linewidths=1.0,
               label="query GT", zorder=2)
    if est_rows:
        est = plane(camera_centres(np.stack([_pose_w2c(rows[i]["pose"]) for i in est_rows])))
        err = np.maximum(final_errors_cm(rows)[est_rows], _FLOOR_CM)
        for i, p in zip(est_rows, est, strict=True):
            ax.plot([gt[i, 0], p[0]], [gt[i, 1], p[1]], color="0.5", linewidth=0.6, zorder=2)
        finite = err[np.isfinite(err)]
        lo = float(finite.min()) if len(finite) else 1.0
        hi = max(float(finite.max()) if len(finite) else 1.0, lo * 10.0)
        sc = ax.scatter(*est.T, s=16, c=np.where(np.isfinite(err), err, hi), cmap="viridis",
                        norm=LogNorm(lo, hi), label="query estimate", zorder=3)
        bar = fig.colorbar(sc, ax=ax, label="translation error (cm)")
        _log_ticks(bar.ax.yaxis, lo, hi)
    if failed:
        ax.scatter(*gt[failed].T, marker="x", s=40, color="tab:red", label="failed", zorder=4)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (top-down, dataset unit)")
    ax.set_ylabel("y (top-down, dataset unit)")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize="small")
    ax.set_title(f"Cameras from above: {len(mapping_w2c)} mapping, {len(rows)} queries")
    return fig
