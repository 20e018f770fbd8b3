"""3DGS adaptive density control, with the features following every operation.

:class:`TrainableGaussians` holds the leaf parameters of a
:class:`~stdloc.gaussians.FeatureGaussians` set together with one ``torch.optim.Adam``, and
changes both consistently: appending Gaussians appends zero Adam moments (``exp_avg``,
``exp_avg_sq``), removing Gaussians removes their moments, replacing a tensor (opacity reset)
zeroes its moments, exactly as 3DGS's ``cat_tensors_to_optimizer`` / ``_prune_optimizer`` /
``replace_tensor_to_optimizer``. Every per-Gaussian tensor (and every per-Gaussian moment) is
handled through :meth:`FeatureGaussians.select` / :meth:`FeatureGaussians.cat`, so a field
added to ``FeatureGaussians`` cannot be forgotten by densification.

:func:`densify_and_prune` is 3DGS's ``densify_and_prune``:

* statistics (:class:`DensifyStats`): for every Gaussian visible in a step, the norm of the
  screen-space gradient of its 2D mean is accumulated, together with a visibility count and
  the largest screen radius;
* the gradient is taken in 3DGS's NDC units. 3DGS differentiates w.r.t. NDC coordinates,
  whose pixel Jacobian is ``(W / 2, H / 2)``; stdloc's ``means2d`` are pixels, so the pixel
  gradient is multiplied by ``(W / 2, H / 2)`` before its norm is taken (as gsplat does).
  The threshold 2e-4 then means what it means in 3DGS, at any resolution: a pixel-space
  gradient norm of ``2e-4 / (W / 2)`` for a square image, i.e. 5e-6 per pixel at W = 80;
* Gaussians whose mean gradient reaches the threshold are cloned if small (largest scale at
  most ``percent_dense * extent``) or split into two samples drawn from themselves with scales
  divided by 1.6 if large; the originals of split Gaussians are removed;
* Gaussians with opacity below ``prune_opacity`` are removed, and optionally those larger
  than ``max_world_size`` (world units) or whose screen radius exceeded ``max_screen_size``;
* the statistics restart from zero.

:func:`reset_opacity` clamps every opacity to at most a value (3DGS: 0.01).
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import torch

from stdloc.gaussians import FeatureGaussians
from stdloc.geometry import quat_to_rotmat

__all__ = [
    "PARAM_NAMES",
    "DensifyReport",
    "DensifyStats",
    "TrainableGaussians",
    "densify_and_prune",
    "reset_opacity",
    "split_gaussians",
]

logger = logging.getLogger(__name__)

#: Names of the optimised leaf tensors (and of the Adam parameter groups). The SH colour is
#: two leaves because its DC and higher bands have different learning rates.
PARAM_NAMES = ("means", "quats", "log_scales", "opacity_logits", "sh_dc", "sh_rest", "features")

#: Scale divisor of split Gaussians (3DGS: ``0.8 * N`` with N = 2 samples).
SPLIT_SCALE_DIVISOR = 1.6
SPLIT_SAMPLES = 2


def _to_leaves(g: FeatureGaussians) -> dict[str, torch.Tensor]:
    """Per-Gaussian tensors of ``g`` keyed by :data:`PARAM_NAMES` (SH split into DC/rest)."""
    t = g.tensors()
    sh = t.pop("sh")
    return {**t, "sh_dc": sh[:, :1], "sh_rest": sh[:, 1:]}


def _from_leaves(leaves: Mapping[str, torch.Tensor]) -> FeatureGaussians:
    """Inverse of :func:`_to_leaves` (differentiable: SH bands are concatenated)."""
    kw = {k: v for k, v in leaves.items() if k not in ("sh_dc", "sh_rest")}
    return FeatureGaussians(**kw, sh=torch.cat([leaves["sh_dc"], leaves["sh_rest"]], dim=1))


def _adam(groups: list[dict[str, Any]], eps: float) -> torch.optim.Adam:
    """Adam over ``groups``; the fused kernel when available (3x faster on CPU, same math)."""
    try:
        return torch.optim.Adam(groups, lr=0.0, eps=eps, fused=True)
    except (RuntimeError, TypeError, ValueError):  # torch < 2.4 has no fused CPU Adam
        return torch.optim.Adam(groups, lr=0.0, eps=eps)


class TrainableGaussians:
    """Leaf parameters of Feature Gaussians plus their Adam optimizer, kept consistent.

    Args:
        gaussians: the initial set (copied; the copy is optimised).
        lrs: learning rate of every name in :data:`PARAM_NAMES`.
        eps: Adam epsilon (3DGS: 1e-15).

    Attributes:
        params: the leaf tensors by name (``requires_grad``). # [N, ...]
        optimizer: one Adam with a parameter group per name (``group["name"]``).
    """

    def __init__(self, gaussians: FeatureGaussians, lrs: Mapping[str, float],
                 eps: float = 1e-15) -> None:
        missing = [n for n in PARAM_NAMES if n not in lrs]
        if missing:
            raise ValueError(f"TrainableGaussians needs a learning rate for {missing}")
        leaves = _to_leaves(gaussians.clone())
        self.params: dict[str, torch.Tensor] = {
            n: leaves[n].contiguous().requires_grad_(True) for n in PARAM_NAMES}
        groups = [{"params": [self.params[n]], "lr": float(lrs[n]), "name": n}
                  for n in PARAM_NAMES]
        self.optimizer = _adam(groups, eps)

    # -- views --------------------------------------------------------------------------------
    def __len__(self) -> int:
        return int(self.params["means"].shape[0])

    def gaussians(self) -> FeatureGaussians:
        """The current set, differentiable w.r.t. :attr:`params` (for rendering)."""
        return _from_leaves(self.params)

    def detached(self) -> FeatureGaussians:
        """A detached copy of the current set."""
        return _from_leaves(self.params).clone()

    def moments(self) -> dict[str, FeatureGaussians]:
        """Per-Gaussian Adam state tensors (``exp_avg``, ...) laid out as Feature Gaussians.

        Empty until the first optimizer step.
        """
        per_key: dict[str, dict[str, torch.Tensor]] = {}
        for name in PARAM_NAMES:
            p = self.params[name]
            for key, value in self.optimizer.state.get(p, {}).items():
                if isinstance(value, torch.Tensor) and value.shape == p.shape:
                    per_key.setdefault(key, {})[name] = value
        return {k: _from_leaves(v) for k, v in per_key.items() if len(v) == len(PARAM_NAMES)}

    # -- learning rates -----------------------------------------------------------------------
    def set_lr(self, name: str, lr: float) -> None:
        """Set the learning rate of the group ``name``."""
        for group in self.optimizer.param_groups:
            if group["name"] == name:
                group["lr"] = float(lr)
                return
        raise KeyError(f"no parameter group {name!r}; groups: {PARAM_NAMES}")

    def lr(self, name: str) -> float:
        """Current learning rate of the group ``name``."""
        for group in self.optimizer.param_groups:
            if group["name"] == name:
                return float(group["lr"])
        raise KeyError(f"no parameter group {name!r}; groups: {PARAM_NAMES}")

    # -- structural changes (parameters and moments alike) ------------------------------------
    def append(self, new: FeatureGaussians) -> None:
        """Append Gaussians ``new``; their Adam moments start at zero (3DGS)."""
        zeros = new.map(lambda t: torch.zeros_like(t.detach()))
        self._rebuild(lambda g, is_moment: FeatureGaussians.cat(
            [g, zeros if is_moment else new.detach().to(g.device, g.means.dtype)]))

    def keep(self, mask: torch.Tensor) -> None:
        """Keep only the Gaussians where ``mask`` (and their moments). # [N] bool"""
        if mask.shape != (len(self),) or mask.dtype != torch.bool:
            raise ValueError(f"keep() needs a bool mask [{len(self)}], got {mask.dtype} "
                             f"{tuple(mask.shape)}")
        self._rebuild(lambda g, is_moment: g.select(mask))

    def replace(self, name: str, value: torch.Tensor) -> None:
        """Replace the tensor ``name`` by ``value`` (same shape) and zero its Adam moments."""
        old = self.params[name]
        if value.shape != old.shape:
            raise ValueError(f"replace({name!r}): expected shape {tuple(old.shape)}, "
                             f"got {tuple(value.shape)}")
        new = value.detach().clone().to(old.dtype).contiguous().requires_grad_(True)
        state = self.optimizer.state.pop(old, {})
        for key, v in state.items():
            if isinstance(v, torch.Tensor) and v.shape == old.shape:
                state[key] = torch.zeros_like(v)
        self._swap(name, new, state)

    def _rebuild(self, fn: Any) -> None:
        """Apply ``fn(gaussians, is_moment)`` to the parameters and every moment set."""
        params = fn(_from_leaves({n: p.detach() for n, p in self.params.items()}), False)
        moments = {k: _to_leaves(fn(m, True)) for k, m in self.moments().items()}
        leaves = _to_leaves(params)
        for name in PARAM_NAMES:
            old = self.params[name]
            state = self.optimizer.state.pop(old, {})
            for key, leaf_moments in moments.items():
                state[key] = leaf_moments[name].contiguous()
            self._swap(name, leaves[name].contiguous().requires_grad_(True), state)

    def _swap(self, name: str, new: torch.Tensor, state: dict) -> None:
        """Install ``new`` as the leaf ``name`` in the params and the optimizer."""
        for group in self.optimizer.param_groups:
            if group["name"] == name:
                group["params"][0] = new
        if state:
            self.optimizer.state[new] = state
        self.params[name] = new

    # -- serialisation ------------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        """Parameters and optimizer state (for checkpoints)."""
        return {"params": {n: p.detach().clone() for n, p in self.params.items()},
                "optimizer": self.optimizer.state_dict()}

    @classmethod
    def from_state_dict(cls, state: Mapping[str, Any], lrs: Mapping[str, float],
                        eps: float = 1e-15) -> TrainableGaussians:
        """Rebuild from :meth:`state_dict` (parameters and Adam state restored exactly)."""
        model = cls(_from_leaves(state["params"]), lrs, eps)
        model.optimizer.load_state_dict(state["optimizer"])
        return model


