"""roughtorch: per-pixel reflectance from polarized spherical gradient illumination.

Implements and extends Ghosh et al. 2009, "Estimating Specular Roughness and Anisotropy from Second
Order Spherical Gradient Illumination" (EGSR), building on Ma et al. 2007.  See ``README.md``.

The package imports lazily (PEP 562 ``__getattr__``): ``import roughtorch`` loads no submodule, and the
capture and image I/O layer (:mod:`roughtorch.io.capture`, :mod:`roughtorch.io.images`,
:mod:`roughtorch.io.outputs`, :mod:`roughtorch.report`) imports without torch, so that a deployment runs
exported graphs with onnxruntime alone (``onnx/run_capture.py``).  The names below load their module on
first use.
"""
from __future__ import annotations

from ._lazy import lazy_attributes

__version__ = "0.1.0"

_SUBMODULES = ("errors", "patterns", "moments", "statistics", "separation", "estimator")
_NAMES = {
    "RoughtorchError": "errors",
    "PatternSet": "patterns",
    "MomentSolver": "moments",
    "solve_moments": "moments",
    "Estimator": "estimator",
    "estimate": "estimator",
    "maps_from_moments": "estimator",
}

__all__ = ["__version__", *_SUBMODULES, *_NAMES]


__getattr__, __dir__ = lazy_attributes(__name__, _NAMES, _SUBMODULES)
