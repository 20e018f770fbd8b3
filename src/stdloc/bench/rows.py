"""The rows of a bench's ``summary.json``: a cell's row, its per-query errors, and each
method's ratios and paired statistics against the recipe's baseline."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from stdloc.bench.recipe import MethodSpec
from stdloc.bench.stats import paired_comparison

__all__ = ["cell_row", "paired", "ratios", "stage_errors"]


def cell_row(scene: str, method: MethodSpec, summary: dict[str, Any],
             rows: list[dict[str, Any]], mapping: dict[str, Any]) -> dict[str, Any]:
    """The ``summary.json`` row of the cell of ``scene`` and ``method``: its evaluation
    ``summary`` and ``rows`` (:mod:`stdloc.evaluate`) and its ``mapping`` record."""
    stage = "dense" if "dense" in summary else "sparse"
    s = summary[stage]
    inl_key = "dense_inliers" if stage == "dense" else "sparse_inliers"
    if stage == "dense" and any(r.get("photo_refined") for r in rows):
        stage, inl_key = "photo", "photo_inliers"  # the final poses: the photo refinement's
    inliers = [r.get(inl_key, 0) for r in rows if r["success"]]
    return {"scene": scene, "method": method.name, "kind": method.kind,
            "stage": stage, "num_queries": summary["num_queries"],
            "median_translation_error": s["median_translation_error"],
            "median_rotation_error_deg": s["median_rotation_error_deg"],
            "recall": s["recall"], "recall_relative": s.get("recall_relative", {}),
            "success_rate": s["success_rate"], "ms_per_query": summary["timing_ms"]["total"],
            "median_inliers": float(np.median(inliers)) if inliers else 0.0,
            "scene_radius": summary["scene_radius"], "mapping_s": mapping["mapping_s"],
            "map_mb": mapping["map_mb"]}


def stage_errors(rows: list[dict[str, Any]], stage: str) -> dict[str, list[float]]:
    """Per-query translation and rotation errors of a stage (inf: failed)."""
    def val(r: dict[str, Any], key: str) -> float:
        v = r.get(f"{stage}_{key}")
        return math.inf if v is None else float(v)

    return {"names": [r["name"] for r in rows],
            "translation": [val(r, "translation_error") for r in rows],
            "rotation_deg": [val(r, "rotation_error_deg") for r in rows]}


def ratios(results: list[dict[str, Any]], baseline: str | None) -> list[dict[str, Any]]:
    """Per scene and method: its value / the baseline's (medians, recalls, ms per query),
    and the paired statistics of the two on the same queries
    (:func:`~stdloc.bench.stats.paired_comparison`)."""
    if baseline is None:
        return []
    base = {r["row"]["scene"]: r for r in results if r["row"]["method"] == baseline}

    def ratio(a: Any, b: Any) -> float | None:
        if a is None or b is None or not (math.isfinite(a) and math.isfinite(b)) or b == 0:
            return None
        return a / b

    out = []
    for result in results:
        r = result["row"]
        if r["scene"] not in base or r["method"] == baseline:
            continue
        b, b_errors = base[r["scene"]]["row"], base[r["scene"]]["errors"]
        out.append({"scene": r["scene"], "method": r["method"], "baseline": baseline,
                    "median_translation_error": ratio(r["median_translation_error"],
                                                      b["median_translation_error"]),
                    "median_rotation_error_deg": ratio(r["median_rotation_error_deg"],
                                                       b["median_rotation_error_deg"]),
                    "recall_5cm_5deg": ratio(r["recall"]["5cm_5deg"], b["recall"]["5cm_5deg"]),
                    "recall_2pct_2deg": ratio(r["recall_relative"].get("2pct_2deg"),
                                              b["recall_relative"].get("2pct_2deg")),
                    "ms_per_query": ratio(r["ms_per_query"], b["ms_per_query"]),
                    "paired": paired(result["errors"], b_errors)})
    return out


def paired(errors: dict[str, Any], base: dict[str, Any]) -> dict[str, Any] | None:
    """:func:`paired_comparison` of two cells' errors, matched by query name (None when
    their queries differ)."""
    names, base_names = errors.get("names"), base.get("names")
    if names is not None and base_names is not None:
        if sorted(names) != sorted(base_names):
            return None
        order = {n: i for i, n in enumerate(base_names)}
        at = [order[n] for n in names]
        base = {k: [base[k][i] for i in at] for k in ("translation", "rotation_deg")}
    elif len(errors["translation"]) != len(base["translation"]):
        return None
    return paired_comparison(errors, base)
