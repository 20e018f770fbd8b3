"""The sparse-to-dense localizer: ``Localizer.from_map(MAP_DIR).localize(image, camera)``.

Pipeline for one query (paper Sec. 3.4):

1. The image is resized to the sparse working resolution (default: the map's training
   resolution) with its intrinsics rescaled in the same call; the dense extractor's feature
   map is computed there.
2. Sparse stage (:mod:`stdloc.localize.sparse`): scene-specific detector, landmark matching,
   PnP-RANSAC -> the initial pose.
3. Dense stage (:mod:`stdloc.localize.dense`, optional): the query features at the fine
   resolution (longest side 640 by default, never above the image's own size) are aligned
   with the feature field rendered at the current pose, ``iterations`` times.
4. Photo refinement (:mod:`stdloc.localize.photos`, when the map has its ``photos`` stage and
   ``LocalizerConfig.photos`` is set, the default): the query's keypoints are matched with
   the mapping photos nearest the sparse pose, lifted to 3D by the photos' tracks or
   triangulated from their known poses, and one PnP gives the final pose. It runs right after
   the sparse stage; the dense stage (3.) then runs only when it fails
   (``dense_always=True``: always). When the sparse stage fails, the photos retrieved by
   descriptors may still give the pose. ``photos=None`` is the paper's sparse-to-dense
   pipeline.

The camera given with an image must describe that image: its width and height must equal the
image's (a mismatch is an error, not a silent rescale; the official code's silent failure
when they differed gave kilometre errors).

A failure is a result with ``success=False`` and a ``reason``; ``w2c`` is then None, never an
identity or a stale pose. If the sparse stage succeeds and a dense iteration fails, the result
keeps the last good pose and says so in ``dense_reason``.

**Tracking mode** (``localize(..., prior_w2c=...)``): a pose prior (the previous frame's pose,
an odometry prediction) replaces the sparse stage; the photo refinement (from the photos
near the prior, else those retrieved by descriptors) or the dense stage refines it and the
result is verified as usual. The prior itself is never returned: if neither refines it the
result is a failure (``mode == "tracking"``, ``sparse`` is None).
"""

from __future__ import annotations

import dataclasses
import logging
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from stdloc.cameras import Camera
from stdloc.detector import SceneDetector, load_detector
from stdloc.device import synchronize
from stdloc.features import DenseExtractor, create_extractor
from stdloc.features.keypoints import detect_and_describe
from stdloc.gaussians import FeatureGaussians, encode_features
from stdloc.geometry import look_at, rotmat_to_quat
from stdloc.imageio import read_rgb
from stdloc.landmarks import Landmarks, load_landmarks
from stdloc.localize.cancel import LocalizationCancelledError, StopCheck, check_stop
from stdloc.localize.dense import DenseConfig, DenseResult, refine_dense
from stdloc.localize.photos import PhotoConfig, PhotoResult, photo_camera, refine_with_photos
from stdloc.localize.sparse import SparseConfig, SparseResult, localize_sparse
from stdloc.localize.timing import TIMING_KEYS
from stdloc.localize.verify import Verification, VerifyConfig, texture_mask, verify_pose
from stdloc.mapdir import MapFormatError, load_map
from stdloc.photodb import PhotoDatabase, load_photos
from stdloc.render import render
from stdloc.tensor_ops import resize_image

__all__ = ["LocalizationCancelledError", "LocalizationResult", "Localizer", "LocalizerConfig",
           "TIMING_KEYS", "load_image"]

logger = logging.getLogger(__name__)



