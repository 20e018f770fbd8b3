"""Self-supervised training of the scene-specific detector: ``stdloc map`` stage 3 (Sec. 3.3).

Targets: for every training view, a binary map at the feature resolution with 1 at the
feature pixel containing the projected centre of each landmark visible in that view
(occlusion tested against the rendered depth with
:func:`stdloc.mapping.sample_landmarks.visible_points`) and 0 elsewhere, held as the indices of its
positive pixels (:class:`DetectorTargets`), so thousands of views take a few MB.

Loss: binary cross-entropy on the logits. Positives are a few percent of the pixels at most
(2,000 visible landmarks in a 640x480 map are 0.7 %), so an unweighted BCE learns to say "no"
everywhere. By default the loss is *balanced*: the positives and the negatives of a batch each
carry half of the total weight (``pos_weight=None``); a fixed ``pos_weight`` multiplies the
positive terms instead (``pos_weight=1`` is plain BCE). NMS and the top-k selection at inference
(:mod:`stdloc.detector`) turn the resulting broad peaks into keypoints.

Optimiser: Adam, learning rate ``lr`` decayed to 0 by a cosine over ``steps`` (paper: 30k
steps, 1e-3). Each step uses ``batch_size`` random views (one seeded generator).
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import torch
import torch.nn.functional as F

from stdloc.cameras import Camera
from stdloc.configs import ConfigDict
from stdloc.detector import DetectorConfig, SceneDetector
from stdloc.gaussians import FeatureGaussians
from stdloc.landmarks import Landmarks
from stdloc.mapping.sample_landmarks import visible_points
from stdloc.mapping.views import PerViewMaps, target_sizes
from stdloc.progress import progress_bar
from stdloc.render import render

__all__ = ["DetectorTargets", "DetectorTrainConfig", "balanced_bce", "detector_targets",
           "train_detector"]

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class DetectorTrainConfig(ConfigDict):
    """Settings of detector training.

    Attributes:
        enabled: train the detector (the paper). False: the map has no detector, and the
            sparse stage takes the extractor's own keypoints (``SparseConfig.keypoints``
            ``"auto"``); with the photo refinement the final poses do not need it
            (docs/tuning.md, "What the scene-specific detector buys").
        steps: optimisation steps (paper: 30,000).
        lr: initial Adam learning rate (paper: 1e-3), cosine-decayed to 0.
        batch_size: views per step.
        pos_weight: weight of positive pixels; ``None`` balances positives and negatives.
        hidden: widths of the detector's first three convolutions.
        nms_radius: NMS radius at inference (paper: 4).
        max_keypoints: keypoints kept at inference (paper: 2,048).
        alpha_threshold: visibility test (see :func:`visible_points`).
        depth_tolerance: visibility test (see :func:`visible_points`).
        backend: render backend of the visibility test.
        seed: seeds the initialisation and the view order.
    """

    enabled: bool = True
    steps: int = 30_000
    lr: float = 1e-3
    batch_size: int = 4
    pos_weight: float | None = None
    hidden: tuple[int, int, int] = (64, 64, 32)
    nms_radius: int = 4
    max_keypoints: int = 2048
    alpha_threshold: float = 0.5
    depth_tolerance: float = 0.03
    backend: str = "auto"
    seed: int = 0

    def __post_init__(self) -> None:
        object.__setattr__(self, "hidden", tuple(int(h) for h in self.hidden))
        if self.steps <= 0 or self.lr <= 0 or self.batch_size <= 0:
            raise ValueError(f"DetectorTrainConfig: steps, lr and batch_size must be > 0, got "
                             f"{self.steps}, {self.lr}, {self.batch_size}")
        if self.pos_weight is not None and self.pos_weight <= 0:
            raise ValueError(f"DetectorTrainConfig.pos_weight must be > 0 or None, got "
                             f"{self.pos_weight}")

    def net_config(self, in_dim: int) -> DetectorConfig:
        """The detector architecture/inference config for descriptors of dimension ``in_dim``."""
        return DetectorConfig(in_dim=in_dim, hidden=self.hidden, nms_radius=self.nms_radius,
                              max_keypoints=self.max_keypoints)


class DetectorTargets(PerViewMaps):
    """Binary target maps held as the flat indices of their positive pixels (host).

    Indexing gives one view's dense map, a new tensor # [h, w] bool.

    Attributes:
        indices: per view, the positive pixels ``y * w + x``, sorted, unique. # [K] int32
        sizes: per view, the map's ``(h, w)``.
    """

    def __init__(self, indices: Sequence[torch.Tensor], sizes: Sequence[tuple[int, int]]) -> None:
        if len(indices) != len(sizes):
            raise ValueError(f"DetectorTargets: {len(indices)} index sets but {len(sizes)} sizes")
        self.indices = list(indices)
        self.sizes = [(int(h), int(w)) for h, w in sizes]

    def __len__(self) -> int:
        return len(self.indices)

    def _subset(self, index: slice) -> DetectorTargets:
        return DetectorTargets(self.indices[index], self.sizes[index])

    def _item(self, index: int) -> torch.Tensor:
        h, w = self.sizes[index]
        target = torch.zeros(h * w, dtype=torch.bool)
        target[self.indices[index].long()] = True
        return target.view(h, w)

    def positive_fraction(self) -> float:
        """Positive pixels over all pixels, over every view."""
        pixels = sum(h * w for h, w in self.sizes)
        return sum(len(i) for i in self.indices) / max(pixels, 1)


@torch.no_grad()
def detector_targets(gaussians: FeatureGaussians, landmarks: Landmarks,
                     cameras: Sequence[Camera], feature_sizes: Sequence[tuple[int, int]],
                     stride: int, config: DetectorTrainConfig,
                     masks: Sequence[torch.Tensor | None] | None = None) -> list[torch.Tensor]:
    """Binary target maps: 1 where a visible landmark projects.

    Args:
        gaussians: the full map (for the occlusion test).
        landmarks: the landmarks.
        cameras: training views at the working resolution.
        feature_sizes: ``(h, w)`` of each view's feature map.
        stride: the extractor's stride.
        config: visibility settings.
        masks: optional per-view valid-pixel masks at the image resolution # [H, W] bool;
            landmarks on excluded pixels are not targets.

    Returns:
        The maps of every view, on the host, as positive-pixel indices (indexing gives
        one map # [h, w] bool).
    """
    device = gaussians.means.device
    points = torch.from_numpy(landmarks.positions).float().to(device)
    indices = []
    for i, (cam, (h, w)) in enumerate(zip(cameras, feature_sizes, strict=True)):
        r = render(gaussians, cam, backend=config.backend, render_features=False)
        visible, uv = visible_points(points, cam, r.depth, r.alpha,
                                     alpha_threshold=config.alpha_threshold,
                                     depth_tolerance=config.depth_tolerance)
        mask = masks[i] if masks is not None else None
        if mask is not None:
            px = uv[visible].floor().long()
            keep = mask.to(device)[px[:, 1], px[:, 0]]
            visible[visible.clone()] = keep
        ij = (uv[visible] / stride).floor().long()
        ij[:, 0].clamp_(0, w - 1)
        ij[:, 1].clamp_(0, h - 1)
        flat = torch.unique(ij[:, 1] * w + ij[:, 0])  # sorted
        indices.append(flat.int().cpu())  # the training loop moves each batch to its device
    return DetectorTargets(indices, feature_sizes)


def balanced_bce(logits: torch.Tensor, target: torch.Tensor,
                 pos_weight: float | None = None) -> torch.Tensor:
    """BCE with the class weighting of the module docstring. Both # [B, 1, h, w]."""
    if pos_weight is not None:
        return F.binary_cross_entropy_with_logits(
            logits, target, pos_weight=torch.tensor(pos_weight, device=logits.device))
    per_pixel = F.binary_cross_entropy_with_logits(logits, target, reduction="none")
    pos = target > 0.5
    num_pos = int(pos.sum())
    num_neg = target.numel() - num_pos
    loss = per_pixel[~pos].sum() / max(num_neg, 1)
    if num_pos:
        loss = 0.5 * loss + 0.5 * per_pixel[pos].sum() / num_pos
    return loss


def train_detector(features: Sequence[torch.Tensor], targets: Sequence[torch.Tensor],
                   config: DetectorTrainConfig, *, progress: bool = False,
                   device: torch.device | str = "cpu") -> tuple[SceneDetector, dict[str, Any]]:
    """Train a :class:`SceneDetector` on feature maps and their landmark targets.

    Args:
        features: descriptor maps of the training views. # [h, w, D] each (float16 or 32)
        targets: their binary targets (:func:`detector_targets`; any sequence of maps
            # [h, w] each, read one batch at a time).
        config: the training settings.
        progress: show a progress bar with the loss.
        device: where to train.

    Returns:
        ``(detector, metrics)``: the trained detector (eval mode) and ``{"final_loss",
        "positive_fraction", "steps", "train_seconds"}``.
    """
    if not features or len(features) != len(targets):
        raise ValueError(f"train_detector needs as many feature maps as targets (> 0), got "
                         f"{len(features)} and {len(targets)}")
    dim = int(features[0].shape[-1])
    gen = torch.Generator().manual_seed(config.seed)
    with torch.random.fork_rng(devices=[]):  # module init reads the global RNG: scope it
        torch.manual_seed(config.seed)
        model = SceneDetector(config.net_config(dim)).to(device)
    opt = torch.optim.Adam(model.parameters(), lr=config.lr)
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda s: 0.5 * (1.0 + math.cos(math.pi * min(s, config.steps) / config.steps)))
    # one batch at a time: a FeatureTargets reads its files when indexed, DetectorTargets
    # builds its maps
    sizes = target_sizes(features)
    positive_fraction = (targets.positive_fraction() if isinstance(targets, DetectorTargets)
                         else float(sum(int(t.sum()) for t in targets)
                                    / sum(t.numel() for t in targets)))
    t0 = time.perf_counter()
    model.train()
    loss_value = float("nan")
    bar = progress_bar(range(config.steps), desc="detector", enabled=progress, leave=False)
    for step in bar:
        batch = torch.randint(len(targets), (config.batch_size,), generator=gen).tolist()
        loss = torch.zeros((), device=device)
        groups: dict[tuple[int, ...], list[int]] = {}
        for b in batch:  # one forward per image size
            groups.setdefault(sizes[b], []).append(b)
        for members in groups.values():
            x = torch.stack([features[b].to(device).permute(2, 0, 1).float()
                             for b in members])
            y = torch.stack([targets[b][None] for b in members]).to(device).float()
            loss = loss + balanced_bce(model(x), y, config.pos_weight) * len(members)
        loss = loss / len(batch)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        loss_value = float(loss.detach())
        if step % 20 == 0:
            bar.set_postfix(loss=f"{loss_value:.4f}")
    bar.close()
    model.eval()
    metrics = {"final_loss": loss_value, "positive_fraction": positive_fraction,
               "steps": config.steps, "train_seconds": time.perf_counter() - t0}
    logger.info("detector trained: %s", metrics)
    return model, metrics
