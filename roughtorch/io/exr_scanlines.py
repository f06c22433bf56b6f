"""Uncompressed scanline OpenEXR files laid out in place: rows written where they belong, as they are made.

An OpenEXR file without compression (``NO_COMPRESSION``, one scanline per block) is a header, a table of
line offsets and then, for each row ``y``, the block ``int32 y, int32 size`` followed by the row of each
channel in the order of the channel list (sorted by name), little-endian.  Every byte of a row's block
is known from the row alone, so a file of the final size can be created first and each band of rows
written into its place when it is ready (one contiguous write per band), and the pixels read back as a
strided view of the file without decoding.  :class:`~roughtorch.io.spill.SpilledMaps` keeps a large fit's
float32 maps this way: each map's spill file is already the ``roughtorch fit`` output, so the encoder links
it into the output folder instead of writing it a second time.

The header is the one OpenEXR's own writer produces for ``compression="none"`` (the same attributes in the
same order), so a file written here is byte for byte the file :func:`~roughtorch.io.exr.write_exr` writes
(``tests/io/test_exr_scanlines.py``).

Importable without torch.

Example:
    >>> import tempfile
    >>> from pathlib import Path
    >>> from roughtorch.io.exr import read_exr
    >>> p = Path(tempfile.mkdtemp()) / "n.exr"
    >>> layout = ScanlineLayout(height=2, width=3, channels=("R", "G", "B"))
    >>> layout.create(p)
    >>> data = np.arange(18, dtype=np.float32).reshape(3, 2, 3)  # (C, H, W)
    >>> layout.write_rows(p, 1, data[:, 1:])  # row 1 first, then row 0
    >>> layout.write_rows(p, 0, data[:, :1])
    >>> im = read_exr(p)
    >>> im.channels, bool((im.data == data).all()), bool((layout.view(p) == data).all())
    (('R', 'G', 'B'), True, True)
"""
from __future__ import annotations

import os
import struct
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from ..errors import ShapeError
from .atomic import pwrite_all
from .direct_write import DirectFile

__all__ = ["ScanlineLayout", "WRITE_BYTES"]

WRITE_BYTES = 4 << 20
"""Rows are assembled and written this many bytes (4 MiB) at a time: one buffer, reused, in cache."""

_MAGIC = b"\x76\x2f\x31\x01"
_LONG_NAMES = 0x400  # version flag: attribute or channel names longer than 31 bytes
_FLOAT = 2  # OpenEXR PixelType FLOAT (32-bit IEEE)


def _attribute(name: str, kind: str, value: bytes) -> bytes:
    return name.encode() + b"\0" + kind.encode() + b"\0" + struct.pack("<i", len(value)) + value


