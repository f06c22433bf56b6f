"""Image and camera-RAW input/output for captures.

* :func:`read_image` -- EXR, PNG, TIFF and camera RAW to a linear float32 ``(C, H, W)`` :class:`Image`
  (the dispatcher :mod:`roughtorch.io.images` over :mod:`~roughtorch.io.exr`, :mod:`~roughtorch.io.png`,
  :mod:`~roughtorch.io.tiff`, :mod:`~roughtorch.io.rawfile` and :mod:`~roughtorch.io.raw`; what they share,
  :class:`Image` included, is :mod:`~roughtorch.io.common`);
* :func:`write_exr`, :func:`write_png16`, :func:`write_png`, :func:`write_tiff16` -- exact writers;
* :func:`read_raw`, :func:`linearize`, :class:`Demosaic` / :func:`demosaic`, :func:`white_balance` --
  the photometric RAW path (rawpy mosaic, black/white levels, exportable demosaic, explicit white balance).

The capture: :mod:`~roughtorch.io.manifest` (capture.json read and checked against the schema),
:mod:`~roughtorch.io.capture` (its semantics, :class:`~roughtorch.io.capture.Capture`),
:mod:`~roughtorch.io.mask`, :mod:`~roughtorch.io.responses` (images decoded into per-condition responses),
:mod:`~roughtorch.io.outputs` (the fit's maps, report and previews) and :mod:`~roughtorch.io.atomic` (the one
atomic writer).

Lazy (PEP 562): the names load their module on first use.  Every module here imports without torch except
:mod:`~roughtorch.io.raw` (demosaic) and :mod:`~roughtorch.io.responses`.
"""
from __future__ import annotations

from .._lazy import lazy_attributes

_NAMES = {
    "Image": "common",
    "read_image": "images",
    "read_png": "png",
    "read_tiff": "tiff",
    "write_png": "png",
    "write_png16": "png",
    "write_tiff16": "tiff",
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
