"""The dense local-feature extractor protocol every stdloc extractor implements.

An extractor is a :class:`torch.nn.Module` that maps an RGB image batch in ``[0, 1]`` to a
:class:`DenseFeatures` record with fixed field names and layouts. Constructing an extractor
builds a randomly initialised network and never touches the disk or the network; weights are
loaded separately with :meth:`DenseExtractor.load_weights` or the
:meth:`DenseExtractor.from_pretrained` class method (which resolves them through
:func:`stdloc.features.weights.resolve_weights`).
"""

from __future__ import annotations

import abc
import logging
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import torch
import torch.nn.functional as F  # noqa: N812 (the PyTorch convention)
from torch import nn

if TYPE_CHECKING:
    from typing_extensions import Self

__all__ = [
    "IMAGE_RANGE_TOLERANCE",
    "DenseExtractor",
    "DenseFeatures",
    "cell_logits_to_scores",
    "check_image",
    "match_feature_resolution",
    "upsample_descriptors",
]

logger = logging.getLogger(__name__)

#: How far outside ``[0, 1]`` input values may stray (resampling overshoot) before
#: :func:`check_image` rejects the image.
IMAGE_RANGE_TOLERANCE = 0.05


@dataclass(frozen=True, eq=False)
class DenseFeatures:
    """Dense features of an image batch, the fixed output of every :class:`DenseExtractor`.

    Feature-map pixel ``(i, j)`` describes the input pixels ``[j*stride, (j+1)*stride) x
    [i*stride, (i+1)*stride)`` (column ``j`` is x, row ``i`` is y); with ``stride == 1`` it is
    input pixel ``(x=j, y=i)``.

    Attributes:
        descriptors: descriptor map, L2-normalised over ``D``. # [B, D, h, w]
        stride: input pixels per feature-map pixel along each axis (ALIKE: 1), so
            ``h == ceil(H / stride)`` and ``w == ceil(W / stride)`` for an ``H x W`` input.
        scores: keypoint score map in ``[0, 1]``, or ``None`` if the extractor has no
            detector head; for stride-1 extractors such as ALIKE ``hs, ws == h, w``.
            # [B, 1, hs, ws]
    """

    descriptors: torch.Tensor
    stride: int
    scores: torch.Tensor | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.descriptors, torch.Tensor) or self.descriptors.dim() != 4:
            raise ValueError(
                "DenseFeatures.descriptors must be a 4-D tensor [B, D, h, w], got "
                f"{_describe(self.descriptors)}"
            )
        if isinstance(self.stride, bool) or not isinstance(self.stride, int) or self.stride < 1:
            raise ValueError(f"DenseFeatures.stride must be a positive int, got {self.stride!r}")
        if self.scores is not None:
            b = self.descriptors.shape[0]
            if (
                not isinstance(self.scores, torch.Tensor)
                or self.scores.dim() != 4
                or self.scores.shape[:2] != (b, 1)
            ):
                raise ValueError(
                    f"DenseFeatures.scores must be a tensor [B={b}, 1, hs, ws] or None, got "
                    f"{_describe(self.scores)}"
                )

    @property
    def descriptor_dim(self) -> int:
        """Descriptor dimension ``D``."""
        return int(self.descriptors.shape[1])

    @property
    def map_size(self) -> tuple[int, int]:
        """Descriptor-map size ``(h, w)`` in feature-map pixels."""
        return int(self.descriptors.shape[2]), int(self.descriptors.shape[3])


def _describe(x: object) -> str:
    """One-line description of a value for error messages."""
    if isinstance(x, torch.Tensor):
        return f"tensor of shape {tuple(x.shape)}, dtype {x.dtype}, device {x.device}"
    return f"{type(x).__name__}"


