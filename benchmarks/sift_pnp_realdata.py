"""The SIFT + PnP baseline on the real scenes of ../shared/realdata: accuracy, recall, speed.

For each scene (temple-ring, herz-jesus-p25) the baseline
(:class:`stdloc.baselines.SiftPnPLocalizer`) is built on the train split (SIFT points
triangulated with the given poses) and every test image is localized with its given intrinsics
(:func:`stdloc.baselines.evaluate_sift_pnp`). Prints a table (median translation / rotation
error, recall at (5 cm, 5 deg) and (2 cm, 2 deg), median ms per query, build seconds, 3D
points, median PnP inliers) and writes the full rows and summaries as JSON::

    python benchmarks/sift_pnp_realdata.py --json outputs/sift_pnp_realdata.json

The scenes are read from ``--data`` (default ``$STDLOC_REALDATA_DIR`` or ``../shared/realdata``
beside the checkout), plus any dataset folder given with ``--scene-dir`` (e.g. a generated
synthetic room); a missing scene is reported and skipped.

Is the baseline at its best? ``--variant NAME:key=value,...`` localizes the same queries
again with other settings of :class:`stdloc.baselines.SiftPnPConfig` (``retrieval_top_k``,
``ransac_max_error_px``, ``retrieval_max_features``, ``min_inliers``; the SIFT map is built
once, with the default triangulation), one table row per scene and variant::

    python benchmarks/sift_pnp_realdata.py --variant default: --variant top5:retrieval_top_k=5 \
        --variant top20:retrieval_top_k=20 --variant ransac4:ransac_max_error_px=4

Work folders go under ``--work`` (default: a temporary folder, removed afterwards). About 4
minutes on two CPU cores (herz-jesus-p25's 8k-feature images take most of it).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from stdloc.baselines import SiftPnPConfig, SiftPnPLocalizer, evaluate_sift_pnp
from stdloc.data import load_dataset
from stdloc.evaluate import write_json
from stdloc.paths import realdata_dir

log = logging.getLogger("sift_pnp_realdata")

SCENES = ("temple-ring", "herz-jesus-p25")


def parse_variant(spec: str) -> tuple[str, dict[str, Any]]:
    """``NAME:key=value,...`` -> (name, SiftPnPConfig overrides)."""
    name, _, rest = spec.partition(":")
    overrides = {}
    for item in filter(None, rest.split(",")):
        key, _, value = item.partition("=")
        overrides[key] = json.loads(value)
    return name, overrides


def run_scene(root: Path, work: Path, config: SiftPnPConfig, progress: bool,
              variants: list[tuple[str, dict[str, Any]]]) -> list[dict[str, Any]]:
    """Build on ``train``, evaluate ``test`` with each variant; the records (module
    docstring)."""
    scene = load_dataset(root)
    train, test = scene.split("train"), scene.split("test")
    t0 = time.perf_counter()
    built = SiftPnPLocalizer.build(train, work, config, progress=progress)
    build_s = time.perf_counter() - t0
    records = []
    for name, overrides in variants:
        cfg = dataclasses.replace(config, **overrides)
        localizer = SiftPnPLocalizer(cfg, built.triangulation, built._images)
        rows, summary = evaluate_sift_pnp(localizer, test, progress=progress)
        records.append({"scene": root.name, "variant": name, "config": cfg.to_dict(),
                        "num_train": len(train), "num_test": len(test),
                        "build_seconds": build_s, "triangulation": built.triangulation.stats,
                        "median_inliers": float(np.median([r["sparse_inliers"]
                                                           for r in rows])),
                        "summary": summary, "rows": rows})
    return records


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--data", type=Path, default=None, help="folder holding the scenes")
    p.add_argument("--scenes", nargs="+", default=list(SCENES))
    p.add_argument("--work", type=Path, default=None, help="keep the work folders here")
    p.add_argument("--json", type=Path, default=None)
    p.add_argument("--progress", action="store_true")
    p.add_argument("--scene-dir", type=Path, action="append", default=[],
                   help="another dataset folder to run (repeatable)")
    p.add_argument("--variant", action="append", default=None,
                   help="NAME:key=value,... of SiftPnPConfig (repeatable; default: default:)")
    args = p.parse_args()
    variants = [parse_variant(v) for v in (args.variant or ["default:"])]
    logging.basicConfig(level=logging.INFO, format="%(name)s: %(message)s")
    data = args.data or realdata_dir()
    config = SiftPnPConfig()
    records = []
    with tempfile.TemporaryDirectory(prefix="sift_pnp_") as tmp:
        work = args.work or Path(tmp)
        for root in [data / name for name in args.scenes] + args.scene_dir:
            if not root.is_dir():
                log.warning("skipping %s: %s not found", root.name, root)
                continue
            records += run_scene(root, work / root.name, config, args.progress, variants)

    head = (f"{'scene':<16}{'variant':<10}{'queries':>8}{'med t mm':>10}{'med R deg':>10}"
            f"{'5cm,5deg':>10}{'2cm,2deg':>10}{'ms/query':>10}{'build s':>9}{'points':>8}"
            f"{'inliers':>9}")
    print(head)
    for r in records:
        s = r["summary"]["sparse"]
        print(f"{r['scene']:<16}{r['variant']:<10}{r['num_test']:>8}"
              f"{1e3 * s['median_translation_error']:>10.2f}"
              f"{s['median_rotation_error_deg']:>10.3f}{s['recall']['5cm_5deg']:>10.2f}"
              f"{s['recall']['2cm_2deg']:>10.2f}{r['summary']['timing_ms']['total']:>10.0f}"
              f"{r['build_seconds']:>9.1f}{r['triangulation']['num_points']:>8d}"
              f"{r['median_inliers']:>9.0f}")
    if args.json is not None:
        write_json(args.json, {"config": config.to_dict(), "scenes": records})


if __name__ == "__main__":
    main()
