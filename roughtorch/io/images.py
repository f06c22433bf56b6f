"""Linear image decode for captures: :func:`read_image` (EXR, PNG, TIFF, camera RAW) and test writers.

Every reader returns an :class:`Image` whose ``data`` is float32 ``(C, H, W)``, linear in radiance after the
decode that ``../shared/spec/capture-format.md`` documents:

==============  =======================================================================================
format          decode
==============  =======================================================================================
OpenEXR         values as stored (half, float or uint), see :mod:`roughtorch.io.exr`
16-bit PNG/TIFF value / 65535
8-bit PNG/TIFF  value / 255, *no* sRGB transfer decode (a warning says so: 8-bit files are usually
                sRGB-encoded and are then not linear; capture them in 16 bits or EXR)
1/2/4-bit PNG   value / (2**bits - 1) (masks)
float TIFF      values as stored
camera RAW      (mosaic - black) / (white - black), bilinear demosaic, no white balance,
                see :mod:`roughtorch.io.raw`
==============  =======================================================================================

PNG is decoded by a small exact decoder in this module (zlib + the five PNG row filters, every colour
type, bit depths 1-16, non-interlaced), not by Pillow: Pillow silently reduces 16-bit RGB and RGBA PNGs to
8 bits, which would break the linear 16-bit contract.  Interlaced (Adam7) PNGs are refused with a clear
error.  Chunk CRCs are verified, so truncated or corrupted files are reported, not half-decoded.  The
row filters are undone along anti-diagonals (pixel (r, j) depends only on (r, j-1), (r-1, j) and
(r-1, j-1)), so the Python loop runs H + W times, not H * W times.  TIFF goes through ``tifffile``.

Default channel selection: ``("R", "G", "B")`` when present, else ``("Y",)``; alpha is dropped unless
asked for with ``channels=``.  Greyscale PNG/TIFF channels are named ``Y`` (and ``A``); colour ones
``R, G, B`` (and ``A``).

Every failure (missing, unreadable, empty, truncated or corrupt file, unsupported kind, absent channel)
raises :class:`roughtorch.errors.ImageReadError` with a one-line message naming the file and the
expectation; no library exception escapes.
"""
from __future__ import annotations

import logging
import os
import struct
import zlib
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import ImageReadError, ShapeError
from .atomic import atomic_write

__all__ = [
    "Image",
    "read_image",
    "read_png",
    "read_tiff",
    "write_png",
    "write_png16",
    "write_tiff16",
    "EXR_EXTENSIONS",
    "PNG_EXTENSIONS",
    "TIFF_EXTENSIONS",
    "RAW_EXTENSIONS",
]

EXR_EXTENSIONS = frozenset({".exr"})
PNG_EXTENSIONS = frozenset({".png"})
TIFF_EXTENSIONS = frozenset({".tif", ".tiff"})
#: Camera RAW extensions handed to rawpy (DNG included; a DNG is a TIFF but holds a CFA mosaic).
RAW_EXTENSIONS = frozenset({
    ".dng", ".kdc", ".dcr", ".cr2", ".cr3", ".crw", ".nef", ".nrw", ".arw", ".srf", ".sr2", ".raf",
    ".orf", ".rw2", ".pef", ".ptx", ".srw", ".3fr", ".fff", ".iiq", ".erf", ".mef", ".mos", ".mrw",
    ".x3f", ".raw", ".rwl", ".k25", ".dc2",
})

#: Refuse images with more pixels than this (decompression bombs, corrupt headers).
MAX_PIXELS = 1 << 30


@dataclass
class Image:
    """A decoded image, linear after the documented decode.

    Attributes:
        data: float32 ``(C, H, W)``, linear values.  NaN/Inf (possible in EXR only) are kept as stored;
            ``finite`` marks them so callers mask them with a reason.
        channels: channel names, ``len(channels) == C``, e.g. ``("R", "G", "B")`` or ``("Y",)``.
        path: the file read.
        bit_depth: bits per sample on disk (16 for half EXR, 32 for float/uint EXR, RAW: bits of the
            white level).
        dtype_on_disk: ``"uint8"``, ``"uint16"``, ``"float16"``, ``"float32"``, ``"uint32"``, or
            ``"raw"`` (camera mosaic).
        saturation: bool ``(H, W)``, True where any returned channel is at/above the file's maximum
            code (255, 65535, the RAW white level); None for float data, which has no maximum.
        warnings: human-readable notes about the decode (8-bit sRGB caveat, cropped data window, ...).
        valid: bool ``(H, W)``, False for pixels that hold no data (EXR display-window pixels outside
            the data window, filled with 0).
        finite: bool ``(H, W)``, False where any returned channel is NaN or +-Inf.
    """

    data: np.ndarray
    channels: tuple[str, ...]
    path: str
    bit_depth: int
    dtype_on_disk: str
    saturation: np.ndarray | None
    warnings: list[str] = field(default_factory=list)
    valid: np.ndarray | None = None
    finite: np.ndarray | None = None

    def __post_init__(self) -> None:
        h, w = self.data.shape[1:]
        if self.valid is None:
            self.valid = np.ones((h, w), dtype=bool)
        if self.finite is None:
            self.finite = np.isfinite(self.data).all(axis=0)

    @property
    def shape(self) -> tuple[int, int, int]:
        """``(C, H, W)``."""
        return tuple(self.data.shape)  # type: ignore[return-value]

    @property
    def height(self) -> int:
        return int(self.data.shape[1])

    @property
    def width(self) -> int:
        return int(self.data.shape[2])