def check_image(image: object, tolerance: float = IMAGE_RANGE_TOLERANCE) -> None:
    """Check that ``image`` is an RGB float batch in ``[0, 1]``; raise ValueError otherwise.

    Args:
        image: the candidate input. # [B, 3, H, W]
        tolerance: how far values may lie outside ``[0, 1]`` (resampling overshoot).

    Raises:
        ValueError: naming what was received, if ``image`` is not a 4-D floating-point tensor
            with 3 channels, non-empty, finite, and with values in ``[-tol, 1 + tol]``.
    """
    if not isinstance(image, torch.Tensor):
        raise ValueError(f"image must be a torch.Tensor [B, 3, H, W], got {_describe(image)}")
    if image.dim() != 4:
        hint = " (add a batch dimension with image[None])" if image.dim() == 3 else ""
        raise ValueError(f"image must be 4-D [B, 3, H, W], got {_describe(image)}{hint}")
    if image.shape[1] != 3:
        raise ValueError(
            f"image must have 3 (RGB) channels in dim 1 [B, 3, H, W], got {_describe(image)}"
        )
    if not image.is_floating_point():
        raise ValueError(
            f"image must be a floating-point tensor with values in [0, 1], got {_describe(image)}"
            " (for uint8 images use image.float() / 255)"
        )
    if image.numel() == 0:
        raise ValueError(f"image must be non-empty, got {_describe(image)}")
    lo, hi = torch.aminmax(image.detach())
    lo_v, hi_v = float(lo), float(hi)
    if not (torch.isfinite(lo) and torch.isfinite(hi)):
        raise ValueError(f"image contains NaN or infinite values ({_describe(image)})")
    if lo_v < -tolerance or hi_v > 1.0 + tolerance:
        hint = " (divide 0-255 images by 255)" if hi_v > 2.0 else ""
        raise ValueError(
            f"image values must lie in [0, 1], got min {lo_v:.4g} and max {hi_v:.4g}{hint}"
        )


def upsample_descriptors(coarse: torch.Tensor, stride: int, size: tuple[int, int]) -> torch.Tensor:
    """Bilinearly upsample a coarse descriptor map to input resolution and L2-normalise it.

    Coarse cell ``(i, j)`` describes input pixels ``[j*s, (j+1)*s) x [i*s, (i+1)*s)`` and sits at
    their centre, continuous position ``(x, y) = (s*j + s/2, s*i + s/2)`` with pixel centres at
    ``+0.5`` (so between pixels for even ``s``). The map is normalised, upsampled by exactly
    ``s`` with ``align_corners=False`` (output pixel ``x`` reads coarse column
    ``(x + 0.5) / s - 0.5``, clamped at the border), cropped to ``size`` from the top-left and
    normalised again: the dense equivalent of sampling the coarse map bilinearly at every pixel
    centre and normalising (SuperPoint, XFeat and the STDLoc paper sample it that way).

    Args:
        coarse: descriptor map of an input zero-padded at the bottom/right to ``(h*s, w*s)``.
            # [B, D, h, w]
        stride: ``s``, input pixels per coarse cell.
        size: ``(H, W)`` of the unpadded input, ``H <= h*s`` and ``W <= w*s``.

    Returns:
        Unit-norm descriptors (zero where the coarse descriptors are all zero). # [B, D, H, W]

    Raises:
        ValueError: ``coarse`` is not 4-D, ``stride < 1`` or ``size`` exceeds the upsampled map.
    """
    if coarse.dim() != 4:
        raise ValueError(f"coarse descriptors must be [B, D, h, w], got {_describe(coarse)}")
    if stride < 1:
        raise ValueError(f"stride must be >= 1, got {stride}")
    h, w = int(coarse.shape[2]), int(coarse.shape[3])
    out_h, out_w = int(size[0]), int(size[1])
    if not (0 < out_h <= h * stride and 0 < out_w <= w * stride):
        raise ValueError(
            f"size {tuple(size)} must be positive and at most the upsampled map "
            f"({h * stride}, {w * stride}) of coarse map {h}x{w} at stride {stride}"
        )
    coarse = F.normalize(coarse, p=2, dim=1)
    dense = F.interpolate(
        coarse, size=(h * stride, w * stride), mode="bilinear", align_corners=False
    )
    return F.normalize(dense[..., :out_h, :out_w], p=2, dim=1)


