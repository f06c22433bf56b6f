"""Torrance-Sparrow / Cook-Torrance microfacet BRDF with anisotropic Beckmann and GGX distributions.

Cook & Torrance 1982; Walter et al. 2007 eq. 20, with the anisotropic ``D`` and Smith ``Lambda`` of Heitz 2014
(``alpha`` replaced by the projected roughness ``a_proj^2 = a_u^2 cos^2(phi) + a_v^2 sin^2(phi)``)::

    f_r(wi, wo) = F(wi.h) D(h) G2(wi, wo, h) / (4 cos_i cos_o),     h = (wi + wo) / |wi + wo|

``D`` is Beckmann or GGX, normalised as ``int D(h) (h.n) dw_h = 1`` (tested); ``Lambda`` is the exact Smith
function of each.  ``G2`` (keyword ``masking``): ``"correlated"`` (default), height-correlated Smith
``1 / (1 + Lambda(wi) + Lambda(wo))``, the more accurate form (Heitz 2014); ``"separable"``, ``G1(wi) G1(wo)``.
With ``F = 1`` the white-furnace albedo is ``<= 1`` for every view (tested).  Fresnel: ``f0`` -> Schlick
``F(wi.h)``; ``ior`` -> exact unpolarized dielectric ``F(wi.h)``; neither -> ``F = 1`` (perfect reflector,
default); both -> error.  The formulas of ``D`` and ``Lambda``, the choice of ``G2`` and the measured albedo
table are in ``docs/microfacet.md``.

=============  =======================  ==========================================
parameter      domain                   notes
=============  =======================  ==========================================
``alpha_u``    [1e-3, 1] (clamped >=    roughness along ``tangent`` (Beckmann: RMS
               1e-4); GGX also >1 ok    slope; GGX: Trowbridge-Reitz width)
``alpha_v``    same                     roughness along ``n x tangent``
``f0``         [0, 1] or None           Schlick; None -> F = 1
``ior``        (0, inf) or None         typ. 1.3-2.5; eta < 1 gives TIR (F = 1)
=============  =======================  ==========================================

Range: ``f_r >= 0``, finite; 0 below the horizon.

References:
    * R. L. Cook, K. E. Torrance. "A Reflectance Model for Computer Graphics". ACM TOG 1(1), 1982.
    * B. Walter, S. R. Marschner, H. Li, K. E. Torrance. "Microfacet Models for Refraction through Rough
      Surfaces". EGSR 2007.
    * E. Heitz. "Understanding the Masking-Shadowing Function in Microfacet-Based BRDFs". JCGT 3(2), 2014.
"""
from __future__ import annotations

import math

import torch
from torch import nn

from .._checks import validate_choice
from ..errors import RoughtorchError
from ._geometry import Geometry, as_param, broadcast_params, geometry
from .fresnel import dielectric, schlick

__all__ = [
    "ALPHA_MIN",
    "MASKING",
    "beckmann_d",
    "ggx_d",
    "beckmann_lambda",
    "ggx_lambda",
    "beckmann",
    "ggx",
    "Beckmann",
    "GGX",
]

ALPHA_MIN = 1e-4
MASKING = ("correlated", "separable")
_A_MAX = 40.0  # Beckmann Lambda(a) underflows to 0 in float64 well before a = 27


def beckmann_d(hx, hy, hz, alpha_u, alpha_v) -> torch.Tensor:
    """Anisotropic Beckmann NDF of a unit ``h`` with local coordinates ``(hx, hy, hz)``, ``hz > 0``.

    Examples:
        >>> one, zero = torch.tensor(1.0), torch.tensor(0.0)
        >>> round(float(beckmann_d(zero, zero, one, 0.2, 0.2)), 4), round(1 / (math.pi * 0.2**2), 4)  # 1/(pi a^2)
        (7.9577, 7.9577)
    """
    ex = ((hx / alpha_u) ** 2 + (hy / alpha_v) ** 2) / (hz * hz)
    # exp of a sum so that exp(-ex) -> 0 is never multiplied by an overflowing 1/hz^4 (float32 gradients)
    return torch.exp(-ex - 4.0 * torch.log(hz)) / (math.pi * alpha_u * alpha_v)


def ggx_d(hx, hy, hz, alpha_u, alpha_v) -> torch.Tensor:
    """Anisotropic GGX (Trowbridge-Reitz) NDF of a unit ``h``; written without division by ``hz``.

    Examples:
        >>> one, zero = torch.tensor(1.0), torch.tensor(0.0)
        >>> round(float(ggx_d(zero, zero, one, 0.2, 0.2)), 4), round(1 / (math.pi * 0.2**2), 4)  # 1/(pi a^2)
        (7.9577, 7.9577)
    """
    s = (hx / alpha_u) ** 2 + (hy / alpha_v) ** 2 + hz * hz
    return 1.0 / (math.pi * alpha_u * alpha_v * s * s)


