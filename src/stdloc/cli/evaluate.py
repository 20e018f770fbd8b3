"""The ``stdloc evaluate`` and ``stdloc bench`` commands: localize queries with GT, score them."""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path

from stdloc.cli.common import (
    add_dataset_args,
    add_device_arg,
    add_localizer_args,
    add_ray_args,
    device_from_args,
    localizer_config,
    ray_options,
    scene_from_args,
)

__all__ = ["register"]

log = logging.getLogger("stdloc")


def _add_evaluate(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("evaluate", help="localize the held-out queries of a dataset with GT")
    p.add_argument("map_dir", type=Path,
                   help="the stdloc map; with --method sift-pnp, the folder for the "
                        "baseline's SIFT database and triangulated model (built if absent)")
    p.add_argument("data_dir", type=Path)
    p.add_argument("--output", type=Path, required=True, help="folder for CSV/JSON results")
    p.add_argument("--split", default="test", help="which split holds the queries")
    p.add_argument("--method", choices=["stdloc", "sift-pnp"], default="stdloc",
                   help="stdloc (default) or the classic SIFT + PnP baseline "
                        "(stdloc.baselines.sift_pnp) on the same queries")
    p.add_argument("--scene-radius", type=float, default=None,
                   help="scene radius for the relative recalls (default: from the map's "
                        "Gaussians, the central 90 %% of their centres)")
    p.add_argument("--report", action="store_true",
                   help="also write OUTPUT/report/report.html: tables, error distributions, "
                        "cameras from above and (stdloc) one query's keypoints, matches, "
                        "feature maps and overlay")
    p.add_argument("--no-progress", action="store_true", help="hide progress bars")
    p.add_argument("--restart", action="store_true",
                   help="discard OUTPUT/queries.jsonl from an earlier run (default: resume "
                        "it and localize only the queries it misses)")
    add_ray_args(p)
    add_localizer_args(p)
    add_device_arg(p)
    add_dataset_args(p)
    p.set_defaults(func=_run_evaluate)


def _journal(args: argparse.Namespace, config):
    """The resumable row journal of an evaluation (``OUTPUT/queries.jsonl``)."""
    import dataclasses

    from stdloc.evaluate import Journal
    from stdloc.hashing import file_sha256

    path = args.output / "queries.jsonl"
    if args.restart and path.exists():
        path.unlink()
    map_json = args.map_dir / "map.json"
    key = {"method": args.method, "data_dir": str(args.data_dir.resolve()),
           "split": args.split, "scene_radius": args.scene_radius,
           "map": file_sha256(map_json) if map_json.is_file() else str(args.map_dir.resolve()),
           "config": dataclasses.asdict(config) if config else None}
    return Journal(path, key)


def _evaluate_on_ray(args: argparse.Namespace, ray, make_localizer, frames, radius: float,
                     dense: bool, config):
    """Rows and summary of ``frames`` localized on a Ray actor pool (same journal)."""
    from stdloc.evaluate import evaluate_rows
    from stdloc.ray_engine import RayEngine

    with RayEngine(ray) as engine:
        return evaluate_rows(frames, lambda todo: engine.query_rows(make_localizer, todo),
                             radius, dense, journal=_journal(args, config),
                             progress=not args.no_progress)


def _write_report(args: argparse.Namespace, rows, summary, mapping_frames, frames,
                  localizer) -> None:
    """``OUTPUT/report/``: the evaluation's report (:mod:`stdloc.report.evaluation`)."""
    from stdloc.report.evaluation import write_evaluation_report

    what = (f"{localizer.num_gaussians} Feature Gaussians, {localizer.num_landmarks} "
            "landmarks" if localizer is not None else "the SIFT + PnP baseline")
    intro = (f"{summary['num_queries']} queries of {args.data_dir} (split {args.split!r}) "
             f"localized by {args.method} with the map {args.map_dir} ({what}); "
             f"{len(mapping_frames)} mapping images.")
    write_evaluation_report(args.output / "report", rows, summary, mapping_frames, frames,
                            localizer, title=f"stdloc evaluate: {args.data_dir.name}",
                            intro=intro)


def _run_evaluate(args: argparse.Namespace) -> int:
    import functools

    from stdloc.evaluate import evaluate_queries, refines, scene_radius, write_evaluation
    from stdloc.localize import open_localizer

    if args.clahe and args.method == "stdloc":
        raise ValueError("--clahe: a map records its preprocessing (map.json 'scene.preprocess')"
                         " and applies it to every query itself; evaluate without --clahe")
    scene = scene_from_args(args)
    frames = scene.split(args.split)
    if not frames:
        raise ValueError(f"{args.data_dir}: no frames in split {args.split!r}")
    ray = ray_options(args)
    if args.method == "sift-pnp":
        from stdloc.baselines import SiftPnPLocalizer, evaluate_sift_pnp

        baseline = SiftPnPLocalizer.open(scene.split("train"), args.map_dir,
                                         progress=not args.no_progress)
        if ray is None:
            rows, summary = evaluate_sift_pnp(baseline, frames, progress=not args.no_progress,
                                              journal=_journal(args, baseline.config))
        else:
            rows, summary = _evaluate_on_ray(
                args, ray, functools.partial(SiftPnPLocalizer.load, scene.split("train"),
                                             args.map_dir, baseline.config),
                frames, scene_radius(baseline.triangulation.points.xyz), False,
                baseline.config)
    else:
        config = localizer_config(args)
        device = device_from_args(args)
        localizer = open_localizer(args.map_dir, config, device=device)
        if ray is None:
            rows, summary = evaluate_queries(localizer, frames, progress=not args.no_progress,
                                             radius=args.scene_radius,
                                             journal=_journal(args, config))
        else:
            radius = args.scene_radius or localizer.scene_radius
            rows, summary = _evaluate_on_ray(
                args, ray, functools.partial(open_localizer, args.map_dir, config,
                                             device=device),
                frames, radius, refines(localizer), config)
    summary["method"] = args.method
    write_evaluation(args.output, rows, summary)
    if args.report:
        _write_report(args, rows, summary, scene.split("train"), frames,
                      localizer if args.method == "stdloc" else None)
    print(json.dumps(summary, indent=2))
    return 0


def _add_bench(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bench", help="a table over many scenes and methods from a recipe "
                                     "(TOML; see recipes/)")
    p.add_argument("recipe", type=Path, help="the recipe file")
    p.add_argument("--output", type=Path, default=Path("bench"),
                   help="output folder (default ./bench); finished cells are reused")
    p.add_argument("--restart", action="store_true",
                   help="evaluate every cell again (maps and baselines are still reused)")
    p.add_argument("--folds", type=int, default=None, metavar="K",
                   help="cross-validate every scene: K maps, each without 1/K of the photos, "
                        "those its queries (default: each scene's own 'folds'; 1: none)")
    p.add_argument("--no-progress", action="store_true", help="hide progress bars")
    add_ray_args(p)
    p.set_defaults(func=_run_bench)


def _run_bench(args: argparse.Namespace) -> int:
    from stdloc.bench import BenchOptions, load_recipe, run_bench

    recipe = load_recipe(args.recipe)
    summary = run_bench(recipe, BenchOptions(output=args.output, ray=ray_options(args),
                                             progress=not args.no_progress,
                                             restart=args.restart, folds=args.folds))
    print((args.output / "summary.md").read_text(encoding="utf-8"))
    print(f"summary: {args.output / 'summary.json'} ({len(summary['rows'])} rows)")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    """Add this module's commands to the ``stdloc`` parser."""
    _add_evaluate(sub)
    _add_bench(sub)
