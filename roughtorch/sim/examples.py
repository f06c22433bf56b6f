"""A tiny simulated capture for the package's examples: one line instead of a simulate-and-write recipe.

References:
    Ghosh et al. (2009), §3: the 9 SH conditions; Ward (1992): the plane's material.
"""
from __future__ import annotations

import os
import tempfile
from pathlib import Path

from .capture_writer import write_capture
from .quadrature import QuadratureRule
from .scenes import plane_scene
from .simulator import simulate_capture

__all__ = ["example_capture"]


def example_capture(folder: str | os.PathLike | None = None) -> Path:
    """Simulate and write a 2x2 capture: a Ward plane (``alpha`` 0.2) seen along its normal under the 9 SH
    conditions, cross and parallel, with an exact 16x32 quadrature; returns the path of its ``capture.json``.

    Args:
        folder: where to write it (default: a new temporary folder).

    Example:
        >>> path = example_capture()
        >>> path.name, len(list((path.parent / "img").glob("*.exr")))
        ('capture.json', 18)
    """
    out = tempfile.mkdtemp() if folder is None else folder
    return write_capture(simulate_capture(plane_scene(2), rule=QuadratureRule(16, 32)), out)
