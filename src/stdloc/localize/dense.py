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
refinement. So does a PnP pose that **moves without evidence** (:func:`move_evidence`): it
shifts the matched points by more than the inlier threshold (median, pixels) but explains no
more matches than the pose the iteration started from (whose matches reproject onto their
rendered pixels); a move is only worth making when it explains more of what was matched.
The result's pose is the last successful iteration's, or the initial pose with
``refined=False``.

The pixel validity and step 2 (:func:`valid_depth_mask`, :func:`triangle_downsample`,
:func:`dense_matches`, :func:`subpixel_offsets`) and :class:`DenseMatches` live in
:mod:`stdloc.localize.dense_matching`, :class:`DenseConfig` and its presets in
:mod:`stdloc.localize.dense_config`; both are re-exported here. How the defaults were measured:
``docs/tuning.md``.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from stdloc.cameras import Camera
from stdloc.device import synchronize
from stdloc.gaussians import FeatureGaussians
from stdloc.geometry import lift_pixels, project_points
from stdloc.localize.cancel import StopCheck, check_stop
from stdloc.localize.dense_config import (
    DENSE_INDOOR,
    DENSE_OUTDOOR,
    DENSE_PAPER_INDOOR,
    DENSE_PAPER_OUTDOOR,
    DENSE_PRESETS,
    TUNED_DENSE_RANSAC,
    DenseConfig,
)
from stdloc.localize.dense_matching import (
    DenseMatches,
    channels_last,
    dense_matches,
    gather_rows,
    subpixel_offsets,
    triangle_downsample,
    valid_depth_mask,
)
from stdloc.localize.pnp import estimate_absolute_pose
from stdloc.localize.timing import DENSE_TIMING_KEYS
from stdloc.render import render
from stdloc.tensor_ops import normalize_channels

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
    "move_evidence",
    "refine_dense",
    "subpixel_offsets",
    "triangle_downsample",
    "valid_depth_mask",
]

logger = logging.getLogger(__name__)

