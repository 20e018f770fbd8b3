"""``stdloc bench RECIPE.toml``: map each scene once, evaluate every method on the same queries.

Layout of ``--output`` (default ``bench/``)::

    data/SCENE/                  synthetic scenes, generated
    maps/SCENE/                  the scene's stdloc map (maps/SCENE@METHOD: a method's own
                                 mapping settings); none for a scene with ``map_dir``
    baselines/SCENE/METHOD/      a sift-pnp method's SIFT database and triangulated model
    cells/SCENE/METHOD/          the evaluation (queries.jsonl journal, queries.csv/json,
                                 summary.json, poses.txt) and cell.json (its key and row)
    summary.json, summary.md, recall.png

**Resumable**: maps resume per stage (:func:`stdloc.mapping.pipeline.build_map`), baselines
are reused when built from the same frames and config, a cell whose ``cell.json`` has the
same key (recipe entries, map file hash, threads) is reused as it is, and a cell cut short
resumes from its journal. **Same queries**: every method of a scene localizes the same
frames, and its relative recalls use one scene radius (the recipe's, else that of the scene's
stdloc map, else of the first baseline's points).

**Folds** (``BenchOptions.folds``, a scene's ``folds``): a scene is cross-validated as
``SCENE/fold{k}`` scenes (maps ``maps/SCENE/fold{k}``, cells ``cells/SCENE/fold{k}/METHOD``)
whose rows are merged into ``cells/SCENE/METHOD`` and one summary row
(:mod:`stdloc.bench.folds`).

With a :class:`~stdloc.ray_engine.RayOptions`, mapping jobs run as Ray tasks (all scenes at
once, each requesting the scene's ``gpus``) and each cell's queries as batches on an actor
pool (:class:`~stdloc.ray_engine.RayEngine`); the rows are those of the serial run.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import logging
import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np

from stdloc.atomic import atomic_write_text
from stdloc.bench.folds import FoldOf, expand_folds, fold_name, fold_scene, merge_folds
from stdloc.bench.recipe import MethodSpec, Recipe, RecipeError, SceneSpec
from stdloc.bench.rows import cell_row, ratios, stage_errors
from stdloc.bench.table import summary_markdown, write_recall_plot
from stdloc.chunkmap import CHUNKS_JSON, is_chunked_map, read_chunk_plan
from stdloc.configs import toml_tuples
from stdloc.data.frames import Frame, Scene
from stdloc.evaluate import (
    Journal,
    evaluate_rows,
    localize_row,
    scene_radius,
    write_evaluation,
    write_json,
)
from stdloc.hashing import file_sha256
from stdloc.jsonio import jsonable
from stdloc.mapdir import CACHE_DIR, CHECKPOINTS_DIR, MAP_JSON
from stdloc.ray_engine import RayEngine, RayOptions
from stdloc.threads import default_threads, torch_threads

__all__ = ["BenchOptions", "map_config", "run_bench"]

logger = logging.getLogger(__name__)

CELL_JSON = "cell.json"


@dataclass(frozen=True)
class BenchOptions:
    """How to run a recipe.

    Attributes:
        output: output folder (module docstring).
        ray: run on Ray (None: serially in this process).
        progress: show progress bars.
        restart: discard finished cells and journals (maps and baselines are still reused).
        folds: cross-validate every scene with this many folds (None: each scene's own
            ``folds``; 1: none), :mod:`stdloc.bench.folds`.
    """

    output: Path = Path("bench")
    ray: RayOptions | None = None
    progress: bool = True
    restart: bool = False
    folds: int | None = None


@dataclass(frozen=True)
class _Cell:
    """One (scene, method) of a recipe and where its inputs live."""

    scene: SceneSpec
    method: MethodSpec
    map_dir: Path  # stdloc: the map; sift-pnp: the baseline's folder

    @property
    def name(self) -> str:
        return f"{self.scene.name}/{self.method.name}"

    @property
    def device(self) -> str:
        """Where the cell maps and localizes: CUDA for a scene that asks for GPUs."""
        return "cuda" if self.scene.gpus > 0 else "cpu"


def _merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    """``over`` on top of ``base``; the per-stage tables are merged key by key."""
    out = dict(base)
    for k, v in over.items():
        out[k] = {**out.get(k, {}), **v} if isinstance(v, dict) else v
    return out


def map_config(table: dict[str, Any]):
    """The :class:`~stdloc.mapping.pipeline.MapConfig` of a recipe's mapping table
    (:func:`~stdloc.mapping.pipeline.map_config_from_table`)."""
    from stdloc.mapping.pipeline import map_config_from_table

    return map_config_from_table(table)


def _check_map_config(recipe: Recipe, scene: SceneSpec, method: MethodSpec,
                      table: dict[str, Any]) -> None:
    from stdloc.mapping.chunks import chunk_config_from_setting

    try:
        map_config(table)
        chunk_config_from_setting(table.get("chunks"))
    except (TypeError, ValueError) as err:
        raise RecipeError(f"{recipe.source or recipe.name}: scene {scene.name!r}, method "
                          f"{method.name!r}: mapping settings {table}: {err}") from None


def _prepare_scene(spec: SceneSpec, output: Path, progress: bool,
                   clahe: bool | None = None) -> Scene:
    """Generate a synthetic scene if needed, then read it with its preprocessing (``clahe``:
    None for the recipe's; False for the raw images a stdloc map's queries need, since the
    map applies its recorded CLAHE itself)."""
    from stdloc.data import load_dataset

    path = spec.path
    if spec.synthetic is not None:
        opts = toml_tuples({k: v for k, v in spec.synthetic.items() if k != "kind"})
        path = output / "data" / spec.name
        if spec.synthetic["kind"] == "room":
            from stdloc.data.synthetic import SyntheticConfig, generate

            generate(path, SyntheticConfig(**opts))
        else:
            from stdloc.data.synthetic_object import ObjectSceneConfig, generate_object_scene

            generate_object_scene(path, ObjectSceneConfig(**opts), progress=progress)
    assert path is not None
    if not path.is_dir():
        raise FileNotFoundError(f"scene {spec.name!r}: dataset folder {path} does not exist")
    options: dict[str, Any] = {"clahe": spec.clahe if clahe is None else clahe}
    if spec.masks_dir is not None:
        options["masks_dir"] = spec.masks_dir
    if spec.undistort_dir is not None:
        options["undistort_dir"] = spec.undistort_dir
    return load_dataset(path, spec.format, **options)


def _check_prebuilt(spec: SceneSpec, scene: Scene) -> None:
    """A scene's ``map_dir`` must hold a complete map built from this scene."""
    from stdloc.mapdir import read_map_json
    from stdloc.mapping.train import scene_fingerprint

    if is_chunked_map(spec.map_dir):
        read_chunk_plan(spec.map_dir)  # complete, or an error naming what is missing
        return
    meta = read_map_json(spec.map_dir)
    built = meta.get("scene", {}).get("sha256")
    if built is not None and built != scene_fingerprint(scene)["sha256"]:
        raise ValueError(f"scene {spec.name!r}: map_dir {spec.map_dir} holds a map of another "
                         f"scene (built from {meta['scene'].get('root')!r})")
    missing = [s for s in ("gaussians", "landmarks")
               if meta.get("stages", {}).get(s, {}).get("status") != "complete"]
    if missing:
        raise ValueError(f"scene {spec.name!r}: map_dir {spec.map_dir} is not a complete map "
                         f"(stages {missing} missing); build it with stdloc map")


