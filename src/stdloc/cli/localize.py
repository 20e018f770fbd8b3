"""The ``stdloc localize`` command: poses of query images against a map."""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path

from stdloc.cli.common import (
    add_device_arg,
    add_localizer_args,
    device_from_args,
    localizer_config,
    parse_floats,
)

__all__ = ["register"]

log = logging.getLogger("stdloc")


def _add_localize(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("localize", help="estimate the 6-DoF pose of query images")
    p.add_argument("map_dir", type=Path)
    p.add_argument("images", type=Path, nargs="+")
    cam = p.add_mutually_exclusive_group(required=True)
    cam.add_argument("--intrinsics", help="fx,fy,cx,cy in pixels of the images as given")
    cam.add_argument("--cameras", type=Path,
                     help="a COLMAP cameras.txt (pinhole models); one camera for all images, "
                          "or pick one with --camera-id")
    p.add_argument("--camera-id", type=int, default=None)
    p.add_argument("--output", type=Path, default=None,
                   help="write the results as JSON here (default: print only)")
    p.add_argument("--poses", type=Path, default=None,
                   help="also write 'name qw qx qy qz tx ty tz' lines (world-to-camera, the "
                        "visloc evaluation format) for the localized images")
    p.add_argument("--prior", default=None,
                   help="tracking mode: a world-to-camera pose prior 'qw,qx,qy,qz,tx,ty,tz' "
                        "(COLMAP convention) for the first image; the sparse stage is skipped "
                        "and the photo refinement (photos near the prior, else retrieved by "
                        "descriptors) or the dense stage refines it")
    p.add_argument("--track", action="store_true",
                   help="with --prior: use each image's result as the next image's prior "
                        "(a sequence); a failed frame falls back to the full pipeline")
    add_localizer_args(p)
    add_device_arg(p)
    p.set_defaults(func=_run_localize)


def _parse_prior(text: str):
    import numpy as np

    from stdloc.geometry import quat_to_rotmat

    values = parse_floats(text, 7, "--prior (qw,qx,qy,qz,tx,ty,tz)")
    q = np.asarray(values[:4])
    if not np.linalg.norm(q) > 0:
        raise ValueError(f"--prior: the quaternion {values[:4]} has zero norm")
    w2c = np.eye(4)
    w2c[:3, :3] = quat_to_rotmat(q)
    w2c[:3, 3] = values[4:]
    return w2c


def _run_localize(args: argparse.Namespace) -> int:
    from stdloc.atomic import atomic_write_text
    from stdloc.cameras import Camera, implausible_intrinsics
    from stdloc.data.intrinsics import read_cameras_text
    from stdloc.evaluate import pose_lines
    from stdloc.imageio import image_size
    from stdloc.localize import open_localizer

    if args.track and args.prior is None:
        raise ValueError("--track needs --prior (the first image's pose prior)")
    prior = None if args.prior is None else _parse_prior(args.prior)
    localizer = open_localizer(args.map_dir, localizer_config(args),
                               device=device_from_args(args))
    results = {}
    poses = {}
    for path in args.images:
        width, height = image_size(path)  # as displayed (EXIF orientation applied)
        if args.intrinsics is not None:
            fx, fy, cx, cy = parse_floats(args.intrinsics, 4, "--intrinsics (fx,fy,cx,cy)")
            camera = Camera.from_params(fx, fy, cx, cy, width, height)
        else:
            camera = read_cameras_text(args.cameras, args.camera_id)
        issues = implausible_intrinsics(camera)
        if "principal_point" in issues:
            raise ValueError(f"{path}: {issues['principal_point']}; check the intrinsics")
        if "focal_ratio" in issues:
            log.warning("%s: %s (fine for an anamorphic lens, else check the intrinsics)",
                        path, issues["focal_ratio"])
        res = localizer.localize(path, camera, prior_w2c=prior)
        if args.track:
            prior = res.w2c  # None after a failure: the next frame runs the full pipeline
        elif prior is not None:
            prior = None  # --prior alone applies to the first image
        result = res.to_dict()
        results[str(path)] = result
        if res.success:
            poses[path.name] = res.w2c
        status = "ok" if result["success"] else f"FAILED ({result['reason']})"
        log.info("%s: %s, %d inliers, %.0f ms", path, status, result["num_inliers"],
                 result["timing_ms"]["total"])
    text = json.dumps(results, indent=2)
    print(text)
    if args.output is not None:
        atomic_write_text(args.output, text)
    if args.poses is not None:
        atomic_write_text(args.poses, pose_lines(poses))
    return 0 if all(r["success"] for r in results.values()) else 1


def register(sub: argparse._SubParsersAction) -> None:
    """Add this module's commands to the ``stdloc`` parser."""
    _add_localize(sub)
