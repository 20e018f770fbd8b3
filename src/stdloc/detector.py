"""The scene-specific keypoint detector (paper Sec. 3.3), shared by mapping and localization.

The detector is a small fully convolutional network over a *dense feature map* (the
extractor's descriptors, not the image): four 3x3 convolutions with SiLU between them and a
sigmoid heatmap at the feature map's resolution. It is trained per scene
(:mod:`stdloc.mapping.train_detector`) to fire at the projected centres of the map's landmarks, so
at query time it picks the pixels whose descriptors are worth matching against the landmarks.

Keypoints are selected by non-maximum suppression (radius 4: a pixel is kept if it is the
maximum of its 9x9 neighbourhood) and the top 2,048 scores, as in the paper.

Pixel convention: a feature-map pixel ``(i, j)`` (row, column) of a stride-``s`` map covers
image pixels ``[j s, (j+1) s) x [i s, (i+1) s)``; its centre in continuous image coordinates
is ``((j + 0.5) s, (i + 0.5) s)`` (pixel centres at +0.5, see :mod:`stdloc.cameras`).

The weights file (``detector.pt``) is a dict ``{"format": "stdloc-detector", "version": 1,
"config": DetectorConfig fields, "state_dict": ...}``; :func:`load_detector` reads the config
from it and checks every tensor, never guessing from shapes.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from stdloc.atomic import atomic_write
from stdloc.configs import ConfigDict
from stdloc.tensor_ops import as_batch

__all__ = [
    "DETECTOR_FORMAT",
    "DETECTOR_VERSION",
    "DetectorConfig",
    "DetectorFormatError",
    "Keypoints",
    "SceneDetector",
    "load_detector",
    "nms_topk",
    "sample_descriptors",
    "save_detector",
]

DETECTOR_FORMAT = "stdloc-detector"
DETECTOR_VERSION = 1


class DetectorFormatError(ValueError):
    """A ``detector.pt`` file is unreadable or inconsistent; the message names file and field."""


@dataclass(frozen=True)
class DetectorConfig(ConfigDict):
    """Architecture and inference settings of the scene-specific detector.

    Attributes:
        in_dim: descriptor dimension D of the feature maps it reads.
        hidden: output channels of the first three 3x3 convolutions (the fourth outputs 1).
        nms_radius: non-maximum suppression radius in feature pixels (paper: 4).
        max_keypoints: keypoints kept per image, by score (paper: 2,048).
        score_threshold: minimum heatmap value of a keypoint.
    """

    in_dim: int = 64
    hidden: tuple[int, int, int] = (64, 64, 32)
    nms_radius: int = 4
    max_keypoints: int = 2048
    score_threshold: float = 0.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "hidden", tuple(int(h) for h in self.hidden))
        if self.in_dim <= 0 or len(self.hidden) != 3 or min(self.hidden) <= 0:
            raise ValueError(f"DetectorConfig: in_dim > 0 and three hidden widths > 0 needed, "
                             f"got in_dim={self.in_dim}, hidden={self.hidden}")
        if self.nms_radius < 0 or self.max_keypoints <= 0:
            raise ValueError(f"DetectorConfig: nms_radius >= 0 and max_keypoints > 0 needed, "
                             f"got {self.nms_radius}, {self.max_keypoints}")




class SceneDetector(nn.Module):
    """Four 3x3 convolutions with SiLU and a sigmoid: descriptors -> keypoint heatmap.

    Shape:
        input: L2-normalised descriptor map. # [B, D, h, w]
        output: logits (:meth:`forward`) or heatmap in (0, 1) (:meth:`heatmap`). # [B, 1, h, w]
    """

    def __init__(self, config: DetectorConfig = DetectorConfig()) -> None:
        super().__init__()
        self.config = config
        widths = (config.in_dim, *config.hidden, 1)
        layers: list[nn.Module] = []
        for i, (cin, cout) in enumerate(zip(widths[:-1], widths[1:], strict=True)):
            layers.append(nn.Conv2d(cin, cout, 3, padding=1))
            if i < len(widths) - 2:
                layers.append(nn.SiLU())
        self.net = nn.Sequential(*layers)

    def forward(self, descriptors: torch.Tensor) -> torch.Tensor:
        """Heatmap logits. # [B, D, h, w] -> # [B, 1, h, w]"""
        if descriptors.dim() != 4 or descriptors.shape[1] != self.config.in_dim:
            raise ValueError(f"SceneDetector expects [B, {self.config.in_dim}, h, w] "
                             f"descriptors, got {tuple(descriptors.shape)}")
        return self.net(descriptors)

    def heatmap(self, descriptors: torch.Tensor) -> torch.Tensor:
        """Sigmoid heatmap. # [B, D, h, w] -> # [B, 1, h, w]"""
        return torch.sigmoid(self(descriptors))

    @torch.no_grad()
    def detect(self, descriptors: torch.Tensor, stride: int = 1) -> Keypoints:
        """Keypoints of one descriptor map (NMS + top-k, the config's settings).

        Args:
            descriptors: one L2-normalised descriptor map. # [D, h, w]
            stride: image pixels per feature pixel (for the image coordinates).
        """
        heat = self.heatmap(as_batch(descriptors))[0, 0]
        return nms_topk(heat, self.config.nms_radius, self.config.max_keypoints,
                        self.config.score_threshold, stride)


