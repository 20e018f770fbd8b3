"""The ``stdloc`` command line: thin wrappers over the library's public functions."""

from __future__ import annotations

import argparse
import json
import logging
import sys
from collections.abc import Sequence
from pathlib import Path

__all__ = ["main"]

log = logging.getLogger("stdloc")


def _add_synth(sub: argparse._SubParsersAction) -> None:
    from stdloc.data.synthetic import SyntheticConfig

    d = SyntheticConfig()
    p = sub.add_parser("synth", help="generate the synthetic benchmark room (images, depth, "
                                     "COLMAP model, split lists)")
    p.add_argument("out_dir", type=Path)
    p.add_argument("--width", type=int, default=d.width)
    p.add_argument("--height", type=int, default=d.height)
    p.add_argument("--num-train", type=int, default=d.num_train)
    p.add_argument("--num-test", type=int, default=d.num_test)
    p.add_argument("--num-points", type=int, default=d.num_points)
    p.add_argument("--seed", type=int, default=d.seed)
    p.add_argument("--lighting-change", type=float, default=d.query_lighting_change,
                   help="strength of the lighting change applied to query images (0 = none)")
    p.set_defaults(func=_run_synth)


def _run_synth(args: argparse.Namespace) -> int:
    from stdloc.data.synthetic import SyntheticConfig, generate, load_synthetic

    config = SyntheticConfig(seed=args.seed, width=args.width, height=args.height,
                             num_train=args.num_train, num_test=args.num_test,
                             num_points=args.num_points,
                             query_lighting_change=args.lighting_change)
    root = generate(args.out_dir, config)
    scene = load_synthetic(root)
    print(f"synthetic room in {root}: {len(scene.split('train'))} mapping views, "
          f"{len(scene.split('test'))} queries at {config.width}x{config.height}, "
          f"{len(scene.points)} points")
    return 0


def _add_device_arg(p: argparse.ArgumentParser) -> None:
    from stdloc.device import DEVICE_HELP

    p.add_argument("--device", default="auto", help=DEVICE_HELP)


def _device(args: argparse.Namespace):
    from stdloc.device import resolve_device

    device = resolve_device(args.device)
    log.info("device: %s", device)
    return device


def _add_dataset_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--format", default="auto",
                   choices=["auto", "colmap", "7scenes", "cambridge", "blender", "synthetic"],
                   help="dataset format (default: detected)")
    p.add_argument("--masks-dir", type=Path, default=None,
                   help="validity masks (white = use the pixel), named like the images")
    p.add_argument("--clahe", action="store_true", help="CLAHE-equalise every image")
    p.add_argument("--undistort-dir", type=Path, default=None,
                   help="undistort distorted cameras into this folder (else: an error)")


def _scene(args: argparse.Namespace):
    from stdloc.data import load_dataset

    return load_dataset(args.data_dir, args.format, masks_dir=args.masks_dir, clahe=args.clahe,
                      undistort_dir=args.undistort_dir)


