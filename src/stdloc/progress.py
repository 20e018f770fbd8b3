"""Progress bars that suit where they are written.

On a terminal a bar is an ordinary tqdm bar, redrawn in place. Off a terminal (a log file, a
CI job, ``stdloc demo > log``) redraws would keep every carriage-return frame, so the bar
writes nothing itself and logs a line through :mod:`logging` instead: one at most every
:data:`LOG_INTERVAL_S` seconds while it runs, and one when it ends.
"""

from __future__ import annotations

import logging
import sys
from collections.abc import Iterable
from typing import Any

from tqdm import tqdm

__all__ = ["LOG_INTERVAL_S", "LoggedBar", "progress_bar"]

logger = logging.getLogger("stdloc.progress")

#: Seconds between two log lines of a bar off a terminal.
LOG_INTERVAL_S = 10.0

#: How a bar with a known total reads in a log line (no bar drawing).
_LOG_FORMAT = ("{desc}: {percentage:3.0f}% {n_fmt}/{total_fmt} [{elapsed}<{remaining}, "
               "{rate_fmt}{postfix}]")


class _Discard:
    """A stream that drops what tqdm writes (its carriage returns and newlines)."""

    def write(self, text: str) -> int:
        return len(text)

    def flush(self) -> None:
        pass


class LoggedBar(tqdm):
    """A tqdm bar that logs its state (INFO) instead of drawing it: at most every
    ``mininterval`` seconds (default :data:`LOG_INTERVAL_S`) and once when it closes."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        kwargs["file"] = _Discard()
        kwargs.setdefault("mininterval", LOG_INTERVAL_S)
        kwargs["maxinterval"] = max(kwargs.get("maxinterval", 0.0), kwargs["mininterval"])
        self._closing = False
        self._logged_at: tuple[float, float] | None = None  # (time, n) of the last line
        super().__init__(*args, **kwargs)
        if self.total:
            self.bar_format = _LOG_FORMAT

    def _log(self) -> None:
        self._logged_at = (self._time(), self.n)
        logger.info("%s", self)

    def display(self, msg: str | None = None, pos: int | None = None) -> bool:
        """Log the state if it moved and the last line is ``mininterval`` seconds old
        (tqdm also redraws on ``set_postfix``, which must not log each time)."""
        if self.disable or self._closing or not self.n:
            return True
        last = self._logged_at
        if last is None or (self.n != last[1] and self._time() - last[0] >= self.mininterval):
            self._log()
        return True

    def close(self) -> None:
        if self.disable or self._closing:
            return super().close()
        self._closing = True
        if self._logged_at is None or self._logged_at[1] != self.n:
            self._log()
        super().close()


def progress_bar(iterable: Iterable[Any] | None = None, *, enabled: bool = True,
                 **kwargs: Any) -> tqdm:
    """A progress bar over ``iterable`` (tqdm's keyword arguments): drawn on a terminal,
    logged off one (module docstring), nothing with ``enabled=False``."""
    if not enabled:
        return tqdm(iterable, disable=True, **kwargs)
    stream = kwargs.get("file", sys.stderr)
    if getattr(stream, "isatty", lambda: False)():
        return tqdm(iterable, **kwargs)
    return LoggedBar(iterable, **{k: v for k, v in kwargs.items() if k != "file"})
