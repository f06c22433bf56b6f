"""Camera RAW files to mosaics with their photometric levels (rawpy; numpy only, importable without torch).

:func:`read_raw` returns a :class:`RawMosaic` (mosaic codes, CFA, per-site black level, white level,
saturation, DNG crop validity) and :func:`linearize` makes it linear::

    linear(i, j) = (mosaic(i, j) - black(i mod 2, j mod 2)) / (white - black(i mod 2, j mod 2))

The checks and conventions are documented in ``docs/camera-raw.md``; :mod:`roughtorch.io.raw` re-exports these
names and adds the exportable demosaic and white balance.  This module holds the decode only, so that a deployment without
torch (``onnx/run_capture.py``) reads RAW captures with the same code as ``roughtorch fit``.
"""
from __future__ import annotations

import os
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import ImageReadError
from .common import (
    MAX_PIXELS,
    captured_output,
    check_file,
    image_error,
    library_reason,
    one_line,
)

__all__ = ["RAW_EXTENSIONS", "RawMosaic", "read_raw", "linearize", "MIN_BITS_PER_SITE"]

#: Camera RAW extensions handed to rawpy (DNG included; a DNG is a TIFF but holds a CFA mosaic).
RAW_EXTENSIONS = frozenset({
    ".dng", ".kdc", ".dcr", ".cr2", ".cr3", ".crw", ".nef", ".nrw", ".arw", ".srf", ".sr2", ".raf",
    ".orf", ".rw2", ".pef", ".ptx", ".srw", ".3fr", ".fff", ".iiq", ".erf", ".mef", ".mos", ".mrw",
    ".x3f", ".raw", ".rwl", ".k25", ".dc2",
})

_COLOUR_INDEX = {"R": 0, "G": 1, "B": 2}

MIN_BITS_PER_SITE = 0.125
"""A RAW file below this many bits per sensor site cannot hold its frame.  Lossless RAW compression (DNG's
lossless JPEG, maker Huffman codes) spends at least 1 bit per site; this bound leaves 8x for lossy
schemes, and still refuses a header-only file (a 13.6 KB DNG for 2314 x 3474 sites is 0.014 bit/site)."""


@dataclass
class RawMosaic:
    """A camera RAW mosaic with what is needed to make it linear.

    Attributes:
        mosaic: float32 ``(H, W)`` raw code values (rawpy ``raw_image_visible``), not normalised.
        cfa: int ``(2, 2)`` colour of each site of the repeating block at the top-left: 0 = R, 1 = G, 2 = B.
        black_level: float64 ``(2, 2)`` black level of each CFA site.
        white_level: float, the saturation code value used for decoding: the file's white level, clipped to
            the top of its linearisation curve (``docs/camera-raw.md``).
        saturation: bool ``(H, W)``, True where ``mosaic >= white_level``.
        camera_white_balance: float64 ``(3,)`` as-shot R, G, B gains normalised to G = 1, or None.
        daylight_white_balance: float64 ``(3,)`` daylight gains normalised to G = 1, or None.
        rgb_xyz_matrix: float64 ``(3, 3)`` camera-from-XYZ matrix (rows R, G, B), or None when the file has none.
        color_desc: rawpy's colour letters (e.g. ``"RGBG"``); raw_pattern: rawpy's ``(2, 2)`` indices into them.
        path, warnings: the file and notes about the decode.
        valid: bool ``(H, W)``, False outside the file's DNG DefaultCrop (all True without one).
        file_white_level: the file's white level before clipping to the linearisation curve.

    Examples:
        >>> m = np.array([[100.0, 4095.0], [64.0, 2079.5]], np.float32)
        >>> raw = RawMosaic(m, np.array([[0, 1], [1, 2]]), np.full((2, 2), 64.0), 4095.0, m >= 4095, None, None,
        ...                 None, "RGBG", np.array([[0, 1], [3, 2]]), "x.dng")
        >>> raw.bit_depth, bool(raw.valid.all()), raw.file_white_level
        (12, True, 4095.0)
    """

    mosaic: np.ndarray
    cfa: np.ndarray
    black_level: np.ndarray
    white_level: float
    saturation: np.ndarray
    camera_white_balance: np.ndarray | None
    daylight_white_balance: np.ndarray | None
    rgb_xyz_matrix: np.ndarray | None
    color_desc: str
    raw_pattern: np.ndarray
    path: str
    warnings: list[str] = field(default_factory=list)
    valid: np.ndarray | None = None
    file_white_level: float | None = None

    def __post_init__(self) -> None:
        if self.valid is None:
            self.valid = np.ones(self.mosaic.shape, dtype=bool)
        if self.file_white_level is None:
            self.file_white_level = self.white_level

    @property
    def bit_depth(self) -> int:
        return max(1, int(np.ceil(np.log2(self.white_level + 1))))


