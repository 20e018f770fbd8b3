"""The sparse-to-dense localizer: ``Localizer.from_map(MAP_DIR).localize(image, camera)``.

Pipeline for one query (paper Sec. 3.4, and the photo refinement):

1. **Features.** The image is resized to the sparse working resolution (default: the map's
   training resolution) with its intrinsics rescaled in the same call; the dense extractor's
   feature map is computed there.
2. **Initial pose.** The sparse stage (:mod:`stdloc.localize.sparse`): scene-specific
   detector (or the extractor's keypoints), landmark matching, PnP-RANSAC. When it fails, the
   photo refinement may still find the pose from the photos retrieved by descriptors. In
   tracking mode the caller's prior is the initial pose. On a chunk of a chunked map the
   routing has ranked the chunk's photos already (``routed``, a
   :class:`~stdloc.localize.query.RoutedQuery`): the photo refinement runs from them first,
   then from the photos nearest that pose, and a verified pose ends the query before the
   sparse stage (which runs only when it fails).
3. **Refinement.** The photo refinement (:mod:`stdloc.localize.photos`; when the map has its
   ``photos`` stage and ``LocalizerConfig.photos`` is set, the default): the query's keypoints
   matched with the mapping photos nearest the initial pose, lifted to 3D by the photos'
   tracks or triangulated from their known poses, and one PnP. The dense stage
   (:mod:`stdloc.localize.dense`): the query features at the fine resolution aligned with the
   feature field rendered at the initial pose, ``iterations`` times. The dense stage runs when
   the photo refinement fails, when verification rejects the photo pose, or always with
   ``dense_always=True``. ``photos=None`` is the paper's sparse-to-dense pipeline. Where the
   photo refinement finds that no mapping photo sees the query (``PhotoResult.unseen``: its
   best photo retrieved by descriptors, upright and turned, holds fewer matches than
   ``PhotoConfig.min_match_ratio`` of the photos' typical count), the query fails there, in
   full mode: a junk image costs the sparse stage and the retrieval, not the dense stage and
   verification.
4. **Verification of the candidates** (:mod:`stdloc.localize.verify`), best first: the photo
   pose, the dense pose, the sparse pose (a later stage may walk away from a good earlier
   pose). The first accepted one is the answer.

**A query rolled against the map** (``LocalizerConfig.query_turns``, default a half turn):
the local features are not rotation invariant, so a query upside down against its nearest
photos (temple-ring's gantry rolls its camera by 180 degrees between the ring's two halves)
matches neither them nor the map's features. Where the upright query gives no photo pose, the
photo refinement retries with the query's keypoints described in the image turned by each
of ``query_turns`` (from the photos those descriptors retrieve); and a candidate the upright
features do not verify is compared with the turned query's features too. A query that the
upright path localizes is unchanged; a failing one costs one more extraction per turn.

The camera given with an image must describe that image: its width and height must equal the
image's (a mismatch is an error, not a silent rescale; the official code's silent failure
when they differed gave kilometre errors). Input mistakes raise
:class:`~stdloc.localize.query.LocalizationInputError`.

A failure is a result with ``success=False`` and a ``reason``; ``w2c`` is then None, never an
identity or a stale pose. If a dense iteration fails, the dense stage keeps its last good pose
and says so in ``dense_reason``.

**Tracking mode** (``localize(..., prior_w2c=...)``): a pose prior (the previous frame's pose,
an odometry prediction) replaces the sparse stage; the photo refinement (from the photos
near the prior, else those retrieved by descriptors) or the dense stage refines it, and the
result is verified as usual. It needs one of the two (:attr:`Localizer.can_track`). The prior
itself is never returned: if neither refines it the result is a failure (``mode ==
"tracking"``, ``sparse`` is None).
"""

from __future__ import annotations

import dataclasses
import logging
import os
import time
from pathlib import Path

import numpy as np
import torch

