"""Settings of the dense stage (:mod:`stdloc.localize.dense`): :class:`DenseConfig` and its
presets, the paper's as written and stdloc's tuned defaults (measured in docs/tuning.md)."""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from stdloc.cameras import Camera
from stdloc.localize.pnp import DENSE_RANSAC, RansacConfig, with_nested_ransac
from stdloc.render import BACKENDS

__all__ = ["DENSE_INDOOR", "DENSE_OUTDOOR", "DENSE_PAPER_INDOOR", "DENSE_PAPER_OUTDOOR",
           "DENSE_PRESETS", "TUNED_DENSE_RANSAC", "DenseConfig"]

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
        return with_nested_ransac(cls, data)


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
