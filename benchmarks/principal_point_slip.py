"""How far does a principal point slip shared by every camera move a localized query? A
simulation of the photo refinement's geometry on a façade.

A dataset whose ``K`` was scaled in the wrong pixel-centre convention has every camera's
principal point off by the same fraction of a pixel. The mapping photos' points are then
triangulated through the slipped intrinsics (with the given poses) and the query is solved
against them through the same slipped intrinsics, as the photo refinement does
(:func:`stdloc.geometry.triangulate_observations`, then
:func:`stdloc.localize.pnp.estimate_absolute_pose`). The scene is herz-jesus-p25's shape:
points 8-13 m in front of the cameras over a 12 x 6 m front, four mapping cameras 1.5-3 m
apart and turned by 2-5 deg, a query between them, its focal length and principal point;
the pixels get Gaussian noise. Each row is the query's error against its true pose, median
over ``--trials`` seeded draws.

    python benchmarks/principal_point_slip.py --slips 0 0.333 0.5 1 --noise 0.1 0.4
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from stdloc.cameras import Camera
from stdloc.geometry import look_at, pose_errors, project_points, triangulate_observations
from stdloc.localize.photos import PHOTO_RANSAC
from stdloc.localize.pnp import estimate_absolute_pose

FOCAL, WIDTH, HEIGHT, CX, CY = 920.0, 1024, 683, 506.9, 335.8


def _camera(x: float, yaw_deg: float, slip: float = 0.0) -> Camera:
    """A camera at ``(x, 0, 0)`` facing the façade (+z), turned by ``yaw_deg``."""
    target = np.array([x + 10 * np.tan(np.radians(yaw_deg)), 0.0, 10.0])
    w2c = look_at(np.array([x, 0.0, 0.0]), target, up=(0.0, -1.0, 0.0))
    return Camera.from_params(FOCAL, FOCAL, CX + slip, CY + slip, WIDTH, HEIGHT, w2c)


MAPPING = ((-3.0, 5.0), (-1.5, 2.0), (1.5, -2.0), (3.0, -5.0))
QUERY = (0.2, 1.0)


def trial(slip: float, noise_px: float, num_points: int, seed: int) -> tuple[float, float]:
    """The query's (rotation deg, translation m) error with every camera's principal point
    given ``slip`` px off."""
    rng = np.random.default_rng(seed)
    points = np.c_[rng.uniform(-6, 6, num_points), rng.uniform(-3, 3, num_points),
                   10 + rng.uniform(-2, 3, num_points)]  # [P, 3]
    true = [_camera(x, yaw) for x, yaw in MAPPING]
    pixels = np.stack([np.asarray(project_points(points, c.K, c.w2c)[0]) for c in true], 1)
    pixels = pixels + rng.normal(0.0, noise_px, pixels.shape)  # [P, V, 2]
    given = [_camera(x, yaw, slip) for x, yaw in MAPPING]
    proj = np.stack([c.K @ c.w2c[:3] for c in given])[None].repeat(num_points, 0)
    xyz, ok = triangulate_observations(proj, pixels, np.ones(pixels.shape[:2], bool), 3.0)
    query = _camera(*QUERY)
    seen = np.asarray(project_points(points, query.K, query.w2c)[0])
    seen = seen + rng.normal(0.0, noise_px, seen.shape)
    pose = estimate_absolute_pose(seen[ok], xyz[ok], _camera(*QUERY, slip), PHOTO_RANSAC)
    if not pose.success:
        return float("inf"), float("inf")
    return pose_errors(pose.w2c, query.w2c)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--slips", type=float, nargs="+", default=[0.0, 1 / 3, 0.5, 1.0])
    ap.add_argument("--noise", type=float, nargs="+", default=[0.1, 0.4],
                    help="px of Gaussian noise on every pixel")
    ap.add_argument("--points", type=int, default=1000)
    ap.add_argument("--trials", type=int, default=20)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    rows = []
    print("| noise px | slip px | rotation deg (median) | translation mm (median) |")
    print("|---|---|---|---|")
    for noise in args.noise:
        for slip in args.slips:
            errs = np.array([trial(slip, noise, args.points, seed)
                             for seed in range(args.trials)])
            rot, t = np.median(errs, axis=0)
            rows.append({"noise_px": noise, "slip_px": slip, "rotation_deg": float(rot),
                         "translation_m": float(t)})
            print(f"| {noise:g} | {slip:.3f} | {rot:.4f} | {1e3 * t:.2f} |")
    if args.json:
        args.json.write_text(json.dumps(rows, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
