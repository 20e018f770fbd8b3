"""The initial point cloud of the Feature Gaussians: the dataset's, triangulated, or random.

Methods (``GaussianTrainConfig.init``, ``stdloc map --init``):

* ``"dataset"``: the dataset's own points (a COLMAP model's points3D, a nerfstudio PLY);
  an error when it has none.
* ``"triangulate"``: SIFT features matched between image pairs chosen from the known poses
  and triangulated with the poses held fixed (:mod:`stdloc.mapping.triangulate`). The usual
  case of posed images without points: a calibrated rig, a robot, a phone's AR tracking.
* ``"random"``: seeded random points where the training frusta overlap
  (:func:`stdloc.data.blender.random_frustum_points`), the last resort.
* ``"auto"`` (default): the dataset's points when it has real ones, else triangulation, and
  random points (with a warning) when triangulation finds too few.

:func:`initial_points` returns the points and a record of what was done (method, counts,
triangulation statistics) that the mapping stage saves in ``map.json``.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

from stdloc.data.frames import PointCloud, Scene

__all__ = ["INIT_METHODS", "MIN_POINTS", "dataset_points", "initial_points"]

logger = logging.getLogger(__name__)

INIT_METHODS = ("auto", "dataset", "triangulate", "random")
#: Fewer initial points than this is no initialisation.
MIN_POINTS = 100


def dataset_points(scene: Scene) -> PointCloud | None:
    """The dataset's own points, or None (readers that made random points do not count)."""
    if scene.points is None or len(scene.points) < 2:
        return None
    if scene.info.get("points") == "random":
        return None
    return scene.points


def _random(scene: Scene, num: int, seed: int) -> PointCloud:
    from stdloc.data.blender import random_frustum_points

    return random_frustum_points([f.camera for f in scene.split("train")], num, seed=seed)


def initial_points(scene: Scene, method: str, work_dir: Path, *, seed: int = 0,
                   num_random: int = 20_000, progress: bool = True,
                   triangulation: dict[str, Any] | None = None
                   ) -> tuple[PointCloud, dict[str, Any]]:
    """The initial points of ``scene`` by ``method`` (module docstring).

    Args:
        scene: the posed frames (the ``train`` split is used) and the dataset's points.
        method: one of :data:`INIT_METHODS`.
        work_dir: scratch folder for triangulation (its SIFT database).
        seed: seed of random points and triangulation.
        num_random: number of random points.
        progress: show triangulation's progress bars.
        triangulation: :class:`~stdloc.mapping.triangulate.TriangulationConfig` fields to
            set (the rest, and ``seed``, as given).

    Returns:
        ``(points, record)``; ``record["method"]`` is the method actually used.

    Raises:
        ValueError: an unknown method, ``"dataset"`` without dataset points, or
            ``"triangulate"`` that finds too few points.
    """
    if method not in INIT_METHODS:
        raise ValueError(f"unknown init method {method!r}; expected one of "
                         f"{', '.join(INIT_METHODS)}")
    own = dataset_points(scene)
    if method == "dataset" or (method == "auto" and own is not None):
        if own is None:
            raise ValueError(f"{scene.root}: the dataset has no point cloud (init='dataset'); "
                             "use --init triangulate (posed images) or --init random")
        return own, {"method": "dataset", "num_points": len(own)}
    if method == "random":
        pts = _random(scene, num_random, seed)
        return pts, {"method": "random", "num_points": len(pts)}
    from stdloc.mapping.triangulate import TriangulationConfig, triangulate_frames

    tri_cfg = TriangulationConfig(**{"seed": seed, **(triangulation or {})})
    try:
        result = triangulate_frames(scene.split("train"), Path(work_dir), tri_cfg,
                                    progress=progress)
    except ValueError as err:
        if method == "triangulate":
            raise
        logger.warning("triangulation failed (%s); initialising from %d random points in the "
                       "cameras' shared frusta", err, num_random)
        pts = _random(scene, num_random, seed)
        return pts, {"method": "random", "num_points": len(pts),
                     "triangulation_error": str(err)}
    if len(result.points) < MIN_POINTS and method == "auto":
        logger.warning("triangulation found only %d points; using %d random points instead",
                       len(result.points), num_random)
        pts = _random(scene, num_random, seed)
        return pts, {"method": "random", "num_points": len(pts),
                     "triangulation": dict(result.stats)}
    logger.info("initial points: %d triangulated from the posed images (%s)",
                len(result.points), ", ".join(f"{k} {v}" for k, v in result.stats.items()))
    return result.points, {"method": "triangulate", "num_points": len(result.points),
                           "triangulation": {**result.stats, "config": tri_cfg.to_dict()}}
