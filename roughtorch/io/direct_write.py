"""Write a large file once, sequentially, past the page cache (``O_DIRECT``) where the file system allows it.

An output map is written once and not read back by the writer.  Through the page cache every written
byte first lands in a page the kernel hands out for it; on the project's machines (virtual machines whose
free memory goes back to the host) such fresh pages cost more than the data copy itself: OpenEXR writing a
48 MB uncompressed map took about 0.2 s, nearly all of it in the kernel, and 1.9 GB written through the
page cache cost 3.5-5.8 s of kernel time against 0.04-0.07 s with ``O_DIRECT`` (0.5-0.9 s wall, the disk's
own speed).  :class:`DirectFile` collects the bytes in one page-aligned buffer and writes it in whole
blocks; the last, partial block is padded and the file cut to its size.  ``O_DIRECT`` is used only on local
disk file systems (:data:`DIRECT_FILE_SYSTEMS`, read from ``/proc/self/mounts``: on a network share it would
make every write a round trip to the server); elsewhere, and where it is refused (macOS, Windows), the file
is written through the page cache as any file.

The bytes on disk are the same either way; :func:`~roughtorch.io.atomic.atomic_file` still ``fsync``-s the
file (the metadata) before renaming it into place.

Importable without torch.

Example:
    >>> import tempfile
    >>> from pathlib import Path
    >>> p = Path(tempfile.mkdtemp()) / "f.bin"
    >>> with DirectFile(p) as f:
    ...     f.write(b"header")
    ...     f.write(np.arange(3, dtype=np.uint8))
    >>> p.read_bytes()
    b'header\\x00\\x01\\x02'
"""
from __future__ import annotations

import mmap
import os
from pathlib import Path

import numpy as np

from .atomic import pwrite_all

__all__ = ["DirectFile", "BUFFER_BYTES", "DIRECT_FILE_SYSTEMS", "file_system"]

BUFFER_BYTES = 4 << 20
"""Bytes collected before each write (4 MiB: a multiple of every block size ``O_DIRECT`` asks for)."""

DIRECT_FILE_SYSTEMS = frozenset({"ext4", "ext3", "xfs", "btrfs", "f2fs"})
"""Local disk file systems on which :class:`DirectFile` writes with ``O_DIRECT``."""


def file_system(path: str | os.PathLike) -> str | None:
    """The type of the file system holding ``path`` (``/proc/self/mounts``, the longest mount point that
    contains it), or None where that cannot be read (not Linux).

    Example:
        >>> file_system("/proc") if os.path.exists("/proc/self/mounts") else "proc"
        'proc'
    """
    try:
        with open("/proc/self/mounts", encoding="utf-8", errors="replace") as f:
            mounts = [line.split()[1:3] for line in f if len(line.split()) >= 3]
    except OSError:
        return None
    p = os.path.realpath(path)
    best, kind = "", None
    for point, fstype in mounts:
        point = point.replace("\\040", " ")  # /proc/mounts escapes spaces
        if (p == point or p.startswith(point.rstrip("/") + "/")) and len(point) > len(best):
            best, kind = point, fstype
    return kind

_BLOCK = 4096  # O_DIRECT alignment of offsets, lengths and the buffer (logical blocks are 512 or 4096 bytes)


class DirectFile:
    """A new file written front to back (creates or truncates ``path``); use it as a context manager.

    Args:
        path: the file; its folder must exist.
        direct: try ``O_DIRECT`` (default True: on a file system of :data:`DIRECT_FILE_SYSTEMS`); False
            writes through the page cache.

    Attributes:
        direct: whether the file is being written with ``O_DIRECT``.

    Example:
        >>> import tempfile
        >>> p = Path(tempfile.mkdtemp()) / "rows.bin"
        >>> with DirectFile(p) as f:
        ...     f.write(np.ones(5000, np.uint8))  # more than a block: one padded block, then cut to size
        >>> p.stat().st_size, p.read_bytes()[-1]
        (5000, 1)
    """

    def __init__(self, path: str | os.PathLike, *, direct: bool = True) -> None:
        self.path = Path(path)
        flag = getattr(os, "O_DIRECT", 0) if direct else 0
        if flag and file_system(self.path.parent) not in DIRECT_FILE_SYSTEMS:
            flag = 0
        self._fd = -1
        if flag:
            try:
                self._fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | flag, 0o666)
            except OSError:  # EINVAL: the file system has no direct I/O
                self._fd = -1
        self.direct = self._fd >= 0
        if not self.direct:
            self._fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o666)
        self._size = int(BUFFER_BYTES)
        self._buf = mmap.mmap(-1, self._size)  # page-aligned
        self._view = np.frombuffer(self._buf, np.uint8)
        self._fill = 0  # bytes in the buffer
        self._offset = 0  # file offset of the buffer's first byte

    def write(self, data) -> None:
        """Append ``data`` (bytes or any contiguous buffer, e.g. a numpy array)."""
        src = np.frombuffer(memoryview(data).cast("B"), np.uint8)
        while src.size:
            n = min(src.size, self._size - self._fill)
            self._view[self._fill:self._fill + n] = src[:n]
            self._fill += n
            src = src[n:]
            if self._fill == self._size:
                self._flush(self._size)

    def _flush(self, nbytes: int) -> None:
        view = memoryview(self._buf)[:nbytes]
        try:
            pwrite_all(self._fd, view, self._offset)
        except OSError:
            if not self.direct:
                raise
            self._reopen_buffered()  # direct I/O refused after all (EINVAL): the page cache, same bytes
            pwrite_all(self._fd, view, self._offset)
        self._offset += nbytes
        self._fill = 0

    def _reopen_buffered(self) -> None:
        os.close(self._fd)
        self._fd = os.open(self.path, os.O_WRONLY)
        self.direct = False

    def close(self, *, complete: bool = True) -> None:
        """Write what is left (under ``O_DIRECT`` a last block padded with zeros, then the file cut to its
        size) and close the file; ``complete=False`` (an error while writing) only closes it."""
        if self._fd < 0:
            return
        try:
            if complete:
                size = self._offset + self._fill
                if self._fill:
                    n = -(-self._fill // _BLOCK) * _BLOCK if self.direct else self._fill
                    self._view[self._fill:n] = 0
                    self._flush(n)
                os.ftruncate(self._fd, size)
        finally:
            os.close(self._fd)
            self._fd = -1
            self._view = None  # type: ignore[assignment]
            self._buf.close()

    def __enter__(self) -> DirectFile:
        return self

    def __exit__(self, kind, value, tb) -> None:
        self.close(complete=kind is None)