@dataclass(frozen=True, eq=False)
class Keypoints:
    """Detected keypoints of one image.

    Attributes:
        xy: continuous image coordinates of the keypoints (pixel centres at +0.5). # [K, 2]
        ij: their integer feature-map indices (row, column). # [K, 2] int64
        scores: heatmap values, descending. # [K]
    """

    xy: torch.Tensor
    ij: torch.Tensor
    scores: torch.Tensor

    def __len__(self) -> int:
        return int(self.scores.shape[0])


def nms_topk(heatmap: torch.Tensor, radius: int = 4, max_keypoints: int = 2048,
             threshold: float = 0.0, stride: int = 1) -> Keypoints:
    """Local maxima of a heatmap within ``(2 radius + 1)^2`` windows, best ``max_keypoints``.

    Ties inside a window keep every tied pixel (as max-pool NMS does); plateaus are rare on
    real heatmaps.

    Args:
        heatmap: scores. # [h, w]
        radius: suppression radius in pixels (0: no suppression).
        max_keypoints: at most this many are returned, by descending score.
        threshold: keypoints need a score strictly above this.
        stride: image pixels per heatmap pixel, for :attr:`Keypoints.xy`.
    """
    if heatmap.dim() != 2:
        raise ValueError(f"nms_topk expects a [h, w] heatmap, got {tuple(heatmap.shape)}")
    h = heatmap.float()
    if radius > 0:
        pooled = F.max_pool2d(h[None, None], 2 * radius + 1, stride=1, padding=radius)[0, 0]
        keep = (h == pooled) & (h > threshold)
    else:
        keep = h > threshold
    ij = keep.nonzero()  # [M, 2]
    scores = h[ij[:, 0], ij[:, 1]]
    if scores.numel() > max_keypoints:
        # stable sort: equal scores keep raster order, so results are deterministic
        order = torch.sort(scores, descending=True, stable=True).indices[:max_keypoints]
    else:
        order = torch.sort(scores, descending=True, stable=True).indices
    ij, scores = ij[order], scores[order]
    xy = (ij.flip(1).to(torch.float32) + 0.5) * stride
    return Keypoints(xy=xy, ij=ij, scores=scores)


def sample_descriptors(descriptors: torch.Tensor, ij: torch.Tensor) -> torch.Tensor:
    """Descriptors at integer feature-map positions, L2-normalised.

    Args:
        descriptors: descriptor map. # [D, h, w]
        ij: row/column indices. # [K, 2] int64

    Returns:
        The descriptors. # [K, D]
    """
    d = descriptors.permute(1, 2, 0)[ij[:, 0], ij[:, 1]].float()  # [K, D]
    return F.normalize(d, dim=1)


# -- detector.pt ----------------------------------------------------------------------------------


def save_detector(model: SceneDetector, path: str | os.PathLike[str],
                  extra: Mapping[str, Any] | None = None) -> Path:
    """Write ``detector.pt`` atomically: format, version, config and the state dict (CPU)."""
    payload = {
        "format": DETECTOR_FORMAT,
        "version": DETECTOR_VERSION,
        "config": model.config.to_dict(),
        "state_dict": {k: v.detach().cpu().clone() for k, v in model.state_dict().items()},
        "extra": dict(extra or {}),
    }
    path = Path(path)
    atomic_write(path, lambda f: torch.save(payload, f))
    return path


def load_detector(path: str | os.PathLike[str],
                  device: torch.device | str = "cpu") -> SceneDetector:
    """Read a ``detector.pt`` written by :func:`save_detector` (eval mode).

    Raises:
        DetectorFormatError: missing or unreadable file, wrong format or version, invalid
            config, or state-dict tensors that do not fit the config (names which).
    """
    path = Path(path)
    if not path.is_file():
        raise DetectorFormatError(f"{path}: not found (run `stdloc map` to train the detector)")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # noqa: BLE001 - torch raises many kinds on corrupt files
        raise DetectorFormatError(f"{path}: not a readable detector file ({err})") from err
    if not isinstance(payload, dict) or payload.get("format") != DETECTOR_FORMAT:
        got = payload.get("format") if isinstance(payload, dict) else type(payload).__name__
        raise DetectorFormatError(f"{path}: field 'format': expected {DETECTOR_FORMAT!r}, got "
                                  f"{got!r}")
    if payload.get("version") != DETECTOR_VERSION:
        raise DetectorFormatError(f"{path}: field 'version': expected {DETECTOR_VERSION}, got "
                                  f"{payload.get('version')!r}")
    try:
        config = DetectorConfig.from_dict(payload["config"])
    except (KeyError, TypeError, ValueError) as err:
        raise DetectorFormatError(f"{path}: field 'config': {err}") from err
    model = SceneDetector(config)
    state = payload.get("state_dict")
    expected = model.state_dict()
    if not isinstance(state, dict) or set(state) != set(expected):
        got = sorted(state) if isinstance(state, dict) else state
        raise DetectorFormatError(f"{path}: field 'state_dict': expected keys "
                                  f"{sorted(expected)}, got {got}")
    for name, tensor in expected.items():
        if not isinstance(state[name], torch.Tensor):
            raise DetectorFormatError(f"{path}: state_dict[{name!r}] is a "
                                      f"{type(state[name]).__name__}, expected a tensor")
        if tuple(state[name].shape) != tuple(tensor.shape):
            raise DetectorFormatError(
                f"{path}: state_dict[{name!r}] has shape {tuple(state[name].shape)}, the "
                f"config {config.to_dict()} needs {tuple(tensor.shape)}")
    model.load_state_dict(state)
    return model.to(device).eval()
