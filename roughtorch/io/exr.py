"""OpenEXR read and write through the ``OpenEXR`` (>= 3.2) Python binding.

Reading (:func:`read_exr`):

* values are returned as stored: half and float become float32 exactly; uint becomes float32 (exact up
  to 2**24, a warning says when larger values lose precision);
* scanline and tiled files; mip- and rip-mapped files are read at full resolution (level 0); for
  multi-part files the first part is read (a warning says so); deep files are refused;
* **data window vs display window**: the returned image covers the *display window*.  The data window's
  pixels are placed at their display-window position; display pixels outside the data window are 0 and
  ``Image.valid`` is False there.  Data-window pixels outside the display window are cropped (warning).
  This keeps pixel (row i, column j) of every image of a capture at the same place on the sensor, which
  is what the per-pixel estimator needs;
* luminance/chroma files: the binding exposes the luminance as channel ``Y`` (chroma channels ``RY``,
  ``BY`` are sub-sampled and are not returned by default); channels must be full resolution;
* NaN and Inf are returned as stored; ``Image.finite`` marks them so callers can mask with a reason.

The binding prints diagnostics and returns an empty file (no parts) on truncated or corrupt pixel data
instead of raising; :func:`read_exr` captures those lines (they would break the command line's one-line
error contract) and raises :class:`ImageReadError` carrying the library's reason.

Writing (:func:`write_exr`): float32 (default) or half, ZIP-compressed scanline, into a temporary sibling
file that is renamed over ``path`` when complete, so an error never leaves a truncated file.
"""
from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from ..errors import ChoiceError, ShapeError, validate_choice
from .common import (
    Image,
    atomic_file,
    captured_output,
    check_file,
    empty,
    image_error,
    library_reason,
    one_line,
    read_bytes,
    select_channels,
    zeros,
)

__all__ = ["EXR_EXTENSIONS", "EXR_COMPRESSIONS", "MAP_COMPRESSION", "MAP_COMPRESSIONS", "map_compression", "read_exr",
           "write_exr", "set_exr_threads"]

EXR_EXTENSIONS = frozenset({".exr"})

EXR_COMPRESSIONS = {"zip": "ZIP_COMPRESSION", "zips": "ZIPS_COMPRESSION", "piz": "PIZ_COMPRESSION",
                    "rle": "RLE_COMPRESSION", "zstd": "ZSTD_COMPRESSION", "none": "NO_COMPRESSION"}
"""Lossless OpenEXR compressions :func:`write_exr` offers, by name, with the binding's constant for each.

CPU time to re-encode the seven float32 maps (20 channels, 2064x2064) of a fitted photo-like capture
(``scripts/bench_fit.py``'s continuous RGB capture, 96 % valid pixels; OpenEXR 3.5, one process) and their
total size: ``none`` 0.27 s, 358 MB; ``rle`` 0.60 s, 351 MB; ``zips`` 2.3 s, 339 MB; ``zip`` 3.1 s, 325 MB;
``piz`` 6.2 s, 283 MB; ``zstd`` 1.4 s, 263 MB.  The same for an LCD capture's maps (34 % valid):
``none`` 0.23 s, 307 MB; ``rle`` 0.52 s, 294 MB; ``zip`` 2.5 s, 258 MB; ``piz`` 5.1 s, 240 MB; ``zstd``
1.2 s, 208 MB.  A fitted map's low mantissa bits are noise, so the dictionary coders gain little over
run-length coding of the masked regions.  ``zstd`` needs OpenEXR 3.4 or later to read (older readers refuse
the file); every other one is read by every OpenEXR reader."""

MAP_COMPRESSION = "auto"
"""Default compression of the output maps (``roughtorch fit``, the onnxruntime runner): ``auto``, per map
(:func:`map_compression`): ``rle`` where runs of equal pixels make it pay, else ``none``.  On a fitted map the
low mantissa bits are noise, so only runs of equal values compress: ``rle`` took 2.2x the CPU of ``none``
to save 2 % of the seven maps of a photo-like RGB fit and 4 % of an LCD fit's (:data:`EXR_COMPRESSIONS`),
but it halves an object-masked map, whose outside pixels are 0, and the mask (runs of 0 and 1).  ``--compression zip``,
``piz`` or ``zstd`` when disk space matters more than time."""