@dataclass(frozen=True)
class LocalizerConfig:
    """Settings of :class:`Localizer`.

    Attributes:
        sparse_longest_edge: query resolution of the sparse stage (None: the map's training
            resolution; the query's own size if the map was trained at native resolution).
        sparse: sparse-stage settings.
        dense: dense-stage settings, or None for sparse only.
        upsample_fine: let the dense stage's fine resolution exceed the query image's own
            size (the image is upsampled). Off by default: the fine side is then
            ``min(dense.fine_longest_edge, image longest side)``.
        max_fine_factor: the dense stage's fine side is at most this many times the map's
            working resolution (a map trained at 320 px holds no detail a 1,600 px render
            could match; an 800 px query against a 200 px map is matched at 200 px, not 800).
            None: no bound. Default 1: matching at the map's own resolution was both more
            accurate and 2-4x faster than at twice it on the object scene (0.56 vs 1.23 cm)
            and temple-ring (0.37 vs 0.91 cm); see docs/tuning.md. The rule is
            ``fine = min(dense.fine_longest_edge, image side (unless upsample_fine),
            max_fine_factor x map side)``.
        verify: acceptance of the final pose (:mod:`stdloc.localize.verify`): the map
            rendered there must agree with the query's features beyond chance.
        tracking_iterations: dense iterations in tracking mode (a pose prior given; None:
            ``dense.iterations``). Default 1: on the demo room from priors 5 cm / 3 deg off,
            one iteration reached the full pipeline's accuracy (median 1.16 vs 1.11 cm,
            0.320 vs 0.328 deg; 2 iterations 1.13 cm / 0.333 deg) at 430 instead of 1,559 ms
            (``benchmarks/tracking.py``).
        photos: the photo refinement's settings (:mod:`stdloc.localize.photos`), used when
            the map has photos; None: the paper's sparse-to-dense pipeline alone.
        dense_always: run the dense stage even when the photo refinement succeeded (off by
            default: the dense stage then runs only when it fails; the refinement starts
            from the sparse pose either way). Its pose is what verification falls back to.
        low_dim_features: on a map trained with low-dimensional features
            (``GaussianTrainConfig.feature_dim``, :mod:`stdloc.mapping.decoder`), the dense
            stage and verification render its ``d`` channels and decode them, as training
            rendered them (default). False: they render the ``D``-dim decoded features the
            map stores. No effect on other maps.
    """

    sparse_longest_edge: int | None = None
    sparse: SparseConfig = field(default_factory=SparseConfig)
    dense: DenseConfig | None = field(default_factory=DenseConfig)
    upsample_fine: bool = False
    max_fine_factor: float | None = 1.0
    verify: VerifyConfig = field(default_factory=VerifyConfig)
    tracking_iterations: int | None = 1
    photos: PhotoConfig | None = field(default_factory=PhotoConfig)
    dense_always: bool = False
    low_dim_features: bool = True

    #: The keys :meth:`from_options` takes (the CLI's localizer flags; recipes' tables).
    OPTIONS = ("dense", "iterations", "fine_longest_edge", "sparse_longest_edge",
               "upsample_fine", "max_fine_factor", "tracking_iterations", "photos",
               "dense_always", "keypoints", "low_dim_features")

    @classmethod
    def from_options(cls, options: dict[str, Any] | None = None) -> LocalizerConfig:
        """The default config with the flat overrides of :attr:`OPTIONS`: ``dense`` (False:
        no dense stage), ``photos`` (False: no photo refinement, the paper's pipeline),
        ``iterations`` and ``fine_longest_edge`` of the dense stage, and the fields of the same
        names, and ``keypoints``, the sparse stage's (:attr:`SparseConfig.keypoints`).
        Unknown keys are a ``ValueError`` naming the valid ones."""
        opts = dict(options or {})
        unknown = sorted(set(opts) - set(cls.OPTIONS))
        if unknown:
            raise ValueError(f"unknown localizer options {unknown}; valid: {list(cls.OPTIONS)}")
        dense: DenseConfig | None = None
        if opts.pop("dense", True):
            dense = DenseConfig()
            for key in ("iterations", "fine_longest_edge"):
                if opts.get(key) is not None:
                    dense = dataclasses.replace(dense, **{key: opts[key]})
        opts.pop("iterations", None)
        opts.pop("fine_longest_edge", None)
        photos = PhotoConfig() if opts.pop("photos", True) else None
        sparse = SparseConfig()
        if opts.get("keypoints") is not None:
            sparse = dataclasses.replace(sparse, keypoints=opts["keypoints"])
        opts.pop("keypoints", None)
        return cls(dense=dense, photos=photos, sparse=sparse,
                   **{k: v for k, v in opts.items() if v is not None})

    def __post_init__(self) -> None:
        if self.tracking_iterations is not None and self.tracking_iterations < 1:
            raise ValueError(f"LocalizerConfig.tracking_iterations must be >= 1 or None, got "
                             f"{self.tracking_iterations}")