def _queries(scene: Scene, spec: SceneSpec) -> list[Frame]:
    frames = scene.split(spec.split)
    if not frames:
        raise ValueError(f"scene {spec.name!r}: no frames in split {spec.split!r}")
    return frames[:spec.max_queries] if spec.max_queries else frames


# -- jobs (module-level, so Ray can ship them) ------------------------------------------------


def _map_job(scene: Scene, map_dir: Path, table: dict[str, Any], device: str,
             progress: bool) -> str:
    from stdloc.mapping.chunks import build_from_settings

    build_from_settings(scene, map_dir, table, progress=progress, device=device)
    return str(map_dir)


def _baseline_config(method: MethodSpec):
    from stdloc.baselines import SiftPnPConfig

    return SiftPnPConfig.from_dict(method.baseline)


def _baseline_job(frames: list[Frame], work_dir: Path, method: MethodSpec,
                  progress: bool) -> str:
    from stdloc.baselines import SiftPnPLocalizer

    SiftPnPLocalizer.open(frames, work_dir, _baseline_config(method), progress)
    return str(work_dir)


def _open_localizer(cell: _Cell, frames_train: list[Frame]) -> Any:
    """The cell's localizer (built where it runs: this process or a Ray actor)."""
    if cell.method.kind == "stdloc":
        from stdloc.localize import LocalizerConfig, open_localizer

        return open_localizer(cell.map_dir, LocalizerConfig.from_options(
            cell.method.localizer), device=cell.device)
    from stdloc.baselines import SiftPnPLocalizer

    return SiftPnPLocalizer.load(frames_train, cell.map_dir, _baseline_config(cell.method))