def _add_map(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("map", help="build a map from posed images (resumable per stage)")
    p.add_argument("data_dir", type=Path, help="a dataset folder (COLMAP, synthetic room, ...)")
    p.add_argument("map_dir", type=Path)
    p.add_argument("--stage", choices=["gaussians", "landmarks", "detector", "all"],
                   default="all", help="run the stages up to this one (default: all)")
    p.add_argument("--preset", default="cpu-quick",
                   help="named mapping settings: cpu-quick (default; the demo room), cpu-real "
                        "(longer densification for real scenes), paper (GPU)")
    p.add_argument("--longest-edge", type=int, default=None,
                   help="working resolution: longest image side in pixels (K rescaled)")
    p.add_argument("--init", choices=["auto", "dataset", "triangulate", "random"],
                   default=None,
                   help="initial points: the dataset's, triangulated from the posed images, "
                        "or random (default auto: dataset, else triangulate, else random)")
    p.add_argument("--background", default=None,
                   help="training background r,g,b in [0, 1] (default: the dataset's, e.g. "
                        "white for Blender RGBA; else black)")
    p.add_argument("--no-progress", action="store_true", help="hide progress bars")
    p.add_argument("--force", action="store_true",
                   help="rebuild from scratch: remove the map files in MAP_DIR first (needed "
                        "to reuse the folder of another scene or config)")
    _add_device_arg(p)
    _add_dataset_args(p)
    p.set_defaults(func=_run_map)


def _parse_floats(text: str, n: int, what: str) -> tuple[float, ...]:
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        values = ()
    if len(values) != n:
        raise ValueError(f"{what}: expected {n} comma-separated numbers, got {text!r}")
    return values


def _run_map(args: argparse.Namespace) -> int:
    from stdloc.mapping.pipeline import STAGES, build_map, get_map_preset

    overrides: dict = {} if args.longest_edge is None else {"longest_edge": args.longest_edge}
    if args.init is not None:
        overrides["init"] = args.init
    if args.background is not None:
        overrides["background"] = _parse_floats(args.background, 3, "--background")
    config = get_map_preset(args.preset, **overrides)
    stages = STAGES if args.stage == "all" else STAGES[:STAGES.index(args.stage) + 1]
    build_map(_scene(args), args.map_dir, config, stages=stages,
              progress=not args.no_progress, force=args.force, device=_device(args))
    print(f"map written to {args.map_dir} (stages: {', '.join(stages)})")
    return 0


def _add_localizer_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--no-dense", action="store_true", help="sparse stage only")
    p.add_argument("--iterations", type=int, default=None,
                   help="dense iterations (default: 4, the indoor preset)")
    p.add_argument("--fine-longest-edge", type=int, default=None,
                   help="dense fine resolution (default 640, capped at the image size)")
    p.add_argument("--sparse-longest-edge", type=int, default=None,
                   help="sparse query resolution (default: the map's training resolution)")


def _localizer_config(args: argparse.Namespace):
    from stdloc.localize import LocalizerConfig

    return LocalizerConfig.from_options({
        "dense": not args.no_dense, "iterations": args.iterations,
        "fine_longest_edge": args.fine_longest_edge,
        "sparse_longest_edge": args.sparse_longest_edge})


def _add_localize(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("localize", help="estimate the 6-DoF pose of query images")
    p.add_argument("map_dir", type=Path)
    p.add_argument("images", type=Path, nargs="+")
    cam = p.add_mutually_exclusive_group(required=True)
    cam.add_argument("--intrinsics", help="fx,fy,cx,cy in pixels of the images as given")
    cam.add_argument("--cameras", type=Path,
                     help="a COLMAP cameras.txt (pinhole models); one camera for all images, "
                          "or pick one with --camera-id")
    p.add_argument("--camera-id", type=int, default=None)
    p.add_argument("--output", type=Path, default=None,
                   help="write the results as JSON here (default: print only)")
    p.add_argument("--poses", type=Path, default=None,
                   help="also write 'name qw qx qy qz tx ty tz' lines (world-to-camera, the "
                        "visloc evaluation format) for the localized images")
    p.add_argument("--prior", default=None,
                   help="tracking mode: a world-to-camera pose prior 'qw,qx,qy,qz,tx,ty,tz' "
                        "(COLMAP convention) for the first image; the dense stage refines it "
                        "and the sparse stage is skipped")
    p.add_argument("--track", action="store_true",
                   help="with --prior: use each image's result as the next image's prior "
                        "(a sequence); a failed frame falls back to the full pipeline")
    _add_localizer_args(p)
    _add_device_arg(p)
    p.set_defaults(func=_run_localize)


def _parse_prior(text: str):
    import numpy as np

    from stdloc.geometry import quat_to_rotmat

    values = _parse_floats(text, 7, "--prior (qw,qx,qy,qz,tx,ty,tz)")
    q = np.asarray(values[:4])
    if not np.linalg.norm(q) > 0:
        raise ValueError(f"--prior: the quaternion {values[:4]} has zero norm")
    w2c = np.eye(4)
    w2c[:3, :3] = quat_to_rotmat(q)
    w2c[:3, 3] = values[4:]
    return w2c


def _run_localize(args: argparse.Namespace) -> int:
    from stdloc.atomic import atomic_write_text
    from stdloc.cameras import Camera, implausible_intrinsics
    from stdloc.data.intrinsics import read_cameras_text
    from stdloc.data.preprocess import image_size
    from stdloc.evaluate import pose_lines
    from stdloc.localize import Localizer

    if args.track and args.prior is None:
        raise ValueError("--track needs --prior (the first image's pose prior)")
    prior = None if args.prior is None else _parse_prior(args.prior)
    localizer = Localizer.from_map(args.map_dir, _localizer_config(args), device=_device(args))
    results = {}
    poses = {}
    for path in args.images:
        width, height = image_size(path)  # as displayed (EXIF orientation applied)
        if args.intrinsics is not None:
            fx, fy, cx, cy = _parse_floats(args.intrinsics, 4, "--intrinsics (fx,fy,cx,cy)")
            camera = Camera.from_params(fx, fy, cx, cy, width, height)
        else:
            camera = read_cameras_text(args.cameras, args.camera_id)
        issues = implausible_intrinsics(camera)
        if "principal_point" in issues:
            raise ValueError(f"{path}: {issues['principal_point']}; check the intrinsics")
        if "focal_ratio" in issues:
            log.warning("%s: %s (fine for an anamorphic lens, else check the intrinsics)",
                        path, issues["focal_ratio"])
        res = localizer.localize(path, camera, prior_w2c=prior)
        if args.track:
            prior = res.w2c  # None after a failure: the next frame runs the full pipeline
        elif prior is not None:
            prior = None  # --prior alone applies to the first image
        result = res.to_dict()
        results[str(path)] = result
        if res.success:
            poses[path.name] = res.w2c
        status = "ok" if result["success"] else f"FAILED ({result['reason']})"
        log.info("%s: %s, %d inliers, %.0f ms", path, status, result["num_inliers"],
                 result["timing_ms"]["total"])
    text = json.dumps(results, indent=2)
    print(text)
    if args.output is not None:
        atomic_write_text(args.output, text)
    if args.poses is not None:
        atomic_write_text(args.poses, pose_lines(poses))
    return 0 if all(r["success"] for r in results.values()) else 1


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
    p.add_argument("--no-progress", action="store_true", help="hide progress bars")
    p.add_argument("--restart", action="store_true",
                   help="discard OUTPUT/queries.jsonl from an earlier run (default: resume "
                        "it and localize only the queries it misses)")
    _add_ray_args(p)
    _add_localizer_args(p)
    _add_device_arg(p)
    _add_dataset_args(p)
    p.set_defaults(func=_run_evaluate)


def _add_ray_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--ray", nargs="?", const="local", default=None, metavar="ADDRESS",
                   help="run on Ray (needs stdloc[ray]): a local instance, or the cluster at "
                        "ADDRESS (auto, ray://host:10001)")
    p.add_argument("--ray-cpus", type=int, default=None,
                   help="CPUs of a local Ray instance (default: all)")
    p.add_argument("--ray-batch", type=int, default=4, help="queries per actor call")


def _ray_options(args: argparse.Namespace, threads: int | None = None):
    from stdloc.parallel import RayOptions, default_threads

    if args.ray is None:
        return None
    return RayOptions(address=None if args.ray == "local" else args.ray,
                      num_cpus=args.ray_cpus, threads=threads or default_threads(),
                      batch_size=args.ray_batch)


def _journal(args: argparse.Namespace, localizer_config):
    """The resumable row journal of an evaluation (``OUTPUT/queries.jsonl``)."""
    import dataclasses

    from stdloc.evaluate import Journal
    from stdloc.mapdir import file_sha256

    path = args.output / "queries.jsonl"
    if args.restart and path.exists():
        path.unlink()
    map_json = args.map_dir / "map.json"
    key = {"method": args.method, "data_dir": str(args.data_dir.resolve()),
           "split": args.split, "scene_radius": args.scene_radius,
           "map": file_sha256(map_json) if map_json.is_file() else str(args.map_dir.resolve()),
           "config": dataclasses.asdict(localizer_config) if localizer_config else None}
    return Journal(path, key)


def _evaluate_on_ray(args: argparse.Namespace, ray, make_localizer, frames, radius: float,
                     dense: bool, config):
    """Rows and summary of ``frames`` localized on a Ray actor pool (same journal)."""
    from stdloc.evaluate import evaluate_rows
    from stdloc.parallel import RayEngine

    with RayEngine(ray) as engine:
        return evaluate_rows(frames, lambda todo: engine.query_rows(make_localizer, todo),
                             radius, dense, journal=_journal(args, config),
                             progress=not args.no_progress)


def _run_evaluate(args: argparse.Namespace) -> int:
    import functools

    from stdloc.evaluate import evaluate_queries, scene_radius, write_evaluation
    from stdloc.localize import Localizer

    if args.clahe and args.method == "stdloc":
        raise ValueError("--clahe: a map records its preprocessing (map.json 'scene.preprocess')"
                         " and applies it to every query itself; evaluate without --clahe")
    scene = _scene(args)
    frames = scene.split(args.split)
    if not frames:
        raise ValueError(f"{args.data_dir}: no frames in split {args.split!r}")
    ray = _ray_options(args)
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
        config = _localizer_config(args)
        device = _device(args)
        localizer = Localizer.from_map(args.map_dir, config, device=device)
        if ray is None:
            rows, summary = evaluate_queries(localizer, frames, progress=not args.no_progress,
                                             radius=args.scene_radius,
                                             journal=_journal(args, config))
        else:
            means = localizer.gaussians.means.detach().cpu().numpy()
            radius = args.scene_radius or scene_radius(means)
            rows, summary = _evaluate_on_ray(
                args, ray, functools.partial(Localizer.from_map, args.map_dir, config,
                                             device=device),
                frames, radius, config.dense is not None, config)
    summary["method"] = args.method
    write_evaluation(args.output, rows, summary)
    print(json.dumps(summary, indent=2))
    return 0


def _add_demo(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("demo", help="build the embedded synthetic scene and run the pipeline")
    p.add_argument("--output", type=Path, default=Path("stdloc_demo"),
                   help="output folder (default: ./stdloc_demo)")
    p.add_argument("--force", action="store_true", help="rebuild everything")
    p.add_argument("--backend", default="auto", help="render backend (auto, cpu, torch, gsplat)")
    _add_device_arg(p)
    p.set_defaults(func=_run_demo)


def _run_demo(args: argparse.Namespace) -> int:
    from stdloc.demo import DemoConfig, format_table, run_demo

    summary = run_demo(DemoConfig(output=args.output, force=args.force, backend=args.backend,
                                  device=str(_device(args))))
    print(format_table(summary))
    print(f"summary: {Path(args.output) / 'summary.json'}")
    return 0


def _add_serve(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("serve", help="serve maps over HTTP (FastAPI; needs stdloc[serve])")
    p.add_argument("maps", nargs="+",
                   help="map folders, each NAME=PATH or PATH (named after the folder)")
    p.add_argument("--host", default="127.0.0.1", help="bind address (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=8000)
    p.add_argument("--api-key-file", type=Path, default=None,
                   help="file holding the API key (else $STDLOC_API_KEY)")
    p.add_argument("--no-auth", action="store_true",
                   help="no API key (allowed only on a loopback address)")
    p.add_argument("--workers", type=int, default=1, help="localization threads (default 1)")
    p.add_argument("--max-queue", type=int, default=8,
                   help="localizations admitted at once; more get 503 (default 8)")
    p.add_argument("--timeout", type=float, default=60.0, help="seconds per request")
    p.add_argument("--max-body-mb", type=float, default=32.0)
    p.add_argument("--max-megapixels", type=float, default=40.0)
    _add_localizer_args(p)
    _add_device_arg(p)
    p.set_defaults(func=_run_serve)


def _run_serve(args: argparse.Namespace) -> int:
    from stdloc.service.serve import load_maps, read_api_key, serve

    maps = load_maps(args.maps, _localizer_config(args), device=_device(args))
    key = read_api_key(args.api_key_file, args.no_auth, args.host)
    serve(maps, host=args.host, port=args.port, api_key=key, workers=args.workers,
          max_queue=args.max_queue, request_timeout_s=args.timeout,
          max_body_bytes=int(args.max_body_mb * 2**20),
          max_pixels=int(args.max_megapixels * 1e6))
    return 0


def _add_bench(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bench", help="a table over many scenes and methods from a recipe "
                                     "(TOML; see recipes/)")
    p.add_argument("recipe", type=Path, help="the recipe file")
    p.add_argument("--output", type=Path, default=Path("bench"),
                   help="output folder (default ./bench); finished cells are reused")
    p.add_argument("--restart", action="store_true",
                   help="evaluate every cell again (maps and baselines are still reused)")
    p.add_argument("--no-progress", action="store_true", help="hide progress bars")
    _add_ray_args(p)
    p.set_defaults(func=_run_bench)


def _run_bench(args: argparse.Namespace) -> int:
    from stdloc.bench import BenchOptions, load_recipe, run_bench

    recipe = load_recipe(args.recipe)
    summary = run_bench(recipe, BenchOptions(output=args.output, ray=_ray_options(args),
                                             progress=not args.no_progress,
                                             restart=args.restart))
    print((args.output / "summary.md").read_text(encoding="utf-8"))
    print(f"summary: {args.output / 'summary.json'} ({len(summary['rows'])} rows)")
    return 0


def _add_view(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("view", help="a 3D web viewer of a map and its evaluation (viser; "
                                    "needs stdloc[viewer])")
    p.add_argument("map_dir", type=Path)
    p.add_argument("--eval", type=Path, default=None, dest="eval_dir",
                   help="an output folder of `stdloc evaluate`: its queries at GT and "
                        "estimated poses, coloured by error")
    p.add_argument("--data", type=Path, default=None,
                   help="the map's dataset (default: the one recorded in map.json)")
    p.add_argument("--host", default="127.0.0.1", help="bind address (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=8080)
    p.add_argument("--max-splats", type=int, default=200_000,
                   help="show at most this many Gaussians, the most opaque (default 200k)")
    p.set_defaults(func=_run_view)


def _run_view(args: argparse.Namespace) -> int:
    from stdloc.viewer import serve

    serve(args.map_dir, args.data, args.eval_dir, host=args.host, port=args.port,
          max_splats=args.max_splats)
    return 0


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of the ``stdloc`` command."""
    from stdloc import __version__

    parser = argparse.ArgumentParser(
        prog="stdloc", description="Visual relocalization with Feature Gaussian Splatting")
    parser.add_argument("--version", action="version", version=f"stdloc {__version__}")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", required=True)
    _add_synth(sub)
    _add_map(sub)
    _add_localize(sub)
    _add_evaluate(sub)
    _add_demo(sub)
    _add_serve(sub)
    _add_bench(sub)
    _add_view(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``stdloc`` command."""
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
                        datefmt="%H:%M:%S")
    try:
        return int(args.func(args))
    except (FileNotFoundError, FileExistsError, ValueError, ImportError, MemoryError) as exc:
        log.error("%s", exc)
        return 2
    except RuntimeError as exc:
        from stdloc.features.weights import WeightsChecksumError

        if not isinstance(exc, WeightsChecksumError):
            raise
        log.error("%s", exc)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
