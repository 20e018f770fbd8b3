"""The explicit, read-only registry of dense extractors, by name.

Each entry names the class that implements it by import path, so an extractor's module (and
its optional dependencies) is imported only when that extractor is created. To add one, write
``stdloc/features/<model>.py`` with a :class:`~stdloc.features.base.DenseExtractor` subclass
and add an :class:`ExtractorSpec` line per variant to ``_SPECS`` below (plus its weights to
:data:`stdloc.features.weights.KNOWN_WEIGHTS`).
"""

from __future__ import annotations

import importlib
import logging
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType

import torch

from stdloc.features.base import DenseExtractor

__all__ = ["EXTRACTORS", "ExtractorSpec", "available_extractors", "create_extractor",
           "extractor_named"]

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class ExtractorSpec:
    """How to build one registered extractor.

    Attributes:
        name: registry name, e.g. ``"alike-n"``.
        target: ``"module:ClassName"`` of the :class:`DenseExtractor` subclass, imported lazily.
        variant: passed to the class's :meth:`~DenseExtractor.build` (``None``: its only one).
        install_hint: command that installs the optional dependencies of ``target``, shown if
            importing it fails (``None`` when it needs nothing beyond stdloc's requirements).
        description: one line for listings.
    """

    name: str
    target: str
    variant: str | None = None
    install_hint: str | None = None
    description: str = ""

    def load_class(self) -> type[DenseExtractor]:
        """Import and return the extractor class.

        Raises:
            ImportError: an optional dependency is missing (the message gives the install
                command).
            TypeError: ``target`` is not a :class:`DenseExtractor` subclass.
        """
        module_name, _, attr = self.target.partition(":")
        try:
            module = importlib.import_module(module_name)
        except ImportError as err:
            if self.install_hint is None:
                raise
            raise ImportError(
                f"extractor {self.name!r} needs an optional dependency ({err}); install it "
                f"with: {self.install_hint}"
            ) from err
        cls = getattr(module, attr)
        if not (isinstance(cls, type) and issubclass(cls, DenseExtractor)):
            raise TypeError(f"{self.target} is not a DenseExtractor subclass")
        return cls


_ALIKE = "stdloc.features.alike:ALIKE"

_SPECS = (
    ExtractorSpec("alike-t", _ALIKE, "alike-t", description="ALIKE tiny, 64-D, stride 1"),
    ExtractorSpec("alike-s", _ALIKE, "alike-s", description="ALIKE small, 96-D, stride 1"),
    ExtractorSpec("alike-n", _ALIKE, "alike-n", description="ALIKE normal, 128-D, stride 1"),
    ExtractorSpec("alike-l", _ALIKE, "alike-l", description="ALIKE large, 128-D, stride 1"),
    ExtractorSpec(
        "superpoint",
        "stdloc.features.superpoint:SuperPoint",
        description="SuperPoint (MagicLeap v1), 256-D at 1/8 upsampled to stride 1",
    ),
    ExtractorSpec(
        "xfeat",
        "stdloc.features.xfeat:XFeat",
        install_hint='pip install "stdloc[xfeat]"',
        description="XFeat (kornia), 64-D at 1/8 upsampled to stride 1",
    ),
)

#: Registered extractors by name (read-only).
EXTRACTORS: Mapping[str, ExtractorSpec] = MappingProxyType({s.name: s for s in _SPECS})


def available_extractors() -> tuple[str, ...]:
    """Names accepted by :func:`create_extractor`, in registry order."""
    return tuple(EXTRACTORS)


def create_extractor(
    name: str,
    weights: str | Path | None = None,
    pretrained: bool = True,
    device: torch.device | str | None = None,
    *,
    allow_download: bool | None = None,
    cache_dir: str | Path | None = None,
) -> DenseExtractor:
    """Build the registered extractor ``name``, in eval mode.

    Args:
        name: one of :func:`available_extractors`.
        weights: explicit weights file (implies loading weights even if ``pretrained`` is
            False); otherwise found by :func:`stdloc.features.weights.resolve_weights`.
        pretrained: load the published weights; ``False`` keeps the random initialisation.
        device: where to put the network (default: CPU).
        allow_download: see :func:`~stdloc.features.weights.resolve_weights`.
        cache_dir: see :func:`~stdloc.features.weights.resolve_weights`.

    Returns:
        The extractor.

    Raises:
        ValueError: ``name`` is not registered (the message lists the known names).
        stdloc.features.weights.WeightsNotFoundError: pretrained weights cannot be found.
        ImportError: an optional dependency of the extractor is missing.
    """
    spec = EXTRACTORS.get(name)
    if spec is None:
        raise ValueError(
            f"unknown extractor {name!r}; known extractors: {', '.join(available_extractors())}"
        )
    cls = spec.load_class()
    if pretrained or weights is not None:
        model = cls.from_pretrained(
            spec.variant,
            weights,
            device=device,
            allow_download=allow_download,
            cache_dir=cache_dir,
        )
    else:
        model = cls.build(spec.variant)
        if device is not None:
            model = model.to(device)
    logger.info(
        "created extractor %s (D=%d, stride=%d, pretrained=%s)",
        name,
        model.descriptor_dim,
        model.stride,
        pretrained or weights is not None,
    )
    return model


def extractor_named(name: str, *made: DenseExtractor | None,
                    device: torch.device | str | None = None) -> DenseExtractor:
    """The first of the extractors ``made`` (None entries skipped) whose name is ``name``, so
    that maps and stages sharing an extractor share one network; else a new one from
    :func:`create_extractor` (pretrained, on ``device``)."""
    for extractor in made:
        if extractor is not None and extractor.name == name:
            return extractor
    return create_extractor(name, device=device)