def cell_logits_to_scores(logits: torch.Tensor, cell: int = 8) -> torch.Tensor:
    """Turn per-cell keypoint logits with a dustbin into a full-resolution score map.

    The SuperPoint / XFeat detector head: a softmax over the ``cell**2 + 1`` channels, the last
    ("no keypoint") dustbin dropped, and channel ``k`` of cell ``(i, j)`` placed at pixel
    ``(x, y) = (cell*j + k % cell, cell*i + k // cell)`` (depth-to-space, ``pixel_shuffle``).

    Args:
        logits: detector-head output. # [B, cell**2 + 1, h, w]
        cell: cell side in pixels.

    Returns:
        Keypoint probabilities in ``[0, 1]``. # [B, 1, h*cell, w*cell]

    Raises:
        ValueError: ``logits`` is not 4-D with ``cell**2 + 1`` channels.
    """
    if logits.dim() != 4 or logits.shape[1] != cell * cell + 1:
        raise ValueError(
            f"keypoint logits must be [B, {cell * cell + 1}, h, w] for {cell}x{cell} cells, got "
            f"{_describe(logits)}"
        )
    probs = torch.softmax(logits, dim=1)[:, :-1]  # [B, cell**2, h, w]
    return F.pixel_shuffle(probs, cell)  # [B, 1, h*cell, w*cell]


class DenseExtractor(nn.Module, abc.ABC):
    """Base class of dense local-feature extractors.

    Subclasses set (or override as properties) :attr:`name`, :attr:`descriptor_dim` and
    :attr:`stride`, implement :meth:`build` (a randomly initialised network for one variant,
    no I/O) and :meth:`_extract` (the network on a validated image). :meth:`forward` validates
    the input and returns a :class:`DenseFeatures`.

    Shape:
        - Input: ``image`` ``[B, 3, H, W]`` float RGB in ``[0, 1]``.
        - Output: :class:`DenseFeatures` with ``descriptors`` ``[B, D, ceil(H/stride),
          ceil(W/stride)]`` and optional ``scores``.
    """

    #: Registry name of the extractor (variant), e.g. ``"alike-n"``.
    name: str = ""
    #: Descriptor dimension ``D``.
    descriptor_dim: int = 0
    #: Input pixels per feature-map pixel.
    stride: int = 1

    @property
    def weights_name(self) -> str:
        """Key of this extractor's weights in :data:`stdloc.features.weights.KNOWN_WEIGHTS`."""
        return self.name

    @classmethod
    @abc.abstractmethod
    def build(cls, variant: str | None = None) -> Self:
        """Build a randomly initialised network for ``variant`` (no weights are loaded).

        Args:
            variant: registry name of the variant, or ``None`` for the class's only one.

        Raises:
            ValueError: if the class has no such variant.
        """

    @abc.abstractmethod
    def _extract(self, image: torch.Tensor) -> DenseFeatures:
        """Run the network on a validated ``image`` [B, 3, H, W] in [0, 1]."""

    def forward(self, image: torch.Tensor) -> DenseFeatures:
        """Extract dense features.

        Args:
            image: RGB images with values in ``[0, 1]`` (no mean/std normalisation); cast to
                the network's parameter dtype. # [B, 3, H, W]

        Returns:
            The :class:`DenseFeatures` of the batch.

        Raises:
            ValueError: if ``image`` is not a float ``[B, 3, H, W]`` tensor in ``[0, 1]`` or
                is not on the network's device.
        """
        check_image(image)
        param = next(self.parameters(), None)
        if param is not None:
            if image.device != param.device:
                raise ValueError(
                    f"image is on {image.device} but {type(self).__name__} is on "
                    f"{param.device}; move one of them (image.to(...) or model.to(...))"
                )
            image = image.to(param.dtype)
        return self._extract(image)

    def sparse_maps(self, image: torch.Tensor
                    ) -> tuple[torch.Tensor | None, Callable[[torch.Tensor], torch.Tensor]]:
        """The score map and a descriptor sampler of one image, for sparse keypoints.

        The default runs :meth:`forward` and samples its dense descriptors bilinearly;
        extractors with a cheaper way to describe a few points override it (ALIKE).

        Args:
            image: RGB in ``[0, 1]``. # [1, 3, H, W]

        Returns:
            ``(scores # [hs, ws] or None, describe)``: ``describe(xy # [K, 2])`` gives the
            L2-normalised descriptors # [K, D] at continuous pixel coordinates ``xy`` (pixel
            centres at +0.5) of the image.
        """
        out = self(image)
        desc = out.descriptors[0]  # [D, h, w]
        height, width = image.shape[-2:]

        def describe(xy: torch.Tensor) -> torch.Tensor:
            grid = torch.stack([xy[:, 0] / width * 2 - 1, xy[:, 1] / height * 2 - 1], 1)
            sampled = F.grid_sample(desc[None].float(), grid[None, None].to(desc.device),
                                    mode="bilinear", align_corners=False)[0, :, 0].T
            return F.normalize(sampled, dim=1)

        return (None if out.scores is None else out.scores[0, 0]), describe

    def load_weights(self, path: str | Path, strict: bool = True) -> Self:
        """Load a state dict from ``path`` into this network and switch to eval mode.

        Args:
            path: a ``.pth`` file holding a plain state dict (tensors only; loaded with
                ``weights_only=True`` and mapped to the network's device).
            strict: passed to :meth:`torch.nn.Module.load_state_dict`.

        Returns:
            ``self``, for chaining.

        Raises:
            FileNotFoundError: if ``path`` does not exist.
            RuntimeError: if the keys or shapes do not match the network (``strict=True``).
        """
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"weights file {str(path)!r} does not exist")
        param = next(self.parameters(), None)
        device = param.device if param is not None else torch.device("cpu")
        state = torch.load(path, map_location=device, weights_only=True)
        if not isinstance(state, dict):
            raise RuntimeError(
                f"{str(path)!r} does not hold a state dict (got {type(state).__name__})"
            )
        self.load_state_dict(state, strict=strict)
        logger.debug("loaded %s weights from %s", self.name, path)
        return self.eval()

    @classmethod
    def from_pretrained(
        cls,
        variant: str | None = None,
        weights: str | Path | None = None,
        *,
        device: torch.device | str | None = None,
        allow_download: bool | None = None,
        cache_dir: str | Path | None = None,
    ) -> Self:
        """Build ``variant`` and load its pretrained weights, in eval mode.

        Args:
            variant: registry name of the variant (``None`` for single-variant classes).
            weights: explicit weights file; otherwise they are found by
                :func:`stdloc.features.weights.resolve_weights` (``STDLOC_WEIGHTS_DIR``, the
                user cache, then a checksum-verified download).
            device: where to put the network (default: CPU).
            allow_download: see :func:`~stdloc.features.weights.resolve_weights`.
            cache_dir: see :func:`~stdloc.features.weights.resolve_weights`.

        Raises:
            ValueError: unknown variant.
            stdloc.features.weights.WeightsNotFoundError: the weights cannot be found.
        """
        from stdloc.features.weights import resolve_weights

        model = cls.build(variant)
        if device is not None:
            model = model.to(device)
        path = resolve_weights(
            model.weights_name, weights, allow_download=allow_download, cache_dir=cache_dir
        )
        return model.load_weights(path)

    def extra_repr(self) -> str:
        return f"name={self.name!r}, descriptor_dim={self.descriptor_dim}, stride={self.stride}"


