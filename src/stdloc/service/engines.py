"""What the service runs a localization on: a map loaded in this process, or elsewhere.

:func:`stdloc.service.app.create_app` talks to every map through the small
:class:`MapEngine` interface, so the same app (its auth, limits, admission and error table)
serves maps loaded here (:class:`LocalEngine`) and maps held by Ray Serve replicas
(:class:`stdloc.service.ray_serve.RayEngine`).

An engine's :meth:`~MapEngine.localize` is blocking: the app calls it on one of its worker
threads, with a ``should_stop`` it sets when the request's time is up.
"""

from __future__ import annotations

from typing import Any, Protocol

import numpy as np

from stdloc.cameras import Camera
from stdloc.localize import Localizer
from stdloc.localize.cancel import StopCheck

__all__ = ["LocalEngine", "MapEngine", "localizer_info"]


class MapEngine(Protocol):
    """One served map."""

    def info(self) -> dict[str, Any]:
        """``{"num_gaussians", "num_landmarks", "feature_dim", "extractor", "longest_edge",
        "tracking"}`` (``tracking``: whether the map is served with a dense stage or the
        photo refinement, either of which can refine a prior)."""
        ...

    def localize(self, image: np.ndarray, camera: Camera, prior_w2c: np.ndarray | None,
                 should_stop: StopCheck) -> dict[str, Any]:
        """:meth:`Localizer.localize` as :meth:`LocalizationResult.to_dict`.

        Raises:
            LocalizationInputError: the localizer's input errors (the app answers 422;
                any other exception is a 500).
            LocalizationCancelledError: ``should_stop`` answered True at a stage boundary.
        """
        ...

    def warm_up(self) -> float:
        """Run one localization of every stage; the seconds it took."""
        ...


def localizer_info(localizer: Localizer) -> dict[str, Any]:
    """The map summary ``GET /v1/maps`` lists for a loaded :class:`Localizer`."""
    return {"num_gaussians": localizer.num_gaussians,
            "num_landmarks": localizer.num_landmarks,
            "feature_dim": localizer.feature_dim,
            "extractor": localizer.extractor.name,
            "longest_edge": localizer.map_longest_edge,
            "tracking": localizer.can_track}


class LocalEngine:
    """A map loaded in this process."""

    def __init__(self, localizer: Localizer) -> None:
        self.localizer = localizer

    def info(self) -> dict[str, Any]:
        return localizer_info(self.localizer)

    def localize(self, image: np.ndarray, camera: Camera, prior_w2c: np.ndarray | None,
                 should_stop: StopCheck) -> dict[str, Any]:
        result = self.localizer.localize(image, camera, prior_w2c=prior_w2c,
                                         should_stop=should_stop)
        return result.to_dict()

    def warm_up(self) -> float:
        return self.localizer.warm_up()
