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


def _add_map(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("map", help="build a map from posed images (resumable per stage)")
    p.add_argument("data_dir", type=Path, help="a COLMAP dataset or a stdloc synthetic room")
    p.add_argument("map_dir", type=Path)
    p.add_argument("--stage", choices=["gaussians", "all"], default="all",
                   help="which mapping stages to run (default: all that exist)")
    p.add_argument("--preset", default="cpu-quick",
                   help="named training settings (cpu-quick, paper)")
    p.add_argument("--longest-edge", type=int, default=None,
                   help="working resolution: longest image side in pixels (K rescaled)")
    p.add_argument("--no-progress", action="store_true", help="hide progress bars")
    p.set_defaults(func=_run_map)


def _run_map(args: argparse.Namespace) -> int:
    from stdloc.mapping.train import train_gaussians_from_dir

    train_gaussians_from_dir(args.data_dir, args.map_dir, args.preset,
                             longest_edge=args.longest_edge, progress=not args.no_progress)
    print(f"map written to {args.map_dir}")
    return 0


def _add_demo(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("demo", help="build the embedded synthetic scene and run the pipeline")
    p.add_argument("--output", type=Path, default=Path("stdloc_demo"),
                   help="output folder (default: ./stdloc_demo)")
    p.add_argument("--force", action="store_true", help="rebuild everything")
    p.add_argument("--backend", default="auto", help="render backend (auto, cpu, torch, gsplat)")
    p.set_defaults(func=_run_demo)


def _run_demo(args: argparse.Namespace) -> int:
    from stdloc.demo import DemoConfig, run_demo

    summary = run_demo(DemoConfig(output=args.output, force=args.force, backend=args.backend))
    print(json.dumps(summary, indent=2))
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
    _add_demo(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``stdloc`` command."""
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
                        datefmt="%H:%M:%S")
    try:
        return int(args.func(args))
    except (FileNotFoundError, FileExistsError, ValueError) as exc:
        log.error("%s", exc)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