def _gains(values, desc: str) -> np.ndarray | None:
    """rawpy 4-vector in colour_desc order -> (3,) RGB gains normalised to G = 1 (None if unusable)."""
    try:
        v = [float(x) for x in values]
    except (TypeError, ValueError):
        return None
    acc = {0: [], 1: [], 2: []}
    for letter, val in zip(desc, v):
        if letter in _COLOUR_INDEX and np.isfinite(val) and val > 0:
            acc[_COLOUR_INDEX[letter]].append(val)
    if not all(acc.values()):
        return None
    g = np.array([np.mean(acc[c]) for c in range(3)], dtype=np.float64)
    return g / g[1]


@contextmanager
def _address_space_budget(extra_bytes: int):
    """Cap the process address space at its current size + ``extra_bytes`` while LibRaw unpacks.

    A corrupt size field can make LibRaw allocate tens of GiB (seen with a mutated KDC); with the cap the
    allocation fails and LibRaw reports an error instead.  Linux only (elsewhere: no cap).  The cap is
    process-wide for the duration of the unpack.
    """
    try:
        import resource

        with open("/proc/self/statm") as fh:
            current = int(fh.read().split()[0]) * os.sysconf("SC_PAGE_SIZE")
        soft, hard = resource.getrlimit(resource.RLIMIT_AS)
    except (ImportError, OSError, ValueError, AttributeError):
        yield
        return
    cap = current + int(extra_bytes)
    if hard != resource.RLIM_INFINITY:
        cap = min(cap, hard)
    if soft != resource.RLIM_INFINITY and soft <= cap:
        yield
        return
    resource.setrlimit(resource.RLIMIT_AS, (cap, hard))
    try:
        yield
    finally:
        resource.setrlimit(resource.RLIMIT_AS, (soft, hard))


def _crop_rect(sizes, h: int, w: int) -> tuple[int, int, int, int] | None:
    """DNG DefaultCrop as ``(y0, x0, y1, x1)`` in visible-image coordinates, or None (none / whole image).

    rawpy's ``crop_left_margin``/``crop_top_margin`` count from the full sensor (verified: a DNG with
    ActiveArea left 4 and DefaultCropOrigin 2 gives ``crop_left_margin`` 6), so the visible margins are
    subtracted.  A rectangle that does not fit the visible image is ignored (no crop applied).
    """
    cw, ch = int(getattr(sizes, "crop_width", 0) or 0), int(getattr(sizes, "crop_height", 0) or 0)
    if cw <= 0 or ch <= 0:
        return None
    x0 = int(getattr(sizes, "crop_left_margin", 0) or 0) - int(sizes.left_margin)
    y0 = int(getattr(sizes, "crop_top_margin", 0) or 0) - int(sizes.top_margin)
    if x0 < 0 or y0 < 0 or x0 + cw > w or y0 + ch > h or (x0, y0, cw, ch) == (0, 0, w, h):
        return None
    return y0, x0, y0 + ch, x0 + cw