# -- the plan ---------------------------------------------------------------------------------


def _cells(recipe: Recipe, output: Path) -> list[_Cell]:
    cells = []
    for scene in recipe.scenes:
        for method in recipe.methods:
            if method.kind == "stdloc" and scene.map_dir is not None and not method.map:
                map_dir = scene.map_dir  # built before: used as it is
            elif method.kind == "stdloc":
                table = _merge(scene.map, method.map)
                _check_map_config(recipe, scene, method, table)
                sub = scene.name if not method.map else f"{scene.name}@{method.name}"
                map_dir = output / "maps" / sub
            else:
                map_dir = output / "baselines" / scene.name / method.name
            cells.append(_Cell(scene, method, map_dir))
    return cells


def _jobs(cells: list[_Cell], scenes: dict[str, Scene], progress: bool
          ) -> tuple[list[Callable[[], str]], list[float]]:
    """One mapping job per distinct map folder, with the GPUs it asks for."""
    jobs, gpus, seen = [], [], set()
    for cell in cells:
        if cell.map_dir in seen or cell.map_dir == cell.scene.map_dir:
            continue
        seen.add(cell.map_dir)
        scene = scenes[cell.scene.name]
        if cell.method.kind == "stdloc":
            table = _merge(cell.scene.map, cell.method.map)
            jobs.append(functools.partial(_map_job, scene, cell.map_dir, table, cell.device,
                                          progress))
            gpus.append(cell.scene.gpus)
        else:
            jobs.append(functools.partial(_baseline_job, scene.split("train"), cell.map_dir,
                                          cell.method, progress))
            gpus.append(0.0)
    return jobs, gpus


# -- records ----------------------------------------------------------------------------------


def _folder_mb(path: Path, skip: tuple[str, ...] = (CACHE_DIR, CHECKPOINTS_DIR)) -> float:
    """MB of the map's data files: the JSON records (which hold timings) and the caches
    excluded, so a rebuilt map has the same size."""
    total = 0
    for p in path.rglob("*"):
        if (p.is_file() and p.suffix != ".json"
                and not any(part in skip for part in p.relative_to(path).parts)):
            total += p.stat().st_size
    return total / 2**20


def _mapping_record(cell: _Cell) -> dict[str, Any]:
    """``mapping_s`` (from the stage records, so a reused map keeps its time), ``map_mb``,
    ``map_sha256`` (what the cell's results depend on) and the scene radius it implies."""
    from stdloc.baselines.sift_pnp import BASELINE_JSON

    if cell.method.kind == "stdloc" and is_chunked_map(cell.map_dir):
        plan = read_chunk_plan(cell.map_dir)
        seconds = sum(_build_seconds(cell.map_dir / c.dir) for c in plan.chunks)
        sha = file_sha256(cell.map_dir / CHUNKS_JSON)
    elif cell.method.kind == "stdloc":
        seconds = _build_seconds(cell.map_dir)
        sha = file_sha256(cell.map_dir / MAP_JSON)
    else:
        record = json.loads((cell.map_dir / BASELINE_JSON).read_text(encoding="utf-8"))
        seconds = record["stats"]["seconds"]
        sha = file_sha256(cell.map_dir / BASELINE_JSON)
    return {"mapping_s": float(seconds), "map_mb": _folder_mb(cell.map_dir), "map_sha256": sha}


def _build_seconds(map_dir: Path) -> float:
    """A map's whole build wall time (map.json ``build.total_seconds``; older maps: the
    stages')."""
    meta = json.loads((map_dir / MAP_JSON).read_text(encoding="utf-8"))
    st = meta["stages"]
    return float((meta.get("build") or {}).get("total_seconds") or (
        st["gaussians"]["metrics"]["total_seconds"] + st["landmarks"]["metrics"]["seconds"]
        + st.get("detector", {}).get("metrics", {}).get("seconds", 0.0)))


