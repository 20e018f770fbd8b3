"""How much of two methods' pose errors is the ground truth's: a three-cornered hat over a
bench run's queries.

Two localizers' poses of the same queries, each compared with the ground truth and with each
other. If the two methods' own errors and the ground truth's error are independent, the mean
squared differences give each one's variance (per query, over the rotation vector's or the
camera centre's three components):

    |A - G|^2 = a^2 + g^2,   |B - G|^2 = b^2 + g^2,   |A - B|^2 = a^2 + b^2

so ``a^2 = (AG + AB - BG) / 2``, ``b^2 = (BG + AB - AG) / 2``, ``g^2 = (AG + BG - AB) / 2``.
Where the ground truth's error ``g`` is of the size of the methods' own, the ratio of the
medians against it understates how far apart the methods are; the ratio ``a / b`` is the
comparison the ground truth does not blur. Its interval is a seeded bootstrap over the
queries (a resample whose estimate is not positive is left out, and counted).

The errors are expressed in the ground truth's camera frame: the rotation vector of
``R_est R_gt^T`` in degrees and the camera centre's offset ``R_gt (c_est - c_gt)`` in scene
units. Queries that either method failed are left out.

    python benchmarks/shared_error.py --cells bench/realdata-folds/cells/herz-jesus-p25 \\
        --data ../shared/realdata/herz-jesus-p25 --methods stdloc sift-pnp --json out.json

``--cells`` is one scene's folder of a bench run (its ``fold*/METHOD/queries.json``, or
``METHOD/queries.json`` without folds).
"""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from stdloc.bench.stats import BOOTSTRAP_RESAMPLES, BOOTSTRAP_SEED, own_errors
from stdloc.data.formats import load_dataset
from stdloc.geometry import quat_to_rotmat

logger = logging.getLogger("shared_error")


def _rows(cells: Path, method: str) -> dict[str, dict[str, Any]]:
    """Every query row of ``method`` in a scene's cells, by query name."""
    files = sorted(cells.glob(f"fold*/{method}/queries.json")) or [cells / method / "queries.json"]
    rows: dict[str, dict[str, Any]] = {}
    for f in files:
        if not f.is_file():
            raise FileNotFoundError(f"{f}: no queries of method {method!r} under {cells}")
        for row in json.loads(f.read_text()):
            rows[row["name"]] = row
    return rows


def _errors(pose7: list[float], w2c_gt: np.ndarray) -> np.ndarray:
    """``[rotation vector (deg) # 3, centre offset # 3]`` of a pose ``[qw, qx, qy, qz, t]``
    against the ground truth, in the ground truth's camera frame. # [6]"""
    R = quat_to_rotmat(np.asarray(pose7[:4], dtype=np.float64)[None])[0]
    t = np.asarray(pose7[4:7], dtype=np.float64)
    R_gt, t_gt = w2c_gt[:3, :3], w2c_gt[:3, 3]
    rot = np.degrees(Rotation.from_matrix(R @ R_gt.T).as_rotvec())
    centre = R_gt @ ((-R.T @ t) - (-R_gt.T @ t_gt))
    return np.concatenate([rot, centre])


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--cells", type=Path, required=True, help="one scene's cells of a bench run")
    p.add_argument("--data", type=Path, required=True, help="the scene's dataset (ground truth)")
    p.add_argument("--methods", nargs=2, required=True, metavar=("A", "B"))
    p.add_argument("--resamples", type=int, default=BOOTSTRAP_RESAMPLES)
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(message)s")

    gt = {f.name: f.camera.w2c for f in load_dataset(args.data).frames}
    rows_a, rows_b = (_rows(args.cells, m) for m in args.methods)
    names = sorted(n for n in set(rows_a) & set(rows_b)
                   if rows_a[n].get("pose") and rows_b[n].get("pose"))
    if len(names) < 3:
        raise SystemExit(f"{args.cells}: {len(names)} queries localized by both methods; "
                         "need at least 3")
    a = np.stack([_errors(rows_a[n]["pose"], gt[n]) for n in names])  # [n, 6]
    b = np.stack([_errors(rows_b[n]["pose"], gt[n]) for n in names])
    out: dict[str, Any] = {"cells": str(args.cells), "methods": args.methods,
                           "num_queries": len(names), "seed": BOOTSTRAP_SEED}
    print(f"{args.cells} (n = {len(names)}): A = {args.methods[0]}, B = {args.methods[1]}")
    print("| error | RMS A vs truth | RMS B vs truth | RMS A vs B | A's own | B's own | "
          "the truth's (shared) | A / B own [95 %] |")
    print("|---|---|---|---|---|---|---|---|")
    for key, cols, unit in (("rotation_deg", slice(0, 3), "deg"),
                            ("centre", slice(3, 6), "units")):
        hat = own_errors(a[:, cols], b[:, cols], resamples=args.resamples)
        lo, hi = hat["ratio_ci95"]
        dropped = hat["resamples_left_out"]
        out[key] = hat
        print(f"| {key} ({unit}) | {hat['rms_a']:.4g} | {hat['rms_b']:.4g} | "
              f"{hat['rms_between']:.4g} | {hat['own_a']:.4g} | {hat['own_b']:.4g} | "
              f"{hat['shared']:.4g} | {hat['ratio']:.2f} [{lo:.2f}, {hi:.2f}] |")
        if dropped:
            logger.info("%s: %d of %d resamples left out (an estimate not positive)",
                        key, dropped, args.resamples)
    if args.json is not None:
        args.json.write_text(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
