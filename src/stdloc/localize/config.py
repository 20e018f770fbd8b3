"""The localizer's settings (:class:`LocalizerConfig`) and their flat form for the command
line and recipes (:meth:`LocalizerConfig.from_options`)."""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from stdloc.configs import check_override_types, check_values
from stdloc.localize.dense import DenseConfig
from stdloc.localize.photos import PhotoConfig
from stdloc.localize.sparse import SparseConfig
from stdloc.localize.verify import VerifyConfig

__all__ = ["LocalizerConfig", "RoutingConfig", "photo_config_from_option"]


@dataclass(frozen=True)
class RoutingConfig:
    """How a chunked map (:mod:`stdloc.chunkmap`) chooses the chunks a query is localized in
    (:class:`~stdloc.localize.chunked.ChunkedLocalizer`; no effect on an ordinary map).

    Attributes:
        shortlist: photos of all chunks the routing index returns; each is ranked by its
            mutual nearest neighbours with the query, and a chunk scores its best photo's.
        max_chunks: the most chunks a query is tried in, best score first, until one
            verifies a pose.
        min_score_ratio: a later chunk is tried only if its score is at least this share of
            the best chunk's (a query near a boundary scores two chunks alike; a chunk far
            behind holds no view of it).
        max_loaded: chunk localizers kept in memory (the least recently used is dropped).
        min_match_ratio: a query whose best routed photo has fewer mutual matches than this
            share of the map's typical photo-to-photo count (``routing.npz``'s
            ``match_scale``) fails at once, without trying a chunk: a junk image then costs
            the routing alone. 0 turns the gate off. On the real scenes measured (temple-ring,
            herz-jesus-p25, each fold) real queries had 0.83-0.97 of the scale, uniform noise
            0.00-0.01 and photos of another scene 0.14-0.22; on the synthetic rooms, whose
            textures are noise-like, real queries 0.53-0.67 and noise 0.16-0.32, so 0.1
            stops noise on real scenes only and never came near a real query
            (docs/tuning.md).
        retry_match_ratio: a later chunk is tried only if its score also reaches this share
            of ``match_scale``. A query that failed in its best chunk is tried again only where
            a photo sees it well: on the maps measured real queries' best chunks kept
            0.44-0.97 of the scale and their overlapping second chunks up to 0.92, while
            uniform noise and other scenes' photos kept at most 0.32, so a junk image that
            passes the gate (a synthetic room's noise-like textures) costs one chunk, not
            ``max_chunks``. With ``photos_first``, a chunk whose routed photos give no
            verified pose runs its other stages only if its score reaches this share too:
            on the synthetic buildings measured (16-40 queries each at 160 px, 30 each at
            1,000 and 2,000 views) no query below it was localized by those stages, and
            uniform noise scored 0.16-0.36.
        photos_first: a chunk starts with the photo refinement from the routing's own
            ranking of its photos (the shortlisted photos of that chunk, most mutual matches
            first), verified; its sparse stage runs only when that fails. The routing has
            ranked those photos as retrieval by descriptors would, so the chunk neither runs
            its sparse stage for a pose to choose photos by nor ranks them again. False: the
            sparse stage first, as on an ordinary map (docs/tuning.md measures both).
    """

    shortlist: int = 20
    max_chunks: int = 2
    min_score_ratio: float = 0.5
    max_loaded: int = 3
    min_match_ratio: float = 0.1
    retry_match_ratio: float = 0.4
    photos_first: bool = True

    def __post_init__(self) -> None:
        check_values(self, {"shortlist": (self.shortlist >= 1, ">= 1"),
                            "max_chunks": (self.max_chunks >= 1, ">= 1"),
                            "min_score_ratio": (0 <= self.min_score_ratio <= 1, "in [0, 1]"),
                            "max_loaded": (self.max_loaded >= 1, ">= 1"),
                            "min_match_ratio": (0 <= self.min_match_ratio <= 1, "in [0, 1]"),
                            "retry_match_ratio": (0 <= self.retry_match_ratio <= 1,
                                                  "in [0, 1]")})


