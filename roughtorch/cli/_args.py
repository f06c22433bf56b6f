"""Parsers of small command-line values shared by the subcommands (number lists)."""
from __future__ import annotations

import math

from ..errors import RoughtorchError

__all__ = ["parse_floats"]


def parse_floats(text: str, flag: str, count: int | tuple[int, ...] | None = None,
                 error: type[RoughtorchError] = RoughtorchError) -> list[float]:
    """Finite numbers from a comma-separated option value such as ``--ball 320,240,80``.

    Args:
        text: the option value; blank items (a trailing comma) are ignored.
        flag: the option as typed (``"--ball"``), named in the message.
        count: how many numbers are accepted: one count, a tuple of counts, or ``None`` for any number (>= 1).
        error: the error type raised (a :class:`~roughtorch.errors.RoughtorchError` subclass, e.g.
            ``CalibrationError`` for ``roughtorch calib``).

    Raises:
        error: an item is not a number, a number is not finite, or the count is not accepted.

    Examples:
        >>> parse_floats("0.1, 0.3", "--alpha", (1, 2))
        [0.1, 0.3]
        >>> parse_floats("1,x", "--ball", 3)
        Traceback (most recent call last):
        ...
        roughtorch.errors.RoughtorchError: --ball '1,x': expected 3 comma-separated finite numbers
    """
    counts = (count,) if isinstance(count, int) else count
    want = "one or more" if counts is None else " or ".join(map(str, counts))
    message = f"{flag} {text!r}: expected {want} comma-separated finite numbers"
    try:
        vals = [float(v) for v in str(text).split(",") if v.strip()]
    except ValueError:
        raise error(message) from None
    if not vals or (counts is not None and len(vals) not in counts) or not all(math.isfinite(v) for v in vals):
        raise error(message)
    return vals