class ScanlineLayout:
    """The byte layout of an uncompressed, single-part scanline OpenEXR file of float32 channels.

    Args:
        height, width: the image size in pixels (data and display window ``(0, 0)-(W-1, H-1)``).
        channels: one unique name per channel, in the order of the caller's ``(C, H, W)`` arrays; the file
            stores them sorted by name (OpenEXR's channel list), which :meth:`view` and :meth:`write_rows`
            undo.

    Attributes:
        file_order: the caller's channel index of each stored channel, in file order.
        line_bytes: bytes of one row's block (8 + 4 C W); data_offset: where row 0's block starts;
        file_size: bytes of the whole file.

    Example:
        >>> layout = ScanlineLayout(height=4, width=6, channels=("R", "G", "B"))
        >>> layout.file_order, layout.line_bytes, layout.file_size - layout.data_offset  # stored B, G, R
        ((2, 1, 0), 80, 320)
    """

    def __init__(self, height: int, width: int, channels: Sequence[str]) -> None:
        self.height, self.width = int(height), int(width)
        self.channels = tuple(channels)
        if self.height < 1 or self.width < 1:
            raise ShapeError(f"OpenEXR scanline layout: expected a non-empty image, got {self.height}x{self.width}")
        if len(set(self.channels)) != len(self.channels) or not all(isinstance(c, str) and c for c in self.channels):
            raise ShapeError(f"OpenEXR scanline layout: channel names must be unique non-empty strings, got {channels}")
        self.file_order = tuple(sorted(range(len(self.channels)), key=lambda i: self.channels[i].encode()))
        C = len(self.channels)
        self.line_bytes = 8 + 4 * C * self.width
        head = self._header()
        self.data_offset = len(head) + 8 * self.height
        self.file_size = self.data_offset + self.height * self.line_bytes
        offsets = self.data_offset + self.line_bytes * np.arange(self.height, dtype="<u8")
        self._head = head + offsets.tobytes()

    def _header(self) -> bytes:
        names = [self.channels[i] for i in self.file_order]
        chlist = b"".join(n.encode() + b"\0" + struct.pack("<iB3xii", _FLOAT, 0, 1, 1) for n in names) + b"\0"
        box = struct.pack("<iiii", 0, 0, self.width - 1, self.height - 1)
        attrs = [  # OpenEXR writes its header's attributes sorted by name
            _attribute("channels", "chlist", chlist),
            _attribute("compression", "compression", b"\0"),
            _attribute("dataWindow", "box2i", box),
            _attribute("displayWindow", "box2i", box),
            _attribute("lineOrder", "lineOrder", b"\0"),
            _attribute("pixelAspectRatio", "float", struct.pack("<f", 1.0)),
            _attribute("screenWindowCenter", "v2f", struct.pack("<ff", 0.0, 0.0)),
            _attribute("screenWindowWidth", "float", struct.pack("<f", 1.0)),
            _attribute("type", "string", b"scanlineimage"),
        ]
        flags = _LONG_NAMES if any(len(n.encode()) > 31 for n in names) else 0
        return _MAGIC + struct.pack("<i", 2 | flags) + b"".join(attrs) + b"\0"

    def create(self, path: str | os.PathLike) -> None:
        """Write the header and line offsets and size the file (its rows' blocks are zero until written)."""
        with open(path, "wb") as f:
            f.write(self._head)
            f.truncate(self.file_size)

    def lines(self, y0: int, data: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """The blocks of rows ``y0 : y0 + h`` as ``(h, line_bytes)`` uint8, from float32 ``(C, h, W)`` data
        (into ``out`` when given: a reused buffer of at least ``h`` rows)."""
        data = np.asarray(data)
        C, h = len(self.channels), data.shape[1] if data.ndim == 3 else -1
        if data.ndim != 3 or data.shape[0] != C or data.shape[2] != self.width or not 0 <= y0 <= y0 + h <= self.height:
            raise ShapeError(f"OpenEXR scanline rows at {y0}: expected ({C}, h, {self.width}) within {self.height} "
                             f"rows, got {data.shape}")
        out = np.empty((h, self.line_bytes), np.uint8) if out is None else out[:h]
        head = out[:, :8].view("<i4")
        head[:, 0] = np.arange(y0, y0 + h, dtype=np.int32)
        head[:, 1] = self.line_bytes - 8
        px = out[:, 8:].view("<f4").reshape(h, C, self.width)
        for j, i in enumerate(self.file_order):
            px[:, j] = data[i]
        return out

    def write_rows(self, path: str | os.PathLike, y0: int, data: np.ndarray) -> None:
        """Write float32 ``(C, h, W)`` rows ``y0 : y0 + h`` into a file made by :meth:`create`: the blocks
        are assembled :data:`WRITE_BYTES` at a time in one reused buffer, each written where it belongs."""
        data = np.asarray(data)
        if data.ndim != 3 or data.shape[1] == 0:
            self.lines(y0, data)  # the shape check (nothing to write for no rows)
            return
        fd = os.open(path, os.O_WRONLY)
        try:
            for y, block in self._blocks(y0, data):
                pwrite_all(fd, block, self.data_offset + y * self.line_bytes)
        finally:
            os.close(fd)

    def _blocks(self, y0: int, data: np.ndarray):
        """``(y, blocks)`` for rows ``y0 : y0 + h`` of ``(C, h, W)`` data, :data:`WRITE_BYTES` at a time, each
        ``blocks`` in the same reused buffer (valid until the next one)."""
        h = data.shape[1]
        step = max(1, WRITE_BYTES // self.line_bytes)
        buf = np.empty((min(step, h), self.line_bytes), np.uint8)
        for a in range(0, h, step):
            yield y0 + a, self.lines(y0 + a, data[:, a:a + step], out=buf)

    def write_file(self, path: str | os.PathLike, data: np.ndarray) -> None:
        """Write the whole file of float32 ``(C, H, W)`` ``data`` front to back, past the page cache where the
        file system allows it (:class:`~roughtorch.io.direct_write.DirectFile`): the same bytes as
        :meth:`create` followed by :meth:`write_rows` of every row."""
        data = np.asarray(data)
        if data.shape != (len(self.channels), self.height, self.width):
            raise ShapeError(f"OpenEXR scanline file: expected {(len(self.channels), self.height, self.width)}, "
                             f"got {data.shape}")
        with DirectFile(path) as f:
            f.write(self._head)
            for _, block in self._blocks(0, data):
                f.write(block)

    def view(self, path: str | os.PathLike) -> np.ndarray:
        """The file's pixels as a read-only ``(C, H, W)`` float32 view of its memory map, in the caller's
        channel order (no copy; strided).  Only orders that one stride can express (the stored order or
        its reverse, which covers R, G, B) are viewed; :meth:`viewable` says whether this layout's is."""
        if not self.viewable:
            raise ShapeError(f"OpenEXR scanline view: channel order {self.channels} is not a strided view of the "
                             "file's sorted order")
        m = np.memmap(Path(path), dtype=np.uint8, mode="r", shape=(self.file_size,))
        rows = m[self.data_offset:].reshape(self.height, self.line_bytes)[:, 8:]
        px = rows.view("<f4").reshape(self.height, len(self.channels), self.width).transpose(1, 0, 2)
        return px if self.file_order == tuple(range(len(self.channels))) else px[::-1]

    @property
    def viewable(self) -> bool:
        """Whether :meth:`view` can express the caller's channel order as one strided view."""
        n = len(self.channels)
        return self.file_order in (tuple(range(n)), tuple(range(n - 1, -1, -1)))