def _rawpy_fields(rawpy, p: Path, field: str | None = None) -> dict:
    """Open with rawpy and copy out what :func:`read_raw` needs (no LibRaw post-processing).

    The raw type is checked before anything that needs a flat mosaic, and the file size against the
    frame before the mosaic is unpacked (``docs/camera-raw.md``).
    """
    with rawpy.imread(str(p)) as r:  # reads the header only; the mosaic is unpacked on first access
        desc = r.color_desc.decode("ascii", "replace")
        kind = getattr(r.raw_type, "name", str(r.raw_type))
        if r.raw_type != rawpy.RawType.Flat:
            raise image_error(p, f"unsupported RAW: not a colour-filter-array mosaic (rawpy raw type {kind}: "
                           "demosaiced or linear data, a film scanner or a Foveon sensor)", field)
        npix = int(r.sizes.raw_height) * int(r.sizes.raw_width)
        if npix > MAX_PIXELS:
            raise image_error(p, f"unsupported RAW: {npix} pixels exceed the limit of {MAX_PIXELS}", field)
        size = p.stat().st_size
        if 8 * size < MIN_BITS_PER_SITE * npix:
            raise image_error(p, f"truncated or header-only RAW: {size} bytes cannot hold a {r.sizes.raw_width}x"
                           f"{r.sizes.raw_height} frame ({8 * size / max(npix, 1):.3g} bit/site, expected at "
                           f"least {MIN_BITS_PER_SITE:g})", field)
        pattern = None if r.raw_pattern is None else np.array(r.raw_pattern, dtype=np.int64)
        with _address_space_budget(24 * npix + (1 << 30)):
            mosaic_u = r.raw_image_visible
            mosaic_u = None if mosaic_u is None else np.array(mosaic_u, copy=True)
        colours = r.raw_colors_visible
        colours = None if colours is None else np.array(colours[:2, :2], dtype=np.int64)
        try:
            curve = np.asarray(r.tone_curve)
            curve_max = float(curve.max()) if curve.size else None
        except Exception:  # not every build exposes it
            curve_max = None
        crop = None if mosaic_u is None or mosaic_u.ndim != 2 else _crop_rect(r.sizes, *mosaic_u.shape)
        fields = {
            "desc": desc, "pattern": pattern, "mosaic": mosaic_u, "colours": colours,
            "black": list(r.black_level_per_channel), "white": float(r.white_level), "curve_max": curve_max,
            "cam_wb": list(r.camera_whitebalance), "day_wb": list(r.daylight_whitebalance),
            "flip": int(r.sizes.flip), "crop": crop,
        }
        try:
            fields["matrix"] = np.array(r.rgb_xyz_matrix, dtype=np.float64)
        except Exception:  # not every build exposes it
            fields["matrix"] = None
    return fields


def _white_level(p: Path, white: float, curve_max: float | None, black: np.ndarray, warnings: list[str],
                 field: str | None) -> float:
    """The decoding white level: the file's, clipped to the top of its linearisation curve (``docs/camera-raw.md``)."""
    if curve_max is not None and np.isfinite(white) and black.max() < curve_max < white:
        warnings.append(f"{p.name}: linearisation curve tops out at {curve_max:g}, below the white level "
                        f"{white:g}: white level clipped to {curve_max:g}")
        white = curve_max
    if not np.isfinite(white) or white <= black.max():
        raise image_error(p, f"corrupt RAW: white level {white} not above black levels {black.ravel().tolist()}", field)
    return white


def _check_codes(p: Path, mosaic: np.ndarray, file_white: float, field: str | None) -> None:
    """Refuse a mosaic that is 0 everywhere or holds codes beyond the white level's bit depth (what LibRaw
    returns for a truncated file: uninitialised memory)."""
    top = int(mosaic.max())
    if top == 0:
        raise image_error(p, "truncated or corrupt RAW: every site of the mosaic is 0", field)
    cap = 2 ** max(1, int(np.ceil(np.log2(file_white + 1)))) - 1
    if top > cap:
        raise image_error(p, f"truncated or corrupt RAW: mosaic holds code {top}, beyond the {cap} that white level "
                       f"{file_white:g} allows", field)


def _crop_valid(p: Path, shape: tuple[int, int], crop, warnings: list[str]) -> np.ndarray:
    """bool ``(H, W)``: True inside the DNG default crop ``(y0, x0, y1, x1)`` (everywhere without one)."""
    valid = np.ones(shape, dtype=bool)
    if crop is not None:
        y0, x0, y1, x1 = crop
        valid[:] = False
        valid[y0:y1, x0:x1] = True
        warnings.append(f"{p.name}: DNG default crop {(x0, y0, x1 - x0, y1 - y0)} (x, y, width, height) inside the "
                        f"{shape[1]}x{shape[0]} sensor image; pixels outside it are 0 and not valid")
    return valid


