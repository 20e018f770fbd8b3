"""Tracking mode against the full pipeline on the same queries, side by side in one run.

For every query (with ground truth): the full sparse-to-dense localization, and tracking mode
(``Localizer.localize(..., prior_w2c=...)``: dense stage only) from the ground-truth pose
perturbed by ``--translation`` (default 5 cm) and ``--degrees`` (3 deg) in a random direction
(``--seeds`` priors per query). Prints medians, recall at (2 cm, 2 deg), success and ms per
query for both, and their ratios; writes JSON.

    python benchmarks/tracking.py --map stdloc_demo/map --data stdloc_demo/room \\
        --json outputs/tracking.json
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path
from typing import Any

import numpy as np

from stdloc.data import load_dataset
from stdloc.evaluate import write_json
from stdloc.geometry import perturb_pose, pose_errors
from stdloc.localize import Localizer


def _summary(rows: list[dict[str, Any]]) -> dict[str, Any]:
    t = np.asarray([r["t"] for r in rows])
    r = np.asarray([r["r"] for r in rows])
    return {"num": len(rows), "success_rate": float(np.mean([x["success"] for x in rows])),
            "median_translation_error": float(np.median(t)),
            "median_rotation_error_deg": float(np.median(r)),
            "recall_2cm_2deg": float(np.mean((t <= 0.02) & (r <= 2.0))),
            "median_ms": float(np.median([x["ms"] for x in rows]))}


def _row(result, gt: np.ndarray) -> dict[str, Any]:
    rot, trans = pose_errors(result.w2c, gt) if result.success else (np.inf, np.inf)
    return {"success": result.success, "reason": result.reason, "t": trans, "r": rot,
            "ms": result.timing_ms["total"]}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--map", type=Path, required=True)
    p.add_argument("--data", type=Path, required=True)
    p.add_argument("--translation", type=float, default=0.05)
    p.add_argument("--degrees", type=float, default=3.0)
    p.add_argument("--seeds", type=int, default=2)
    p.add_argument("--json", type=Path, default=Path("outputs/tracking.json"))
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    frames = load_dataset(args.data).split("test")
    loc = Localizer.from_map(args.map)
    loc.localize(frames[0].image_path, frames[0].camera)  # warm-up (lazy inits)
    rng = np.random.default_rng(0)
    full, track = [], []
    for f in frames:
        gt = f.camera.w2c
        full.append(_row(loc.localize(f.image_path, f.camera), gt))
        for _ in range(args.seeds):
            prior = perturb_pose(gt, args.translation, args.degrees, rng)
            track.append(_row(loc.localize(f.image_path, f.camera, prior_w2c=prior), gt))
    out = {"map": str(args.map), "prior_perturbation": [args.translation, args.degrees],
           "full": _summary(full), "tracking": _summary(track)}
    a, b = out["full"], out["tracking"]
    out["ratios_tracking_over_full"] = {
        k: (b[k] / a[k] if a[k] else None)
        for k in ("median_translation_error", "median_rotation_error_deg", "median_ms")}
    print("| mode | queries | success | median t (cm) | median R (deg) | 2cm/2deg | ms/query |")
    print("|---|---|---|---|---|---|---|")
    for name, s in (("full", a), ("tracking", b)):
        print(f"| {name} | {s['num']} | {100 * s['success_rate']:.0f} % | "
              f"{100 * s['median_translation_error']:.2f} | "
              f"{s['median_rotation_error_deg']:.3f} | {100 * s['recall_2cm_2deg']:.0f} % | "
              f"{s['median_ms']:.0f} |")
    r = out["ratios_tracking_over_full"]
    print(f"tracking / full: translation {r['median_translation_error']:.2f}x, rotation "
          f"{r['median_rotation_error_deg']:.2f}x, time {r['median_ms']:.2f}x")
    write_json(args.json, out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
