"""BRDF models: Lambert, Ward (Walter 2005), Cook-Torrance with Beckmann and GGX (anisotropic, exact Smith),
normalised Blinn-Phong, Ashikhmin-Shirley (anisotropic), and Fresnel factors.

Common contract (every model):

* ``f = model(wi, wo, normal, tangent, *params)`` returns the BRDF ``f_r`` in ``sr^-1`` *without* the
  cosine factor, shape = broadcast of the inputs' leading dims.
* ``wi``, ``wo``, ``normal``: unit vectors ``(..., 3)`` pointing away from the surface; ``tangent``
  ``(..., 3)`` is the direction of the first roughness parameter (u axis), orthogonalised against the
  normal; bitangent ``= cross(normal, tangent)``.
* Parameters are tensors broadcastable to the leading dims (same dtype/device as the directions) or
  Python numbers; values outside a model's domain are clamped into it.
* 0 where ``n.wi <= 0`` or ``n.wo <= 0``; never NaN/Inf, with finite gradients (``wi == -wo``, grazing
  angles and ``n.h = 0`` included).
* Specular lobes carry no ``rho_s``: a perfectly reflecting lobe (``F = 1``) has albedo ~ 1 at normal
  incidence; Lambert is ``1/pi``.  Fresnel is off (``F = 1``) unless ``f0`` (Schlick) or, for the
  microfacet models, ``ior`` (exact dielectric) is given.

See :data:`MODELS` for names, parameters and ranges, and :func:`evaluate` to call a model by name.

References:
    * G. J. Ward. "Measuring and Modeling Anisotropic Reflection". SIGGRAPH 1992.
    * B. Walter. "Notes on the Ward BRDF". Technical Report PCG-05-06, Cornell University, 2005.
    * R. L. Cook, K. E. Torrance. "A Reflectance Model for Computer Graphics". ACM TOG 1(1), 1982.
    * B. Walter, S. R. Marschner, H. Li, K. E. Torrance. "Microfacet Models for Refraction through Rough
      Surfaces". EGSR 2007.
    * E. Heitz. "Understanding the Masking-Shadowing Function in Microfacet-Based BRDFs". JCGT 3(2), 2014.
    * J. F. Blinn. "Models of Light Reflection for Computer Synthesized Pictures". SIGGRAPH 1977.
    * M. Ashikhmin, P. Shirley. "An Anisotropic Phong BRDF Model". Journal of Graphics Tools 5(2), 2000.
    * C. Schlick. "An Inexpensive BRDF Model for Physically-based Rendering". Computer Graphics Forum 13(3),
      1994.
"""
from __future__ import annotations

from .ashikhmin_shirley import AshikhminShirley, ashikhmin_shirley
from .blinn_phong import BlinnPhong, blinn_phong
from .fresnel import dielectric, schlick
from .lambert import Lambert, lambert
from .microfacet import (
    GGX,
    Beckmann,
    beckmann,
    beckmann_d,
    beckmann_lambda,
    ggx,
    ggx_d,
    ggx_lambda,
)
from .registry import MODELS, ModelInfo, evaluate
from .ward import Ward, ward

__all__ = [
    "MODELS",
    "ModelInfo",
    "evaluate",
    "lambert",
    "Lambert",
    "ward",
    "Ward",
    "beckmann",
    "Beckmann",
    "ggx",
    "GGX",
    "blinn_phong",
    "BlinnPhong",
    "ashikhmin_shirley",
    "AshikhminShirley",
    "beckmann_d",
    "ggx_d",
    "beckmann_lambda",
    "ggx_lambda",
    "schlick",
    "dielectric",
]