MAP_COMPRESSIONS = ("auto", *EXR_COMPRESSIONS)
"""The names the map writers accept: ``auto`` (:func:`map_compression`) and :data:`EXR_COMPRESSIONS`."""

_RUN_FRACTION = 0.25
_SAMPLE_ROWS = 16


def map_compression(data: np.ndarray) -> str:
    """``auto``'s choice for one ``(C, H, W)`` map: ``"rle"`` when at least a quarter of its pixels repeat
    their left neighbour in every channel (runs: masked-out or constant regions, the mask itself), else
    ``"none"``.  Judged on every 16th row (a sixteenth of a pass over the map); either choice is lossless.

    Examples:
        >>> noisy = np.random.default_rng(0).random((3, 64, 64), dtype=np.float32)
        >>> masked = noisy.copy(); masked[:, :, :32] = 0  # half the pixels outside the object
        >>> map_compression(noisy), map_compression(masked), map_compression(np.ones((1, 64, 64), np.float32))
        ('none', 'rle', 'rle')
    """
    rows = np.asarray(data)[:, ::_SAMPLE_ROWS]
    if rows.shape[-1] < 2 or rows.size == 0:
        return "none"
    repeat = np.all(rows[:, :, 1:] == rows[:, :, :-1], axis=0)
    return "rle" if float(repeat.mean()) >= _RUN_FRACTION else "none"


_EXR_MAGIC = b"\x76\x2f\x31\x01"


def set_exr_threads(threads: int) -> None:
    """Size OpenEXR's global worker pool, which decodes and encodes a file's line blocks in parallel.

    ``0`` decodes in the calling thread only (OpenEXR's default); ``n >= 1`` adds a pool of ``n`` workers
    (OpenEXR's ``setGlobalThreadCount``).  A process-wide setting: applications and the CLI set it once.

    Examples:
        >>> import OpenEXR
        >>> before = OpenEXR.global_thread_count()
        >>> set_exr_threads(2); OpenEXR.global_thread_count()
        2
        >>> set_exr_threads(-1); OpenEXR.global_thread_count()  # negative: no pool
        0
        >>> set_exr_threads(before)
    """
    import OpenEXR

    OpenEXR.set_global_thread_count(max(0, int(threads)))


def _open_part0(p: Path, field: str | None, warnings: list[str]) -> tuple[dict, dict, dict]:
    """``(header, pixels, sampling)`` of the file's first part, the binding's diagnostics captured.

    ``pixels`` maps each channel name to its ``(data-window H, W)`` array, ``sampling`` to its
    ``(xSampling, ySampling)``.  The binding prints and returns no parts on a truncated or corrupt file (module
    docstring): that, and any exception of the binding, becomes :class:`ImageReadError` with the library's reason.
    """
    import OpenEXR

    try:
        with captured_output() as captured:
            try:
                f = OpenEXR.File(str(p), separate_channels=True)
                nparts = len(f.parts)
                if nparts:
                    header = f.header(0)
                    chans = f.channels(0)
                    pix = {name: ch.pixels for name, ch in chans.items()}
                    sampling = {name: (ch.xSampling, ch.ySampling) for name, ch in chans.items()}
                error = None
            except Exception as e:  # the binding raises RuntimeError/ValueError/TypeError on bad files
                error = e
                nparts = 0
    except OSError as e:
        raise image_error(p, f"cannot read image file ({e})", field) from None
    reason = library_reason(captured[0] if captured else "", p)
    if error is not None:
        msg = reason or one_line(f"{type(error).__name__}: {error}")
        raise image_error(p, f"corrupt or truncated OpenEXR file ({msg})", field)
    if nparts == 0:
        raise image_error(p, f"corrupt or truncated OpenEXR file ({reason or 'no readable part'})", field)
    if nparts > 1:
        warnings.append(f"{p.name}: multi-part EXR with {nparts} parts, read part 0 only")
    return header, pix, sampling


def _windows(header: dict, p: Path, field: str | None) -> tuple[tuple[int, int, int, int], tuple[int, int, int, int]]:
    """The data and display windows ``(x0, y0, x1, y1)`` (inclusive pixel bounds); refused when empty."""
    try:
        (dx0, dy0), (dx1, dy1) = (tuple(int(v) for v in c) for c in header["dataWindow"])
        (wx0, wy0), (wx1, wy1) = (tuple(int(v) for v in c) for c in header["displayWindow"])
    except Exception:
        raise image_error(p, "corrupt OpenEXR header: dataWindow/displayWindow missing or malformed", field) from None
    if dy1 < dy0 or dx1 < dx0 or wy1 < wy0 or wx1 < wx0:
        raise image_error(p, f"corrupt OpenEXR header: empty data or display window {header['dataWindow']}", field)
    return (dx0, dy0, dx1, dy1), (wx0, wy0, wx1, wy1)


