"""The ``stdloc synth``, ``stdloc map`` and ``stdloc demo`` commands: build scenes and maps."""

from __future__ import annotations

import argparse
import dataclasses
import functools
import logging
import sys
from pathlib import Path
from typing import Any

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

from stdloc.cli.common import (
    add_dataset_args,
    add_device_arg,
    add_ray_args,
    add_synthetic_args,
    device_from_args,
    key_value,
    parse_floats,
    ray_options,
    scene_from_args,
    synthetic_config,
)

__all__ = ["map_settings", "register"]

log = logging.getLogger("stdloc")


def _add_synth(sub: argparse._SubParsersAction) -> None:
    from stdloc.data.synthetic import SyntheticConfig

    d = SyntheticConfig()
    p = sub.add_parser("synth", help="generate the synthetic benchmark room (images, depth, "
                                     "COLMAP model, split lists)")
    p.add_argument("out_dir", type=Path)
    add_synthetic_args(p)
    p.add_argument("--lighting-change", type=float, default=d.query_lighting_change,
                   help="strength of the lighting change applied to query images (0 = none)")
    p.add_argument("--rooms", type=_rooms, default=d.rooms, metavar="RxC",
                   help="a building of R rows x C columns of rooms joined by doors, the "
                        "mapping views and queries split over its rooms and doors (default "
                        "1x1: the single room)")
    p.add_argument("--workers", type=int, default=None, metavar="N",
                   help="processes rendering the views (default: the CPUs this process may "
                        "use); the files are the same whatever the number. An interrupted "
                        "run resumes where it stopped when run again")
    p.set_defaults(func=_run_synth)


def _rooms(text: str) -> tuple[int, int]:
    """``RxC`` (e.g. ``2x3``) as ``(R, C)``."""
    parts = text.lower().split("x")
    if len(parts) != 2 or not all(p.strip().isdigit() and int(p) >= 1 for p in parts):
        raise argparse.ArgumentTypeError(f"expected ROWSxCOLUMNS such as 2x3, got {text!r}")
    return int(parts[0]), int(parts[1])


def _run_synth(args: argparse.Namespace) -> int:
    from stdloc.data.synthetic import generate, load_synthetic
    from stdloc.threads import usable_cpus

    config = synthetic_config(args, query_lighting_change=args.lighting_change,
                              rooms=args.rooms)
    workers = args.workers if args.workers is not None else usable_cpus()
    if workers < 1:
        raise SystemExit(f"stdloc synth: --workers must be >= 1, got {workers}")
    root = generate(args.out_dir, config, workers=workers)
    scene = load_synthetic(root)
    what = ("synthetic room" if config.num_rooms == 1 else
            f"synthetic building of {config.rooms[0]}x{config.rooms[1]} rooms")
    print(f"{what} in {root}: {len(scene.split('train'))} mapping views, "
          f"{len(scene.split('test'))} queries at {config.width}x{config.height}, "
          f"{len(scene.points)} points")
    return 0


def _add_map(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("map", help="build a map from posed images (resumable per stage)")
    p.add_argument("data_dir", type=Path, help="a dataset folder (COLMAP, synthetic room, ...)")
    p.add_argument("map_dir", type=Path)
    p.add_argument("--stage", choices=["gaussians", "landmarks", "detector", "photos", "all"],
                   default="all", help="run the stages up to this one (default: all)")
    p.add_argument("--preset", default=None,
                   help="named mapping settings: cpu-fast (default: 250 steps, as accurate "
                        "as cpu-quick with the photo refinement, docs/tuning.md), cpu-quick "
                        "(1,000 steps, a sharper map for the dense stage, --no-photos), "
                        "cpu-real (cpu-quick densified longer), paper (30k steps, GPU)")
    p.add_argument("--longest-edge", type=int, default=None,
                   help="working resolution: longest image side in pixels (K rescaled)")
    p.add_argument("--init", choices=["auto", "dataset", "triangulate", "random"],
                   default=None,
                   help="initial points: the dataset's, triangulated from the posed images, "
                        "or random (default auto: dataset, else triangulate, else random)")
    p.add_argument("--background", default=None,
                   help="training background r,g,b in [0, 1] (default: the dataset's, e.g. "
                        "white for Blender RGBA; else black)")
    p.add_argument("--config", type=Path, default=None, metavar="FILE.toml",
                   help="mapping settings from a TOML file with the keys of a bench recipe's "
                        "[scenes.map] (preset, longest_edge, init, background, [gaussians], "
                        "[landmarks], [detector], [photos])")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="one mapping setting, repeatable, over --config: a Gaussian-stage "
                        "field (steps=3000, densify_until=2000), a stage's field "
                        "(detector.steps=200, landmarks.num_anchors=4096) or a top-level key "
                        "(longest_edge=320); values are TOML (true, 1e-3, \"alike-n\", "
                        "[0, 0, 0]; bare words are strings)")
    p.add_argument("--chunks", type=_chunks, default=None, metavar="auto|N",
                   help="a chunked map: the scene split by camera positions into N "
                        "overlapping chunks (auto: one per --chunk-views views), each an "
                        "ordinary map, with a routing index; localize, evaluate, serve, bench "
                        "and view treat it as one map")
    p.add_argument("--chunk-views", type=int, default=None, metavar="N",
                   help="views per chunk of --chunks auto (default 250)")
    p.add_argument("--threads", type=int, default=None, metavar="N",
                   help="torch threads of the build, or of each chunk's Ray task (default: "
                        "every core here, 1 per Ray task; the same number gives the same map "
                        "either way)")
    p.add_argument("--no-progress", action="store_true", help="hide progress bars")
    p.add_argument("--force", action="store_true",
                   help="rebuild from scratch: remove the map files in MAP_DIR first (needed "
                        "to reuse the folder of another scene or config)")
    add_device_arg(p)
    add_ray_args(p)
    add_dataset_args(p)
    p.set_defaults(func=_run_map)