@dataclass(frozen=True, eq=False)
class DenseIteration:
    """One dense iteration.

    Attributes:
        w2c: pose estimated by this iteration, None if it failed. # [4, 4] float64
        num_matches: fine matches found (after dropping invalid rendered pixels).
        num_inliers: PnP inliers (0 if PnP found no pose).
        start_support: matches within the inlier threshold at the pose the iteration
            started from (0 when matching did not run).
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
    start_support: int = 0


def move_evidence(query_uv: np.ndarray, rendered_uv: np.ndarray, points3d: np.ndarray,
                  K: np.ndarray, w2c: np.ndarray, threshold_px: float) -> tuple[int, float]:
    """What the render pose explains, and how far the PnP pose ``w2c`` moves from it.

    The matches' world points reproject onto their rendered pixels at the render pose, so the
    render pose explains the matches whose query pixel lies within ``threshold_px`` of its
    rendered one; ``w2c`` moves the points by the median shift of their reprojections. A move
    beyond ``threshold_px`` that explains no more matches than the start has no evidence.

    Args:
        query_uv, rendered_uv: matched pixels. # [K, 2] each
        points3d: the rendered side lifted to the world. # [K, 3]
        K: intrinsics of both images. # [3, 3]
        w2c: the PnP pose. # [4, 4]
        threshold_px: the PnP inlier threshold.

    Returns:
        ``(start_support, shift_px)``.
    """
    start_support = int((np.linalg.norm(query_uv - rendered_uv, axis=1) <= threshold_px).sum())
    uv, _ = project_points(points3d, K, w2c)
    shift = float(np.median(np.linalg.norm(uv - rendered_uv, axis=1))) if len(uv) else 0.0
    return start_support, shift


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
                 "start_support": it.start_support, "success": it.success,
                 "reason": it.reason, "timing_ms": dict(it.timing_ms)}
                for it in self.iterations],
        }


def _check_inputs(gaussians: FeatureGaussians, query_features: torch.Tensor, camera: Camera,
                  init_w2c: np.ndarray, feature_decoder: torch.Tensor | None = None
                  ) -> np.ndarray:
    """Validate the inputs of :func:`refine_dense`; return ``init_w2c`` as float64 [4, 4]."""
    if not isinstance(query_features, torch.Tensor) or query_features.dim() != 3:
        got = (tuple(query_features.shape) if hasattr(query_features, "shape")
               else type(query_features).__name__)
        raise ValueError(f"query_features must be a tensor [D, H, W], got {got}")
    dim, H, W = query_features.shape
    camera.check_image_size(W, H, "query_features")
    map_dim = gaussians.feature_dim if feature_decoder is None else feature_decoder.shape[0]
    if dim != map_dim:
        raise ValueError(f"query_features have D={dim} channels but the map's features have "
                         f"D={map_dim}")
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
    *,
    should_stop: StopCheck | None = None,
    feature_decoder: torch.Tensor | None = None,
) -> DenseResult:
    """Refine a pose by iterated dense matching against the rendered feature field.

    Args:
        gaussians: the map (its device and dtype decide where rendering and matching run).
        query_features: the query's dense descriptors at the fine resolution, L2-normalised
            over D (renormalised here). # [D, Hf, Wf]
        camera: intrinsics at the fine resolution ``Wf x Hf``; its pose is ignored.
        init_w2c: initial world-to-camera pose, e.g. the sparse stage's. # [4, 4]
        config: dense-stage settings.
        should_stop: checked before each iteration (:mod:`stdloc.localize.cancel`).
        feature_decoder: the decoder of a low-dimensional map (the Gaussians then hold its
            ``d``-dim features; see :func:`stdloc.render.render`). # [D, d]

    Returns:
        A :class:`DenseResult`; never raises for a failed refinement (see the module
        docstring), and its pose is the initial one when no iteration succeeded.

    Raises:
        ValueError: ``query_features`` is not [D, H, W] at the camera's resolution, its D
            differs from the map's, or ``init_w2c`` is not a finite rigid 4x4 transform.
        LocalizationCancelledError: ``should_stop`` answered True.
    """
    w2c = _check_inputs(gaussians, query_features, camera, init_w2c, feature_decoder)
    if max(camera.width, camera.height) != config.fine_longest_edge:
        logger.debug("dense stage at %dx%d, config.fine_longest_edge=%d", camera.width,
                     camera.height, config.fine_longest_edge)
    device, dtype = gaussians.device, gaussians.means.dtype
    query = normalize_channels(query_features.detach().to(device=device, dtype=dtype), 0)
    iterations: list[DenseIteration] = []
    matches: DenseMatches | None = None
    refined = False
    query_flat = channels_last(query)  # [Hf*Wf, D], shared by all iterations
    for i in range(config.iterations):
        check_stop(should_stop, f"dense iteration {i + 1}")
        it, it_matches = _iterate(gaussians, query, camera, w2c, config, query_flat,
                                  feature_decoder)
        iterations.append(it)
        matches = it_matches if it_matches is not None else matches
        logger.debug("dense iteration %d: %d matches, %d inliers, %s", i + 1, it.num_matches,
                     it.num_inliers, "ok" if it.success else it.reason)
        if not it.success:
            break
        w2c, refined = it.w2c, True
    return DenseResult(w2c.copy(), refined, iterations, matches)


def _iterate(gaussians: FeatureGaussians, query: torch.Tensor, camera: Camera,
             w2c: np.ndarray, config: DenseConfig, query_flat: torch.Tensor | None = None,
             feature_decoder: torch.Tensor | None = None
             ) -> tuple[DenseIteration, DenseMatches | None]:
    """One render -> match -> PnP iteration from ``w2c`` (``query_flat``: the query as a
    channels-last table, computed if None)."""
    if query_flat is None:
        query_flat = channels_last(query)
    timing = dict.fromkeys(DENSE_TIMING_KEYS, 0.0)
    device = query.device

    def fail(reason: str, num_matches: int = 0, num_inliers: int = 0) -> DenseIteration:
        return DenseIteration(None, num_matches, num_inliers, False, reason, timing)

    if len(gaussians) == 0:
        return fail("empty map: no Gaussians to render"), None
    t0 = time.perf_counter()
    with torch.no_grad():
        out = render(gaussians, camera.with_pose(w2c), backend=config.backend,
                     render_features=True, normalize_features=True, render_rgb=False,
                     feature_decoder=feature_decoder)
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
            off = subpixel_offsets(query, gather_rows(r_flat, lin_r), mq, flat=query_flat)
            if config.symmetric_subpixel:
                off = 0.5 * (off - subpixel_offsets(rendered, gather_rows(query_flat, lin_q), mr,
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
    support, shift = move_evidence(q_uv, r_uv, xyz, camera.K, est.w2c, thr)
    if shift > thr and est.num_inliers <= support:
        return dataclasses.replace(
            fail(f"no evidence for the move: the PnP pose shifts the matches by {shift:.1f} px "
                 f"but explains {est.num_inliers} of {k}, no more than the start pose's "
                 f"{support}", k, est.num_inliers), start_support=support), m
    return DenseIteration(est.w2c, k, est.num_inliers, True, "", timing, support), m