# --------------------------------------------------------------------------------------------- helpers
def _one_line(text: object) -> str:
    return " ".join(str(text).split())


def _fail(path: str | os.PathLike, message: str, field: str | None = None) -> ImageReadError:
    return ImageReadError(_one_line(message), file=str(path), field=field)


def _check_file(path: Path, field: str | None) -> None:
    if not path.exists():
        raise _fail(path, "image file not found", field)
    if not path.is_file():
        raise _fail(path, "expected an image file, found a directory or special file", field)
    try:
        size = path.stat().st_size
    except OSError as e:
        raise _fail(path, f"cannot stat image file ({e.strerror})", field) from None
    if size == 0:
        raise _fail(path, "image file is empty (0 bytes)", field)
    if not os.access(path, os.R_OK):
        raise _fail(path, "image file is not readable (permission denied)", field)


def _read_bytes(path: Path, field: str | None) -> bytes:
    try:
        with open(path, "rb") as fh:
            return fh.read()
    except OSError as e:
        raise _fail(path, f"cannot read image file ({e.strerror or e})", field) from None


def select_channels(
    names: Sequence[str], requested: Sequence[str] | None, path: str | os.PathLike, field: str | None = None
) -> tuple[str, ...]:
    """Channels to return: ``requested`` verbatim (each must exist), else R,G,B when present, else X,Y,Z
    (the vector maps roughtorch writes: normals, reflection, tangents), else Y.

    Files with none of these and no ``requested`` are refused (the caller must name channels).
    """
    names = list(names)
    if requested is not None:
        if isinstance(requested, str):
            requested = (requested,)
        req = tuple(requested)
        if not req:
            raise _fail(path, "channels=() is empty: name at least one channel", field)
        missing = [c for c in req if c not in names]
        if missing:
            raise _fail(path, f"channel(s) {', '.join(missing)} not in the file; it has {', '.join(names) or 'none'}",
                        field)
        return req
    if all(c in names for c in ("R", "G", "B")):
        return ("R", "G", "B")
    if all(c in names for c in ("X", "Y", "Z")):
        return ("X", "Y", "Z")
    if "Y" in names:
        return ("Y",)
    raise _fail(path, f"expected channels R,G,B or Y, the file has {', '.join(names) or 'none'}; "
                      "pass channels= to pick named channels", field)


# ------------------------------------------------------------------------------------------- dispatch
def read_image(
    path: str | os.PathLike, *, channels: Sequence[str] | None = None, field: str | None = None
) -> Image:
    """Read an EXR, PNG, TIFF or camera RAW file as a linear float32 ``(C, H, W)`` :class:`Image`.

    Args:
        path: the file; its extension picks the decoder (``.exr``; ``.png``; ``.tif``/``.tiff``; camera RAW
            extensions in :data:`RAW_EXTENSIONS`, DNG included), and the file's signature must match.
        channels: channel names to return, in this order; default R,G,B if present else Y (alpha dropped).
        field: optional JSON path of the manifest entry naming this file, put into error messages.

    Raises:
        ImageReadError: missing/empty/unreadable/truncated/corrupt file, unsupported format, bad channels.
    """
    p = Path(path)
    _check_file(p, field)
    ext = p.suffix.lower()
    try:
        if ext in EXR_EXTENSIONS:
            from .exr import read_exr

            return read_exr(p, channels=channels, field=field)
        if ext in PNG_EXTENSIONS:
            return read_png(p, channels=channels, field=field)
        if ext in TIFF_EXTENSIONS:
            return read_tiff(p, channels=channels, field=field)
        if ext in RAW_EXTENSIONS:
            from .raw import read_raw_image

            return read_raw_image(p, channels=channels, field=field)
    except ImageReadError:
        raise
    except MemoryError:
        raise _fail(p, "not enough memory to decode the image (corrupt size fields?)", field) from None
    except Exception as e:  # a decoder bug or library exception must still name the file
        raise _fail(p, f"cannot decode image ({type(e).__name__}: {e})", field) from None
    raise _fail(p, f"unsupported image extension {ext or '(none)'!r}: expected .exr, .png, .tif/.tiff "
                   "or a camera RAW file (.dng, .cr2, .nef, ...)", field)