def _channel_arrays(pix: dict, sel: tuple[str, ...], shape: tuple[int, int], p: Path, field: str | None,
                    warnings: list[str]) -> list[np.ndarray]:
    """The selected channels' arrays, each checked to be ``shape`` (the data window's ``(H, W)``)."""
    arrays = []
    for n in sel:
        a = pix[n]
        if a is None or not isinstance(a, np.ndarray) or a.shape != shape:
            got = None if a is None else getattr(a, "shape", None)
            raise image_error(p, f"corrupt OpenEXR: channel {n} has shape {got}, data window is "
                                 f"{shape[0]}x{shape[1]}", field)
        arrays.append(a)
    if any(a.dtype.kind == "u" and int(a.max(initial=0)) > (1 << 24) for a in arrays):
        warnings.append(f"{p.name}: uint channel values above 2**24 lose precision as float32")
    return arrays


def _on_display_window(arrays: list[np.ndarray], data_win, display_win, name: str,
                       warnings: list[str]) -> tuple[np.ndarray, np.ndarray]:
    """float32 ``(C, H, W)`` on the display window and its ``valid`` mask (module docstring): data-window pixels
    at their display position, 0 and not valid elsewhere, data outside the display window cropped."""
    dx0, dy0, dx1, dy1 = data_win
    wx0, wy0, wx1, wy1 = display_win
    hh, ww = wy1 - wy0 + 1, wx1 - wx0 + 1
    if data_win == display_win:  # the common case: one converting copy per channel
        data = empty((len(arrays), hh, ww), np.float32)  # recycled in a fit (io.memory)
        for i, a in enumerate(arrays):
            data[i] = a
        return data, np.ones((hh, ww), dtype=bool)
    data = zeros((len(arrays), hh, ww), np.float32)
    valid = np.zeros((hh, ww), dtype=bool)
    # Intersection of data and display windows, in display-window pixel coordinates.
    x0, x1 = max(dx0, wx0), min(dx1, wx1)
    y0, y1 = max(dy0, wy0), min(dy1, wy1)
    if x0 > x1 or y0 > y1:
        warnings.append(f"{name}: data window {data_win} lies outside the display window {display_win}; "
                        "the image holds no data")
        return data, valid
    if (x0, y0, x1, y1) != data_win:
        warnings.append(f"{name}: data window {data_win} extends beyond the display window {display_win}; "
                        "cropped to it")
    warnings.append(f"{name}: data window {data_win} inside display window {display_win}; pixels outside the "
                    "data window are 0 and not valid")
    for i, a in enumerate(arrays):
        data[i, y0 - wy0:y1 - wy0 + 1, x0 - wx0:x1 - wx0 + 1] = a[y0 - dy0:y1 - dy0 + 1, x0 - dx0:x1 - dx0 + 1]
    valid[y0 - wy0:y1 - wy0 + 1, x0 - wx0:x1 - wx0 + 1] = True
    return data, valid


