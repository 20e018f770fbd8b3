"""stdloc.heap: a training loop's freed memory stays in the heap (glibc), and only there."""

from __future__ import annotations

import resource

import pytest
import torch

from stdloc.heap import _NESTING, RETAIN_HEAP_ENV, _glibc, retained_heap

needs_glibc = pytest.mark.skipif(_glibc() is None, reason="mallopt is glibc's")
#: Tensors like one training step's, in floats: one above glibc's largest mmap threshold
#: (40 MB: by default a fresh mmap every time, 9,766 pages), the others below it (a 170k
#: map's gradients and image buffers, 8-24 MB).
_STEP_FLOATS = (10_000_000, 6_000_000, 5_000_000, 2_000_000)
_BIG_PAGES = _STEP_FLOATS[0] * 4 // 4096


def _faults_of_reallocation(times: int = 6) -> int:
    """Minor page faults while ``times`` steps allocate, fill and free :data:`_STEP_FLOATS`."""

    def step() -> None:
        tensors = [torch.empty(n).fill_(1.0) for n in _STEP_FLOATS]
        del tensors

    for _ in range(3):  # the first ones may grow the heap
        step()
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    for _ in range(times):
        step()
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before


@needs_glibc
def test_retained_heap_stops_refaulting_freed_memory_and_restores_glibc() -> None:
    outside = _faults_of_reallocation()
    with retained_heap() as active:
        assert active
        with retained_heap() as inner:  # nested: the outer block's settings stay
            assert inner
        inside = _faults_of_reallocation()
    # Retained, freed pages are reused: measured 0 faults in six steps (at most one block's
    # worth allowed), where glibc's defaults faulted the 40 MB block in again at (nearly)
    # every step, up to 134k faults (how many depends on the heap's history, so that side
    # is reported, not asserted).
    assert inside <= _BIG_PAGES, (inside, outside)
    assert _NESTING.depth == 0 and not _NESTING.active  # glibc's defaults are back


def test_retained_heap_switch(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(RETAIN_HEAP_ENV, "0")
    with retained_heap() as active:
        assert not active
    monkeypatch.setenv(RETAIN_HEAP_ENV, "maybe")
    expected = r"\$STDLOC_RETAIN_HEAP: expected 0 or 1, got 'maybe'"
    with pytest.raises(ValueError, match=expected), retained_heap():
        pass
