"""Keep freed memory in the process heap during a training loop (glibc only).

A training step allocates and frees the same large tensors every step: images' worth of
channels in the raster's backward, one ``[N, D]`` gradient per parameter. glibc serves blocks
above its mmap threshold with a fresh ``mmap`` and returns them to the kernel on ``free``, and
trims the heap's top once it holds more than 128 kB free, so every step faults those pages
in again. On the 2-core machine this was measured at 17-49k page faults per step at 320 px
and up to a quarter of the step (``docs/tuning.md``, "A faster step").

:func:`retained_heap` sets glibc's ``mallopt`` for the block so that the heap serves every
size and keeps what is freed (no mmap, no trimming), then sets the values below back and
gives the free memory back (``malloc_trim``). It changes no result, only where memory
comes from.

Once ``mallopt`` has set any of these, glibc stops raising its mmap threshold dynamically
for the rest of the process. Set back to the 128 kB default, every block above it was a
fresh mmap again: queries localized after mapping in one process (``stdloc demo``, a bench
that maps and evaluates, a session that maps with a localizer loaded) took 1.30-1.44x a
fresh process's time, with 1.9-2.1 M page faults instead of 6 k for 40 demo-room queries
(``benchmarks/heap_after_mapping.py``, docs/tuning.md). So the block ends with the state
glibc's dynamic threshold reaches in a long-running process, :data:`_AFTER`: blocks up to
32 MiB (its ceiling on 64-bit) from the heap, trimmed beyond twice that; measured 0.70-0.84x
and 5-6 k faults. ``$STDLOC_RETAIN_HEAP=0`` turns it off.
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import functools
import logging
import platform
import threading
from collections.abc import Iterator

from stdloc.configs import env_switch

__all__ = ["RETAIN_HEAP_ENV", "retained_heap"]

log = logging.getLogger(__name__)

#: Environment switch: ``0`` leaves glibc's allocator settings alone in :func:`retained_heap`.
RETAIN_HEAP_ENV = "STDLOC_RETAIN_HEAP"

# mallopt parameters and glibc's defaults for them (malloc.h, malloc.c)
_M_TRIM_THRESHOLD, _M_TOP_PAD, _M_MMAP_THRESHOLD, _M_MMAP_MAX = -1, -2, -3, -4
_DEFAULTS = {_M_TRIM_THRESHOLD: 128 * 1024, _M_TOP_PAD: 0, _M_MMAP_THRESHOLD: 128 * 1024,
             _M_MMAP_MAX: 65536}
#: After the block: what glibc's dynamic threshold reaches once large blocks have been freed
#: (``DEFAULT_MMAP_THRESHOLD_MAX``, 32 MiB on 64-bit; the trim threshold twice it), since
#: it no longer adjusts itself (module docstring).
_AFTER = {**_DEFAULTS, _M_MMAP_THRESHOLD: 32 * 2**20, _M_TRIM_THRESHOLD: 64 * 2**20}
#: While retained: no mmap for any block, no trimming below 2 GiB free (mallopt's largest
#: value), and 64 MiB of slack whenever the heap grows.
_RETAINED = {_M_MMAP_MAX: 0, _M_TRIM_THRESHOLD: 2**31 - 1, _M_TOP_PAD: 64 * 2**20}


@functools.lru_cache(maxsize=1)
def _glibc() -> ctypes.CDLL | None:
    """glibc, when this process runs on it and it has ``mallopt``, else None."""
    if platform.system() != "Linux" or platform.libc_ver()[0] != "glibc":
        return None
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
    except OSError:
        return None
    return libc if hasattr(libc, "mallopt") and hasattr(libc, "malloc_trim") else None


def _set(libc: ctypes.CDLL, values: dict[int, int]) -> bool:
    return all(libc.mallopt(ctypes.c_int(k), ctypes.c_int(v)) == 1 for k, v in values.items())


class _Nesting:
    """How many :func:`retained_heap` blocks are open in this process: the allocator is
    process-wide, so only the outermost block sets and restores it."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.depth = 0
        self.active = False  # whether the outermost block's settings took


_NESTING = _Nesting()


@contextlib.contextmanager
def retained_heap() -> Iterator[bool]:
    """Run the block with glibc keeping freed memory in the heap; yields whether it does.

    Re-entrant (and thread-safe): an inner block leaves the outer block's settings in place.
    """
    libc = _glibc() if env_switch(RETAIN_HEAP_ENV) else None
    if libc is None:
        yield False
        return
    with _NESTING.lock:
        outer = _NESTING.depth == 0
        if outer:
            _NESTING.active = _set(libc, _RETAINED)
            if not _NESTING.active:
                _set(libc, _AFTER)
                log.debug("mallopt refused the retained-heap settings; glibc's defaults stay")
        ok = _NESTING.active
        _NESTING.depth += 1
    try:
        yield ok
    finally:
        with _NESTING.lock:
            _NESTING.depth -= 1
            if outer and ok:
                _NESTING.active = False
                _set(libc, _AFTER)
                libc.malloc_trim(ctypes.c_size_t(0))
