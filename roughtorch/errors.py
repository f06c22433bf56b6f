"""Typed errors of roughtorch.

Every error that bad input can cause subclasses :class:`RoughtorchError`, itself a :class:`ValueError`,
so callers can catch one type.  Checks raise these explicitly (never ``assert``), so they survive
``python -O``.  The command line prints ``str(err)`` on one line and exits with status 2.
"""
from __future__ import annotations

__all__ = [
    "RoughtorchError",
    "ShapeError",
    "PatternError",
    "PatternSetError",
    "CaptureError",
    "ImageReadError",
    "CalibrationError",
    "ChoiceError",
]


class RoughtorchError(ValueError):
    """Base class of every input error raised by roughtorch."""


class ShapeError(RoughtorchError):
    """A tensor has the wrong shape, dtype or device."""


class PatternError(RoughtorchError):
    """An illumination pattern (preset name or explicit polynomial) is malformed."""


class PatternSetError(RoughtorchError):
    """A set of illumination conditions cannot determine what was asked of it."""


class CaptureError(RoughtorchError):
    """A capture (``capture.json`` and its files) breaks the capture-format contract.

    The message names the file, the field (as a JSON path) and what was expected.
    """

    def __init__(self, message: str, *, file: str | None = None, field: str | None = None) -> None:
        parts = [p for p in (file, field) if p]
        prefix = ": ".join(parts)
        super().__init__(f"{prefix}: {message}" if prefix else message)
        self.file = file
        self.field = field


class ImageReadError(CaptureError):
    """An image file is missing, unreadable, truncated or of an unsupported kind."""


class CalibrationError(RoughtorchError):
    """Calibration input (photos, layouts, calibration files) cannot give a reliable result."""


class ChoiceError(RoughtorchError):
    """An option string (method, model, setup, named set...) is not one of the names its registry accepts."""
