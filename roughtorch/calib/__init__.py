"""Geometric calibration of light stages (paper §5.1): cameras, LED directions from a mirror ball,
LCD / dome direction maps from structured light, LED layouts and pattern tables.

Modules: :mod:`.camera` (capture-spec cameras, kornia distortion), :mod:`.mirror_ball` (ball geometry and
detection), :mod:`.highlights` (LED directions from highlights on the ball, parallax), :mod:`.leds` (layouts,
spherical-Voronoi weights, white-reference intensities, ``lights.csv``, the whole LED calibration),
:mod:`.angles` (angles between directions, LED spacing), :mod:`.structured_light` (Gray code + phase shift
decoding, direction maps, emitter images), :mod:`.stage` (pattern tables, quadrature error),
:mod:`.colmap` and :mod:`.opencv_storage` (camera files of other tools), :mod:`.albedo` (albedo scale from a
reference), :mod:`.synthetic` (exact synthetic calibration photos for tests).

References:
    * A. Ghosh, T. Chen, P. Peers, C. A. Wilson, P. Debevec. "Estimating Specular Roughness and Anisotropy
      from Second Order Spherical Gradient Illumination". Computer Graphics Forum (EGSR) 28(4), 2009.
    * P. Debevec. "Rendering Synthetic Objects into Real Scenes". SIGGRAPH 1998 (mirrored-ball light probes).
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
from .leds import (
    LEDLayout,
    geodesic_layout,
    nearest_neighbour_angles,
    read_lights_csv,
    relative_intensities,
    resolvable_roughness,
    voronoi_solid_angles,
    write_lights_csv,
)
from .highlights import LEDCalibration, label_highlights, led_directions, triangulate_leds
from .mirror_ball import MirrorBall, find_ball
from .stage import PatternTable, lobe_resolution, pattern_table, quadrature_error, vmf_moments
from .structured_light import (
    DirectionMap,
    StructuredLightSequence,
    decode,
    direction_map,
    emitter_image,
    load_direction_map,
    save_direction_map,
    structured_light_sequence,
)

__all__ = [
    "Camera",
    "OrthographicCamera",
    "PinholeCamera",
    "camera_axis",
    "camera_from_dict",
    "pixel_grid",
    "read_opencv_calibration",
    "LEDLayout",
    "geodesic_layout",
    "nearest_neighbour_angles",
    "read_lights_csv",
    "relative_intensities",
    "resolvable_roughness",
    "voronoi_solid_angles",
    "write_lights_csv",
    "LEDCalibration",
    "MirrorBall",
    "find_ball",
    "label_highlights",
    "led_directions",
    "triangulate_leds",
    "PatternTable",
    "lobe_resolution",
    "pattern_table",
    "quadrature_error",
    "vmf_moments",
    "DirectionMap",
    "StructuredLightSequence",
    "decode",
    "direction_map",
    "emitter_image",
    "load_direction_map",
    "save_direction_map",
    "structured_light_sequence",
]
