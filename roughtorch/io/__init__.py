"""Image and camera-RAW input/output for captures.

* :func:`read_image` -- EXR, PNG, TIFF and camera RAW to a linear float32 ``(C, H, W)`` :class:`Image`
  (:mod:`roughtorch.io.images`, :mod:`roughtorch.io.exr`, :mod:`roughtorch.io.raw`);
* :func:`write_exr`, :func:`write_png16`, :func:`write_png`, :func:`write_tiff16` -- exact writers;
* :func:`read_raw`, :func:`linearize`, :class:`Demosaic` / :func:`demosaic`, :func:`white_balance` --
  the photometric RAW path (rawpy mosaic, black/white levels, exportable demosaic, explicit white balance).
"""
from __future__ import annotations

from .exr import read_exr, write_exr
from .images import Image, read_image, read_png, read_tiff, write_png, write_png16, write_tiff16
from .raw import (
    Demosaic,
    RawMosaic,
    WhiteBalance,
    demosaic,
    demosaic_saturation,
    linearize,
    read_raw,
    read_raw_image,
    white_balance,
    white_balance_gains,
)

__all__ = [
    "Image",
    "read_image",
    "read_exr",
    "read_png",
    "read_tiff",
    "write_exr",
    "write_png",
    "write_png16",
    "write_tiff16",
    "RawMosaic",
    "read_raw",
    "read_raw_image",
    "linearize",
    "demosaic",
    "Demosaic",
    "demosaic_saturation",
    "white_balance",
    "white_balance_gains",
    "WhiteBalance",
]
