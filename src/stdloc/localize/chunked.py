"""Localizing against a chunked map (:mod:`stdloc.chunkmap`) as against one map.

:class:`ChunkedLocalizer` holds the routing index and one feature extractor; the chunks'
localizers (:class:`~stdloc.localize.Localizer`, each an ordinary map) are loaded on first
use and at most :attr:`RoutingConfig.max_loaded` stay in memory, so its memory does not grow
with the number of chunks. For one query:

1. **Routing.** The query's keypoints are described at the photos' resolution and its VLAD
   vector searched in the routing index for the :attr:`RoutingConfig.shortlist` nearest
   photos of all chunks; each of them is ranked by its mutual nearest neighbours with the
   query (:func:`~stdloc.localize.photos.match_counts`, as the photo refinement ranks its
   photos), and a chunk scores its best photo's count. Chunks of equal score (a photo in
   the overlap of two scores both alike) go first to the chunk whose own views (not its
   overlap) hold its best photo: that chunk maps the photo's surroundings whole. In tracking
   mode the chunks are
   ranked by the distance of their centres to the prior's camera centre instead.
   A query whose best photo has fewer matches than :attr:`RoutingConfig.min_match_ratio` of
   the photos' own typical count (uniform noise, a lens cap) fails here, at the routing's
   cost.
2. **Localization** in the best chunk, then in the next ones (at most
   :attr:`RoutingConfig.max_chunks`, and only those scoring at least
   :attr:`RoutingConfig.min_score_ratio` of the best and
   :attr:`RoutingConfig.retry_match_ratio` of the typical count), until a chunk verifies a
   pose. The routing's keypoints at the photos' resolution are handed to the chunk's photo
   refinement, which does not detect them again, and so is its ranking of the chunk's
   photos (:attr:`RoutingConfig.photos_first`): the chunk refines from those photos, then
   from the photos nearest that pose, and runs its sparse stage only if verification does not
   accept the result, and only where the chunk's score reaches
   :attr:`RoutingConfig.retry_match_ratio` of the typical count. Below it, the photo
   refinement from the routed photos runs on the chunk's memory-mapped photos before the
   chunk is loaded, and the chunk is loaded (to verify that pose) only if it gives one: a
   junk image that passes the gate costs the routing and one photo refinement, and loads no
   chunk's Gaussians. The result names its chunk
   (:attr:`LocalizationResult.chunk`); on failure it is the first chunk's, with every tried
   chunk in its reason.

:func:`open_localizer` opens either kind of map; ``stdloc localize``, ``evaluate``, ``serve``
and ``bench`` go through it.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from stdloc.cameras import Camera
from stdloc.chunkmap import ROUTING_NPZ, ChunkPlan, is_chunked_map, load_routing, read_chunk_plan
from stdloc.features import DenseExtractor, create_extractor, extractor_named
from stdloc.features.keypoints import SparseFeatures, detect_and_describe, keypoint_budget
from stdloc.localize.cancel import StopCheck, check_stop
from stdloc.localize.config import LocalizerConfig
from stdloc.localize.localizer import Localizer
from stdloc.localize.photos import (
    MatchMemo,
    PhotoConfig,
    PhotoResult,
    match_counts,
    photo_camera,
    refine_with_photos,
)
from stdloc.localize.query import (
    QUERY_PREPROCESSING,
    LocalizationInputError,
    RoutedQuery,
    as_image,
    check_camera,
    checked_prior,
    preprocess_query,
    routed_photos_failed,
)
from stdloc.localize.result import LocalizationResult
from stdloc.localize.timing import TIMING_KEYS
from stdloc.mapdir import LoadedMap, read_map_json
from stdloc.photodb import PHOTOS_NPZ, PhotoDatabase, load_photos
from stdloc.tensor_ops import resize_image

__all__ = ["ChunkedLocalizer", "open_localizer"]

logger = logging.getLogger(__name__)


def open_localizer(map_dir: str | os.PathLike[str],
                   config: LocalizerConfig = LocalizerConfig(), *,
                   device: torch.device | str = "cpu") -> Localizer | ChunkedLocalizer:
    """The localizer of a map directory: a :class:`ChunkedLocalizer` for a chunked map, else
    :meth:`Localizer.from_map`.

    Raises:
        MapFormatError: the map (or a chunked map's plan or routing index) is incomplete or
            inconsistent.
    """
    if is_chunked_map(map_dir):
        return ChunkedLocalizer.from_map(map_dir, config, device=device)
    return Localizer.from_map(map_dir, config, device=device)


class ChunkedLocalizer:
    """A chunked map, localizing like :class:`~stdloc.localize.Localizer` (module docstring).

    Build it with :meth:`from_map`.
    """

    def __init__(self, map_dir: Path, plan: ChunkPlan, routing, extractor: DenseExtractor,
                 config: LocalizerConfig, device: torch.device | str = "cpu",
                 photo_extractor: DenseExtractor | None = None) -> None:
        self.map_dir = Path(map_dir)
        self.plan = plan
        self.routing = routing
        self.extractor = extractor
        #: the photos' keypoint extractor (routing, the chunks' photo refinement)
        self.photo_extractor = photo_extractor or extractor
        self.config = config
        self.device = torch.device(device)
        self.preprocess = tuple(p for p in plan.preprocess if p in QUERY_PREPROCESSING)
        self._loaded: OrderedDict[int, Localizer] = OrderedDict()
        self._photo_dbs: dict[int, PhotoDatabase] = {}
        #: guards the two caches: a service localizes on several threads at once
        self._lock = threading.Lock()
        first = read_map_json(self.map_dir / plan.chunks[0].dir)
        #: the chunks' working resolution (all are built with the same settings)
        self.map_longest_edge = first["stages"]["gaussians"]["config"].get("longest_edge")
        #: each chunk's Gaussians and landmarks
        self._counts = [_chunk_counts(self.map_dir / c.dir) for c in plan.chunks]
        #: each chunk's own views (not its overlap), by name
        self._core = [frozenset(c.views[:c.core_views]) for c in plan.chunks]

    @classmethod
    def from_map(cls, map_dir: str | os.PathLike[str],
                 config: LocalizerConfig = LocalizerConfig(), *,
                 device: torch.device | str = "cpu") -> ChunkedLocalizer:
        """Open a complete chunked map: its plan, its routing index and the extractor (the
        chunks load when first routed to).

        Raises:
            MapFormatError: ``chunks.json`` or ``routing.npz`` missing, incomplete or
                inconsistent, or a chunk's ``map.json`` missing.
        """
        map_dir = Path(map_dir)
        plan = read_chunk_plan(map_dir)
        routing = load_routing(map_dir / ROUTING_NPZ, len(plan.chunks))
        first = LoadedMap(map_dir / plan.chunks[0].dir,
                          read_map_json(map_dir / plan.chunks[0].dir), None)
        extractor = create_extractor(first.extractor_name, device=device)
        photo_extractor = extractor_named(first.photo_extractor_name, extractor, device=device)
        logger.info("chunked map %s: %d chunks, %d routed photos", map_dir, len(plan.chunks),
                    len(routing.chunk))
        return cls(map_dir, plan, routing, extractor, config, device, photo_extractor)

    # -- what callers read of a localizer ------------------------------------------------------

    @property
    def photos_enabled(self) -> bool:
        """The photo refinement runs (every chunk has photos)."""
        return self.config.photos is not None

    @property
    def dense_enabled(self) -> bool:
        """The dense stage runs (:attr:`LocalizerConfig.dense_enabled`)."""
        return self.config.dense_enabled

    @property
    def can_track(self) -> bool:
        """Tracking mode is available (:meth:`LocalizerConfig.can_track`)."""
        return self.config.can_track(self.photos_enabled)

    @property
    def num_chunks(self) -> int:
        return len(self.plan.chunks)

    @property
    def num_gaussians(self) -> int:
        """The chunks' Feature Gaussians together."""
        return sum(g for g, _ in self._counts)

    @property
    def num_landmarks(self) -> int:
        """The chunks' landmarks together."""
        return sum(n for _, n in self._counts)

    @property
    def feature_dim(self) -> int:
        return int(self.extractor.descriptor_dim)

    @property
    def scene_radius(self) -> float:
        """The scale of the relative recalls, of all chunks (recorded in ``chunks.json``)."""
        return float(self.plan.scene_radius or 1.0)

    @property
    def loaded_chunks(self) -> list[str]:
        """The chunks in memory, least recently used first."""
        return [self.plan.chunks[i].name for i in self._loaded]

    def chunk(self, i: int) -> Localizer:
        """Chunk ``i``'s localizer (loaded now if it is not in memory). A chunk dropped from
        the cache stays alive for the queries still using it."""
        with self._lock:
            if i in self._loaded:
                self._loaded.move_to_end(i)
                return self._loaded[i]
            entry = self.plan.chunks[i]
            localizer = Localizer.from_map(self.map_dir / entry.dir, self.config,
                                           device=self.device, extractor=self.extractor,
                                           photo_extractor=self.photo_extractor)
            if localizer.match_scale is None:  # a chunk built before the photos stored it
                localizer.match_scale = self.routing.match_scale or None
            self._loaded[i] = localizer
            while len(self._loaded) > self.config.routing.max_loaded:
                dropped, _ = self._loaded.popitem(last=False)
                logger.debug("chunk %s dropped from memory", self.plan.chunks[dropped].name)
            return localizer

    def localizer_for(self, result: LocalizationResult) -> Localizer:
        """The chunk localizer that made ``result`` (the first chunk without a name)."""
        names = [c.name for c in self.plan.chunks]
        return self.chunk(names.index(result.chunk) if result.chunk in names else 0)

    def warm_up(self) -> float:
        """:meth:`Localizer.warm_up` of the first chunk (the kernels and allocators are
        shared by all). Returns the seconds it took."""
        return self.chunk(0).warm_up()

    # -- routing -------------------------------------------------------------------------------

    def route(self, image: torch.Tensor, camera: Camera) -> Routing:
        """The chunks to try for ``image`` # [H, W, 3] (preprocessed), best first, with
        every chunk's score and its shortlisted photos ranked (module docstring, step 1),
        and the query's keypoints at the photos' resolution, which the chunks' photo
        refinement reuses."""
        pcfg = self.config.photos or PhotoConfig()
        cam = camera.with_longest_edge(self.routing.longest_edge or max(camera.width,
                                                                        camera.height))
        query = detect_and_describe(self.photo_extractor,
                                    resize_image(image, cam.width, cam.height),
                                    pcfg.max_keypoints, pcfg.nms_radius,
                                    budget=keypoint_budget(pcfg.strong_score,
                                                           pcfg.strong_max_keypoints))
        entries, _ = self.routing.index.search(query.descriptors.numpy(),
                                               self.config.routing.shortlist)
        scores = np.zeros(self.num_chunks, dtype=np.float64)
        own = np.zeros(self.num_chunks, dtype=bool)  # its best photo is one of its own views
        photos: dict[int, np.ndarray] = {}
        for c in np.unique(self.routing.chunk[entries]):
            db = self._photos(int(c))
            shortlisted = self.routing.photo[entries[self.routing.chunk[entries] == c]]
            counts = match_counts(db, query.descriptors, shortlisted, pcfg.min_similarity)
            scores[c] = counts.max()
            own[c] = any(db.names[f] in self._core[c]
                         for f in shortlisted[counts == counts.max()])
            photos[int(c)] = shortlisted[np.argsort(-counts, kind="stable")]
        return Routing(self._ranked(scores, own), scores, photos, query)

    def _photos(self, i: int) -> PhotoDatabase:
        """Chunk ``i``'s photos (memory-mapped; opened once)."""
        with self._lock:
            if i not in self._photo_dbs:
                self._photo_dbs[i] = load_photos(self.map_dir / self.plan.chunks[i].dir
                                                 / PHOTOS_NPZ)
            return self._photo_dbs[i]

    def _sees_well(self, score: float | np.ndarray) -> bool | np.ndarray:
        """A chunk's photos see the query well: its score reaches
        :attr:`RoutingConfig.retry_match_ratio` of the photos' typical count."""
        return score >= self.config.routing.retry_match_ratio * self.routing.match_scale

    def _ranked(self, scores: np.ndarray, own: np.ndarray) -> np.ndarray:
        """The chunks to try by score # [K], a chunk holding its best photo among its own
        views # [K] bool first among equal scores (module docstring, steps 1 and 2). # [k']"""
        rcfg = self.config.routing
        order = np.lexsort((~own, -scores))[:rcfg.max_chunks]
        later = ((scores[order] >= rcfg.min_score_ratio * scores[order[0]])
                 & self._sees_well(scores[order]))
        return order[later | (order == order[0])]

    def _by_prior(self, prior: np.ndarray) -> np.ndarray:
        """The chunks nearest a tracking prior's camera centre, nearest first. # [k']"""
        centre = -prior[:3, :3].T @ prior[:3, 3]
        dist = np.linalg.norm(self.plan.centers - centre, axis=1)
        return np.argsort(dist, kind="stable")[:self.config.routing.max_chunks]

    def localize(self, image: torch.Tensor | np.ndarray | str | os.PathLike[str],
                 camera: Camera, prior_w2c: np.ndarray | None = None, *,
                 should_stop: StopCheck | None = None) -> LocalizationResult:
        """Estimate the pose of one query image in the chunks it is routed to (module
        docstring); the arguments and errors of :meth:`Localizer.localize`."""
        t0 = time.perf_counter()
        raw = as_image(image)
        check_camera(camera, raw)
        if prior_w2c is not None:
            if not self.can_track:
                raise LocalizationInputError(
                    "tracking mode (prior_w2c) needs the dense stage or the photo refinement; "
                    "both are disabled in LocalizerConfig")
            prior_w2c = checked_prior(prior_w2c, camera)
            order, routed = self._by_prior(prior_w2c), None
        else:
            routed = self.route(preprocess_query(raw, self.preprocess), camera)
            order = routed.order
            need = self.config.routing.min_match_ratio * self.routing.match_scale
            if routed.scores.max(initial=0.0) < need:
                return self._unrouted(routed.scores, need, t0)
        routing_ms = 1e3 * (time.perf_counter() - t0)
        first: LocalizationResult | None = None
        reasons = []
        for c in order:
            name = self.plan.chunks[int(c)].name
            hint = self._routed_query(int(c), routed, camera, should_stop)
            if hint.photo is not None and not hint.photo.success:  # fails without its map
                result = self._failed_unloaded(hint.photo)
            else:
                result = self.chunk(int(c)).localize(raw, camera, prior_w2c,
                                                     should_stop=should_stop, routed=hint)
            result = self._named(result, name, routing_ms, t0)
            if result.success:
                return result
            reasons.append(f"{name}: {result.reason}")
            first = first or result
        assert first is not None
        return dataclasses.replace(first, reason="; ".join(reasons))

    def _routed_query(self, c: int, routed: Routing | None, camera: Camera,
                      should_stop: StopCheck | None) -> RoutedQuery:
        """What the routing hands chunk ``c`` (module docstring, step 2): the query's
        keypoints where the chunk's photos have the routing's resolution, its ranking of the
        chunk's photos (``photos_first``), whether the other stages may follow, and where
        they may not, the photo refinement from those photos, run on the chunk's photos
        alone."""
        if routed is None:  # tracking
            return RoutedQuery()
        pcfg = self.config.photos
        db = self._photos(c) if pcfg is not None else None
        same = db is not None and db.longest_edge == (self.routing.longest_edge
                                                      or max(camera.width, camera.height))
        first = routed.photos.get(c) if same and self.config.routing.photos_first else None
        fallback = bool(self._sees_well(routed.scores[c]))
        hint = RoutedQuery(routed.query if same else None, first, fallback)
        if first is None or fallback:
            return hint
        assert db is not None and pcfg is not None
        check_stop(should_stop, "the photo refinement")
        memo: MatchMemo = {}
        photo = refine_with_photos(db, routed.query, photo_camera(camera, db), None, pcfg,
                                   None, retrieved=first, memo=memo)
        return dataclasses.replace(hint, photo=photo, photo_matches=memo)

    @staticmethod
    def _failed_unloaded(photo: PhotoResult) -> LocalizationResult:
        """The failure of a chunk whose routed photos gave no pose and whose other stages
        may not follow, decided on its photos alone (its map not loaded)."""
        timing = dict.fromkeys(TIMING_KEYS, 0.0)
        timing["photo_refinement"] = photo.ms
        return LocalizationResult(False, routed_photos_failed(photo.reason), None, None, None,
                                  timing, photo=photo)

    @staticmethod
    def _unrouted(scores: np.ndarray, need: float, t0: float) -> LocalizationResult:
        """The failure of a query that no chunk's photos match (the routing gate)."""
        timing = dict.fromkeys(TIMING_KEYS, 0.0)
        timing["routing"] = timing["total"] = 1e3 * (time.perf_counter() - t0)
        return LocalizationResult(
            False, f"routing: the query matches no chunk's photos ({scores.max(initial=0):.0f} "
            f"mutual matches at best, {need:.0f} needed: RoutingConfig.min_match_ratio of the "
            "photos' typical count)", None, None, None, timing)

    @staticmethod
    def _named(result: LocalizationResult, name: str, routing_ms: float, t0: float
               ) -> LocalizationResult:
        """``result`` with its chunk, the routing time and the total since ``t0``."""
        timing = dict(result.timing_ms)
        timing["routing"] = routing_ms
        timing["total"] = 1e3 * (time.perf_counter() - t0)
        return dataclasses.replace(result, chunk=name, timing_ms=timing)


@dataclass(frozen=True, eq=False)
class Routing:
    """Where :meth:`ChunkedLocalizer.route` sends a query.

    Attributes:
        order: the chunks to try, best first. # [k']
        scores: every chunk's score, its best shortlisted photo's mutual matches. # [K]
        photos: a shortlisted chunk -> its shortlisted photos (indices into its photos),
            most matches first. # [p]
        query: the query's keypoints at the photos' resolution.
    """

    order: np.ndarray
    scores: np.ndarray
    photos: dict[int, np.ndarray]
    query: SparseFeatures


def _chunk_counts(chunk_dir: Path) -> tuple[int, int]:
    """A chunk's Gaussians and landmarks, from its ``map.json``."""
    meta = read_map_json(chunk_dir)
    stages = meta["stages"]
    landmarks = stages.get("landmarks", {})
    return int(stages["gaussians"]["num_gaussians"]), int(landmarks.get("num_landmarks", 0))
