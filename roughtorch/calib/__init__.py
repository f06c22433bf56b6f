"""Geometric calibration of light stages (paper §5.1): cameras, LED directions from a mirror ball,
LCD / dome direction maps from structured light, LED layouts and pattern tables.

Modules: :mod:`.camera` (capture-spec cameras, kornia distortion), :mod:`.mirror_ball` (ball detection,
LED directions), :mod:`.leds` (layouts, spherical-Voronoi weights, ``lights.csv``), :mod:`.structured_light`
(Gray code + phase shift decoding, direction maps, emitter images), :mod:`.stage` (pattern tables,
quadrature error).
"""
from __future__ import annotations

from .camera import (
    Camera,
    OrthographicCamera,
    PinholeCamera,
    camera_axis,
    camera_from_dict,
    pixel_grid,
    read_opencv_calibration,
)

__all__ = [
    "Camera",
    "OrthographicCamera",
    "PinholeCamera",
    "camera_axis",
    "camera_from_dict",
    "pixel_grid",
    "read_opencv_calibration",
]