def _chunks(text: str) -> str | int:
    """``auto`` or a number of chunks >= 1."""
    if text == "auto":
        return text
    if text.isdigit() and int(text) >= 1:
        return int(text)
    raise argparse.ArgumentTypeError(f"expected auto or a number of chunks >= 1, got {text!r}")


def map_settings(args: argparse.Namespace) -> dict[str, Any]:
    """The mapping-settings table of ``stdloc map``'s flags: ``--preset``, then ``--config``,
    then each ``--set``, then ``--longest-edge`` / ``--init`` / ``--background``.

    Raises:
        ValueError: a ``--set`` without ``=``, an unreadable ``--config``, or a key that no
            stage has (checked by :func:`~stdloc.mapping.pipeline.map_config_from_table`).
    """
    from stdloc.mapping.config import DEFAULT_PRESET, GaussianTrainConfig
    from stdloc.mapping.pipeline import MAP_TABLE_KEYS

    table: dict[str, Any] = {"preset": args.preset or DEFAULT_PRESET}
    if args.config is not None:
        try:
            loaded = tomllib.loads(args.config.read_text())
        except (OSError, tomllib.TOMLDecodeError) as err:
            raise ValueError(f"--config {args.config}: {err}") from None
        table.update({k: dict(v) if isinstance(v, dict) else v for k, v in loaded.items()})
    gaussian_fields = {f.name for f in dataclasses.fields(GaussianTrainConfig)}
    for item in args.set:
        key, field, value = key_value(item, "--set", "steps=3000")
        if field is not None:
            table.setdefault(key, {})[field] = value
        elif key in MAP_TABLE_KEYS:
            table[key] = value
        elif key not in gaussian_fields:
            raise ValueError(f"--set {key}: no such mapping setting; expected a Gaussian-stage "
                             f"field ({', '.join(sorted(gaussian_fields))}), one of "
                             f"{', '.join(MAP_TABLE_KEYS)}, or STAGE.FIELD (e.g. "
                             "detector.steps)")
        else:
            table.setdefault("gaussians", {})[key] = value
    if args.longest_edge is not None:
        table["longest_edge"] = args.longest_edge
    if args.init is not None:
        table["init"] = args.init
    if args.background is not None:
        table["background"] = list(parse_floats(args.background, 3, "--background"))
    if args.chunks is not None or args.chunk_views is not None:
        chunks = table.get("chunks")
        chunks = dict(chunks) if isinstance(chunks, dict) else (
            {} if chunks in (None, "auto", True) else {"num_chunks": chunks})
        if args.chunks is not None:
            chunks["num_chunks"] = None if args.chunks == "auto" else args.chunks
        if args.chunk_views is not None:
            chunks["views_per_chunk"] = args.chunk_views
        table["chunks"] = chunks
    return table


def _run_map(args: argparse.Namespace) -> int:
    from stdloc.mapping.chunks import build_from_settings, chunk_config_from_setting
    from stdloc.mapping.pipeline import STAGES, map_config_from_table

    settings = map_settings(args)
    map_config_from_table(settings)  # every key checked before anything is read
    chunked = chunk_config_from_setting(settings.get("chunks")) is not None
    if args.ray is not None and not chunked:
        raise ValueError("--ray builds the chunks of a chunked map in parallel; add --chunks")
    log.info("mapping settings: %s", settings)
    stages = STAGES if args.stage == "all" else STAGES[:STAGES.index(args.stage) + 1]
    options = ray_options(args, threads=args.threads or 1) if args.ray is not None else None
    build = functools.partial(build_from_settings, scene_from_args(args), args.map_dir,
                              settings, stages=stages, progress=not args.no_progress,
                              force=args.force, device=device_from_args(args))
    if options is None:
        from stdloc.threads import torch_threads

        with torch_threads(args.threads):
            build()
    else:
        from stdloc.ray_engine import RayEngine

        with RayEngine(options) as engine:
            build(engine=engine)
    what = "chunked map" if chunked else "map"
    print(f"{what} written to {args.map_dir} (stages: {', '.join(stages)})")
    return 0


def _add_demo(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "demo", help="build the embedded synthetic scene and run the pipeline",
        description="Generate the embedded synthetic room (60 mapping views, 20 queries at "
                    "160x120), check the renderer, build its map with the cpu-fast preset "
                    "(Gaussians, landmarks, photos), localize every query (sparse stage, photo "
                    "refinement, dense stage where the refinement fails) and write a table, "
                    "summary.json and an HTML report with pictures under --output. Finished "
                    "parts are reused on a rerun (--force rebuilds); about 2 minutes on two "
                    "CPU cores from a fresh clone.")
    p.add_argument("--output", type=Path, default=Path("stdloc_demo"),
                   help="output folder (default: ./stdloc_demo)")
    p.add_argument("--force", action="store_true", help="rebuild everything")
    p.add_argument("--backend", default="auto", help="render backend (auto, cpu, torch, gsplat)")
    add_device_arg(p)
    p.set_defaults(func=_run_demo)


def _run_demo(args: argparse.Namespace) -> int:
    from stdloc.demo import DemoConfig, format_table, run_demo

    summary = run_demo(DemoConfig(output=args.output, force=args.force, backend=args.backend,
                                  device=str(device_from_args(args))))
    print(format_table(summary))
    print(f"summary: {Path(args.output) / 'summary.json'}")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    """Add this module's commands to the ``stdloc`` parser."""
    _add_synth(sub)
    _add_map(sub)
    _add_demo(sub)