def _finish_integer(path: Path, planes: np.ndarray, names: tuple[str, ...], bits: int, requested,
                    field: str | None, extra_warnings: Sequence[str] = ()) -> Image:
    """planes: integer (C, H, W) -> Image with value / (2**bits - 1) and the saturation mask."""
    sel = select_channels(names, requested, path, field)
    idx = [names.index(c) for c in sel]
    raw = planes[idx]
    top = (1 << bits) - 1
    data = (raw.astype(np.float64) / top).astype(np.float32)
    sat = (raw >= top).any(axis=0)
    warnings = list(extra_warnings)
    if bits == 8:
        warnings.append(f"{path.name}: 8-bit image decoded as linear value/255 without sRGB decode; "
                        "8-bit files are usually sRGB-encoded and then not linear in radiance")
    dtype = {8: "uint8", 16: "uint16"}.get(bits, f"uint{bits}")
    return Image(data=data, channels=sel, path=str(path), bit_depth=bits, dtype_on_disk=dtype,
                 saturation=sat, warnings=warnings)


# ------------------------------------------------------------------------------------------------- PNG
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
        raise _fail(path, "not a PNG file (missing PNG signature)", field)
    pos = 8
    ihdr = None
    palette = None
    idat: list[bytes] = []
    seen_iend = False
    while pos < len(data):
        if pos + 8 > len(data):
            raise _fail(path, "truncated PNG: chunk header cut off", field)
        (length,) = struct.unpack(">I", data[pos:pos + 4])
        ctype = data[pos + 4:pos + 8]
        end = pos + 12 + length
        if length > 0x7FFFFFFF or end > len(data):
            raise _fail(path, f"truncated PNG: chunk {ctype!r} runs past the end of the file", field)
        body = data[pos + 8:pos + 8 + length]
        (crc,) = struct.unpack(">I", data[pos + 8 + length:end])
        if zlib.crc32(ctype + body) & 0xFFFFFFFF != crc:
            raise _fail(path, f"corrupt PNG: CRC mismatch in chunk {ctype!r}", field)
        pos = end
        if ctype == b"IHDR":
            if ihdr is not None or length != 13:
                raise _fail(path, "corrupt PNG: bad IHDR chunk", field)
            ihdr = struct.unpack(">IIBBBBB", body)
        elif ihdr is None:
            raise _fail(path, "corrupt PNG: first chunk is not IHDR", field)
        elif ctype == b"PLTE":
            if length % 3 or length == 0:
                raise _fail(path, "corrupt PNG: PLTE length is not a multiple of 3", field)
            palette = np.frombuffer(body, dtype=np.uint8).reshape(-1, 3)
        elif ctype == b"IDAT":
            idat.append(body)
        elif ctype == b"IEND":
            seen_iend = True
            break
        elif not (ctype[0:1].isalpha() and ctype[0] & 0x20):  # critical chunk we do not know
            raise _fail(path, f"unsupported PNG: unknown critical chunk {ctype!r}", field)
    if ihdr is None:
        raise _fail(path, "truncated PNG: no IHDR chunk", field)
    if not seen_iend:
        raise _fail(path, "truncated PNG: no IEND chunk (file cut short?)", field)
    if not idat:
        raise _fail(path, "corrupt PNG: no IDAT (pixel data) chunk", field)
    return ihdr, palette, b"".join(idat)


