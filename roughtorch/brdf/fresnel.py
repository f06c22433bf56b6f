"""Fresnel reflectance factors used by the specular BRDF models.

Both functions take ``cos_d``, the cosine between the incident direction and the microfacet normal (the
halfway vector ``h``), shape ``(...)``, values in ``(0, 1]``.

* :func:`schlick`: Schlick 1994, "An Inexpensive BRDF Model for Physically-based Rendering"::

      F = F0 + (1 - F0) (1 - cos_d)^5

* :func:`dielectric`: exact unpolarized Fresnel reflectance of a smooth dielectric interface with relative
  index of refraction ``eta = n_t / n_i`` (Walter et al. 2007, "Microfacet Models for Refraction through
  Rough Surfaces", eq. 22; Cook & Torrance 1982)::

      g = sqrt(eta^2 - 1 + c^2),  c = cos_d
      F = 1/2 (g - c)^2 / (g + c)^2 * (1 + ((c (g + c) - 1) / (c (g - c) + 1))^2)

  and ``F = 1`` under total internal reflection (``eta^2 - 1 + c^2 <= 0``, only possible for ``eta < 1``).

=========  ====================  =====================================
parameter  domain (clamped to)   range of F
=========  ====================  =====================================
``f0``     [0, 1]                [f0, 1]
``ior``    [1e-3, inf), typ. 1-3 [0, 1]; F(c=1) = ((eta-1)/(eta+1))^2
=========  ====================  =====================================

Both are ONNX-exportable elementwise expressions; gradients are finite everywhere on the domain.

References:
    * C. Schlick. "An Inexpensive BRDF Model for Physically-based Rendering". Computer Graphics Forum 13(3),
      1994.
    * B. Walter, S. R. Marschner, H. Li, K. E. Torrance. "Microfacet Models for Refraction through Rough
      Surfaces". EGSR 2007.
    * R. L. Cook, K. E. Torrance. "A Reflectance Model for Computer Graphics". ACM TOG 1(1), 1982.
"""
from __future__ import annotations

import torch

__all__ = ["schlick", "dielectric", "IOR_MIN"]

IOR_MIN = 1e-3


def schlick(cos_d: torch.Tensor, f0: torch.Tensor) -> torch.Tensor:
    """Schlick's approximation ``F0 + (1 - F0)(1 - cos_d)^5`` (Schlick 1994); ``f0`` clamped to [0, 1].

    Examples:
        >>> [round(float(schlick(torch.tensor(c), torch.tensor(0.04))), 4) for c in (1.0, 0.5, 0.0)]  # f0 .. 1
        [0.04, 0.07, 1.0]
    """
    f0 = f0.clamp(0.0, 1.0)
    m = (1.0 - cos_d).clamp(min=0.0)
    m2 = m * m
    return f0 + (1.0 - f0) * (m2 * m2 * m)


def dielectric(cos_d: torch.Tensor, ior: torch.Tensor) -> torch.Tensor:
    """Exact unpolarized dielectric Fresnel reflectance (Walter et al. 2007 eq. 22); 1 under total internal reflection.

    Examples:
        >>> round(float(dielectric(torch.tensor(1.0), torch.tensor(1.5))), 6)  # ((eta - 1) / (eta + 1))^2 at normal incidence
        0.04
        >>> round(float(dielectric(torch.tensor(0.0), torch.tensor(1.5))), 6)  # total at grazing incidence
        1.0
    """
    tiny = torch.finfo(cos_d.dtype).tiny
    eta = ior.clamp(min=IOR_MIN)
    c = cos_d
    g2 = eta * eta - 1.0 + c * c
    tir = g2 <= 0
    g = torch.sqrt(torch.where(tir, torch.ones_like(g2), g2).clamp(min=tiny))
    a = (g - c) / (g + c)
    b = (c * (g + c) - 1.0) / (c * (g - c) + 1.0)
    f = 0.5 * a * a * (1.0 + b * b)
    return torch.where(tir, torch.ones_like(f), f)
