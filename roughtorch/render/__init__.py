"""Differentiable renderer of reflectance maps: point/directional lights and environments (SH, equirect).

Radiance of a pixel (Ma et al. 2007 hybrid normals: per-channel diffuse normals, one specular normal;
Ghosh et al. 2009 §6 validation renderings)::

    L_c = sum_l E_lc [ rho_dc / pi * max(0, n_dc . l) + rho_sc * f_s(l, v; n_s, t, params) * max(0, n_s . l) ]

with ``rho_s`` the model's specular scale when ``brdf_<model>`` carries it (``roughtorch fit --model``), else
``specular_albedo`` (reported: :func:`specular_scale_from_maps`); :func:`render_inputs` builds these maps
from fitted maps (the mapping's surface normal and tangent, the model's scale).

Layout: :mod:`.inputs` (maps -> checked per-pixel inputs), :mod:`.shading` (the equation above for given
directions, and the mirror-centred quadrature of an environment's specular term), :mod:`.lights` (point and
directional lights), :mod:`.environment` (SH up to l = 2 and equirectangular maps), :mod:`.conditions` (a
capture's patterns or LEDs re-rendered), :mod:`.renderer` (the ``nn.Module``).

Conventions: images ``(B, C, H, W)``; per-pixel vectors in the last dim inside; stage frame, directions
pointing away from the surface.  Every op is a tensor op (no Python loop over pixels), differentiable in
every map; device and dtype follow the inputs.  Pixels whose maps are degenerate render finite values.

References:
    * W.-C. Ma, T. Hawkins, P. Peers, C.-F. Chabert, M. Weiss, P. Debevec. "Rapid Acquisition of Specular and
      Diffuse Normal Maps from Polarized Spherical Gradient Illumination". EGSR 2007.
    * A. Ghosh, T. Chen, P. Peers, C. A. Wilson, P. Debevec. "Estimating Specular Roughness and Anisotropy
      from Second Order Spherical Gradient Illumination". Computer Graphics Forum (EGSR) 28(4), 2009, §6.
    * R. Ramamoorthi, P. Hanrahan. "An Efficient Representation for Irradiance Environment Maps".
      SIGGRAPH 2001.
"""
from __future__ import annotations

from .conditions import pattern_sh_coefficients, render_conditions
from .environment import (
    RH_BAND_FACTORS,
    equirect_directions,
    render_equirect,
    render_sh,
    sh_irradiance,
)
from .inputs import model_params_from_maps, render_inputs, specular_scale_from_maps
from .lights import Lights, directional_lights, point_lights, render_lights
from .renderer import Renderer
from .shading import mirror_quadrature, shade

__all__ = [
    "Lights",
    "directional_lights",
    "point_lights",
    "shade",
    "render_lights",
    "render_sh",
    "render_equirect",
    "sh_irradiance",
    "equirect_directions",
    "mirror_quadrature",
    "Renderer",
    "model_params_from_maps",
    "specular_scale_from_maps",
    "render_inputs",
    "render_conditions",
    "pattern_sh_coefficients",
    "RH_BAND_FACTORS",
]
