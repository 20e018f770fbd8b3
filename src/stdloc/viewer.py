"""A web viewer of a map and its evaluation: ``stdloc view`` (optional extra ``stdloc[viewer]``).

Built on viser (a three.js client served by a Python process). The scene shows

* the map's **Gaussians as splats** (centres, covariances ``R S S^T R^T``, the colour of their
  DC spherical harmonic, opacity), at most ``max_splats`` of them (the most opaque);
* the **landmarks** as a point cloud (orange);
* the **mapping cameras** as grey frustums (the dataset's ``train`` split);
* with an evaluation folder (``stdloc evaluate --output``), every query at its **ground-truth
  pose** (white frustum) and its **estimated pose** (frustum coloured by error: green at 0,
  red at ``max(t / t_bad, R / r_bad) >= 1`` with ``t_bad`` 5 % of the scene radius and
  ``r_bad`` 5 degrees), a line between the two; a click on a query shows its numbers and image
  in the side panel.

Poses are OpenCV world-to-camera (stdloc's convention); viser's frustums take the OpenCV
camera-to-world rotation and the camera centre.
"""

from __future__ import annotations

import json
import logging
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from stdloc.cameras import Camera
from stdloc.data.frames import Scene
from stdloc.gaussians import FeatureGaussians, sh_to_rgb
from stdloc.geometry import quat_to_rotmat, rotmat_to_quat

__all__ = ["ViewerScene", "build_scene", "error_colors", "query_rows", "serve", "splat_arrays"]

logger = logging.getLogger(__name__)

#: Frustum colours (RGB 0-255).
MAPPING_COLOR = (150, 150, 150)
GT_COLOR = (255, 255, 255)
LANDMARK_COLOR = (255, 140, 0)


@dataclass
class ViewerScene:
    """What :func:`build_scene` put in the viewer.

    Attributes:
        num_splats: Gaussians shown as splats.
        num_landmarks: landmark points.
        mapping_centers: camera centres of the mapping frustums. # [M, 3]
        queries: per query ``{"name", "gt_center", "est_center" (None if failed), "color",
            "row"}`` (``row``: the evaluation's record).
        handles: the viser handles by scene-node name.
    """

    num_splats: int
    num_landmarks: int
    mapping_centers: np.ndarray
    queries: list[dict[str, Any]] = field(default_factory=list)
    handles: dict[str, Any] = field(default_factory=dict)


def splat_arrays(gaussians: FeatureGaussians, max_splats: int | None = None
                 ) -> dict[str, np.ndarray]:
    """The viser splat arrays of the (``max_splats`` most opaque) Gaussians.

    Returns:
        ``centers # [N, 3]``, ``covariances # [N, 3, 3]``, ``rgbs # [N, 3]`` in [0, 1],
        ``opacities # [N, 1]``, all float32.
    """
    with torch.no_grad():
        g = gaussians.detach().to("cpu", torch.float32)
        if max_splats is not None and len(g) > max_splats:
            keep = torch.argsort(g.opacities, descending=True, stable=True)[:max_splats]
            g = g.select(torch.sort(keep).values)  # in map order
        opacity = g.opacities
        R = quat_to_rotmat(g.quats)  # [N, 3, 3]
        M = R * g.scales[:, None, :]
        cov = M @ M.transpose(1, 2)
        rgb = sh_to_rgb(g.sh[:, 0]).clamp(0.0, 1.0)
    return {"centers": g.means.numpy(), "covariances": cov.numpy(), "rgbs": rgb.numpy(),
            "opacities": opacity[:, None].numpy()}


def error_colors(t_err: np.ndarray, r_err: np.ndarray, t_bad: float, r_bad: float = 5.0
                 ) -> np.ndarray:
    """Green (exact) to red (``t >= t_bad`` or ``R >= r_bad`` degrees); grey where not
    finite (failed). # [Q] errors -> # [Q, 3] uint8"""
    t_err, r_err = np.asarray(t_err, float), np.asarray(r_err, float)
    score = np.clip(np.maximum(t_err / t_bad, r_err / r_bad), 0.0, 1.0)
    colors = np.stack([255 * score, 255 * (1 - score), np.full_like(score, 40)], -1)
    colors[~(np.isfinite(t_err) & np.isfinite(r_err))] = (90, 90, 90)
    return colors.astype(np.uint8)


