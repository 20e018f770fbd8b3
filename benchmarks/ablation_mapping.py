"""Which mapping factor limits the accuracy on a scene: one map per variant, same queries.

Each ``--variant NAME:key=value,key=value`` overrides fields of the ``--preset`` (default
``cpu-quick``) Gaussian config (``longest_edge``, ``steps``, ``extractor``,
``densify_until``, ``sh_degree``, ...;
see :class:`stdloc.mapping.config.GaussianTrainConfig`), the map's photos stage with
``photos.KEY=`` (:class:`stdloc.mapping.photos.PhotoStageConfig`, e.g. ``photos.track_photos=0``)
and optionally the localizer with ``dense.iterations=``, ``loc.max_fine_factor=``, the photo
refinement with ``photo.KEY=`` (:class:`stdloc.localize.photos.PhotoConfig`, e.g.
``photo.use_tracks=false``) or ``photo.off=true`` (the paper's pipeline). Prints a table
(dense and sparse medians, relative recall at (2 %, 2 deg), the dense stage's error when
started at the ground-truth pose (what the map allows), query PSNR, feature cosine, mapping
minutes, ms/query) and writes JSON. Maps are kept under ``--work`` and reused; variants that
change only ``dense.*`` / ``loc.*`` / ``photo.*`` share their map.

    python benchmarks/ablation_mapping.py --data ../shared/realdata/temple-ring \
        --variant base: --variant res160:longest_edge=160 --json outputs/ablation_temple.json
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from stdloc.data.formats import load_dataset
from stdloc.evaluate import evaluate_queries, write_json
from stdloc.geometry import pose_errors
from stdloc.localize import DenseConfig, Localizer, LocalizerConfig
from stdloc.localize.dense import refine_dense
from stdloc.localize.photos import PhotoConfig
from stdloc.mapping.pipeline import build_map, get_map_preset


def _value(text: str) -> Any:
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def parse_variant(spec: str) -> tuple[str, dict[str, dict[str, Any]]]:
    """``NAME:k=v,...`` -> (name, overrides by target: ``gauss``, ``photos`` (the map's photos
    stage), ``dense``, ``loc``, ``photo`` (the photo refinement))."""
    name, _, rest = spec.partition(":")
    out: dict[str, dict[str, Any]] = {k: {} for k in ("gauss", "photos", "dense", "loc",
                                                      "photo")}
    for item in filter(None, rest.split(",")):
        key, _, val = item.partition("=")
        prefix, dot, field = key.partition(".")
        target = prefix if dot and prefix in out and prefix != "gauss" else "gauss"
        out[target][field if target != "gauss" else key] = _value(val)
    return name, out


def map_floor(localizer: Localizer, queries: list) -> dict[str, float]:
    """Median error of the dense stage started at the ground-truth pose: what the map itself
    allows (its rendered features and depth), whatever the sparse stage does."""
    dcfg = localizer.config.dense or DenseConfig()
    errors = []
    for f in queries:
        fine = localizer.dense_camera(f.camera)
        desc, _, cam = localizer.query_features(f.image_path, f.camera,
                                                max(fine.width, fine.height))
        res = refine_dense(localizer.gaussians, desc, cam, f.camera.w2c, dcfg)
        errors.append(pose_errors(res.w2c, f.camera.w2c))
    rot, trans = np.median(np.asarray(errors), axis=0)
    return {"median_translation_error": float(trans), "median_rotation_error_deg": float(rot)}


def _map_name(preset: str, longest_edge: int, gauss: dict[str, Any]) -> str:
    """Folder name of the map a variant's mapping settings give."""
    items = {"longest_edge": longest_edge, **gauss}
    return preset + "".join(f"_{k}={v}" for k, v in sorted(items.items()))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", type=Path, required=True)
    p.add_argument("--format", default="auto")
    p.add_argument("--work", type=Path, default=Path("outputs/ablation_mapping"))
    p.add_argument("--longest-edge", type=int, default=320, help="default working side")
    p.add_argument("--variant", action="append", required=True)
    p.add_argument("--preset", default="cpu-quick", help="the mapping preset variants override")
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    scene = load_dataset(args.data, args.format)
    queries = scene.split("test")
    records = []
    for spec in args.variant:
        name, over = parse_variant(spec)
        gauss, dense, loc, photo = over["gauss"], over["dense"], over["loc"], over["photo"]
        config = get_map_preset(args.preset, **{"longest_edge": args.longest_edge, **gauss})
        config = dataclasses.replace(config, photos=dataclasses.replace(config.photos,
                                                                        **over["photos"]))
        # variants that differ only in localizer settings share one map
        map_dir = args.work / args.data.name / _map_name(
            args.preset, args.longest_edge, {**gauss, **{f"photos.{k}": v
                                                         for k, v in over["photos"].items()}})
        t0 = time.perf_counter()
        build_map(scene, map_dir, config, progress=False)
        meta = json.loads((map_dir / "map.json").read_text())
        metrics = meta["stages"]["gaussians"]["metrics"]
        photos = None if photo.pop("off", False) else PhotoConfig.from_dict(photo)
        lcfg = LocalizerConfig(dense=dataclasses.replace(DenseConfig(), **dense), photos=photos,
                               **loc)
        localizer = Localizer.from_map(map_dir, lcfg)
        rows, summary = evaluate_queries(localizer, queries, progress=False)
        floor = map_floor(localizer, queries)
        records.append({"variant": name, "preset": args.preset,
                        "overrides": over,
                        "map_seconds_this_run": time.perf_counter() - t0,
                        "train_seconds": metrics["train_seconds"],
                        "query_psnr": metrics["query_psnr"],
                        "query_feature_cosine": metrics["query_feature_cosine"],
                        "num_gaussians": metrics["num_gaussians"], "summary": summary,
                        "dense_from_ground_truth": floor})
        d, s = summary["dense"], summary["sparse"]
        print(f"{name:14s} dense {100 * d['median_translation_error']:.2f} cm / "
              f"{d['median_rotation_error_deg']:.2f} deg, 2%/2deg "
              f"{100 * d.get('recall_relative', {}).get('2pct_2deg', float('nan')):.0f} %, "
              f"refined {100 * d['success_rate']:.0f} % | sparse "
              f"{100 * s['median_translation_error']:.2f} cm | from GT "
              f"{100 * floor['median_translation_error']:.2f} cm / "
              f"{floor['median_rotation_error_deg']:.2f} deg | PSNR {metrics['query_psnr']:.2f} "
              f"cos {metrics['query_feature_cosine']:.3f} | train "
              f"{metrics['train_seconds'] / 60:.1f} min | {summary['timing_ms']['total']:.0f} "
              "ms/query", flush=True)
    if args.json is not None:
        write_json(args.json, records)
    return 0


if __name__ == "__main__":
    sys.exit(main())
