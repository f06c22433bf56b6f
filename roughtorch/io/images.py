"""Linear image decode for captures: :func:`read_image` (EXR, PNG, TIFF, camera RAW), the one dispatcher.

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

The decoders live in one module per format, which import only :mod:`roughtorch.io.common` (:class:`Image`,
the one-line errors, the file checks, :func:`~roughtorch.io.common.select_channels`): :mod:`roughtorch.io.png`
(an exact decoder, not Pillow, which reduces 16-bit colour PNGs to 8 bits), :mod:`roughtorch.io.tiff`
(``tifffile``), :mod:`roughtorch.io.exr` (``OpenEXR``), :mod:`roughtorch.io.rawfile` (``rawpy``) and
:mod:`roughtorch.io.raw` (the demosaic).  This module is the one dispatcher that imports them.

Default channel selection: ``("R", "G", "B")`` when present, else ``("Y",)``; alpha is dropped unless
asked for with ``channels=``.  Greyscale PNG/TIFF channels are named ``Y`` (and ``A``); colour ones
``R, G, B`` (and ``A``).

Every failure (missing, unreadable, empty, truncated or corrupt file, unsupported kind, absent channel)
raises :class:`roughtorch.errors.ImageReadError` with a one-line message naming the file and the
expectation; no library exception escapes.
"""
from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

from ..errors import ImageReadError
from .common import Image, check_file, image_error
from .exr import EXR_EXTENSIONS, read_exr
from .png import PNG_EXTENSIONS, read_png
from .rawfile import RAW_EXTENSIONS
from .tiff import TIFF_EXTENSIONS, read_tiff

__all__ = ["read_image", "EXR_EXTENSIONS", "PNG_EXTENSIONS", "TIFF_EXTENSIONS", "RAW_EXTENSIONS"]


def _read_raw_image(path: Path, channels: Sequence[str] | None, field: str | None) -> Image:
    """Camera RAW through :func:`roughtorch.io.raw.read_raw_image` (rawpy decode + the demosaic).

    Imported here, not at the top, because :mod:`roughtorch.io.raw` needs torch (the demosaic is a torch
    module, exported to ONNX) and this module must import without it: the torch-free runner
    ``onnx/run_capture.py`` decodes EXR/PNG/TIFF with :func:`read_image` and RAW mosaics with
    :func:`roughtorch.io.rawfile.read_raw`.  Not a hidden cycle: :mod:`~roughtorch.io.raw` imports only
    :mod:`~roughtorch.io.common` and :mod:`~roughtorch.io.rawfile`.
    """
    from .raw import read_raw_image

    return read_raw_image(path, channels=channels, field=field)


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

    Examples:
        >>> import tempfile
        >>> import numpy as np
        >>> from roughtorch.io.png import write_png16
        >>> p = Path(tempfile.mkdtemp()) / "grey.png"
        >>> write_png16(p, np.array([[65535, 0]], dtype=np.uint16))
        >>> im = read_image(p)  # dispatched on the extension
        >>> im.channels, im.data.tolist()
        (('Y',), [[[1.0, 0.0]]])
        >>> read_image(p.with_suffix(".jpg"), field="mask")
        Traceback (most recent call last):
        ...
        roughtorch.errors.ImageReadError: ...grey.jpg: mask: ...
    """
    p = Path(path)
    check_file(p, field)
    ext = p.suffix.lower()
    try:
        if ext in EXR_EXTENSIONS:
            return read_exr(p, channels=channels, field=field)
        if ext in PNG_EXTENSIONS:
            return read_png(p, channels=channels, field=field)
        if ext in TIFF_EXTENSIONS:
            return read_tiff(p, channels=channels, field=field)
        if ext in RAW_EXTENSIONS:
            return _read_raw_image(p, channels, field)
    except ImageReadError:
        raise
    except MemoryError:
        raise image_error(p, "not enough memory to decode the image (corrupt size fields?)", field) from None
    except Exception as e:  # a decoder bug or library exception must still name the file
        raise image_error(p, f"cannot decode image ({type(e).__name__}: {e})", field) from None
    raise image_error(p, f"unsupported image extension {ext or '(none)'!r}: expected .exr, .png, .tif/.tiff "
                         "or a camera RAW file (.dng, .cr2, .nef, ...)", field)
