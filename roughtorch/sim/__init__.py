"""Physically based capture simulator: scenes, exact per-pixel reflectance moments by quadrature,
pattern responses by linearity, polarization, camera noise, OLAT, and capture-format v1 output with
ground truth.  See :func:`simulate_capture` and :func:`write_capture`.

References:
    * A. Ghosh, T. Chen, P. Peers, C. A. Wilson, P. Debevec. "Estimating Specular Roughness and Anisotropy
      from Second Order Spherical Gradient Illumination". Computer Graphics Forum (EGSR) 28(4), 2009.
    * W.-C. Ma, T. Hawkins, P. Peers, C.-F. Chabert, M. Weiss, P. Debevec. "Rapid Acquisition of Specular and
      Diffuse Normal Maps from Polarized Spherical Gradient Illumination". EGSR 2007.
"""
from __future__ import annotations

from .capture_writer import write_capture
from .examples import example_capture
from .noise import CameraNoise, apply_noise
from .polarization import polarized_image
from .quadrature import DEFAULT_RULE, QuadratureRule, integrate_moments, lobe_nodes
from .reflectance import Material, PixelMoments, disk_rule, reflectance_moments
from .scenes import Scene, maps_scene, plane_scene, sphere_scene
from .simulator import SETUPS, SimResult, parse_polarization, simulate_capture

__all__ = [
    "CameraNoise", "apply_noise", "polarized_image", "DEFAULT_RULE", "QuadratureRule", "integrate_moments",
    "lobe_nodes", "Material", "PixelMoments", "disk_rule", "reflectance_moments", "Scene", "maps_scene",
    "plane_scene", "sphere_scene", "SETUPS", "SimResult", "parse_polarization", "simulate_capture", "write_capture",
    "example_capture",
]