def _q(x, y, z, alpha_u, alpha_v):
    return (alpha_u * alpha_u) * (x * x) + (alpha_v * alpha_v) * (y * y), z


def beckmann_lambda(x, y, z, alpha_u, alpha_v) -> torch.Tensor:
    """Exact Smith Lambda of the anisotropic Beckmann NDF for a direction with local coords ``(x, y, z > 0)``.

    Examples:
        >>> float(beckmann_lambda(*torch.tensor([0.0, 0.0, 1.0]), 0.3, 0.3))  # no masking along n
        0.0
        >>> a = 0.6 / (0.3 * 0.8)  # cot(theta) / alpha at 53 deg from the normal
        >>> lam = (math.erf(a) - 1) / 2 + math.exp(-a * a) / (2 * a * math.sqrt(math.pi))
        >>> x, y, z = torch.tensor([0.8, 0.0, 0.6], dtype=torch.float64)
        >>> round(float(beckmann_lambda(x, y, z, 0.3, 0.3)) / lam, 9)
        1.0
    """
    tiny = torch.finfo(z.dtype).tiny
    s2, z = _q(x, y, z, alpha_u, alpha_v)
    a = (z * torch.rsqrt(s2.clamp(min=tiny))).clamp(max=_A_MAX)
    return 0.5 * (torch.exp(-a * a) / (a * math.sqrt(math.pi)) - torch.special.erfc(a))


def ggx_lambda(x, y, z, alpha_u, alpha_v) -> torch.Tensor:
    """Exact Smith Lambda of the anisotropic GGX NDF, ``(sqrt(1 + q) - 1)/2`` in cancellation-free form.

    Examples:
        >>> float(ggx_lambda(torch.tensor(0.0), torch.tensor(0.0), torch.tensor(1.0), 0.3, 0.3))  # no masking along n
        0.0
        >>> q = (0.3 * 0.6 / 0.8) ** 2  # alpha^2 tan^2(theta)
        >>> got = ggx_lambda(*torch.tensor([0.6, 0.0, 0.8]), 0.3, 0.3)
        >>> round(float(got), 6), round((math.sqrt(1 + q) - 1) / 2, 6)
        (0.0125, 0.0125)
    """
    s2, z = _q(x, y, z, alpha_u, alpha_v)
    q = s2 / (z * z)
    return q / (2.0 * (torch.sqrt(1.0 + q) + 1.0))


def _fresnel(g: Geometry, f0, ior) -> torch.Tensor | None:
    if f0 is not None and ior is not None:
        raise RoughtorchError("fresnel: give f0 (Schlick) or ior (dielectric), not both")
    if ior is not None:
        return dielectric(g.cos_d, as_param(ior, "ior", g.hz))
    if f0 is not None:
        return schlick(g.cos_d, as_param(f0, "f0", g.hz))
    return None


def _microfacet(dist, lam, wi, wo, normal, tangent, alpha_u, alpha_v, f0, ior, masking) -> torch.Tensor:
    validate_choice(masking, MASKING, "masking")
    g = geometry(wi, wo, normal, tangent)
    au = as_param(alpha_u, "alpha_u", g.hz, lo=ALPHA_MIN)
    av = as_param(alpha_v, "alpha_v", g.hz, lo=ALPHA_MIN)
    broadcast_params(g, alpha_u=au, alpha_v=av)
    d = dist(g.hx, g.hy, g.hz, au, av)
    li = lam(g.xi, g.yi, g.cos_i, au, av)
    lo = lam(g.xo, g.yo, g.cos_o, au, av)
    if masking == "correlated":
        g2 = 1.0 / (1.0 + (li + lo))
    else:
        g2 = 1.0 / ((1.0 + li) * (1.0 + lo))
    f = d * g2 / (4.0 * g.cos_i * g.cos_o)
    fr = _fresnel(g, f0, ior)
    if fr is not None:
        f = f * fr
    return g.mask(f)


