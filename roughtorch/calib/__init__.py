"""Geometric calibration of light stages (paper §5.1): cameras, LED directions from a mirror ball,
LCD / dome direction maps from structured light, LED layouts and pattern tables.

Modules: :mod:`.camera` (capture-spec cameras, kornia distortion), :mod:`.mirror_ball` (ball detection,
LED directions), :mod:`.leds` (layouts, spherical-Voronoi weights, ``lights.csv``), :mod:`.structured_light`
(Gray code + phase shift decoding, direction maps, emitter images), :mod:`.stage` (pattern tables,
quadrature error).

Lazy (PEP 562): a name loads its module on first use, so ``roughtorch.calib.albedo`` imports without torch.
"""
from __future__ import annotations

import importlib

_NAMES = {
    "Camera": "camera",
    "OrthographicCamera": "camera",
    "PinholeCamera": "camera",
    "camera_axis": "camera",
    "camera_from_dict": "camera",
    "pixel_grid": "camera",
    "read_opencv_calibration": "camera",
    "LEDLayout": "leds",
    "geodesic_layout": "leds",
    "nearest_neighbour_angles": "leds",
    "read_lights_csv": "leds",
    "relative_intensities": "leds",
    "resolvable_roughness": "leds",
    "voronoi_solid_angles": "leds",
    "write_lights_csv": "leds",
    "LEDCalibration": "mirror_ball",
    "MirrorBall": "mirror_ball",
    "find_ball": "mirror_ball",
    "label_highlights": "mirror_ball",
    "led_directions": "mirror_ball",
    "triangulate_leds": "mirror_ball",
    "PatternTable": "stage",
    "lobe_resolution": "stage",
    "pattern_table": "stage",
    "quadrature_error": "stage",
    "vmf_moments": "stage",
    "DirectionMap": "structured_light",
    "StructuredLightSequence": "structured_light",
    "decode": "structured_light",
    "direction_map": "structured_light",
    "emitter_image": "structured_light",
    "load_direction_map": "structured_light",
    "save_direction_map": "structured_light",
    "structured_light_sequence": "structured_light",
}

__all__ = list(_NAMES)


def __getattr__(name: str):
    if name not in _NAMES:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f".{_NAMES[name]}", __name__), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
