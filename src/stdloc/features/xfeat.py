"""XFeat dense descriptors and keypoint scores (Potje et al., CVPR 2024), through kornia.

The network is kornia's :class:`kornia.feature.XFeatModel` (``pip install "stdloc[xfeat]"``);
kornia is imported only when an :class:`XFeat` is built, so ``import stdloc.features`` never
needs it. The 64-D descriptor map at 1/8 is bilinearly upsampled to the input resolution and
L2-normalised like SuperPoint's (:func:`~stdloc.features.base.upsample_descriptors`); the
65-logit keypoint head becomes a full-resolution score map.

Unlike :class:`kornia.feature.XFeat`, which resizes images to multiples of 32, the image is
zero-padded (after normalisation, i.e. with its mean gray) at the bottom/right, so feature-map
pixels stay aligned with input pixels. XFeat instance-normalises the gray image; here the
statistics come from the unpadded image, so padding does not change them (kornia's
``InstanceNorm2d`` has no parameters; it is replaced by an identity inside the network).

Weights: the published ``xfeat.pt`` (the state dict of ``XFeatModel``, loaded with
``strict=True``) is found by :func:`~stdloc.features.weights.resolve_weights` in
``$STDLOC_WEIGHTS_DIR``, then in kornia's cache (``<torch hub dir>/checkpoints``, or
``cache_dir``), then downloaded with kornia's loader from kornia's URL and checked against
its SHA-256 -- unless ``allow_download=False`` or ``STDLOC_OFFLINE=1``, which raise
:class:`~stdloc.features.weights.WeightsNotFoundError` without touching the network.

Example:
    >>> model = XFeat.from_pretrained()                       # doctest: +SKIP
    >>> feats = model(image)  # image [B, 3, H, W] RGB in [0, 1]  # doctest: +SKIP
    >>> feats.descriptors.shape, feats.scores.shape           # doctest: +SKIP
    (torch.Size([B, 64, H, W]), torch.Size([B, 1, H, W]))
"""

from __future__ import annotations

import importlib
import logging
from pathlib import Path
from types import ModuleType

import torch
import torch.nn.functional as F  # noqa: N812 (the PyTorch convention)
from torch import nn

from stdloc.features.base import (
    DenseExtractor,
    DenseFeatures,
    cell_logits_to_scores,
    upsample_descriptors,
)
from stdloc.features.weights import (
    WeightsChecksumError,
    WeightsInfo,
    resolve_weights,
)
from stdloc.hashing import file_sha256

__all__ = [
    "XFEAT_CELL",
    "XFEAT_INSTALL_HINT",
    "XFeat",
    "download_with_kornia",
    "kornia_cache_dir",
]

logger = logging.getLogger(__name__)

#: Command that installs the optional dependency (kornia) of this module.
XFEAT_INSTALL_HINT = 'pip install "stdloc[xfeat]"'
#: Side of a keypoint / descriptor cell: the backbone's stride at its output.
XFEAT_CELL = 8
#: Input sides are padded to a multiple of this (the deepest block's stride, 1/32).
_PAD_MULTIPLE = 32


def _import_kornia(module: str) -> ModuleType:
    """Import a kornia module, or raise ImportError with the install command."""
    try:
        return importlib.import_module(module)
    except ImportError as err:
        raise ImportError(
            f"the XFeat extractor needs kornia>=0.9 ({module} could not be imported: {err}); "
            f"install it with: {XFEAT_INSTALL_HINT}"
        ) from err


def kornia_cache_dir() -> Path:
    """Where kornia's loader caches weights: ``<torch.hub.get_dir()>/checkpoints``."""
    return Path(torch.hub.get_dir()) / "checkpoints"


