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
