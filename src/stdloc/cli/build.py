"""The ``stdloc synth``, ``stdloc map`` and ``stdloc demo`` commands: build scenes and maps."""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from stdloc.cli.common import (
    add_dataset_args,
    add_device_arg,
    add_synthetic_args,
    device_from_args,
    parse_floats,
    scene_from_args,
    synthetic_config,
)

__all__ = ["register"]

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
    p.set_defaults(func=_run_synth)


def _run_synth(args: argparse.Namespace) -> int:
    from stdloc.data.synthetic import generate, load_synthetic

    config = synthetic_config(args, query_lighting_change=args.lighting_change)
    root = generate(args.out_dir, config)
    scene = load_synthetic(root)
    print(f"synthetic room in {root}: {len(scene.split('train'))} mapping views, "
          f"{len(scene.split('test'))} queries at {config.width}x{config.height}, "
          f"{len(scene.points)} points")
    return 0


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
    add_device_arg(p)
    add_dataset_args(p)
    p.set_defaults(func=_run_map)


def _run_map(args: argparse.Namespace) -> int:
    from stdloc.mapping.pipeline import STAGES, build_map, get_map_preset

    overrides: dict = {} if args.longest_edge is None else {"longest_edge": args.longest_edge}
    if args.init is not None:
        overrides["init"] = args.init
    if args.background is not None:
        overrides["background"] = parse_floats(args.background, 3, "--background")
    config = get_map_preset(args.preset, **overrides)
    stages = STAGES if args.stage == "all" else STAGES[:STAGES.index(args.stage) + 1]
    build_map(scene_from_args(args), args.map_dir, config, stages=stages,
              progress=not args.no_progress, force=args.force, device=device_from_args(args))
    print(f"map written to {args.map_dir} (stages: {', '.join(stages)})")
    return 0


def _add_demo(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("demo", help="build the embedded synthetic scene and run the pipeline")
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