def download_with_kornia(info: WeightsInfo, cache_dir: Path, timeout: float) -> Path:
    """Fetch ``info.url`` with kornia's downloader into ``cache_dir / info.filename``.

    A ``downloader`` for :func:`~stdloc.features.weights.resolve_weights`: kornia retries
    transient failures, and rejects (moves aside or deletes) a file whose SHA-256 is not
    ``info.sha256``.

    Args:
        info: the weights to fetch.
        cache_dir: kornia's ``model_dir``; created if needed.
        timeout: seconds a connection or a single read may stall.

    Returns:
        Path of the verified file.

    Raises:
        ImportError: kornia is missing (the message gives the install command).
        WeightsChecksumError: the file has the wrong SHA-256.
        OSError: the download failed.
    """
    download = _import_kornia("kornia.core.download")
    rejected: list[WeightsChecksumError] = []

    def validate(path: str) -> None:
        got = file_sha256(path)
        if got != info.sha256.lower():
            rejected.append(
                WeightsChecksumError(
                    f"{info.filename} from {info.url} has SHA-256 {got}, expected {info.sha256}"
                    " (corrupt or changed upstream file); kornia discarded it"
                )
            )
            raise rejected[-1]

    try:
        path = download.download_file_from_url(
            info.url,
            file_name=info.filename,
            model_dir=str(cache_dir),
            progress=False,
            validate=validate,
            timeout=timeout,
        )
    except RuntimeError as err:  # kornia wraps every failed source in one RuntimeError
        if rejected:
            raise rejected[-1] from err
        raise OSError(f"kornia could not download it: {err}") from err
    return Path(path)