def photo_config_from_option(value: bool | Mapping[str, Any] | None) -> PhotoConfig | None:
    """The photo refinement's settings of a ``photos`` option: False (None) or True (the
    defaults), or a table of :class:`PhotoConfig` fields over the defaults.

    Raises:
        ValueError: a table key that is no field, or a value of another type than the
            field's (naming both).
    """
    if value is None or isinstance(value, bool):
        return PhotoConfig() if value in (None, True) else None
    if not isinstance(value, Mapping):
        raise ValueError(f"localizer option 'photos': expected true, false or a table of "
                         f"PhotoConfig fields, got {value!r}")
    defaults = PhotoConfig()
    flat = {k: v for k, v in value.items() if k != "ransac"}
    check_override_types(defaults, {k: v for k, v in flat.items()
                                    if k in PhotoConfig.__dataclass_fields__}, "photos")
    data = defaults.to_dict()
    data.update(flat)
    if "ransac" in value:
        data["ransac"] = {**data["ransac"], **dict(value["ransac"])}
    return PhotoConfig.from_dict(data)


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
        routing: how a chunked map routes a query to its chunks (:class:`RoutingConfig`).
        query_turns: quarter turns (counter-clockwise, each 1, 2 or 3) at which the query is
            described as well, for a query rolled in its image plane against the mapping
            photos and the map (the local features are not rotation invariant): where the
            upright query gives no photo pose, the photo refinement retries from the photos
            retrieved by descriptors, each photo matched with the query's upright or turned
            keypoint descriptors, whichever matches it most; and verification, when a pose
            fails with the upright features, compares the map with the turned query's
            features turned back (:attr:`~stdloc.localize.verify.Verification.turns`).
            A query the upright path localizes is unchanged. Default ``(2,)``: the views
            upside down against their neighbours (temple-ring's gantry rolls the camera by
            180 degrees between its two halves; docs/tuning.md); ``(1, 2, 3)`` for any roll,
            ``()`` for none (a failing query then costs no more extraction).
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
    routing: RoutingConfig = field(default_factory=RoutingConfig)
    query_turns: tuple[int, ...] = (2,)

    #: The keys :meth:`from_options` takes (the CLI's localizer flags; recipes' tables).
    OPTIONS = ("dense", "iterations", "fine_longest_edge", "sparse_longest_edge",
               "upsample_fine", "max_fine_factor", "tracking_iterations", "photos",
               "dense_always", "keypoints", "low_dim_features", "query_turns")

    @classmethod
    def from_options(cls, options: Mapping[str, Any] | None = None) -> LocalizerConfig:
        """The default config with the flat overrides of :attr:`OPTIONS`:

        * ``dense`` (False: no dense stage), ``iterations`` and ``fine_longest_edge`` of the
          dense stage;
        * ``photos``: False for no photo refinement (the paper's pipeline), True for the
          default :class:`PhotoConfig`, or a table of :class:`PhotoConfig` fields over the
          defaults (``{max_keypoints = 4096, ransac = {threshold = 2.0}}``);
        * ``keypoints``, the sparse stage's (:attr:`SparseConfig.keypoints`);
        * the fields of the same names.

        Raises:
            ValueError: an unknown key (naming the valid ones), or a photo field that
                :class:`PhotoConfig` does not have or of the wrong type.
        """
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
        photos = photo_config_from_option(opts.pop("photos", True))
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
        turns = tuple(self.query_turns)
        if (any(isinstance(k, bool) or k not in (1, 2, 3) for k in turns)
                or len(set(turns)) != len(turns)):
            raise ValueError(f"LocalizerConfig.query_turns must hold distinct quarter turns "
                             f"among 1, 2 and 3, got {self.query_turns!r}")
        object.__setattr__(self, "query_turns", turns)


    @property
    def dense_enabled(self) -> bool:
        """The dense stage runs (at least one iteration configured)."""
        return self.dense is not None and self.dense.iterations > 0

    def can_track(self, photos: bool) -> bool:
        """Tracking mode (a pose prior) is available: the photo refinement (``photos``: it
        runs on this map) or the dense stage can refine a prior."""
        return photos or self.dense_enabled