# long: the RAW checks in the order LibRaw needs them (type, size, crop, codes) before anything is valid
def read_raw(path: str | os.PathLike, *, field: str | None = None) -> RawMosaic:
    """Read a camera RAW file with rawpy (no post-processing): mosaic, CFA, black/white levels, WB, matrix.

    Raises:
        ImageReadError: missing/unreadable/corrupt file, a format LibRaw does not read, or a sensor that is
            not a 2x2 R/G/B colour filter array (X-Trans, 4-colour CMYG, Foveon and linear DNGs are refused).

    Examples:
        >>> import tempfile
        >>> p = Path(tempfile.mkdtemp()) / "x.nef"
        >>> _ = p.write_bytes(b"not a camera file" * 8)  # tests/io/test_raw.py reads real and written DNGs
        >>> read_raw(p)
        Traceback (most recent call last):
        ...
        roughtorch.errors.ImageReadError: ...x.nef: cannot decode camera RAW file with rawpy/LibRaw (...)
    """
    import rawpy

    p = Path(path)
    check_file(p, field)
    error: Exception | None = None
    with captured_output() as captured:  # LibRaw prints diagnostics such as "Unexpected end of file"
        try:
            result = _rawpy_fields(rawpy, p, field)
        except ImageReadError:
            raise
        except Exception as e:
            error = e
    if error is not None:
        e = error
        if isinstance(e, MemoryError):
            raise image_error(p, "not enough memory to decode the RAW file (corrupt size fields?)", field) from None
        msg = one_line(e).strip("b'\"")
        said = library_reason(captured[0] if captured else "", p)
        if said:
            msg = f"{msg}; LibRaw: {said}"
        raise image_error(p, f"cannot decode camera RAW file with rawpy/LibRaw ({type(e).__name__}: {msg})",
                    field) from None
    desc, pattern, mosaic_u, colours = result["desc"], result["pattern"], result["mosaic"], result["colours"]
    blpc, white, mat, flip = result["black"], result["white"], result["matrix"], result["flip"]
    if mosaic_u is None or mosaic_u.ndim != 2 or pattern is None or colours is None:
        raise image_error(p, "unsupported RAW: not a colour-filter-array mosaic (linear or Foveon data?)", field)
    if pattern.shape != (2, 2) or mosaic_u.shape[0] < 2 or mosaic_u.shape[1] < 2:
        raise image_error(p, f"unsupported RAW: CFA pattern of shape {pattern.shape}; only 2x2 (Bayer) CFAs are "
                       "read", field)
    letters = [[desc[int(c)] if 0 <= int(c) < len(desc) else "?" for c in row] for row in colours]
    if any(ch not in _COLOUR_INDEX for row in letters for ch in row) or \
            {ch for row in letters for ch in row} != {"R", "G", "B"}:
        raise image_error(p, f"unsupported RAW: CFA colours {letters} (colour_desc {desc!r}); expected a 2x2 "
                       "R/G/B pattern", field)
    cfa = np.array([[_COLOUR_INDEX[ch] for ch in row] for row in letters], dtype=np.int64)
    if len(blpc) < 4:
        blpc = (blpc + [0] * 4)[:4]
    black = np.array([[float(blpc[int(c)]) for c in row] for row in colours], dtype=np.float64)
    warnings: list[str] = []
    file_white = white
    white = _white_level(p, white, result["curve_max"], black, warnings, field)
    _check_codes(p, mosaic_u, file_white, field)
    valid = _crop_valid(p, mosaic_u.shape, result["crop"], warnings)
    if flip:
        warnings.append(f"{p.name}: file asks for orientation flip {flip}; returned in sensor orientation")
    if mat is not None and (mat.shape[0] < 3 or mat.shape[1] != 3 or not np.isfinite(mat).all()
                            or not np.any(mat[:3])):
        mat = None
    elif mat is not None:
        mat = mat[:3]
    return RawMosaic(
        mosaic=mosaic_u.astype(np.float32),
        cfa=cfa,
        black_level=black,
        white_level=white,
        saturation=mosaic_u >= white,
        camera_white_balance=_gains(result["cam_wb"], desc),
        daylight_white_balance=_gains(result["day_wb"], desc),
        rgb_xyz_matrix=mat,
        color_desc=desc,
        raw_pattern=pattern,
        path=str(p),
        warnings=warnings,
        valid=valid,
        file_white_level=file_white,
    )


def linearize(raw: RawMosaic) -> np.ndarray:
    """``(mosaic - black) / (white - black)`` per CFA site, float32 ``(H, W)``; computed in float64, unclipped.

    Examples:
        >>> m = np.array([[64.0, 4095.0], [2079.5, 64.0]], np.float32)
        >>> raw = RawMosaic(m, np.array([[0, 1], [1, 2]]), np.full((2, 2), 64.0), 4095.0, m >= 4095, None, None,
        ...                 None, "RGBG", np.array([[0, 1], [3, 2]]), "x.dng")
        >>> linearize(raw).tolist()  # (code - black) / (white - black)
        [[0.0, 1.0], [0.5, 0.0]]
    """
    h, w = raw.mosaic.shape
    reps = ((h + 1) // 2, (w + 1) // 2)
    black = np.tile(raw.black_level, reps)[:h, :w]
    return ((raw.mosaic.astype(np.float64) - black) / (raw.white_level - black)).astype(np.float32)
