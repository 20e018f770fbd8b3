"""Do a posed dataset's intrinsics fit its images? SIFT matches against the epipolar lines the
poses predict, under the given intrinsics and under small changes of them.

A dataset prepared from another (images downscaled and ``K`` scaled, a crop, an undistortion)
can carry intrinsics that are slightly off while its poses are right: a principal point
scaled in the wrong pixel-centre convention (a third of a pixel at a 3x downscale, half a
pixel between "centres at 0" and "centres at +0.5"), a focal length scaled by the rounded
size, a residual radial distortion. Every method localizes through the same intrinsics, so
such an error is shared by all of them and looks like ground-truth noise. This script looks
for it where the evidence is: the SIFT matches of pose-chosen image pairs
(:func:`stdloc.mapping.sift.select_pairs`), each match's larger distance to its epipolar line
(:func:`stdloc.mapping.sift.epipolar_distances`). It reports, for the given intrinsics, for
fixed offsets (the usual preparation slips) and for the offsets that fit the matches best
(Nelder-Mead on the mean squared distance truncated at ``--truncate`` px):

* ``dx, dy``: added to the principal point (px);
* ``sx, sy``: relative change of ``fx``, ``fy``;
* ``k1``: radial distortion left in the images (undistorted here as
  ``x_n / (1 + k1 r_n^2)`` in normalized coordinates).

Where the best fit is no better than the given intrinsics, the preparation is not where the
scene's error comes from.

    python benchmarks/intrinsics_check.py --data ../shared/realdata/herz-jesus-p25 \\
        --json intrinsics_herz.json
"""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path
from typing import Any

import numpy as np
from scipy.optimize import minimize

from stdloc.cameras import Camera
from stdloc.data.formats import load_dataset
from stdloc.mapping.sift import (
    epipolar_distances,
    extract_sift,
    match_descriptors,
    select_pairs,
    sift_extractor,
)
from stdloc.progress import progress_bar
from stdloc.threads import usable_cpus

logger = logging.getLogger("intrinsics_check")

#: The parameters of a change of intrinsics, in this order.
PARAMS = ("dx", "dy", "sx", "sy", "k1")
#: Changes every dataset is checked against: the half- and third-pixel slips of a principal
#: point and a 0.1 % focal length.
FIXED = {
    "given": (0, 0, 0, 0, 0),
    "pp +1/3 px": (1 / 3, 1 / 3, 0, 0, 0),
    "pp -1/3 px": (-1 / 3, -1 / 3, 0, 0, 0),
    "pp +1/2 px": (0.5, 0.5, 0, 0, 0),
    "pp -1/2 px": (-0.5, -0.5, 0, 0, 0),
    "focal +0.1 %": (0, 0, 1e-3, 1e-3, 0),
    "focal -0.1 %": (0, 0, -1e-3, -1e-3, 0),
}

Matches = list[tuple[int, int, np.ndarray, np.ndarray]]


def _matches(data: str, max_features: int, pairs_per_image: int) -> tuple[list[Camera], Matches]:
    """Every frame's camera and the SIFT matches ``(i, j, xy_i # [K, 2], xy_j # [K, 2])`` of
    the pose-chosen pairs (COLMAP's ratio test, mutual)."""
    frames = load_dataset(data).frames
    cams = [f.camera for f in frames]
    extractor = sift_extractor(max_features, usable_cpus())
    feats = [extract_sift(f.image_path, max(f.camera.width, f.camera.height), max_features,
                          extractor=extractor)
             for f in progress_bar(frames, desc="SIFT", unit="image")]
    out: Matches = []
    for i, j in progress_bar(select_pairs(cams, pairs_per_image), desc="match", unit="pair"):
        m = match_descriptors(feats[i].descriptors, feats[j].descriptors)
        out.append((i, j, feats[i].xy[m[:, 0]], feats[j].xy[m[:, 1]]))
    return cams, out


def _changed(cam: Camera, p: np.ndarray) -> Camera:
    """``cam`` with its intrinsics changed by ``p`` (:data:`PARAMS`, ``k1`` applied to the
    points, not here)."""
    dx, dy, sx, sy, _ = p
    return Camera.from_params(cam.fx * (1 + sx), cam.fy * (1 + sy), cam.cx + dx, cam.cy + dy,
                              cam.width, cam.height, cam.w2c)


