"""Admission of localizations before their bodies are read, and the threads that run them.

:class:`Admission` hands out at most ``slots`` places first come, first served, with at most
``max_waiting`` requests waiting (bodies unread); :class:`Workers` runs the admitted
localizations and keeps the running mean of a job's time (the ``Retry-After`` estimate).
"""

from __future__ import annotations

import asyncio
import collections
import concurrent.futures
import contextlib
import time
from collections.abc import Callable
from typing import Any

from stdloc.service.metrics import ServiceMetrics

__all__ = ["Admission", "OverloadedError", "Workers", "discard_outcome"]


class OverloadedError(Exception):
    """No admission slot and no room to wait for one."""


class Admission:
    """First-come, first-served admission of localizations.

    At most ``slots`` requests are admitted at once (their bodies read, their localization
    running or waiting for a worker); at most ``max_waiting`` more wait for a slot in arrival
    order, their bodies not yet read (a waiting request costs a connection, not its upload).
    A freed slot goes to the oldest waiter, so a client that was just served cannot overtake
    one that has been waiting. Runs on the event loop; :meth:`release_threadsafe` is for
    worker threads.
    """

    def __init__(self, slots: int, max_waiting: int, metrics: ServiceMetrics) -> None:
        self._free = slots
        self._max_waiting = max_waiting
        self._waiters: collections.deque[asyncio.Future[bool]] = collections.deque()
        self._metrics = metrics
        self.slots = slots
        self.loop: asyncio.AbstractEventLoop | None = None

    @property
    def admitted(self) -> int:
        return self.slots - self._free

    @property
    def waiting(self) -> int:
        return len(self._waiters)

    def _update(self) -> None:
        self._metrics.queue.set(self.admitted)
        self._metrics.waiting.set(self.waiting)

    async def acquire(self, timeout: float) -> bool:
        """Take a slot, waiting at most ``timeout`` seconds for one (False: timed out).

        Raises:
            OverloadedError: no slot free and ``max_waiting`` requests already wait.
        """
        self.loop = asyncio.get_running_loop()
        if self._free > 0 and not self._waiters:
            self._free -= 1
            self._update()
            return True
        if self.waiting >= self._max_waiting or timeout <= 0:
            raise OverloadedError
        waiter: asyncio.Future[bool] = self.loop.create_future()
        self._waiters.append(waiter)
        self._update()
        try:
            await asyncio.wait_for(asyncio.shield(waiter), timeout)
        except asyncio.TimeoutError:
            pass
        except BaseException:  # the request was cancelled while it waited
            if waiter.done() and not waiter.cancelled():
                self.release()  # it had just been handed a slot: pass it on
            raise
        finally:
            self._leave(waiter)
        return waiter.done() and not waiter.cancelled()  # handed a slot, maybe as time ran out

    def _leave(self, waiter: asyncio.Future[bool]) -> None:
        """Take ``waiter`` out of the line (release() already did if it handed it a slot)."""
        if not waiter.done():
            waiter.cancel()
        with contextlib.suppress(ValueError):
            self._waiters.remove(waiter)
        self._update()

    def release(self) -> None:
        """Free a slot: hand it to the oldest waiter, else keep it."""
        if self._waiters:  # every waiter in the line is pending (they leave on exit)
            self._waiters.popleft().set_result(True)
            self._update()
            return
        self._free += 1
        self._update()

    def release_threadsafe(self) -> None:
        """:meth:`release` from any thread (a finished job's callback)."""
        if self.loop is not None and not self.loop.is_closed():
            self.loop.call_soon_threadsafe(self.release)


class Workers:
    """The localization threads, and the running mean of a job's seconds (Retry-After)."""

    def __init__(self, workers: int) -> None:
        self._pool = concurrent.futures.ThreadPoolExecutor(workers, "stdloc-localize")
        self.workers = workers
        self.mean_s = 1.0

    def submit(self, fn: Callable[..., Any], *args: Any) -> concurrent.futures.Future:
        def run() -> Any:
            t0 = time.perf_counter()
            try:
                return fn(*args)
            finally:
                self.mean_s = 0.8 * self.mean_s + 0.2 * (time.perf_counter() - t0)

        return self._pool.submit(run)

    def shutdown(self) -> None:
        self._pool.shutdown(wait=True, cancel_futures=True)


def discard_outcome(future: asyncio.Future) -> None:
    """Retrieve a given-up job's outcome (its cancellation), so nothing logs it as lost."""
    if not future.cancelled():
        future.exception()