@dataclass
class DensifyStats:
    """Densification statistics since the last densification (3DGS ``xyz_gradient_accum`` ...).

    Attributes:
        grad_accum: sum over steps of the NDC-scaled screen-gradient norm. # [N] float64
        count: number of steps each Gaussian was visible in. # [N] int64
        max_radii: largest screen radius (pixels) while visible. # [N] float32
    """

    grad_accum: torch.Tensor
    count: torch.Tensor
    max_radii: torch.Tensor

    @classmethod
    def zeros(cls, n: int, device: torch.device | str = "cpu") -> DensifyStats:
        """Empty statistics for ``n`` Gaussians."""
        return cls(torch.zeros(n, dtype=torch.float64, device=device),
                   torch.zeros(n, dtype=torch.int64, device=device),
                   torch.zeros(n, dtype=torch.float32, device=device))

    def __len__(self) -> int:
        return int(self.grad_accum.shape[0])

    def accumulate(self, means2d_grad: torch.Tensor, radii: torch.Tensor, visible: torch.Tensor,
                   width: int, height: int) -> None:
        """Add one rendered view's statistics.

        Args:
            means2d_grad: gradient of the loss w.r.t. the pixel-space 2D means. # [N, 2]
            radii: screen radii in pixels. # [N]
            visible: Gaussians that touched the image. # [N] bool
            width: image width (pixels).
            height: image height (pixels).
        """
        n = len(self)
        if means2d_grad.shape != (n, 2) or radii.shape != (n,) or visible.shape != (n,):
            raise ValueError(
                f"DensifyStats.accumulate for N={n}: got means2d_grad "
                f"{tuple(means2d_grad.shape)}, radii {tuple(radii.shape)}, visible "
                f"{tuple(visible.shape)}")
        ndc = means2d_grad.detach()[visible].double() * torch.tensor(
            [width / 2.0, height / 2.0], dtype=torch.float64, device=means2d_grad.device)
        self.grad_accum[visible] += ndc.norm(dim=-1)
        self.count[visible] += 1
        self.max_radii[visible] = torch.maximum(self.max_radii[visible],
                                                radii[visible].to(torch.float32))

    def mean_grad(self) -> torch.Tensor:
        """Mean NDC gradient norm per Gaussian, 0 for never-visible ones. # [N] float64"""
        return torch.where(self.count > 0, self.grad_accum / self.count.clamp_min(1),
                           torch.zeros_like(self.grad_accum))

    def state_dict(self) -> dict[str, torch.Tensor]:
        return {f.name: getattr(self, f.name).clone() for f in dataclasses.fields(self)}

    @classmethod
    def from_state_dict(cls, state: Mapping[str, torch.Tensor]) -> DensifyStats:
        return cls(**{f.name: state[f.name].clone() for f in dataclasses.fields(cls)})