def _decode_png(data: bytes, path: Path, field: str | None):
    """-> (planes (C, H, W) uint8/uint16, names, bits, warnings)."""
    (w, h, bits, ctype, comp, filt, interlace), palette, z = _parse_png(data, path, field)
    if ctype not in _PNG_CHANNELS or bits not in _PNG_DEPTHS[ctype]:
        raise _fail(path, f"corrupt PNG: invalid colour type {ctype} with bit depth {bits}", field)
    if comp != 0 or filt != 0:
        raise _fail(path, f"corrupt PNG: unknown compression {comp} or filter method {filt}", field)
    if interlace == 1:
        raise _fail(path, "unsupported PNG: interlaced (Adam7) files are not read; save it non-interlaced", field)
    if interlace != 0:
        raise _fail(path, f"corrupt PNG: unknown interlace method {interlace}", field)
    if w == 0 or h == 0 or w * h > MAX_PIXELS:
        raise _fail(path, f"unsupported PNG: size {w}x{h} is empty or larger than {MAX_PIXELS} pixels", field)
    samples = _PNG_SAMPLES[ctype]
    stride = (w * samples * bits + 7) // 8
    bpp = max(1, samples * bits // 8)
    expected = h * (stride + 1)
    try:
        dec = zlib.decompressobj()
        raw = dec.decompress(z, expected + 1)
    except zlib.error as e:
        raise _fail(path, f"corrupt PNG: pixel data does not decompress ({e})", field) from None
    if len(raw) < expected:
        raise _fail(path, f"truncated PNG: {len(raw)} of {expected} bytes of pixel data", field)
    if len(raw) > expected or dec.unconsumed_tail:
        raise _fail(path, "corrupt PNG: more pixel data than the header's size allows", field)
    if not dec.eof:
        raise _fail(path, "truncated PNG: compressed pixel stream does not end", field)
    rows = np.frombuffer(raw, dtype=np.uint8).reshape(h, stride + 1)
    ftypes = rows[:, 0].astype(np.int16)
    if (ftypes > 4).any():
        raise _fail(path, f"corrupt PNG: unknown row filter type {int(ftypes.max())}", field)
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
            raise _fail(path, "corrupt PNG: palette image without PLTE chunk", field)
        idx = planes[0]
        if int(idx.max()) >= len(palette):
            raise _fail(path, "corrupt PNG: palette index beyond the PLTE entries", field)
        planes = np.moveaxis(palette[idx], -1, 0)
        bits = 8
        warnings.append(f"{path.name}: palette PNG expanded to 8-bit RGB")
    return planes, _PNG_CHANNELS[ctype], bits, warnings


def read_png(path: str | os.PathLike, *, channels: Sequence[str] | None = None,
             field: str | None = None) -> Image:
    """Read a PNG exactly (bit depths 1-16, every colour type, non-interlaced); value / (2**bits - 1)."""
    p = Path(path)
    _check_file(p, field)
    planes, names, bits, warns = _decode_png(_read_bytes(p, field), p, field)
    return _finish_integer(p, planes, names, bits, channels, field, warns)


def _png_bytes(planes: np.ndarray, bits: int) -> bytes:
    c, h, w = planes.shape
    ctype = {1: 0, 2: 4, 3: 2, 4: 6}[c]
    px = np.moveaxis(planes, 0, -1)
    px = px.astype(">u2") if bits == 16 else px.astype(np.uint8)
    rows = px.reshape(h, -1).view(np.uint8).reshape(h, -1)
    raw = np.concatenate([np.zeros((h, 1), np.uint8), rows], axis=1).tobytes()

    def chunk(t: bytes, d: bytes) -> bytes:
        return struct.pack(">I", len(d)) + t + d + struct.pack(">I", zlib.crc32(t + d) & 0xFFFFFFFF)

    return (_PNG_SIG + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, bits, ctype, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(raw, 6)) + chunk(b"IEND", b""))


def _as_planes(data, name: str, dtype) -> np.ndarray:
    a = np.asarray(data)
    if a.ndim == 2:
        a = a[None]
    if a.ndim != 3 or a.shape[0] not in (1, 2, 3, 4) or a.shape[1] == 0 or a.shape[2] == 0:
        raise ShapeError(f"{name}: expected (H, W) or (C, H, W) with C in 1..4, got shape {a.shape}")
    if a.dtype != dtype:
        raise ShapeError(f"{name}: expected dtype {np.dtype(dtype).name}, got {a.dtype}")
    return a


def write_png(path: str | os.PathLike, data: np.ndarray, *, bit_depth: int = 16) -> None:
    """Write uint16 (``bit_depth=16``) or uint8 (``bit_depth=8``) ``(H, W)`` or ``(C, H, W)`` data as PNG.

    C = 1 grey, 2 grey+alpha, 3 RGB, 4 RGBA; exact (lossless zlib, filter None).  Note the layout is
    channel-first, like :class:`Image`.
    """
    if bit_depth not in (8, 16):
        raise ShapeError(f"write_png: bit_depth must be 8 or 16, got {bit_depth}")
    planes = _as_planes(data, "write_png data", np.uint16 if bit_depth == 16 else np.uint8)
    atomic_write(path, _png_bytes(planes, bit_depth))


