"""ALIKE dense descriptors and keypoint scores (Zhao et al., IEEE TMM 2022).

An implementation of the published ALIKE network (the description and state-dict layout are
in ``shared/weights/README.md``); module names match the published state dicts, so those load
with ``strict=True``. Only the dense maps are computed here; keypoint selection (NMS,
sub-pixel refinement) belongs to the caller.

Example:
    >>> model = ALIKE.from_pretrained("alike-n")          # doctest: +SKIP
    >>> feats = model(image)  # image [B, 3, H, W] in [0, 1]  # doctest: +SKIP
    >>> feats.descriptors.shape, feats.scores.shape       # doctest: +SKIP
    (torch.Size([B, 128, H, W]), torch.Size([B, 1, H, W]))
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from types import MappingProxyType

import torch
import torch.nn.functional as F  # noqa: N812 (the PyTorch convention)
from torch import nn

from stdloc.features.base import DenseExtractor, DenseFeatures, check_image
from stdloc.tensor_ops import normalize_channels

__all__ = ["ALIKE", "ALIKE_VARIANTS", "ALIKEConfig"]

#: Input sides are zero-padded (bottom/right) to a multiple of this (the total pooling factor).
_PAD_MULTIPLE = 32


@dataclass(frozen=True)
class ALIKEConfig:
    """Architecture of one ALIKE variant.

    Attributes:
        name: registry / weights name, e.g. ``"alike-n"``.
        c1: channels of encoder stage 1 (full resolution).
        c2: channels of stage 2 (1/2 resolution).
        c3: channels of stage 3 (1/8 resolution).
        c4: channels of stage 4 (1/32 resolution).
        dim: descriptor dimension (a multiple of 4: each stage contributes ``dim / 4``).
        single_head: if False, a 1x1 ``convhead1`` + ReLU precedes the output conv (alike-l).
    """

    name: str
    c1: int
    c2: int
    c3: int
    c4: int
    dim: int
    single_head: bool = True

    def __post_init__(self) -> None:
        sizes = (self.c1, self.c2, self.c3, self.c4, self.dim)
        if min(sizes) <= 0:
            raise ValueError(f"ALIKEConfig channel counts must be positive, got {sizes}")
        if self.dim % 4:
            raise ValueError(f"ALIKEConfig.dim must be a multiple of 4, got {self.dim}")


#: The published variants (read-only), by name.
ALIKE_VARIANTS: Mapping[str, ALIKEConfig] = MappingProxyType(
    {
        "alike-t": ALIKEConfig("alike-t", 8, 16, 32, 64, 64, single_head=True),
        "alike-s": ALIKEConfig("alike-s", 8, 16, 48, 96, 96, single_head=True),
        "alike-n": ALIKEConfig("alike-n", 16, 32, 64, 128, 128, single_head=True),
        "alike-l": ALIKEConfig("alike-l", 32, 64, 128, 128, 128, single_head=False),
    }
)


def _conv3x3(cin: int, cout: int) -> nn.Conv2d:
    """3x3 conv, padding 1, no bias (a BatchNorm follows)."""
    return nn.Conv2d(cin, cout, kernel_size=3, stride=1, padding=1, bias=False)


class _ConvBlock(nn.Module):
    """Two (3x3 conv, BN, ReLU) layers: ``[B, cin, H, W] -> [B, cout, H, W]``."""

    def __init__(self, cin: int, cout: int) -> None:
        super().__init__()
        self.conv1 = _conv3x3(cin, cout)
        self.bn1 = nn.BatchNorm2d(cout)
        self.conv2 = _conv3x3(cout, cout)
        self.bn2 = nn.BatchNorm2d(cout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = F.relu(self.bn1(self.conv1(x)))
        return F.relu(self.bn2(self.conv2(x)))


class _ResBlock(_ConvBlock):
    """Residual basic block, 1x1 biased conv shortcut: ``[B, cin, H, W] -> [B, cout, H, W]``."""

    def __init__(self, cin: int, cout: int) -> None:
        super().__init__(cin, cout)
        self.downsample = nn.Conv2d(cin, cout, kernel_size=1, bias=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = F.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return F.relu(out + self.downsample(x))


def _padded(image: torch.Tensor) -> torch.Tensor:
    """``image`` zero-padded (bottom/right) to sides that are multiples of 32, channels-last
    on the CPU. # [B, 3, H, W] -> # [B, 3, H', W']

    oneDNN's 1x1 convolutions on [B, 64, H, W] are ~5x faster channels-last (ALIKE-t at
    320x240: 16 instead of 75 ms, 2 threads; same results to 1e-5). The copy is fresh:
    ``x[None]`` of a channels-last view passes the layout check with a batch stride oneDNN
    does not take for channels-last, and is slow.
    """
    h, w = image.shape[-2:]
    pad_h, pad_w = -h % _PAD_MULTIPLE, -w % _PAD_MULTIPLE
    if pad_h or pad_w:
        image = F.pad(image, (0, pad_w, 0, pad_h), mode="constant", value=0.0)
    if image.device.type == "cpu":
        image = torch.empty_like(image, memory_format=torch.channels_last).copy_(image)
    return image


class ALIKE(DenseExtractor):
    """ALIKE dense feature network: per-pixel descriptors and keypoint scores, stride 1.

    The constructor builds a randomly initialised network in eval mode; load the published
    weights with :meth:`from_pretrained` (or :meth:`load_weights`).

    Args:
        conf: the architecture; see :data:`ALIKE_VARIANTS` for the published ones.

    Shape:
        - Input: ``image`` ``[B, 3, H, W]`` float RGB in ``[0, 1]``, any ``H, W >= 1``.
        - Output: :class:`~stdloc.features.base.DenseFeatures` with ``descriptors``
          ``[B, dim, H, W]`` (unit L2 norm over ``dim``), ``scores`` ``[B, 1, H, W]`` in
          ``(0, 1)`` and ``stride == 1``.
    """

    stride = 1

    def __init__(self, conf: ALIKEConfig) -> None:
        super().__init__()
        self.conf = conf
        self.name = conf.name
        self.descriptor_dim = conf.dim
        c1, c2, c3, c4, dim = conf.c1, conf.c2, conf.c3, conf.c4, conf.dim
        self.block1 = _ConvBlock(3, c1)
        self.block2 = _ResBlock(c1, c2)
        self.block3 = _ResBlock(c2, c3)
        self.block4 = _ResBlock(c3, c4)
        self.conv1 = nn.Conv2d(c1, dim // 4, kernel_size=1, bias=False)
        self.conv2 = nn.Conv2d(c2, dim // 4, kernel_size=1, bias=False)
        self.conv3 = nn.Conv2d(c3, dim // 4, kernel_size=1, bias=False)
        self.conv4 = nn.Conv2d(c4, dim // 4, kernel_size=1, bias=False)
        self.convhead1 = None if conf.single_head else nn.Conv2d(dim, dim, 1, bias=False)
        self.convhead2 = nn.Conv2d(dim, dim + 1, kernel_size=1, bias=False)
        self.eval()

    @classmethod
    def build(cls, variant: str | None = None) -> ALIKE:
        """Build the randomly initialised published ``variant`` (e.g. ``"alike-n"``).

        Raises:
            ValueError: ``variant`` is not one of :data:`ALIKE_VARIANTS`.
        """
        if variant not in ALIKE_VARIANTS:
            raise ValueError(
                f"unknown ALIKE variant {variant!r}; known: {', '.join(ALIKE_VARIANTS)}"
            )
        return cls(ALIKE_VARIANTS[variant])

    def dense_maps(self, image: torch.Tensor) -> torch.Tensor:
        """Raw head output on an image whose sides are multiples of 32 (no checks).

        Args:
            image: RGB in [0, 1], ``H % 32 == W % 32 == 0``. # [B, 3, H, W]

        Returns:
            Unnormalised descriptors (first ``dim`` channels) and the score logit (last).
            # [B, dim + 1, H, W]
        """
        size = image.shape[-2:]
        x1 = self.block1(image)  # [B, c1, H, W]
        x2 = self.block2(F.max_pool2d(x1, 2))  # [B, c2, H/2, W/2]
        x3 = self.block3(F.max_pool2d(x2, 4))  # [B, c3, H/8, W/8]
        x4 = self.block4(F.max_pool2d(x3, 4))  # [B, c4, H/32, W/32]
        # Bilinear, align_corners=True, by exact factors 2, 8, 32: H is a multiple of 32,
        # so upsampling to the full size equals nn.Upsample(scale_factor=...).
        feats = [F.relu(self.conv1(x1))]
        for conv, x in ((self.conv2, x2), (self.conv3, x3), (self.conv4, x4)):
            y = F.relu(conv(x))
            feats.append(F.interpolate(y, size=size, mode="bilinear", align_corners=True))
        x = torch.cat(feats, dim=1)  # [B, dim, H, W]
        if self.convhead1 is not None:
            x = F.relu(self.convhead1(x))
        return self.convhead2(x)

    def sparse_maps(self, image: torch.Tensor
                    ) -> tuple[torch.Tensor | None, Callable[[torch.Tensor], torch.Tensor]]:
        """The score map and a descriptor sampler without the full-resolution descriptor map.

        With a single head the score logit is linear in the four levels' features, and
        bilinear upsampling is linear, so the score is computed per level with one output
        channel and only those are upsampled; descriptors are computed at the requested
        points only, from the levels sampled there (``align_corners=True``, as
        :meth:`dense_maps` upsamples). Matches :meth:`forward` to float rounding (scores) and
        to the order of sampling and normalising (descriptors: sampled before the head).
        About 5x faster than :meth:`forward` at 640x480 on two CPU cores.
        Multi-head variants (alike-l) use the dense default.
        """
        if self.convhead1 is not None:
            return super().sparse_maps(image)
        check_image(image)
        h, w = image.shape[-2:]
        image = _padded(image.to(next(self.parameters()).dtype))
        size = image.shape[-2:]
        x1 = self.block1(image)
        x2 = self.block2(F.max_pool2d(x1, 2))
        x3 = self.block3(F.max_pool2d(x2, 4))
        x4 = self.block4(F.max_pool2d(x3, 4))
        quarter = self.descriptor_dim // 4
        head = self.convhead2.weight[:, :, 0, 0]  # [dim + 1, dim]
        levels = [F.relu(conv(x)) for conv, x in ((self.conv1, x1), (self.conv2, x2),
                                                   (self.conv3, x3), (self.conv4, x4))]
        logit = torch.zeros(size, dtype=image.dtype, device=image.device)
        for k, y in enumerate(levels):
            part = torch.einsum("c,bchw->bhw", head[-1, k * quarter:(k + 1) * quarter], y)
            if k > 0:
                part = F.interpolate(part[:, None], size=size, mode="bilinear",
                                     align_corners=True)[:, 0]
            logit = logit + part[0]
        scores = torch.sigmoid(logit[:h, :w])
        full_h, full_w = size

        def describe(xy: torch.Tensor) -> torch.Tensor:
            px = xy.to(image.device, image.dtype) - 0.5  # pixel-centre coordinates
            grid = torch.stack([px[:, 0] / max(full_w - 1, 1) * 2 - 1,
                                px[:, 1] / max(full_h - 1, 1) * 2 - 1], 1)[None, None]
            feats = torch.cat([F.grid_sample(y, grid, mode="bilinear", align_corners=True)
                               [0, :, 0] for y in levels], dim=0)  # [dim, K]
            return F.normalize((head[:-1] @ feats).T.float(), dim=1)

        return scores, describe

    def _extract(self, image: torch.Tensor) -> DenseFeatures:
        """Pad to multiples of 32 with zeros (bottom/right), run, crop, normalise."""
        h, w = image.shape[-2:]
        out = self.dense_maps(_padded(image))[..., :h, :w]  # [B, dim + 1, h, w]
        descriptors = normalize_channels(out[:, :-1])
        scores = torch.sigmoid(out[:, -1:])
        return DenseFeatures(descriptors=descriptors, stride=1, scores=scores)