from stdloc.cameras import Camera
from stdloc.detector import SceneDetector, load_detector
from stdloc.device import synchronize
from stdloc.features import DenseExtractor, extractor_named
from stdloc.features.keypoints import (
    describe_turned,
    detect_and_describe,
    keypoint_budget,
    turn_image,
)
from stdloc.gaussians import FeatureGaussians, encode_features
from stdloc.geometry import look_at, scene_radius
from stdloc.landmarks import Landmarks, load_landmarks
from stdloc.localize.cancel import LocalizationCancelledError, StopCheck, check_stop
from stdloc.localize.config import LocalizerConfig
from stdloc.localize.dense import DenseResult, refine_dense
from stdloc.localize.photos import (
    PhotoResult,
    match_scale,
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
    load_image,
    preprocess_query,
    routed_photos_failed,
)
from stdloc.localize.result import (
    LocalizationResult,
    QueryState,
    photo_succeeded,
    untracked_reason,
)
from stdloc.localize.sparse import SparseConfig, localize_sparse
from stdloc.localize.timing import TIMING_KEYS
from stdloc.localize.verify import Verification, texture_mask, verify_pose
from stdloc.mapdir import MapFormatError, camera_extent, load_map
from stdloc.photodb import PhotoDatabase, load_photos
from stdloc.render import render
from stdloc.tensor_ops import resize_image

__all__ = ["LocalizationCancelledError", "LocalizationInputError", "LocalizationResult",
           "Localizer", "LocalizerConfig", "TIMING_KEYS", "load_image"]

logger = logging.getLogger(__name__)

#: The candidate poses verification tries, best first (module docstring, step 4).
CANDIDATES = ("photo", "dense", "sparse")