@dataclass(frozen=True, eq=False)
class LocalizationResult:
    """The pose of one query and how it was found.

    Attributes:
        success: a pose was found (sparse stage succeeded and the pose was verified).
        reason: why not ("" on success).
        w2c: final world-to-camera pose, None on failure. # [4, 4]
        sparse: the sparse stage.
        dense: the dense stage (None if disabled or not run).
        timing_ms: :data:`TIMING_KEYS` -> milliseconds.
        verification: the check of the final pose (None if the sparse stage failed or
            verification is disabled).
        mode: ``"full"`` (sparse then dense) or ``"tracking"`` (dense from a prior;
            ``sparse`` is None).
        photo: the photo refinement (None if the map has no photos or it is disabled).
    """

    success: bool
    reason: str
    w2c: np.ndarray | None
    sparse: SparseResult | None
    dense: DenseResult | None
    timing_ms: dict[str, float]
    verification: Verification | None = None
    mode: str = "full"
    photo: PhotoResult | None = None

    @property
    def confidence(self) -> float:
        """In [0, 1]: the verification's confidence (0 on failure, 1 if not verified)."""
        if not self.success:
            return 0.0
        return 1.0 if self.verification is None else self.verification.confidence

    @property
    def sparse_w2c(self) -> np.ndarray | None:
        """The sparse stage's pose (None in tracking mode or if it failed)."""
        return None if self.sparse is None else self.sparse.pose.w2c

    @property
    def num_inliers(self) -> int:
        """PnP inliers of the stage that gave the pose (photo refinement, dense, sparse)."""
        if self.photo is not None and self.photo.success:
            return self.photo.num_inliers
        if self.dense is not None and self.dense.refined:
            return self.dense.num_inliers
        return 0 if self.sparse is None else self.sparse.pose.num_inliers

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready summary: pose (4x4, wxyz quaternion + translation), inliers, timings."""
        out: dict[str, Any] = {"success": self.success, "reason": self.reason,
                               "mode": self.mode, "confidence": self.confidence,
                               **_pose_dict(self.w2c), "sparse": None,
                               "timing_ms": dict(self.timing_ms)}
        if self.sparse is not None:
            out["sparse"] = {"success": self.sparse.pose.success,
                             "reason": self.sparse.pose.reason,
                             "num_keypoints": len(self.sparse.keypoints),
                             "num_matches": int(len(self.sparse.match_landmarks)),
                             "num_inliers": self.sparse.pose.num_inliers,
                             **_pose_dict(self.sparse.pose.w2c)}
        if self.dense is not None:
            out["dense"] = self.dense.to_dict()
        if self.photo is not None:
            out["photo"] = self.photo.to_dict()
        if self.verification is not None:
            out["verification"] = self.verification.to_dict()
        out["num_inliers"] = self.num_inliers
        return out


def _pose_dict(w2c: np.ndarray | None) -> dict[str, Any]:
    if w2c is None:
        return {"w2c": None, "quaternion_wxyz": None, "translation": None}
    return {"w2c": np.asarray(w2c).tolist(),
            "quaternion_wxyz": rotmat_to_quat(np.asarray(w2c)[:3, :3]).tolist(),
            "translation": np.asarray(w2c)[:3, 3].tolist()}


def load_image(path: str | os.PathLike[str]) -> torch.Tensor:
    """An image file as displayed (EXIF orientation applied), float32 RGB in [0, 1].
    -> # [H, W, 3]"""
    return torch.from_numpy(read_rgb(path).astype(np.float32) / 255.0)


def _as_image(image: torch.Tensor | np.ndarray | str | os.PathLike[str]) -> torch.Tensor:
    """Path, uint8 or float array -> float32 RGB in [0, 1]. # [H, W, 3]"""
    if isinstance(image, (str, os.PathLike)):
        return load_image(image)
    t = image if isinstance(image, torch.Tensor) else torch.from_numpy(np.array(image))
    if t.dim() != 3 or t.shape[2] != 3:
        raise ValueError(f"query image must be [H, W, 3] RGB, got shape {tuple(t.shape)}")
    return t.float() / 255.0 if t.dtype == torch.uint8 else t.float()


def _clahe(image: torch.Tensor) -> torch.Tensor:
    """CLAHE as :func:`stdloc.data.preprocess.apply_clahe` applies it to mapping images."""
    from stdloc.data.preprocess import clahe_rgb

    out = clahe_rgb(image.detach().cpu().numpy())  # uint8
    return torch.from_numpy(out.astype(np.float32) / 255.0)


