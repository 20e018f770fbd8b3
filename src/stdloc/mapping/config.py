"""Configuration of Feature Gaussian training (``stdloc map`` stage 1) and its named presets.

:class:`GaussianTrainConfig` is a frozen dataclass: variants are made with
:func:`dataclasses.replace` (or :func:`get_preset` with overrides), never by mutation. Every
field is documented on the class; the defaults are the paper's (3DGS schedules, feature lr 1e-3,
``L = 1.0 [(1 - 0.2) L1 + 0.2 D-SSIM](rgb) + 1.0 L1(features)``).

Steps are numbered from 1 to :attr:`GaussianTrainConfig.steps`, as 3DGS numbers its
iterations; every schedule below refers to these numbers.

Presets (:data:`PRESETS`):

* ``"paper"``: 30k steps with the 3DGS schedules at the images' native resolution.
* ``"cpu-quick"``: the same method scaled down to map the demo synthetic room (60 train
  views at 160x120) in a minute on 2 CPU cores, with a resolution schedule; see the comments
  in :data:`PRESETS`.
* ``"cpu-real"``: ``cpu-quick`` with a longer densification window.
* ``"cpu-fast"``: ``cpu-quick``'s schedule in 250 steps, for maps whose final poses come from
  the photo refinement (:data:`DEFAULT_PRESET`).
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Mapping
from dataclasses import dataclass, fields
from types import MappingProxyType
from typing import Any

from stdloc.configs import check_keys

__all__ = [
    "DEFAULT_PRESET",
    "PRESETS",
    "RUNTIME_FIELDS",
    "GaussianTrainConfig",
    "available_presets",
    "get_preset",
    "learning_rates",
]


@dataclass(frozen=True)
class GaussianTrainConfig:
    """Everything that defines a Feature Gaussian training run (frozen; JSON round-trips).

    Attributes:
        seed: seed of the one ``torch.Generator`` behind the feature initialisation, the view
            order and split sampling; the same seed and config give byte-identical output.
        steps: number of optimisation steps (one training view per step, as 3DGS).
        longest_edge: working resolution: every image is resized so its longest side has this
            many pixels and its K rescaled with it (:meth:`Camera.with_longest_edge`);
            ``None`` trains at the images' native resolution.
        extractor: registered dense extractor giving the target feature maps
            (:func:`stdloc.features.create_extractor`); ``"alike-t"`` (64-D) is the CPU default.
        sh_degree: highest spherical-harmonic degree of the colour (0..3).
        sh_increase_every: the active SH degree starts at 0 and grows by one every this many
            steps (3DGS: 1000), i.e. it is ``min(sh_degree, step // sh_increase_every)``.
        init_opacity: opacity of the Gaussians initialised from the SfM points (3DGS: 0.1).
        position_lr_init: learning rate of the means at step 1, before scaling by the scene
            extent (3DGS ``position_lr_init``).
        position_lr_final: learning rate of the means at ``position_lr_max_steps`` (3DGS
            ``position_lr_final``); in between the rate decays exponentially (log-linear).
        position_lr_max_steps: step at which the means' rate reaches ``position_lr_final``;
            ``None`` means ``steps`` (3DGS uses 30k for 30k steps).
        feature_dim: the Gaussians' feature dimension. None (default, the paper): the
            extractor's ``D``. A smaller ``d`` blends ``d`` channels and decodes the rendered
            map to ``D`` with a learned linear decoder (Feature 3DGS's speed-up module,
            :mod:`stdloc.mapping.decoder`); the map stores the decoded features.
        feature_lr: learning rate of the per-Gaussian features (paper / Feature 3DGS: 1e-3),
            and of the decoder's weights when ``feature_dim`` is set.
        opacity_lr: learning rate of the opacity logits (3DGS: 0.05).
        scaling_lr: learning rate of the log-scales (3DGS: 5e-3).
        rotation_lr: learning rate of the quaternions (3DGS: 1e-3).
        sh_dc_lr: learning rate of the DC colour coefficients (3DGS ``feature_lr``: 2.5e-3).
        sh_rest_lr: learning rate of the higher SH bands (3DGS: ``sh_dc_lr / 20``).
        lambda_dssim: weight of D-SSIM inside the RGB loss, ``(1 - l) L1 + l D-SSIM`` (0.2).
        rgb_weight: weight alpha of the RGB loss in ``alpha L_rgb + beta L_f`` (1.0).
        feature_weight: weight beta of the feature L1 loss (1.0).
        densify_from: first step at which Gaussians are densified.
        densify_until: densification statistics are gathered and Gaussians densified (and
            opacities reset) only at steps strictly below this one (3DGS: 15k).
        densify_interval: densify at ``densify_from`` and every this many steps after it.
        densify_grad_threshold: clone/split Gaussians whose mean screen-space gradient norm
            reaches this, in 3DGS's NDC units: the pixel-space gradient of ``means2d`` times
            ``(W / 2, H / 2)`` (3DGS: 2e-4; resolution independent, see :mod:`..densify`).
        percent_dense: Gaussians whose largest scale is at most ``percent_dense * extent`` are
            cloned, larger ones split (3DGS: 0.01).
        opacity_reset_interval: every this many steps (while densifying) every opacity is
            clamped to at most ``opacity_reset_value`` (3DGS: 3000); 0 disables resets.
        opacity_reset_value: the clamp of an opacity reset (3DGS: 0.01).
        prune_opacity: at each densification, Gaussians with opacity below this are removed
            (3DGS: 0.005).
        prune_world_size: after the first opacity reset, densification also removes Gaussians
            whose largest scale exceeds ``prune_world_size * extent`` (3DGS: 0.1).
        max_screen_size: after the first opacity reset, densification also removes Gaussians
            whose largest screen radius since the previous densification exceeded this many
            pixels. 3DGS passes 20 but zeroes the radii just before testing them, so the test
            never fires there (gsplat disables it by default too); ``None`` (default) matches
            that effective behaviour. Screen sizes depend on resolution: scale with care.
        max_gaussians: a budget: a densification clones and splits at most as many of its
            candidates as keep the count at or below this, those with the largest gradients
            first; pruning still applies. ``None`` (default): no budget, as in 3DGS.
        coarse_until: a resolution schedule: steps below this one train at the working
            resolution divided by ``coarse_factor`` (images and feature targets area-resized,
            K rescaled), the later ones at the working resolution. 0 (default, 3DGS): every
            step at the working resolution.
        coarse_factor: how much smaller the coarse steps' images are (2: a quarter of the
            pixels).
        background: RGB colour in [0, 1] behind the Gaussians; None (default): the
            dataset's (``Scene.info["background"]``: the colour a Blender/nerfstudio RGBA
            set was composited on, white by default), else black (3DGS's default). Training
            on the images' own background lets the Gaussians leave it empty, so no floaters
            grow to paint a uniform white or black backdrop.
        init: where the initial Gaussians come from (:mod:`stdloc.mapping.initialize`):
            ``"auto"`` (the dataset's points, else triangulation with the known poses, else
            random), ``"dataset"``, ``"triangulate"`` or ``"random"``.
        num_random_points: number of points of a random initialisation.
        init_max_image_size: longest image side the initial triangulation's SIFT runs at
            (:class:`stdloc.mapping.triangulate.TriangulationConfig.max_image_size`).
        init_max_num_features: SIFT features per image of the initial triangulation
            (``TriangulationConfig.max_num_features``); its matching cost grows with the
            square.
        backend: render backend (:func:`stdloc.render.render`): ``"auto"``, ``"cpu"``,
            ``"torch"`` or ``"gsplat"``.
        checkpoint_every: write a resumable checkpoint every this many steps (0: never). Does
            not change the result, so resuming with another value is allowed.
        log_every: update the progress bar / log line every this many steps (runtime only).
    """

    seed: int = 0
    steps: int = 30_000
    longest_edge: int | None = None
    extractor: str = "alike-t"
    sh_degree: int = 3
    sh_increase_every: int = 1000
    init_opacity: float = 0.1
    position_lr_init: float = 1.6e-4
    position_lr_final: float = 1.6e-6
    position_lr_max_steps: int | None = None
    feature_dim: int | None = None
    feature_lr: float = 1e-3
    opacity_lr: float = 0.05
    scaling_lr: float = 5e-3
    rotation_lr: float = 1e-3
    sh_dc_lr: float = 2.5e-3
    sh_rest_lr: float = 2.5e-3 / 20.0
    lambda_dssim: float = 0.2
    rgb_weight: float = 1.0
    feature_weight: float = 1.0
    densify_from: int = 500
    densify_until: int = 15_000
    densify_interval: int = 100
    densify_grad_threshold: float = 2e-4
    percent_dense: float = 0.01
    opacity_reset_interval: int = 3000
    opacity_reset_value: float = 0.01
    prune_opacity: float = 0.005
    prune_world_size: float = 0.1
    max_screen_size: float | None = None
    max_gaussians: int | None = None
    coarse_until: int = 0
    coarse_factor: int = 2
    background: tuple[float, float, float] | None = None
    init: str = "auto"
    num_random_points: int = 20_000
    init_max_image_size: int = 1024
    init_max_num_features: int = 8192
    backend: str = "auto"
    checkpoint_every: int = 5000
    log_every: int = 10

    def __post_init__(self) -> None:
        if self.background is not None:
            object.__setattr__(self, "background", tuple(float(v) for v in self.background))
        bad = [f"{name}={getattr(self, name)!r}" for name, ok in self._checks().items() if not ok]
        if bad:
            raise ValueError(f"invalid GaussianTrainConfig values: {', '.join(bad)}")

    def _checks(self) -> dict[str, bool]:
        """Validity of each checked field, by name."""
        positive_lrs = ("position_lr_init", "position_lr_final", "feature_lr", "opacity_lr",
                        "scaling_lr", "rotation_lr", "sh_dc_lr", "sh_rest_lr")
        checks = {name: math.isfinite(getattr(self, name)) and getattr(self, name) > 0
                  for name in positive_lrs}
        checks.update({
            "steps": self.steps >= 1,
            "longest_edge": self.longest_edge is None or self.longest_edge >= 8,
            "extractor": bool(self.extractor),
            "sh_degree": self.sh_degree in (0, 1, 2, 3),
            "sh_increase_every": self.sh_increase_every >= 1,
            "init_opacity": 0.0 < self.init_opacity < 1.0,
            "position_lr_max_steps": (self.position_lr_max_steps is None
                                      or self.position_lr_max_steps >= 1),
            "lambda_dssim": 0.0 <= self.lambda_dssim <= 1.0,
            "rgb_weight": self.rgb_weight >= 0.0,
            "feature_weight": self.feature_weight >= 0.0,
            "densify_from": self.densify_from >= 1,
            "densify_until": self.densify_until >= 0,
            "densify_interval": self.densify_interval >= 1,
            "densify_grad_threshold": self.densify_grad_threshold > 0.0,
            "percent_dense": self.percent_dense > 0.0,
            "opacity_reset_interval": self.opacity_reset_interval >= 0,
            "opacity_reset_value": 0.0 < self.opacity_reset_value < 1.0,
            "prune_opacity": 0.0 <= self.prune_opacity < 1.0,
            "prune_world_size": self.prune_world_size > 0.0,
            "max_screen_size": self.max_screen_size is None or self.max_screen_size > 0,
            "max_gaussians": self.max_gaussians is None or self.max_gaussians >= 1,
            "feature_dim": self.feature_dim is None or self.feature_dim >= 1,
            "coarse_until": self.coarse_until >= 0,
            "coarse_factor": self.coarse_factor >= 1,
            "background": self.background is None or len(self.background) == 3,
            "init": self.init in ("auto", "dataset", "triangulate", "random"),
            "num_random_points": self.num_random_points >= 100,
            "init_max_image_size": self.init_max_image_size >= 64,
            "init_max_num_features": self.init_max_num_features >= 64,
            "backend": self.backend in ("auto", "cpu", "torch", "gsplat"),
            "checkpoint_every": self.checkpoint_every >= 0,
            "log_every": self.log_every >= 1,
        })
        return checks

    # -- derived schedules ---------------------------------------------------------------------
    @property
    def lr_max_steps(self) -> int:
        """Step at which the means' learning rate reaches its final value."""
        return self.steps if self.position_lr_max_steps is None else self.position_lr_max_steps

    def position_lr(self, step: int, spatial_scale: float = 1.0) -> float:
        """The means' learning rate at ``step`` (3DGS ``get_expon_lr_func``, no delay).

        ``exp((1 - t) log(init) + t log(final)) * spatial_scale`` with
        ``t = clip(step / lr_max_steps, 0, 1)``; 3DGS scales by the camera extent.
        """
        t = min(max(step / self.lr_max_steps, 0.0), 1.0)
        log_lr = (1.0 - t) * math.log(self.position_lr_init) + t * math.log(self.position_lr_final)
        return math.exp(log_lr) * spatial_scale

    def resolution_divisor(self, step: int) -> int:
        """How much smaller than the working resolution ``step`` renders (1: not at all)."""
        return self.coarse_factor if step < self.coarse_until else 1

    def active_sh_degree(self, step: int) -> int:
        """SH degree rendered at ``step``: one more every ``sh_increase_every`` steps."""
        return min(self.sh_degree, max(step, 0) // self.sh_increase_every)

    def is_densify_step(self, step: int) -> bool:
        """Whether Gaussians are densified and pruned after ``step``.

        True at ``densify_from`` and every ``densify_interval`` steps after it, for steps
        strictly below ``densify_until``.
        """
        return (self.densify_from <= step < self.densify_until
                and (step - self.densify_from) % self.densify_interval == 0)

    def gathers_densify_stats(self, step: int) -> bool:
        """Whether screen-space gradients of ``step`` are accumulated (steps < densify_until)."""
        return step < self.densify_until

    def is_opacity_reset_step(self, step: int) -> bool:
        """Whether opacities are reset after ``step`` (multiples of the interval, while densifying).

        As 3DGS, resets happen at ``k * opacity_reset_interval`` for ``k >= 1`` and only for
        steps strictly below ``densify_until``.
        """
        return (self.opacity_reset_interval > 0 and 0 < step < self.densify_until
                and step % self.opacity_reset_interval == 0)

    def prunes_big(self, step: int) -> bool:
        """Whether densification at ``step`` also prunes too-large Gaussians (after 1st reset)."""
        return self.opacity_reset_interval > 0 and step > self.opacity_reset_interval

    # -- serialisation -------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict of every field (tuples become lists)."""
        return {f.name: (list(v) if isinstance(v := getattr(self, f.name), tuple) else v)
                for f in fields(self)}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> GaussianTrainConfig:
        """Inverse of :meth:`to_dict`; missing keys take their defaults.

        Raises:
            ValueError: unknown keys (named, with the valid ones) or invalid values.
        """
        check_keys(cls, data)
        return cls(**{k: tuple(v) if k == "background" and v is not None else v
                      for k, v in data.items()})

    def to_json(self) -> str:
        """The config as an indented JSON string."""
        return json.dumps(self.to_dict(), indent=2, sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> GaussianTrainConfig:
        """Inverse of :meth:`to_json`."""
        data = json.loads(text)
        if not isinstance(data, dict):
            raise ValueError(f"a GaussianTrainConfig JSON must be an object, got {type(data)}")
        return cls.from_dict(data)

    def with_scene_background(self, scene_background: Any) -> GaussianTrainConfig:
        """This config with ``background`` resolved: its own, the scene's, else black."""
        if self.background is not None:
            return self
        bg = (0.0, 0.0, 0.0) if scene_background is None else tuple(scene_background)
        return dataclasses.replace(self, background=bg)

    def result_dict(self) -> dict[str, Any]:
        """:meth:`to_dict` without the :data:`RUNTIME_FIELDS` (what a resumed run must match)."""
        return {k: v for k, v in self.to_dict().items() if k not in RUNTIME_FIELDS}


#: Fields that do not change the trained Gaussians; a run may resume with other values.
RUNTIME_FIELDS = frozenset({"checkpoint_every", "log_every"})


# cpu-quick: the paper's method scaled to the demo setting (default SyntheticConfig: 60 train
# views at 160x120, 20k SfM points) to finish in <= 5 min on 2 CPU cores and still reach
# >= 25 dB query PSNR and >= 0.80 feature cosine. Measured on the demo room (see
# benchmarks/train_bench.py); what changes from "paper" and why:
#   * 1,000 steps (1/30 of 30k); the means' lr still decays 100x over the whole run, as
#     3DGS's does over its 30k steps. Past ~1000 full-size steps query PSNR stays flat (1500
#     steps: +0.0 dB).
#   * densification: the 3DGS rule and threshold (2e-4 NDC) at steps 100, 200 and 300
#     (interval 100, window [100, 350)). Scaling 3DGS's window [500, 15k) every 100 to this
#     run length would densify every 3 steps; each densification splits most of the
#     under-reconstructed room (20k -> 35k -> 60k -> 100k Gaussians) and the map needs ~200
#     steps to recover, so three early ones leave 700 steps to converge. A 4th (160k
#     Gaussians) gave no better PSNR at 40% more time per step.
#   * no opacity reset: 3DGS resets every 3k steps (10% of its run) to remove floaters; here
#     the reset at step 200 cost 0.6 dB at step 1000 (the map has no time to recover).
#   * learning rates raised to converge in 1/30 of the steps: features 1e-2 (paper 1e-3;
#     query cosine 0.75 vs 0.45 after 100 steps), SH DC 2e-2 (3DGS 2.5e-3; rest /20 as in
#     3DGS), scales 1e-2 (3DGS 5e-3), means 6.4e-4 -> 6.4e-6 (3DGS 1.6e-4 -> 1.6e-6; both x
#     the camera extent). Opacity (0.05) and rotation (1e-3) lrs stay 3DGS's.
#   * SH degree 0: the demo room is Lambertian, and the 45 higher-band coefficients per
#     Gaussian cost Adam and shading time for nothing; sh_increase_every is scaled (1000/30).
#   * native resolution (160 px longest edge, the demo images).
#   * a resolution schedule: steps 1-649 at half the working resolution (a quarter of the
#     pixels), the last 351 at it. On the demo room alone on 2 cores (docs/tuning.md, "A
#     map in a minute" and "A faster step"): 1,000 full-size steps trained in 81 s at 25.09
#     dB; 900 steps with 649 coarse in 51 s at 25.05 dB; after the faster step of issue 24,
#     those 900 steps take 40 s but land at 24.88 dB (another rounding of the same math
#     takes another path), and 1,000 with 649 coarse take 47 s at 25.25 dB.
#   * the initial triangulation (scenes without points) keeps 4,096 SIFT features per image
#     (the field's default, 8,192, is the SIFT + PnP baseline's): herz-jesus-p25's matching
#     is 4x cheaper (triangulation 109 -> 55 s, 22.8k -> 14.7k points) at the same final
#     pose (5.57 mm / 0.0315 deg); temple-ring (1.5k features per image) is unchanged.
_CPU_QUICK = GaussianTrainConfig(
    steps=1000,
    coarse_until=650,
    longest_edge=160,
    extractor="alike-t",
    sh_degree=0,
    sh_increase_every=33,
    position_lr_init=6.4e-4,
    position_lr_final=6.4e-6,
    feature_lr=1e-2,
    sh_dc_lr=2e-2,
    sh_rest_lr=2e-2 / 20.0,
    scaling_lr=1e-2,
    densify_from=100,
    densify_until=350,
    densify_interval=100,
    opacity_reset_interval=0,
    init_max_num_features=4096,
    checkpoint_every=250,
    log_every=10,
)

# cpu-real: cpu-quick with the densification window widened to [100, 900) (nine
# densifications instead of three) and 1,500 steps. On a real scene mapped from sparse
# triangulated points, cpu-quick's three early densifications leave the map blurry: on
# temple-ring at 320 px (benchmarks/ablation_mapping.py) the dense median went from
# 3.73 mm / 0.385 deg to 1.3 mm / 0.19 deg (sparse 70 -> 33 mm, query PSNR 20.7 -> 21.5 dB),
# at 12.3 instead of ~8 min of training on 2 idle cores. Measured on temple-ring only, before
# the photo refinement and the resolution schedule (which it inherits: steps 1-649 coarse).
_CPU_REAL = dataclasses.replace(_CPU_QUICK, steps=1500, densify_until=900)

# cpu-fast: cpu-quick's schedule scaled to 250 steps (a quarter: 162 coarse, densified at
# steps 25, 50 and 75). The final pose comes from the photos, so the map only serves the
# sparse stage, the choice of photos, verification and the dense fallback. On the real
# scenes cross-validated at 320 px (docs/tuning.md, "A map only as sharp as the localizer
# needs"), against cpu-quick on the same 72 queries: herz-jesus-p25 6.01 against 5.98 mm,
# 20 of 25 queries identical; temple-ring 0.382 against 0.323 mm, 14 / 13 wins / losses,
# bootstrap interval of the ratio [0.91, 1.51]; maps 2.5-3.3x faster (92 / 51 s against
# 230 / 168 s a map, 2 cores).
_CPU_FAST = dataclasses.replace(_CPU_QUICK, steps=250, coarse_until=162, densify_from=25,
                                densify_until=88, densify_interval=25)

_PRESETS: dict[str, GaussianTrainConfig] = {
    # The paper: 3DGS schedules (30k steps, densify 500..15k every 100, opacity reset every
    # 3k, SH degree +1 every 1k), feature lr 1e-3, native resolution. The paper uses
    # SuperPoint (256-D), which stdloc does not register yet; ALIKE-N (128-D) is the closest
    # registered extractor.
    "paper": GaussianTrainConfig(steps=30_000, longest_edge=None, extractor="alike-n"),
    "cpu-quick": _CPU_QUICK,
    "cpu-real": _CPU_REAL,
    "cpu-fast": _CPU_FAST,
}

#: Named presets (read-only); derive variants with :func:`get_preset` overrides.
PRESETS: Mapping[str, GaussianTrainConfig] = MappingProxyType(_PRESETS)

#: The preset ``stdloc map``, ``stdloc demo``, a recipe and ``build_map`` use unless told:
#: ``cpu-fast``. The final poses come from the photo refinement, and on the cross-validated
#: real scenes, the object and the demo room its 250-step maps gave the final accuracy of
#: ``cpu-quick``'s 1,000 steps in a third to a half of the mapping time (docs/tuning.md, "A
#: map only as sharp as the localizer needs"). ``cpu-quick`` keeps a sharper map for the
#: dense stage alone (``--no-photos``).
DEFAULT_PRESET = "cpu-fast"


def available_presets() -> tuple[str, ...]:
    """Names accepted by :func:`get_preset`."""
    return tuple(PRESETS)


def get_preset(name: str, **overrides: Any) -> GaussianTrainConfig:
    """The preset ``name`` with ``overrides`` applied through :func:`dataclasses.replace`.

    Args:
        name: one of :func:`available_presets`.
        **overrides: field values to change, e.g. ``steps=100``.

    Raises:
        ValueError: unknown preset (the message lists the valid ones), unknown override key
            (the message lists the valid fields) or an invalid value.
    """
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; valid presets: {', '.join(PRESETS)}")
    check_keys(GaussianTrainConfig, overrides, "GaussianTrainConfig override")
    return dataclasses.replace(PRESETS[name], **overrides)


def learning_rates(config: GaussianTrainConfig, extent: float, step: int = 1) -> dict[str, float]:
    """Learning rate of every parameter group at ``step`` (means scaled by ``extent``)."""
    return {
        "means": config.position_lr(step, extent),
        "quats": config.rotation_lr,
        "log_scales": config.scaling_lr,
        "opacity_logits": config.opacity_lr,
        "sh_dc": config.sh_dc_lr,
        "sh_rest": config.sh_rest_lr,
        "features": config.feature_lr,
    }
