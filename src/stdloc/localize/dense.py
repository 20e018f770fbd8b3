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
import torch.nn.functional as F

from stdloc.cameras import Camera
from stdloc.configs import check_keys
from stdloc.device import synchronize
from stdloc.gaussians import FeatureGaussians
from stdloc.geometry import lift_pixels
from stdloc.localize.matching import (
    dual_softmax,
    dual_softmax_mutual_nearest_neighbours,
    mutual_nearest_neighbours,
)
from stdloc.localize.pnp import DENSE_RANSAC, RansacConfig, estimate_absolute_pose
from stdloc.localize.timing import DENSE_TIMING_KEYS
from stdloc.ops import as_batch, normalize_channels, parabola_vertex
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
#: iterations. The paper's 8 px (:data:`~stdloc.localize.pnp.DENSE_RANSAC`) is 2 px at 160; on
#: the demo room's trained map (160 x 120 queries, ALIKE-t) 4 px gave lower errors at both 160
#: and 320 (``benchmarks/dense_eval.py``; see :class:`DenseConfig`). RANSAC runs on a seeded
#: subset of 2,000 of the matches (``max_sample_points``), the pose is then refined on the
#: inliers of all of them: on the demo room at fine 320 (8,157 median matches) dense PnP took
#: 31 instead of 83 ms; over 3 seeds the median error was 0.74 vs 0.735 cm and 0.232 vs
#: 0.223 deg, within the spread of the seeds (0.715-0.756 cm).
TUNED_DENSE_RANSAC = dataclasses.replace(DENSE_RANSAC, max_reproj_error=4.0,
                                         max_sample_points=2000)


