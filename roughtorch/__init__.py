"""roughtorch: per-pixel reflectance from polarized spherical gradient illumination.

Implements and extends Ghosh et al. 2009, "Estimating Specular Roughness and Anisotropy from Second
Order Spherical Gradient Illumination" (EGSR), building on Ma et al. 2007.  See ``README.md``.
"""
from __future__ import annotations

__version__ = "0.1.0"

from . import errors, patterns, moments, statistics, separation, estimator  # noqa: E402
from .errors import RoughtorchError  # noqa: E402
from .patterns import PatternSet  # noqa: E402
from .moments import MomentSolver, solve_moments  # noqa: E402
from .estimator import Estimator, estimate, maps_from_moments  # noqa: E402

__all__ = [
    "__version__",
    "errors",
    "patterns",
    "moments",
    "statistics",
    "separation",
    "estimator",
    "RoughtorchError",
    "PatternSet",
    "MomentSolver",
    "solve_moments",
    "Estimator",
    "estimate",
    "maps_from_moments",
]
