"""Cross-validated scenes: ``folds = K`` in a recipe's scene, or ``stdloc bench --folds K``.

A real scene of a few dozen photos leaves a handful of queries (herz-jesus-p25: 5), too few
for a comparison to mean much. With ``K`` folds the scene's photos of every split, sorted by
name, are dealt into ``K`` folds (photo ``i`` into fold ``i mod K``); fold ``k`` is a scene of
its own (``SCENE/fold{k}``): its photos are the queries, all the others the mapping photos.
Every method maps and localizes each fold as an ordinary scene, on the same queries, and the
folds' per-query rows are merged into one row per method, so a 25-photo scene gives 25
queries. One scene radius serves all folds (fold 0's), so the relative recalls agree.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from stdloc.bench.recipe import Recipe, RecipeError, SceneSpec
from stdloc.bench.rows import cell_row, stage_errors
from stdloc.data.frames import Scene
from stdloc.evaluate import summarize, write_evaluation

__all__ = ["FoldOf", "expand_folds", "fold_name", "fold_scene", "load_fold", "merge_folds",
           "merged_mapping"]

#: A fold scene's ``(parent scene name, fold k, folds K)``.
FoldOf = tuple[str, int, int]


def fold_name(scene: str, k: int) -> str:
    """The name of fold ``k`` of ``scene``."""
    return f"{scene}/fold{k}"


def expand_folds(recipe: Recipe, folds: int | None = None) -> tuple[Recipe, dict[str, FoldOf]]:
    """``recipe`` with every scene of ``K > 1`` folds (its own ``folds``, or ``folds`` for
    every scene when given) replaced by its ``K`` fold scenes, and what each fold is of.

    Raises:
        RecipeError: folds for a scene with a prebuilt ``map_dir`` (a fold needs its own
            map) or ``folds < 1``.
    """
    if folds is not None and folds < 1:
        raise RecipeError(f"--folds must be >= 1, got {folds}")
    scenes: list[SceneSpec] = []
    of: dict[str, FoldOf] = {}
    for spec in recipe.scenes:
        k_folds = spec.folds if folds is None else folds
        if k_folds <= 1:
            scenes.append(dataclasses.replace(spec, folds=1))
            continue
        if spec.map_dir is not None:
            raise RecipeError(f"{recipe.source or recipe.name}: scene {spec.name!r}: folds "
                              f"need a map per fold; give [scenes.map] instead of map_dir")
        for k in range(k_folds):
            name = fold_name(spec.name, k)
            scenes.append(dataclasses.replace(spec, name=name, folds=1, split="test"))
            of[name] = (spec.name, k, k_folds)
    return dataclasses.replace(recipe, scenes=tuple(scenes)), of


def fold_scene(scene: Scene, folds: int, k: int) -> Scene:
    """Fold ``k`` of ``folds`` of ``scene``: every photo of every split, sorted by name; the
    ``i``-th a query (split ``test``) where ``i mod folds == k``, else a mapping photo.

    Raises:
        ValueError: fewer photos than folds.
    """
    frames = sorted(scene.frames, key=lambda f: f.name)
    if len(frames) < folds:
        raise ValueError(f"{scene.root}: {len(frames)} photos cannot make {folds} folds")
    dealt = [dataclasses.replace(f, split="test" if i % folds == k else "train")
             for i, f in enumerate(frames)]
    return dataclasses.replace(scene, frames=dealt)


def load_fold(spec: str) -> Scene:
    """The dataset of ``DATA``, or fold ``K`` of ``N`` of it for ``DATA@K/N``
    (:func:`fold_scene`), as benchmarks name a map of ``stdloc bench --folds N``'s.

    Raises:
        ValueError: a fold that is not ``K/N`` with ``0 <= K < N``.
    """
    from stdloc.data import load_dataset

    data, _, fold = spec.partition("@")
    scene = load_dataset(data)
    if not fold:
        return scene
    try:
        k, n = (int(x) for x in fold.split("/"))
    except ValueError:
        raise ValueError(f"{spec!r}: expected DATA@K/N, e.g. {data}@0/5") from None
    if not 0 <= k < n:
        raise ValueError(f"{spec!r}: fold K must be in [0, N), got {k} of {n}")
    return fold_scene(scene, n, k)


def merged_mapping(records: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """The mapping record of a folded cell: the folds' mean seconds and MB (one map's
    cost), their hashes joined."""
    return {"mapping_s": float(np.mean([r["mapping_s"] for r in records])),
            "map_mb": float(np.mean([r["map_mb"] for r in records])),
            "map_sha256": ",".join(r["map_sha256"] for r in records)}


def merge_folds(cells: Sequence[Any], results: list[dict[str, Any]], folds: dict[str, FoldOf],
                 radii: dict[str, float], output: Path) -> list[dict[str, Any]]:
    """The bench cells' ``results`` (``{"row", "errors", "rows", "mapping", "dense"}``, in
    the order of ``cells``) with each scene's folds merged into one per method: their rows
    concatenated and summarised again with the folds' radius, written to
    ``OUTPUT/cells/SCENE/METHOD``, the row marked with its ``folds``."""
    out: list[dict[str, Any]] = []
    merged: dict[tuple[str, str], list[tuple[Any, dict[str, Any]]]] = {}
    for cell, result in zip(cells, results, strict=True):
        if cell.scene.name not in folds:
            out.append(result)
            continue
        parent = folds[cell.scene.name][0]
        group = merged.setdefault((parent, cell.method.name), [])
        if not group:
            out.append({"merge": (parent, cell.method.name)})  # keeps the cells' order
        group.append((cell, result))
    for i, result in enumerate(out):
        if "merge" not in result:
            continue
        (parent, _), group = result["merge"], merged[result["merge"]]
        cell = group[0][0]
        rows = [r for _, res in group for r in res["rows"]]
        summary = summarize(rows, dense=group[0][1]["dense"], radius=radii[cell.scene.name])
        summary["method"] = cell.method.name
        summary["folds"] = len(group)
        write_evaluation(output / "cells" / parent / cell.method.name, rows, summary)
        row = cell_row(parent, cell.method, summary, rows,
                       merged_mapping([res["mapping"] for _, res in group]))
        row["folds"] = len(group)
        errors = stage_errors(rows, "dense" if row["stage"] == "photo" else row["stage"])
        out[i] = {"row": row, "errors": errors, "rows": rows}
    return out
