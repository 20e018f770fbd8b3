"""The dense stage: align the query feature map with the rendered feature field (paper Sec. 3.4).

Each iteration, starting from a pose (the sparse stage's):

1. **Rasterization**: render features, depth and alpha of the Feature Gaussians at the current
   pose and the fine resolution (longest side 640), with the paper's two-step normalisation.
2. **Dense matching** (LoFTR-style, coarse to fine): downsample the query and the rendered
   feature maps bilinearly by 8 (longest side 80; antialiased, see
   :attr:`DenseConfig.coarse_antialias`) and renormalise; cosine similarity ->
   dual softmax (temperature 0.1) -> mutual nearest neighbours, over the rendered coarse cells
   whose fine pixels are mostly valid. For each coarse match take the 8x8 fine window under
   the query cell and the window under the rendered cell (stdloc: widened by a 4 px margin,
   :attr:`DenseConfig.rendered_window_margin`) and repeat similarity -> dual softmax -> MNN
   inside the windows (batched); then refine the query positions to sub-pixel precision
   (stdloc, :attr:`DenseConfig.subpixel`, :attr:`DenseConfig.symmetric_subpixel`).
3. **Dense PnP**: lift the rendered-side fine pixels (centres, +0.5) with the rendered depth
   through the current pose to world points and solve PoseLib RANSAC PnP against the matched
   query pixels. The inlier threshold is given for a reference resolution (640) and rescaled
   to the fine resolution (:meth:`DenseConfig.reprojection_threshold`).

:class:`DenseConfig`'s defaults are the paper's values plus stdloc's tuned additions;
:data:`DENSE_PAPER_INDOOR` / :data:`DENSE_PAPER_OUTDOOR` are the paper's settings as written.

A rendered pixel is *valid* when its alpha is at least ``min_alpha`` (0.5), its expected depth
is finite and above ``min_depth``, and (``max_depth_jump``) its depth differs by at most that
fraction from each valid 4-neighbour: at silhouettes the expected depth blends foreground and
background and lifts to a point on neither.

An iteration that renders nothing valid, finds fewer than ``min_matches`` matches or whose PnP
fails keeps the previous pose, is recorded with ``success=False`` and a reason, and ends the
refinement. The result's pose is the last successful iteration's, or the initial pose with
``refined=False``.

The pixel validity and step 2 (:func:`valid_depth_mask`, :func:`triangle_downsample`,
:func:`dense_matches`, :func:`subpixel_offsets`) and :class:`DenseMatches` live in
:mod:`stdloc.localize.dense_matching` and are re-exported here. How the defaults were measured:
``docs/tuning.md``.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from stdloc.cameras import Camera
from stdloc.configs import check_keys
from stdloc.device import synchronize
from stdloc.gaussians import FeatureGaussians
from stdloc.geometry import lift_pixels
from stdloc.localize.dense_matching import (
    DenseMatches,
    _channels_last,
    _rows,
    dense_matches,
    subpixel_offsets,
    triangle_downsample,
    valid_depth_mask,
)
from stdloc.localize.pnp import DENSE_RANSAC, RansacConfig, estimate_absolute_pose
from stdloc.localize.timing import DENSE_TIMING_KEYS
from stdloc.ops import normalize_channels
from stdloc.render import BACKENDS, render

__all__ = [
    "DENSE_INDOOR",
    "DENSE_OUTDOOR",
    "DENSE_PAPER_INDOOR",
    "DENSE_PAPER_OUTDOOR",
    "DENSE_PRESETS",
    "TUNED_DENSE_RANSAC",
    "DenseConfig",
    "DenseIteration",
    "DenseMatches",
    "DenseResult",
    "dense_matches",
    "refine_dense",
    "subpixel_offsets",
    "triangle_downsample",
    "valid_depth_mask",
]

logger = logging.getLogger(__name__)

#: stdloc's dense-stage RANSAC: 4 px at the reference resolution 640 (with
#: ``DenseConfig.reference_longest_edge=640``: 1 px at 160, 2 px at 320), 100-1,000
#: iterations, RANSAC on a seeded subset of 2,000 of the matches (``max_sample_points``), the
#: pose then refined on the inliers of all of them. The paper's is
#: :data:`~stdloc.localize.pnp.DENSE_RANSAC` (8 px). Measurements: ``docs/tuning.md``.
TUNED_DENSE_RANSAC = dataclasses.replace(DENSE_RANSAC, max_reproj_error=4.0,
                                         max_sample_points=2000)


@dataclass(frozen=True)
class DenseConfig:
    """Settings of the dense stage (how the defaults were measured: ``docs/tuning.md``).

    Defaults: the paper's where it gives a value (fine resolution 640, coarse factor 8,
    temperature 0.1, 8x8 windows, 4 iterations indoor), plus stdloc's tuned additions. The
    paper's own settings are :data:`DENSE_PAPER_INDOOR` / :data:`DENSE_PAPER_OUTDOOR`.

    stdloc additions the paper does not specify: the validity rules (``min_alpha`` ..
    ``min_valid_fraction``), ``min_inliers`` / ``min_inlier_ratio``,
    ``reference_longest_edge`` / ``min_reproj_error``, ``rendered_window_margin``,
    ``coarse_antialias``, ``subpixel`` and ``symmetric_subpixel``.

    Attributes:
        fine_longest_edge: longest side of the fine feature maps in pixels (paper: 640). The
            caller extracts the query features at ``camera.with_longest_edge(this)``; see
            :meth:`fine_camera`.
        coarse_factor: fine pixels per coarse cell along each axis (paper: 8, i.e. 80 px).
        temperature: dual-softmax temperature at both levels (paper: 0.1).
        window: side of the fine window per coarse match, centred on the coarse cell
            (paper: 8, the cell itself).
        rendered_window_margin: the rendered-side window extends this many pixels beyond the
            query-side window on every side (``window + 2 * margin`` square; paper: 0). A
            coarse match leaves a residual shift of up to half a cell (4 px) between the two
            cells, so with equal windows the query pixels near a window's border have their
            counterpart outside the rendered window and match a wrong pixel nearer the
            centre, which biases the matches towards zero motion; 4 covers the half cell,
            at about twice the fine-matching time.
        iterations: refinement iterations (paper: 4 indoor, 1 outdoor; 0 returns the
            initial pose unrefined).
        min_matches: fewer fine matches than this fails the iteration.
        min_inliers: fewer PnP inliers than this fails the iteration.
        min_inlier_ratio: a smaller fraction of PnP inliers among the matches fails the
            iteration. MNN always returns matches, even between unrelated feature maps; a
            correct alignment makes many of them agree with one pose, chance does not
            (random query features: 1-2 % inliers). The final pose is checked against the
            whole query by the Localizer's verification, which is what rejects chance poses.
        ransac: PnP RANSAC settings (default :data:`TUNED_DENSE_RANSAC`: 4 px at 640,
            100-1,000 iterations; the paper's is :data:`~stdloc.localize.pnp.DENSE_RANSAC`,
            8 px). With ``reference_longest_edge`` set, ``max_reproj_error`` is in pixels of
            that resolution and is rescaled to the fine resolution the stage runs at (see
            :meth:`reprojection_threshold`).
        reference_longest_edge: the longest image side ``ransac.max_reproj_error`` is given
            for (default 640, the paper's fine resolution). The inlier threshold used is
            ``max(min_reproj_error, max_reproj_error * fine / reference_longest_edge)`` with
            ``fine`` the longest side of the camera passed to :func:`refine_dense`, so one
            setting means the same angular tolerance at every fine resolution (4 px at 640 is
            1 px at 160). None: ``max_reproj_error`` is used as is, in fine pixels (the
            paper's setting, given for 640).
        min_reproj_error: floor of the rescaled threshold in fine pixels (default 1): the
            matches are about half a pixel accurate at any resolution. Unused when
            ``reference_longest_edge`` is None.
        backend: render backend (see :func:`stdloc.render.render`).
        coarse_threshold: minimum coarse dual-softmax probability of a match (None: any > 0).
        fine_threshold: minimum fine dual-softmax probability of a match (None: any > 0).
        min_alpha: rendered pixels with lower accumulated opacity are invalid.
        min_depth: rendered pixels with expected depth at or below this are invalid.
        max_depth_jump: rendered pixels whose depth differs from a 4-neighbour's by more than
            this fraction of their own depth are invalid (None: no check).
        min_valid_fraction: a rendered coarse cell takes part in coarse matching when at least
            this fraction of its fine pixels is valid.
        coarse_antialias: downsample with ``F.interpolate(..., mode="bilinear",
            antialias=True)``, i.e. a bilinear (triangle) filter widened to the downsampling
            factor, instead of plain bilinear point sampling (which reads only the 2x2 fine
            pixels at each cell centre, so a sub-cell image shift changes the coarse
            descriptor completely). The paper says "bilinear".
        subpixel: refine each fine match's query position to sub-pixel precision by fitting
            a parabola, per axis, to the similarity of the rendered feature with the query
            features at the matched pixel and its two neighbours (offset clipped to half a
            pixel). An stdloc addition, not in the paper: integer-pixel matches stop the
            iteration once the residual image motion is under half a pixel.
        symmetric_subpixel: with ``subpixel``, also fit the parabola the other way (the
            query feature against the rendered features around the rendered pixel) and use
            the mean of the two offsets (the second with its sign flipped). A similarity peak
            that is not symmetric (an edge, a blurrier rendered map) shifts both fits the same
            way in their own image, so the mean cancels that bias to first order.
        window_batch: fine windows matched per batch (bounds memory; small batches keep their
            ``[batch, 64, 256]`` logits in cache).
    """

    fine_longest_edge: int = 640
    coarse_factor: int = 8
    temperature: float = 0.1
    window: int = 8
    rendered_window_margin: int = 4
    iterations: int = 4
    min_matches: int = 20
    min_inliers: int = 20
    min_inlier_ratio: float = 0.05
    ransac: RansacConfig = TUNED_DENSE_RANSAC
    reference_longest_edge: int | None = 640
    min_reproj_error: float = 1.0
    backend: str = "auto"
    coarse_threshold: float | None = None
    fine_threshold: float | None = None
    min_alpha: float = 0.5
    min_depth: float = 1e-3
    max_depth_jump: float | None = 0.05
    min_valid_fraction: float = 0.5
    coarse_antialias: bool = True
    subpixel: bool = True
    symmetric_subpixel: bool = True
    window_batch: int = 32

    def __post_init__(self) -> None:
        checks = {
            "fine_longest_edge": self.fine_longest_edge >= self.coarse_factor,
            "coarse_factor": self.coarse_factor >= 1,
            "temperature": self.temperature > 0,
            "window": self.window >= 1,
            "rendered_window_margin": self.rendered_window_margin >= 0,
            "iterations": self.iterations >= 0,
            "min_matches": self.min_matches >= 4,
            "min_inliers": self.min_inliers >= 4,
            "min_inlier_ratio": 0.0 <= self.min_inlier_ratio <= 1.0,
            "reference_longest_edge": (self.reference_longest_edge is None
                                       or self.reference_longest_edge >= 1),
            "min_reproj_error": self.min_reproj_error > 0,
            "min_alpha": 0.0 <= self.min_alpha <= 1.0,
            "min_depth": self.min_depth >= 0.0,
            "max_depth_jump": self.max_depth_jump is None or self.max_depth_jump > 0,
            "min_valid_fraction": 0.0 < self.min_valid_fraction <= 1.0,
            "window_batch": self.window_batch >= 1,
        }
        bad = [f"{k}={getattr(self, k)!r}" for k, ok in checks.items() if not ok]
        if bad:
            raise ValueError(f"invalid DenseConfig values: {', '.join(bad)}")
        if self.backend not in BACKENDS:
            raise ValueError(f"unknown render backend {self.backend!r}; expected one of "
                             f"{BACKENDS}")
        if not isinstance(self.ransac, RansacConfig):
            raise TypeError(f"DenseConfig.ransac must be a RansacConfig, got "
                            f"{type(self.ransac).__name__}")

    def fine_camera(self, camera: Camera) -> Camera:
        """``camera`` rescaled to the fine resolution (longest side ``fine_longest_edge``)."""
        return camera.with_longest_edge(self.fine_longest_edge)

    def reprojection_threshold(self, fine_longest_edge: int | None = None) -> float:
        """PnP inlier threshold in pixels at a fine resolution (longest side
        ``fine_longest_edge``, default :attr:`fine_longest_edge`).

        ``ransac.max_reproj_error`` as is when ``reference_longest_edge`` is None, else
        rescaled from ``reference_longest_edge`` to ``fine_longest_edge`` and floored at
        ``min_reproj_error``.
        """
        thr = self.ransac.max_reproj_error
        if self.reference_longest_edge is None:
            return thr
        fine = self.fine_longest_edge if fine_longest_edge is None else fine_longest_edge
        return max(self.min_reproj_error, thr * fine / self.reference_longest_edge)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (``ransac`` nested)."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> DenseConfig:
        """Inverse of :meth:`to_dict`; unknown keys (also in ``ransac``) raise ``ValueError``."""
        data = dict(data)
        check_keys(cls, data)
        if isinstance(data.get("ransac"), Mapping):
            data["ransac"] = RansacConfig.from_dict(data["ransac"], "DenseConfig.ransac")
        return cls(**data)


#: 7-Scenes setting of the paper (4 iterations) with stdloc's tuned defaults.
DENSE_INDOOR = DenseConfig(iterations=4)
#: Cambridge Landmarks setting of the paper (1 iteration) with stdloc's tuned defaults.
DENSE_OUTDOOR = DenseConfig(iterations=1)
#: The paper's dense stage as written, indoor (4 iterations): 8 px RANSAC threshold in fine
#: pixels (meant for 640), 8x8 windows on both sides, plain bilinear downsampling, integer
#: matches. stdloc's validity rules and inlier guards (not in the paper) stay on.
DENSE_PAPER_INDOOR = DenseConfig(
    iterations=4, ransac=DENSE_RANSAC, reference_longest_edge=None, rendered_window_margin=0,
    coarse_antialias=False, subpixel=False, symmetric_subpixel=False)
#: The paper's dense stage as written, outdoor (1 iteration).
DENSE_PAPER_OUTDOOR = dataclasses.replace(DENSE_PAPER_INDOOR, iterations=1)
DENSE_PRESETS: dict[str, DenseConfig] = {
    "indoor": DENSE_INDOOR, "outdoor": DENSE_OUTDOOR,
    "paper-indoor": DENSE_PAPER_INDOOR, "paper-outdoor": DENSE_PAPER_OUTDOOR}



@dataclass(frozen=True, eq=False)
class DenseIteration:
    """One dense iteration.

    Attributes:
        w2c: pose estimated by this iteration, None if it failed. # [4, 4] float64
        num_matches: fine matches found (after dropping invalid rendered pixels).
        num_inliers: PnP inliers (0 if PnP found no pose).
        success: whether the iteration produced a pose.
        reason: why it failed ("" on success).
        timing_ms: milliseconds spent in ``"rasterization"``, ``"dense_matching"`` and
            ``"dense_pnp"`` (0 for stages not reached).
    """

    w2c: np.ndarray | None
    num_matches: int
    num_inliers: int
    success: bool
    reason: str
    timing_ms: dict[str, float] = field(
        default_factory=lambda: dict.fromkeys(DENSE_TIMING_KEYS, 0.0))


@dataclass(frozen=True, eq=False)
class DenseResult:
    """Outcome of :func:`refine_dense`.

    Attributes:
        w2c: final pose: the last successful iteration's, else the initial pose. # [4, 4]
        refined: whether at least one iteration succeeded (False: ``w2c`` is the input pose).
        iterations: every iteration run, in order; a failed one is the last.
        matches: the matches of the last iteration that reached matching, or None.
    """

    w2c: np.ndarray
    refined: bool
    iterations: list[DenseIteration]
    matches: DenseMatches | None = None

    @property
    def success(self) -> bool:
        """Whether every iteration that ran succeeded (the refinement ran to the end)."""
        return bool(self.iterations) and all(it.success for it in self.iterations)

    @property
    def reason(self) -> str:
        """The failure reason of the iteration that stopped the refinement ("" if none)."""
        failed = [it for it in self.iterations if not it.success]
        return f"dense iteration {len(self.iterations)}: {failed[-1].reason}" if failed else ""

    @property
    def num_inliers(self) -> int:
        """PnP inliers of the last successful iteration (0 if none)."""
        ok = [it for it in self.iterations if it.success]
        return ok[-1].num_inliers if ok else 0

    @property
    def timing_ms(self) -> dict[str, float]:
        """Per-stage milliseconds summed over iterations."""
        return {k: sum(it.timing_ms.get(k, 0.0) for it in self.iterations)
                for k in DENSE_TIMING_KEYS}

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready summary: final pose, outcome, timings and every iteration (no matches)."""
        return {
            "w2c": self.w2c.tolist(), "refined": self.refined, "success": self.success,
            "reason": self.reason, "num_inliers": self.num_inliers,
            "timing_ms": self.timing_ms,
            "iterations": [
                {"w2c": None if it.w2c is None else it.w2c.tolist(),
                 "num_matches": it.num_matches, "num_inliers": it.num_inliers,
                 "success": it.success, "reason": it.reason, "timing_ms": dict(it.timing_ms)}
                for it in self.iterations],
        }


def _check_inputs(gaussians: FeatureGaussians, query_features: torch.Tensor, camera: Camera,
                  init_w2c: np.ndarray) -> np.ndarray:
    """Validate the inputs of :func:`refine_dense`; return ``init_w2c`` as float64 [4, 4]."""
    if not isinstance(query_features, torch.Tensor) or query_features.dim() != 3:
        got = (tuple(query_features.shape) if hasattr(query_features, "shape")
               else type(query_features).__name__)
        raise ValueError(f"query_features must be a tensor [D, H, W], got {got}")
    dim, H, W = query_features.shape
    camera.check_image_size(W, H, "query_features")
    if dim != gaussians.feature_dim:
        raise ValueError(f"query_features have D={dim} channels but the map's features have "
                         f"D={gaussians.feature_dim}")
    w2c = np.asarray(init_w2c, dtype=np.float64)
    if w2c.shape != (4, 4):
        raise ValueError(f"init_w2c must have shape (4, 4), got {w2c.shape}")
    camera.with_pose(w2c)  # raises on a non-finite or non-rigid pose
    return w2c


def refine_dense(
    gaussians: FeatureGaussians,
    query_features: torch.Tensor,
    camera: Camera,
    init_w2c: np.ndarray,
    config: DenseConfig = DENSE_INDOOR,
) -> DenseResult:
    """Refine a pose by iterated dense matching against the rendered feature field.

    Args:
        gaussians: the map (its device and dtype decide where rendering and matching run).
        query_features: the query's dense descriptors at the fine resolution, L2-normalised
            over D (renormalised here). # [D, Hf, Wf]
        camera: intrinsics at the fine resolution ``Wf x Hf``; its pose is ignored.
        init_w2c: initial world-to-camera pose, e.g. the sparse stage's. # [4, 4]
        config: dense-stage settings.

    Returns:
        A :class:`DenseResult`; never raises for a failed refinement (see the module
        docstring), and its pose is the initial one when no iteration succeeded.

    Raises:
        ValueError: ``query_features`` is not [D, H, W] at the camera's resolution, its D
            differs from the map's, or ``init_w2c`` is not a finite rigid 4x4 transform.
    """
    w2c = _check_inputs(gaussians, query_features, camera, init_w2c)
    if max(camera.width, camera.height) != config.fine_longest_edge:
        logger.debug("dense stage at %dx%d, config.fine_longest_edge=%d", camera.width,
                     camera.height, config.fine_longest_edge)
    device, dtype = gaussians.device, gaussians.means.dtype
    query = normalize_channels(query_features.detach().to(device=device, dtype=dtype), 0)
    iterations: list[DenseIteration] = []
    matches: DenseMatches | None = None
    refined = False
    query_flat = _channels_last(query)  # [Hf*Wf, D], shared by all iterations
    for i in range(config.iterations):
        it, it_matches = _iterate(gaussians, query, camera, w2c, config, query_flat)
        iterations.append(it)
        matches = it_matches if it_matches is not None else matches
        logger.debug("dense iteration %d: %d matches, %d inliers, %s", i + 1, it.num_matches,
                     it.num_inliers, "ok" if it.success else it.reason)
        if not it.success:
            break
        w2c, refined = it.w2c, True
    return DenseResult(w2c.copy(), refined, iterations, matches)


def _iterate(gaussians: FeatureGaussians, query: torch.Tensor, camera: Camera,
             w2c: np.ndarray, config: DenseConfig, query_flat: torch.Tensor | None = None
             ) -> tuple[DenseIteration, DenseMatches | None]:
    """One render -> match -> PnP iteration from ``w2c`` (``query_flat``: the query as a
    channels-last table, computed if None)."""
    if query_flat is None:
        query_flat = _channels_last(query)
    timing = dict.fromkeys(DENSE_TIMING_KEYS, 0.0)
    device = query.device

    def fail(reason: str, num_matches: int = 0, num_inliers: int = 0) -> DenseIteration:
        return DenseIteration(None, num_matches, num_inliers, False, reason, timing)

    if len(gaussians) == 0:
        return fail("empty map: no Gaussians to render"), None
    t0 = time.perf_counter()
    with torch.no_grad():
        out = render(gaussians, camera.with_pose(w2c), backend=config.backend,
                     render_features=True, normalize_features=True, render_rgb=False)
        synchronize(device)
        t1 = time.perf_counter()
        timing["rasterization"] = (t1 - t0) * 1e3
        valid = valid_depth_mask(out.depth, out.alpha, config.min_alpha, config.min_depth,
                                 config.max_depth_jump)
        num_valid = int(valid.sum())
        if num_valid == 0:
            timing["dense_matching"] = (time.perf_counter() - t1) * 1e3
            return fail(f"empty render: no pixel with alpha >= {config.min_alpha} and valid "
                        "depth at the current pose"), None
        rendered = out.features.permute(2, 0, 1)  # [D, H, W]
        r_flat = out.features.reshape(-1, out.features.shape[-1]).contiguous()  # [H*W, D]
        mq, mr = dense_matches(query, rendered, valid, config, query_flat=query_flat,
                               rendered_flat=r_flat)
        depth = out.depth[mr[:, 1], mr[:, 0]]  # [K]
        q_uv = mq.to(torch.float64) + 0.5  # [K, 2]
        if config.subpixel:
            W = camera.width
            lin_q, lin_r = mq[:, 1] * W + mq[:, 0], mr[:, 1] * W + mr[:, 0]
            off = subpixel_offsets(query, _rows(r_flat, lin_r), mq, flat=query_flat)
            if config.symmetric_subpixel:
                off = 0.5 * (off - subpixel_offsets(rendered, _rows(query_flat, lin_q), mr,
                                                    flat=r_flat))
            q_uv = q_uv + off
        synchronize(device)
    t2 = time.perf_counter()
    timing["dense_matching"] = (t2 - t1) * 1e3
    k = int(mq.shape[0])
    q_uv = q_uv.cpu().numpy()
    r_uv = mr.cpu().numpy().astype(np.float64) + 0.5
    xyz = lift_pixels(r_uv, depth.cpu().numpy().astype(np.float64), camera.K, w2c)  # [K, 3]
    no_inliers = np.zeros(k, dtype=bool)
    if k < config.min_matches:
        m = DenseMatches(q_uv, r_uv, xyz, w2c.copy(), no_inliers)
        return fail(f"too few dense matches ({k} < {config.min_matches}; {num_valid} valid "
                    "rendered pixels)", k), m
    thr = config.reprojection_threshold(max(camera.width, camera.height))
    ransac = (config.ransac if thr == config.ransac.max_reproj_error
              else dataclasses.replace(config.ransac, max_reproj_error=thr))
    est = estimate_absolute_pose(q_uv, xyz, camera, ransac)
    timing["dense_pnp"] = (time.perf_counter() - t2) * 1e3
    m = DenseMatches(q_uv, r_uv, xyz, w2c.copy(), est.inliers)
    if not est.success:
        return fail(f"dense PnP failed: {est.reason}", k, est.num_inliers), m
    if est.num_inliers < config.min_inliers or est.num_inliers < config.min_inlier_ratio * k:
        return fail(f"dense PnP failed: {est.num_inliers} inliers of {k} matches (need "
                    f"{config.min_inliers} and a ratio of {config.min_inlier_ratio})", k,
                    est.num_inliers), m
    return DenseIteration(est.w2c, k, est.num_inliers, True, "", timing), m