def _radius_of(cell: _Cell, scene: Scene) -> float:
    """The scene radius a cell's map implies (Gaussian centres or triangulated points)."""
    if cell.method.kind == "stdloc" and is_chunked_map(cell.map_dir):
        return float(read_chunk_plan(cell.map_dir).scene_radius or math.nan)
    if cell.method.kind == "stdloc":
        from stdloc.gaussians import load_ply

        return scene_radius(load_ply(cell.map_dir / "gaussians.ply").means.detach().cpu().numpy())
    import pycolmap

    rec = pycolmap.Reconstruction(str(cell.map_dir / "sparse"))
    return scene_radius(np.array([p.xyz for p in rec.points3D.values()]).reshape(-1, 3))


def _scene_radii(cells: list[_Cell], scenes: dict[str, Scene]) -> dict[str, float]:
    radii: dict[str, float] = {}
    order = sorted(cells, key=lambda c: (c.method.kind != "stdloc", bool(c.method.map)))
    for cell in order:
        name = cell.scene.name
        if name not in radii:
            radii[name] = (cell.scene.scene_radius if cell.scene.scene_radius is not None
                           else _radius_of(cell, scenes[name]))
    return radii


# -- running ----------------------------------------------------------------------------------


def _cell_key(cell: _Cell, mapping: dict[str, Any], threads: int, radius: float,
              queries: list[Frame]) -> dict[str, Any]:
    return jsonable({"scene": dataclasses.asdict(cell.scene) | {
        "path": str(cell.scene.path), "masks_dir": str(cell.scene.masks_dir),
        "undistort_dir": str(cell.scene.undistort_dir), "map_dir": str(cell.scene.map_dir)},
        "method": dataclasses.asdict(cell.method), "map_sha256": mapping["map_sha256"],
        "threads": threads, "scene_radius": radius, "queries": [f.name for f in queries]})


def _journal(cell_dir: Path, key: dict[str, Any], restart: bool) -> Journal:
    path = cell_dir / "queries.jsonl"
    if restart:
        path.unlink(missing_ok=True)
    try:
        return Journal(path, key)
    except ValueError as err:
        logger.info("%s; starting the cell over", err)
        path.unlink()
        return Journal(path, key)


def _run_cell(cell: _Cell, scene: Scene, raw_scene: Scene, radius: float, output: Path,
              threads: int, engine: RayEngine | None,
              options: BenchOptions) -> dict[str, Any]:
    """Evaluate one cell (or reuse it); returns ``{"row", "errors"}``. ``raw_scene``: the
    scene without CLAHE (a stdloc map applies its recorded CLAHE to queries itself)."""
    cell_dir = output / "cells" / cell.scene.name / cell.method.name
    queries = _queries(raw_scene if cell.method.kind == "stdloc" else scene, cell.scene)
    mapping = _mapping_record(cell)
    key = _cell_key(cell, mapping, threads, radius, queries)
    dense = cell.method.kind == "stdloc" and bool(cell.method.localizer.get("dense", True)
                                                  or cell.method.localizer.get("photos", True))
    done_path = cell_dir / CELL_JSON
    if options.restart:
        done_path.unlink(missing_ok=True)
    if done_path.is_file():
        done = json.loads(done_path.read_text(encoding="utf-8"))
        if done.get("key") == key:
            logger.info("%s: reused (%s)", cell.name, done_path)
            journal = _journal(cell_dir, key, False).rows
            return {"row": done["row"], "errors": done["errors"],
                    "rows": [journal[f.name] for f in queries if f.name in journal],
                    "mapping": mapping, "dense": dense}
    logger.info("%s: localizing %d queries", cell.name, len(queries))
    train = scene.split("train")
    make = functools.partial(_open_localizer, cell, train)
    if engine is None:
        with torch_threads(threads):
            localizer = make()

            def rows_fn(todo: list[Frame]) -> Iterable[dict[str, Any]]:
                with torch_threads(threads):
                    for f in todo:
                        yield localize_row(localizer, f)
    else:
        def rows_fn(todo: list[Frame]) -> Iterable[dict[str, Any]]:
            gpus = cell.scene.gpus if cell.method.kind == "stdloc" else 0.0
            return engine.query_rows(make, todo, num_gpus=gpus)

    rows, summary = evaluate_rows(queries, rows_fn, radius, dense,
                                  journal=_journal(cell_dir, key, options.restart),
                                  progress=options.progress)
    summary["method"] = cell.method.name
    write_evaluation(cell_dir, rows, summary)
    row = cell_row(cell.scene.name, cell.method, summary, rows, mapping)
    errors = stage_errors(rows, "dense" if row["stage"] == "photo" else row["stage"])  # final
    write_json(done_path, {"key": key, "row": row, "errors": errors})
    return {"row": row, "errors": errors, "rows": rows, "mapping": mapping, "dense": dense}


