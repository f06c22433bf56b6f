"""Large zeroed numpy arrays backed by transparent huge pages, so that filling them costs no page faults.

A fit writes each of its big buffers (the decoded images' planes, the ``(P, C, H, W)`` responses, the maps)
once, right after allocating it.  Fresh memory is mapped page by page on that first write: one fault per
4 KiB page.  On the project's virtual machines a fault costs about 10 us, so filling the responses of a
2064x2064 RGB capture (0.9 GiB) spends over a second in the kernel (``scripts/bench_fit.py``; measured
1.14 s of system time for 0.46 GiB).  Where the kernel offers transparent huge pages on request
(``/sys/kernel/mm/transparent_hugepage/enabled`` is ``madvise`` or ``always``), :func:`zeros` maps the array
with ``MADV_HUGEPAGE``: one fault per 2 MiB, and the same fill took 0.06 s of system time.  Elsewhere (other
systems, small arrays, huge pages off) it is ``numpy.zeros``.

The arrays are ordinary writable numpy arrays; their memory is returned to the system when the last view
of them is freed.  Importable without torch.

Example:
    >>> a = zeros((2, 3), np.float32)
    >>> a.shape, a.dtype, float(a.sum()), a.flags.writeable
    ((2, 3), dtype('float32'), 0.0, True)
"""
from __future__ import annotations

import mmap
from functools import lru_cache
from pathlib import Path

import numpy as np

__all__ = ["HUGE_PAGE_MIN_BYTES", "huge_pages_available", "zeros"]

HUGE_PAGE_MIN_BYTES = 8 << 20
"""Arrays at least this large (8 MiB: four huge pages) are mapped with huge pages; smaller ones use numpy."""


@lru_cache(maxsize=1)
def huge_pages_available() -> bool:
    """Whether anonymous mappings may ask for transparent huge pages (Linux, THP ``madvise`` or ``always``).

    Example:
        >>> isinstance(huge_pages_available(), bool)
        True
    """
    if not hasattr(mmap, "MADV_HUGEPAGE"):
        return False
    try:
        mode = Path("/sys/kernel/mm/transparent_hugepage/enabled").read_text()
    except OSError:
        return False
    return "[madvise]" in mode or "[always]" in mode


def zeros(shape, dtype=np.float32) -> np.ndarray:
    """A zeroed C-order array, on huge pages when it is large and the system allows (module docstring).

    Example:
        >>> a = zeros((4, 1024, 1024))  # 16 MiB
        >>> a[:] = 1.0
        >>> a.shape, float(a[3, 1023, 1023])
        ((4, 1024, 1024), 1.0)
    """
    dtype = np.dtype(dtype)
    shape = tuple(int(s) for s in (shape if isinstance(shape, (tuple, list)) else (shape,)))
    nbytes = int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
    if nbytes < HUGE_PAGE_MIN_BYTES or not huge_pages_available():
        return np.zeros(shape, dtype)
    try:
        buf = mmap.mmap(-1, nbytes, flags=mmap.MAP_PRIVATE | mmap.MAP_ANONYMOUS)
        buf.madvise(mmap.MADV_HUGEPAGE)
    except (OSError, ValueError):  # no such mapping here (limits, seccomp): plain numpy
        return np.zeros(shape, dtype)
    return np.frombuffer(buf, dtype=dtype).reshape(shape)  # anonymous memory starts zeroed
