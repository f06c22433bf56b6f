"""roughtorch.io.memory: large zeroed arrays on transparent huge pages."""
from __future__ import annotations

import mmap

import numpy as np

from roughtorch.io.memory import HUGE_PAGE_MIN_BYTES, huge_pages_available, zeros


def _backing(a: np.ndarray):
    while isinstance(a, np.ndarray) and a.base is not None:
        a = a.base
    return a.obj if isinstance(a, memoryview) else a


def test_small_arrays_are_plain_numpy():
    a = zeros((3, 5), np.int32)
    assert a.shape == (3, 5) and a.dtype == np.int32 and not a.any()
    assert not isinstance(_backing(a), mmap.mmap)


def test_large_arrays_are_zeroed_writable_and_mapped_with_huge_pages_where_offered():
    n = HUGE_PAGE_MIN_BYTES // 4 + 123  # just over the threshold, not a multiple of the page size
    a = zeros((n,), np.float32)
    assert a.shape == (n,) and a.dtype == np.float32 and a.flags.writeable and a.flags.c_contiguous
    assert not a.any()
    a[:] = 2.5
    assert float(a.sum(dtype=np.float64)) == 2.5 * n
    assert isinstance(_backing(a), mmap.mmap) == huge_pages_available()
    b = zeros((2, 3, 1024, 1024), np.float32)  # multi-dimensional shapes, reshaped views
    b[1, 2, -1, -1] = 1.0
    assert b.shape == (2, 3, 1024, 1024) and float(b.sum()) == 1.0
