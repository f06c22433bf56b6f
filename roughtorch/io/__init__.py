"""Image and camera-RAW input/output for captures.

* :func:`read_image` -- EXR, PNG, TIFF and camera RAW to a linear float32 ``(C, H, W)`` :class:`Image`
  (:mod:`roughtorch.io.images`, :mod:`roughtorch.io.exr`, :mod:`roughtorch.io.raw`);
* :func:`write_exr`, :func:`write_png16`, :func:`write_png`, :func:`write_tiff16` -- exact writers;
* :func:`read_raw`, :func:`linearize`, :class:`Demosaic` / :func:`demosaic`, :func:`white_balance` --
  the photometric RAW path (rawpy mosaic, black/white levels, exportable demosaic, explicit white balance).

Lazy (PEP 562): the names load their module on first use.  :mod:`~roughtorch.io.capture`,
:mod:`~roughtorch.io.images`, :mod:`~roughtorch.io.exr`, :mod:`~roughtorch.io.rawfile` (RAW decode) and
:mod:`~roughtorch.io.maps` import without torch; :mod:`~roughtorch.io.raw` (demosaic) and
:mod:`~roughtorch.io.load` need it.
"""
from __future__ import annotations

from .._lazy import lazy_attributes

_NAMES = {
    "Image": "images",
    "read_image": "images",
    "read_png": "images",
    "read_tiff": "images",
    "write_png": "images",
    "write_png16": "images",
    "write_tiff16": "images",
    "read_exr": "exr",
    "write_exr": "exr",
    "RawMosaic": "rawfile",
    "read_raw": "rawfile",
    "linearize": "rawfile",
    "read_raw_image": "raw",
    "demosaic": "raw",
    "Demosaic": "raw",
    "demosaic_saturation": "raw",
    "white_balance": "raw",
    "white_balance_gains": "raw",
    "WhiteBalance": "raw",
}

__all__ = list(_NAMES)


__getattr__, __dir__ = lazy_attributes(__name__, _NAMES)
