"""The SIFT + PnP baseline on the real scenes of ../shared/realdata: accuracy, recall, speed.

For each scene (temple-ring, herz-jesus-p25) the baseline
(:class:`stdloc.baselines.SiftPnPLocalizer`) is built on the train split (SIFT points
triangulated with the given poses) and every test image is localized with its given intrinsics
(:func:`stdloc.baselines.evaluate_sift_pnp`). Prints a table (median translation / rotation
error, recall at (5 cm, 5 deg) and (2 cm, 2 deg), median ms per query, build seconds, 3D
points, median PnP inliers) and writes the full rows and summaries as JSON::

    python benchmarks/sift_pnp_realdata.py --json outputs/sift_pnp_realdata.json

The scenes are read from ``--data`` (default ``$STDLOC_REALDATA_DIR`` or ``../shared/realdata``
beside the checkout); a missing scene is reported and skipped. Work folders go under
``--work`` (default: a temporary folder, removed afterwards). About 4 minutes on two CPU cores
(herz-jesus-p25's 8k-feature images take most of it).
"""

from __future__ import annotations

import argparse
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


def run_scene(root: Path, work: Path, config: SiftPnPConfig, progress: bool) -> dict[str, Any]:
    """Build on ``train``, evaluate ``test``; the scene's record (see the module docstring)."""
    scene = load_dataset(root)
    train, test = scene.split("train"), scene.split("test")
    t0 = time.perf_counter()
    localizer = SiftPnPLocalizer.build(train, work, config, progress=progress)
    build_s = time.perf_counter() - t0
    rows, summary = evaluate_sift_pnp(localizer, test, progress=progress)
    return {"scene": root.name, "num_train": len(train), "num_test": len(test),
            "build_seconds": build_s, "triangulation": localizer.triangulation.stats,
            "median_inliers": float(np.median([r["sparse_inliers"] for r in rows])),
            "summary": summary, "rows": rows}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--data", type=Path, default=None, help="folder holding the scenes")
    p.add_argument("--scenes", nargs="+", default=list(SCENES))
    p.add_argument("--work", type=Path, default=None, help="keep the work folders here")
    p.add_argument("--json", type=Path, default=None)
    p.add_argument("--progress", action="store_true")
    args = p.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(name)s: %(message)s")
    data = args.data or realdata_dir()
    config = SiftPnPConfig()
    records = []
    with tempfile.TemporaryDirectory(prefix="sift_pnp_") as tmp:
        work = args.work or Path(tmp)
        for name in args.scenes:
            root = data / name
            if not root.is_dir():
                log.warning("skipping %s: %s not found", name, root)
                continue
            records.append(run_scene(root, work / name, config, args.progress))

    head = (f"{'scene':<16}{'queries':>8}{'med t mm':>10}{'med R deg':>10}{'5cm,5deg':>10}"
            f"{'2cm,2deg':>10}{'ms/query':>10}{'build s':>9}{'points':>8}{'inliers':>9}")
    print(head)
    for r in records:
        s = r["summary"]["sparse"]
        print(f"{r['scene']:<16}{r['num_test']:>8}{1e3 * s['median_translation_error']:>10.2f}"
              f"{s['median_rotation_error_deg']:>10.3f}{s['recall']['5cm_5deg']:>10.2f}"
              f"{s['recall']['2cm_2deg']:>10.2f}{r['summary']['timing_ms']['total']:>10.0f}"
              f"{r['build_seconds']:>9.1f}{r['triangulation']['num_points']:>8d}"
              f"{r['median_inliers']:>9.0f}")
    if args.json is not None:
        write_json(args.json, {"config": config.to_dict(), "scenes": records})


if __name__ == "__main__":
    main()