def _pose_from7(pose7: list[float]) -> np.ndarray:
    """``[qw, qx, qy, qz, tx, ty, tz]`` (world-to-camera) -> # [4, 4]"""
    w2c = np.eye(4)
    w2c[:3, :3] = quat_to_rotmat(np.asarray(pose7[:4], float)[None])[0]
    w2c[:3, 3] = pose7[4:]
    return w2c


def _frustum_pose(w2c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """viser's ``(wxyz, position)`` of a camera: camera-to-world rotation and centre."""
    R = w2c[:3, :3]
    return rotmat_to_quat(R.T), -R.T @ w2c[:3, 3]


def query_rows(eval_dir: str | os.PathLike[str]) -> tuple[list[dict[str, Any]], float | None]:
    """The per-query rows of an evaluation folder and its scene radius (None if unknown).

    Raises:
        FileNotFoundError: ``queries.json`` is missing (not an evaluation folder).
    """
    eval_dir = Path(eval_dir)
    path = eval_dir / "queries.json"
    if not path.is_file():
        raise FileNotFoundError(f"{path} not found: --eval takes the output folder of "
                                "`stdloc evaluate` (it holds queries.json)")
    rows = json.loads(path.read_text())
    summary = eval_dir / "summary.json"
    radius = (json.loads(summary.read_text()).get("scene_radius") if summary.is_file()
              else None)
    return rows, radius


def _frustum(server: Any, name: str, camera: Camera, w2c: np.ndarray, color: tuple,
             scale: float, image: np.ndarray | None = None) -> Any:
    wxyz, position = _frustum_pose(w2c)
    fov = 2.0 * np.arctan2(camera.height / 2.0, camera.fy)
    return server.scene.add_camera_frustum(
        name, fov=float(fov), aspect=camera.width / camera.height, scale=scale,
        color=tuple(int(c) for c in color), wxyz=wxyz, position=position, image=image)


def _show_query(server: Any, panel: dict[str, Any], query: dict[str, Any],
                image_path: Path | None) -> None:
    """Fill the side panel with one query's numbers and image."""
    row = query["row"]
    lines = [f"**{query['name']}**", f"success: {row.get('success')}"]
    for key in ("dense_translation_error", "dense_rotation_error_deg",
                "sparse_translation_error", "sparse_rotation_error_deg", "confidence",
                "dense_inliers", "ms_total"):
        if row.get(key) is not None:
            lines.append(f"{key}: {row[key]:.4g}")
    if row.get("reason"):
        lines.append(f"reason: {row['reason']}")
    panel["text"].content = "  \n".join(lines)
    if image_path is not None and image_path.is_file():
        from stdloc.imageio import read_rgb

        panel["image"].image = read_rgb(image_path)


def build_scene(server: Any, gaussians: FeatureGaussians, scene: Scene | None = None, *,
                landmarks: np.ndarray | None = None, eval_dir: str | os.PathLike[str] | None = None,
                max_splats: int | None = 200_000) -> ViewerScene:
    """Put a map (and optionally its dataset's cameras and an evaluation) into a viser server.

    Args:
        server: a ``viser.ViserServer``.
        gaussians: the map's Gaussians.
        scene: its dataset (mapping cameras; ground-truth poses and images of the queries).
        landmarks: landmark positions. # [L, 3]
        eval_dir: a ``stdloc evaluate`` output folder (needs ``scene`` for the GT poses).
        max_splats: show at most this many Gaussians (the most opaque; None: all).

    Returns:
        The :class:`ViewerScene` record.
    """
    splats = splat_arrays(gaussians, max_splats)
    handles: dict[str, Any] = {"/map/splats": server.scene.add_gaussian_splats("/map/splats",
                                                                               **splats)}
    extent = float(np.linalg.norm(np.percentile(splats["centers"], 95, 0)
                                  - np.percentile(splats["centers"], 5, 0))) or 1.0
    scale = 0.03 * extent
    if landmarks is not None and len(landmarks):
        handles["/map/landmarks"] = server.scene.add_point_cloud(
            "/map/landmarks", np.asarray(landmarks, np.float32), LANDMARK_COLOR,
            point_size=0.004 * extent)
    centers = []
    for i, frame in enumerate(scene.split("train") if scene is not None else []):
        name = f"/mapping/{i:04d}"
        handles[name] = _frustum(server, name, frame.camera, frame.camera.w2c, MAPPING_COLOR,
                                 scale)
        centers.append(_frustum_pose(frame.camera.w2c)[1])
    record = ViewerScene(len(splats["centers"]), 0 if landmarks is None else len(landmarks),
                         np.asarray(centers).reshape(-1, 3), handles=handles)
    _set_view(server, splats["centers"], scene, extent)
    if eval_dir is not None:
        if scene is None:
            raise ValueError("an evaluation needs the dataset (--data) for the ground-truth "
                             "poses of its queries")
        _add_queries(server, scene, eval_dir, scale, record)
    return record


def _set_view(server: Any, centers: np.ndarray, scene: Scene | None, extent: float) -> None:
    """World up from the mapping cameras (their mean -y axis, OpenCV), and a first view from
    above the map's centre."""
    look_at = np.median(centers, 0)
    up = np.array([0.0, 0.0, 1.0])
    frames = scene.split("train") if scene is not None else []
    if frames:
        mean_up = -np.mean([f.camera.w2c[1, :3] for f in frames], 0)
        if np.linalg.norm(mean_up) > 1e-6:
            up = mean_up / np.linalg.norm(mean_up)
            server.scene.set_up_direction(up)
    side = np.cross(up, [1.0, 0.0, 0.0] if abs(up[0]) < 0.9 else [0.0, 1.0, 0.0])
    position = look_at + extent * (0.9 * up + 0.6 * side / np.linalg.norm(side))
    server.initial_camera.look_at = tuple(float(v) for v in look_at)
    server.initial_camera.position = tuple(float(v) for v in position)
    server.initial_camera.up = tuple(float(v) for v in up)


def _add_queries(server: Any, scene: Scene, eval_dir: str | os.PathLike[str], scale: float,
                 record: ViewerScene) -> None:
    """The evaluation's queries at their GT and estimated poses, clickable."""
    rows, radius = query_rows(eval_dir)
    frames = {f.name: f for f in scene.frames}
    t_bad = 0.05 * (radius or 1.0)
    t_err = [r.get("dense_translation_error", r.get("sparse_translation_error")) for r in rows]
    r_err = [r.get("dense_rotation_error_deg", r.get("sparse_rotation_error_deg")) for r in rows]
    colors = error_colors(np.array([np.inf if v is None else v for v in t_err]),
                          np.array([np.inf if v is None else v for v in r_err]), t_bad)
    panel = {"text": server.gui.add_markdown("Click a query frustum."),
             "image": server.gui.add_image(np.zeros((8, 8, 3), np.uint8), label="query")}
    for i, (row, color) in enumerate(zip(rows, colors, strict=True)):
        frame = frames.get(row["name"])
        if frame is None:
            logger.warning("query %s of %s is not in the dataset; skipped", row["name"],
                           eval_dir)
            continue
        gt_name = f"/queries/{i:04d}/gt"
        gt = record.handles[gt_name] = _frustum(server, gt_name, frame.camera,
                                                frame.camera.w2c, GT_COLOR, scale)
        query = {"name": row["name"], "gt_center": np.asarray(gt.position, np.float64),
                 "est_center": None, "color": tuple(int(c) for c in color), "row": row}
        if row.get("pose") is not None:
            w2c = _pose_from7(row["pose"])
            est_name = f"/queries/{i:04d}/estimate"
            handle = _frustum(server, est_name, frame.camera, w2c, query["color"], scale)
            query["est_center"] = np.asarray(handle.position, np.float64)
            seg = np.stack([query["gt_center"], query["est_center"]])[None].astype(np.float32)
            server.scene.add_line_segments(f"/queries/{i:04d}/offset", seg, query["color"],
                                           thickness=0.2 * scale)
            image_path = Path(frame.image_path)
            handle.on_click(lambda _event, q=query, p=image_path:
                            _show_query(server, panel, q, p))
            record.handles[est_name] = handle
        record.queries.append(query)


def map_content(map_dir: str | os.PathLike[str], max_splats: int | None = None
                ) -> tuple[FeatureGaussians, np.ndarray | None, dict[str, Any]]:
    """A map's Gaussians, landmark positions (None without) and ``map.json``; of a chunked
    map (:mod:`stdloc.chunkmap`), every chunk's together (each chunk's ``max_splats /
    chunks`` most opaque, read one chunk at a time) and its first chunk's ``map.json``.
    # [N] Gaussians, [L, 3]"""
    from stdloc.chunkmap import is_chunked_map, read_chunk_plan
    from stdloc.landmarks import load_landmarks
    from stdloc.mapdir import load_map
    from stdloc.mapping.pipeline import LANDMARKS_NPZ

    dirs = [Path(map_dir)]
    if is_chunked_map(map_dir):
        dirs = [Path(map_dir) / c.dir for c in read_chunk_plan(map_dir).chunks]
    per_chunk = None if max_splats is None else max(1, max_splats // len(dirs))
    parts, landmarks, meta = [], [], {}
    for d in dirs:
        loaded = load_map(d)
        g = loaded.gaussians
        if per_chunk is not None and len(g) > per_chunk:
            keep = torch.argsort(g.opacities, descending=True, stable=True)[:per_chunk]
            g = g.select(torch.sort(keep).values)
        parts.append(g)
        meta = meta or loaded.meta
        if (d / LANDMARKS_NPZ).is_file():
            landmarks.append(load_landmarks(d / LANDMARKS_NPZ).positions)
    gaussians = parts[0] if len(parts) == 1 else FeatureGaussians.cat(parts)
    return gaussians, (np.concatenate(landmarks) if landmarks else None), meta


def serve(map_dir: str | os.PathLike[str], data_dir: str | os.PathLike[str] | None = None,
          eval_dir: str | os.PathLike[str] | None = None, *, host: str = "127.0.0.1",
          port: int = 8080, max_splats: int | None = 200_000,
          seconds: float | None = None) -> ViewerScene:
    """Serve the viewer of ``map_dir`` until interrupted (or for ``seconds``).

    ``data_dir`` defaults to the dataset recorded in the map (``map.json``'s ``scene.root``)
    when it still exists.
    """
    try:
        import viser
    except ImportError as exc:
        raise ImportError("stdloc view needs viser: pip install 'stdloc[viewer]'") from exc
    from stdloc.data import load_dataset

    gaussians, landmarks, meta = map_content(map_dir, max_splats)
    if data_dir is None:
        root = (meta.get("scene") or {}).get("root")
        data_dir = root if root and Path(root).is_dir() else None
    scene = load_dataset(data_dir) if data_dir is not None else None
    server = viser.ViserServer(host=host, port=port, verbose=False)
    try:
        record = build_scene(server, gaussians, scene, landmarks=landmarks,
                             eval_dir=eval_dir, max_splats=max_splats)
        logger.info("viewer of %s at http://%s:%d (%d splats, %d mapping cameras, %d "
                    "queries)", map_dir, host, server.get_port(), record.num_splats,
                    len(record.mapping_centers), len(record.queries))
        if seconds is None:
            server.sleep_forever()
        else:
            time.sleep(seconds)
    finally:
        server.stop()
    return record