class Localizer:
    """A map kept in memory, localizing query images sparse-to-dense.

    Build it with :meth:`from_map`; :meth:`localize` takes an image and its camera.
    """

    def __init__(self, gaussians: FeatureGaussians, landmarks: Landmarks,
                 detector: SceneDetector | None, extractor: DenseExtractor,
                 map_longest_edge: int | None, config: LocalizerConfig = LocalizerConfig(),
                 *, device: torch.device | str = "cpu",
                 preprocess: tuple[str, ...] = (), photos: PhotoDatabase | None = None,
                 camera_extent: float = 1.0,
                 feature_decoder: torch.Tensor | None = None,
                 photo_extractor: DenseExtractor | None = None,
                 match_scale: float | None = None) -> None:
        unknown = sorted(set(preprocess) - set(QUERY_PREPROCESSING))
        if unknown:
            raise ValueError(f"unknown query preprocessing {unknown}; known: "
                             f"{list(QUERY_PREPROCESSING)}")
        #: the low-dimensional map's decoder the dense stage and verification render with
        #: (None: they render the map's own features) # [D, d]
        self.feature_decoder: torch.Tensor | None = None
        if feature_decoder is not None and config.low_dim_features:
            gaussians, self.feature_decoder = encode_features(gaussians, feature_decoder)
        #: the map, features normalised once (rendered several times per query)
        self.gaussians = gaussians.with_unit_features()
        #: preprocessing the map's images had, applied to every query (e.g. ``("clahe",)``)
        self.preprocess = tuple(preprocess)
        self.landmarks = landmarks
        self.detector = detector
        self.extractor = extractor
        self.map_longest_edge = map_longest_edge
        self.config = config
        self.device = torch.device(device)
        self._landmark_features = landmarks.features_tensor(self.device)
        #: the mapping photos' features for the photo refinement (None: the map has none)
        self.photos = photos
        #: the extractor of the photos' keypoints and the query's for the photo refinement
        #: (``PhotoStageConfig.extractor``; the map's own by default)
        self.photo_extractor = photo_extractor or extractor
        #: the mapping cameras' extent (retrieval by pose's distance scale with
        #: ``PhotoConfig.distance_scale="extent"``, or where the photos have no tracks)
        self.camera_extent = camera_extent
        #: the photos' typical scene depth (:meth:`PhotoDatabase.depth_scale`; None: none)
        self.photo_depth = photos.depth_scale() if photos is not None else None
        #: the photos' typical photo-to-photo match count (:func:`~stdloc.localize.photos.
        #: match_scale`, stored by the photos stage; None: computed when first needed)
        self.match_scale = match_scale

    @property
    def sparse_config(self) -> SparseConfig:
        """The sparse stage's settings: ``config.sparse``, with the photo refinement's RANSAC
        budget (:attr:`PhotoConfig.sparse_max_iterations`) where that runs."""
        pcfg = self.config.photos
        budget = None if pcfg is None else pcfg.sparse_max_iterations
        if budget is None or not self.photos_enabled:
            return self.config.sparse
        ransac = self.config.sparse.ransac
        return dataclasses.replace(self.config.sparse, ransac=dataclasses.replace(
            ransac, max_iterations=min(ransac.max_iterations, budget),
            min_iterations=min(ransac.min_iterations, budget)))

    @property
    def feature_dim(self) -> int:
        """The dimension of the map's rendered features (the extractor's): the decoder's
        output on a low-dimensional map rendered as such."""
        if self.feature_decoder is not None:
            return int(self.feature_decoder.shape[0])
        return int(self.gaussians.feature_dim)

    @property
    def photos_enabled(self) -> bool:
        """The photo refinement runs: the config enables it and the map has photos."""
        return self.config.photos is not None and self.photos is not None and len(self.photos) > 0

    @property
    def dense_enabled(self) -> bool:
        """The dense stage runs (:attr:`LocalizerConfig.dense_enabled`)."""
        return self.config.dense_enabled

    @property
    def can_track(self) -> bool:
        """Tracking mode (a pose prior) is available: the photo refinement or the dense
        stage can refine a prior."""
        return self.config.can_track(self.photos_enabled)

    @property
    def num_gaussians(self) -> int:
        """The map's Feature Gaussians."""
        return len(self.gaussians)

    @property
    def num_landmarks(self) -> int:
        """The map's landmarks."""
        return int(len(self.landmarks.positions))

    @property
    def scene_radius(self) -> float:
        """The scale of the relative recalls: :func:`stdloc.evaluate.scene_radius` of the
        Gaussians' centres."""
        return scene_radius(self.gaussians.means.detach().cpu().numpy())

    def localizer_for(self, result: LocalizationResult) -> Localizer:
        """The localizer (map) that made ``result``: this one (a chunked map's names the
        chunk, :meth:`~stdloc.localize.chunked.ChunkedLocalizer.localizer_for`)."""
        return self

    @classmethod
    def from_map(cls, map_dir: str | os.PathLike[str],
                 config: LocalizerConfig = LocalizerConfig(), *,
                 device: torch.device | str = "cpu",
                 extractor: DenseExtractor | None = None,
                 photo_extractor: DenseExtractor | None = None) -> Localizer:
        """Load a complete map directory and its feature extractor. The detector and the
        photos are optional: without a detector the sparse stage takes the extractor's
        keypoints (``SparseConfig.keypoints="auto"``), without photos there is no photo
        refinement. ``extractor``: the map's feature extractor, already made (the chunks of
        a chunked map share one); None: made here. ``photo_extractor``: the same for the
        photos stage's extractor, where it is another (``PhotoStageConfig.extractor``).

        Raises:
            MapFormatError: the map misses its Gaussians or landmarks, a file, or the detector
                that ``SparseConfig.keypoints="scene"`` needs; or it is inconsistent.
        """
        map_dir = Path(map_dir)
        loaded = load_map(map_dir, device=device)
        if loaded.stage("landmarks") is None:
            raise MapFormatError(f"{map_dir / 'map.json'}: missing field 'stages.landmarks' "
                                 f"(run `stdloc map` to build all stages)")
        if loaded.stage("detector") is None and config.sparse.keypoints == "scene":
            raise MapFormatError(f"{map_dir / 'map.json'}: missing field 'stages.detector', "
                                 f"which SparseConfig.keypoints='scene' needs (build it with "
                                 f"`stdloc map --set detector.enabled=true`, or use "
                                 f"keypoints='auto' or 'extractor')")
        landmarks = load_landmarks(map_dir / loaded.stage("landmarks")["file"],
                                   loaded.feature_dim)
        detector = None
        if loaded.stage("detector") is not None:
            detector = load_detector(map_dir / loaded.stage("detector")["file"], device)
        extractor = extractor_named(loaded.extractor_name, extractor, device=device)
        longest = loaded.stage("gaussians")["config"].get("longest_edge")
        recorded = loaded.meta.get("scene", {}).get("preprocess", [])
        preprocess = tuple(p for p in recorded if p in QUERY_PREPROCESSING)
        if preprocess:
            logger.info("%s: the map's images were preprocessed with %s; queries will be too",
                        map_dir, ", ".join(preprocess))
        photos = None
        if config.photos is not None and loaded.stage("photos") is not None:
            photo_extractor = extractor_named(loaded.photo_extractor_name, extractor,
                                              photo_extractor, device=device)
            photos = load_photos(map_dir / loaded.stage("photos")["file"],
                                 loaded.photo_feature_dim)
        elif config.photos is not None:
            logger.info("%s: the map has no photos stage, so queries run the paper's "
                        "sparse-to-dense pipeline alone (`stdloc map` adds the stage)", map_dir)
        extent = camera_extent(loaded.meta)
        decoder = loaded.stage("gaussians").get("feature_decoder")
        scale = None
        if photos is not None:
            scale = (loaded.stage("photos").get("metrics") or {}).get("match_scale")
        return cls(loaded.gaussians, landmarks, detector, extractor, longest, config,
                   device=device, preprocess=preprocess, photos=photos, camera_extent=extent,
                   feature_decoder=None if decoder is None else torch.tensor(decoder),
                   photo_extractor=photo_extractor if photos is not None else None,
                   match_scale=None if scale is None else float(scale))

    def warm_up(self) -> float:
        """Run every stage once, on a view rendered from the map itself, so that the first
        real query does not pay for the native kernels' build, the extractor's first call and
        the allocators' growth. Returns the seconds it took; its poses are not used.

        The view looks at the landmarks' median from twice their spread away (inside a room,
        outside an object); the query then runs in full mode and, with a dense stage, in
        tracking mode from that pose, so the renderer, dense matching and verification run
        even when the sparse stage finds nothing there.
        """
        t0 = time.perf_counter()
        self.min_photo_matches()
        camera = self._warm_up_camera()
        with torch.no_grad():
            rgb = render(self.gaussians, camera, render_features=False).rgb
        image = rgb.detach().clamp(0.0, 1.0).cpu()  # [H, W, 3]
        self.localize(image, camera)
        if self.can_track:
            self.localize(image, camera, prior_w2c=camera.w2c)
        seconds = time.perf_counter() - t0
        logger.info("warm-up localization done in %.1f s", seconds)
        return seconds

    def _warm_up_camera(self) -> Camera:
        """A camera at the map's working resolution (4:3) looking at the landmarks."""
        points = np.asarray(self.landmarks.positions, dtype=np.float64)  # [N, 3]
        center = np.median(points, axis=0)
        spread = float(np.percentile(np.linalg.norm(points - center, axis=1), 90)) or 1.0
        direction = np.array([0.3, -1.0, 0.2]) / np.linalg.norm([0.3, -1.0, 0.2])
        width = self.map_longest_edge or 320
        height = max(8, round(width * 3 / 4))
        return Camera.from_params(float(width), float(width), width / 2, height / 2, width,
                                  height, look_at(center + 2.0 * spread * direction, center))

    def _preprocess(self, img: torch.Tensor) -> torch.Tensor:
        """The map's image preprocessing applied to a query. # [H, W, 3] -> # [H, W, 3]"""
        return preprocess_query(img, self.preprocess)

    def _verify(self, q: QueryState, w2c: np.ndarray) -> Verification:
        """:func:`verify_pose` of ``w2c`` against the query at the sparse working resolution,
        with its turned features where the upright ones fall short (``query_turns``)."""
        turned = (lambda: self._turned_desc(q)) if self.config.query_turns else None
        return verify_pose(self.gaussians, q.desc, self.extractor.stride, q.img_s, q.cam_s,
                           w2c, self.config.verify, q.textured, self.feature_decoder, turned)

    def _turned_desc(self, q: QueryState) -> list[tuple[int, torch.Tensor]]:
        """The query's dense features # [D, hd, wd] with the image turned by each of
        ``query_turns`` and turned back, computed once (timed as feature extraction)."""
        if q.turned_desc is None:
            t0 = time.perf_counter()
            q.turned_desc = [(k, torch.rot90(self._extract(turn_image(q.img_s, k))[0], -k,
                                             dims=(1, 2)))
                             for k in self.config.query_turns]
            synchronize(self.device)
            q.timing["feature_extraction"] += 1e3 * (time.perf_counter() - t0)
        return q.turned_desc

    @torch.no_grad()
    def _extract(self, image: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Descriptors # [D, h, w] and score map # [hs, ws] (or None) of an image # [H, W, 3]."""
        out = self.extractor(image.permute(2, 0, 1)[None].to(self.device))
        scores = out.scores[0, 0] if out.scores is not None else None
        return out.descriptors[0], scores

    def query_features(self, image: torch.Tensor | np.ndarray | str | os.PathLike[str],
                       camera: Camera, longest_edge: int | None
                       ) -> tuple[torch.Tensor, torch.Tensor | None, Camera]:
        """The query's dense features at a working resolution, with the camera there.

        Args:
            image: RGB image of ``camera``'s size. # [H, W, 3]
            camera: its intrinsics.
            longest_edge: working resolution (None: the image's own).

        Returns:
            ``(descriptors # [D, h, w], scores # [hs, ws] or None, camera at that size)``.
        """
        img = self._preprocess(as_image(image))
        check_camera(camera, img)
        cam = camera.with_longest_edge(longest_edge) if longest_edge else camera
        desc, scores = self._extract(resize_image(img, cam.width, cam.height))
        return desc, scores, cam

    def dense_camera(self, camera: Camera) -> Camera:
        """The query camera at the dense stage's fine resolution (:class:`LocalizerConfig`)."""
        dcfg = self.config.dense
        assert dcfg is not None
        fine = dcfg.fine_longest_edge
        if not self.config.upsample_fine:
            fine = min(fine, max(camera.width, camera.height))
        if self.config.max_fine_factor is not None and self.map_longest_edge:
            fine = min(fine, round(self.config.max_fine_factor * self.map_longest_edge))
        return camera.with_longest_edge(fine)

    def _refine(self, img: torch.Tensor, camera: Camera, cam_s: Camera, desc: torch.Tensor,
                w2c: np.ndarray, timing: dict[str, float], tracking: bool,
                should_stop: StopCheck | None = None) -> DenseResult:
        """The dense stage from ``w2c``; reuses the sparse-resolution features ``desc`` when
        the fine resolution equals it. Adds its times to ``timing``."""
        dcfg = self.config.dense
        assert dcfg is not None
        if tracking and self.config.tracking_iterations is not None:
            dcfg = dataclasses.replace(dcfg, iterations=self.config.tracking_iterations)
        cam_f = self.dense_camera(camera)
        if (cam_f.width, cam_f.height) == (cam_s.width, cam_s.height):
            desc_f = desc
        else:
            t0 = time.perf_counter()
            desc_f, _ = self._extract(resize_image(img, cam_f.width, cam_f.height))
            synchronize(self.device)
            timing["feature_extraction"] += 1e3 * (time.perf_counter() - t0)
        dense = refine_dense(self.gaussians, desc_f, cam_f, w2c, dcfg, should_stop=should_stop,
                             feature_decoder=self.feature_decoder)
        for key in ("rasterization", "dense_matching", "dense_pnp"):
            timing[key] = dense.timing_ms.get(key, 0.0)
        return dense

    @property
    def photo_distance_scale(self) -> float:
        """What retrieval by pose divides camera-centre distances by
        (:attr:`PhotoConfig.distance_scale`): the photos' depth, else the camera extent."""
        pcfg = self.config.photos
        if pcfg is not None and pcfg.distance_scale == "depth" and self.photo_depth:
            return self.photo_depth
        return self.camera_extent

    def min_photo_matches(self) -> float:
        """The mutual matches the best photo retrieved by descriptors needs
        (:attr:`PhotoConfig.min_match_ratio` of :attr:`match_scale`; 0: no gate). A map
        whose photos stage predates the stored scale has it computed here, once (about a
        second per 20 photos sampled, at most 64)."""
        pcfg = self.config.photos
        if pcfg is None or pcfg.min_match_ratio <= 0 or not self.photos_enabled:
            return 0.0
        if self.match_scale is None:
            assert self.photos is not None
            t0 = time.perf_counter()
            self.match_scale = match_scale(self.photos)
            logger.info("the photos' typical match count (%.0f) computed in %.1f s (a map "
                        "built now stores it)", self.match_scale, time.perf_counter() - t0)
        return pcfg.min_match_ratio * self.match_scale

    def _refine_with_photos(self, q: QueryState, w2c: np.ndarray | None, *,
                            retrieved: np.ndarray | None = None,
                            turned: bool = True) -> PhotoResult | None:
        """The photo refinement from ``w2c`` (None: from the photos retrieved by descriptors,
        or ``retrieved``, the routing's); None when the map has no photos or the config
        disables it. Where it fails, the query's turned descriptors are tried
        (``query_turns``) if ``turned`` and the photos were not the routing's (it ranked them
        by upright matches). Adds its time to ``q.timing``."""
        pcfg = self.config.photos
        if pcfg is None or self.photos is None or not self.photos_enabled:
            return None
        if w2c is None and not pcfg.descriptor_retrieval:
            return None
        t0 = time.perf_counter()
        cam = photo_camera(q.camera, self.photos)
        if q.photo_query is None:
            q.photo_query = detect_and_describe(
                self.photo_extractor, resize_image(q.img, cam.width, cam.height),
                pcfg.max_keypoints, pcfg.nms_radius,
                budget=keypoint_budget(pcfg.strong_score, pcfg.strong_max_keypoints))
        photo = refine_with_photos(self.photos, q.photo_query, cam, w2c, pcfg,
                                   self.photo_distance_scale, retrieved=retrieved,
                                   memo=q.photo_matches, min_matches=self.min_photo_matches())
        if (not photo.success and turned and retrieved is None and self.config.query_turns
                and pcfg.descriptor_retrieval):
            photo = self._turned_photos(q, cam, photo)
        q.timing["photo_refinement"] += 1e3 * (time.perf_counter() - t0)
        if not photo.success:
            logger.debug("photo refinement: %s", photo.reason)
        return photo

    def _turned_photos(self, q: QueryState, cam: Camera, upright: PhotoResult) -> PhotoResult:
        """The photo refinement from the photos retrieved by descriptors with the query
        described turned by each of ``query_turns`` in turn (its keypoints unchanged): the
        first that succeeds, else ``upright`` (the failed upright pass), ``unseen`` only if
        no turn's photos see the query either. Each turn's matches are memoised."""
        assert q.photo_query is not None and self.photos is not None
        pcfg = self.config.photos
        assert pcfg is not None
        if q.turned_photo_queries is None:
            image = resize_image(q.img, cam.width, cam.height)
            turned = describe_turned(self.photo_extractor, image, q.photo_query.xy,
                                     self.config.query_turns)
            q.turned_photo_queries = {k: (dataclasses.replace(q.photo_query, descriptors=d), {})
                                      for k, d in turned.items()}
        unseen = upright.unseen
        for k, (query, memo) in q.turned_photo_queries.items():
            photo = refine_with_photos(self.photos, query, cam, None, pcfg, None, memo=memo,
                                       min_matches=self.min_photo_matches())
            if photo.success:
                return dataclasses.replace(photo, retrieval=f"descriptors, turned {k}")
            unseen = unseen and photo.unseen
        return dataclasses.replace(upright, unseen=unseen)

    def _from_routed_photos(self, q: QueryState, photos: np.ndarray,
                            done: PhotoResult | None = None) -> LocalizationResult | None:
        """Step 0 on a chunk of a chunked map: the photo refinement from the routing's
        photos # [k] (``done``: already run by the routing), then once more from the photos
        nearest that pose (chosen by pose, as from a sparse pose), verified. The result when
        verification accepts it; None otherwise (the usual stages follow, with the chunk's
        own retrieval by descriptors, which searches deeper than the routing's shortlist;
        ``q.photo`` holds the failure until they replace it)."""
        if done is None:
            check_stop(q.should_stop, "the photo refinement")
            done = self._refine_with_photos(q, None, retrieved=photos)
        else:
            q.timing["photo_refinement"] += done.ms
        routed = q.photo = done
        if not photo_succeeded(routed):
            return None
        assert routed is not None and routed.w2c is not None
        by_pose = self._refine_with_photos(q, routed.w2c, turned=False)  # routed's stands
        if photo_succeeded(by_pose):
            q.photo = by_pose
        assert q.photo is not None and q.photo.w2c is not None
        if not self.config.verify.enabled:
            return q.result(True, "", q.photo.w2c)
        check_stop(q.should_stop, "verification")
        verification = self._verify(q, q.photo.w2c)
        q.timing["verification"] += verification.ms
        if verification.accepted:
            return q.result(True, "", q.photo.w2c, verification)
        logger.debug("routed photo pose rejected: %s", verification.reason)
        q.photo = dataclasses.replace(q.photo, success=False, w2c=None,
                                      reason=f"verification: photo pose from the routed photos "
                                             f"rejected ({verification.reason})")
        return None

    def localize(self, image: torch.Tensor | np.ndarray | str | os.PathLike[str],
                 camera: Camera, prior_w2c: np.ndarray | None = None, *,
                 should_stop: StopCheck | None = None,
                 routed: RoutedQuery | None = None) -> LocalizationResult:
        """Estimate the pose of one query image (module docstring).

        Args:
            image: RGB image (path, uint8 or float in [0, 1]). # [H, W, 3]
            camera: its intrinsics at the image's resolution (its pose is ignored).
            prior_w2c: a pose prior for tracking mode: the sparse stage is skipped and the
                photo refinement or the dense stage starts there. # [4, 4]
            should_stop: asked between stages whether to give up (a service's timeout,
                :mod:`stdloc.localize.cancel`).
            routed: what a chunked map's routing found for this map, one of its chunks
                (:class:`~stdloc.localize.query.RoutedQuery`: the query's keypoints at the
                photos' resolution, the photos to start from, whether the other stages may
                follow); None for a query of this map alone.

        Raises:
            LocalizationInputError: the image is not RGB or its size differs from the
                camera's, or ``prior_w2c`` is not a finite rigid 4x4 pose or is given to a
                localizer that cannot track (:attr:`can_track`).
            LocalizationCancelledError: ``should_stop`` answered True at a stage boundary.
        """
        t_start = time.perf_counter()
        img = self._preprocess(as_image(image))
        check_camera(camera, img)
        if prior_w2c is not None:
            if not self.can_track:
                raise LocalizationInputError(
                    "tracking mode (prior_w2c) needs the dense stage or the photo refinement; "
                    "LocalizerConfig.dense is disabled and "
                    + ("LocalizerConfig.photos is None" if self.config.photos is None
                       else "the map has no photos"))
            prior_w2c = checked_prior(prior_w2c, camera)
        q = self._features(img, camera, prior_w2c, should_stop, t_start)
        routed = routed or RoutedQuery()
        q.photo_query = routed.photo_query
        if routed.photo_matches is not None:
            q.photo_matches = routed.photo_matches
        if routed.photos is not None and not q.tracking and self.photos_enabled:
            found = self._from_routed_photos(q, routed.photos, routed.photo)
            if found is not None:
                return found
            if not routed.fallback:
                why = q.photo.reason if q.photo is not None else "no photo refinement"
                return q.result(False, routed_photos_failed(why), None)
        start = q.prior if q.tracking else self._initial_pose(q)
        if start is None and (q.photo is None or not q.photo.success):
            assert q.sparse is not None
            why = "" if q.photo is None else f"; photo refinement: {q.photo.reason}"
            return q.result(False, f"sparse stage: {q.sparse.pose.reason}{why}", None)
        if start is not None:
            check_stop(should_stop, "the photo refinement")
            q.photo = self._refine_with_photos(q, start)
            if q.photo is not None and q.photo.unseen and not q.tracking:
                return q.result(False, f"photo refinement: {q.photo.reason}", None)
            if self.dense_enabled and (not photo_succeeded(q.photo) or self.config.dense_always):
                self._run_dense(q, start)
        return self._verified(q, start)

    def _features(self, img: torch.Tensor, camera: Camera, prior: np.ndarray | None,
                  should_stop: StopCheck | None, t_start: float) -> QueryState:
        """Step 1: the query's features at the sparse working resolution, timed."""
        timing = dict.fromkeys(TIMING_KEYS, 0.0)
        longest = self.config.sparse_longest_edge or self.map_longest_edge
        cam_s = camera.with_longest_edge(longest) if longest else camera
        t0 = time.perf_counter()
        img_s = resize_image(img, cam_s.width, cam_s.height)
        desc, scores = self._extract(img_s)
        synchronize(self.device)
        timing["feature_extraction"] = 1e3 * (time.perf_counter() - t0)
        vcfg = self.config.verify
        textured = (texture_mask(img_s, tuple(desc.shape[1:]), vcfg.min_texture)
                    if vcfg.min_texture > 0 else None)
        return QueryState(img, camera, cam_s, img_s, desc, scores, textured, prior, should_stop,
                      timing, t_start)

    def _initial_pose(self, q: QueryState) -> np.ndarray | None:
        """Step 2: the sparse stage's pose, or None when it fails (the photos retrieved by
        descriptors have then been tried, in ``q.photo``)."""
        check_stop(q.should_stop, "the sparse stage")
        q.sparse = localize_sparse(q.desc, self.extractor.stride, q.cam_s,
                                   self._landmark_features, self.landmarks.positions,
                                   self.sparse_config, detector=self.detector,
                                   score_map=q.scores, keypoint_mask=q.textured)
        q.timing.update(q.sparse.timing_ms)
        if q.sparse.success:
            return q.sparse.pose.w2c
        check_stop(q.should_stop, "the photo refinement")
        q.photo = self._refine_with_photos(q, None) or q.photo
        return None

    def _run_dense(self, q: QueryState, start: np.ndarray) -> None:
        """The dense stage from ``start`` into ``q.dense``."""
        check_stop(q.should_stop, "the dense stage")
        q.dense = self._refine(q.img, q.camera, q.cam_s, q.desc, start, q.timing, q.tracking,
                               q.should_stop)

    def _candidate(self, q: QueryState, name: str, start: np.ndarray | None) -> np.ndarray | None:
        """The pose of candidate ``name`` (:data:`CANDIDATES`), None where that stage has
        none. The dense stage runs here if it has not yet (the photo pose was rejected)."""
        if name == "photo":
            return q.photo.w2c if photo_succeeded(q.photo) else None
        if start is None:
            return None
        if name == "dense":
            if q.dense is None and self.dense_enabled:
                self._run_dense(q, start)
            return q.dense.w2c if q.dense is not None and q.dense.refined else None
        return None if q.tracking else start  # the prior itself is never an answer

    def _verified(self, q: QueryState, start: np.ndarray | None) -> LocalizationResult:
        """Step 4: the first candidate that verification accepts (without verification: the
        first candidate there is)."""
        check_stop(q.should_stop, "verification")
        tried: list[tuple[str, Verification]] = []
        chosen: tuple[str, np.ndarray] | None = None
        for name in CANDIDATES:
            pose = self._candidate(q, name, start)
            if pose is None:
                continue
            if not self.config.verify.enabled:
                chosen = (name, pose)
                break
            tried.append((name, self._verify(q, pose)))
            if tried[-1][1].accepted:
                chosen = (name, pose)
                break
            logger.debug("%s pose rejected: %s", name, tried[-1][1].reason)
        verification = None
        if tried:
            verification = dataclasses.replace(tried[-1][1], ms=sum(v.ms for _, v in tried))
            q.timing["verification"] += verification.ms
        if photo_succeeded(q.photo) and (chosen is None or chosen[0] != "photo"):
            q.photo = dataclasses.replace(q.photo, success=False, w2c=None,
                                          reason="verification: photo pose rejected")
        if chosen is None:
            if verification is not None:
                return q.result(False, f"verification: {verification.reason}", None,
                                verification)
            return q.result(False, untracked_reason(q), None)
        name, w2c = chosen
        if name == "sparse" and q.dense is not None and q.dense.refined:
            q.dense = dataclasses.replace(q.dense, w2c=w2c.copy(), refined=False)
        return q.result(True, "", w2c, verification)