def _prepare_scenes(recipe: Recipe, folds: dict[str, FoldOf], output: Path, progress: bool
                    ) -> tuple[dict[str, Scene], dict[str, Scene]]:
    """Every scene of the (fold-expanded) recipe, read once per dataset, and its raw
    version (no CLAHE) where it differs; a fold is its parent scene dealt into folds."""
    read: dict[tuple[str, bool], Scene] = {}

    def scene_of(spec: SceneSpec, raw: bool) -> Scene:
        parent, k, k_folds = folds.get(spec.name, (spec.name, 0, 1))
        if (parent, raw) not in read:
            base = dataclasses.replace(spec, name=parent)
            read[parent, raw] = (_prepare_scene(base, output, False, clahe=False) if raw
                                 else _prepare_scene(base, output, progress))
        scene = read[parent, raw]
        return scene if k_folds == 1 else fold_scene(scene, k_folds, k)

    scenes = {s.name: scene_of(s, False) for s in recipe.scenes}
    raw = {s.name: scene_of(s, True) if s.clahe else scenes[s.name] for s in recipe.scenes}
    return scenes, raw


def run_bench(recipe: Recipe, options: BenchOptions = BenchOptions()) -> dict[str, Any]:
    """Run ``recipe`` (module docstring); returns the ``summary.json`` dict.

    ``summary.json``: ``recipe``, ``threads``, ``engine`` (``serial`` or ``ray``), ``rows``
    (one per (scene, method): ``scene``, ``method``, ``kind``, ``stage``, ``num_queries``,
    ``median_translation_error``, ``median_rotation_error_deg``, ``recall``,
    ``recall_relative``, ``success_rate``, ``ms_per_query``, ``median_inliers``,
    ``scene_radius``, ``mapping_s``, ``map_mb``; ``folds`` for a cross-validated scene),
    ``ratios`` (against the recipe's ``baseline``, with their ``paired`` statistics),
    ``errors`` (per cell, per query, for the recall curves) and ``folds`` (each fold
    scene's parent, fold and number of folds).
    """
    output = Path(options.output)
    output.mkdir(parents=True, exist_ok=True)
    threads = recipe.threads or default_threads()
    if options.ray is not None:
        options = dataclasses.replace(options, ray=dataclasses.replace(options.ray,
                                                                       threads=threads))
    asked = recipe
    recipe, folds = expand_folds(recipe, options.folds)
    cells = _cells(recipe, output)
    scenes, raw_scenes = _prepare_scenes(recipe, folds, output, options.progress)
    for spec in recipe.scenes:
        if spec.map_dir is not None:
            _check_prebuilt(spec, scenes[spec.name])
    jobs, gpus = _jobs(cells, scenes, options.progress)
    engine = RayEngine(options.ray) if options.ray is not None else None
    try:
        if engine is None:
            with torch_threads(threads):
                for job in jobs:
                    job()
        else:
            engine.run_jobs(jobs, gpus)
        radii = _scene_radii(cells, scenes)
        for name, (parent, _, _) in folds.items():  # one radius for all folds
            radii[name] = radii[fold_name(parent, 0)]
        results = [_run_cell(c, scenes[c.scene.name], raw_scenes[c.scene.name],
                             radii[c.scene.name], output, threads, engine, options)
                   for c in cells]
        results = merge_folds(cells, results, folds, radii, output)
    finally:
        if engine is not None:
            engine.shutdown()
    rows = [r["row"] for r in results]
    summary = {"recipe": asked.to_dict(), "threads": threads,
               "folds": {name: list(of) for name, of in folds.items()},
               "engine": "serial" if engine is None else "ray",
               "finished_at": datetime.now(timezone.utc).isoformat(timespec="seconds"),
               "rows": rows, "ratios": ratios(results, recipe.baseline),
               "errors": {f"{r['row']['scene']}/{r['row']['method']}": r["errors"]
                          for r in results}}
    write_json(output / "summary.json", summary)
    atomic_write_text(output / "summary.md", summary_markdown(summary))
    write_recall_plot(summary, output / "recall.png")
    logger.info("bench %s: %d cells -> %s", recipe.name, len(rows), output)
    return summary
