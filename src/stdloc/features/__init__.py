"""Dense local-feature extractors behind one protocol and an explicit registry.

Example::

    from stdloc.features import create_extractor

    model = create_extractor("alike-n")  # weights: STDLOC_WEIGHTS_DIR, cache, or download
    with torch.inference_mode():
        feats = model(image)             # image [B, 3, H, W] float in [0, 1]
    feats.descriptors                    # [B, 128, H, W], unit L2 norm over dim 1
    feats.scores                         # [B, 1, H, W] keypoint scores in (0, 1)

Extractors with optional dependencies are imported only when created through
:func:`create_extractor`: :class:`XFeat` is importable here, but building one imports kornia
(``pip install "stdloc[xfeat]"``).
"""

from stdloc.features.alike import ALIKE, ALIKE_VARIANTS, ALIKEConfig
from stdloc.features.base import (
    DenseExtractor,
    DenseFeatures,
    cell_logits_to_scores,
    check_image,
    upsample_descriptors,
)
from stdloc.features.registry import (
    EXTRACTORS,
    ExtractorSpec,
    available_extractors,
    create_extractor,
    extractor_named,
)
from stdloc.features.superpoint import SuperPoint
from stdloc.features.weights import (
    KNOWN_WEIGHTS,
    WeightsChecksumError,
    WeightsInfo,
    WeightsNotFoundError,
    default_cache_dir,
    download_weights,
    resolve_weights,
)
from stdloc.features.xfeat import XFeat

__all__ = [
    "ALIKE",
    "ALIKE_VARIANTS",
    "EXTRACTORS",
    "KNOWN_WEIGHTS",
    "ALIKEConfig",
    "DenseExtractor",
    "DenseFeatures",
    "ExtractorSpec",
    "SuperPoint",
    "WeightsChecksumError",
    "WeightsInfo",
    "WeightsNotFoundError",
    "XFeat",
    "available_extractors",
    "cell_logits_to_scores",
    "check_image",
    "create_extractor",
    "extractor_named",
    "default_cache_dir",
    "download_weights",
    "resolve_weights",
    "upsample_descriptors",
]
