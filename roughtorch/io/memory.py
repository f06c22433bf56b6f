"""Large numpy arrays on anonymous mappings, recycled within a fit.

A fit decodes one image after another into same-sized buffers and then allocates maps of the same size.
Fresh memory costs its page faults on first touch; inside :func:`recycling`, a buffer handed back with
:func:`release` is kept and given to the next :func:`zeros` / :func:`empty` of the same size, so its pages
are touched once per fit instead of once per image.  Outside :func:`recycling`, :func:`release` does
nothing, and an array's memory is returned to the system when its last view is freed, as with numpy.

Arrays of at least :data:`MAPPED_MIN_BYTES` are anonymous mappings (``mmap``), so each one owns its pages
and can be recycled whole; smaller ones, and systems without anonymous mappings, use numpy.

Why not transparent huge pages (``MADV_HUGEPAGE``, one fault per 2 MiB): on the project's machines, with
the page cache full of the capture's files, the kernel compacts memory to find each huge page (THP
``defrag=madvise``).  Loading a 2064x2064 RGB capture (18 EXR images) spent 4.9 s in the kernel with huge
pages and 0.9 s without, and took 5.0 s against 2.9-4.3 s of wall time (same run, 2 cores).

Importable without torch.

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

import numpy as np

__all__ = ["MAPPED_MIN_BYTES", "zeros", "empty", "release", "recycling", "trim"]

MAPPED_MIN_BYTES = 8 << 20
"""Arrays at least this large (8 MiB) are anonymous mappings that :func:`release` can recycle."""


def zeros(shape, dtype=np.float32) -> np.ndarray:
    """A zeroed C-order array; a large one on its own mapping, recycled inside :func:`recycling`.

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
    ``(None, True)`` where numpy should allocate (small arrays, no anonymous mappings)."""
    dtype = np.dtype(dtype)
    shape = tuple(int(s) for s in (shape if isinstance(shape, (tuple, list)) else (shape,)))
    nbytes = int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
    if nbytes < MAPPED_MIN_BYTES or not hasattr(mmap, "MAP_ANONYMOUS"):
        return None, True
    buf = _POOL.take(nbytes)
    fresh = buf is None
    if fresh:
        try:
            buf = mmap.mmap(-1, nbytes, flags=mmap.MAP_PRIVATE | mmap.MAP_ANONYMOUS)
        except (OSError, ValueError):  # no such mapping here (limits, seccomp): plain numpy
            return None, True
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


def trim() -> None:
    """Return the buffers the pool holds to the system now (the pool keeps recycling what is released later).

    A fit calls it once its maps are allocated: what the maps did not take would only add to the peak.

    Example:
        >>> with recycling():
        ...     release(zeros((4, 1024, 1024)))
        ...     trim()
        ...     _POOL.held
        0
    """
    _POOL.clear()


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