def _undistorted(cam: Camera, xy: np.ndarray, k1: float) -> np.ndarray:
    """Pixels # [K, 2] with radial distortion ``k1`` taken out (first order)."""
    if k1 == 0:
        return xy
    n = (xy - [cam.cx, cam.cy]) / [cam.fx, cam.fy]
    n = n / (1 + k1 * (n ** 2).sum(axis=1, keepdims=True))
    return n * [cam.fx, cam.fy] + [cam.cx, cam.cy]


def distances(cams: list[Camera], matches: Matches, p: np.ndarray) -> np.ndarray:
    """Every match's epipolar distance (px) under the intrinsics changed by ``p``. # [M]"""
    changed = [_changed(c, p) for c in cams]
    out = [epipolar_distances(changed[i], changed[j], _undistorted(changed[i], a, p[4]),
                              _undistorted(changed[j], b, p[4]))
           for i, j, a, b in matches]
    return np.concatenate(out) if out else np.zeros(0)


def _row(name: str, p: np.ndarray, d: np.ndarray, truncate: float) -> dict[str, Any]:
    return {"change": name, **{k: float(v) for k, v in zip(PARAMS, p, strict=True)},
            "median_px": float(np.median(d)),
            "truncated_rms_px": float(np.sqrt(np.mean(np.minimum(d, truncate) ** 2))),
            "within_0_5_px": float(np.mean(d < 0.5))}


def best_fit(cams: list[Camera], matches: Matches, truncate: float = 2.0) -> np.ndarray:
    """The change of intrinsics (:data:`PARAMS`) that fits the matches best: Nelder-Mead on
    their mean squared epipolar distance truncated at ``truncate`` px. # [5]"""

    def cost(p: np.ndarray) -> float:
        return float(np.mean(np.minimum(distances(cams, matches, p), truncate) ** 2))

    simplex = np.vstack([np.zeros(5), np.diag([0.5, 0.5, 1e-3, 1e-3, 1e-2])])
    return minimize(cost, np.zeros(5), method="Nelder-Mead",
                    options={"initial_simplex": simplex, "maxiter": 600, "xatol": 1e-4,
                             "fatol": 1e-7}).x


def check(data: str, max_features: int = 8192, pairs_per_image: int = 3,
          truncate: float = 2.0) -> dict[str, Any]:
    """The table's rows for one dataset (module docstring)."""
    cams, matches = _matches(data, max_features, pairs_per_image)
    rows = [_row(name, np.array(p, float), distances(cams, matches, np.array(p, float)),
                 truncate) for name, p in FIXED.items()]
    best = best_fit(cams, matches, truncate)
    rows.append(_row("best fit", best, distances(cams, matches, best), truncate))
    return {"data": data, "images": len(cams), "pairs": len(matches),
            "matches": int(sum(len(m[2]) for m in matches)), "truncate_px": truncate,
            "rows": rows}


def print_table(result: dict[str, Any]) -> None:
    print(f"\n{result['data']}: {result['images']} images, {result['pairs']} pairs, "
          f"{result['matches']} SIFT matches")
    print("| change | dx px | dy px | sx | sy | k1 | median px | truncated RMS px | "
          "within 0.5 px |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in result["rows"]:
        print(f"| {r['change']} | {r['dx']:+.3f} | {r['dy']:+.3f} | {r['sx']:+.5f} | "
              f"{r['sy']:+.5f} | {r['k1']:+.5f} | {r['median_px']:.3f} | "
              f"{r['truncated_rms_px']:.3f} | {100 * r['within_0_5_px']:.1f} % |")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", nargs="+", required=True, help="COLMAP text datasets")
    ap.add_argument("--max-features", type=int, default=8192)
    ap.add_argument("--pairs-per-image", type=int, default=3)
    ap.add_argument("--truncate", type=float, default=2.0,
                    help="px: distances above this count as this in the fit")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(name)s: %(message)s")
    results = [check(d, args.max_features, args.pairs_per_image, args.truncate)
               for d in args.data]
    for r in results:
        print_table(r)
    if args.json:
        args.json.write_text(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
