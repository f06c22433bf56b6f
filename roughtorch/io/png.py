"""PNG: an exact decoder and writer (zlib + the five PNG row filters), numpy only.

Decode (``../shared/spec/capture-format.md``): 16-bit value / 65535, 8-bit value / 255 with *no* sRGB
transfer decode (a warning says so), 1/2/4-bit value / (2**bits - 1) (masks); every colour type, palette
images expanded to 8-bit RGB.  Greyscale channels are named ``Y`` (and ``A``), colour ones ``R, G, B``
(and ``A``).

Not Pillow: Pillow silently reduces 16-bit RGB and RGBA PNGs to 8 bits, which would break the linear 16-bit
contract.  Interlaced (Adam7) PNGs are refused with a clear error.  Chunk CRCs are verified, so truncated or
corrupted files are reported, not half-decoded.  The row filters are undone along anti-diagonals (pixel
(r, j) depends only on (r, j-1), (r-1, j) and (r-1, j-1)), so the Python loop runs H + W times, not H * W
times.  Every failure is a one-line :class:`~roughtorch.errors.ImageReadError` (:mod:`roughtorch.io.common`).
"""
from __future__ import annotations

import os
import struct
import zlib
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from ..errors import ShapeError
from .common import (
    MAX_PIXELS,
    Image,
    as_planes,
    atomic_write,
    check_file,
    image_error,
    integer_image,
    read_bytes,
)

__all__ = ["PNG_EXTENSIONS", "read_png", "write_png", "write_png16"]

PNG_EXTENSIONS = frozenset({".png"})

_PNG_SIG = b"\x89PNG\r\n\x1a\n"
_PNG_CHANNELS = {0: ("Y",), 2: ("R", "G", "B"), 3: ("R", "G", "B"), 4: ("Y", "A"), 6: ("R", "G", "B", "A")}
_PNG_DEPTHS = {0: (1, 2, 4, 8, 16), 2: (8, 16), 3: (1, 2, 4, 8), 4: (8, 16), 6: (8, 16)}
_PNG_SAMPLES = {0: 1, 2: 3, 3: 1, 4: 2, 6: 4}


def _unfilter(filtered: np.ndarray, ftypes: np.ndarray, bpp: int) -> np.ndarray:
    """Undo PNG row filters.  filtered: uint8 (H, stride) without filter bytes; returns uint8 (H, stride).

    Works on pixel units of ``bpp`` bytes (``bpp = 1`` below 8 bits).  Reconstruction of unit (r, j)
    needs a = (r, j-1), b = (r-1, j), c = (r-1, j-1) only, so all units on an anti-diagonal r + j = k are
    independent and are done in one vectorised step (PNG spec, section 9).
    """
    h, stride = filtered.shape
    units = stride // bpp
    f = filtered.reshape(h, units, bpp).astype(np.int16)
    if (ftypes == 0).all():
        return filtered
    if np.isin(ftypes, (0, 2)).all():  # only None/Up: rows depend on the row above only
        out = f.copy()
        for r in range(1, h):
            if ftypes[r] == 2:
                out[r] = (out[r] + out[r - 1]) & 255
        return out.astype(np.uint8).reshape(h, stride)
    # Skewed layout: diagonal k = r + j is the contiguous row S[k + 1], entry r + 1 (entry 0 and the
    # never-written cells are the zeros of PNG's virtual row above / column left of the image).
    kk = h + units
    rr, jj = np.meshgrid(np.arange(h), np.arange(units), indexing="ij")
    fs = np.zeros((kk, h + 1, bpp), dtype=np.int16)
    fs[rr + jj + 1, rr + 1] = f
    del f
    s = np.zeros_like(fs)
    ft_all = np.concatenate([[0], ftypes]).astype(np.int16)[:, None]
    for k in range(h + units - 1):
        r0 = max(0, k - units + 1)
        r1 = min(h - 1, k)
        lo, hi = r0 + 1, r1 + 2
        a = s[k, lo:hi]
        b = s[k, lo - 1:hi - 1]
        c = s[k - 1, lo - 1:hi - 1] if k > 0 else np.zeros_like(a)
        ft = ft_all[lo:hi]
        p = a + b - c
        pa = np.abs(p - a)
        pb = np.abs(p - b)
        pc = np.abs(p - c)
        paeth = np.where((pa <= pb) & (pa <= pc), a, np.where(pb <= pc, b, c))
        pred = np.where(ft == 1, a, np.where(ft == 2, b, np.where(ft == 3, (a + b) >> 1,
                                                                  np.where(ft == 4, paeth, 0))))
        s[k + 1, lo:hi] = (fs[k + 1, lo:hi] + pred) & 255
    return s[rr + jj + 1, rr + 1].astype(np.uint8).reshape(h, stride)


