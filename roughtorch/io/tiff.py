"""TIFF through ``tifffile``: the first image of a file, and an exact 16-bit writer.

Decode (``../shared/spec/capture-format.md``): uint8/uint16 -> value / (2**bits - 1) (8-bit: *no* sRGB
transfer decode, a warning says so), float as stored; greyscale (min-is-black or min-is-white, inverted) and
RGB.  Channels are named ``Y`` (and ``A``) or ``R, G, B`` (and ``A``), further samples ``extra0, ...``.
A CFA mosaic belongs in a ``.dng`` file (:mod:`roughtorch.io.rawfile`).

tifffile logs recoverable damage instead of raising; those lines become warnings of the :class:`Image`
(the command line keeps its one-line error contract).  Every failure is a one-line
:class:`~roughtorch.errors.ImageReadError` (:mod:`roughtorch.io.common`).
"""
from __future__ import annotations

import logging
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from ..errors import ImageReadError, ShapeError
from .common import (
    Image,
    as_planes,
    atomic_write,
    check_file,
    image_error,
    integer_image,
    one_line,
    read_bytes,
    select_channels,
)

__all__ = ["TIFF_EXTENSIONS", "read_tiff", "write_tiff16"]

TIFF_EXTENSIONS = frozenset({".tif", ".tiff"})


class _ListHandler(logging.Handler):
    def __init__(self) -> None:
        super().__init__(logging.WARNING)
        self.messages: list[str] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.messages.append(record.getMessage())


def read_tiff(path: str | os.PathLike, *, channels: Sequence[str] | None = None,
              field: str | None = None) -> Image:
    """Read the first image of a TIFF with tifffile: uint8/uint16 -> value / (2**bits - 1), float as stored.

    Examples:
        >>> import tempfile
        >>> p = Path(tempfile.mkdtemp()) / "g.tif"
        >>> write_tiff16(p, np.array([[0, 65535]], dtype=np.uint16))
        >>> im = read_tiff(p)
        >>> im.channels, im.dtype_on_disk, im.data.tolist(), im.saturation.tolist()
        (('Y',), 'uint16', [[[0.0, 1.0]]], [[False, True]])
    """
    import tifffile

    p = Path(path)
    check_file(p, field)
    data = read_bytes(p, field)
    if data[:4] not in (b"II*\x00", b"MM\x00*", b"II+\x00", b"MM\x00+"):
        raise image_error(p, "not a TIFF file (missing TIFF signature)", field)
    logger = logging.getLogger("tifffile")
    notes = _ListHandler()
    old_propagate = logger.propagate
    logger.addHandler(notes)
    logger.propagate = False  # tifffile logs recoverable damage; keep stderr to one line, record it here
    try:
        with tifffile.TiffFile(p) as tf:
            if not tf.pages:
                raise image_error(p, "TIFF holds no image", field)
            page = tf.pages.first
            photometric = int(page.photometric)
            spp = int(page.samplesperpixel)
            arr = page.asarray()
    except ImageReadError:
        raise
    except MemoryError:
        raise image_error(p, "not enough memory to decode the TIFF (corrupt size fields?)", field) from None
    except Exception as e:
        raise image_error(p, f"corrupt or unsupported TIFF ({type(e).__name__}: {e})", field) from None
    finally:
        logger.removeHandler(notes)
        logger.propagate = old_propagate
    tiff_warnings = [f"{p.name}: tifffile: {one_line(m)}" for m in notes.messages]
    if photometric not in (0, 1, 2):
        raise image_error(p, f"unsupported TIFF photometric interpretation {photometric}: expected greyscale or RGB "
                       "(a CFA mosaic belongs in a .dng file)", field)
    a = np.asarray(arr)
    if a.ndim == 2:
        a = a[None]
    elif a.ndim == 3 and a.shape[-1] == spp:
        a = np.moveaxis(a, -1, 0)
    elif not (a.ndim == 3 and a.shape[0] == spp):
        raise image_error(p, f"unsupported TIFF layout: array shape {a.shape} with {spp} samples per pixel", field)
    c = a.shape[0]
    if photometric == 2:
        if c < 3:
            raise image_error(p, f"corrupt TIFF: RGB with {c} samples per pixel", field)
        names = ("R", "G", "B", "A", *(f"extra{i}" for i in range(c - 4)))[:c]
    else:
        names = ("Y", "A", *(f"extra{i}" for i in range(c - 2)))[:c]
    if photometric == 0 and a.dtype.kind == "u":  # min-is-white: invert
        a = np.iinfo(a.dtype).max - a
    if a.dtype in (np.uint8, np.uint16):
        return integer_image(p, np.ascontiguousarray(a), names, a.dtype.itemsize * 8, channels, field,
                               tiff_warnings)
    if a.dtype.kind == "f":
        sel = select_channels(names, channels, p, field)
        out = a[[names.index(s) for s in sel]].astype(np.float32)
        return Image(data=np.ascontiguousarray(out), channels=sel, path=str(p), bit_depth=a.dtype.itemsize * 8,
                     dtype_on_disk=a.dtype.name, saturation=None, warnings=tiff_warnings)
    raise image_error(p, f"unsupported TIFF sample type {a.dtype}: expected uint8, uint16 or float", field)


def write_tiff16(path: str | os.PathLike, data: np.ndarray) -> None:
    """Write uint16 ``(H, W)`` or ``(C, H, W)`` (C = 1 grey or 3 RGB) as an uncompressed 16-bit TIFF.

    Examples:
        >>> import tempfile
        >>> p = Path(tempfile.mkdtemp()) / "rgb.tif"
        >>> write_tiff16(p, np.full((3, 2, 4), 1000, np.uint16))
        >>> im = read_tiff(p)
        >>> im.shape, im.channels, round(float(im.data.max()) * 65535)
        ((3, 2, 4), ('R', 'G', 'B'), 1000)
    """
    import io

    import tifffile

    planes = as_planes(data, "write_tiff16 data", np.uint16)
    if planes.shape[0] not in (1, 3):
        raise ShapeError(f"write_tiff16 data: expected 1 or 3 channels, got {planes.shape[0]}")
    buf = io.BytesIO()
    if planes.shape[0] == 1:
        tifffile.imwrite(buf, planes[0], photometric="minisblack")
    else:
        tifffile.imwrite(buf, np.moveaxis(planes, 0, -1), photometric="rgb")
    atomic_write(path, buf.getvalue())
