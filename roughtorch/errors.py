"""Typed errors of roughtorch.

Every error that bad input can cause subclasses :class:`RoughtorchError`, itself a :class:`ValueError`,
so callers can catch one type.  Checks raise these explicitly (never ``assert``), so they survive
``python -O``.  The command line prints ``str(err)`` on one line and exits with status 2.
"""
from __future__ import annotations

from collections.abc import Iterable

__all__ = [
    "RoughtorchError",
    "validate_choice",
    "ShapeError",
    "PatternError",
    "PatternSetError",
    "CaptureError",
    "ImageReadError",
    "CalibrationError",
    "ChoiceError",
]


class RoughtorchError(ValueError):
    """Base class of every input error raised by roughtorch.

    Examples:
        >>> issubclass(ShapeError, RoughtorchError) and issubclass(RoughtorchError, ValueError)
        True
    """


class ShapeError(RoughtorchError):
    """A tensor has the wrong shape, dtype or device.

    Examples:
        >>> str(ShapeError("responses: expected shape ('B', 9, 'C', 'H', 'W'), got (9, 3)"))
        "responses: expected shape ('B', 9, 'C', 'H', 'W'), got (9, 3)"
    """


class PatternError(RoughtorchError):
    """An illumination pattern (preset name or explicit polynomial) is malformed.

    Examples:
        >>> from roughtorch.patterns import parse_pattern
        >>> try:
        ...     parse_pattern("sh:9,0")
        ... except PatternError as err:
        ...     print(type(err).__name__)
        PatternError
    """


class PatternSetError(RoughtorchError):
    """A set of illumination conditions cannot determine what was asked of it.

    Examples:
        >>> issubclass(PatternSetError, RoughtorchError)
        True
    """


class CaptureError(RoughtorchError):
    """A capture (``capture.json`` and its files) breaks the capture-format contract.

    The message names the file, the field (as a JSON path) and what was expected.

    Examples:
        >>> err = CaptureError("expected a number, got 'x'", file="capture.json", field="images[3].exposure")
        >>> str(err), err.field
        ("capture.json: images[3].exposure: expected a number, got 'x'", 'images[3].exposure')
    """

    def __init__(self, message: str, *, file: str | None = None, field: str | None = None) -> None:
        parts = [p for p in (file, field) if p]
        prefix = ": ".join(parts)
        super().__init__(f"{prefix}: {message}" if prefix else message)
        self.file = file
        self.field = field


class ImageReadError(CaptureError):
    """An image file is missing, unreadable, truncated or of an unsupported kind.

    Examples:
        >>> str(ImageReadError("cannot read: truncated file", file="img/x.exr"))
        'img/x.exr: cannot read: truncated file'
    """


class CalibrationError(RoughtorchError):
    """Calibration input (photos, layouts, calibration files) cannot give a reliable result.

    Examples:
        >>> issubclass(CalibrationError, RoughtorchError)
        True
    """


class ChoiceError(RoughtorchError):
    """An option string (method, model, setup, named set...) is not one of the names its registry accepts.

    Examples:
        >>> try:
        ...     validate_choice("fast", ("auto", "full"), "method")
        ... except ChoiceError as err:
        ...     print(err)
        method: expected one of 'auto', 'full', got 'fast'
    """


def validate_choice(value, choices: Iterable, name: str):
    """Return ``value`` if it is one of ``choices``, else raise :class:`~roughtorch.errors.ChoiceError`.

    The one check behind every option string of the package (the colour-science ``validate_method``
    pattern): ``choices`` is the registry itself (a tuple, or the keys of a mapping), so the message lists
    exactly what is accepted.

    Args:
        value: the option given by the caller.
        choices: the accepted values (iterated once; a mapping contributes its keys).
        name: what the option is, as the caller knows it (``"method"``, ``"--brdf"``...), named in the message.

    Examples:
        >>> validate_choice("ward", ("ward", "ggx"), "model")
        'ward'
        >>> validate_choice("phong", ("ward", "ggx"), "model")
        Traceback (most recent call last):
        ...
        roughtorch.errors.ChoiceError: model: expected one of 'ward', 'ggx', got 'phong'
    """
    options = tuple(choices)
    try:
        ok = value in options
    except TypeError:  # an unhashable or incomparable value is never a valid choice
        ok = False
    if not ok:
        raise ChoiceError(f"{name}: expected one of {', '.join(map(repr, options))}, got {value!r}")
    return value
