"""Geometric calibration of light stages (paper §5.1): cameras, LED directions from a mirror ball,
LCD / dome direction maps from structured light, LED layouts and pattern tables.

Modules: :mod:`.camera` (capture-spec cameras, kornia distortion), :mod:`.mirror_ball` (ball geometry and
detection), :mod:`.highlights` (LED directions from highlights on the ball, parallax), :mod:`.leds` (layouts,
spherical-Voronoi weights, white-reference intensities, ``lights.csv``, the whole LED calibration),
:mod:`.angles` (angles between directions, LED spacing), :mod:`.structured_light` (Gray code + phase shift
decoding, direction maps, emitter images), :mod:`.stage` (pattern tables, quadrature error),
:mod:`.poses` (camera poses: rotation vectors, stage frame), :mod:`.colmap`, :mod:`.opencv_calibration` and
:mod:`.opencv_storage` (camera files of other tools), :mod:`.albedo` (albedo scale from a
reference), :mod:`.synthetic` (exact synthetic calibration photos for tests).

References:
    * A. Ghosh, T. Chen, P. Peers, C. A. Wilson, P. Debevec. "Estimating Specular Roughness and Anisotropy
      from Second Order Spherical Gradient Illumination". Computer Graphics Forum (EGSR) 28(4), 2009.
    * P. Debevec. "Rendering Synthetic Objects into Real Scenes". SIGGRAPH 1998 (mirrored-ball light probes).

Lazy (PEP 562): a name loads its module on first use, so ``roughtorch.calib.albedo`` imports without torch.
"""
from __future__ import annotations

from .._lazy import lazy_attributes

_NAMES = {
    "Camera": "camera",
    "OrthographicCamera": "camera",
    "PinholeCamera": "camera",
    "camera_axis": "camera",
    "camera_from_dict": "camera",
    "pixel_grid": "camera",
    "read_opencv_calibration": "opencv_calibration",
    "pose_in_stage": "poses",
    "rotation_from_rodrigues": "poses",
    "LEDLayout": "leds",
    "geodesic_layout": "leds",
    "nearest_neighbour_angles": "leds",
    "read_lights_csv": "leds",
    "relative_intensities": "leds",
    "resolvable_roughness": "leds",
    "voronoi_solid_angles": "leds",
    "write_lights_csv": "leds",
    "LEDCalibration": "highlights",
    "MirrorBall": "mirror_ball",
    "find_ball": "mirror_ball",
    "label_highlights": "highlights",
    "led_directions": "highlights",
    "triangulate_leds": "highlights",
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


__getattr__, __dir__ = lazy_attributes(__name__, _NAMES)