def write_png16(path: str | os.PathLike, data: np.ndarray) -> None:
    """Write uint16 ``(H, W)`` or ``(C, H, W)`` data as an exact 16-bit PNG (see :func:`write_png`)."""
    write_png(path, data, bit_depth=16)


# ------------------------------------------------------------------------------------------------ TIFF
class _ListHandler(logging.Handler):
    def __init__(self) -> None:
        super().__init__(logging.WARNING)
        self.messages: list[str] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.messages.append(record.getMessage())


def read_tiff(path: str | os.PathLike, *, channels: Sequence[str] | None = None,
              field: str | None = None) -> Image:
    """Read the first image of a TIFF with tifffile: uint8/uint16 -> value / (2**bits - 1), float as stored."""
    import tifffile

    p = Path(path)
    _check_file(p, field)
    data = _read_bytes(p, field)
    if data[:4] not in (b"II*\x00", b"MM\x00*", b"II+\x00", b"MM\x00+"):
        raise _fail(p, "not a TIFF file (missing TIFF signature)", field)
    logger = logging.getLogger("tifffile")
    notes = _ListHandler()
    old_propagate = logger.propagate
    logger.addHandler(notes)
    logger.propagate = False  # tifffile logs recoverable damage; keep stderr to one line, record it here
    try:
        with tifffile.TiffFile(p) as tf:
            if not tf.pages:
                raise _fail(p, "TIFF holds no image", field)
            page = tf.pages.first
            photometric = int(page.photometric)
            spp = int(page.samplesperpixel)
            arr = page.asarray()
    except ImageReadError:
        raise
    except MemoryError:
        raise _fail(p, "not enough memory to decode the TIFF (corrupt size fields?)", field) from None
    except Exception as e:
        raise _fail(p, f"corrupt or unsupported TIFF ({type(e).__name__}: {e})", field) from None
    finally:
        logger.removeHandler(notes)
        logger.propagate = old_propagate
    tiff_warnings = [f"{p.name}: tifffile: {_one_line(m)}" for m in notes.messages]
    if photometric not in (0, 1, 2):
        raise _fail(p, f"unsupported TIFF photometric interpretation {photometric}: expected greyscale or RGB "
                       "(a CFA mosaic belongs in a .dng file)", field)
    a = np.asarray(arr)
    if a.ndim == 2:
        a = a[None]
    elif a.ndim == 3 and a.shape[-1] == spp:
        a = np.moveaxis(a, -1, 0)
    elif not (a.ndim == 3 and a.shape[0] == spp):
        raise _fail(p, f"unsupported TIFF layout: array shape {a.shape} with {spp} samples per pixel", field)
    c = a.shape[0]
    if photometric == 2:
        if c < 3:
            raise _fail(p, f"corrupt TIFF: RGB with {c} samples per pixel", field)
        names = ("R", "G", "B", "A", *(f"extra{i}" for i in range(c - 4)))[:c]
    else:
        names = ("Y", "A", *(f"extra{i}" for i in range(c - 2)))[:c]
    if photometric == 0 and a.dtype.kind == "u":  # min-is-white: invert
        a = np.iinfo(a.dtype).max - a
    if a.dtype in (np.uint8, np.uint16):
        return _finish_integer(p, np.ascontiguousarray(a), names, a.dtype.itemsize * 8, channels, field,
                               tiff_warnings)
    if a.dtype.kind == "f":
        sel = select_channels(names, channels, p, field)
        out = a[[names.index(s) for s in sel]].astype(np.float32)
        return Image(data=np.ascontiguousarray(out), channels=sel, path=str(p), bit_depth=a.dtype.itemsize * 8,
                     dtype_on_disk=a.dtype.name, saturation=None, warnings=tiff_warnings)
    raise _fail(p, f"unsupported TIFF sample type {a.dtype}: expected uint8, uint16 or float", field)


def write_tiff16(path: str | os.PathLike, data: np.ndarray) -> None:
    """Write uint16 ``(H, W)`` or ``(C, H, W)`` (C = 1 grey or 3 RGB) as an uncompressed 16-bit TIFF."""
    import io

    import tifffile

    planes = _as_planes(data, "write_tiff16 data", np.uint16)
    if planes.shape[0] not in (1, 3):
        raise ShapeError(f"write_tiff16 data: expected 1 or 3 channels, got {planes.shape[0]}")
    buf = io.BytesIO()
    if planes.shape[0] == 1:
        tifffile.imwrite(buf, planes[0], photometric="minisblack")
    else:
        tifffile.imwrite(buf, np.moveaxis(planes, 0, -1), photometric="rgb")
    atomic_write(path, buf.getvalue())