class XFeat(DenseExtractor):
    """XFeat dense feature network (kornia): 64-D descriptors upsampled to stride 1, scores.

    The constructor builds kornia's randomly initialised ``XFeatModel`` (in :attr:`net`) in
    eval mode; load the published weights with :meth:`from_pretrained` or
    :meth:`load_weights`. Gradients reach the parameters but not the image (XFeat normalises
    its input under ``torch.no_grad``).

    The RGB input becomes gray as XFeat does it (the channel mean), is instance-normalised
    over the image, zero-padded at the bottom/right to multiples of 32, run, and the outputs
    are cropped back.

    Shape:
        - Input: ``image`` ``[B, 3, H, W]`` float RGB in ``[0, 1]``, any ``H, W >= 1``.
        - Output: :class:`~stdloc.features.base.DenseFeatures` with ``descriptors``
          ``[B, 64, H, W]`` (unit L2 norm over the 64 channels), ``scores`` ``[B, 1, H, W]``
          in ``[0, 1]`` (the keypoint heatmap) and ``stride == 1``.

    Raises:
        ImportError: kornia is not installed (the message gives the install command).
    """

    name = "xfeat"
    descriptor_dim = 64
    stride = 1

    def __init__(self) -> None:
        super().__init__()
        kf = _import_kornia("kornia.feature")
        self.net: nn.Module = kf.XFeatModel()
        # Normalise with the statistics of the unpadded image in _extract instead; the norm
        # has no parameters or buffers, so the state-dict layout is unchanged.
        self.norm_eps = float(self.net.norm.eps)
        self.net.norm = nn.Identity()
        self.eval()

    @classmethod
    def build(cls, variant: str | None = None) -> XFeat:
        """Build the randomly initialised network (``variant``: ``None`` or ``"xfeat"``).

        Raises:
            ValueError: any other ``variant``.
            ImportError: kornia is missing.
        """
        if variant not in (None, cls.name):
            raise ValueError(f"unknown XFeat variant {variant!r}; known: {cls.name}")
        return cls()

    @classmethod
    def from_pretrained(
        cls,
        variant: str | None = None,
        weights: str | Path | None = None,
        *,
        device: torch.device | str | None = None,
        allow_download: bool | None = None,
        cache_dir: str | Path | None = None,
    ) -> XFeat:
        """Build XFeat and load the published ``xfeat.pt``, in eval mode.

        Args:
            variant: ``None`` or ``"xfeat"``.
            weights: explicit weights file (a state dict of ``XFeatModel``, not verified);
                otherwise ``$STDLOC_WEIGHTS_DIR/xfeat.pt``, then kornia's cache, then a
                download through kornia, all checked against the known SHA-256.
            device: where to put the network (default: CPU).
            allow_download: ``False`` forbids the download; ``None`` allows it unless
                ``STDLOC_OFFLINE`` is truthy.
            cache_dir: kornia's cache directory to search and download into (default
                :func:`kornia_cache_dir`).

        Raises:
            ImportError: kornia is missing.
            stdloc.features.weights.WeightsNotFoundError: the weights cannot be found (the
                message names the file, the places searched and how to supply it).
            stdloc.features.weights.WeightsChecksumError: a found or downloaded file has the
                wrong SHA-256.
        """
        model = cls.build(variant)
        if device is not None:
            model = model.to(device)
        path = resolve_weights(
            model.weights_name,
            weights,
            allow_download=allow_download,
            cache_dir=kornia_cache_dir() if cache_dir is None else cache_dir,
            downloader=download_with_kornia,
        )
        return model.load_weights(path)

    def load_weights(self, path: str | Path, strict: bool = True) -> XFeat:
        """Load an ``XFeatModel`` state dict (the published ``xfeat.pt`` layout) into :attr:`net`.

        Args:
            path: a file holding the state dict (loaded with ``weights_only=True``).
            strict: passed to :meth:`torch.nn.Module.load_state_dict`.

        Returns:
            ``self``, in eval mode.

        Raises:
            FileNotFoundError: ``path`` does not exist.
            RuntimeError: the file holds no state dict, or keys or shapes do not match.
        """
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"weights file {str(path)!r} does not exist")
        device = next(self.parameters()).device
        state = torch.load(path, map_location=device, weights_only=True)
        if not isinstance(state, dict):
            raise RuntimeError(
                f"{str(path)!r} does not hold a state dict (got {type(state).__name__})"
            )
        self.net.load_state_dict(state, strict=strict)
        logger.debug("loaded %s weights from %s", self.name, path)
        return self.eval()

    def normalized_gray(self, image: torch.Tensor) -> torch.Tensor:
        """XFeat's input: the channel mean, instance-normalised over each image.

        Args:
            image: RGB (or any channel count). # [B, C, H, W]

        Returns:
            Zero-mean, unit-variance gray (biased variance plus ``norm_eps``, as
            ``InstanceNorm2d``), without gradient. # [B, 1, H, W]
        """
        with torch.no_grad():
            gray = image.mean(dim=1, keepdim=True)
            var, mean = torch.var_mean(gray, dim=(2, 3), keepdim=True, correction=0)
            return (gray - mean) / torch.sqrt(var + self.norm_eps)

    def coarse_maps(
        self, normalized: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The network at 1/8 resolution on normalised gray with sides multiples of 32.

        Args:
            normalized: output of :meth:`normalized_gray`, zero-padded to multiples of 32
                (not checked). # [B, 1, H, W]

        Returns:
            ``(descriptors, logits, reliability)``: unnormalised descriptors
            # [B, 64, H/8, W/8]; keypoint logits, 64 cell positions then the dustbin
            # [B, 65, H/8, W/8]; reliability in (0, 1) # [B, 1, H/8, W/8].
        """
        return self.net(normalized)

    def _extract(self, image: torch.Tensor) -> DenseFeatures:
        """Normalise, pad to multiples of 32 (zeros, bottom/right), run, upsample and crop."""
        h, w = image.shape[-2:]
        x = self.normalized_gray(image)
        pad_h, pad_w = -h % _PAD_MULTIPLE, -w % _PAD_MULTIPLE
        if pad_h or pad_w:
            x = F.pad(x, (0, pad_w, 0, pad_h), mode="constant", value=0.0)
        coarse, logits, _ = self.coarse_maps(x)
        descriptors = upsample_descriptors(coarse, XFEAT_CELL, (h, w))
        scores = cell_logits_to_scores(logits, XFEAT_CELL)[..., :h, :w]
        return DenseFeatures(descriptors=descriptors, stride=1, scores=scores)
