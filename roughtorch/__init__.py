"""roughtorch: per-pixel reflectance from polarized spherical gradient illumination.

Implements and extends Ghosh et al. 2009, "Estimating Specular Roughness and Anisotropy from Second
Order Spherical Gradient Illumination" (EGSR), building on Ma et al. 2007.  See ``README.md``.

The package imports lazily (PEP 562 ``__getattr__``): ``import roughtorch`` loads no submodule, and the
capture and image I/O layer (:mod:`roughtorch.io.capture`, :mod:`roughtorch.io.images`,
:mod:`roughtorch.io.maps`, :mod:`roughtorch.report`) imports without torch, so that a deployment runs
exported graphs with onnxruntime alone (``onnx/run_capture.py``).  The names below load their module on
first use.
"""
from __future__ import annotations

import importlib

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


def __getattr__(name: str):
    if name in _NAMES:
        value = getattr(importlib.import_module(f".{_NAMES[name]}", __name__), name)
    elif name in _SUBMODULES:
        value = importlib.import_module(f".{name}", __name__)
    else:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
