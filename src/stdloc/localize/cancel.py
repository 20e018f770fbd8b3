"""Stopping a localization early: a caller's ``should_stop`` checked at stage boundaries.

A service that gives up on a request (its timeout passed) cannot interrupt a running thread;
instead it hands :meth:`~stdloc.localize.Localizer.localize` a ``should_stop`` callable
(for example ``threading.Event().is_set``). The localizer calls it between stages (after the
features, after the sparse stage, before each dense iteration, before verification) and
raises :class:`LocalizationCancelledError` there, so the worker is free at the next boundary
rather than after the whole query.
"""

from __future__ import annotations

from collections.abc import Callable

__all__ = ["LocalizationCancelledError", "StopCheck", "check_stop"]

#: A callable answering "should the localization stop now?".
StopCheck = Callable[[], bool]


class LocalizationCancelledError(RuntimeError):
    """The caller asked the localization to stop; ``stage`` is where it stopped."""

    def __init__(self, stage: str) -> None:
        super().__init__(f"localization cancelled by its caller before {stage}")
        self.stage = stage


def check_stop(should_stop: StopCheck | None, stage: str) -> None:
    """Raise :class:`LocalizationCancelledError` if ``should_stop`` says so (None: never)."""
    if should_stop is not None and should_stop():
        raise LocalizationCancelledError(stage)
