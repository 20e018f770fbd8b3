"""``stdloc map --chunks auto|N``: a scene split by camera positions into overlapping chunks,
each an ordinary map, and a routing index over all of them (:mod:`stdloc.chunkmap`).

1. **Plan** (:func:`plan_chunks`). The mapping views' camera centres are clustered by
   k-means (faiss, seeded) into ``N`` groups, ``auto`` giving ``ceil(views /
   views_per_chunk)``. A view belongs to every chunk whose centroid is at most ``overlap``
   times the centroids' typical spacing farther than its nearest centroid, so the views near
   a boundary (a door, a corner) are in both chunks.
2. **Chunks** (:func:`build_chunked_map`). Each chunk's scene (its views and the dataset's
   points seen by one of them) goes through :func:`stdloc.mapping.pipeline.build_map` into
   ``chunks/chunk-NNN``, in sequence, or as Ray tasks (:class:`stdloc.ray_engine.RayEngine`).
   Every chunk's stages write atomically and resume, so an interrupted build continues with
   the chunk it was building; a complete chunk is skipped.
3. **Routing** (:func:`build_routing`). One vocabulary is trained on all chunks' photos and
   each chunk's photos get a VLAD vector in one index (``routing.npz``), PCA-whitened when
   there are enough photos (:mod:`stdloc.retrieval`): a query goes to the chunks whose photos
   it resembles most. The routing settings can change on a resumed build (the routing is
   built last, from the chunks' photos).

Memory and time per chunk do not depend on the scene's size: a chunk's stages see only its
views; the routing index holds 4 KB a whitened photo (``retrieval_dims`` floats), 32 KB an
unwhitened one (``retrieval_words`` x D floats).
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import math
import os
import shutil
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import faiss
import numpy as np
import torch

from stdloc.chunkmap import (
    CHUNKS_DIR,
    CHUNKS_JSON,
    ROUTING_NPZ,
    STATUS_COMPLETE,
    ChunkEntry,
    ChunkPlan,
    RoutingIndex,
    read_chunk_plan,
    save_routing,
    write_chunk_plan,
)
from stdloc.configs import ConfigDict, check_keys, check_override_types, check_values
from stdloc.data.frames import Frame, PointCloud, Scene
from stdloc.geometry import scene_radius
from stdloc.localize.photos import photo_match_counts
from stdloc.mapdir import read_map_json
from stdloc.mapping.pipeline import STAGES, MapConfig, build_map, map_config_from_table
from stdloc.photodb import load_photos
from stdloc.ply import read_ply_means
from stdloc.progress import progress_bar
from stdloc.retrieval import index_photos

__all__ = ["ChunkConfig", "build_chunked_map", "build_from_settings", "build_routing",
           "chunk_config_from_setting", "chunk_scene", "plan_chunks", "views_scene"]

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class ChunkConfig(ConfigDict):
    """How a scene is split into chunks (saved in ``chunks.json``).

    Attributes:
        num_chunks: the number of chunks (None: ``auto``, ``ceil(views / views_per_chunk)``).
        views_per_chunk: ``auto``'s views per chunk before the overlap.
        overlap: a view also belongs to a chunk whose centroid is at most this many times
            the centroids' median nearest-neighbour spacing farther than its own.
        seed: the k-means seed (and the vocabulary's).
        max_depth_ratio: a chunk keeps the points that one of its views sees within this
            many times that view's median depth (views with a depth map; None or ``inf``:
            every point a view sees, the setting before the thinning became the default).
            Through a row of aligned doors a view sees rooms far beyond its own, a few pixels
            each; this leaves most of them to their own chunks. Alone (no
            ``far_point_stride``) it lost a query a chunk on the 10,000-view building:
            verification needs the far rooms a view sees through a door (docs/tuning.md).
        far_point_stride: with ``max_depth_ratio``, every ``far_point_stride``-th of the
            points its views see only beyond the cap is kept too (None: none), so the far
            rooms start thinned rather than missing (3DGS's initial scales grow with the
            spacing). The default (3 and 4): on the whole 10,000-view building the chunks
            peaked 5-21 % lower (at most 1,598 MiB, against 1,936 uncapped), the queries got
            the same poses (34 of 40 identical) and one of 40 failed verification
            (docs/tuning.md, "The whole building with far points thinned").
        retrieval_words: visual words of the routing index's vocabulary.
        retrieval_dims: the dimensions the routing's VLAD vectors are PCA-whitened to, with
            at least :data:`~stdloc.retrieval.WHITENING_PHOTOS_PER_DIM` routed photos a
            dimension (fewer keep the raw vectors); None: never. On the 10,000-view
            building's 13,028 routed photos, 100 held-out queries found a photo that sees
            them well (70 % of the best nearby photo's matches) among the 20 shortlisted
            for 60 % with 32 raw words, 81 % with 128 raw words and 100 % with 128 words
            whitened to 1,024 (docs/tuning.md, "Routing at 10,000 views").
    """

    num_chunks: int | None = None
    views_per_chunk: int = 250
    overlap: float = 0.25
    seed: int = 0
    max_depth_ratio: float | None = 3.0
    far_point_stride: int | None = 4
    retrieval_words: int = 128
    retrieval_dims: int | None = 1024

    #: the fields the routing alone reads: a resumed build may change them
    ROUTING_FIELDS: ClassVar[tuple[str, ...]] = ("retrieval_words", "retrieval_dims")
    #: what a plan written before a field existed was built with, where that is not the
    #: field's default now
    BEFORE_FIELD: ClassVar[dict[str, Any]] = {"max_depth_ratio": None,
                                              "far_point_stride": None}

    def __post_init__(self) -> None:
        check_values(self, {
            "num_chunks": (self.num_chunks is None or self.num_chunks >= 1, "None or >= 1"),
            "views_per_chunk": (self.views_per_chunk >= 1, ">= 1"),
            "overlap": (self.overlap >= 0, ">= 0"),
            "max_depth_ratio": (self.max_depth_ratio is None or self.max_depth_ratio > 0,
                                "None or > 0"),
            "far_point_stride": (self.far_point_stride is None or self.far_point_stride >= 1,
                                 "None or >= 1"),
            "retrieval_words": (self.retrieval_words >= 1, ">= 1"),
            "retrieval_dims": (self.retrieval_dims is None or self.retrieval_dims >= 1,
                               "None or >= 1")})

    def split(self) -> dict[str, Any]:
        """The fields that decide the chunks (all but :attr:`ROUTING_FIELDS`), as saved."""
        return {k: v for k, v in self.to_dict().items() if k not in self.ROUTING_FIELDS}

    def chunks_for(self, num_views: int) -> int:
        """The number of chunks of a scene with ``num_views`` mapping views."""
        n = self.num_chunks or math.ceil(num_views / self.views_per_chunk)
        return max(1, min(n, num_views))


def camera_centres(frames: list[Frame]) -> np.ndarray:
    """The frames' camera centres in world coordinates. # [V, 3]"""
    w2c = np.stack([f.camera.w2c for f in frames])  # [V, 4, 4]
    return -np.einsum("vji,vj->vi", w2c[:, :3, :3], w2c[:, :3, 3])


def _kmeans(points: np.ndarray, k: int, seed: int) -> np.ndarray:
    """k-means centroids of ``points`` # [V, 3] (faiss, 5 restarts), sorted by x, y, z so
    the chunks' order does not depend on faiss' numbering. # [k, 3]"""
    if k == 1:
        return points.mean(axis=0, keepdims=True)
    kmeans = faiss.Kmeans(3, k, niter=50, nredo=5, seed=seed, verbose=False,
                          min_points_per_centroid=1, max_points_per_centroid=1 << 20)
    kmeans.train(np.ascontiguousarray(points, dtype=np.float32))
    centroids = kmeans.centroids.astype(np.float64)
    return centroids[np.lexsort(np.round(centroids, 6).T[::-1])]


def plan_chunks(frames: list[Frame], config: ChunkConfig, settings: Mapping[str, Any],
                preprocess: tuple[str, ...] = ()) -> ChunkPlan:
    """The chunks of the mapping ``frames`` (module docstring, step 1).

    Raises:
        ValueError: no frames.
    """
    if not frames:
        raise ValueError("plan_chunks: the scene has no mapping views")
    centres = camera_centres(frames)  # [V, 3]
    k = config.chunks_for(len(frames))
    centroids = _kmeans(centres, k, config.seed)  # [k, 3]
    dist = np.linalg.norm(centres[:, None] - centroids[None], axis=2)  # [V, k]
    own = np.argmin(dist, axis=1)  # [V]
    spacing = 0.0
    if k > 1:
        between = np.linalg.norm(centroids[:, None] - centroids[None], axis=2)  # [k, k]
        np.fill_diagonal(between, np.inf)
        spacing = float(np.median(between.min(axis=1)))
    member = dist <= dist.min(axis=1, keepdims=True) + config.overlap * spacing  # [V, k]
    chunks = []
    for c in range(k):
        core = np.nonzero(own == c)[0]
        if len(core) == 0:  # k-means left a centroid without views: no chunk
            continue
        extra = np.nonzero(member[:, c] & (own != c))[0]
        names = tuple(frames[i].name for i in core) + tuple(frames[i].name for i in extra)
        chunks.append(ChunkEntry(f"chunk-{len(chunks):03d}",
                                 tuple(float(x) for x in centres[core].mean(axis=0)), names,
                                 len(core)))
    logger.info("%d mapping views in %d chunks of %d-%d views (%d with the overlap)",
                len(frames), len(chunks), min(c.core_views for c in chunks),
                max(c.core_views for c in chunks), sum(len(c.views) for c in chunks))
    return ChunkPlan(tuple(chunks), config.to_dict(), dict(settings), tuple(preprocess))


#: A point is hidden from a view with a depth map when it lies more than this share beyond the
#: largest depth of its 3x3 pixel neighbourhood.
DEPTH_TOLERANCE = 0.05


def _depth_limit(frame: Frame) -> np.ndarray | None:
    """The farthest camera z a point may have at each pixel and still be seen by ``frame``:
    its depth map's 3x3 maximum, widened by :data:`DEPTH_TOLERANCE`, with ``inf`` where the
    depth is missing (0 or not finite). None without a depth map. # [H, W] float32"""
    if frame.depth_path is None:
        return None
    depth = np.load(frame.depth_path).astype(np.float32)
    if depth.shape != (frame.camera.height, frame.camera.width):
        raise ValueError(f"{frame.depth_path}: depth map of {depth.shape[1]}x{depth.shape[0]}, "
                         f"expected the image's {frame.camera.width}x{frame.camera.height}")
    depth = np.where(np.isfinite(depth) & (depth > 0), depth, np.inf)
    padded = np.pad(depth, 1, mode="edge")
    h, w = depth.shape
    local = np.max([padded[dy:dy + h, dx:dx + w] for dy in range(3) for dx in range(3)], axis=0)
    return local * (1.0 + DEPTH_TOLERANCE)


#: :class:`_PointGrid`'s cells: this many along the point cloud's longest side.
GRID_CELLS = 128


class _PointGrid:
    """A point cloud (at least one point) bucketed into cubic cells, to find the points a
    camera may see without testing them all (:meth:`candidates`)."""

    def __init__(self, xyz: np.ndarray) -> None:
        lo = xyz.min(axis=0)  # [3]
        self.cell = max(float(np.max(np.ptp(xyz, axis=0))) / GRID_CELLS, 1e-9)
        ijk = np.floor((xyz - lo) / self.cell).astype(np.int64)  # [N, 3]
        shape = tuple(ijk.max(axis=0) + 1)
        key = np.ravel_multi_index(ijk.T, shape)  # [N]
        self.order = np.argsort(key, kind="stable")  # [N] the points, cell by cell
        cells, self.starts, self.counts = np.unique(key[self.order], return_index=True,
                                                    return_counts=True)  # [C]
        self.centres = lo + (np.stack(np.unravel_index(cells, shape), 1) + 0.5) * self.cell
        self.radius = self.cell * math.sqrt(3.0) / 2.0 * (1.0 + 1e-6) + 1e-9

    def candidates(self, frame: Frame, reach: float) -> np.ndarray:
        """The points of every cell that may meet ``frame``'s view frustum within ``reach``
        of its centre: each cell's bounding sphere is tested against the image's four side
        planes, the image plane and the reach, so no point the frame sees is left out.
        # [M] int64, indices into the point cloud"""
        cam = frame.camera
        K = np.asarray(cam.K)
        fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
        planes = np.array([[fx, 0.0, cx], [-fx, 0.0, cam.width - cx],
                           [0.0, fy, cy], [0.0, -fy, cam.height - cy]])  # [4, 3] inward
        planes /= np.linalg.norm(planes, axis=1, keepdims=True)
        pc = self.centres @ cam.w2c[:3, :3].T + cam.w2c[:3, 3]  # [C, 3]
        r = self.radius
        near = ((pc @ planes.T).min(axis=1) >= -r) & (pc[:, 2] >= -r) & (
            np.linalg.norm(pc, axis=1) <= reach + r)  # [C]
        starts, counts = self.starts[near], self.counts[near]
        offsets = np.repeat(starts - np.cumsum(counts) + counts, counts)  # [M]
        return self.order[offsets + np.arange(len(offsets))]


def _points_seen(points: PointCloud, frames: list[Frame],
                 max_depth_ratio: float | None = None,
                 far_stride: int | None = None) -> PointCloud:
    """The points at least one of ``frames`` sees: in front of the camera, inside its image
    and, for a frame with a depth map, not behind the surface its depth map shows there, nor
    farther than ``max_depth_ratio`` times its median depth (:class:`ChunkConfig`); with
    ``far_stride``, also every ``far_stride``-th point (by index) seen only beyond that.

    Without the depth test a chunk would take every point its views' frusta reach through the
    walls, which in a building is most of the building. Each frame tests only the points of
    the grid cells its frustum meets within its reach (:func:`_reach`), so a chunk's cost
    follows its own part of the scene, not the whole scene's points, and of those only the
    points no earlier frame has seen. With ``far_stride`` only the points it keeps (every
    ``far_stride``-th) are tested beyond the cap, on a grid of their own."""
    xyz = points.xyz  # [N, 3]
    if len(xyz) == 0:
        return points
    seen = np.zeros(len(xyz), dtype=bool)  # [N] within the cap
    grid = _PointGrid(xyz)
    thin = far_stride is not None and _capped(max_depth_ratio)
    if thin:
        far_xyz = xyz[::far_stride]  # [N / far_stride, 3]
        far_seen = np.zeros(len(far_xyz), dtype=bool)  # at any depth
        far_grid = _PointGrid(far_xyz)
    for f in frames:
        limit = _depth_limit(f)  # [H, W] or None, read once a frame
        _mark_seen(seen, grid, xyz, f, limit, _depth_cap(limit, max_depth_ratio))
        if thin:
            _mark_seen(far_seen, far_grid, far_xyz, f, limit)
    if thin:
        seen[::far_stride] |= far_seen
    return PointCloud(xyz[seen], points.rgb[seen])


def _mark_seen(seen: np.ndarray, grid: _PointGrid, xyz: np.ndarray, frame: Frame,
               limit: np.ndarray | None, cap: float = math.inf) -> None:
    """Set ``seen`` # [N] for the points ``xyz`` # [N, 3] (bucketed in ``grid``) that
    ``frame`` sees at a camera z of at most ``cap``; points already seen are not tested."""
    near = grid.candidates(frame, _reach(frame, limit, cap))  # [M]
    idx = near[~seen[near]]
    seen[_visible(xyz[idx], frame, limit, idx, cap)] = True


def _depth_cap(limit: np.ndarray | None, ratio: float | None) -> float:
    """The farthest camera z a view keeps a point at: ``ratio`` times the median of its
    depth ``limit``'s finite values (``inf`` without a ratio, a depth map or a finite
    depth)."""
    if not _capped(ratio) or limit is None:
        return math.inf
    finite = limit[np.isfinite(limit)]
    return float(ratio * np.median(finite)) if len(finite) else math.inf


def _capped(ratio: float | None) -> bool:
    """Whether a ``max_depth_ratio`` caps anything (None and ``inf`` do not)."""
    return ratio is not None and math.isfinite(ratio)


def _reach(frame: Frame, limit: np.ndarray | None, cap: float = math.inf) -> float:
    """How far from ``frame``'s camera centre a point it sees can lie: its depth ``limit``'s
    largest value (at most ``cap``) times the image's longest corner ray per unit of depth
    (``inf`` without a depth map, or with pixels of no depth and no cap)."""
    if limit is None:
        return math.inf
    cam = frame.camera
    K = np.asarray(cam.K)
    u = (np.array([0.0, cam.width]) - K[0, 2]) / K[0, 0]  # [2]
    v = (np.array([0.0, cam.height]) - K[1, 2]) / K[1, 1]  # [2]
    deepest = min(float(np.max(limit)), cap)
    return deepest * math.sqrt(1.0 + float(np.max(u ** 2) + np.max(v ** 2)))


def _visible(xyz: np.ndarray, frame: Frame, limit: np.ndarray | None,
             idx: np.ndarray, cap: float = math.inf) -> np.ndarray:
    """The entries of ``idx`` # [M] whose points ``xyz`` # [M, 3] ``frame`` sees (in front,
    inside the image, within its depth ``limit`` # [H, W] when it has one, at a camera z of
    at most ``cap``). # [S]"""
    cam = frame.camera
    pc = xyz @ cam.w2c[:3, :3].T + cam.w2c[:3, 3]  # [M, 3]
    z = pc[:, 2]
    front = z > 1e-6
    idx, pc, z = idx[front], pc[front], z[front]
    K = np.asarray(cam.K)
    u = np.floor(pc[:, 0] / z * K[0, 0] + K[0, 2]).astype(np.int64)
    v = np.floor(pc[:, 1] / z * K[1, 1] + K[1, 2]).astype(np.int64)
    inside = (u >= 0) & (u < cam.width) & (v >= 0) & (v < cam.height)
    idx, u, v, z = idx[inside], u[inside], v[inside], z[inside]
    if limit is not None:
        keep = z <= limit[v, u]
        idx, z = idx[keep], z[keep]
    return idx[z <= cap] if math.isfinite(cap) else idx


def chunk_scene(scene: Scene, chunk: ChunkEntry, max_depth_ratio: float | None = None,
                far_stride: int | None = None) -> Scene:
    """The scene of one chunk: its mapping views (no queries) and the dataset's points that
    one of them sees (None without points; ``max_depth_ratio``, ``far_stride``:
    :class:`ChunkConfig`'s ``max_depth_ratio``, ``far_point_stride``)."""
    by_name = {f.name: f for f in scene.split("train")}
    missing = [n for n in chunk.views if n not in by_name]
    if missing:
        raise ValueError(f"{chunk.name}: the scene has no mapping views {missing[:5]}; the "
                         "chunked map was planned from another scene (use --force)")
    return views_scene(scene, [by_name[n] for n in chunk.views], max_depth_ratio, far_stride)


def views_scene(scene: Scene, frames: list[Frame], max_depth_ratio: float | None = None,
                far_stride: int | None = None) -> Scene:
    """A scene of ``frames`` (mapping views of ``scene``) and the points one of them sees
    (``max_depth_ratio``, ``far_stride``: as :func:`chunk_scene`)."""
    points = (None if scene.points is None
              else _points_seen(scene.points, frames, max_depth_ratio, far_stride))
    return Scene(scene.root, frames, points, dict(scene.info))


def _chunk_complete(chunk_dir: Path, stages: tuple[str, ...]) -> bool:
    """Every one of ``stages`` (the enabled ones) is complete in the chunk's map.json."""
    try:
        records = read_map_json(chunk_dir)["stages"]
    except ValueError:
        return False
    return all(records.get(s, {}).get("status") == STATUS_COMPLETE for s in stages)


def _build_chunk(scene: Scene, chunk: ChunkEntry, map_dir: Path, config: MapConfig,
                 stages: tuple[str, ...], device: str, settings: Mapping[str, Any],
                 progress: bool, max_depth_ratio: float | None = None,
                 far_stride: int | None = None) -> str:
    """One chunk's map (a Ray task's body, or one step of the sequential loop)."""
    t0 = time.perf_counter()
    build_map(chunk_scene(scene, chunk, max_depth_ratio, far_stride), map_dir / chunk.dir,
              config, stages=stages, progress=progress, device=device, settings=settings)
    logger.info("%s: %d views mapped in %.1f s", chunk.name, len(chunk.views),
                time.perf_counter() - t0)
    return chunk.name


def build_routing(map_dir: Path, plan: ChunkPlan, num_words: int, seed: int = 0,
                  whitened_dims: int | None = None) -> RoutingIndex:
    """The routing index of a chunked map's built chunks (module docstring, step 3;
    :func:`stdloc.retrieval.index_photos`): one chunk's memory-mapped ``photos.npz`` open at
    a time, its photos read one by one.

    Raises:
        ValueError: no chunk's photos hold a keypoint.
    """

    def chunks():
        for c in plan.chunks:
            yield load_photos(map_dir / c.dir / "photos.npz")  # closed when the next opens

    def photos():
        for db in chunks():
            for f in range(len(db)):
                yield db.retrieval_descriptors(f).numpy()

    sizes, longest, matches = [], 0, []
    for db in chunks():
        sizes.append(len(db))
        longest = max(longest, db.longest_edge)
        matches.append(photo_match_counts(db))
    index = index_photos(photos, sum(sizes), num_words, seed, whitened_dims)
    if index is None:
        raise ValueError(f"{map_dir}: the chunks' photos hold no keypoints to route by")
    chunk = np.concatenate([np.full(n, i, np.int64) for i, n in enumerate(sizes)])
    photo = np.concatenate([np.arange(n, dtype=np.int64) for n in sizes])
    return RoutingIndex(index, chunk, photo, longest, float(np.median(np.concatenate(matches))))


def _scene_radius(map_dir: Path, plan: ChunkPlan) -> float:
    """:func:`stdloc.geometry.scene_radius` of the core chunks' Gaussian means together
    (every fourth Gaussian of each chunk, read without the Gaussians' other properties)."""
    means = [read_ply_means(map_dir / c.dir / "gaussians.ply", step=4) for c in plan.chunks]
    return scene_radius(np.concatenate(means))


def build_chunked_map(scene: Scene, map_dir: str | os.PathLike[str], config: MapConfig,
                      chunks: ChunkConfig = ChunkConfig(), *,
                      stages: tuple[str, ...] = STAGES, progress: bool = True,
                      device: torch.device | str = "cpu", force: bool = False,
                      settings: Mapping[str, Any] | None = None, engine: Any = None) -> Path:
    """Build (or resume) a chunked map of ``scene`` (module docstring).

    Args:
        scene: posed frames and SfM points.
        map_dir: the chunked map directory.
        config: every chunk's mapping config; its ``photos`` stage must be enabled (the
            routing index is built from the chunks' photos).
        chunks: the split.
        stages: the stages each chunk runs; the chunked map is complete (and routable) only
            with all of them.
        progress: show progress bars (chunks in sequence only).
        device: where each chunk trains.
        force: rebuild from scratch (the plan and every chunk).
        settings: the mapping-settings table ``config`` came from (recorded with each chunk).
        engine: a :class:`~stdloc.ray_engine.RayEngine` to build the chunks as parallel Ray
            tasks (None: in sequence, in this process).

    Returns:
        ``map_dir`` as a :class:`~pathlib.Path`.

    Raises:
        ValueError: the photos stage disabled, or ``map_dir`` holds an ordinary map or a
            chunked map of another plan (unless ``force``).
    """
    if not config.photos.enabled:
        raise ValueError("a chunked map needs the photos stage (its routing index is built "
                         "from the chunks' photos); leave photos.enabled on")
    map_dir = Path(map_dir)
    if (map_dir / "map.json").is_file() and not force:
        raise ValueError(f"{map_dir} holds an ordinary map; choose another folder for a "
                         "chunked map, or --force to replace it")
    preprocess = tuple(scene.info.get("preprocess", []) or ())
    settings = dict(settings or {})
    plan = plan_chunks(scene.split("train"), chunks, settings, preprocess)
    plan = _resumable(map_dir, plan, force)
    write_chunk_plan(map_dir, plan)
    required = tuple(s for s in stages if s != "detector" or config.detector.enabled)
    todo = [c for c in plan.chunks if not _chunk_complete(map_dir / c.dir, required)]
    logger.info("%s: %d of %d chunks to build", map_dir, len(todo), len(plan.chunks))
    job = functools.partial(_build_chunk, scene, map_dir=map_dir, config=config,
                            stages=stages, device=str(device), settings=settings,
                            max_depth_ratio=chunks.max_depth_ratio,
                            far_stride=chunks.far_point_stride)
    if engine is not None and todo:
        engine.run_jobs([functools.partial(job, chunk=c, progress=False) for c in todo])
    else:
        for c in progress_bar(todo, desc="chunks", unit="chunk", disable=not progress):
            job(chunk=c, progress=progress)
    if tuple(stages) != STAGES:
        logger.info("%s: chunks built up to %s; rerun with every stage to route queries",
                    map_dir, stages[-1])
        return map_dir
    routing = build_routing(map_dir, plan, chunks.retrieval_words, chunks.seed,
                            chunks.retrieval_dims)
    save_routing(routing, map_dir / ROUTING_NPZ)
    plan = ChunkPlan(plan.chunks, plan.config, plan.settings, plan.preprocess, STATUS_COMPLETE,
                     _scene_radius(map_dir, plan))
    write_chunk_plan(map_dir, plan)
    logger.info("chunked map %s: %d chunks, %d photos routed", map_dir, len(plan.chunks),
                len(routing.chunk))
    return map_dir


def _split_only(plan: ChunkPlan) -> ChunkPlan:
    """``plan`` without the routing's settings (:attr:`ChunkConfig.ROUTING_FIELDS`, in its
    config and in a ``chunks`` table of its mapping settings), an older plan's missing
    fields filled with what it was built with (:attr:`ChunkConfig.BEFORE_FIELD`, else
    their defaults): what decides its chunks."""
    settings = dict(plan.settings)
    if isinstance(settings.get("chunks"), Mapping):
        settings["chunks"] = {k: v for k, v in settings["chunks"].items()
                              if k not in ChunkConfig.ROUTING_FIELDS}
    config = {**ChunkConfig.BEFORE_FIELD, **plan.config}
    return dataclasses.replace(plan, config=ChunkConfig.from_dict(config).split(),
                               settings=settings)


def _resumable(map_dir: Path, plan: ChunkPlan, force: bool) -> ChunkPlan:
    """``plan``, after checking that ``map_dir`` holds no other plan (or clearing it with
    ``force``)."""
    if not (map_dir / CHUNKS_JSON).is_file():
        return plan
    if force:
        (map_dir / CHUNKS_JSON).unlink()
        (map_dir / ROUTING_NPZ).unlink(missing_ok=True)
        shutil.rmtree(map_dir / CHUNKS_DIR, ignore_errors=True)
        return plan
    old = read_chunk_plan(map_dir, complete=False)
    if not _split_only(old).same_plan(_split_only(plan)):
        raise ValueError(f"{map_dir / CHUNKS_JSON} holds another plan (other views, chunk "
                         "settings or mapping settings); use --force to rebuild it")
    return plan



def chunk_config_from_setting(value: Any) -> ChunkConfig | None:
    """The :class:`ChunkConfig` of a mapping-settings table's ``chunks`` key: absent, 0 or
    False (None: one map), ``"auto"``, a number of chunks, or a table of ChunkConfig fields.

    Raises:
        ValueError: any other value, or a table key that is no field (naming them).
    """
    if value is None or value is False or value == 0:
        return None
    if value == "auto" or value is True:
        return ChunkConfig()
    if isinstance(value, int) and value >= 1:
        return ChunkConfig(num_chunks=value)
    if isinstance(value, Mapping):
        check_keys(ChunkConfig, value, "chunks setting")
        check_override_types(ChunkConfig(), {k: v for k, v in value.items()
                                             if v is not None}, "chunks setting")
        return ChunkConfig.from_dict(value)
    raise ValueError(f"mapping setting 'chunks': expected \"auto\", a number of chunks >= 1 or "
                     f"a table of ChunkConfig fields, got {value!r}")


def build_from_settings(scene: Scene, map_dir: str | os.PathLike[str],
                        settings: Mapping[str, Any], *, stages: tuple[str, ...] = STAGES,
                        progress: bool = True, device: torch.device | str = "cpu",
                        force: bool = False, engine: Any = None) -> Path:
    """The map of a mapping-settings table: chunked (:func:`build_chunked_map`) when it has a
    ``chunks`` setting, else one :func:`~stdloc.mapping.pipeline.build_map`."""
    config = map_config_from_table(settings)
    chunks = chunk_config_from_setting(settings.get("chunks"))
    if chunks is None:
        return build_map(scene, map_dir, config, stages=stages, progress=progress,
                         device=device, force=force, settings=settings)
    return build_chunked_map(scene, map_dir, config, chunks, stages=stages, progress=progress,
                             device=device, force=force, settings=settings, engine=engine)
