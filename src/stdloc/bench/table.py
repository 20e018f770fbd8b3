"""The outputs of ``stdloc bench``: a Markdown table and a recall-curve plot (matplotlib).

:func:`summary_markdown` writes one table per scene and one averaged over the scenes
(median cm / deg, recalls at (5 cm, 5 deg), (2 cm, 2 deg) and (2 % of the scene radius,
2 deg), success, ms per query, mapping seconds, map MB), then the ratios against the
recipe's baseline. :func:`recall_curves` gives the curves' data and
:func:`write_recall_plot` draws them: per scene, the fraction of queries within ``p`` % of
the scene radius and ``p`` degrees, for ``p`` from 0.01 to 10 (log scale).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from stdloc.atomic import atomic_write

__all__ = ["CURVE_PERCENT", "recall_curves", "summary_markdown", "write_recall_plot"]

#: The thresholds ``p`` of the recall curves: translation <= p % of the scene radius and
#: rotation <= p degrees (log-spaced, with the table's 1, 2 and 5 exactly).
CURVE_PERCENT = np.unique(np.concatenate([np.logspace(-2, 1, 61), [1.0, 2.0, 5.0]]))

_COLUMNS = ("median cm / deg", "5cm,5°", "2cm,2°", "2%,2°", "success", "ms/query",
            "mapping s", "map MB")


def _num(v: float | None, fmt: str) -> str:
    return "–" if v is None or not math.isfinite(v) else format(v, fmt)


def _pct(v: float | None) -> str:
    return "–" if v is None else f"{100 * v:.0f} %"


def _cells(r: dict[str, Any]) -> list[str]:
    t, rot = r["median_translation_error"], r["median_rotation_error_deg"]
    return [f"{_num(None if t is None else 100 * t, '.3g')} / {_num(rot, '.3g')}",
            _pct(r["recall"].get("5cm_5deg")), _pct(r["recall"].get("2cm_2deg")),
            _pct(r["recall_relative"].get("2pct_2deg")), _pct(r["success_rate"]),
            _num(r["ms_per_query"], ".0f"), _num(r["mapping_s"], ".0f"),
            _num(r["map_mb"], ".1f")]


def _table(first: str, rows: Sequence[tuple[str, list[str]]]) -> list[str]:
    lines = [f"| {first} | " + " | ".join(_COLUMNS) + " |",
             "|---" * (len(_COLUMNS) + 1) + "|"]
    lines += [f"| {name} | " + " | ".join(cells) + " |" for name, cells in rows]
    return lines


def _mean(values: Sequence[float | None]) -> float | None:
    v = [x for x in values if x is not None]
    return float(np.mean(v)) if v and len(v) == len(values) else None


def _averaged(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per method, the mean over scenes of every column (None if a scene lacks it)."""
    methods = list(dict.fromkeys(r["method"] for r in rows))
    out = []
    for m in methods:
        rs = [r for r in rows if r["method"] == m]
        avg = {k: _mean([r[k] for r in rs]) for k in (
            "median_translation_error", "median_rotation_error_deg", "success_rate",
            "ms_per_query", "mapping_s", "map_mb")}
        avg["recall"] = {k: _mean([r["recall"].get(k) for r in rs])
                         for k in ("5cm_5deg", "2cm_2deg")}
        avg["recall_relative"] = {"2pct_2deg": _mean([r["recall_relative"].get("2pct_2deg")
                                                      for r in rs])}
        out.append({"method": m, **avg})
    return out


def _ratio(v: float | None) -> str:
    return "–" if v is None else f"{v:.2f}x"


def _interval(stats: dict[str, Any] | None) -> str:
    """``[lo, hi]`` of a paired comparison's ratio interval ("" without one)."""
    ci = (stats or {}).get("ratio_ci95") or [None, None]
    if ci[0] is None or ci[1] is None:
        return ""
    return f"[{_num(ci[0], '.2f')}, {_num(ci[1], '.2f')}]"


def _wins(stats: dict[str, Any] | None) -> str:
    return "–" if not stats else f"{stats['wins']} / {stats['losses']}"