@dataclass(frozen=True)
class DensifyReport:
    """What one :func:`densify_and_prune` did (counts of Gaussians)."""

    before: int
    cloned: int
    split: int
    pruned: int
    after: int


def split_gaussians(g: FeatureGaussians, generator: torch.Generator,
                    samples: int = SPLIT_SAMPLES) -> FeatureGaussians:
    """The children of splitting every Gaussian of ``g`` (3DGS ``densify_and_split``).

    Each Gaussian gives ``samples`` children (all first children, then all second ones, as
    3DGS's ``repeat``) whose means are drawn from the Gaussian itself, ``mu + R (s * z)`` with
    ``z ~ N(0, I)`` from ``generator``, whose scales are divided by ``0.8 * samples`` (1.6)
    and whose other fields (rotation, opacity, colour, features) are copied.

    Args:
        g: the Gaussians to split. # N
        generator: source of the samples (CPU generator for CPU tensors).
        samples: children per Gaussian.

    Returns:
        The ``samples * N`` children.
    """
    rep = FeatureGaussians.cat([g.detach()] * samples)
    z = torch.randn(len(rep), 3, generator=generator, dtype=torch.float64,
                    device=generator.device).to(rep.device)  # [2N, 3]
    offsets = (quat_to_rotmat(rep.quats.double()) @ (rep.scales.double() * z)[..., None])[..., 0]
    divisor = math.log(0.8 * samples)
    return dataclasses.replace(rep, means=(rep.means.double() + offsets).to(rep.means.dtype),
                               log_scales=rep.log_scales - divisor)