def beckmann(
    wi: torch.Tensor,
    wo: torch.Tensor,
    normal: torch.Tensor,
    tangent: torch.Tensor,
    alpha_u: torch.Tensor | float,
    alpha_v: torch.Tensor | float,
    f0: torch.Tensor | float | None = None,
    ior: torch.Tensor | float | None = None,
    *,
    masking: str = "correlated",
) -> torch.Tensor:
    """Cook-Torrance BRDF with the anisotropic Beckmann NDF and exact Smith masking (module docstring).

    Args:
        wi, wo, normal: ``(..., 3)`` unit vectors pointing away from the surface.
        tangent: ``(..., 3)``, direction of ``alpha_u``.
        alpha_u, alpha_v: Beckmann RMS slopes, broadcastable to the leading dims.
        f0: Schlick reflectance at normal incidence, or ``None``.
        ior: relative index of refraction for the exact dielectric Fresnel, or ``None``.
        masking: ``"correlated"`` (default) or ``"separable"`` Smith ``G2``.

    Returns:
        ``(...)`` BRDF values in ``sr^-1``, 0 below the horizon.

    Raises:
        RoughtorchError: both ``f0`` and ``ior`` given, or an unknown ``masking``.
        ShapeError: malformed or non-broadcasting inputs.

    Examples:
        >>> n, t = torch.tensor([0.0, 0.0, 1.0]), torch.tensor([1.0, 0.0, 0.0])
        >>> wi, wo = torch.tensor([0.6, 0.0, 0.8]), torch.tensor([-0.6, 0.0, 0.8])  # mirror pair: h = n
        >>> lam = beckmann_lambda(torch.tensor(0.6), torch.tensor(0.0), torch.tensor(0.8), 0.2, 0.2)
        >>> d_g2 = 1 / (math.pi * 0.04) / (1 + 2 * lam)  # D(n) times height-correlated G2
        >>> round(float(beckmann(wi, wo, n, t, 0.2, 0.2)), 4), round(float(d_g2 / (4 * 0.8 * 0.8)), 4)
        (3.1085, 3.1085)
    """
    return _microfacet(beckmann_d, beckmann_lambda, wi, wo, normal, tangent, alpha_u, alpha_v, f0, ior, masking)


def ggx(
    wi: torch.Tensor,
    wo: torch.Tensor,
    normal: torch.Tensor,
    tangent: torch.Tensor,
    alpha_u: torch.Tensor | float,
    alpha_v: torch.Tensor | float,
    f0: torch.Tensor | float | None = None,
    ior: torch.Tensor | float | None = None,
    *,
    masking: str = "correlated",
) -> torch.Tensor:
    """Cook-Torrance BRDF with the anisotropic GGX NDF and exact Smith masking (module docstring).

    Arguments, returns and errors as :func:`beckmann`; ``alpha_u, alpha_v`` are GGX widths.

    Examples:
        >>> n, t = torch.tensor([0.0, 0.0, 1.0]), torch.tensor([1.0, 0.0, 0.0])
        >>> wi, wo = torch.tensor([0.6, 0.0, 0.8]), torch.tensor([-0.6, 0.0, 0.8])
        >>> f = ggx(wi, wo, n, t, 0.2, 0.2, masking='separable')
        >>> lam = ggx_lambda(torch.tensor(0.6), torch.tensor(0.0), torch.tensor(0.8), 0.2, 0.2)
        >>> round(float(f), 4), round(float(1 / (math.pi * 0.04) / (1 + lam) ** 2 / (4 * 0.64)), 4)
        (3.074, 3.074)
    """
    return _microfacet(ggx_d, ggx_lambda, wi, wo, normal, tangent, alpha_u, alpha_v, f0, ior, masking)


class Beckmann(nn.Module):
    """Module form of :func:`beckmann`; ``masking`` is fixed at construction.

    Examples:
        >>> n, t = torch.tensor([0.0, 0.0, 1.0]), torch.tensor([1.0, 0.0, 0.0])
        >>> wi, wo = torch.tensor([0.6, 0.0, 0.8]), torch.tensor([-0.6, 0.0, 0.8])
        >>> bool(Beckmann('separable')(wi, wo, n, t, 0.2, 0.2) == beckmann(wi, wo, n, t, 0.2, 0.2, masking='separable'))
        True
    """

    def __init__(self, masking: str = "correlated") -> None:
        super().__init__()
        validate_choice(masking, MASKING, "masking")
        self.masking = masking

    def forward(self, wi, wo, normal, tangent, alpha_u, alpha_v, f0=None, ior=None) -> torch.Tensor:  # noqa: D102
        return beckmann(wi, wo, normal, tangent, alpha_u, alpha_v, f0, ior, masking=self.masking)


class GGX(nn.Module):
    """Module form of :func:`ggx`; ``masking`` is fixed at construction.

    Examples:
        >>> n, t = torch.tensor([0.0, 0.0, 1.0]), torch.tensor([1.0, 0.0, 0.0])
        >>> wi, wo = torch.tensor([0.6, 0.0, 0.8]), torch.tensor([-0.6, 0.0, 0.8])
        >>> bool(GGX()(wi, wo, n, t, 0.2, 0.2) == ggx(wi, wo, n, t, 0.2, 0.2))
        True
    """

    def __init__(self, masking: str = "correlated") -> None:
        super().__init__()
        validate_choice(masking, MASKING, "masking")
        self.masking = masking

    def forward(self, wi, wo, normal, tangent, alpha_u, alpha_v, f0=None, ior=None) -> torch.Tensor:  # noqa: D102
        return ggx(wi, wo, normal, tangent, alpha_u, alpha_v, f0, ior, masking=self.masking)