@dataclass(frozen=True)
class DenseConfig:
    """Settings of the dense stage.

    Defaults: the paper's where it gives a value (fine resolution 640, coarse factor 8,
    temperature 0.1, 8x8 windows, 4 iterations indoor), plus stdloc's tuned additions. The
    paper's own settings are :data:`DENSE_PAPER_INDOOR` / :data:`DENSE_PAPER_OUTDOOR`.

    stdloc additions the paper does not specify: the validity rules (``min_alpha`` ..
    ``min_valid_fraction``), ``min_inliers`` / ``min_inlier_ratio``,
    ``reference_longest_edge`` / ``min_reproj_error``, ``rendered_window_margin``,
    ``coarse_antialias``, ``subpixel`` and ``symmetric_subpixel``.

    Tuning (``benchmarks/dense_eval.py`` on the demo room's trained map: 100k Feature
    Gaussians, ALIKE-t, 160 x 120 queries, 20 queries x 3 seeds, ground truth perturbed by
    3-5 cm and 1-3 deg, recall at 2 cm / 2 deg before: 0 %):

    * fine 160, 4 iterations: paper settings (8 px at 640 scaled to 2 px) 98 %, median
      1.30 cm / 0.32 deg; defaults 100 %, 1.22 cm / 0.31 deg.
    * fine 320, 1 iteration: paper settings (4 px) 58 %, 1.80 cm / 0.64 deg; defaults 95 %,
      0.77 cm / 0.27 deg.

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
            centre, which biases the matches towards zero motion; 4 covers the half cell.
            Measured with one iteration at fine 320 (20 queries, else the defaults): 2 cm /
            2 deg recall 60 % -> 85 % (95 % with ``min_inlier_ratio`` 0.1), median error
            1.65 -> 0.70 cm. It about doubles the fine-matching time (at 320: ~150 -> ~290
            ms, one thread), and near convergence it costs a little precision (at the
            ground-truth pose 0.3 -> 0.6 cm with integer matches), which later iterations
            do not lose: at 160 after 4 iterations the errors are the same.
        iterations: refinement iterations (paper: 4 indoor, 1 outdoor; 0 returns the
            initial pose unrefined).
        min_matches: fewer fine matches than this fails the iteration.
        min_inliers: fewer PnP inliers than this fails the iteration.
        min_inlier_ratio: a smaller fraction of PnP inliers among the matches fails the
            iteration. MNN always returns matches, even between unrelated feature maps; a
            correct alignment makes many of them agree with one pose, chance does not.
            Measured with the default threshold: random query features 1-2 % inliers,
            correct alignments 14-60 % at fine 320 and 32-71 % at 160 on the demo room, but
            6.5-9.2 % for the first iteration of 3 of the 9 temple-ring queries whose sparse
            pose was 7-14 cm off (0.1 stopped them there; their refined errors are
            0.3-0.9 cm). Hence 0.05 (was 0.1; 0.2 rejected a correct first iteration at
            320); the final pose is checked against the whole query by the Localizer's
            verification, which is what rejects chance poses.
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
            matches are about half a pixel accurate at any resolution; at 160, 0.75 px left
            2 of 60 queries unrefined (too few inliers). Unused when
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
            descriptor completely). The paper says "bilinear"; with a 3 px shift, plain
            sampling matched 47% of the fine pixels correctly, antialiased 92% (tested).
        subpixel: refine each fine match's query position to sub-pixel precision by fitting
            a parabola, per axis, to the similarity of the rendered feature with the query
            features at the matched pixel and its two neighbours (offset clipped to half a
            pixel). An stdloc addition, not in the paper: integer-pixel matches stop the
            iteration once the residual image motion is under half a pixel.
        symmetric_subpixel: with ``subpixel``, also fit the parabola the other way (the
            query feature against the rendered features around the rendered pixel) and use
            the mean of the two offsets (the second with its sign flipped). A similarity peak
            that is not symmetric (an edge, a blurrier rendered map) shifts both fits the same
            way in their own image, so the mean cancels that bias to first order. Measured at
            fine 160: at the ground-truth pose the median sub-pixel error 0.31 -> 0.22 px;
            after 4 iterations the worst of 60 queries 1.99 cm / 0.67 deg -> 1.73 cm / 0.55
            deg (medians unchanged); no difference at 320.
        window_batch: fine windows matched per batch (bounds memory; small batches keep their
            ``[batch, 64, 256]`` logits in cache: 32 instead of 2,048 took the demo's fine
            matching at 320 from 161 to 87 ms on 2 cores).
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
class DenseMatches:
    """Fine 2D-3D matches of one dense iteration (for PnP and visualisation).

    Attributes:
        query_uv: query pixel centres (+0.5) at the fine resolution. # [K, 2] float64
        rendered_uv: pixel centres in the image rendered at ``render_w2c``. # [K, 2] float64
        points3d: rendered pixels lifted with the rendered depth. # [K, 3] float64
        render_w2c: pose the features were rendered at. # [4, 4]
        inliers: PnP inlier flags (all False if PnP did not run or failed). # [K] bool
    """

    query_uv: np.ndarray
    rendered_uv: np.ndarray
    points3d: np.ndarray
    render_w2c: np.ndarray
    inliers: np.ndarray

    def __len__(self) -> int:
        return int(self.query_uv.shape[0])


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


def valid_depth_mask(
    depth: torch.Tensor, alpha: torch.Tensor, min_alpha: float = 0.5, min_depth: float = 1e-3,
    max_depth_jump: float | None = 0.05,
) -> torch.Tensor:
    """Rendered pixels whose expected depth can be lifted to a surface point.

    Args:
        depth: expected camera depth. # [H, W]
        alpha: accumulated opacity. # [H, W]
        min_alpha: minimum alpha.
        min_depth: depth must exceed this.
        max_depth_jump: maximum relative depth difference to each valid 4-neighbour (None:
            off); invalid neighbours and those outside the image do not count (the depth
            of a pixel at an alpha silhouette is its foreground's).

    Returns:
        Validity mask. # [H, W] bool
    """
    valid = (alpha >= min_alpha) & torch.isfinite(depth) & (depth > min_depth)
    if max_depth_jump is not None:
        d = torch.where(valid, depth, torch.zeros_like(depth))
        padded = F.pad(d[None, None], (1, 1, 1, 1))[0, 0]  # [H+2, W+2], 0 outside
        H, W = d.shape
        jump = torch.zeros_like(d)
        for dy, dx in ((0, 1), (2, 1), (1, 0), (1, 2)):
            n = padded[dy:dy + H, dx:dx + W]
            jump = torch.maximum(jump, torch.where(n > 0, (n - d).abs(), torch.zeros_like(d)))
        valid &= jump <= max_depth_jump * d
    return valid


def _window_pixels(cells: torch.Tensor, Wc: int, factor: int, window: int, H: int, W: int
                   ) -> tuple[torch.Tensor, torch.Tensor]:
    """Fine pixels of the window centred on each coarse cell.

    Args:
        cells: flat coarse-cell indices ``row * Wc + col``. # [K]

    Returns:
        ``(xy, inside)``: integer pixel ``(x, y)`` of every window pixel, row-major within a
        window # [K, window^2, 2] int64, and whether it lies in the image # [K, window^2] bool.
    """
    offs = torch.arange(window, device=cells.device) + (factor - window) // 2  # [w]
    oy, ox = torch.meshgrid(offs, offs, indexing="ij")
    x = (cells % Wc)[:, None] * factor + ox.reshape(1, -1)  # [K, w^2]
    y = (cells // Wc)[:, None] * factor + oy.reshape(1, -1)
    inside = (x >= 0) & (x < W) & (y >= 0) & (y < H)
    return torch.stack([x, y], -1), inside


def triangle_downsample(x: torch.Tensor, factor: int) -> torch.Tensor:
    """``F.interpolate(x, scale_factor=1 / factor, mode="bilinear", antialias=True)`` for
    sides that are multiples of ``factor``, as one depthwise convolution: the same triangle
    filter (support ``factor`` pixels each side) and the same renormalisation at the borders,
    equal to float precision (tested) and several times faster on the CPU, where the
    antialiased interpolation is slow on channels-last maps (``[1, 64, 240, 320]`` by 8: ~1
    instead of ~7 ms, 2 threads).

    Args:
        x: feature maps, ``H`` and ``W`` multiples of ``factor`` (a single channels-last map:
            batch it with :func:`stdloc.ops.as_batch`, not ``x[None]``). # [B, D, H, W]
        factor: integer downsampling factor.

    Returns:
        # [B, D, H / factor, W / factor]
    """
    B, D, H, W = x.shape
    if H % factor or W % factor:
        raise ValueError(f"sides {H}x{W} are not multiples of the factor {factor}")
    if factor == 1:
        return x
    t = torch.arange(-factor, 2 * factor, dtype=x.dtype, device=x.device)  # tap offsets
    w = (1 - (t - (factor - 1) / 2).abs() / factor).clamp_min(0)  # triangle at each centre
    taps = torch.nonzero(w).squeeze(1)
    lo, hi = int(taps[0]), int(taps[-1])
    w2 = torch.outer(w[lo:hi + 1], w[lo:hi + 1])  # [k, k]
    pad = factor - lo
    num = F.conv2d(x, w2.expand(D, 1, *w2.shape), stride=factor, padding=pad, groups=D)
    den = F.conv2d(x.new_ones(1, 1, H, W), w2[None, None], stride=factor, padding=pad)
    return num / den


def dense_matches(
    query: torch.Tensor,
    rendered: torch.Tensor,
    valid: torch.Tensor,
    config: DenseConfig = DENSE_INDOOR,
    *,
    query_flat: torch.Tensor | None = None,
    rendered_flat: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Coarse-to-fine mutual-nearest-neighbour matches between two fine feature maps.

    Args:
        query: query features, L2-normalised over D. # [D, H, W]
        rendered: rendered features, L2-normalised over D. # [D, H, W]
        valid: rendered pixels that may be matched. # [H, W] bool
        config: ``coarse_factor``, ``temperature``, ``window``, ``rendered_window_margin``,
            thresholds, ``min_valid_fraction``, ``window_batch``.
        query_flat: optional ``query`` as a contiguous channels-last table (row ``y * W +
            x``; computed if not given, pass it to reuse it). # [H*W, D]
        rendered_flat: the same for ``rendered``. # [H*W, D]

    Returns:
        ``(query_xy, rendered_xy)``: integer fine pixel indices ``(x, y)`` of the K matches
        (pixel centres are these + 0.5). # [K, 2] int64 each
    """
    if query.shape != rendered.shape or query.dim() != 3:
        raise ValueError(f"query and rendered must both be [D, H, W], got {tuple(query.shape)} "
                         f"and {tuple(rendered.shape)}")
    D, H, W = query.shape
    if valid.shape != (H, W):
        raise ValueError(f"valid must be [H={H}, W={W}], got {tuple(valid.shape)}")
    f = config.coarse_factor
    Hc, Wc = H // f, W // f
    empty = torch.zeros(0, 2, dtype=torch.long, device=query.device)
    if Hc == 0 or Wc == 0:
        raise ValueError(f"feature maps of {W}x{H} are smaller than one coarse cell ({f} px)")

    # coarse level: bilinear downsampling of the fine maps (cropped to whole cells)
    def coarse(x: torch.Tensor) -> torch.Tensor:
        x = as_batch(x[:, :Hc * f, :Wc * f])  # channels-last stays so (see as_batch)
        if config.coarse_antialias:
            x = triangle_downsample(x, f)[0]
        else:
            x = F.interpolate(x, size=(Hc, Wc), mode="bilinear", align_corners=False)[0]
        return F.normalize(x, dim=0).reshape(D, -1).T  # [Hc*Wc, D]

    qc, rc = coarse(query), coarse(rendered)
    frac = F.avg_pool2d(valid[None, None, :Hc * f, :Wc * f].to(query.dtype), f)[0, 0]
    cells_r = torch.nonzero(frac.reshape(-1) >= config.min_valid_fraction).squeeze(1)  # [Nv]
    if cells_r.numel() == 0:
        return empty, empty.clone()
    prob = dual_softmax(qc @ rc[cells_r].T, config.temperature)  # [Hc*Wc, Nv]
    ca, cb = mutual_nearest_neighbours(prob, config.coarse_threshold)
    cells_q, cells_r = ca, cells_r[cb]  # [K]
    del prob
    if cells_q.numel() == 0:
        return empty, empty.clone()

    # fine level: the window under each coarse match in both maps
    q_flat = _channels_last(query) if query_flat is None else query_flat  # [H*W, D]
    r_flat = _channels_last(rendered) if rendered_flat is None else rendered_flat
    # the window pixels of every match at once, then the matrices in cache-sized batches
    xy_q, in_q = _window_pixels(cells_q, Wc, f, config.window, H, W)  # [K, w^2, 2], [K, w^2]
    xy_r, in_r = _window_pixels(cells_r, Wc, f, config.window + 2 * config.rendered_window_margin,
                                H, W)  # [K, wr^2, 2], [K, wr^2]
    lin_q = xy_q[..., 1].clamp(0, H - 1) * W + xy_q[..., 0].clamp(0, W - 1)  # [K, w^2]
    lin_r = xy_r[..., 1].clamp(0, H - 1) * W + xy_r[..., 0].clamp(0, W - 1)  # [K, wr^2]
    ok_r = in_r & valid.reshape(-1)[lin_r]
    out_q, out_r = [], []
    for s in range(0, cells_q.numel(), config.window_batch):
        batch = slice(s, s + config.window_batch)
        # logits sim / temperature, the division folded into the smaller query block
        q_win = _rows(q_flat, lin_q[batch]) * (1.0 / config.temperature)  # [k, w^2, D]
        logits = q_win @ _rows(r_flat, lin_r[batch]).transpose(1, 2)  # [k, w^2, wr^2]
        mask_q = None if bool(in_q[batch].all()) else in_q[batch]  # inside: no row mask
        b, ia, ib = dual_softmax_mutual_nearest_neighbours(
            logits, mask_q, ok_r[batch], config.fine_threshold, overwrite=True,
            logit_bound=1.01 / config.temperature)  # unit features: |cosine| <= 1
        out_q.append(xy_q[batch][b, ia])
        out_r.append(xy_r[batch][b, ib])
    mq, mr = torch.cat(out_q), torch.cat(out_r)
    if config.window > f:  # overlapping windows can repeat a match
        key = torch.stack([mq[:, 1] * W + mq[:, 0], mr[:, 1] * W + mr[:, 0]], 1)
        key, first = _unique_rows(key)
        mq, mr = mq[first], mr[first]
    return mq, mr


def subpixel_offsets(feature_map: torch.Tensor, descriptors: torch.Tensor, xy: torch.Tensor,
                     *, flat: torch.Tensor | None = None) -> torch.Tensor:
    """Sub-pixel position of each descriptor's best match around an integer pixel.

    Per axis, a parabola through the cosine similarities at ``x - 1, x, x + 1`` (resp. y);
    its vertex gives the offset, clipped to ``[-0.5, 0.5]`` (0 at the image border or where
    the similarity is not peaked at ``x``).

    Args:
        feature_map: L2-normalised features. # [D, H, W]
        descriptors: L2-normalised descriptors matched to the pixels ``xy``. # [K, D]
        xy: integer pixels ``(x, y)``. # [K, 2] int64
        flat: optional ``feature_map`` as a contiguous channels-last table (see
            :func:`dense_matches`). # [H*W, D]

    Returns:
        Offsets to add to the pixel centres. # [K, 2] float64
    """
    D, H, W = feature_map.shape
    if flat is None:
        flat = _channels_last(feature_map)
    x, y = xy[:, 0], xy[:, 1]

    def sim(xx: torch.Tensor, yy: torch.Tensor) -> torch.Tensor:
        return (_rows(flat, yy * W + xx) * descriptors).sum(-1).to(torch.float64)

    s_0 = sim(x, y)
    offsets = torch.zeros(xy.shape[0], 2, dtype=torch.float64, device=xy.device)
    for axis, size in ((0, W), (1, H)):
        c = xy[:, axis]
        inner = (c > 0) & (c < size - 1)
        lo, hi = (c - 1).clamp(0, size - 1), (c + 1).clamp(0, size - 1)
        s_m = sim(lo, y) if axis == 0 else sim(x, lo)
        s_p = sim(hi, y) if axis == 0 else sim(x, hi)
        off = parabola_vertex(s_m, s_0, s_p, 1e-12)
        offsets[:, axis] = torch.where(inner, off, torch.zeros_like(off))
    return offsets


def _channels_last(x: torch.Tensor) -> torch.Tensor:
    """``[D, H, W]`` -> contiguous ``[H*W, D]`` (row gathers read whole descriptors)."""
    return x.reshape(x.shape[0], -1).T.contiguous()


def _rows(table: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """``table[index]`` for a 2D table and an index of any shape (via ``index_select``)."""
    return table.index_select(0, index.reshape(-1)).reshape(*index.shape, table.shape[1])


def _unique_rows(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Unique rows of ``x`` [K, 2] and the index of one occurrence of each."""
    uniq, inverse = torch.unique(x, dim=0, return_inverse=True)
    first = torch.full((uniq.shape[0],), x.shape[0], dtype=torch.long, device=x.device)
    first.scatter_reduce_(0, inverse, torch.arange(x.shape[0], device=x.device), "amin")
    return uniq, first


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
