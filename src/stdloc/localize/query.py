"""A query's inputs, checked: the image, its preprocessing and a tracking prior.

Every mistake in what a caller hands :meth:`~stdloc.localize.Localizer.localize` is a
:class:`LocalizationInputError` (a ``ValueError``), so that a caller such as the service can
answer those as the client's error and everything else as its own bug.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import torch

from stdloc.cameras import Camera
from stdloc.features.keypoints import SparseFeatures
from stdloc.imageio import read_rgb

if TYPE_CHECKING:
    from stdloc.localize.photos import MatchMemo, PhotoResult

__all__ = ["QUERY_PREPROCESSING", "LocalizationInputError", "RoutedQuery", "as_image",
           "checked_prior", "load_image", "preprocess_query"]


@dataclass(frozen=True, eq=False)
class RoutedQuery:
    """What a chunked map's routing hands the chunk it tries
    (:meth:`~stdloc.localize.Localizer.localize`'s ``routed``).

    Attributes:
        photo_query: the preprocessed query's keypoints at the photos' resolution
            (:func:`~stdloc.localize.photos.photo_camera`), detected with ``config.photos``'
            ``max_keypoints`` and ``nms_radius`` (None: the chunk detects them).
        photos: the chunk's photos the routing ranked by their matches with the query, best
            first (:attr:`~stdloc.localize.config.RoutingConfig.photos_first`): the photo
            refinement starts from them, before the sparse stage, which runs only if that
            pose fails or is rejected (None: the usual stages). # [k]
        fallback: with ``photos``, whether the usual stages run when those photos give no
            verified pose (False: the query fails there; a chunked map passes False where
            the chunk's photos match the query weakly,
            :attr:`~stdloc.localize.config.RoutingConfig.retry_match_ratio`).
        photo: the photo refinement from ``photos``, already run on the chunk's photos
            before its map was loaded (a chunked map does so where ``fallback`` is False, so
            that a query failing there never loads the chunk); None: run it here.
        photo_matches: the query's matches with the photos that refinement met (reused).
    """

    photo_query: SparseFeatures | None = None
    photos: np.ndarray | None = None
    fallback: bool = True
    photo: PhotoResult | None = None
    photo_matches: MatchMemo | None = None


def routed_photos_failed(why: str) -> str:
    """The failure reason of a query whose routed photos gave no verified pose where the
    other stages may not follow (:attr:`RoutedQuery.fallback` False)."""
    return (f"photo refinement from the routed photos: {why}; the routing's matches are too "
            "few for the other stages")


class LocalizationInputError(ValueError):
    """A query the localizer cannot take as given: an image that is not ``[H, W, 3]`` RGB, a
    camera of another size than its image, a malformed prior, or tracking on a localizer that
    cannot refine a prior. The message says which input and what was expected."""


def load_image(path: str | os.PathLike[str]) -> torch.Tensor:
    """An image file as displayed (EXIF orientation applied), float32 RGB in [0, 1].
    -> # [H, W, 3]"""
    return torch.from_numpy(read_rgb(path).astype(np.float32) / 255.0)


def as_image(image: torch.Tensor | np.ndarray | str | os.PathLike[str]) -> torch.Tensor:
    """Path, uint8 or float array -> float32 RGB in [0, 1]. # [H, W, 3]

    Raises:
        LocalizationInputError: the array is not ``[H, W, 3]``.
    """
    if isinstance(image, (str, os.PathLike)):
        return load_image(image)
    t = image if isinstance(image, torch.Tensor) else torch.from_numpy(np.array(image))
    if t.dim() != 3 or t.shape[2] != 3:
        raise LocalizationInputError(f"query image must be [H, W, 3] RGB, got shape "
                                     f"{tuple(t.shape)}")
    return t.float() / 255.0 if t.dtype == torch.uint8 else t.float()


def check_camera(camera: Camera, image: torch.Tensor) -> None:
    """Raise :class:`LocalizationInputError` unless ``camera`` has the size of ``image``
    # [H, W, 3] (a mismatch is an error, never a silent rescale)."""
    try:
        camera.check_image_size(image.shape[1], image.shape[0], what="query image")
    except ValueError as err:
        raise LocalizationInputError(str(err)) from None


def checked_prior(prior_w2c: np.ndarray, camera: Camera) -> np.ndarray:
    """A tracking prior as a float64 rigid pose. # [4, 4]

    Raises:
        LocalizationInputError: not a 4x4 array, or not a finite rigid transform.
    """
    prior = np.asarray(prior_w2c, dtype=np.float64)
    if prior.shape != (4, 4):
        raise LocalizationInputError(f"prior_w2c must have shape (4, 4), got {prior.shape}")
    try:
        camera.with_pose(prior)  # raises on a non-finite or non-rigid pose
    except ValueError as err:
        raise LocalizationInputError(f"prior_w2c: {err}") from None
    return prior


def _clahe(image: torch.Tensor) -> torch.Tensor:
    """CLAHE as :func:`stdloc.data.preprocess.apply_clahe` applies it to mapping images."""
    from stdloc.data.preprocess import clahe_rgb

    out = clahe_rgb(image.detach().cpu().numpy())  # uint8
    return torch.from_numpy(out.astype(np.float32) / 255.0)


#: Preprocessing a map records (``map.json`` ``scene.preprocess``) that queries get too
#: (masks are a mapping-only input).
QUERY_PREPROCESSING = {"clahe": _clahe}


def preprocess_query(image: torch.Tensor, names: tuple[str, ...]) -> torch.Tensor:
    """``image`` # [H, W, 3] through the map's query preprocessing ``names`` (in order,
    :data:`QUERY_PREPROCESSING`). # [H, W, 3]"""
    for name in names:
        image = QUERY_PREPROCESSING[name](image)
    return image