def _parse_png(data: bytes, path: Path, field: str | None):
    if len(data) < 8 or data[:8] != _PNG_SIG:
        raise image_error(path, "not a PNG file (missing PNG signature)", field)
    pos = 8
    ihdr = None
    palette = None
    idat: list[bytes] = []
    seen_iend = False
    while pos < len(data):
        if pos + 8 > len(data):
            raise image_error(path, "truncated PNG: chunk header cut off", field)
        (length,) = struct.unpack(">I", data[pos:pos + 4])
        ctype = data[pos + 4:pos + 8]
        end = pos + 12 + length
        if length > 0x7FFFFFFF or end > len(data):
            raise image_error(path, f"truncated PNG: chunk {ctype!r} runs past the end of the file", field)
        body = data[pos + 8:pos + 8 + length]
        (crc,) = struct.unpack(">I", data[pos + 8 + length:end])
        if zlib.crc32(ctype + body) & 0xFFFFFFFF != crc:
            raise image_error(path, f"corrupt PNG: CRC mismatch in chunk {ctype!r}", field)
        pos = end
        if ctype == b"IHDR":
            if ihdr is not None or length != 13:
                raise image_error(path, "corrupt PNG: bad IHDR chunk", field)
            ihdr = struct.unpack(">IIBBBBB", body)
        elif ihdr is None:
            raise image_error(path, "corrupt PNG: first chunk is not IHDR", field)
        elif ctype == b"PLTE":
            if length % 3 or length == 0:
                raise image_error(path, "corrupt PNG: PLTE length is not a multiple of 3", field)
            palette = np.frombuffer(body, dtype=np.uint8).reshape(-1, 3)
        elif ctype == b"IDAT":
            idat.append(body)
        elif ctype == b"IEND":
            seen_iend = True
            break
        elif not (ctype[0:1].isalpha() and ctype[0] & 0x20):  # critical chunk we do not know
            raise image_error(path, f"unsupported PNG: unknown critical chunk {ctype!r}", field)
    if ihdr is None:
        raise image_error(path, "truncated PNG: no IHDR chunk", field)
    if not seen_iend:
        raise image_error(path, "truncated PNG: no IEND chunk (file cut short?)", field)
    if not idat:
        raise image_error(path, "corrupt PNG: no IDAT (pixel data) chunk", field)
    return ihdr, palette, b"".join(idat)