def _within_budget(hot: torch.Tensor, grads: torch.Tensor, budget: int) -> torch.Tensor:
    """``hot`` # [N] bool limited to its ``budget`` members of largest ``grads`` # [N]."""
    if int(hot.sum()) <= budget:
        return hot
    ranked = torch.where(hot, grads, torch.full_like(grads, -math.inf))
    keep = torch.zeros_like(hot)
    keep[torch.topk(ranked, budget).indices] = True
    return hot & keep


def densify_and_prune(
    model: TrainableGaussians,
    stats: DensifyStats,
    *,
    grad_threshold: float,
    percent_dense: float,
    extent: float,
    prune_opacity: float,
    generator: torch.Generator,
    max_world_size: float | None = None,
    max_screen_size: float | None = None,
    max_gaussians: int | None = None,
) -> tuple[DensifyStats, DensifyReport]:
    """One 3DGS densification: clone small, split large, prune; optimizer kept consistent.

    Args:
        model: the Gaussians and their optimizer (changed in place).
        stats: statistics gathered since the last densification (``len == len(model)``).
        grad_threshold: NDC-unit threshold of the mean screen-gradient norm (3DGS: 2e-4).
        percent_dense: clone if the largest scale is ``<= percent_dense * extent``, else split.
        extent: scene extent (3DGS ``cameras_extent``).
        prune_opacity: remove Gaussians with opacity below this.
        generator: source of the split samples.
        max_world_size: also remove Gaussians whose largest scale exceeds this (world units).
        max_screen_size: also remove Gaussians whose ``stats.max_radii`` exceeds this (pixels).
        max_gaussians: clone and split only the candidates with the largest gradients that
            keep the count at or below this (each adds one Gaussian); None: all of them.

    Returns:
        ``(fresh zero statistics for the new set, report)``.
    """
    n0 = len(model)
    if len(stats) != n0:
        raise ValueError(f"densify_and_prune: {len(stats)} statistics for {n0} Gaussians")
    g = model.detached()
    grads = stats.mean_grad()  # [N]
    large = g.scales.max(dim=1).values > percent_dense * extent  # [N]
    hot = grads >= grad_threshold
    if max_gaussians is not None:
        hot = _within_budget(hot, grads, max(0, max_gaussians - n0))
    clone, split = hot & ~large, hot & large
    children = split_gaussians(g.select(split), generator)
    model.append(FeatureGaussians.cat([g.select(clone), children]))

    n_new = len(model) - n0
    pad = torch.zeros(n_new, dtype=torch.bool, device=g.device)
    remove = torch.cat([split, pad])  # originals of split Gaussians
    g_all = model.detached()
    prune = g_all.opacities < prune_opacity
    if max_world_size is not None:
        prune |= g_all.scales.max(dim=1).values > max_world_size
    if max_screen_size is not None:
        # children carry no radius yet; only Gaussians seen since the last densification count
        radii = torch.cat([stats.max_radii, stats.max_radii.new_zeros(n_new)])
        prune |= radii > max_screen_size
    model.keep(~(remove | prune))
    report = DensifyReport(n0, int(clone.sum()), int(split.sum()),
                           int((prune & ~remove).sum()), len(model))
    logger.debug("densify: %s", report)
    return DensifyStats.zeros(len(model), g.device), report


def reset_opacity(model: TrainableGaussians, value: float = 0.01) -> None:
    """Clamp every opacity to at most ``value`` and zero its Adam moments (3DGS)."""
    logits = model.params["opacity_logits"].detach()
    cap = math.log(value / (1.0 - value))
    model.replace("opacity_logits", torch.clamp(logits, max=cap))