def match_feature_resolution(rendered: torch.Tensor, stride: int,
                             size: tuple[int, int]) -> torch.Tensor:
    """Bring a rendered feature map to a stride-``stride`` extractor's resolution.

    Each output pixel ``(i, j)`` is the mean of the rendered pixels
    ``[i*stride, (i+1)*stride) x [j*stride, (j+1)*stride)`` that exist (the footprint of
    :class:`~stdloc.features.DenseFeatures`), L2-renormalised. With ``stride == 1`` the map is
    returned unchanged.

    Args:
        rendered: rendered features at the working resolution. # [H, W, D]
        stride: input pixels per feature pixel.
        size: the target map size ``(h, w) == (ceil(H / stride), ceil(W / stride))``.

    Returns:
        Features at the target resolution. # [h, w, D]
    """
    H, W = rendered.shape[:2]
    expected = (math.ceil(H / stride), math.ceil(W / stride))
    if tuple(size) != expected:
        raise ValueError(f"a stride-{stride} feature map of a {W}x{H} image is "
                         f"{expected[1]}x{expected[0]}, got target size {size[1]}x{size[0]}")
    if stride == 1:
        return rendered
    x = rendered.permute(2, 0, 1)[None]  # [1, D, H, W]
    # ceil_mode with no padding: edge windows are clipped and divided by the pixels they hold
    pooled = F.avg_pool2d(x, stride, stride, ceil_mode=True, count_include_pad=False)
    return F.normalize(pooled[0].permute(1, 2, 0), dim=-1)
