"""The capture's object mask (capture spec ``mask``): non-zero in any channel = object.  Numpy only."""
from __future__ import annotations

import numpy as np

from ..errors import CaptureError
from .images import read_image

__all__ = ["read_mask"]


def read_mask(capture) -> np.ndarray | None:
    """The object mask ``(H, W)`` bool (non-zero in any channel), None without ``mask``.

    Raises:
        CaptureError: unreadable, wrong size, or empty (no non-zero pixel).

    Examples:
        >>> import tempfile
        >>> from pathlib import Path
        >>> from types import SimpleNamespace
        >>> from roughtorch.io.png import write_png16
        >>> p = Path(tempfile.mkdtemp()) / "mask.png"
        >>> write_png16(p, np.array([[0, 7, 0], [65535, 0, 0]], dtype=np.uint16))
        >>> read_mask(SimpleNamespace(mask=p, width=3, height=2)).tolist()
        [[False, True, False], [True, False, False]]
        >>> read_mask(SimpleNamespace(mask=p, width=4, height=2))
        Traceback (most recent call last):
        ...
        roughtorch.errors.CaptureError: ...mask.png: mask: mask is 3x2 pixels, expected 4x2 (camera.width x camera.height)
    """
    if capture.mask is None:
        return None
    im = read_image(capture.mask, field="mask")
    if (im.height, im.width) != (capture.height, capture.width):
        raise CaptureError(f"mask is {im.width}x{im.height} pixels, expected {capture.width}x{capture.height} "
                           "(camera.width x camera.height)", file=str(capture.mask), field="mask")
    m = (np.nan_to_num(im.data, nan=0.0) != 0).any(axis=0) & im.valid
    if not m.any():
        raise CaptureError("mask is empty: expected non-zero pixels where the object is", file=str(capture.mask),
                           field="mask")
    return m