def read_exr(path: str | os.PathLike, *, channels: Sequence[str] | None = None,
             field: str | None = None) -> Image:
    """Read an OpenEXR file as a float32 ``(C, H, W)`` :class:`Image` covering the display window.

    Default channels: R,G,B if present, else X,Y,Z, else Y; ``channels=`` picks named channels explicitly.
    ``Image.saturation`` is None (float data has no maximum code value).

    Examples:
        >>> import tempfile
        >>> p = Path(tempfile.mkdtemp()) / "n.exr"
        >>> write_exr(p, np.array([[[0.5, -1.0]], [[2.0, 0.0]], [[0.0, 3.5]]], np.float32), ("X", "Y", "Z"))
        >>> im = read_exr(p)
        >>> im.channels, im.shape, im.data[:, 0, 1].tolist(), im.saturation
        (('X', 'Y', 'Z'), (3, 1, 2), [-1.0, 0.0, 3.5], None)
        >>> read_exr(p, channels=["Z"]).data.tolist()
        [[[0.0, 3.5]]]
    """
    p = Path(path)
    check_file(p, field)
    if read_bytes(p, field, 4) != _EXR_MAGIC:
        raise image_error(p, "not an OpenEXR file (missing EXR magic number)", field)
    warnings: list[str] = []
    header, pix, sampling = _open_part0(p, field, warnings)
    storage = header.get("type")
    if storage is not None and "deep" in str(storage).lower():
        raise image_error(p, "unsupported OpenEXR: deep images are not read", field)
    names = list(pix)
    full = [n for n in names if sampling[n] == (1, 1)]
    sel = select_channels(full if channels is None else names, channels, p, field)
    for n in sel:
        if sampling[n] != (1, 1):
            raise image_error(p, f"channel {n} is sub-sampled {sampling[n]}; only full-resolution channels are "
                                 "read", field)
    data_win, display_win = _windows(header, p, field)
    shape = (data_win[3] - data_win[1] + 1, data_win[2] - data_win[0] + 1)
    arrays = _channel_arrays(pix, sel, shape, p, field, warnings)
    data, valid = _on_display_window(arrays, data_win, display_win, p.name, warnings)
    widest = max({a.dtype for a in arrays}, key=lambda d: d.itemsize)
    return Image(data=data, channels=sel, path=str(p), bit_depth=widest.itemsize * 8, dtype_on_disk=widest.name,
                 saturation=None, warnings=warnings, valid=valid)


def write_exr(path: str | os.PathLike, data: np.ndarray, channels: Sequence[str] = ("R", "G", "B"), *,
              half: bool = False, compression: str = "zip") -> None:
    """Write ``data`` float ``(C, H, W)`` (or ``(H, W)`` with one channel) as a scanline OpenEXR file.

    Args:
        path: destination; written to a temporary sibling first and renamed when complete.
        data: real array, stored as float32 (default) or half (``half=True``); NaN/Inf are stored as is.
        channels: one unique name per channel, e.g. ``("R", "G", "B")``, ``("Y",)``, ``("sigma_u", "sigma_v")``.
        compression: one of :data:`EXR_COMPRESSIONS` (default ``"zip"``); all are lossless.

    Raises:
        ShapeError: wrong shape, non-real dtype, or channel names that do not match ``data``.
        ChoiceError: an unknown ``compression``, or ``zstd`` with an OpenEXR binding that lacks it.

    Examples:
        >>> import tempfile
        >>> p = Path(tempfile.mkdtemp()) / "mask.exr"
        >>> write_exr(p, np.eye(2, dtype=np.float32), ("Y",), half=True)
        >>> im = read_exr(p)
        >>> im.dtype_on_disk, im.bit_depth, im.data.tolist()
        ('float16', 16, [[[1.0, 0.0], [0.0, 1.0]]])
    """
    import OpenEXR

    validate_choice(compression, EXR_COMPRESSIONS, "EXR compression")
    method = getattr(OpenEXR, EXR_COMPRESSIONS[compression], None)
    if method is None:
        raise ChoiceError(f"EXR compression {compression!r}: this OpenEXR binding ({OpenEXR.__version__}) does not "
                          "offer it; expected one of " + ", ".join(c for c in EXR_COMPRESSIONS if c != compression))
    a = np.asarray(data)
    if isinstance(channels, str):
        channels = (channels,)
    channels = tuple(channels)
    if a.ndim == 2:
        a = a[None]
    if a.ndim != 3 or 0 in a.shape:
        raise ShapeError(f"write_exr data: expected (C, H, W) or (H, W), got shape {a.shape}")
    if a.dtype.kind not in "fiub":
        raise ShapeError(f"write_exr data: expected a real array, got dtype {a.dtype}")
    if len(channels) != a.shape[0]:
        raise ShapeError(f"write_exr: {len(channels)} channel names {channels} for {a.shape[0]} channels")
    if len(set(channels)) != len(channels) or not all(isinstance(c, str) and c for c in channels):
        raise ShapeError(f"write_exr: channel names must be unique non-empty strings, got {channels}")
    target = np.float16 if half else np.float32
    # no copy for float32 (C, H, W) maps: each channel plane is already contiguous
    pixels = {c: np.ascontiguousarray(a[i], dtype=target) for i, c in enumerate(channels)}
    header = {"compression": method, "type": OpenEXR.scanlineimage}
    with atomic_file(path, suffix=".part.exr") as tmp, OpenEXR.File(header, pixels) as f:
        f.write(str(tmp))