def summary_markdown(summary: dict[str, Any]) -> str:
    """The Markdown report of a bench ``summary`` (module docstring)."""
    rows = summary["rows"]
    recipe = summary["recipe"]
    lines = [f"# stdloc bench: {recipe['name']}", "",
             f"{len(rows)} cells, engine {summary['engine']}, {summary['threads']} torch "
             f"threads per job, finished {summary['finished_at']}. Errors are medians over "
             "all queries (a failed query counts as infinitely wrong); ms/query is the "
             "median total.", ""]
    for scene in dict.fromkeys(r["scene"] for r in rows):
        rs = [r for r in rows if r["scene"] == scene]
        radius = rs[0]["scene_radius"]
        folds = rs[0].get("folds")
        held = (f" ({folds} folds: each photo a query of the map built without its fold)"
                if folds else "")
        lines += [f"## {scene}", "",
                  f"{rs[0]['num_queries']} queries{held}, scene radius {_num(radius, '.3g')} "
                  f"(2 % = {_num(None if radius is None else 2 * radius, '.3g')} cm)", ""]
        lines += _table("method", [(f"{r['method']} ({r['stage']}, {r['median_inliers']:.0f}"
                                    " inliers)", _cells(r)) for r in rs])
        lines.append("")
    if len({r["scene"] for r in rows}) > 1:
        lines += ["## averaged over the scenes", ""]
        lines += _table("method", [(a["method"], _cells(a)) for a in _averaged(rows)])
        lines.append("")
    if summary.get("ratios"):
        base = summary["ratios"][0]["baseline"]
        lines += [f"## ratios against {base} (below 1: smaller error / faster; above 1: "
                  "higher recall)", "",
                  "n: the queries of the scene, the same for both; wins / losses: queries "
                  f"where the method's error is smaller / larger than {base}'s; [lo, hi]: the "
                  "bootstrap 95 % interval of the ratio of medians (queries resampled in "
                  "pairs, seeded).", "",
                  "| scene | method | n | median t | wins / losses t | median R | "
                  "wins / losses R | recall 5cm,5° | recall 2%,2° | ms/query |",
                  "|---|---|---|---|---|---|---|---|---|---|"]
        for q in summary["ratios"]:
            paired = q.get("paired") or {}
            lines.append(f"| {q['scene']} | {q['method']} | {paired.get('num_queries', '–')} | "
                         f"{_ratio(q['median_translation_error'])} "
                         f"{_interval(paired.get('translation'))} | "
                         f"{_wins(paired.get('translation'))} | "
                         f"{_ratio(q['median_rotation_error_deg'])} "
                         f"{_interval(paired.get('rotation_deg'))} | "
                         f"{_wins(paired.get('rotation_deg'))} | "
                         f"{_ratio(q['recall_5cm_5deg'])} | {_ratio(q['recall_2pct_2deg'])} | "
                         f"{_ratio(q['ms_per_query'])} |")
        lines.append("")
    return "\n".join(lines)


def recall_curves(summary: dict[str, Any]) -> dict[str, dict[str, np.ndarray]]:
    """Scene -> method -> recall at :data:`CURVE_PERCENT` (the plot's data). # [P]"""
    from stdloc.evaluate import recall_curve

    curves: dict[str, dict[str, np.ndarray]] = {}
    for r in summary["rows"]:
        err = summary["errors"][f"{r['scene']}/{r['method']}"]
        radius = r["scene_radius"]
        if radius is None or not math.isfinite(radius) or radius <= 0:
            continue
        trans = np.array([math.inf if v is None else v for v in err["translation"]])
        rot = np.array([math.inf if v is None else v for v in err["rotation_deg"]])
        curves.setdefault(r["scene"], {})[r["method"]] = recall_curve(
            rot, trans, CURVE_PERCENT / 100.0 * radius, CURVE_PERCENT)
    return curves


def write_recall_plot(summary: dict[str, Any], path: str | Path) -> Path:
    """Draw :func:`recall_curves` (one panel per scene) into the PNG ``path``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    curves = recall_curves(summary)
    n = max(len(curves), 1)
    fig, axes = plt.subplots(1, n, figsize=(4.2 * n, 3.4), squeeze=False)
    for ax, (scene, by_method) in zip(axes[0], curves.items(), strict=False):
        for method, recall in by_method.items():
            ax.plot(CURVE_PERCENT, 100 * recall, label=method)
        ax.set_xscale("log")
        ax.set_ylim(0, 102)
        ax.set_title(scene)
        ax.set_xlabel("threshold p: t ≤ p % of the scene radius, R ≤ p°")
        ax.set_ylabel("recall (%)")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(loc="lower right", fontsize="small")
    fig.tight_layout()
    out = atomic_write(path, lambda f: fig.savefig(f, format="png", dpi=110))
    plt.close(fig)
    return out