#: Preprocessing a map records (``map.json`` ``scene.preprocess``) that queries get too
#: (masks are a mapping-only input).
QUERY_PREPROCESSING = {"clahe": _clahe}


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
                 feature_decoder: torch.Tensor | None = None) -> None:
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
        #: the mapping cameras' extent (the photo retrieval's distance scale)
        self.camera_extent = camera_extent

    @property
    def sparse_config(self) -> SparseConfig:
        """The sparse stage's settings: ``config.sparse``, with the photo refinement's RANSAC
        budget (:attr:`PhotoConfig.sparse_max_iterations`) where that runs."""
        pcfg = self.config.photos
        budget = None if pcfg is None else pcfg.sparse_max_iterations
        if budget is None or self.photos is None or len(self.photos) == 0:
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

    @classmethod
    def from_map(cls, map_dir: str | os.PathLike[str],
                 config: LocalizerConfig = LocalizerConfig(), *,
                 device: torch.device | str = "cpu") -> Localizer:
        """Load a complete map directory and its feature extractor. The detector and the
        photos are optional: without a detector the sparse stage takes the extractor's
        keypoints (``SparseConfig.keypoints="auto"``), without photos there is no photo
        refinement.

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
        extractor = create_extractor(loaded.extractor_name, device=device)
        longest = loaded.stage("gaussians")["config"].get("longest_edge")
        recorded = loaded.meta.get("scene", {}).get("preprocess", [])
        preprocess = tuple(p for p in recorded if p in QUERY_PREPROCESSING)
        if preprocess:
            logger.info("%s: the map's images were preprocessed with %s; queries will be too",
                        map_dir, ", ".join(preprocess))
        photos = None
        if config.photos is not None and loaded.stage("photos") is not None:
            photos = load_photos(map_dir / loaded.stage("photos")["file"], loaded.feature_dim)
        elif config.photos is not None:
            logger.info("%s: the map has no photos stage, so queries run the paper's "
                        "sparse-to-dense pipeline alone (`stdloc map` adds the stage)", map_dir)
        extent = float(loaded.meta.get("scene_bounds", {}).get("camera_extent") or 1.0)
        decoder = loaded.stage("gaussians").get("feature_decoder")
        return cls(loaded.gaussians, landmarks, detector, extractor, longest, config,
                   device=device, preprocess=preprocess, photos=photos, camera_extent=extent,
                   feature_decoder=None if decoder is None else torch.tensor(decoder))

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
        camera = self._warm_up_camera()
        with torch.no_grad():
            rgb = render(self.gaussians, camera, render_features=False).rgb
        image = rgb.detach().clamp(0.0, 1.0).cpu()  # [H, W, 3]
        self.localize(image, camera)
        if self.config.dense is not None and self.config.dense.iterations > 0:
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
        for name in self.preprocess:
            img = QUERY_PREPROCESSING[name](img)
        return img

    def _verify(self, desc: torch.Tensor, image: torch.Tensor, camera: Camera,
                w2c: np.ndarray, textured: torch.Tensor | None) -> Verification:
        """:func:`verify_pose` of ``w2c`` with this map and config (``textured``: the query's
        texture mask, computed once per query)."""
        return verify_pose(self.gaussians, desc, self.extractor.stride, image, camera, w2c,
                           self.config.verify, textured, self.feature_decoder)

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
        img = self._preprocess(_as_image(image))
        camera.check_image_size(img.shape[1], img.shape[0], what="query image")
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

    def _refine_with_photos(self, img: torch.Tensor, camera: Camera, w2c: np.ndarray | None,
                            timing: dict[str, float]) -> PhotoResult | None:
        """The photo refinement from ``w2c`` (None: from the photos retrieved by descriptors);
        None when the map has no photos or the config disables it. Adds its time to
        ``timing``."""
        pcfg = self.config.photos
        if pcfg is None or self.photos is None or len(self.photos) == 0:
            return None
        if w2c is None and not pcfg.descriptor_retrieval:
            return None
        t0 = time.perf_counter()
        cam = photo_camera(camera, self.photos)
        query = detect_and_describe(self.extractor, resize_image(img, cam.width, cam.height),
                                    pcfg.max_keypoints, pcfg.nms_radius)
        photo = refine_with_photos(self.photos, query, cam, w2c, pcfg, self.camera_extent)
        timing["photo_refinement"] = 1e3 * (time.perf_counter() - t0)
        if not photo.success:
            logger.debug("photo refinement: %s", photo.reason)
        return photo

    def localize(self, image: torch.Tensor | np.ndarray | str | os.PathLike[str],
                 camera: Camera, prior_w2c: np.ndarray | None = None, *,
                 should_stop: StopCheck | None = None) -> LocalizationResult:
        """Estimate the pose of one query image.

        Args:
            image: RGB image (path, uint8 or float in [0, 1]). # [H, W, 3]
            camera: its intrinsics at the image's resolution (its pose is ignored).
            prior_w2c: a pose prior for tracking mode: the dense stage starts there and the
                sparse stage is skipped (module docstring). # [4, 4]
            should_stop: asked between stages whether to give up (a service's timeout,
                :mod:`stdloc.localize.cancel`).

        Raises:
            ValueError: the image size differs from the camera's, or ``prior_w2c`` is given
                without a dense stage or is not a finite rigid 4x4 pose.
            LocalizationCancelledError: ``should_stop`` answered True at a stage boundary.
        """
        t_start = time.perf_counter()
        img = self._preprocess(_as_image(image))
        camera.check_image_size(img.shape[1], img.shape[0], what="query image")
        tracking = prior_w2c is not None
        if tracking:
            if self.config.dense is None or self.config.dense.iterations == 0:
                raise ValueError("tracking mode (prior_w2c) needs the dense stage; "
                                 "LocalizerConfig.dense is disabled")
            prior_w2c = np.asarray(prior_w2c, dtype=np.float64)
            if prior_w2c.shape != (4, 4):
                raise ValueError(f"prior_w2c must have shape (4, 4), got {prior_w2c.shape}")
            camera.with_pose(prior_w2c)  # raises on a non-finite or non-rigid pose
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
        mode = "tracking" if tracking else "full"

        def result(success: bool, reason: str, w2c: np.ndarray | None,
                   verification: Verification | None = None) -> LocalizationResult:
            timing["total"] = 1e3 * (time.perf_counter() - t_start)
            return LocalizationResult(success, reason, w2c, sparse, dense, timing,
                                      verification, mode, photo)

        sparse: SparseResult | None = None
        dense: DenseResult | None = None
        photo: PhotoResult | None = None
        start: np.ndarray | None = None
        if tracking:
            start = prior_w2c
        else:
            check_stop(should_stop, "the sparse stage")
            sparse = localize_sparse(desc, self.extractor.stride, cam_s,
                                     self._landmark_features, self.landmarks.positions,
                                     self.sparse_config, detector=self.detector,
                                     score_map=scores, keypoint_mask=textured)
            timing.update(sparse.timing_ms)
            if sparse.success:
                start = sparse.pose.w2c
            else:  # the photos retrieved by descriptors may still find the pose
                check_stop(should_stop, "the photo refinement")
                photo = self._refine_with_photos(img, camera, None, timing)
                if photo is None or not photo.success:
                    why = "" if photo is None else f"; photo refinement: {photo.reason}"
                    return result(False, f"sparse stage: {sparse.pose.reason}{why}", None)
        # the poses to verify, best first: the photo refinement's, the dense stage's, the
        # sparse stage's (a later stage may walk away from a good earlier pose)
        candidates: list[tuple[str, np.ndarray]] = []
        refined = False
        if start is not None:
            check_stop(should_stop, "the photo refinement")
            photo = self._refine_with_photos(img, camera, start, timing)
            w2c = start
            run_dense = self.config.dense is not None and self.config.dense.iterations > 0
            if run_dense and (photo is None or not photo.success or self.config.dense_always):
                dense = self._refine(img, camera, cam_s, desc, start, timing, tracking,
                                     should_stop)
                w2c = dense.w2c
                if tracking and not dense.refined and not (photo and photo.success):
                    return result(False, f"tracking: the dense stage did not refine the "
                                         f"prior ({dense.reason})", None)
            refined = dense is not None and dense.refined
            if refined:
                candidates.append(("dense", w2c))
            if not tracking:  # the prior itself is never an answer
                candidates.append(("sparse", start))
        if photo is not None and photo.success:
            candidates.insert(0, ("photo", photo.w2c))
        w2c = candidates[0][1]
        verification = None
        if self.config.verify.enabled:
            check_stop(should_stop, "verification")
            ms = 0.0
            for name, pose in candidates:
                verification = self._verify(desc, img_s, cam_s, pose, textured)
                ms += verification.ms
                if verification.accepted:
                    if name != candidates[0][0]:
                        logger.debug("%s pose rejected; keeping the %s pose",
                                     candidates[0][0], name)
                    w2c = pose
                    break
            assert verification is not None
            verification = dataclasses.replace(verification, ms=ms)
            if name == "sparse" and refined and verification.accepted:
                dense = dataclasses.replace(dense, w2c=w2c.copy(), refined=False)
            if name != "photo" and photo is not None and photo.success:
                photo = dataclasses.replace(photo, success=False, w2c=None,
                                            reason=f"verification: {candidates[0][0]} pose "
                                                   f"rejected")
            timing["verification"] = verification.ms
        if verification is not None and not verification.accepted:
            return result(False, f"verification: {verification.reason}", None, verification)
        return result(True, "", w2c, verification)
