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

**Recycling.**  Fresh memory costs its page faults whatever the page size (on the project's machines about
1.2 s per GiB first touched, which is more than decoding a GiB of EXR pixels).  A fit decodes one image after
another into same-sized buffers and then allocates maps of the same size: inside :func:`recycling`, a
buffer handed back with :func:`release` is kept and given to the next :func:`zeros` / :func:`empty` of the
same size, so its pages are touched once per fit instead of once per image.  Outside :func:`recycling`,
:func:`release` does nothing and the memory goes back to the system as usual.

Example:
    >>> a = zeros((2, 3), np.float32)
    >>> a.shape, a.dtype, float(a.sum()), a.flags.writeable
    ((2, 3), dtype('float32'), 0.0, True)
"""
from __future__ import annotations

import mmap
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from functools import lru_cache
from pathlib import Path

import numpy as np

__all__ = ["HUGE_PAGE_MIN_BYTES", "huge_pages_available", "zeros", "empty", "release", "recycling"]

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
    a, fresh = _allocate(shape, dtype)
    if a is None:
        return np.zeros(shape, dtype)
    if not fresh:  # a recycled buffer: anonymous memory starts zeroed, a reused one does not
        a.fill(0)
    return a


def empty(shape, dtype=np.float32) -> np.ndarray:
    """Like :func:`zeros` for an array the caller overwrites whole: a recycled buffer keeps its old values.

    Example:
        >>> a = empty((2, 3), np.float32)
        >>> a[:] = 2.0
        >>> a.shape, float(a.sum())
        ((2, 3), 12.0)
    """
    a, _ = _allocate(shape, dtype)
    return np.empty(shape, dtype) if a is None else a


def _allocate(shape, dtype) -> tuple[np.ndarray | None, bool]:
    """``(array, fresh)`` on an anonymous mapping (recycled when one of the size is pooled), or
    ``(None, True)`` where numpy should allocate (small arrays, no huge pages, no mapping)."""
    dtype = np.dtype(dtype)
    shape = tuple(int(s) for s in (shape if isinstance(shape, (tuple, list)) else (shape,)))
    nbytes = int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
    if nbytes < HUGE_PAGE_MIN_BYTES or not huge_pages_available():
        return None, True
    buf = _POOL.take(nbytes)
    fresh = buf is None
    if fresh:
        try:
            buf = mmap.mmap(-1, nbytes, flags=mmap.MAP_PRIVATE | mmap.MAP_ANONYMOUS)
        except (OSError, ValueError):  # no such mapping here (limits, seccomp): plain numpy
            return None, True
        try:
            buf.madvise(mmap.MADV_HUGEPAGE)
        except (OSError, ValueError):  # refused: the mapping works on small pages
            pass
    return np.frombuffer(buf, dtype=dtype).reshape(shape), fresh


class _Pool:
    """Released mappings by size, kept while :func:`recycling` is active (at most ``cap`` bytes)."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.depth = 0
        self.cap = 0
        self.held = 0
        self.free: dict[int, list[mmap.mmap]] = {}

    def take(self, nbytes: int) -> mmap.mmap | None:
        with self.lock:
            bufs = self.free.get(nbytes)
            if not bufs:
                return None
            self.held -= nbytes
            return bufs.pop()

    def put(self, buf: mmap.mmap) -> None:
        with self.lock:
            if self.depth and self.held + len(buf) <= self.cap:
                self.free.setdefault(len(buf), []).append(buf)
                self.held += len(buf)

    def clear(self) -> None:
        with self.lock:
            self.free.clear()
            self.held = 0


_POOL = _Pool()


def release(a: np.ndarray) -> None:
    """Hand the memory of ``a`` (an array of :func:`zeros` / :func:`empty`) back for reuse inside
    :func:`recycling`; a no-op for any other array or outside it.

    The caller promises that neither ``a`` nor any view of it is used afterwards (the next allocation of the
    size overwrites it).  Only an array that covers its whole mapping is taken.

    Example:
        >>> with recycling():
        ...     a = zeros((4, 1024, 1024))
        ...     address = a.ctypes.data
        ...     release(a)
        ...     del a
        ...     b = zeros((4, 1024, 1024))  # the same pages, zeroed again
        >>> b.ctypes.data == address, float(b.max())
        (True, 0.0)
    """
    base = a
    while isinstance(base, np.ndarray):
        base = base.base
    if isinstance(base, memoryview):  # np.frombuffer keeps a memoryview of the mapping
        base = base.obj
    if isinstance(base, mmap.mmap) and a.nbytes == len(base) and a.flags.c_contiguous:
        _POOL.put(base)


@contextmanager
def recycling(cap_bytes: int = 1 << 30) -> Iterator[None]:
    """Keep released buffers (up to ``cap_bytes``) for reuse until the outermost ``recycling`` exits, when
    the unused ones go back to the system (module docstring).

    Example:
        >>> with recycling():
        ...     release(zeros((4, 1024, 1024)))
        ...     _POOL.held
        16777216
        >>> _POOL.held
        0
    """
    with _POOL.lock:
        _POOL.depth += 1
        _POOL.cap = max(_POOL.cap, int(cap_bytes))
    try:
        yield
    finally:
        with _POOL.lock:
            _POOL.depth -= 1
            last = _POOL.depth == 0
            if last:
                _POOL.cap = 0
        if last:
            _POOL.clear()
