"""Format parity: the same synthetic room read as COLMAP and as Blender/nerfstudio gives one map.

What it shows (issue 6's acceptance check for the Blender/nerfstudio reader): a synthetic room
is exported with :func:`stdloc.data.export.export_blender` and read back with
``load_dataset(..., "blender")``; each variant is mapped with the same preset
(:func:`stdloc.mapping.pipeline.build_map`) and its own test queries are localized
(:func:`stdloc.evaluate.evaluate_queries`) with the same :class:`stdloc.localize.Localizer`
settings. Variants:

* ``colmap``: the room's own COLMAP model (``load_dataset(room, "colmap")``), the reference.
* ``nerfstudio``: ``transforms.json`` + ``points3D.ply`` (``with_points=True``): same images,
  poses (through the OpenGL axes) and initial points, so the map should match ``colmap`` up
  to floating-point noise in the poses (~1e-15).
* ``blender``: ``transforms_{train,test}.json`` without points: the Gaussians start from
  :func:`stdloc.data.blender.random_frustum_points` instead of the SfM points.

Alpha: the exporter's default ``alpha`` (:func:`stdloc.data.export.default_alpha`) is a
``(7u + 13v) mod 256`` test pattern, so compositing on white would fade the images and make
the comparison unfair. ``--alpha opaque`` (the default here) writes RGBA images with alpha 255
everywhere: the reader's compositing path runs and gives pixel-identical images (checked and
recorded as ``parity.max_pixel_diff``). ``--alpha none`` writes RGB, ``--alpha pattern`` the
test pattern (not a parity test).

Usage::

    OMP_NUM_THREADS=1 python benchmarks/format_parity.py OUT [--data ROOM] \\
        [--colmap-map MAP] [--variants colmap,nerfstudio,blender] [--json PATH]

``--data`` reuses a synthetic room (else one is generated into ``OUT/room`` from the size
options); ``--colmap-map`` reuses a complete map built from that room's COLMAP model instead
of building ``OUT/colmap_map``. Writes ``OUT/<variant>`` (exports), ``OUT/<variant>_map``,
``OUT/<variant>_eval`` (``summary.json``, ``queries.csv``) and ``OUT/format_parity.json``
(or ``--json``), and prints a comparison table. Maps are resumable per stage, so a rerun
only evaluates. ``--gaussian-steps`` / ``--detector-steps`` shrink the training for smoke
tests.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import platform
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from stdloc.atomic import atomic_write_json
from stdloc.cli.common import add_synthetic_args, synthetic_config
from stdloc.data.export import default_alpha, export_blender
from stdloc.data.formats import load_dataset
from stdloc.data.frames import Scene
from stdloc.data.synthetic import generate, load_synthetic
from stdloc.evaluate import RECALL_THRESHOLDS, evaluate_queries, write_evaluation
from stdloc.imageio import read_rgb
from stdloc.localize import DenseConfig, Localizer, LocalizerConfig
from stdloc.mapping.pipeline import MapConfig, build_map, get_map_preset

__all__ = ["ALPHAS", "VARIANTS", "check_parity", "export_variant", "main"]

logger = logging.getLogger("format_parity")

#: Variant name -> (export layout, with_points); ``colmap`` reads the room itself.
VARIANTS: dict[str, tuple[str, bool] | None] = {
    "colmap": None,
    "nerfstudio": ("nerfstudio", True),
    "blender": ("blender", False),
}


def _opaque(width: int, height: int) -> np.ndarray:
    return np.full((height, width), 255, dtype=np.uint8)


#: ``--alpha`` choices -> the exporter's ``alpha`` argument.
ALPHAS = {"opaque": _opaque, "none": None, "pattern": default_alpha}


def export_variant(room: Scene, variant: str, out: Path, alpha: str) -> Scene:
    """Export ``room`` for ``variant`` into ``out / variant`` and read it back (or the model)."""
    spec = VARIANTS[variant]
    if spec is None:
        return load_dataset(room.root, "colmap")
    layout, with_points = spec
    export_blender(room, out / variant, layout=layout, alpha=ALPHAS[alpha],
                   with_points=with_points)
    return load_dataset(out / variant, "blender")


def check_parity(ref: Scene, scene: Scene) -> dict[str, Any]:
    """Largest differences between two readings of one room (frames in the same order)."""
    pairs = list(zip(ref.split("train") + ref.split("test"),
                     scene.split("train") + scene.split("test"), strict=True))
    same_split = all(a.split == b.split for a, b in pairs)
    pix = max(int(np.abs(read_rgb(a.image_path).astype(np.int64)
                         - read_rgb(b.image_path)).max()) for a, b in pairs)
    pose = max(float(np.abs(a.camera.w2c - b.camera.w2c).max()) for a, b in pairs)
    k = max(float(np.abs(a.camera.K - b.camera.K).max()) for a, b in pairs)
    out: dict[str, Any] = {"frames": len(pairs), "same_splits": same_split,
                           "max_pixel_diff": pix, "max_pose_diff": pose, "max_K_diff": k,
                           "points": scene.info.get("points", "sfm"),
                           "num_points": 0 if scene.points is None else len(scene.points)}
    if (ref.points is not None and scene.points is not None
            and len(ref.points) == len(scene.points)):
        out["max_point_xyz_diff"] = float(np.abs(ref.points.xyz - scene.points.xyz).max())
        out["max_point_rgb_diff"] = float(np.abs(ref.points.rgb - scene.points.rgb).max())
    return out


def _map_config(args: argparse.Namespace) -> MapConfig:
    overrides: dict[str, Any] = {}
    if args.longest_edge is not None:
        overrides["longest_edge"] = args.longest_edge
    if args.gaussian_steps is not None:
        overrides["steps"] = args.gaussian_steps
    config = get_map_preset(args.preset, **overrides)
    if args.detector_steps is not None:
        config = dataclasses.replace(
            config, detector=dataclasses.replace(config.detector, steps=args.detector_steps))
    return config


def _stage_metrics(map_dir: Path) -> dict[str, Any]:
    stages = json.loads((map_dir / "map.json").read_text())["stages"]
    gs = stages["gaussians"]["metrics"]
    keep = ("num_gaussians", "train_psnr", "query_psnr", "train_feature_cosine",
            "query_feature_cosine")
    return {**{k: gs.get(k) for k in keep},
            "num_landmarks": stages["landmarks"].get("num_landmarks"),
            "detector_final_loss": stages["detector"]["metrics"].get("final_loss")}


def _strict(x: Any) -> Any:
    """inf/NaN -> None, recursively (strict JSON, as ``summary.json``)."""
    if isinstance(x, float) and not np.isfinite(x):
        return None
    if isinstance(x, dict):
        return {k: _strict(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_strict(v) for v in x]
    return x


def _fmt(x: float | None, scale: float = 1.0, digits: int = 2) -> str:
    return "fail" if x is None or not np.isfinite(x) else f"{x * scale:.{digits}f}"


def format_table(results: dict[str, dict[str, Any]]) -> str:
    """One row per variant and stage: medians (cm, deg) and the recalls in percent."""
    names = list(RECALL_THRESHOLDS)
    head = f"{'variant':<11} {'stage':<6} {'med cm':>8} {'med deg':>8} " + " ".join(
        f"{n:>9}" for n in names)
    lines = [head, "-" * len(head)]
    for variant, res in results.items():
        for stage in ("sparse", "dense"):
            s = res["summary"].get(stage)
            if s is None:
                continue
            lines.append(f"{variant:<11} {stage:<6} "
                         f"{_fmt(s['median_translation_error'], 100):>8} "
                         f"{_fmt(s['median_rotation_error_deg']):>8} "
                         + " ".join(f"{100 * s['recall'][n]:>8.1f}%" for n in names))
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    """Command line entry; see the module docstring."""
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("out", type=Path)
    p.add_argument("--data", type=Path, default=None, help="an existing synthetic room")
    add_synthetic_args(p)
    p.add_argument("--variants", default="colmap,nerfstudio,blender",
                   help=f"comma-separated subset of {', '.join(VARIANTS)}")
    p.add_argument("--colmap-map", type=Path, default=None,
                   help="reuse this complete map of the room's COLMAP model")
    p.add_argument("--alpha", choices=list(ALPHAS), default="opaque",
                   help="alpha channel of the exported images (default: opaque RGBA)")
    p.add_argument("--preset", default="cpu-quick", help="mapping preset")
    p.add_argument("--longest-edge", type=int, default=None)
    p.add_argument("--gaussian-steps", type=int, default=None, help="override (smoke tests)")
    p.add_argument("--detector-steps", type=int, default=None, help="override (smoke tests)")
    p.add_argument("--no-dense", action="store_true", help="sparse stage only")
    p.add_argument("--json", type=Path, default=None,
                   help="results file (default OUT/format_parity.json)")
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s",
                        datefmt="%H:%M:%S")
    variants = [v.strip() for v in args.variants.split(",") if v.strip()]
    unknown = [v for v in variants if v not in VARIANTS]
    if unknown or not variants:
        p.error(f"unknown variants {unknown}; choose from {', '.join(VARIANTS)}")

    args.out.mkdir(parents=True, exist_ok=True)
    data = args.data or generate(args.out / "room", synthetic_config(args))
    room = load_synthetic(data)
    reference = load_dataset(data, "colmap")
    config = _map_config(args)
    loc_config = LocalizerConfig(dense=None if args.no_dense else DenseConfig())
    results: dict[str, dict[str, Any]] = {}
    for variant in variants:
        t0 = time.perf_counter()
        scene = export_variant(room, variant, args.out, args.alpha)
        parity = check_parity(reference, scene)
        logger.info("%s: parity with the COLMAP reading %s", variant, parity)
        if variant == "colmap" and args.colmap_map is not None:
            map_dir, map_seconds = args.colmap_map, None
        else:
            map_dir = args.out / f"{variant}_map"
            t1 = time.perf_counter()
            build_map(scene, map_dir, config, progress=not args.no_progress)
            map_seconds = time.perf_counter() - t1
        t2 = time.perf_counter()
        localizer = Localizer.from_map(map_dir, loc_config)
        rows, summary = evaluate_queries(localizer, scene.split("test"),
                                         progress=not args.no_progress)
        write_evaluation(args.out / f"{variant}_eval", rows, summary)
        results[variant] = {
            "data": str(scene.root), "map": str(map_dir), "parity": parity,
            "map_metrics": _stage_metrics(map_dir), "map_seconds": map_seconds,
            "eval_seconds": time.perf_counter() - t2,
            "total_seconds": time.perf_counter() - t0, "summary": summary}
        logger.info("%s done in %.0f s", variant, results[variant]["total_seconds"])

    table = format_table(results)
    print(table)
    report = {"room": str(data), "alpha": args.alpha, "preset": args.preset,
              "map_config": {"gaussians": config.gaussians.to_dict(),
                             "landmarks": config.landmarks.to_dict(),
                             "detector": config.detector.to_dict()},
              "dense": not args.no_dense, "recall_thresholds": RECALL_THRESHOLDS,
              "machine": {"python": platform.python_version(), "platform": platform.platform()},
              "variants": results, "table": table.split("\n")}
    path = args.json or args.out / "format_parity.json"
    atomic_write_json(path, _strict(report))
    print(f"results: {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
