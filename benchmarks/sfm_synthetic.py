"""Structure-from-Motion on the synthetic room's mapping images with pycolmap, aligned to GT.

What it shows: the "own photos" path of docs/recipes.md end to end on data with exact ground
truth. It runs pycolmap's own SfM (SIFT ``extract_features``, ``match_exhaustive``,
``incremental_mapping``; pycolmap 4.x API) on the training images of a synthetic room, keeps the
largest reconstruction, aligns it to the ground truth by a similarity transform (Umeyama on the
camera centres, trimming misregistered images: :func:`stdloc.data.align.robust_similarity_align`,
applied with ``Reconstruction.transform``) and writes a COLMAP dataset folder that
``stdloc.data.load_dataset(OUT / "dataset", format="colmap")`` reads::

    OUT/dataset/images/<name>   copies of the registered training images
    OUT/dataset/sparse/0/       the aligned model (one PINHOLE camera, focal refined by BA)
    OUT/sfm/                    database.db and the raw SfM output
    OUT/sfm_report.json         registered images, focal length, pose errors after alignment

Usage::

    python benchmarks/sfm_synthetic.py OUT [--data ROOM] [--width 320 --height 240 ...]

``--data`` reuses an existing synthetic room; otherwise one is generated into ``OUT/room``
from the size options. SIFT needs texture at a useful scale: the default 320x240 room with 30
mapping views registers all of them in about half a minute on 2 CPU cores; tiny 80x60 images
yield too few features for a stable reconstruction.
"""

from __future__ import annotations

import argparse
import logging
import shutil
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pycolmap

from stdloc.atomic import atomic_write_json
from stdloc.data.align import robust_similarity_align
from stdloc.data.colmap import write_reconstruction
from stdloc.data.synthetic import SyntheticConfig, generate, load_synthetic
from stdloc.geometry import pose_errors

__all__ = ["align_to_ground_truth", "main", "run_sfm"]

logger = logging.getLogger("sfm_synthetic")


def run_sfm(images_dir: Path, names: Sequence[str], work_dir: Path, *,
            max_features: int = 4096, seed: int = 0) -> pycolmap.Reconstruction:
    """SIFT features, exhaustive matching and incremental mapping of ``names`` in ``images_dir``.

    One shared ``PINHOLE`` camera (COLMAP's default focal guess, refined by bundle
    adjustment), CPU only, seeded mapper.

    Returns:
        The reconstruction with the most registered images.

    Raises:
        RuntimeError: no reconstruction could be built.
    """
    work_dir.mkdir(parents=True, exist_ok=True)
    db = work_dir / "database.db"
    db.unlink(missing_ok=True)
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = "PINHOLE"
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.sift.max_num_features = max_features
    extraction.num_threads = 2
    pycolmap.extract_features(db, images_dir, image_names=list(names),
                              camera_mode=pycolmap.CameraMode.SINGLE, reader_options=reader,
                              extraction_options=extraction, device=pycolmap.Device.cpu)
    pycolmap.match_exhaustive(db, device=pycolmap.Device.cpu)
    options = pycolmap.IncrementalPipelineOptions()
    options.random_seed = seed
    options.num_threads = 2
    sparse = work_dir / "sparse"
    shutil.rmtree(sparse, ignore_errors=True)
    sparse.mkdir(parents=True)
    models = pycolmap.incremental_mapping(db, images_dir, sparse, options=options)
    if not models:
        raise RuntimeError(f"pycolmap found no reconstruction for the {len(names)} images in "
                           f"{images_dir}")
    return max(models.values(), key=lambda r: r.num_reg_images())


def align_to_ground_truth(rec: pycolmap.Reconstruction, gt_w2c: dict[str, np.ndarray]
                          ) -> tuple[float, np.ndarray, np.ndarray, list[str]]:
    """Move ``rec`` into the ground-truth frame (in place): Umeyama on the camera centres.

    Args:
        rec: the SfM model.
        gt_w2c: ground-truth ``w2c`` [4, 4] per image name.

    Returns:
        ``(s, R, t, outliers)`` with ``X_gt = s R X_sfm + t`` and the names of the images
        the robust fit left out.
    """
    images = [im for im in rec.images.values() if im.has_pose and im.name in gt_w2c]
    if len(images) < 3:
        raise RuntimeError(f"only {len(images)} image(s) registered; at least 3 are needed to "
                           "align the model (try larger images or more views)")
    src = np.array([im.projection_center() for im in images])
    dst = np.array([-gt_w2c[im.name][:3, :3].T @ gt_w2c[im.name][:3, 3] for im in images])
    s, R, t, inliers = robust_similarity_align(src, dst, min_threshold=1e-3)
    rec.transform(pycolmap.Sim3d(s, pycolmap.Rotation3d(R), t))
    return s, R, t, [im.name for im, ok in zip(images, inliers, strict=True) if not ok]


def main(argv: Sequence[str] | None = None) -> int:
    """Command line entry; see the module docstring."""
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("out", type=Path)
    p.add_argument("--data", type=Path, default=None, help="an existing synthetic room")
    p.add_argument("--width", type=int, default=320)
    p.add_argument("--height", type=int, default=240)
    p.add_argument("--num-train", type=int, default=30)
    p.add_argument("--num-test", type=int, default=4)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(name)s: %(message)s")

    t0 = time.perf_counter()
    data = args.data or generate(args.out / "room", SyntheticConfig(
        seed=args.seed, width=args.width, height=args.height, num_train=args.num_train,
        num_test=args.num_test, num_points=2000))
    scene = load_synthetic(data)
    train = scene.split("train")
    dataset = args.out / "dataset"
    images = dataset / "images"
    for f in train:
        (images / f.name).parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(f.image_path, images / f.name)
    rec = run_sfm(images, [f.name for f in train], args.out / "sfm", seed=args.seed)
    gt = {f.name: f.camera.w2c for f in train}
    s, R, t, outliers = align_to_ground_truth(rec, gt)
    errors = []
    for im in rec.images.values():
        if im.has_pose:
            w2c = np.eye(4)
            w2c[:3, :] = im.cam_from_world().matrix()
            errors.append(pose_errors(w2c, gt[im.name]))
    rot, trans = np.array(errors).T
    for name in {f.name for f in train} - {im.name for im in rec.images.values()
                                          if im.has_pose}:
        (images / name).unlink()  # keep only registered images beside the model
    write_reconstruction(rec, dataset / "sparse" / "0")
    cam = next(iter(rec.cameras.values()))
    report = {
        "registered": rec.num_reg_images(), "train_images": len(train),
        "points3D": rec.num_points3D(), "focal_sfm": [float(v) for v in cam.params[:2]],
        "focal_gt": train[0].camera.fx, "similarity_scale": s,
        "alignment_outliers": sorted(outliers),
        "median_rotation_error_deg": float(np.median(rot)),
        "median_translation_error": float(np.median(trans)),
        "max_translation_error": float(np.max(trans)), "seconds": time.perf_counter() - t0,
    }
    atomic_write_json(args.out / "sfm_report.json", report)
    logger.info("registered %d/%d images, %d points; after alignment median errors %.3f deg, "
                "%.4f m (focal %.1f vs GT %.1f); dataset in %s", report["registered"],
                len(train), report["points3D"], report["median_rotation_error_deg"],
                report["median_translation_error"], cam.params[0], report["focal_gt"], dataset)
    return 0


if __name__ == "__main__":
    sys.exit(main())