def _decode_png(data: bytes, path: Path, field: str | None):
    """-> (planes (C, H, W) uint8/uint16, names, bits, warnings)."""
    (w, h, bits, ctype, comp, filt, interlace), palette, z = _parse_png(data, path, field)
    if ctype not in _PNG_CHANNELS or bits not in _PNG_DEPTHS[ctype]:
        raise image_error(path, f"corrupt PNG: invalid colour type {ctype} with bit depth {bits}", field)
    if comp != 0 or filt != 0:
        raise image_error(path, f"corrupt PNG: unknown compression {comp} or filter method {filt}", field)
    if interlace == 1:
        raise image_error(path, "unsupported PNG: interlaced (Adam7) files are not read; save it non-interlaced", field)
    if interlace != 0:
        raise image_error(path, f"corrupt PNG: unknown interlace method {interlace}", field)
    if w == 0 or h == 0 or w * h > MAX_PIXELS:
        raise image_error(path, f"unsupported PNG: size {w}x{h} is empty or larger than {MAX_PIXELS} pixels", field)
    samples = _PNG_SAMPLES[ctype]
    stride = (w * samples * bits + 7) // 8
    bpp = max(1, samples * bits // 8)
    expected = h * (stride + 1)
    try:
        dec = zlib.decompressobj()
        raw = dec.decompress(z, expected + 1)
    except zlib.error as e:
        raise image_error(path, f"corrupt PNG: pixel data does not decompress ({e})", field) from None
    if len(raw) < expected:
        raise image_error(path, f"truncated PNG: {len(raw)} of {expected} bytes of pixel data", field)
    if len(raw) > expected or dec.unconsumed_tail:
        raise image_error(path, "corrupt PNG: more pixel data than the header's size allows", field)
    if not dec.eof:
        raise image_error(path, "truncated PNG: compressed pixel stream does not end", field)
    rows = np.frombuffer(raw, dtype=np.uint8).reshape(h, stride + 1)
    ftypes = rows[:, 0].astype(np.int16)
    if (ftypes > 4).any():
        raise image_error(path, f"corrupt PNG: unknown row filter type {int(ftypes.max())}", field)
    recon = _unfilter(np.ascontiguousarray(rows[:, 1:]), ftypes, bpp)
    if bits == 16:
        planes = recon.view(">u2").reshape(h, w, samples).astype(np.uint16)
    elif bits == 8:
        planes = recon.reshape(h, w, samples)
    else:
        per = 8 // bits
        shifts = (np.arange(per - 1, -1, -1) * bits).astype(np.uint8)
        vals = (recon[:, :, None] >> shifts) & ((1 << bits) - 1)
        planes = vals.reshape(h, stride * per)[:, :w].reshape(h, w, 1)
    planes = np.ascontiguousarray(np.moveaxis(planes, -1, 0))
    warnings: list[str] = []
    if ctype == 3:
        if palette is None:
            raise image_error(path, "corrupt PNG: palette image without PLTE chunk", field)
        idx = planes[0]
        if int(idx.max()) >= len(palette):
            raise image_error(path, "corrupt PNG: palette index beyond the PLTE entries", field)
        planes = np.moveaxis(palette[idx], -1, 0)
        bits = 8
        warnings.append(f"{path.name}: palette PNG expanded to 8-bit RGB")
    return planes, _PNG_CHANNELS[ctype], bits, warnings


def read_png(path: str | os.PathLike, *, channels: Sequence[str] | None = None,
             field: str | None = None) -> Image:
    """Read a PNG exactly (bit depths 1-16, every colour type, non-interlaced); value / (2**bits - 1).

    Examples:
        >>> import tempfile
        >>> p = Path(tempfile.mkdtemp()) / "g.png"
        >>> write_png(p, np.array([[0, 32768, 65535]], dtype=np.uint16))
        >>> im = read_png(p)
        >>> im.channels, im.bit_depth, [round(float(v), 5) for v in im.data.ravel()], im.saturation.tolist()
        (('Y',), 16, [0.0, 0.50001, 1.0], [[False, False, True]])
    """
    p = Path(path)
    check_file(p, field)
    planes, names, bits, warns = _decode_png(read_bytes(p, field), p, field)
    return integer_image(p, planes, names, bits, channels, field, warns)


def _png_bytes(planes: np.ndarray, bits: int, level: int = 6) -> bytes:
    c, h, w = planes.shape
    ctype = {1: 0, 2: 4, 3: 2, 4: 6}[c]
    px = np.moveaxis(planes, 0, -1)
    px = px.astype(">u2") if bits == 16 else px.astype(np.uint8)
    rows = px.reshape(h, -1).view(np.uint8).reshape(h, -1)
    raw = np.concatenate([np.zeros((h, 1), np.uint8), rows], axis=1).tobytes()

    def chunk(t: bytes, d: bytes) -> bytes:
        return struct.pack(">I", len(d)) + t + d + struct.pack(">I", zlib.crc32(t + d) & 0xFFFFFFFF)

    return (_PNG_SIG + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, bits, ctype, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(raw, level)) + chunk(b"IEND", b""))


def write_png(path: str | os.PathLike, data: np.ndarray, *, bit_depth: int = 16, level: int = 6) -> None:
    """Write uint16 (``bit_depth=16``) or uint8 (``bit_depth=8``) ``(H, W)`` or ``(C, H, W)`` data as PNG.

    C = 1 grey, 2 grey+alpha, 3 RGB, 4 RGBA; exact (lossless zlib, filter None).  Note the layout is
    channel-first, like :class:`Image`.  ``level`` is zlib's compression level (0-9; the files are
    lossless at every level: 1 is about 4x faster than 6 on a fit's previews, for files within a few
    percent of the size).

    Examples:
        >>> import tempfile
        >>> p = Path(tempfile.mkdtemp()) / "rgb.png"
        >>> write_png(p, np.full((3, 2, 2), 255, np.uint8), bit_depth=8)
        >>> p.read_bytes()[:8] == _PNG_SIG, read_png(p).shape, read_png(p).dtype_on_disk
        (True, (3, 2, 2), 'uint8')
    """
    if bit_depth not in (8, 16):
        raise ShapeError(f"write_png: bit_depth must be 8 or 16, got {bit_depth}")
    if not isinstance(level, int) or isinstance(level, bool) or not 0 <= level <= 9:
        raise ShapeError(f"write_png: level must be an integer from 0 to 9, got {level!r}")
    planes = as_planes(data, "write_png data", np.uint16 if bit_depth == 16 else np.uint8)
    atomic_write(path, _png_bytes(planes, bit_depth, level))


def write_png16(path: str | os.PathLike, data: np.ndarray) -> None:
    """Write uint16 ``(H, W)`` or ``(C, H, W)`` data as an exact 16-bit PNG (see :func:`write_png`).

    Examples:
        >>> import tempfile
        >>> p = Path(tempfile.mkdtemp()) / "y.png"
        >>> write_png16(p, np.array([[1, 2], [3, 65535]], dtype=np.uint16))
        >>> (read_png(p).data[0] * 65535).round().astype(int).tolist()
        [[1, 2], [3, 65535]]
    """
    write_png(path, data, bit_depth=16)

